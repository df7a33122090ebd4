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
    # Found by scripts/fuzz_readers.py: a central directory claiming zip version 6.4
    # (zipfile raises NotImplementedError)
    blob = bytearray((tmp_path / "one.npz").read_bytes())
    central = blob.rindex(b"PK\x01\x02")
    blob[central + 6] = 64                         # "version needed to extract": 6.4
    (tmp_path / "v64.npz").write_bytes(bytes(blob))
    with pytest.raises(VolumeFormatError, match=r"unreadable \.npz archive: "
                                                r"NotImplementedError: zip file version 6\.4"):
        read_volume(tmp_path / "v64.npz")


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
        f.create_dataset("zipped", data=np.zeros((40, 50, 60), np.uint16), chunks=True,
                         compression="gzip")
    v = read_volume(f"{path}:/g/vol")
    assert v.spacing == (1.0, 2.0, 3.0)           # element_size_um is (Z, Y, X)
    np.testing.assert_array_equal(v.data, ramp())
    assert read_volume(f"{path}:/zipped").shape_xyz == (60, 50, 40)    # 240 kB in ~1 kB
    with pytest.raises(VolumeFormatError, match=r"holds 3 datasets .*/g/other, /g/vol.*"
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


def test09_headers_claiming_more_than_the_file_holds(tmp_path):
    """Found by scripts/fuzz_readers.py: an ImageJ TIFF (the fuzz seed, two bytes of its
    first IFD changed: ImageLength 16777220) of 804 bytes made tifffile allocate 427 MB
    and run > 10 s; an MGH whose
    width says 16777221 in a 544-byte file (nibabel allocated the 805 MB claim). Both
    refused before the library allocates, with what was claimed and what is there."""
    import tracemalloc
    tifffile = pytest.importorskip("tifffile")
    nib = pytest.importorskip("nibabel")
    pytest.importorskip("hypothesis")
    from isomitsuba.study.fuzz import build_targets
    seed = bytearray(build_targets(tmp_path / "seeds")["tiff-imagej"].seed)
    if seed[33:35] != b"\x00\x02":
        pytest.skip("this tifffile version lays the seed out differently")
    seed[33:35] = b"\x01\x00"                 # the fuzz's mutant: ImageLength 16777220
    path = tmp_path / "ij.tif"
    path.write_bytes(bytes(seed))
    mgh = tmp_path / "a.mgh"
    nib.save(nib.MGHImage(ramp().transpose(2, 1, 0).astype(np.float32), np.eye(4)),
             str(mgh))
    header = bytearray(mgh.read_bytes())
    header[4:8] = (16777221).to_bytes(4, "big")      # width (was 6)
    mgh.write_bytes(bytes(header))
    for bad, message in ((path, r"TIFF series .*16777220.* claims \d+ bytes of samples, "
                                r"more than the \d+ bytes of its data can hold"),
                         (mgh, r"image of shape \(16777221, 5, 4\) claims 1342177680 "
                               r"bytes of samples, more than the \d+ bytes")):
        tracemalloc.start()
        try:
            with pytest.raises(VolumeFormatError, match=message):
                read_volume(bad)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 8 << 20, (bad, peak)


def test10_npz_and_hdf5_claims_bounded(tmp_path):
    """A stored .npz member whose header claims 10^8 samples in a few hundred bytes,
    and an HDF5 dataset of 2^26 samples never written (all fill value): refused
    before numpy / h5py allocate."""
    import zipfile
    header = np.lib.format.header_data_from_array_1_0(np.zeros((4, 5, 6), "<f8"))
    header["shape"] = (500, 500, 400)
    import io
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    with zipfile.ZipFile(tmp_path / "lie.npz", "w", zipfile.ZIP_STORED) as z:
        z.writestr("v.npy", buf.getvalue() + bytes(960))
    with pytest.raises(VolumeFormatError, match=r"\.npz member of shape \(500, 500, 400\) "
                                                r"float64 claims 800000000 bytes"):
        read_volume(tmp_path / "lie.npz")
    h5py = pytest.importorskip("h5py")
    with h5py.File(tmp_path / "empty.h5", "w") as f:
        f.create_dataset("v", shape=(256, 512, 512), dtype="f4")
    with pytest.raises(VolumeFormatError, match=r"HDF5 dataset of shape \(256, 512, 512\) "
                                                r"float32 claims 268435456 bytes of samples, "
                                                r"more than the 0 bytes"):
        read_volume(tmp_path / "empty.h5")


def test11_metaimage_size1_fourth_axis(tmp_path):
    header = ("ObjectType = Image\nNDims = 4\nDimSize = 6 5 4 1\nElementSpacing = 1 2 3 9\n"
              "Offset = 4 5 6 7\nElementType = MET_USHORT\nElementDataFile = LOCAL\n")
    (tmp_path / "a.mha").write_bytes(header.encode() + ramp().astype("<u2").tobytes())
    v = read_volume(tmp_path / "a.mha")
    np.testing.assert_array_equal(v.data, ramp())
    assert v.spacing == (1.0, 2.0, 3.0) and v.origin == (-4.0, -5.0, 6.0)   # LPS -> RAS
    (tmp_path / "b.mha").write_bytes(header.replace("6 5 4 1", "6 5 2 2").encode()
                                     + ramp().astype("<u2").tobytes())
    with pytest.raises(IsoError, match=r"NDims = 4 with DimSize \[6, 5, 2, 2\]"):
        read_volume(tmp_path / "b.mha")


def test12_orientation_codes_agree_with_nibabel():
    """Volume.orientation against nibabel's aff2axcodes on random rotations, flips,
    permutations and shears (the greedy assignment keeps three distinct letters)."""
    nib = pytest.importorskip("nibabel")
    from isomitsuba.volume import Volume
    rng = np.random.default_rng(11)
    for _ in range(200):
        q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        lin = q @ np.diag(rng.uniform(0.5, 3, 3))
        if rng.random() < 0.5:                              # near-axis-aligned too
            lin = np.eye(3)[rng.permutation(3)] * rng.choice([-1, 1], 3) \
                * rng.uniform(0.5, 3, 3) + rng.normal(0, 0.05, (3, 3))
        m = np.eye(4)
        m[:3, :3] = lin
        v = Volume(np.zeros((2, 2, 2)), to_object=m, frame="RAS")
        assert v.orientation == "".join(nib.aff2axcodes(m)), (m, v.orientation)


def test13_par_rec_and_mgz_shipped_with_nibabel():
    """nibabel's own PAR/REC and MGZ test files read as nibabel reads them."""
    nib = pytest.importorskip("nibabel")
    data = os.path.join(os.path.dirname(nib.__file__), "tests", "data")
    for name, options in (("phantom_EPI_asc_CLEAR_2_1.PAR", {"channel": 0}),
                          ("test.mgz", {"channel": 1})):
        path = os.path.join(data, name)
        if not os.path.exists(path):
            continue
        img = nib.load(path)
        v = read_volume(path, **options)
        assert v.shape_xyz == img.shape[:3] and v.frame == "RAS"
        np.testing.assert_allclose(v.grid_to_object(), img.affine, atol=1e-5)
        expected = np.asarray(img.dataobj)
        if expected.ndim == 4:
            expected = expected[..., options["channel"]]
        np.testing.assert_allclose(v.data, expected.transpose(2, 1, 0), rtol=1e-6)


def test14_analyze_pair(tmp_path):
    nib = pytest.importorskip("nibabel")
    affine = np.diag([-2.0, 3.0, 4.0, 1.0])
    nib.save(nib.AnalyzeImage(ramp().transpose(2, 1, 0).astype(np.int16), affine),
             str(tmp_path / "a.hdr"))
    for name in ("a.hdr", "a.img"):
        v = read_volume(tmp_path / name)
        np.testing.assert_array_equal(v.data, ramp())
        assert v.spacing == (2.0, 3.0, 4.0) and v.orientation == "LAS"


def test15_spacing_as_a_string_in_python(tmp_path):
    np.save(tmp_path / "a.npy", ramp())
    assert read_volume(tmp_path / "a.npy", spacing="1,1,2").spacing == (1.0, 1.0, 2.0)
    from isomitsuba.errors import VolumeDataError
    with pytest.raises(VolumeDataError, match=r"spacing must be a number or 3 numbers"):
        read_volume(tmp_path / "a.npy", spacing="1,x")
