"""VolPack ``.den`` files: 8-bit densities behind a 62-byte header.

Layout (after ``denfile.c`` in the VolPack examples), all integers in the file's own
byte order, which the magic number tells:

=========  ===========================================================
offset     field
=========  ===========================================================
0          ``short map_version`` = 1 (reads as 0x0100 in the other order)
2          ``short orig_min[3], orig_max[3], orig_len[3]``
20         ``short extr_min[3], extr_max[3], extr_len[3]``
38         ``short map_min[3], map_max[3], map_len[3]``  (``map_len`` = X, Y, Z)
56         ``short map_warps``
58         ``int32 map_length`` = product of ``map_len``
62         ``map_length`` bytes of ``uint8`` data, x fastest, then y, then z
=========  ===========================================================

The file carries no geometry: volumes read from it have spacing 1 and origin 0.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import make_volume, map_samples
from .volume import Volume, check_fits

HEADER_SIZE = 62
MAGIC = 1
# map_version, 27 shorts (orig/extr/map min, max, len), map_warps, map_length.
_FIELDS = "h27hhi"


def _byteorder(path, head: bytes) -> str:
    """Return the struct byte-order prefix the magic number announces."""
    for order in "<>":  # little-endian first: the common case, brainsmall.den included
        if struct.unpack(order + "h", head[:2])[0] == MAGIC:
            return order
    raise VolumeFormatError(
        f"{path}: not a VolPack .den file: expected map_version 1 (bytes 01 00 or "
        f"00 01), found bytes {head[:2].hex(' ')}")


def read_den(path: str | os.PathLike, *, nan=None) -> Volume:
    """Read a VolPack ``.den`` file (either byte order) into a :class:`Volume`.

    The header is checked in full before any data is allocated: magic number,
    ``map_len >= 1`` on every axis, ``map_length == prod(map_len)``, and a file size
    of exactly ``62 + map_length`` bytes (truncated files and trailing bytes are both
    refused). Data come back as uint8 in (Z, Y, X) order (memory-mapped), spacing 1,
    origin 0.
    """
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # ---------------- Header
        if size == 0:
            raise VolumeFormatError(
                f"{path}: empty file; expected a {HEADER_SIZE}-byte .den header")
        head = f.read(HEADER_SIZE)
        if len(head) >= 2:  # a wrong magic says more than a short header
            order = _byteorder(path, head)
        if len(head) < HEADER_SIZE:
            raise VolumeFormatError(
                f"{path}: truncated .den header: expected {HEADER_SIZE} bytes, found "
                f"{len(head)}")
        fields = struct.unpack(order + _FIELDS, head)
        map_len = fields[25:28]  # X, Y, Z
        map_length = fields[29]

        # ---------------- Consistency, before allocating
        if min(map_len) < 1:
            raise VolumeFormatError(
                f"{path}: invalid .den header: map_len (X, Y, Z) must be >= 1 on every "
                f"axis, found {map_len}")
        expected_length = int(np.prod(map_len, dtype=np.int64))
        if map_length != expected_length:
            raise VolumeFormatError(
                f"{path}: inconsistent .den header: map_length is {map_length} but "
                f"map_len {map_len} gives {expected_length} samples")
        expected_size = HEADER_SIZE + map_length
        if size < expected_size:
            raise VolumeFormatError(
                f"{path}: truncated .den file: expected {expected_size} bytes "
                f"({HEADER_SIZE} header + {map_length} data), found {size}")
        if size > expected_size:
            raise VolumeFormatError(
                f"{path}: .den file has {size - expected_size} trailing bytes: expected "
                f"{expected_size} bytes ({HEADER_SIZE} header + {map_length} data), "
                f"found {size}")
        check_fits(map_length, 1, f"{path}: .den dimensions")

    # ---------------- Data: x fastest, so (Z, Y, X) is the file's layout, mapped
    nx, ny, nz = map_len
    data = map_samples(path, np.uint8, map_length, HEADER_SIZE, (nz, ny, nx))
    return make_volume(path, data, nan=nan)


def write_den(path: str | os.PathLike, data, byteorder: str = "<") -> None:
    """Write ``data`` (3-D, (Z, Y, X) order, values 0..255) as a VolPack ``.den`` file.

    The header is filled as ``denfile.c`` does (orig = extr = map, mins 0, no warps).
    ``byteorder`` is ``'<'`` (little-endian) or ``'>'`` (big-endian).
    """
    if byteorder not in ("<", ">"):
        raise ValueError(f"byteorder must be '<' or '>', got {byteorder!r}")
    arr = np.asarray(data)
    if arr.ndim != 3:
        raise VolumeDataError(
            f".den data must be a 3-D array in (Z, Y, X) order, got shape {arr.shape}")
    nz, ny, nx = arr.shape
    dims = (nx, ny, nz)
    if not all(1 <= n <= 32767 for n in dims):  # map_len is a signed short
        raise VolumeDataError(f".den dimensions (X, Y, Z) must be 1..32767, got {dims}")
    if arr.dtype != np.uint8 and not (np.issubdtype(arr.dtype, np.integer)
                                      and arr.min() >= 0 and arr.max() <= 255):
        found = (f" with range [{arr.min()}, {arr.max()}]"
                 if np.issubdtype(arr.dtype, np.number) else "")
        raise VolumeDataError(
            f".den data must be uint8 (or integers in 0..255), got dtype {arr.dtype}{found}")
    hi = tuple(n - 1 for n in dims)
    block = (0, 0, 0) + hi + dims  # min, max, len: same for orig, extr and map
    head = struct.pack(byteorder + _FIELDS, MAGIC, *(block * 3), 0, nx * ny * nz)
    with open(path, "wb") as f:
        f.write(head)
        f.write(np.ascontiguousarray(arr, dtype=np.uint8).tobytes())
