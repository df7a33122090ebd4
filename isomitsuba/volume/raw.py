"""Raw dumps: headerless samples, x fastest, then y, then z.

A raw file says nothing about itself, so its dimensions and sample type come either
from explicit parameters or from the common naming convention
``name_WxHxD_dtype.raw`` (W, H, D = samples along X, Y, Z), as in the Open SciVis
data sets: ``head_256x256x128_uint8.raw``, ``skull_64x64x64_float32.raw``. Explicit
parameters win over the name. Byte order is little-endian unless ``byteorder`` says
otherwise. The file must hold exactly ``W * H * D * itemsize`` bytes; this is checked
before anything is read. Geometry: ``spacing`` / ``origin`` (X, Y, Z) as given, else 1
and (0, 0, 0).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..errors import VolumeFormatError
from ._common import (check_samples, check_size, make_volume, map_samples,
                      regular_file_size)
from .volume import Volume

# Sample types a raw file may hold, by the names used in file names and parameters.
DTYPES = {name: np.dtype(name) for name in (
    "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "float32", "float64")}
_BYTEORDERS = {"<": "<", "little": "<", ">": ">", "big": ">", "=": "=", "native": "="}
NAME_PATTERN = re.compile(
    r"_(\d+)x(\d+)x(\d+)_(" + "|".join(DTYPES) + r")\.raw$", re.IGNORECASE)
_HOW = ("name the file name_WxHxD_dtype.raw (e.g. head_256x256x128_uint8.raw; dtype "
        "one of " + ", ".join(DTYPES) + ") or give the options dims=W,H,D and dtype=NAME")


def parse_name(path: str | os.PathLike) -> tuple[tuple[int, int, int], np.dtype] | None:
    """``((W, H, D), dtype)`` from a ``name_WxHxD_dtype.raw`` file name, else None."""
    m = NAME_PATTERN.search(Path(path).name)
    if m is None:
        return None
    return (int(m[1]), int(m[2]), int(m[3])), DTYPES[m[4].lower()]


def _dtype(path, dtype) -> np.dtype:
    """A supported numeric dtype from a name or a numpy dtype-like."""
    try:
        dt = DTYPES[dtype.lower()] if isinstance(dtype, str) and dtype.lower() in DTYPES \
            else np.dtype(dtype)
    except TypeError as e:
        raise VolumeFormatError(
            f"{path}: invalid raw dtype {dtype!r}: expected one of "
            f"{', '.join(DTYPES)}") from e
    if dt.kind not in "iuf" or dt.itemsize > 8:  # float128, complex, bool, records
        raise VolumeFormatError(
            f"{path}: unsupported raw dtype {dt}: expected one of {', '.join(DTYPES)}")
    return dt


def read_raw(path: str | os.PathLike, dims=None, dtype=None, byteorder: str = "<",
             *, spacing=None, origin=None, nan=None) -> Volume:
    """Read a headerless raw volume (x fastest) into a :class:`Volume`.

    Parameters
    ----------
    dims : (W, H, D), optional
        Samples along X, Y, Z. Default: from the file name (see module docstring).
    dtype : str or numpy dtype, optional
        Sample type (``'uint8'``, ``'int16'``, ``'float32'``, ...). Default: from the name.
    byteorder : ``'<'`` / ``'little'`` (default), ``'>'`` / ``'big'``, ``'='`` / ``'native'``
        Byte order of multi-byte samples (an explicit order inside ``dtype`` wins).
    spacing, origin : (X, Y, Z), optional
        Geometry; default 1 and (0, 0, 0).
    """
    # ---------------- Dimensions and type: explicit parameters, else the file name
    parsed = parse_name(path)
    if dims is None or dtype is None:
        if parsed is None:
            missing = " and ".join(n for n, v in (("dims", dims),
                                                   ("dtype", dtype)) if v is None)
            raise VolumeFormatError(
                f"{path}: a raw file carries no header, and {missing} could not be taken "
                f"from its name: {_HOW}")
        dims = parsed[0] if dims is None else dims
        dtype = parsed[1] if dtype is None else dtype
    try:
        shape_xyz = tuple(int(n) for n in dims)
    except (TypeError, ValueError) as e:
        raise VolumeFormatError(
            f"{path}: dims must be 3 integers (W, H, D), got {dims!r}") from e
    if len(shape_xyz) != 3:
        raise VolumeFormatError(
            f"{path}: dims must be 3 integers (W, H, D), got {dims!r}")
    dt = _dtype(path, dtype)
    if byteorder not in _BYTEORDERS:
        raise VolumeFormatError(
            f"{path}: invalid byteorder {byteorder!r}: expected one of "
            f"{', '.join(repr(b) for b in _BYTEORDERS)}")
    if dt.byteorder in "=|" and dt.itemsize > 1:  # no explicit order in dtype
        dt = dt.newbyteorder(_BYTEORDERS[byteorder])

    # ---------------- Size, before reading
    count = check_samples(path, shape_xyz, "raw", itemsize=dt.itemsize)
    size = regular_file_size(path)
    check_size(path, expected=count * dt.itemsize, found=size,
               what=f"raw file for {shape_xyz} (X, Y, Z) {dt.name} samples")

    # ---------------- Data: x fastest, so (Z, Y, X) is the file's layout, mapped (no
    # copy; another byte order than the host's is converted by the Volume)
    nx, ny, nz = shape_xyz
    data = map_samples(path, dt, count, 0, (nz, ny, nx))
    return make_volume(path, data, spacing=spacing, origin=origin, nan=nan)


def write_raw(path: str | os.PathLike, data, byteorder: str = "<") -> None:
    """Write ``data`` ((Z, Y, X) order) as raw samples, x fastest, in its own dtype.

    Name the file ``name_WxHxD_dtype.raw`` to make it readable without parameters.
    """
    arr = np.asarray(data)
    dt = arr.dtype.newbyteorder(_BYTEORDERS[byteorder]) if arr.dtype.itemsize > 1 \
        else arr.dtype
    Path(path).write_bytes(np.ascontiguousarray(arr, dtype=dt).tobytes())
