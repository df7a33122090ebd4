"""NRRD files (``.nrrd``, or a detached ``.nhdr`` header), read with pynrrd.

The header is parsed by pynrrd (``nrrd.read_header``); the data are then read here,
after every check, so that a lying header costs nothing: raw data must fill exactly
the bytes the header implies, and gzip / bzip2 data are decompressed no further than
that (a compression bomb stops at the implied size). ``ascii`` data are parsed as
text. ``hex`` encoding, ``block`` samples and multi-file detached data are refused.

Index order -- pynrrd's default ``index_order='F'`` returns arrays as (x, y, z); the
NRRD file itself stores the *first* axis fastest, which is tensor order (Z, Y, X) here
(as pynrrd's ``index_order='C'``). File axis 0 is grid X, axis 1 Y, axis 2 Z.

Geometry, in order of precedence:

- ``space directions`` (one vector per spatial axis) and ``space origin``: the vectors
  become the columns of the grid -> object affine, the origin its translation, so
  oblique or mirrored axes are kept (``Volume.to_object``). Patient spaces are
  converted to **RAS+** (the NIfTI frame, shared by every medical reader here):
  ``left-posterior-superior`` (LPS) negates x and y, ``left-anterior-superior``
  negates x; ``right-anterior-superior`` and the non-patient spaces
  (``scanner-xyz``, ``3D-right-handed``, ...) are kept as they are.
- else ``spacings`` (``nan`` = unknown = 1) and ``axis mins`` (default 0; with
  ``centerings: cell`` the first sample sits half a spacing above the minimum).

Channels: a 4-D file with one non-spatial axis (``space directions: none`` for it, or
a ``kinds`` entry other than ``domain`` / ``space``, e.g. ``vector``, ``RGB-color``,
``time``) is a multi-channel volume: it is refused unless ``channel`` selects one
(a non-spatial axis of size 1 is dropped silently).
"""

from __future__ import annotations

import errno
import os
import warnings
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import (channel_index, check_samples, check_size, decompress, make_volume,
                      map_samples, no_channels, regular_file_size, require)
from .volume import Volume

MAGIC = b"NRRD"
# Bytes skipped inside compressed data (``byte skip``) are decompressed to be dropped:
# bounded, so that a bomb cannot spin forever.
MAX_COMPRESSED_SKIP = 1 << 26

_TYPES = {
    **dict.fromkeys(["signed char", "int8", "int8_t"], "i1"),
    **dict.fromkeys(["uchar", "unsigned char", "uint8", "uint8_t"], "u1"),
    **dict.fromkeys(["short", "short int", "signed short", "signed short int", "int16",
                     "int16_t"], "i2"),
    **dict.fromkeys(["ushort", "unsigned short", "unsigned short int", "uint16",
                     "uint16_t"], "u2"),
    **dict.fromkeys(["int", "signed int", "int32", "int32_t"], "i4"),
    **dict.fromkeys(["uint", "unsigned int", "uint32", "uint32_t"], "u4"),
    **dict.fromkeys(["longlong", "long long", "long long int", "signed long long",
                     "signed long long int", "int64", "int64_t"], "i8"),
    **dict.fromkeys(["ulonglong", "unsigned long long", "unsigned long long int",
                     "uint64", "uint64_t"], "u8"),
    "float": "f4", "double": "f8",
}
_ENCODINGS = {"raw": "raw", "txt": "ascii", "text": "ascii", "ascii": "ascii",
              "gz": "gzip", "gzip": "gzip", "bz2": "bzip2", "bzip2": "bzip2"}
# Row flips taking a patient space to RAS+.
_TO_RAS = {
    "left-posterior-superior": (-1, -1, 1), "lps": (-1, -1, 1),
    "left-anterior-superior": (-1, 1, 1), "las": (-1, 1, 1),
    "right-anterior-superior": (1, 1, 1), "ras": (1, 1, 1),
}
_SPACES_3D = set(_TO_RAS) | {"scanner-xyz", "3d-right-handed", "3d-left-handed"}
_SPATIAL_KINDS = {"domain", "space"}


def _field(header, *names, default=None):
    """A header field under any of its spellings (``byte skip`` / ``byteskip``)."""
    for name in names:
        if name in header:
            return header[name]
    return default


def _read_header(path, f) -> dict:
    """pynrrd's parsed header; its exceptions become :class:`VolumeFormatError`."""
    nrrd = require("nrrd", package="pynrrd", extra="nrrd", what="NRRD files")
    magic = f.read(4)
    if magic != MAGIC:
        raise VolumeFormatError(
            f"{path}: not a NRRD file: expected magic b'NRRD', found {magic!r}")
    f.seek(0)
    try:
        return nrrd.read_header(f)
    except (nrrd.NRRDError, ValueError, TypeError, KeyError, IndexError,
            OverflowError, StopIteration) as e:
        raise VolumeFormatError(f"{path}: malformed NRRD header: {e}") from e


def _spatial_axes(path, header, dim: int) -> list[int]:
    """File axes (fastest first) that are spatial; checks there are 3 of them."""
    directions = header.get("space directions")
    kinds = header.get("kinds")
    if directions is not None:
        directions = np.asarray(directions, dtype=np.float64)
        if directions.ndim != 2 or directions.shape[0] != dim:
            raise VolumeFormatError(
                f"{path}: NRRD 'space directions' must give one vector (or none) per "
                f"axis: expected {dim}, found shape {directions.shape}")
        spatial = [a for a in range(dim) if not np.all(np.isnan(directions[a]))]
    elif kinds is not None:
        if len(kinds) != dim:
            raise VolumeFormatError(
                f"{path}: NRRD 'kinds' must name every axis: expected {dim}, found "
                f"{len(kinds)} ({' '.join(kinds)})")
        spatial = [a for a in range(dim) if kinds[a].lower() in _SPATIAL_KINDS]
    elif dim == 3:
        spatial = [0, 1, 2]
    else:
        raise VolumeFormatError(
            f"{path}: {dim}-D NRRD file without 'space directions' or 'kinds': cannot "
            f"tell its 3 spatial axes from a channel axis")
    if len(spatial) != 3 or dim - len(spatial) > 1:
        raise VolumeDataError(
            f"{path}: expected a 3-D NRRD volume (3 spatial axes, plus at most one "
            f"channel axis), found {dim} axes of which {len(spatial)} spatial "
            f"(sizes {tuple(int(s) for s in header['sizes'])})")
    return spatial


def _grid_to_object(path, header, spatial: list[int], sizes) -> np.ndarray:
    """The 4x4 grid -> object (RAS+ for patient spaces) affine; see module docstring."""
    m = np.eye(4)
    directions = header.get("space directions")
    if directions is not None:
        space = str(header.get("space", "")).lower()
        if space and space not in _SPACES_3D:
            raise VolumeFormatError(
                f"{path}: unsupported NRRD space {header['space']!r}: expected a 3-D "
                f"space ({', '.join(sorted(_SPACES_3D))})")
        if not space and int(header.get("space dimension", 3)) != 3:
            raise VolumeFormatError(
                f"{path}: unsupported NRRD space dimension {header['space dimension']}: "
                f"expected 3")
        directions = np.asarray(directions, dtype=np.float64)
        if directions.shape[1] != 3:
            raise VolumeFormatError(
                f"{path}: NRRD 'space directions' must be 3-vectors, found "
                f"{directions.shape[1]}-vectors")
        columns = directions[spatial].T
        if not np.all(np.isfinite(columns)):
            raise VolumeFormatError(
                f"{path}: NRRD 'space directions' of spatial axes must be finite, found "
                f"{columns.T.tolist()}")
        origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise VolumeFormatError(
                f"{path}: NRRD 'space origin' must be 3 finite numbers, found "
                f"{origin.tolist()}")
        m[:3, :3], m[:3, 3] = columns, origin
        m[:3] *= np.asarray(_TO_RAS.get(space, (1, 1, 1)), dtype=np.float64)[:, None]
        return m

    # ---------------- No space: per-axis spacings and minima
    def per_axis(*names):
        values = _field(header, *names)
        if values is None:
            return np.full(len(sizes), np.nan)
        values = np.asarray(values, dtype=np.float64).reshape(-1)
        if values.size != len(sizes):
            raise VolumeFormatError(
                f"{path}: NRRD '{names[0]}' must give one value per axis: expected "
                f"{len(sizes)}, found {values.size}")
        return values

    spacings = per_axis("spacings")[spatial]
    mins = per_axis("axis mins", "axismins")[spatial]
    maxs = per_axis("axis maxs", "axismaxs")[spatial]
    centerings = [c.lower() for c in (_field(header, "centerings") or ["???"] * len(sizes))]
    if len(centerings) != len(sizes):
        raise VolumeFormatError(
            f"{path}: NRRD 'centerings' must name every axis: expected {len(sizes)}, "
            f"found {len(centerings)}")
    for c, a in enumerate(spatial):
        cell = centerings[a] == "cell"
        n = int(sizes[a])
        step = spacings[c]
        if np.isnan(step) and np.isfinite(mins[c]) and np.isfinite(maxs[c]):
            step = (maxs[c] - mins[c]) / (n if cell else max(n - 1, 1))
        step = 1.0 if np.isnan(step) else step
        lo = 0.0 if np.isnan(mins[c]) else mins[c]
        m[c, c], m[c, 3] = step, lo + (0.5 * step if cell and not np.isnan(mins[c]) else 0.0)
    return m


def _data_source(path, header, f):
    """(open file holding the data, its size, whether it was opened here).

    A detached header names one data file, absolute or relative to the header's folder.
    """
    data_file = _field(header, "data file", "datafile")
    if data_file is None:
        return f, os.fstat(f.fileno()).st_size, False
    if data_file.startswith("LIST") or len(data_file.split()) > 1:
        raise VolumeFormatError(
            f"{path}: NRRD 'data file: {data_file}' spans several files; isomitsuba reads "
            f"a single data file")
    data_path = Path(data_file)
    if not data_path.is_absolute():
        data_path = Path(path).parent / data_path
    if not data_path.exists():
        raise FileNotFoundError(errno.ENOENT, f"NRRD data file named by {path} not found",
                                str(data_path))
    size = regular_file_size(data_path)
    return open(data_path, "rb"), size, True


def read_nrrd(path: str | os.PathLike, *, channel: int | None = None,
              nan=None) -> Volume:
    """Read a NRRD volume (8/16/32/64-bit integers or floats) into a :class:`Volume`.

    ``channel`` selects one channel of a multi-channel (4-D) file; see the module
    docstring for geometry and axis order.
    """
    with open(path, "rb") as f:
        header = _read_header(path, f)

        # ---------------- Required fields, type, encoding
        for name in ("dimension", "type", "encoding", "sizes"):
            if name not in header:
                raise VolumeFormatError(
                    f"{path}: NRRD header is missing the required field '{name}'")
        dim = header["dimension"]
        sizes = np.asarray(header["sizes"]).reshape(-1)
        if not np.issubdtype(sizes.dtype, np.integer) or len(sizes) != dim:
            raise VolumeFormatError(
                f"{path}: NRRD 'sizes' must give one integer per axis: expected {dim}, "
                f"found {header['sizes']!r}")
        if dim not in (3, 4):
            raise VolumeDataError(
                f"{path}: expected a 3-D NRRD volume (or 4-D with a channel axis), found "
                f"dimension {dim} with sizes {tuple(int(s) for s in sizes)}")
        kind = _TYPES.get(str(header["type"]).lower())
        if kind is None:
            raise VolumeFormatError(
                f"{path}: unsupported NRRD type {header['type']!r}: expected an 8/16/32/"
                f"64-bit integer, float or double")
        encoding = _ENCODINGS.get(str(header["encoding"]).lower())
        if encoding is None:
            raise VolumeFormatError(
                f"{path}: unsupported NRRD encoding {header['encoding']!r}: expected one "
                f"of raw, ascii, gzip, bzip2")
        dtype = np.dtype(kind)
        if dtype.itemsize > 1 and encoding != "ascii":
            endian = str(header.get("endian", "")).lower()
            if endian not in ("little", "big"):
                raise VolumeFormatError(
                    f"{path}: NRRD header needs 'endian: little' or 'endian: big' for "
                    f"{header['type']} samples, found {header.get('endian')!r}")
            dtype = dtype.newbyteorder("<" if endian == "little" else ">")

        # ---------------- Shape and geometry, before any data
        spatial = _spatial_axes(path, header, dim)
        shape_xyz = tuple(int(sizes[a]) for a in spatial)
        count = check_samples(path, sizes, "NRRD", axes="file order, fastest first",
                              itemsize=dtype.itemsize)
        n_bytes = count * dtype.itemsize
        to_object = _grid_to_object(path, header, spatial, sizes)
        if dim == 4:  # the channel is checked before reading too
            (axis,) = set(range(dim)) - set(spatial)
            entry = channel_index(path, int(sizes[axis]), channel, "NRRD file")
        else:
            no_channels(path, channel, "this NRRD file")

        # ---------------- Data, no more than the header implies
        line_skip = int(_field(header, "line skip", "lineskip", default=0))
        byte_skip = int(_field(header, "byte skip", "byteskip", default=0))
        if line_skip < 0 or byte_skip < -1:
            raise VolumeFormatError(
                f"{path}: invalid NRRD skips: expected line skip >= 0 and byte skip >= "
                f"-1, found {line_skip} and {byte_skip}")
        src, src_size, detached = _data_source(path, header, f)
        try:
            for _ in range(line_skip):
                if not src.readline():
                    raise VolumeFormatError(
                        f"{path}: truncated NRRD file: expected {line_skip} lines to skip "
                        f"(line skip) before the data")
            raw = _read_samples(path, src, src_size, encoding, dtype, count, n_bytes,
                                byte_skip)
        finally:
            if detached:
                src.close()

    # ---------------- (Z, Y, X) tensor order, channel axis dropped
    data = raw.reshape(tuple(int(s) for s in sizes[::-1]))
    if dim == 4:
        data = np.take(data, entry, axis=dim - 1 - axis)
    assert data.shape == shape_xyz[::-1]
    patient = (header.get("space directions") is not None
               and str(header.get("space", "")).lower() in _TO_RAS)
    return make_volume(path, data, to_object=to_object, frame="RAS" if patient else None,
                       nan=nan)


def _read_samples(path, src, src_size, encoding, dtype, count, n_bytes, byte_skip):
    """The ``count`` samples from ``src`` (positioned at the data, after line skip)."""
    here = src.tell()
    if encoding == "raw":
        start = src_size - n_bytes if byte_skip == -1 else here + byte_skip
        found = max(0, src_size - (here if byte_skip == -1 else start))
        if byte_skip == -1:  # "the data are the last bytes": trailing bytes are the rule
            check_size(path, expected=n_bytes, found=found, trailing_ok=True,
                       what=f"NRRD data for {count} {dtype.name} samples")
        else:
            check_size(path, expected=n_bytes, found=found,
                       what=f"NRRD data for {count} {dtype.name} samples")
        # Mapped, not read (no copy); the file's size was checked above
        return map_samples(src.name, dtype, count, start, (count,))
    if encoding == "ascii":
        if byte_skip == -1:
            raise VolumeFormatError(f"{path}: NRRD 'byte skip: -1' needs binary data")
        src.seek(here + byte_skip)
        text = src.read()
        # Every value takes at least 2 characters (a digit and a separator)
        if count > (len(text) + 1) // 2:
            raise VolumeFormatError(
                f"{path}: truncated NRRD ascii data: expected {count} values, but "
                f"{len(text)} bytes of text hold at most {(len(text) + 1) // 2}")
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # unparsable text: a warning, in numpy 2
            try:
                values = np.fromstring(text.decode("ascii", "replace"), dtype=np.float64,
                                       sep=" ")
            except (ValueError, DeprecationWarning) as e:
                raise VolumeFormatError(f"{path}: malformed NRRD ascii data: {e}") from e
        if values.size != count:
            raise VolumeFormatError(
                f"{path}: NRRD ascii data hold {values.size} values: expected {count}")
        return values
    # gzip / bzip2: byte skip counts decompressed bytes
    if byte_skip == -1:
        raise VolumeFormatError(
            f"{path}: NRRD 'byte skip: -1' with {encoding} data is not supported")
    if byte_skip > MAX_COMPRESSED_SKIP:
        raise VolumeFormatError(
            f"{path}: NRRD byte skip {byte_skip} inside {encoding} data exceeds the "
            f"limit of {MAX_COMPRESSED_SKIP}")
    # One byte more than needed: its presence means the header under-states the data
    blob = decompress(path, src, encoding, byte_skip + n_bytes + 1, at_most=True)
    check_size(path, expected=byte_skip + n_bytes, found=len(blob),
               what=f"decompressed NRRD {encoding} data for {count} {dtype.name} samples")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=byte_skip)
