"""Readers of issue 14's formats: .npz, HDF5, TIFF stacks (ImageJ / OME spacing),
MetaImage (SimpleITK) and nibabel's other formats (MGH/MGZ, MINC); files the tests
write, plus nibabel's shipped test data where present. Each test skips on its own
when its library is missing."""

import os

import numpy as np
import pytest

from isomitsuba.errors import IsoError, VolumeFormatError
from isomitsuba.volume import read_volume


def ramp():
    return np.arange(120, dtype=np.uint16).reshape(4, 5, 6)          # (Z, Y, X)


def test01_npz_member_and_choice(tmp_path):
    np.savez(tmp_path / "a.npz", ct=ramp(), mask=ramp() > 3)
    v = read_volume(f"{tmp_path / 'a.npz'}:ct")
    assert v.shape_xyz == (6, 5, 4)
    np.testing.assert_array_equal(v.data, ramp())
    with pytest.raises(VolumeFormatError, match=r"holds 2 arrays \(ct, mask\): name one as "
                                                r"FILE\.npz:NAME"):
        read_volume(tmp_path / "a.npz")
    with pytest.raises(VolumeFormatError, match=r"no array 'x' .* it holds: ct, mask"):
        read_volume(f"{tmp_path / 'a.npz'}:x")
    np.savez_compressed(tmp_path / "one.npz", v=ramp()[None])      # size-1 axis dropped
    assert read_volume(tmp_path / "one.npz").shape_xyz == (6, 5, 4)
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(VolumeFormatError, match=r"unreadable \.npz archive"):
        read_volume(tmp_path / "bad.npz")


def test02_member_syntax_only_where_it_means_something(tmp_path):
    np.save(tmp_path / "a.npy", ramp())
    with pytest.raises(VolumeFormatError, match=r"NumPy \.npy files have no parts"):
        read_volume(f"{tmp_path / 'a.npy'}:x")


def test03_hdf5_dataset_path_and_spacing(tmp_path):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "a.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("g/vol", data=ramp()).attrs["element_size_um"] = (3.0, 2.0, 1.0)
        f.create_dataset("g/other", data=ramp())
    v = read_volume(f"{path}:/g/vol")
    assert v.spacing == (1.0, 2.0, 3.0)           # element_size_um is (Z, Y, X)
    np.testing.assert_array_equal(v.data, ramp())
    with pytest.raises(VolumeFormatError, match=r"holds 2 datasets .*/g/other, /g/vol.*"
                                                r"FILE\.h5:/PATH"):
        read_volume(path)
    with pytest.raises(VolumeFormatError, match=r"no such HDF5 dataset"):
        read_volume(f"{path}:/nope")
    (tmp_path / "bad.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    with pytest.raises(VolumeFormatError, match=r"unreadable HDF5"):
        read_volume(tmp_path / "bad.h5")


def test04_tiff_imagej_and_ome_spacing(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    tifffile.imwrite(tmp_path / "ij.tif", ramp(), imagej=True, resolution=(2.0, 4.0),
                     metadata={"spacing": 2.5, "unit": "um", "axes": "ZYX"})
    v = read_volume(tmp_path / "ij.tif")
    assert v.spacing == (0.5, 0.25, 2.5) and v.shape_xyz == (6, 5, 4)
    np.testing.assert_array_equal(v.data, ramp())
    tifffile.imwrite(tmp_path / "o.ome.tif", ramp(), metadata={
        "axes": "ZYX", "PhysicalSizeX": 0.3, "PhysicalSizeY": 0.4, "PhysicalSizeZ": 1.5})
    assert read_volume(tmp_path / "o.ome.tif").spacing == (0.3, 0.4, 1.5)
    # A plain multi-page stack, and one with channels
    tifffile.imwrite(tmp_path / "plain.tiff", ramp(), photometric="minisblack")
    assert read_volume(tmp_path / "plain.tiff").spacing == (1.0, 1.0, 1.0)
    tifffile.imwrite(tmp_path / "c.tif", np.stack([ramp(), ramp() * 2], axis=1),
                     imagej=True, metadata={"axes": "ZCYX"})
    with pytest.raises(IsoError, match=r"2 channels .*channel=0\.\.1"):
        read_volume(tmp_path / "c.tif")
    np.testing.assert_array_equal(read_volume(tmp_path / "c.tif", channel=1).data,
                                  ramp() * 2)
    (tmp_path / "bad.tif").write_bytes(b"II*\x00" + bytes(20))
    with pytest.raises(VolumeFormatError, match=r"unreadable TIFF|holds no image series"):
        read_volume(tmp_path / "bad.tif")


def test05_metaimage_lps_to_ras(tmp_path):
    """SimpleITK writes, isomitsuba's own parser reads (module docstring of
    isomitsuba/volume/metaimage.py: SimpleITK crashed on hostile headers)."""
    sitk = pytest.importorskip("SimpleITK")
    img = sitk.GetImageFromArray(ramp().astype(np.int16))
    img.SetSpacing((0.5, 0.6, 2.0))
    img.SetOrigin((10.0, 20.0, 30.0))
    sitk.WriteImage(img, str(tmp_path / "a.mha"))
    sitk.WriteImage(img, str(tmp_path / "b.mhd"))
    for name in ("a.mha", "b.mhd"):
        v = read_volume(tmp_path / name)
        np.testing.assert_array_equal(v.data, ramp())
        # ITK's LPS point of node (i, j, k), in RAS: x and y negated
        lps = np.array(img.TransformIndexToPhysicalPoint((5, 4, 3)))
        np.testing.assert_allclose(v.grid_to_object() @ [5, 4, 3, 1],
                                   [-lps[0], -lps[1], lps[2], 1])
        assert v.frame == "RAS"
    (tmp_path / "bad.mha").write_text("ObjectType = Image\nNDims = 3\nDimSize = 9 9\n"
                                      "ElementType = MET_UCHAR\nElementDataFile = LOCAL\n")
    with pytest.raises(VolumeFormatError, match=r"DimSize must be 3 finite numbers"):
        read_volume(tmp_path / "bad.mha")


def test06_mgz_and_nibabel_test_data(tmp_path):
    nib = pytest.importorskip("nibabel")
    affine = np.array([[0, 0, 2.0, -5], [-1.5, 0, 0, 7], [0, 3.0, 0, 1], [0, 0, 0, 1]])
    nib.save(nib.MGHImage(ramp().transpose(2, 1, 0).astype(np.float32), affine),
             str(tmp_path / "a.mgz"))
    v = read_volume(tmp_path / "a.mgz")
    np.testing.assert_array_equal(v.data, ramp())
    np.testing.assert_allclose(v.grid_to_object(), affine, atol=1e-6)
    data = os.path.join(os.path.dirname(nib.__file__), "tests", "data")
    for name in ("minc1_1_scale.mnc", "minc2_1_scale.mnc"):
        path = os.path.join(data, name)
        if not os.path.exists(path):
            continue
        img = nib.load(path)
        v = read_volume(path)
        assert v.shape_xyz == img.shape[:3]
        np.testing.assert_allclose(v.grid_to_object(), img.affine)
        np.testing.assert_allclose(v.data, np.asarray(img.dataobj).transpose(2, 1, 0),
                                   rtol=1e-6)
    # A header whose data file is missing (nibabel's own analyze.hdr): a clear refusal
    hdr = os.path.join(data, "analyze.hdr")
    if os.path.exists(hdr) and not os.path.exists(hdr[:-4] + ".img"):
        with pytest.raises(VolumeFormatError, match=r"unreadable image data.*analyze\.img"):
            read_volume(hdr)


def test07_metaimage_against_simpleitk(tmp_path):
    """Our parser against SimpleITK's reader on files SimpleITK writes: compressed,
    rotated, big-endian-free, two components; same samples and the same physical
    point of a node (LPS, converted to RAS)."""
    sitk = pytest.importorskip("SimpleITK")
    rng = np.random.default_rng(7)
    for k, (compress, components) in enumerate([(False, 1), (True, 1), (False, 2)]):
        arr = rng.integers(-500, 500, size=(4, 5, 6) + ((components,) if components > 1
                                                          else ())).astype(np.int16)
        img = sitk.GetImageFromArray(arr, isVector=components > 1)
        img.SetSpacing((0.5, 0.6, 2.0))
        img.SetOrigin((10.0, -20.0, 30.0))
        c, s_ = np.cos(0.4), np.sin(0.4)
        img.SetDirection((c, -s_, 0.0, s_, c, 0.0, 0.0, 0.0, 1.0))
        for ext in (".mha", ".mhd"):
            path = tmp_path / f"m{k}{ext}"
            sitk.WriteImage(img, str(path), compress)
            v = read_volume(path, channel=1 if components > 1 else None)
            expected = arr[..., 1] if components > 1 else arr
            np.testing.assert_array_equal(v.data, expected)
            lps = np.array(img.TransformIndexToPhysicalPoint((5, 4, 3)))
            np.testing.assert_allclose(v.grid_to_object() @ [5, 4, 3, 1],
                                       [-lps[0], -lps[1], lps[2], 1], atol=1e-9)


def test08_metaimage_hostile_headers(tmp_path):
    """Refused with the reason, before allocating: lying sizes, absurd dimensions,
    unknown types, ASCII data, slice lists, a missing data file, a bomb."""
    import zlib
    base = ("ObjectType = Image\nNDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\n"
            "ElementDataFile = LOCAL\n")
    cases = [
        (base, bytes(100), r"truncated MetaImage data .*expected 240 bytes, found 100"),
        (base, bytes(300), r"60 bytes too long"),
        (base.replace("6 5 4", "65536 65536 65536"), b"", r"give 281474976710656 "
                                                          r"samples, more than the limit"),
        (base.replace("MET_SHORT", "MET_STRING"), bytes(240), r"unsupported MetaImage "
                                                              r"ElementType 'MET_STRING'"),
        (base.replace("6 5 4", "6 5"), bytes(240), r"DimSize must be 3 finite numbers"),
        (base.replace("NDims = 3", "NDims = 2"), bytes(240), r"expected a 3-D MetaImage"),
        (base.replace("LOCAL", "LIST"), b"", r"one file per slice"),
        (base.replace("LOCAL", "slice%03d.raw 0 3 1"), b"", r"one file per slice"),
        (base.replace("LOCAL", "missing.raw"), b"", r"data file .*missing\.raw not found"),
        ("BinaryData = False\n" + base, bytes(240), r"ASCII MetaImage data"),
        ("ObjectType = Image\nNDims = 3\n", b"", r"without ElementDataFile"),
        ("CompressedData = True\n" + base,
         zlib.compress(bytes(10 ** 7)), r"decompressed MetaImage data .* 240 bytes"),
    ]
    for k, (header, data, message) in enumerate(cases):
        path = tmp_path / f"h{k}.mha"
        path.write_bytes(header.encode() + data)
        with pytest.raises(IsoError, match=message):
            read_volume(path)
