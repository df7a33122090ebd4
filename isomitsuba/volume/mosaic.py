"""Siemens MOSAIC DICOM images: the slices of one volume tiled in one image, un-tiled
by nibabel's ``nibabel.nicom.dicomwrappers.MosaicWrapper``.

Why nibabel: un-tiling needs the number of tiles (``NumberOfImagesInMosaic``,
(0019,100A)) and, for the geometry, the slice normal of Siemens' private CSA header
and the correction of ``ImagePositionPatient`` (which gives the corner of the whole
mosaic, not of the first tile); nibabel implements and tests all of it.

Conventions. nibabel's voxel axes are (row, column, slice) with its affine in DICOM
patient space (LPS); here grid X is the column, Y the row, Z the slice (as for every
DICOM series), so the samples are ``data.transpose(2, 0, 1)`` and the grid -> LPS
affine is nibabel's with its first two columns swapped, then converted to **RAS+**.
Samples are nibabel's scaled data (RescaleSlope / Intercept applied).

One MOSAIC file is one volume: a series of several (time points, diffusion
directions) is refused unless one file is named.
"""

from __future__ import annotations

import warnings

import numpy as np

from ..errors import VolumeFormatError
from ._common import check_samples, library_error, make_volume, require
from .volume import Volume

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
# (row, column, slice) -> (column, row, slice)
_SWAP_XY = np.array([[0.0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def mosaic_slices(ds) -> int:
    """Slices tiled in a Siemens MOSAIC image, 2 when the count is unreadable; 0 for an
    ordinary image."""
    kinds = [str(v).upper() for v in (ds.get("ImageType") or [])]
    count = ds.get((0x0019, 0x100A))
    if "MOSAIC" not in kinds and count is None:
        return 0
    try:
        return max(int(count.value), 2) if count is not None else 2
    except (TypeError, ValueError):
        return 2


def read_mosaic(path, ds, *, nan=None) -> Volume:
    """The volume of one MOSAIC data set ``ds`` (read from ``path``)."""
    require("nibabel", package="nibabel", extra="nifti", what="Siemens MOSAIC DICOM files")
    with warnings.catch_warnings():          # its import warns "highly experimental"
        warnings.simplefilter("ignore")
        from nibabel.nicom import dicomwrappers
    tiles = mosaic_slices(ds)
    tiles = "tile count unknown" if ds.get((0x0019, 0x100A)) is None else f"{tiles} tiles"
    check_samples(path, (ds.get("Columns", 0), ds.get("Rows", 0), 1), "DICOM MOSAIC image")
    try:
        with warnings.catch_warnings():      # "highly experimental" and CSA oddities
            warnings.simplefilter("ignore")
            wrapper = dicomwrappers.wrapper_from_data(ds)
            if not wrapper.is_mosaic:
                raise ValueError("nibabel does not see a MOSAIC (no CSA header with "
                                 "NumberOfImagesInMosaic)")
            data = np.asarray(wrapper.get_data())
            affine = np.array(wrapper.affine, dtype=np.float64)
    except Exception as e:  # noqa: BLE001 -- nibabel's CSA parser and reshapes
        raise library_error(path, f"Siemens MOSAIC image ({tiles}; not un-tiled)",
                            e) from e
    if data.ndim != 3:
        raise VolumeFormatError(f"{path}: MOSAIC un-tiled to shape {data.shape}: expected "
                                f"(rows, columns, slices)")
    return make_volume(path, data.transpose(2, 0, 1), to_object=LPS_TO_RAS @ affine
                       @ _SWAP_XY, frame="RAS", nan=nan)
