"""Mitsuba 3 grid-volume ``.vol`` files (the format of ``gridvolume``'s ``filename``).

Layout, little-endian, 48-byte header:

=========  ===========================================================
offset     field
=========  ===========================================================
0          ``b'VOL'`` then version byte ``3``
4          ``int32 encoding``: 1 = float32 (the only one Mitsuba 3 reads)
8          ``int32 xres, yres, zres``
20         ``int32 channels`` (isomitsuba needs 1: a scalar field)
24         ``float32 xmin, ymin, zmin, xmax, ymax, zmax`` (bounding box)
48         ``xres * yres * zres * channels`` float32, x fastest, then y, then z
=========  ===========================================================

Geometry convention -- read this before mixing with Mitsuba's ``gridvolume``:
Mitsuba treats the grid as **cell-centred** (sample i at ``min + (i + 1/2) / n *
(max - min)``). isomitsuba's samples are **node-centred**, so this module maps the
bounding box onto the *nodes*: node 0 at ``bbox.min``, node ``n - 1`` at ``bbox.max``,
i.e. ``origin = bbox.min`` and ``spacing = (max - min) / (n - 1)`` per axis (spacing 1
where ``max == min``). The same file therefore sits up to half a cell differently here
than under ``gridvolume``; :func:`write_vol` writes the box that this reader inverts.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import make_volume, map_samples
from .volume import Volume, check_fits

HEADER_SIZE = 48
MAGIC = b"VOL"
VERSION = 3
FLOAT32 = 1
# Encodings of the Mitsuba 0.6 format, named in error messages.
_ENCODINGS = {1: "float32", 2: "float16", 3: "uint8", 4: "quantized directions"}
_HEADER = "<3sBiiiii6f"


def _spacing_origin(path, bbox, shape_xyz):
    """Node-centred geometry from a bbox: node 0 at min, node n-1 at max."""
    lo, hi = np.asarray(bbox[:3], np.float64), np.asarray(bbox[3:], np.float64)
    if not (np.all(np.isfinite(bbox)) and np.all(hi >= lo)):
        raise VolumeFormatError(
            f"{path}: invalid .vol bounding box: expected finite min <= max, found "
            f"min {tuple(lo.tolist())}, max {tuple(hi.tolist())}")
    spacing = []
    for a, b, n in zip(lo, hi, shape_xyz):
        spacing.append((b - a) / (n - 1) if b > a and n > 1 else 1.0)
    return tuple(spacing), tuple(lo.tolist())


def read_vol(path: str | os.PathLike, *, nan=None) -> Volume:
    """Read a single-channel float32 Mitsuba ``.vol`` file into a :class:`Volume`.

    The header is checked in full (magic, version 3, encoding 1, positive
    resolution, one channel, file size exactly header + data) before any data is
    allocated. Geometry follows the node-centred mapping in the module docstring.
    """
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # ---------------- Header
        if size == 0:
            raise VolumeFormatError(
                f"{path}: empty file; expected a {HEADER_SIZE}-byte .vol header")
        head = f.read(HEADER_SIZE)
        if head[:3] != MAGIC:
            raise VolumeFormatError(
                f"{path}: not a Mitsuba .vol file: expected magic b'VOL', found "
                f"{head[:3]!r}")
        if len(head) < HEADER_SIZE:
            raise VolumeFormatError(
                f"{path}: truncated .vol header: expected {HEADER_SIZE} bytes, found "
                f"{len(head)}")
        _, version, encoding, nx, ny, nz, channels, *bbox = struct.unpack(_HEADER, head)
        if version != VERSION:
            raise VolumeFormatError(
                f"{path}: unsupported .vol version: expected {VERSION}, found {version}")
        if encoding != FLOAT32:
            name = _ENCODINGS.get(encoding, "unknown")
            raise VolumeFormatError(
                f"{path}: unsupported .vol encoding {encoding} ({name}); supported: "
                f"{FLOAT32} ({_ENCODINGS[FLOAT32]})")
        if min(nx, ny, nz) < 1:
            raise VolumeFormatError(
                f"{path}: invalid .vol resolution: expected positive (X, Y, Z), found "
                f"{(nx, ny, nz)}")
        if channels != 1:
            raise VolumeFormatError(
                f"{path}: .vol file has {channels} channels; isomitsuba needs 1 (a "
                f"scalar field): extract the channel to iso-surface first")

        # ---------------- Size, before allocating (Python ints: no overflow)
        count = nx * ny * nz
        expected, found = 4 * count, size - HEADER_SIZE
        if found < expected:
            raise VolumeFormatError(
                f"{path}: truncated .vol file: expected {expected} data bytes for "
                f"{(nx, ny, nz)} float32 samples, found {found}")
        if found > expected:
            raise VolumeFormatError(
                f"{path}: .vol file has {found - expected} bytes of extra data: expected "
                f"{expected} data bytes for {(nx, ny, nz)} float32 samples, found {found}")
        check_fits(count, 4, f"{path}: .vol dimensions {(nx, ny, nz)}")
        spacing, origin = _spacing_origin(path, bbox, (nx, ny, nz))

    # ---------------- Data: x fastest, so (Z, Y, X) is the file's layout, mapped
    data = map_samples(path, "<f4", count, HEADER_SIZE, (nz, ny, nx))
    return make_volume(path, data, spacing=spacing, origin=origin, nan=nan)


def write_vol(path: str | os.PathLike, volume: Volume) -> None:
    """Write ``volume`` as a single-channel float32 Mitsuba ``.vol`` file.

    The bbox is ``[origin, origin + (n - 1) * spacing]``, which :func:`read_vol`
    maps back onto the nodes: data round-trip exactly, geometry up to float32
    rounding of the stored bbox (exactly, for float32-representable values).
    """
    nx, ny, nz = volume.shape_xyz
    lo = np.asarray(volume.origin, np.float64)
    hi = lo + np.asarray(volume.extent, np.float64)
    head = struct.pack(_HEADER, MAGIC, VERSION, FLOAT32, nx, ny, nz, 1, *lo, *hi)
    with open(path, "wb") as f:
        f.write(head)
        f.write(volume.data.astype("<f4", copy=False).tobytes())
