"""Tests of the Volume type and the volume file readers (numpy only, no Mitsuba).

Fixtures are written into ``tmp_path`` with the modules' own writers, then broken
byte by byte where a test needs a malformed file. Every error test checks that the
message names what was expected and what was found.
"""

import pickle
import struct
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.errors import ParameterError, VolumeDataError, VolumeFormatError
from isomitsuba.volume import READERS, Volume, read_volume
from isomitsuba.volume.den import read_den, write_den
from isomitsuba.volume.npy import read_npy
from isomitsuba.volume.vol import read_vol, write_vol

BRAIN = Path("/usr/share/doc/libvolpack1-dev/examples/brainsmall.den")

# .den header offsets (see den.py): map_len[3] at 50, map_length at 58.
DEN_MAP_LEN, DEN_MAP_LENGTH = 50, 58
# .vol header offsets (see vol.py): version 3, encoding 4, res 8, channels 20, bbox 24.
VOL_VERSION, VOL_ENCODING, VOL_RES, VOL_CHANNELS, VOL_BBOX = 3, 4, 8, 20, 24


def ramp(nz=4, ny=5, nx=6, dtype=np.uint8):
    """A (Z, Y, X) array whose value tells its index: 100 z + 10 y + x (mod 256 for uint8)."""
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    v = 100 * k + 10 * j + i
    return (v % 256 if dtype == np.uint8 else v).astype(dtype)


def patch(path, offset, fmt, *values):
    """Overwrite ``struct.pack(fmt, *values)`` at ``offset`` in ``path``."""
    raw = bytearray(path.read_bytes())
    packed = struct.pack(fmt, *values)
    raw[offset:offset + len(packed)] = packed
    path.write_bytes(bytes(raw))


def write_raw_vol(path, data_zyx, bbox=(0, 0, 0, 1, 1, 1), channels=1, encoding=1,
                  version=3, magic=b"VOL"):
    """Write a .vol file by hand (independent of write_vol)."""
    nz, ny, nx = data_zyx.shape[:3]
    head = struct.pack("<3sBiiiii6f", magic, version, encoding, nx, ny, nz, channels, *bbox)
    path.write_bytes(head + np.asarray(data_zyx, "<f4").tobytes())


# ------------------------------------------------------------------ Volume type
def test01_volume_conventions():
    v = Volume(ramp(dtype=np.int32), spacing=(0.5, 1, 2), origin=(1, 2, 3))
    assert v.data.dtype == np.float32 and v.data.flags.c_contiguous
    assert not v.data.flags.writeable
    assert v.shape_xyz == (6, 5, 4) and v.cells_xyz == (5, 4, 3)
    assert v.extent == (2.5, 4.0, 6.0)
    assert v.data[3, 2, 1] == 321  # data[k, j, i] is node (x=i, y=j, z=k)
    assert Volume(ramp(), spacing=2).spacing == (2.0, 2.0, 2.0)


def test02_volume_not_3d():
    with pytest.raises(VolumeDataError, match=r"3-D array in \(Z, Y, X\).*got 2-D "
                                              r"with shape \(4, 4\)"):
        Volume(np.zeros((4, 4)))


@pytest.mark.parametrize("shape", [(1, 4, 4), (4, 1, 4), (4, 4, 1)])
def test03_volume_too_few_samples(shape):
    with pytest.raises(VolumeDataError, match=r"at least 2 samples along every axis.*got "
                                              r"shape \(Z, Y, X\) = " + re_tuple(shape)):
        Volume(np.zeros(shape))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test04_volume_non_finite(bad):
    data = np.zeros((2, 3, 4))
    data[1, 2, 3] = bad
    with pytest.raises(VolumeDataError, match=r"1 NaN/inf samples \(first at x=3, y=2, "
                                              r"z=1: -?(nan|inf)\)"):
        Volume(data)


@pytest.mark.parametrize("spacing, pattern", [
    (0, r"spacing must be positive and finite, got \(0\.0, 0\.0, 0\.0\)"),
    ((1, -1, 1), r"spacing must be positive and finite, got \(1\.0, -1\.0, 1\.0\)"),
    ((1, np.nan, 1), r"spacing must be positive and finite, got \(1\.0, nan, 1\.0\)"),
    ((1, 2), r"spacing must be a scalar or 3 values \(X, Y, Z\), got \(1, 2\)"),
])
def test05_volume_bad_spacing(spacing, pattern):
    with pytest.raises(VolumeDataError, match=pattern):
        Volume(np.zeros((2, 2, 2)), spacing=spacing)
    with pytest.raises(VolumeDataError, match=r"origin must be finite, got \(0\.0, inf"):
        Volume(np.zeros((2, 2, 2)), origin=(0, np.inf, 0))


@pytest.mark.parametrize("iso", [0.0, 1.0, -1.0, 5.0, np.nan])
def test06_volume_iso_outside_range(iso):
    v = Volume(np.linspace(0, 1, 8).reshape(2, 2, 2))
    assert v.check_iso(0.5) == 0.5
    with pytest.raises(ParameterError, match=rf"iso-value {iso} must lie strictly within "
                                             r"the volume's data range \(0\.0, 1\.0\)"):
        v.check_iso(iso)


def re_tuple(t):
    """Regex matching ``str(t)`` literally."""
    return str(tuple(t)).replace("(", r"\(").replace(")", r"\)")


# ------------------------------------------------------------------ .den
@pytest.mark.parametrize("order, magic", [("<", b"\x01\x00"), (">", b"\x00\x01")])
def test07_den_good_both_byte_orders(tmp_path, order, magic):
    path = tmp_path / "ramp.den"
    write_den(path, ramp(), byteorder=order)
    raw = path.read_bytes()
    assert raw[:2] == magic and len(raw) == 62 + 4 * 5 * 6
    v = read_den(path)
    assert v.data.shape == (4, 5, 6) and v.data.dtype == np.uint8  # kept as read
    np.testing.assert_array_equal(v.data, ramp())
    assert v.spacing == (1.0, 1.0, 1.0) and v.origin == (0.0, 0.0, 0.0)


def test08_den_brainsmall():
    if not BRAIN.is_file():
        pytest.skip(f"{BRAIN} not installed (Debian package libvolpack1-dev)")
    v = read_den(BRAIN)
    assert v.data.shape == (84, 128, 128) and v.shape_xyz == (128, 128, 84)
    raw = np.frombuffer(BRAIN.read_bytes(), np.uint8, offset=62)
    # x fastest: byte 1 is x=1, byte 128 is y=1, byte 128*128 is z=1.
    assert v.data[0, 0, 1] == raw[1] and v.data[0, 1, 0] == raw[128]
    assert v.data[1, 0, 0] == raw[128 * 128]
    np.testing.assert_array_equal(v.data.ravel(), raw)
    assert 0 <= v.value_range[0] < v.value_range[1] <= 255


@pytest.mark.parametrize("order", ["<", ">"])
def test09_den_truncated(tmp_path, order):
    path = tmp_path / "t.den"
    write_den(path, ramp(), byteorder=order)
    path.write_bytes(path.read_bytes()[:-1])
    with pytest.raises(VolumeFormatError, match=r"truncated \.den file: expected 182 "
                                                r"bytes \(62 header \+ 120 data\), found 181"):
        read_den(path)
    # An absurd (but consistent) header is refused from the file size, before allocating.
    patch(path, DEN_MAP_LEN, order + "3h", 1000, 1000, 1000)
    patch(path, DEN_MAP_LENGTH, order + "i", 10**9)
    with pytest.raises(VolumeFormatError, match=r"expected 1000000062 bytes .*found 181"):
        read_den(path)
    path.write_bytes(path.read_bytes()[:10])
    with pytest.raises(VolumeFormatError, match=r"truncated \.den header: expected 62 "
                                                r"bytes, found 10"):
        read_den(path)


@pytest.mark.parametrize("order", ["<", ">"])
def test10_den_inconsistent_header(tmp_path, order):
    path = tmp_path / "i.den"
    write_den(path, ramp(), byteorder=order)
    patch(path, DEN_MAP_LENGTH, order + "i", 119)
    with pytest.raises(VolumeFormatError, match=r"inconsistent \.den header: map_length "
                                                r"is 119 but map_len \(6, 5, 4\) gives 120"):
        read_den(path)


def test11_den_trailing_bytes(tmp_path):
    path = tmp_path / "x.den"
    write_den(path, ramp())
    path.write_bytes(path.read_bytes() + b"\0\0\0")
    with pytest.raises(VolumeFormatError, match=r"3 trailing bytes: expected 182 bytes "
                                                r"\(62 header \+ 120 data\), found 185"):
        read_den(path)


def test12_den_bad_magic(tmp_path):
    path = tmp_path / "m.den"
    write_den(path, ramp())
    patch(path, 0, "<h", 2)
    with pytest.raises(VolumeFormatError, match=r"not a VolPack \.den file: expected "
                                                r"map_version 1 .*found bytes 02 00"):
        read_den(path)


def test13_den_empty_file(tmp_path):
    path = tmp_path / "e.den"
    path.write_bytes(b"")
    with pytest.raises(VolumeFormatError, match=r"empty file; expected a 62-byte \.den "
                                                r"header"):
        read_den(path)


def test14_den_degenerate_dims(tmp_path):
    path = tmp_path / "d.den"
    write_den(path, ramp(nz=1))  # valid .den, but one sample along z: no cell
    with pytest.raises(VolumeDataError, match=r"d\.den: volume needs at least 2 samples"):
        read_den(path)
    patch(path, DEN_MAP_LEN, "<3h", 6, 0, 1)
    with pytest.raises(VolumeFormatError, match=r"map_len \(X, Y, Z\) must be >= 1 on "
                                                r"every axis, found \(6, 0, 1\)"):
        read_den(path)
    with pytest.raises(VolumeDataError, match=r"uint8 \(or integers in 0\.\.255\), got "
                                              r"dtype int64 with range \[0, 350\]"):
        write_den(path, np.arange(8, dtype=np.int64).reshape(2, 2, 2) * 50)


# ------------------------------------------------------------------ .vol
def test15_vol_round_trip(tmp_path):
    path = tmp_path / "r.vol"
    v = Volume(ramp(dtype=np.float32) * 0.25 - 3, spacing=(0.5, 2, 0.25), origin=(-1, 2, 3.25))
    write_vol(path, v)
    w = read_vol(path)
    np.testing.assert_array_equal(w.data, v.data)
    assert w.spacing == v.spacing and w.origin == v.origin
    # Geometry not representable in float32 survives up to float32 rounding.
    v = Volume(ramp(), spacing=0.1, origin=(0.3, 0, 0))
    write_vol(path, v)
    w = read_vol(path)
    np.testing.assert_allclose(w.spacing, v.spacing, rtol=1e-6)
    np.testing.assert_allclose(w.origin, v.origin, rtol=1e-6)


def test16_vol_node_centred_bbox(tmp_path):
    path = tmp_path / "n.vol"
    data = ramp(nz=4, ny=5, nx=3, dtype=np.float32)
    write_raw_vol(path, data, bbox=(1, 0, -1, 2, 2, 2))
    v = read_vol(path)
    np.testing.assert_array_equal(v.data, data)  # x fastest on disk, as in (Z, Y, X)
    # node 0 at bbox.min, node n-1 at bbox.max
    assert v.origin == (1.0, 0.0, -1.0) and v.spacing == (0.5, 0.5, 1.0)
    write_raw_vol(path, data, bbox=(1, 0, 0, 1, 2, 3))  # flat box along x: spacing 1
    assert read_vol(path).spacing == (1.0, 0.5, 1.0)
    write_raw_vol(path, data, bbox=(1, 0, 0, 0, 2, 3))
    with pytest.raises(VolumeFormatError, match=r"expected finite min <= max, found min "
                                                r"\(1\.0, 0\.0, 0\.0\), max \(0\.0, 2\.0"):
        read_vol(path)


def test17_vol_wrong_magic(tmp_path):
    path = tmp_path / "m.vol"
    write_raw_vol(path, ramp(dtype=np.float32), magic=b"VOX")
    with pytest.raises(VolumeFormatError, match=r"not a Mitsuba \.vol file: expected magic "
                                                r"b'VOL', found b'VOX'"):
        read_vol(path)
    path.write_bytes(b"")
    with pytest.raises(VolumeFormatError, match=r"empty file; expected a 48-byte"):
        read_vol(path)
    path.write_bytes(b"VOL\x03\x01\x00")
    with pytest.raises(VolumeFormatError, match=r"truncated \.vol header: expected 48 "
                                                r"bytes, found 6"):
        read_vol(path)


def test18_vol_wrong_version(tmp_path):
    path = tmp_path / "v.vol"
    write_raw_vol(path, ramp(dtype=np.float32), version=2)
    with pytest.raises(VolumeFormatError, match=r"unsupported \.vol version: expected 3, "
                                                r"found 2"):
        read_vol(path)


@pytest.mark.parametrize("encoding, name", [(2, "float16"), (3, "uint8"), (7, "unknown")])
def test19_vol_non_float_encoding(tmp_path, encoding, name):
    path = tmp_path / "e.vol"
    write_raw_vol(path, ramp(dtype=np.float32), encoding=encoding)
    with pytest.raises(VolumeFormatError, match=rf"unsupported \.vol encoding {encoding} "
                                                rf"\({name}\); supported: 1 \(float32\)"):
        read_vol(path)


def test20_vol_multi_channel(tmp_path):
    path = tmp_path / "c.vol"
    write_raw_vol(path, np.zeros((4, 5, 6, 3)), channels=3)
    with pytest.raises(VolumeFormatError, match=r"has 3 channels; isomitsuba needs 1"):
        read_vol(path)


def test21_vol_truncated_or_extra(tmp_path):
    path = tmp_path / "t.vol"
    write_vol(path, Volume(ramp()))
    good = path.read_bytes()
    path.write_bytes(good[:-4])
    with pytest.raises(VolumeFormatError, match=r"truncated \.vol file: expected 480 data "
                                                r"bytes for \(6, 5, 4\) float32 samples, "
                                                r"found 476"):
        read_vol(path)
    path.write_bytes(good + b"\0" * 8)
    with pytest.raises(VolumeFormatError, match=r"8 bytes of extra data: expected 480 "
                                                r"data bytes .*found 488"):
        read_vol(path)
    # An absurd resolution is refused from the file size, before allocating.
    path.write_bytes(good)
    patch(path, VOL_RES, "<3i", 100000, 100000, 100000)
    with pytest.raises(VolumeFormatError, match=r"truncated \.vol file: expected "
                                                r"4000000000000000 data bytes"):
        read_vol(path)


def test22_vol_bad_resolution(tmp_path):
    path = tmp_path / "z.vol"
    write_vol(path, Volume(ramp()))
    patch(path, VOL_RES, "<3i", 6, 0, 4)
    with pytest.raises(VolumeFormatError, match=r"invalid \.vol resolution: expected "
                                                r"positive \(X, Y, Z\), found \(6, 0, 4\)"):
        read_vol(path)


# ------------------------------------------------------------------ .npy
def test23_npy_good(tmp_path):
    path = tmp_path / "g.npy"
    np.save(path, ramp().astype(np.float64))
    v = read_npy(path)
    np.testing.assert_array_equal(v.data, ramp())
    assert v.data.dtype == np.float32
    assert v.spacing == (1.0, 1.0, 1.0) and v.origin == (0.0, 0.0, 0.0)
    v = read_npy(path, spacing=(1, 2, 3), origin=(4, 5, 6))
    assert v.spacing == (1.0, 2.0, 3.0) and v.origin == (4.0, 5.0, 6.0)
    np.save(path, np.asfortranarray(ramp()))  # Fortran order: same logical (Z, Y, X)
    np.testing.assert_array_equal(read_npy(path).data, ramp())


def test24_npy_not_3d(tmp_path):
    path = tmp_path / "2d.npy"
    np.save(path, np.zeros((4, 4)))
    with pytest.raises(VolumeDataError, match=r"expected a 3-D array in \(Z, Y, X\) order, "
                                              r"found 2-D with shape \(4, 4\)"):
        read_npy(path)


class _Trap:
    """Unpickling this would create a file: proof that the reader executed a pickle."""

    def __init__(self, flag):
        self.flag = str(flag)

    def __reduce__(self):
        return (Path.touch, (Path(self.flag),))


def test25_npy_object_or_pickle_refused(tmp_path):
    flag = tmp_path / "pwned"
    path = tmp_path / "o.npy"
    np.save(path, np.array([[[_Trap(flag)]]], dtype=object), allow_pickle=True)
    with pytest.raises(VolumeFormatError, match=r"holds Python objects \(dtype object\); "
                                                r"isomitsuba never unpickles: expected a "
                                                r"numeric array"):
        read_npy(path)
    with open(path, "wb") as f:  # a bare pickle behind a .npy name
        pickle.dump(_Trap(flag), f)
    with pytest.raises(VolumeFormatError, match=r"not a \.npy file: expected magic "
                                                r"b'\\x93NUMPY', found b'\\x80"):
        read_npy(path)
    assert not flag.exists()


def test26_npy_corrupt(tmp_path):
    path = tmp_path / "c.npy"
    path.write_bytes(b"")
    with pytest.raises(VolumeFormatError, match=r"empty file; expected a \.npy header"):
        read_npy(path)
    path.write_bytes(b"hello, this is not numpy")
    with pytest.raises(VolumeFormatError, match=r"c\.npy: not a \.npy file: expected magic "
                                                r"b'\\x93NUMPY', found b'hello,'"):
        read_npy(path)
    np.save(path, ramp())
    good = path.read_bytes()
    path.write_bytes(good[:20])
    with pytest.raises(VolumeFormatError, match=r"c\.npy: malformed \.npy header: .*"
                                                r"expected \d+ bytes got \d+"):
        read_npy(path)
    path.write_bytes(good[:-1])
    with pytest.raises(VolumeFormatError, match=r"truncated \.npy file: expected 248 bytes "
                                                r"for shape \(4, 5, 6\) uint8, found 247"):
        read_npy(path)
    np.save(path, ramp().astype(np.complex64))
    with pytest.raises(VolumeFormatError, match=r"unsupported \.npy dtype complex64: "
                                                r"expected bool, integer or float"):
        read_npy(path)


def test27_npy_absurd_shape_refused_from_header(tmp_path):
    path = tmp_path / "big.npy"
    np.save(path, ramp())
    raw = path.read_bytes()
    n = len(raw[:128])  # keep the header length: pad the new shape into the spaces
    head = raw[:128].replace(b"(4, 5, 6), }", b"(100000, 100000, 100000), }")
    head = head[:n - 1].rstrip(b" ").ljust(n - 1) + b"\n"
    path.write_bytes(head + raw[128:])
    with pytest.raises(VolumeDataError, match=r"\.npy shape \(100000, 100000, 100000\) "
                                              r"give 1000000000000000 samples, more than "
                                              r"fit in memory"):
        read_npy(path)


# ------------------------------------------------------------------ registry
def test28_registry_dispatch(tmp_path):
    assert {".den", ".vol", ".npy"} <= set(READERS)
    write_den(tmp_path / "a.DEN", ramp())
    write_vol(tmp_path / "a.Vol", Volume(ramp(), spacing=2, origin=(1, 1, 1)))
    np.save(tmp_path / "a.npy", ramp())
    for name in ("a.DEN", "a.Vol", "a.npy"):
        np.testing.assert_array_equal(read_volume(tmp_path / name).data, ramp())
    assert read_volume(str(tmp_path / "a.Vol")).spacing == (2.0, 2.0, 2.0)


def test29_registry_unknown_extension(tmp_path):
    path = tmp_path / "a.xyz"
    path.write_bytes(b"\0" * 8)
    with pytest.raises(VolumeFormatError, match=r"a\.xyz: unknown volume file extension "
                                                r"'\.xyz' and unrecognised content; "
                                                r"supported: \.dcm, \.den, .*\.vol"):
        read_volume(path)
    (tmp_path / "noext").write_bytes(b"hello")
    with pytest.raises(VolumeFormatError, match=r"extension \(none\) and unrecognised"):
        read_volume(tmp_path / "noext")
    with pytest.raises(FileNotFoundError, match=r"volume file not found: '.*nothere'"):
        read_volume(tmp_path / "nothere")


def test30_registry_missing_file(tmp_path):
    path = tmp_path / "missing.den"
    with pytest.raises(FileNotFoundError, match=r"volume file not found: '.*missing\.den'"):
        read_volume(path)


def test31_registry_spacing_origin_override(tmp_path):
    path = tmp_path / "o.vol"
    write_vol(path, Volume(ramp(), spacing=2, origin=(1, 2, 3)))
    v = read_volume(path, spacing=(0.5, 0.5, 1))
    assert v.spacing == (0.5, 0.5, 1.0) and v.origin == (1.0, 2.0, 3.0)
    v = read_volume(path, origin=0)
    assert v.spacing == (2.0, 2.0, 2.0) and v.origin == (0.0, 0.0, 0.0)
    with pytest.raises(VolumeDataError, match=r"spacing must be positive and finite, got "
                                              r"\(-1\.0, -1\.0, -1\.0\)"):
        read_volume(path, spacing=-1)
