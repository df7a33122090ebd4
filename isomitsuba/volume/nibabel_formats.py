"""The other formats nibabel opens, through its generic loader ``nibabel.load``: MGH /
MGZ (FreeSurfer), MINC 1 / 2, Analyze and NIfTI ``.hdr``/``.img`` pairs, Philips
PAR/REC.

As for NIfTI (:mod:`.nifti`): nibabel's index order ``(i, j, k)`` is (x, y, z), so the
samples are transposed to (Z, Y, X) and the image's voxel -> world affine
(``img.affine``, **RAS+ millimetres** for every one of these formats) is the grid ->
object affine unchanged. Size-1 axes beyond the third are dropped; one larger axis
(time, echoes, ...) needs ``channel``. The shape comes from the header and is checked
before the data are read (nibabel reads and scales them, ``img.dataobj``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import (DEFLATE_RATIO, channel_index, check_claim, check_samples,
                      library_error, make_volume, no_channels, require)
from .volume import Volume

EXTENSIONS = (".mgh", ".mgz", ".mnc", ".hdr", ".img", ".par", ".rec")


def read_nibabel(path: str | os.PathLike, *, channel: int | None = None,
                 nan=None) -> Volume:
    """Read any image nibabel's ``load`` opens (see module docstring)."""
    nib = require("nibabel", package="nibabel", extra="nifti",
                  what="MGH / MINC / Analyze / PAR-REC files")
    try:
        img = nib.load(str(path))
        shape = tuple(int(n) for n in img.shape)
        affine = np.array(img.affine, dtype=np.float64)
    except Exception as e:  # noqa: BLE001 -- nibabel's many parsers on hostile bytes
        raise library_error(path, "image (nibabel)", e) from e
    if len(shape) < 3:
        raise VolumeDataError(f"{path}: expected a 3-D volume, found {len(shape)}-D with "
                              f"shape {shape}")
    check_samples(path, shape, "image", axes="i, j, k, ...")
    # ---------------- The data file must hold what the header claims (nibabel would
    # allocate the claim first): plain files byte for byte, compressed ones (.mgz,
    # MINC's zlib) up to deflate's bound
    try:
        data_file = Path(img.file_map["image"].filename)
        itemsize = np.dtype(img.get_data_dtype()).itemsize
    except Exception as e:  # noqa: BLE001
        raise library_error(path, "image (nibabel)", e) from e
    if data_file.is_file():
        packed = data_file.suffix.lower() in (".gz", ".mgz", ".mnc", ".bz2")
        check_claim(path, claimed=int(np.prod(shape, dtype=object)) * itemsize,
                    stored=data_file.stat().st_size,
                    ratio=DEFLATE_RATIO if packed else 1, what=f"image of shape {shape}")
    extra = [a for a in range(3, len(shape)) if shape[a] > 1]
    if len(extra) > 1:
        raise VolumeDataError(f"{path}: volume of shape {shape} has {len(extra)} "
                              f"non-spatial axes larger than 1: expected at most one")
    index = [slice(None)] * 3 + [0] * (len(shape) - 3)
    if extra:
        index[extra[0]] = channel_index(path, shape[extra[0]], channel, "image")
    else:
        no_channels(path, channel, "this image")
    try:
        array = np.asarray(img.dataobj[tuple(index)])
    except Exception as e:  # noqa: BLE001
        raise library_error(path, "image data (nibabel)", e) from e
    if array.dtype.kind not in "biuf":
        raise VolumeFormatError(f"{path}: unsupported sample type {array.dtype}: expected "
                                f"integer or float")
    return make_volume(path, array.transpose(2, 1, 0), to_object=affine, frame="RAS",
                       nan=nan)
