"""NIfTI-1 / NIfTI-2 single files (``.nii``, ``.nii.gz``), read with nibabel.

Index order -- nibabel returns arrays in the file's index order ``(i, j, k)``, i
fastest in the file, i.e. (x, y, z). Tensor order here is (Z, Y, X), so the samples
are ``array.transpose(2, 1, 0)``: ``data[k, j, i] = array[i, j, k]``. Grid point
``(x, y, z) = (i, j, k)`` is therefore exactly NIfTI's voxel index, and the grid ->
object affine is the file's voxel -> world affine unchanged (``Volume.to_object``,
world = **RAS+ millimetres**): nibabel's ``get_best_affine()``, i.e. the sform if
``sform_code > 0``, else the qform if ``qform_code > 0``, else nibabel's fallback
(pixdim scaling, centred, x mirrored as in Analyze).

Samples: an uncompressed file without scaling is memory-mapped (no copy: the samples
are read once, by the grid store); ``scl_slope`` / ``scl_inter`` are applied through
nibabel otherwise (nibabel's rules: a slope of 0 or NaN means none); 8/16/32/64-bit
integers and 32/64-bit floats are accepted, RGB and complex types refused. Extra dimensions: size-1 axes beyond the third are dropped; one
larger axis (time points, or the vector components of ``intent`` 1007) is a channel
axis, refused unless ``channel`` selects one entry.

Hostile input: only the fixed-size header goes through nibabel (header extensions are
skipped, never parsed); ``vox_offset + data size`` must equal the file size before any
data is read. ``.nii.gz`` files are decompressed here, never past that size, so a
compression bomb stops at the header's claim (itself bounded by the memory available, ``check_fits``).
"""

from __future__ import annotations

import io
import os
import struct
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import (channel_index, check_samples, check_size, decompress, make_volume,
                      map_samples, no_channels, require)
from .volume import Volume

GZIP_MAGIC = b"\x1f\x8b"
# sizeof_hdr -> (version, offset and struct code of vox_offset, offset of the magic, magics)
_VERSIONS = {348: (1, 108, "f", 344, (b"n+1\x00",)),
             540: (2, 168, "q", 4, (b"n+2\x00",))}
_PAIR_MAGICS = (b"ni1\x00", b"ni2\x00")


def sniff(head: bytes) -> bool:
    """Whether ``head`` (the first bytes of a file) starts a NIfTI single file."""
    for order in "<>":
        if len(head) >= 4:
            size = struct.unpack(order + "i", head[:4])[0]
            if size in _VERSIONS:
                _, _, _, at, magics = _VERSIONS[size]
                return head[at:at + 4] in magics
    return False


def _fixed_header(path, head: bytes):
    """(version, byte order, vox_offset) from the fixed-size header bytes."""
    if len(head) < 4:
        raise VolumeFormatError(
            f"{path}: truncated NIfTI header: expected at least 348 bytes, found "
            f"{len(head)}")
    for order in "<>":
        size = struct.unpack(order + "i", head[:4])[0]
        if size in _VERSIONS:
            break
    else:
        raise VolumeFormatError(
            f"{path}: not a NIfTI file: expected sizeof_hdr 348 (NIfTI-1) or 540 "
            f"(NIfTI-2), found bytes {head[:4].hex(' ')}")
    version, at_offset, code, at_magic, magics = _VERSIONS[size]
    if len(head) < size:
        raise VolumeFormatError(
            f"{path}: truncated NIfTI-{version} header: expected {size} bytes, found "
            f"{len(head)}")
    magic = head[at_magic:at_magic + 4]
    if magic not in magics:
        hint = (" (a .hdr/.img pair: isomitsuba reads single .nii files)"
                if magic in _PAIR_MAGICS else "")
        raise VolumeFormatError(
            f"{path}: not a NIfTI-{version} single file: expected magic {magics[0]!r}, "
            f"found {magic!r}{hint}")
    vox_offset = struct.unpack_from(order + code, head, at_offset)[0]
    if not (np.isfinite(vox_offset) and size <= vox_offset <= 1 << 40
            and vox_offset == int(vox_offset)):
        raise VolumeFormatError(
            f"{path}: invalid NIfTI vox_offset: expected a whole number >= {size}, "
            f"found {vox_offset}")
    return version, order, int(vox_offset), size


def _parse_header(path, nib, version: int, head: bytes):
    """nibabel's header object from the fixed-size header (extensions not parsed)."""
    klass = nib.Nifti1Header if version == 1 else nib.Nifti2Header
    from nibabel.spatialimages import HeaderDataError
    try:
        header = klass(head, check=True)
        shape = tuple(int(n) for n in header.get_data_shape())
        dtype = np.dtype(header.get_data_dtype())
        affine = np.array(header.get_best_affine(), dtype=np.float64)
        header.get_slope_inter()  # refuses e.g. a valid slope with a NaN intercept
    except (HeaderDataError, ValueError, TypeError, KeyError, IndexError,
            OverflowError, ZeroDivisionError, np.linalg.LinAlgError) as e:
        raise VolumeFormatError(f"{path}: malformed NIfTI-{version} header: {e}") from e
    return header, shape, dtype, affine


def read_nifti(path: str | os.PathLike, *, channel: int | None = None,
               nan=None) -> Volume:
    """Read a NIfTI-1/2 ``.nii`` or ``.nii.gz`` file into a :class:`Volume`.

    See the module docstring for axis order, geometry (RAS+ affine) and channels.
    """
    nib = require("nibabel", package="nibabel", extra="nifti", what="NIfTI files")
    from nibabel.arrayproxy import ArrayProxy

    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise VolumeFormatError(f"{path}: empty file; expected a NIfTI header")
        compressed = f.read(2) == GZIP_MAGIC
        f.seek(0)
        # ---------------- Fixed-size header (decompressing no more than it)
        head = (decompress(path, f, "gzip", 540, at_most=True) if compressed
                else f.read(540))
        version, _, vox_offset, hdr_size = _fixed_header(path, head)
        header, shape, dtype, affine = _parse_header(path, nib, version, head[:hdr_size])

        # ---------------- Shape, type and size, before any data
        if len(shape) < 3:
            raise VolumeDataError(
                f"{path}: expected a 3-D NIfTI volume, found {len(shape)}-D with shape "
                f"{shape}")
        check_samples(path, shape, "NIfTI", axes="i, j, k, ...")
        if dtype.kind not in "iuf" or dtype.itemsize > 8:
            raise VolumeFormatError(
                f"{path}: unsupported NIfTI data type {header.get_value_label('datatype')}"
                f" ({dtype}): expected an 8/16/32/64-bit integer or a 32/64-bit float")
        extra = [a for a in range(3, len(shape)) if shape[a] > 1]
        if len(extra) > 1:
            raise VolumeDataError(
                f"{path}: NIfTI volume of shape {shape} has {len(extra)} non-spatial axes "
                f"larger than 1: expected at most one (a channel or time axis)")
        n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
        index = [slice(None)] * 3 + [0] * (len(shape) - 3)
        if extra:
            (axis,) = extra
            index[axis] = channel_index(path, shape[axis], channel, "NIfTI file")
        else:
            no_channels(path, channel, "this NIfTI file")
        if compressed:
            f.seek(0)
            # One byte more than needed: its presence means the header under-states
            blob = decompress(path, f, "gzip", vox_offset + n_bytes + 1, at_most=True)
            check_size(path, expected=vox_offset + n_bytes, found=len(blob),
                       what=f"decompressed NIfTI data for shape {shape} {dtype}")
            source = io.BytesIO(blob)
        else:
            check_size(path, expected=vox_offset + n_bytes, found=size,
                       what=f"NIfTI file (vox_offset {vox_offset} + data for shape "
                            f"{shape} {dtype})")
            source = f

        # ---------------- Unscaled uncompressed data: mapped, not read (no copy); the
        # file is (i, j, k, ...) with i fastest, i.e. Fortran order
        slope, inter = header.get_slope_inter()
        if not compressed and slope in (None, 1.0) and inter in (None, 0.0):
            count = n_bytes // dtype.itemsize
            array = map_samples(path, dtype, count, vox_offset, shape, "F")[tuple(index)]
            return make_volume(path, array.transpose(2, 1, 0), to_object=affine,
                               frame="RAS", nan=nan)

        # ---------------- Data through nibabel's proxy (scaling included), one channel
        from nibabel.spatialimages import HeaderDataError
        try:
            proxy = ArrayProxy(source, header, mmap=False, keep_file_open=False)
            array = np.asarray(proxy[tuple(index)])
        except (HeaderDataError, ValueError, OSError, EOFError, OverflowError) as e:
            raise VolumeFormatError(f"{path}: unreadable NIfTI data: {e}") from e
    # (i, j, k) = (x, y, z) -> tensor order (Z, Y, X)
    return make_volume(path, array.transpose(2, 1, 0), to_object=affine, frame="RAS",
                       nan=nan)


def write_nifti(path: str | os.PathLike, volume: Volume) -> None:
    """Write ``volume`` as a float32 NIfTI-1 file (``.nii`` or ``.nii.gz``) whose
    affine is ``volume.grid_to_object()``: :func:`read_nifti` inverts it."""
    nib = require("nibabel", package="nibabel", extra="nifti", what="NIfTI files",
                  action="writing")
    img = nib.Nifti1Image(np.ascontiguousarray(volume.data.transpose(2, 1, 0)),
                          volume.grid_to_object())
    img.header.set_xyzt_units("mm")
    nib.save(img, str(Path(path)))
