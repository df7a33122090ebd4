"""NumPy ``.npy`` files: a bare 3-D numeric array in tensor order (Z, Y, X).

The file carries no geometry: pass ``spacing`` / ``origin`` (X, Y, Z) or get 1 and 0.
Pickles are never loaded (``allow_pickle=False``): an object array is refused with a
message, not executed. The header (dtype, shape) is read and checked before the data
are mapped (``np.memmap``, read-only), so an absurd shape is refused without allocating,
and the samples are read once, when the grid store copies them to the device.
"""

from __future__ import annotations

import io
import os
import tokenize

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import drop_size1, make_volume, map_samples
from .volume import Volume, check_fits

MAGIC = np.lib.format.MAGIC_PREFIX
# Format 3.0 differs from 2.0 only in header text encoding (utf-8 vs latin-1).
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0,
                   (3, 0): np.lib.format.read_array_header_2_0}
# numpy's own default limit on the header's length (bytes), for untrusted files.
_MAX_HEADER = 10000


def _read_header(path, f, with_order: bool = False) -> tuple:
    """Return (shape, dtype, data offset) from an open ``.npy`` file's header, and
    whether it is in Fortran order if ``with_order``."""
    magic = f.read(len(MAGIC))
    if not magic:
        raise VolumeFormatError(f"{path}: empty file; expected a .npy header")
    if magic != MAGIC:
        raise VolumeFormatError(
            f"{path}: not a .npy file: expected magic {MAGIC!r}, found {magic!r} "
            f"(.npz archives and pickles are not read)")
    # Parse from memory: a header length field claiming gigabytes must not make a
    # file read allocate them (numpy refuses headers beyond _MAX_HEADER anyway)
    f.seek(0)
    head = io.BytesIO(f.read(_MAX_HEADER + 16))
    try:
        version = np.lib.format.read_magic(head)
        if version not in _HEADER_READERS:
            raise ValueError(f"unsupported .npy format version {version}, expected one "
                             f"of {sorted(_HEADER_READERS)}")
        shape, fortran, dtype = _HEADER_READERS[version](head, max_header_size=_MAX_HEADER)
    except (ValueError, EOFError, SyntaxError, TypeError, KeyError, RecursionError,
            tokenize.TokenError) as e:  # numpy parses the header as a Python literal
        raise VolumeFormatError(f"{path}: malformed .npy header: {e}") from e
    return (shape, dtype, head.tell(), bool(fortran)) if with_order else \
        (shape, dtype, head.tell())


def check_header(path, shape, dtype) -> tuple[int, ...]:
    """Refuse a ``.npy`` header from its dtype and shape alone (before any data):
    returns the 3-D (Z, Y, X) shape, size-1 axes beyond three dropped."""
    if dtype.hasobject:
        raise VolumeFormatError(
            f"{path}: .npy file holds Python objects (dtype {dtype}); isomitsuba never "
            f"unpickles: expected a numeric array")
    if dtype.kind not in "biuf":
        raise VolumeFormatError(
            f"{path}: unsupported .npy dtype {dtype}: expected bool, integer or float")
    # Size-1 axes beyond three are dropped (as NIfTI's and NRRD's readers do), the
    # leading ones first: (1, Z, Y, X) and (Z, Y, X, 1) are 3-D volumes
    if min(shape, default=0) < 0:
        raise VolumeFormatError(
            f"{path}: invalid .npy shape {shape}: expected non-negative dimensions")
    spatial = drop_size1(path, shape, "array in (Z, Y, X) order")
    count = int(np.prod(shape, dtype=object))  # exact: no int64 overflow
    check_fits(count, dtype.itemsize, f"{path}: .npy shape {shape}")
    return spatial


def read_npy(path: str | os.PathLike, *, spacing=None, origin=None, nan=None) -> Volume:
    """Read a 3-D (Z, Y, X) numeric array from a ``.npy`` file into a :class:`Volume`.

    ``spacing`` and ``origin`` are in (X, Y, Z) order; default 1 and (0, 0, 0).
    Bool, integer and floating dtypes are accepted: the stored types
    (:data:`~.volume.STORED_DTYPES`) are memory-mapped from the file, not copied, the
    others converted to float32.
    """
    with open(path, "rb") as f:
        shape, dtype, offset, fortran = _read_header(path, f, with_order=True)
        size = os.fstat(f.fileno()).st_size

    # ---------------- Refuse from the header alone, before mapping anything
    spatial = check_header(path, shape, dtype)
    count = int(np.prod(shape, dtype=object))
    expected = offset + count * dtype.itemsize
    if size < expected:  # trailing bytes are tolerated, as np.load does
        raise VolumeFormatError(
            f"{path}: truncated .npy file: expected {expected} bytes for shape {shape} "
            f"{dtype}, found {size}")

    # ---------------- No copy: the samples mapped from the file (np.memmap, read-only);
    # a Fortran-order file is made C-contiguous by the Volume (its one copy, chunk by
    # chunk). Dropping size-1 axes reads the same in either order: no copy either way
    order = "F" if fortran else "C"
    data = map_samples(path, dtype, count, offset, shape, order)
    data = data.reshape(spatial, order=order)
    return make_volume(path, data,
                       spacing=(1.0, 1.0, 1.0) if spacing is None else spacing,
                       origin=(0.0, 0.0, 0.0) if origin is None else origin, nan=nan)
