"""MetaImage (ITK): ``.mha`` (header and data in one file) or a ``.mhd`` header with
its data file. A small parser of its own, no library.

Why not SimpleITK: it reads valid files well (the tests compare with it), but the
fuzz tests crashed the whole process with a segmentation fault inside ITK on a
mutated ``.mhd`` header, and a reader must refuse hostile files, not crash. The
format is a short text header, so it is parsed here with the checks every reader
makes (size before allocation, bounded decompression).

Header: ``Key = Value`` lines up to ``ElementDataFile``, which ends it. Read:
``NDims`` (3), ``DimSize`` (X, Y, Z), ``ElementType`` (``MET_UCHAR`` ... ``MET_DOUBLE``),
``ElementNumberOfChannels`` (several need ``channel``), ``ElementSpacing`` (or
``ElementSize``), ``Offset`` (or ``Origin`` / ``Position``), ``TransformMatrix`` (or
``Rotation`` / ``Orientation``: row ``i`` is the direction of grid axis ``i``, as ITK
reads it), ``BinaryDataByteOrderMSB`` / ``ElementByteOrderMSB``, ``CompressedData``
(zlib), ``HeaderSize`` (bytes to skip in a separate data file; ``-1``: the data are
its last bytes) and ``ElementDataFile`` (``LOCAL``, or a file name relative to the
header). Refused: ASCII data (``BinaryData = False``), ``LIST`` and file-name patterns
(one file per slice), other dimensions than 3 (a fourth axis of size 1 is dropped).

Samples are stored x fastest, then y, then z (channels fastest of all), so the data
reshape to (Z, Y, X) directly. Geometry: ITK's physical space is LPS millimetres; the
grid -> LPS affine has columns ``direction_i * spacing_i`` and translation ``Offset``,
converted to **RAS+** (x and y negated), the frame of the other medical readers.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import (channel_index, check_samples, check_size, decompress, make_volume,
                      no_channels, regular_file_size)
from .volume import Volume

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
# The header is read no further than this many bytes
MAX_HEADER = 1 << 16
# MetaIO's element types and their sizes (MET_LONG is 4 bytes in MetaIO's tables)
TYPES = {"MET_CHAR": "i1", "MET_UCHAR": "u1", "MET_SHORT": "i2", "MET_USHORT": "u2",
         "MET_INT": "i4", "MET_UINT": "u4", "MET_LONG": "i4", "MET_ULONG": "u4",
         "MET_LONG_LONG": "i8", "MET_ULONG_LONG": "u8", "MET_FLOAT": "f4",
         "MET_DOUBLE": "f8"}
_ALIASES = {"elementsize": "elementspacing", "origin": "offset", "position": "offset",
            "rotation": "transformmatrix", "orientation": "transformmatrix",
            "elementbyteordermsb": "binarydatabyteordermsb"}


def sniff(head: bytes) -> bool:
    """Whether ``head`` starts a MetaImage header."""
    start = head.lstrip()[:16].lower()
    return start.startswith((b"objecttype", b"ndims"))


def _header(path, blob: bytes) -> tuple[dict[str, str], int]:
    """``{key (lower case, aliases resolved): value}`` and the offset of the data."""
    fields, pos = {}, 0
    while True:
        end = blob.find(b"\n", pos)
        line = blob[pos:] if end < 0 else blob[pos:end]
        pos = len(blob) if end < 0 else end + 1
        text = line.decode("latin-1").strip()
        if text:
            key, sep, value = text.partition("=")
            if not sep:
                raise VolumeFormatError(
                    f"{path}: malformed MetaImage header line {text[:60]!r}: expected "
                    f"'Key = Value'")
            key = key.strip().lower()
            fields[_ALIASES.get(key, key)] = value.strip()
            if key == "elementdatafile":
                return fields, pos
        if end < 0 or pos >= MAX_HEADER:
            raise VolumeFormatError(
                f"{path}: MetaImage header without ElementDataFile in its first "
                f"{min(len(blob), MAX_HEADER)} bytes: expected it to end the header")


# Header keys as MetaIO spells them, for messages
_NAMES = {k.lower(): k for k in ("NDims", "DimSize", "ElementNumberOfChannels",
                                 "ElementSpacing", "Offset", "TransformMatrix",
                                 "HeaderSize")}


def _numbers(path, fields, key: str, n: int, default=None, kind=float) -> list:
    """``n`` finite numbers of header field ``key`` (lower case), or ``default``."""
    name = _NAMES.get(key, key)
    if key not in fields:
        if default is None:
            raise VolumeFormatError(f"{path}: MetaImage header lacks {name}")
        return list(default)
    try:
        values = [kind(v) for v in fields[key].split()]
    except ValueError:
        values = []
    if len(values) != n or not np.all(np.isfinite(np.asarray(values, dtype=np.float64))):
        raise VolumeFormatError(
            f"{path}: MetaImage {name} must be {n} finite numbers, found {fields[key]!r}")
    return values


def _flag(fields, key: str) -> bool:
    return fields.get(key, "false").strip().lower() in ("true", "1", "yes")


def read_metaimage(path: str | os.PathLike, *, channel: int | None = None,
                   nan=None) -> Volume:
    """Read a MetaImage ``.mha`` / ``.mhd`` into a :class:`Volume` (module docstring)."""
    path = Path(path)
    size = regular_file_size(path)
    with open(path, "rb") as f:
        blob = f.read(MAX_HEADER)
    fields, data_offset = _header(path, blob)

    # ---------------- Header: dimensions, type, layout, before any data
    ndims = _numbers(path, fields, "ndims", 1, kind=int)[0]
    if ndims not in (3, 4):
        raise VolumeDataError(f"{path}: expected a 3-D MetaImage, found NDims = {ndims}")
    dims = _numbers(path, fields, "dimsize", ndims, kind=int)
    if ndims == 4:                          # a size-1 fourth axis is dropped, as elsewhere
        if dims[3] != 1:
            raise VolumeDataError(
                f"{path}: expected a 3-D MetaImage, found NDims = 4 with DimSize {dims} "
                f"(a fourth axis of size 1 is dropped)")
        dims = dims[:3]
        for key, n in (("elementspacing", 4), ("offset", 4), ("transformmatrix", 16)):
            if key in fields:
                values = fields[key].split()
                if len(values) == n:
                    keep = values[:3] if n == 4 else [values[4 * r + c] for r in range(3)
                                                      for c in range(3)]
                    fields[key] = " ".join(keep)
    channels = _numbers(path, fields, "elementnumberofchannels", 1, default=[1],
                        kind=int)[0]
    count = check_samples(path, (*dims, channels), "MetaImage",
                          axes="X, Y, Z, channels")
    kind = fields.get("elementtype", "").upper()
    if kind not in TYPES:
        raise VolumeFormatError(
            f"{path}: unsupported MetaImage ElementType {fields.get('elementtype')!r}: "
            f"expected one of {', '.join(TYPES)}")
    dtype = np.dtype(TYPES[kind]).newbyteorder(
        ">" if _flag(fields, "binarydatabyteordermsb") else "<")
    if fields.get("binarydata", "true").strip().lower() in ("false", "0", "no"):
        raise VolumeFormatError(f"{path}: ASCII MetaImage data (BinaryData = False) are "
                                f"not read: convert to binary first")
    index = (channel_index(path, channels, channel, "MetaImage file") if channels > 1
             else no_channels(path, channel, "this MetaImage file"))
    spacing = _numbers(path, fields, "elementspacing", 3, default=(1, 1, 1))
    if not all(s > 0 for s in spacing):
        raise VolumeFormatError(f"{path}: MetaImage ElementSpacing must be positive, "
                                f"found {spacing}")
    offset = _numbers(path, fields, "offset", 3, default=(0, 0, 0))
    rows = np.array(_numbers(path, fields, "transformmatrix", 9,
                             default=np.eye(3).ravel())).reshape(3, 3)

    # ---------------- Where the data are
    n_bytes = count * dtype.itemsize
    target = fields["elementdatafile"]
    if target.upper() == "LOCAL":
        source, skip = path, data_offset
    elif target.upper().startswith("LIST") or "%" in target or len(target.split()) > 1:
        raise VolumeFormatError(
            f"{path}: MetaImage ElementDataFile {target!r} (one file per slice) is not "
            f"read: expected LOCAL or one data file")
    else:
        source = path.parent / target
        if not source.exists():
            raise VolumeFormatError(f"{path}: MetaImage data file {source} not found")
        header_size = _numbers(path, fields, "headersize", 1, default=[0], kind=int)[0]
        skip = None if header_size == -1 else header_size
        if skip is not None and skip < 0:
            raise VolumeFormatError(f"{path}: MetaImage HeaderSize must be >= 0 or -1, "
                                    f"found {header_size}")
    source_size = size if source == path else regular_file_size(source)
    compressed = _flag(fields, "compresseddata")

    # ---------------- Read: exactly the bytes implied, or decompress no more
    with open(source, "rb") as f:
        if compressed:
            f.seek(skip or 0)
            raw = decompress(path, f, "gzip", n_bytes + 1, at_most=True)
            check_size(path, expected=n_bytes, found=len(raw),
                       what=f"decompressed MetaImage data for {dims} x {channels} {kind}")
        else:
            if skip is None:           # HeaderSize = -1: the data are the last bytes
                skip = source_size - n_bytes
            check_size(path, expected=n_bytes, found=source_size - max(skip, 0),
                       what=f"MetaImage data ({source.name}, from byte {skip}) for "
                            f"{tuple(dims)} x {channels} {kind} samples")
            f.seek(skip)
            raw = f.read(n_bytes)
    data = np.frombuffer(raw, dtype=dtype, count=count).reshape(
        dims[2], dims[1], dims[0], channels)[..., index or 0]

    lps = np.eye(4)
    lps[:3, :3] = rows.T * np.asarray(spacing)       # column i: axis i's step
    lps[:3, 3] = offset
    return make_volume(path, data, to_object=LPS_TO_RAS @ lps, frame="RAS", nan=nan)
