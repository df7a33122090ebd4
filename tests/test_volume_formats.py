"""Tests of the volume formats users bring -- raw, NRRD, NIfTI, DICOM -- and of the
registry that picks their readers (numpy, pynrrd, nibabel, pydicom; no Mitsuba except
the last test).

Fixtures are synthetic, written into ``tmp_path`` with the field's own writers
(``nrrd.write``, ``nibabel``, ``pydicom``), with values that tell their index
(``100 z + 10 y + x``) and affines with rotations, so that a wrong axis order or a
wrong placement shows. Error tests check that the message says what was expected and
what was found; "refused before allocating" is checked with ``tracemalloc``.
"""

import builtins
import importlib
import re
import struct
import sys
import tracemalloc

import numpy as np
import pytest

from isomitsuba.errors import ParameterError, VolumeDataError, VolumeFormatError
from isomitsuba.volume import MAX_SAMPLES, MissingReaderError, Volume, read_volume
from isomitsuba.volume.dicom import read_dicom, write_dicom_series
from isomitsuba.volume.nifti import read_nifti, write_nifti
from isomitsuba.volume.nrrd import read_nrrd
from isomitsuba.volume.raw import parse_name, read_raw, write_raw



def optional(name):
    """The optional library ``name``, or None where it is not installed: the tests that
    need it are skipped one by one (``needs``), the others still run."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


nrrd, nib, pydicom = optional("nrrd"), optional("nibabel"), optional("pydicom")
LIBRARIES = {"nrrd": nrrd, "nibabel": nib, "pydicom": pydicom}


def needs(*names):
    """Skip the test where one of the optional libraries ``names`` is missing."""
    missing = [n for n in names if LIBRARIES[n] is None]
    return pytest.mark.skipif(bool(missing), reason=f"optional {', '.join(missing)} "
                                                   f"not installed")


# A small allocation budget: far below what any absurd header claims.
SMALL = 8 << 20


def ramp(nz=4, ny=5, nx=6, dtype=np.int16):
    """A (Z, Y, X) array whose value tells its index: 100 z + 10 y + x."""
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return (100 * k + 10 * j + i).astype(dtype)


def rotation_z(degrees):
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def peak_bytes(fn, *args, **kwargs):
    """(exception or result, peak traced allocation in bytes) of ``fn(*args)``."""
    tracemalloc.start()
    try:
        try:
            out = fn(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 -- returned to the caller to check
            out = e
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def hide_module(monkeypatch, name):
    """Make ``import name`` fail as if the package were not installed."""
    for mod in list(sys.modules):
        if mod == name or mod.startswith(name + "."):
            monkeypatch.delitem(sys.modules, mod)
    real_import = builtins.__import__

    def fake_import(mod, *args, **kwargs):
        if mod == name or mod.startswith(name + "."):
            raise ModuleNotFoundError(f"No module named {mod!r}", name=mod)
        return real_import(mod, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    monkeypatch.setitem(sys.modules, name, None)


# ------------------------------------------------------------------ Volume geometry
def test01_grid_to_object_axis_aligned():
    v = Volume(ramp(), spacing=(0.5, 2, 3), origin=(1, 2, 3))
    expected = np.array([[0.5, 0, 0, 1], [0, 2, 0, 2], [0, 0, 3, 3], [0, 0, 0, 1]])
    np.testing.assert_array_equal(v.grid_to_object(), expected)
    assert v.to_object is None and Volume.MAX_SAMPLES == MAX_SAMPLES
    # An axis-aligned affine is stored as spacing / origin: both forms alike
    w = Volume(ramp(), to_object=expected)
    assert w.to_object is None and w.spacing == (0.5, 2.0, 3.0) and w.origin == (1, 2, 3)


def test02_grid_to_object_general():
    m = np.eye(4)
    m[:3, :3] = rotation_z(30) @ np.diag([0.5, 2, 3])
    m[:3, 3] = (1, 2, 3)
    v = Volume(ramp(), to_object=m)
    np.testing.assert_allclose(v.grid_to_object(), m, atol=1e-15)
    np.testing.assert_allclose(v.spacing, (0.5, 2, 3))  # column lengths
    assert v.origin == (1.0, 2.0, 3.0) and "to_object=" in repr(v)
    mirrored = np.diag([-1.0, 1, 1, 1])  # flipped x: not expressible by spacing
    assert Volume(ramp(), to_object=mirrored).to_object is not None
    # New spacing / origin keep the axes' directions
    w = v.with_geometry(spacing=(1, 1, 1), origin=(0, 0, 0))
    np.testing.assert_allclose(w.grid_to_object()[:3, :3], rotation_z(30), atol=1e-15)
    assert w.origin == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("m, pattern", [
    (np.eye(3), r"4x4 affine matrix, got shape \(3, 3\)"),
    (np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1.0]]),
     r"expected bottom row \(0, 0, 0, 1\), found \(0\.0, 0\.0, 1\.0, 1\.0\)"),
    (np.diag([1.0, 1, 0, 1]), r"independent directions: expected .* found 0"),
    (np.diag([1.0, np.nan, 1, 1]), r"to_object must be finite"),
])
def test03_bad_to_object(m, pattern):
    with pytest.raises(VolumeDataError, match=pattern):
        Volume(ramp(), to_object=m)


def test04_spacing_disagrees_with_to_object():
    m = np.eye(4)
    m[:3, :3] = rotation_z(45)
    with pytest.raises(VolumeDataError, match=r"spacing \(2\.0, 2\.0, 2\.0\) disagrees "
                                              r"with to_object.*give one or the other"):
        Volume(ramp(), spacing=2, to_object=m)


# ------------------------------------------------------------------ Defined outcomes
def test05_constant_volume_has_no_iso():
    v = Volume(np.full((3, 3, 3), 7.0))  # valid: a constant volume reads fine
    assert v.value_range == (7.0, 7.0)
    for iso in (6.0, 7.0, 8.0):
        with pytest.raises(ParameterError, match=r"strictly within the volume's data range "
                                                 r"\(7\.0, 7\.0\); this volume is constant"):
            v.check_iso(iso)


def test06_float64_beyond_float32_is_inf(tmp_path):
    data = np.zeros((2, 2, 2))
    data[1, 0, 1] = 1e300
    with pytest.raises(VolumeDataError, match=r"1 NaN/inf samples \(first at x=1, y=0, "
                                              r"z=1: inf\).*beyond float32's range"):
        Volume(data)


# ------------------------------------------------------------------ raw
@pytest.mark.parametrize("dtype", ["uint8", "int8", "uint16", "int16", "float32",
                                   "float64"])
def test07_raw_named(tmp_path, dtype):
    path = tmp_path / f"head_6x5x4_{dtype}.raw"
    data = ramp(dtype=np.float64)
    data = (data % 128 if dtype.endswith("int8") else data).astype(dtype)
    write_raw(path, data)
    assert parse_name(path) == ((6, 5, 4), np.dtype(dtype))
    v = read_volume(path)
    assert v.shape_xyz == (6, 5, 4) and v.spacing == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(v.data, data)  # x fastest on disk: (Z, Y, X)


def test08_raw_explicit(tmp_path):
    path = tmp_path / "scan.bin"
    write_raw(path, ramp(dtype=np.uint16), byteorder=">")
    v = read_volume(path, dims=(6, 5, 4), dtype="uint16", byteorder="big",
                    spacing=(0.5, 0.5, 2), origin=(1, 2, 3))
    np.testing.assert_array_equal(v.data, ramp())
    assert v.spacing == (0.5, 0.5, 2.0) and v.origin == (1.0, 2.0, 3.0)
    # Explicit parameters win over the name
    named = tmp_path / "x_4x5x6_uint8.raw"
    write_raw(named, ramp(dtype=np.uint16))
    v = read_raw(named, dims=(6, 5, 4), dtype=np.uint16)
    np.testing.assert_array_equal(v.data, ramp())


def test09_raw_unnamed_needs_parameters(tmp_path):
    path = tmp_path / "scan.raw"
    path.write_bytes(bytes(120))
    with pytest.raises(VolumeFormatError, match=r"scan\.raw: a raw file carries no header, "
                                                r"and dims and dtype could not be taken "
                                                r"from its name: name the file "
                                                r"name_WxHxD_dtype\.raw .* or give the options "
                                                r"dims=W,H,D and dtype="):
        read_volume(path)
    with pytest.raises(VolumeFormatError, match=r"and dtype could not be taken"):
        read_volume(path, dims=(6, 5, 4))
    with pytest.raises(VolumeFormatError, match=r"unsupported raw dtype complex64"):
        read_volume(path, dims=(6, 5, 4), dtype="complex64")


def test10_raw_size_mismatch(tmp_path):
    path = tmp_path / "v_6x5x4_uint16.raw"
    write_raw(path, ramp(dtype=np.uint8))  # the name lies about the type: half the bytes
    with pytest.raises(VolumeFormatError, match=r"truncated raw file for \(6, 5, 4\) "
                                                r"\(X, Y, Z\) uint16 samples: expected 240 "
                                                r"bytes, found 120"):
        read_volume(path)
    write_raw(path, ramp(dtype=np.uint32))
    with pytest.raises(VolumeFormatError, match=r"is 240 bytes too long: expected 240 "
                                                r"bytes, found 480"):
        read_volume(path)


def test11_raw_absurd_dimensions_refused_before_allocating(tmp_path):
    path = tmp_path / "big_2147483648x2147483648x2147483648_uint8.raw"
    path.write_bytes(bytes(64))
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeDataError) and peak < SMALL
    assert re.search(r"raw dimensions \(2147483648, 2147483648, 2147483648\) \(X, Y, Z\) "
                     r"give 9903520314283042199192993792 samples, more than the limit of "
                     r"1073741824", str(err))
    path = tmp_path / "big_1024x1024x1023_uint8.raw"  # within the limit: file size decides
    path.write_bytes(bytes(64))
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeFormatError) and peak < SMALL
    assert "expected 1072693248 bytes, found 64" in str(err)


def test12_raw_too_few_samples(tmp_path):
    path = tmp_path / "flat_6x5x1_uint8.raw"
    write_raw(path, ramp(nz=1, dtype=np.uint8))
    with pytest.raises(VolumeDataError, match=r"flat_6x5x1_uint8\.raw: volume needs at "
                                              r"least 2 samples along every axis"):
        read_volume(path)


# ------------------------------------------------------------------ NRRD
@needs("nrrd")
@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2", "ascii"])
@pytest.mark.parametrize("dtype", ["uint8", "int16", ">u2", "float32", "<f8"])
def test13_nrrd_encodings_and_types(tmp_path, encoding, dtype):
    path = tmp_path / "a.nrrd"
    data = (ramp() % 200).astype(dtype)
    nrrd.write(str(path), data, {"encoding": encoding}, index_order="C")
    v = read_volume(path)
    assert v.shape_xyz == (6, 5, 4)
    np.testing.assert_array_equal(v.data, data)
    assert v.data[3, 2, 1] == 321 % 200  # (Z, Y, X): node x=1, y=2, z=3


@needs("nrrd")
def test14_nrrd_space_directions_lps_to_ras(tmp_path):
    path = tmp_path / "lps.nrrd"
    directions = rotation_z(20) @ np.diag([0.5, 0.75, 2.0])  # columns = axis vectors
    origin = np.array([10.0, -20.0, 30.0])
    nrrd.write(str(path), ramp(), {"space": "left-posterior-superior",
                                   "space directions": directions.T,  # one row per axis
                                   "space origin": origin}, index_order="C")
    v = read_volume(path)
    ijk = np.array([1, 2, 3])
    lps = origin + directions @ ijk
    np.testing.assert_allclose(v.grid_to_object() @ [*ijk, 1], [-lps[0], -lps[1], lps[2], 1],
                               atol=1e-12)
    np.testing.assert_allclose(v.spacing, (0.5, 0.75, 2.0))
    # RAS space: kept as is
    nrrd.write(str(path), ramp(), {"space": "RAS", "space directions": np.diag([1, 2, 3.0]),
                                   "space origin": origin}, index_order="C")
    v = read_volume(path)
    assert v.to_object is None and v.spacing == (1, 2, 3) and v.origin == tuple(origin)


@needs("nrrd")
def test15_nrrd_spacings_and_cell_centring(tmp_path):
    path = tmp_path / "s.nrrd"
    nrrd.write(str(path), ramp(), {"spacings": [0.5, 1.0, np.nan]}, index_order="C")
    v = read_volume(path)
    assert v.spacing == (0.5, 1.0, 1.0) and v.origin == (0.0, 0.0, 0.0)
    nrrd.write(str(path), ramp(), {"spacings": [0.5, 1.0, 2.0], "axis mins": [0, 10, 20],
                                   "centerings": ["cell", "node", "cell"]}, index_order="C")
    v = read_volume(path)
    assert v.origin == (0.25, 10.0, 21.0)


@needs("nrrd")
def test16_nrrd_channels(tmp_path):
    path = tmp_path / "rgb.nrrd"
    data = np.stack([ramp(), ramp() + 1000, ramp() + 2000], axis=-1)  # channel fastest
    header = {"kinds": ["vector", "domain", "domain", "domain"]}  # file order: fastest first
    nrrd.write(str(path), data, header, index_order="C")
    with pytest.raises(VolumeDataError, match=r"rgb\.nrrd: NRRD file has 3 channels .*pass "
                                              r"channel=0\.\.2 to read one"):
        read_volume(path)
    np.testing.assert_array_equal(read_volume(path, channel=1).data, ramp() + 1000)
    with pytest.raises(VolumeDataError, match=r"channel 3 out of range: NRRD file has 3 "
                                              r"channels \(0\.\.2\)"):
        read_volume(path, channel=3)
    # A non-spatial axis of size 1 is dropped; space directions 'none' marks it too
    nrrd.write(str(path), ramp()[..., None], {
        "space": "RAS", "space directions": np.array([[np.nan] * 3, [1, 0, 0], [0, 1, 0],
                                                      [0, 0, 1.0]])}, index_order="C")
    np.testing.assert_array_equal(read_volume(path).data, ramp())
    nrrd.write(str(path), ramp(), {}, index_order="C")
    with pytest.raises(VolumeDataError, match=r"channel 2 requested, but this NRRD file is "
                                              r"a single scalar field"):
        read_volume(path, channel=2)


@needs("nrrd")
def test17_nrrd_lying_headers(tmp_path):
    path = tmp_path / "l.nrrd"
    nrrd.write(str(path), ramp(), {"encoding": "raw"}, index_order="C")
    good = path.read_bytes()
    path.write_bytes(good[:-2])
    with pytest.raises(VolumeFormatError, match=r"truncated NRRD data for 120 int16 samples: "
                                                r"expected 240 bytes, found 238"):
        read_volume(path)
    path.write_bytes(good.replace(b"type: int16", b"type: int32"))  # lies about the type
    with pytest.raises(VolumeFormatError, match=r"expected 480 bytes, found 240"):
        read_volume(path)
    path.write_bytes(good.replace(b"sizes: 6 5 4", b"sizes: 6 5 2"))  # under-states
    with pytest.raises(VolumeFormatError, match=r"120 bytes too long: expected 120 bytes, "
                                                r"found 240"):
        read_volume(path)
    # gzip data holding more than the header says
    nrrd.write(str(path), ramp(), {"encoding": "gzip"}, index_order="C")
    path.write_bytes(path.read_bytes().replace(b"sizes: 6 5 4", b"sizes: 6 5 2"))
    with pytest.raises(VolumeFormatError, match=r"decompressed NRRD gzip data .* too long"):
        read_volume(path)
    path.write_bytes(good.replace(b"encoding: raw", b"encoding: hex"))
    with pytest.raises(VolumeFormatError, match=r"unsupported NRRD encoding 'hex': expected "
                                                r"one of raw, ascii, gzip, bzip2"):
        read_volume(path)
    path.write_bytes(good.replace(b"type: int16", b"type: block"))
    with pytest.raises(VolumeFormatError, match=r"unsupported NRRD type 'block'"):
        read_volume(path)
    path.write_bytes(b"NRRD0004\ntype: int16\nsizes 6 5 4\n\n")
    with pytest.raises(VolumeFormatError, match=r"malformed NRRD header"):
        read_volume(path)


@needs("nrrd")
@pytest.mark.parametrize("encoding", ["raw", "gzip", "bzip2", "ascii"])
def test18_nrrd_absurd_sizes_refused_before_allocating(tmp_path, encoding):
    path = tmp_path / "big.nrrd"
    nrrd.write(str(path), ramp(), {"encoding": encoding}, index_order="C")
    raw = path.read_bytes()
    path.write_bytes(raw.replace(b"sizes: 6 5 4", b"sizes: 2147483648 2147483648 2147483648"))
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeDataError) and peak < SMALL, (err, peak)
    assert "give 9903520314283042199192993792 samples, more than the limit" in str(err)
    path.write_bytes(raw.replace(b"sizes: 6 5 4", b"sizes: 1024 1024 512"))  # < limit
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeFormatError) and peak < SMALL, (err, peak)
    assert re.search(r"expected (1073741824 bytes|536870912 values)", str(err)), err


@needs("nrrd")
def test19_nrrd_detached_header(tmp_path):
    (tmp_path / "d.raw").write_bytes(ramp().astype("<i2").tobytes())
    header = tmp_path / "d.nhdr"
    header.write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 6 5 4\nendian: little\n"
                      "encoding: raw\nspacings: 1 2 3\ndata file: d.raw\n\n")
    v = read_volume(header)
    np.testing.assert_array_equal(v.data, ramp())
    assert v.spacing == (1.0, 2.0, 3.0)
    header.write_text(header.read_text().replace("d.raw", "/dev/zero"))
    with pytest.raises(VolumeFormatError, match=r"/dev/zero: not a regular file"):
        read_volume(header)


@needs("nrrd")
def test20_nrrd_missing_library(tmp_path, monkeypatch):
    path = tmp_path / "m.nrrd"
    nrrd.write(str(path), ramp(), {}, index_order="C")
    hide_module(monkeypatch, "nrrd")
    with pytest.raises(MissingReaderError, match=r"reading NRRD files needs the Python "
                                                 r"package 'pynrrd', which is not installed: "
                                                 r"pip install 'isomitsuba\[nrrd\]'"):
        read_volume(path)
    with pytest.raises(VolumeFormatError):  # also a VolumeFormatError (and an ImportError)
        read_nrrd(path)


# ------------------------------------------------------------------ NIfTI
def nifti_affine():
    """A voxel -> RAS affine with a rotation, anisotropic voxels and a translation."""
    m = np.eye(4)
    m[:3, :3] = rotation_z(30) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]) \
        @ np.diag([0.8, 1.2, 2.5])
    m[:3, 3] = (-90.0, 12.5, 40.0)
    return m


@needs("nibabel")
@pytest.mark.parametrize("name", ["r.nii", "r.nii.gz"])
def test21_nifti_rotated_affine(tmp_path, name):
    path = tmp_path / name
    ijk_array = ramp().transpose(2, 1, 0)  # nibabel order (i, j, k) = (x, y, z)
    affine = nifti_affine()
    nib.save(nib.Nifti1Image(ijk_array, affine), str(path))
    v = read_volume(path)
    assert v.shape_xyz == (6, 5, 4)
    assert v.data[3, 2, 1] == ijk_array[1, 2, 3] == 321  # data[k, j, i] = array[i, j, k]
    # A known voxel maps to the affine's world point (RAS+ mm)
    for ijk in ([0, 0, 0], [1, 2, 3], [5, 4, 3]):
        np.testing.assert_allclose(v.grid_to_object() @ [*ijk, 1], affine @ [*ijk, 1],
                                   atol=1e-5)  # the header stores float32
    np.testing.assert_allclose(v.spacing, (0.8, 1.2, 2.5), rtol=1e-6)


@needs("nibabel")
def test22_nifti_scaling_types_round_trip(tmp_path):
    path = tmp_path / "s.nii"
    img = nib.Nifti1Image(ramp(dtype=np.uint8).transpose(2, 1, 0), np.diag([2, 2, 2, 1.0]))
    img.header.set_slope_inter(0.5, -10)
    nib.save(img, str(path))
    v = read_volume(path)
    np.testing.assert_allclose(v.data, ramp(dtype=np.uint8) * 0.5 - 10)
    assert v.to_object is None and v.spacing == (2.0, 2.0, 2.0)
    # write_nifti / read_nifti invert each other, rotation included
    w = Volume(ramp(dtype=np.float32), to_object=nifti_affine())
    write_nifti(tmp_path / "w.nii.gz", w)
    u = read_nifti(tmp_path / "w.nii.gz")
    np.testing.assert_array_equal(u.data, w.data)
    np.testing.assert_allclose(u.grid_to_object(), w.grid_to_object(), atol=1e-5)
    nib.save(nib.Nifti2Image(ramp(dtype=np.float64).transpose(2, 1, 0), np.eye(4)),
             str(path))
    np.testing.assert_array_equal(read_volume(path).data, ramp())


@needs("nibabel")
def test23_nifti_4d(tmp_path):
    path = tmp_path / "t.nii"
    series = np.stack([ramp(), ramp() + 1000], axis=-1).transpose(2, 1, 0, 3)  # (i,j,k,t)
    nib.save(nib.Nifti1Image(series, np.eye(4)), str(path))
    with pytest.raises(VolumeDataError, match=r"t\.nii: NIfTI file has 2 channels .*pass "
                                              r"channel=0\.\.1"):
        read_volume(path)
    np.testing.assert_array_equal(read_volume(path, channel=1).data, ramp() + 1000)
    nib.save(nib.Nifti1Image(series[..., :1], np.eye(4)), str(path))  # size-1 time axis
    np.testing.assert_array_equal(read_volume(path).data, ramp())
    nib.save(nib.Nifti1Image(ramp()[0].T, np.eye(4)), str(path))  # 2-D image
    with pytest.raises(VolumeDataError, match=r"expected a 3-D NIfTI volume, found 2-D"):
        read_volume(path)


@needs("nibabel")
def test24_nifti_lying_headers(tmp_path):
    path = tmp_path / "l.nii"
    nib.save(nib.Nifti1Image(ramp().transpose(2, 1, 0), np.eye(4)), str(path))
    good = path.read_bytes()
    path.write_bytes(good[:-1])
    with pytest.raises(VolumeFormatError, match=r"truncated NIfTI file \(vox_offset 352 \+ "
                                                r"data for shape \(6, 5, 4\) int16\): "
                                                r"expected 592 bytes, found 591"):
        read_volume(path)
    # dim[1..3] (int16 at 42) claim 32767^3 samples: refused from the header alone
    lie = bytearray(good)
    lie[42:48] = struct.pack("<3h", 32767, 32767, 32767)
    path.write_bytes(bytes(lie))
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeDataError) and peak < SMALL, (err, peak)
    assert "(32767, 32767, 32767) (i, j, k, ...) give 35181150961663 samples" in str(err)
    lie[70:72] = struct.pack("<h", 16)  # datatype float32 where int16 was written
    lie[42:48] = struct.pack("<3h", 6, 5, 4)
    path.write_bytes(bytes(lie))
    with pytest.raises(VolumeFormatError, match=r"truncated NIfTI file \(vox_offset 352 \+ "
                                                r"data for shape \(6, 5, 4\) float32\): "
                                                r"expected 832 bytes, found 592"):
        read_volume(path)
    path.write_bytes(good[:100])
    with pytest.raises(VolumeFormatError, match=r"truncated NIfTI-1 header: expected 348 "
                                                r"bytes, found 100"):
        read_nifti(path)
    path.write_bytes(b"\x00" * 400)
    with pytest.raises(VolumeFormatError, match=r"not a NIfTI file: expected sizeof_hdr 348"):
        read_nifti(path)


@needs("nibabel")
def test25_nifti2_absurd_dims(tmp_path):
    path = tmp_path / "big.nii"
    nib.save(nib.Nifti2Image(ramp(dtype=np.uint8).transpose(2, 1, 0), np.eye(4)),
             str(path))
    lie = bytearray(path.read_bytes())
    lie[16:40] = struct.pack("<3q", 1 << 31, 1 << 31, 1 << 31)  # dim[1..3], int64
    path.write_bytes(bytes(lie))
    err, peak = peak_bytes(read_volume, path)
    assert isinstance(err, VolumeDataError) and peak < SMALL, (err, peak)
    assert "more than the limit of 1073741824" in str(err)


@needs("nibabel")
def test26_nifti_nan_and_missing_library(tmp_path, monkeypatch):
    path = tmp_path / "n.nii"
    data = ramp(dtype=np.float32).transpose(2, 1, 0).copy()
    data[1, 2, 3] = np.nan
    nib.save(nib.Nifti1Image(data, np.eye(4)), str(path))
    with pytest.raises(VolumeDataError, match=r"n\.nii: volume contains 1 NaN/inf samples "
                                              r"\(first at x=1, y=2, z=3: nan\)"):
        read_volume(path)
    hide_module(monkeypatch, "nibabel")
    with pytest.raises(MissingReaderError, match=r"pip install 'isomitsuba\[nifti\]'"):
        read_volume(path)


# ------------------------------------------------------------------ DICOM
@needs("pydicom")
def test27_dicom_shuffled_series(tmp_path):
    data = ramp()
    write_dicom_series(tmp_path, data, spacing=(0.5, 0.75, 2.5), origin=(10, 20, -30),
                       order=[2, 0, 3, 1])  # file names do not follow the slices
    v = read_volume(tmp_path)
    np.testing.assert_array_equal(v.data, data)  # slice k = z
    assert v.spacing == pytest.approx((0.5, 0.75, 2.5))
    # LPS -> RAS: x and y negated; node (i, j, k) at origin + (i dx, j dy, k dz) in LPS
    for ijk in ([0, 0, 0], [5, 4, 3]):
        lps = np.array([10, 20, -30]) + np.array(ijk) * (0.5, 0.75, 2.5)
        np.testing.assert_allclose(v.grid_to_object() @ [*ijk, 1],
                                   [-lps[0], -lps[1], lps[2], 1], atol=1e-9)
    # One file of the series stands for the series
    np.testing.assert_array_equal(read_volume(tmp_path / "slice0003.dcm").data, data)


@needs("pydicom")
def test28_dicom_oblique_and_rescale(tmp_path):
    r, c = rotation_z(30)[:, 0], np.array([0, 0, -1.0])  # rows along a tilted x
    data = ramp() * 2
    write_dicom_series(tmp_path, data, spacing=(0.5, 0.75, 1.5), origin=(1, 2, 3),
                       orientation=(r, c), slope=2, intercept=-100, order=[3, 1, 0, 2])
    v = read_dicom(tmp_path)
    np.testing.assert_array_equal(v.data, data)
    normal = np.cross(r, c)
    lps = np.array([1, 2, 3]) + 5 * 0.5 * r + 4 * 0.75 * c + 3 * 1.5 * normal
    np.testing.assert_allclose(v.grid_to_object() @ [5, 4, 3, 1],
                               [-lps[0], -lps[1], lps[2], 1], atol=1e-6)


@needs("pydicom")
def test29_dicom_inconsistent_series(tmp_path):
    write_dicom_series(tmp_path / "a", ramp(), series_uid="1.2.3")
    write_dicom_series(tmp_path / "b", ramp(ny=6), series_uid="1.2.3")
    (tmp_path / "b" / "slice0000.dcm").replace(tmp_path / "a" / "slice0000.dcm")
    with pytest.raises(VolumeDataError, match=r"inconsistent DICOM series: slice0000\.dcm "
                                              r"is 6 x 6 pixels but slice0001\.dcm is 6 x 5"):
        read_volume(tmp_path / "a")
    # a missing slice: uneven spacing
    write_dicom_series(tmp_path / "c", ramp(nz=5))
    (tmp_path / "c" / "slice0002.dcm").unlink()
    with pytest.raises(VolumeDataError, match=r"not evenly spaced along one line: expected "
                                              r"a step of 1\.33333 mm, found gaps from 1 to "
                                              r"2 mm"):
        read_volume(tmp_path / "c")
    # two series in one folder
    write_dicom_series(tmp_path / "d", ramp(), series_uid="1.2.3")
    write_dicom_series(tmp_path / "d2", ramp(), series_uid="1.2.4", origin=(0, 0, 100))
    for p in (tmp_path / "d2").iterdir():
        p.replace(tmp_path / "d" / ("x" + p.name))
    with pytest.raises(VolumeDataError, match=r"holds 2 DICOM series \(1\.2\.3: 4 files, "
                                              r"1\.2\.4: 4 files\); expected one"):
        read_volume(tmp_path / "d")
    assert read_volume(tmp_path / "d" / "xslice0000.dcm").origin[2] == 100.0
    # one slice only; an empty folder
    write_dicom_series(tmp_path / "e", ramp(nz=1))
    with pytest.raises(VolumeDataError, match=r"series has 1 slice: expected at least 2"):
        read_volume(tmp_path / "e")
    (tmp_path / "f").mkdir()
    (tmp_path / "f" / "README").write_text("not dicom")
    with pytest.raises(VolumeFormatError, match=r"no DICOM image slices found among 1 files"):
        read_volume(tmp_path / "f")


@needs("pydicom")
def test30_dicom_hostile_files(tmp_path):
    paths = write_dicom_series(tmp_path, ramp())
    good = paths[1].read_bytes()
    paths[1].write_bytes(good[:-10])
    with pytest.raises(VolumeFormatError, match=r"slice0001\.dcm: truncated DICOM pixel "
                                                r"data: expected 60 bytes for 6 x 5 16-bit "
                                                r"pixels, found 50"):
        read_volume(tmp_path)
    # a compressed transfer syntax (RLE Lossless), same length UID
    uid = b"1.2.840.10008.1.2.1\x00"
    assert uid in good
    paths[1].write_bytes(good.replace(uid, b"1.2.840.10008.1.2.5\x00"))
    with pytest.raises(VolumeFormatError, match=r"transfer syntax 1\.2\.840\.10008\.1\.2\.5 "
                                                r"\(RLE Lossless\) is not supported"):
        read_volume(tmp_path)
    # Rows / Columns (US, up to 65535) claim a huge slice: refused before allocating,
    # beyond MAX_SAMPLES from the header, below it from the pixel data length
    ds = pydicom.dcmread(paths[0])
    for n, kind, message in [
            (65535, VolumeDataError, "(65535, 65535, 1) (X, Y, Z) give 4294836225 samples"),
            (30000, VolumeFormatError, "expected 1800000000 bytes for 30000 x 30000 "
                                       "16-bit pixels, found 60")]:
        ds.Rows = ds.Columns = n
        ds.save_as(paths[1])
        err, peak = peak_bytes(read_volume, tmp_path)
        assert isinstance(err, kind) and peak < SMALL, (err, peak)
        assert message in str(err)


@needs("pydicom")
def test31_dicom_missing_library(tmp_path, monkeypatch):
    write_dicom_series(tmp_path, ramp())
    hide_module(monkeypatch, "pydicom")
    with pytest.raises(MissingReaderError, match=r"reading DICOM series needs the Python "
                                                 r"package 'pydicom'.*pip install "
                                                 r"'isomitsuba\[dicom\]'"):
        read_volume(tmp_path)


# ------------------------------------------------------------------ registry
@needs("nibabel", "nrrd", "pydicom")
def test32_registry_sniffs_content(tmp_path):
    from isomitsuba.volume.den import write_den
    from isomitsuba.volume.vol import write_vol
    data = ramp(dtype=np.uint8)
    writers = {
        "npy": lambda p: np.save(open(p, "wb"), data),
        "nrrd": lambda p: nrrd.write(str(p.with_suffix(".nrrd")), data, {},
                                     index_order="C") or p.with_suffix(".nrrd").rename(p),
        "nifti": lambda p: p.write_bytes(nib.Nifti1Image(data.transpose(2, 1, 0),
                                                         np.eye(4)).to_bytes()),
        "vol": lambda p: write_vol(p, Volume(data)),
        "den": lambda p: write_den(p, data),
        "dicom": lambda p: write_dicom_series(tmp_path / "series", data)[0].rename(p),
    }
    for name, write in writers.items():
        path = tmp_path / f"{name}-file.dat"  # extension says nothing
        write(path)
        v = read_volume(path) if name != "dicom" else None
        if v is not None:
            np.testing.assert_array_equal(v.data, data, err_msg=name)
    # A DICOM slice without its series folder-mates: 1 slice, refused as such
    with pytest.raises(VolumeDataError, match=r"dicom-file\.dat: DICOM series has 1 slice: "
                                              r"expected at least 2"):
        read_volume(tmp_path / "dicom-file.dat")


@needs("nrrd")
def test33_registry_options(tmp_path):
    path = tmp_path / "a.nrrd"
    nrrd.write(str(path), ramp(), {}, index_order="C")
    with pytest.raises(VolumeFormatError, match=r"option\(s\) dims, dtype do not apply "
                                                r"to NRRD files \(dims: raw only; dtype: "
                                                r"raw only\)"):
        read_volume(path, dims=(6, 5, 4), dtype="int16")
    with pytest.raises(VolumeFormatError, match=r"unknown read_volume option\(s\) colour; "
                                                r"valid: spacing, origin, nan, byteorder, channel"):
        read_volume(path, colour=1)
    np.save(tmp_path / "a.npy", ramp())
    with pytest.raises(VolumeFormatError, match=r"channel do not apply to NumPy \.npy files "
                                                r"\(channel: NRRD, NIfTI, TIFF, MetaImage, "
                                                r"nibabel \(MGH, MINC, Analyze, PAR/REC\) "
                                                r"only\)"):
        read_volume(tmp_path / "a.npy", channel=0)
    assert read_volume(path, channel=None, shape_xyz=None).shape_xyz == (6, 5, 4)


@needs("nrrd")
def test34_registry_wrong_extension_hint(tmp_path):
    path = tmp_path / "really-nrrd.vol"
    nrrd.write(str(tmp_path / "x.nrrd"), ramp(), {}, index_order="C")
    (tmp_path / "x.nrrd").rename(path)
    with pytest.raises(VolumeFormatError, match=r"not a Mitsuba \.vol file.*\(its content "
                                                r"looks like a NRRD file: rename it\)"):
        read_volume(path)


@needs("nibabel")
def test35_registry_geometry_override_keeps_directions(tmp_path):
    path = tmp_path / "r.nii"
    nib.save(nib.Nifti1Image(ramp().transpose(2, 1, 0), nifti_affine()), str(path))
    v = read_volume(path, spacing=1, origin=(0, 0, 0))
    m = v.grid_to_object()
    np.testing.assert_allclose(np.linalg.norm(m[:3, :3], axis=0), 1, rtol=1e-12)
    np.testing.assert_allclose(m[:3, :3], nifti_affine()[:3, :3] / (0.8, 1.2, 2.5),
                               atol=1e-6)
    np.testing.assert_array_equal(m[:3, 3], 0)


@needs("nibabel", "nrrd", "pydicom")
def test36_cli_info_reads_every_format(tmp_path, capsys):
    from isomitsuba.cli import main
    nrrd.write(str(tmp_path / "a.nrrd"), ramp(), {"spacings": [1, 2, 3]}, index_order="C")
    nib.save(nib.Nifti1Image(ramp().transpose(2, 1, 0), nifti_affine()),
             str(tmp_path / "a.nii.gz"))
    write_raw(tmp_path / "a_6x5x4_int16.raw", ramp())
    write_dicom_series(tmp_path / "dicom", ramp())
    for name in ("a.nrrd", "a.nii.gz", "a_6x5x4_int16.raw", "dicom"):
        assert main(["info", str(tmp_path / name)]) == 0, name
        out = capsys.readouterr().out
        assert "6 x 5 x 4 nodes" in out and "min 0, max 345" in out, (name, out)



@needs("nibabel")
@pytest.mark.parametrize("mirror", [False, True])
def test37_shape_placed_by_the_affine(tmp_path, mirror):
    """The isosurface shape puts a rotated (or mirrored) NIfTI where its affine says,
    with normals along -grad f in world space (llvm_ad_rgb)."""
    from isomitsuba.preflight import check_llvm
    try:
        check_llvm()
    except RuntimeError as e:
        pytest.skip(str(e))
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import shape

    # f = 10 i: the surface f = 25 is the plane i = 2.5 of the grid
    field = np.broadcast_to(10.0 * np.arange(6), (4, 5, 6)).astype(np.float32)
    affine = nifti_affine() @ (np.diag([1.0, -1, 1, 1]) if mirror else np.eye(4))
    path = tmp_path / "plane.nii"
    nib.save(nib.Nifti1Image(field.transpose(2, 1, 0), affine), str(path))
    iso = shape.IsoSurface({"filename": str(path), "iso": 25.0})
    a = iso.volume.grid_to_object()  # the float32-rounded header affine
    corners = np.array([[x, y, z, 1] for x in (0, 5) for y in (0, 4) for z in (0, 3)])
    world = corners @ a.T
    bb = iso.bbox()
    np.testing.assert_allclose(np.array(bb.min), world[:, :3].min(axis=0), atol=1e-4)
    np.testing.assert_allclose(np.array(bb.max), world[:, :3].max(axis=0), atol=1e-4)
    # A ray along the grid's (rotated) x axis meets the plane at grid x = 2.5
    d = a[:3, 0] / np.linalg.norm(a[:3, 0])
    o = (a @ [-3.0, 2.0, 1.5, 1.0])[:3]
    ray = mi.Ray3f(mi.Point3f(*map(float, o)), mi.Vector3f(*map(float, d)))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    hit = np.array(si.p, dtype=np.float64).reshape(-1)
    np.testing.assert_allclose(hit, (a @ [2.5, 2.0, 1.5, 1.0])[:3], atol=1e-3)
    grad = np.linalg.inv(a[:3, :3]).T @ [10.0, 0, 0]  # world gradient of f
    n = np.array(si.n, dtype=np.float64).reshape(-1)
    np.testing.assert_allclose(n, -grad / np.linalg.norm(grad), atol=1e-5)
