"""HDF5 datasets (``.h5``, ``.hdf5``, ``.hdf``), read with h5py: ``file.h5:/group/dataset``.

Without ``:/path`` the file must hold exactly one dataset of three or more dimensions
(else the error lists those it holds). Tensor order: the dataset's own C order is
taken as (Z, Y, X) (as ``.npy``; size-1 axes beyond three dropped). Geometry: the
dataset's ``element_size_um`` attribute (ilastik / Fiji, in (Z, Y, X) order,
micrometres) or a ``spacing`` attribute in (X, Y, Z) order gives the spacing; the
shape and type are checked before any data are read, and the dataset's stored bytes
must be able to hold its shape (byte for byte, or 4096:1 through a compression filter):
a dataset never written (all fill value) is refused rather than allocated.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import VolumeFormatError
from ._common import (CODEC_RATIO, check_claim, check_samples, drop_size1, library_error,
                      make_volume, require)
from .volume import Volume

MAGIC = b"\x89HDF\r\n\x1a\n"


def _datasets(h5py, group) -> list[str]:
    """Paths of the datasets of 3 or more dimensions under ``group``."""
    found = []
    group.visititems(lambda name, obj: found.append("/" + name)
                     if isinstance(obj, h5py.Dataset) and obj.ndim >= 3 else None)
    return found


def _spacing(path, ds):
    """Spacing (X, Y, Z) from the dataset's attributes, or None."""
    for key, reverse in (("element_size_um", True), ("spacing", False)):
        if key in ds.attrs:
            value = np.asarray(ds.attrs[key], dtype=np.float64).reshape(-1)
            if value.size != 3:
                raise VolumeFormatError(f"{path}: HDF5 attribute {key} must hold 3 "
                                        f"numbers, found {value.tolist()}")
            return tuple(value[::-1] if reverse else value)
    return None


def read_hdf5(path: str | os.PathLike, *, member: str | None = None, nan=None) -> Volume:
    """Read dataset ``member`` (the only 3-D one when None) of an HDF5 file."""
    h5py = require("h5py", package="h5py", extra="hdf5", what="HDF5 files")
    try:
        f = h5py.File(path, "r")
    except Exception as e:  # noqa: BLE001 -- the HDF5 library on hostile bytes
        raise library_error(path, "HDF5 file", e) from e
    with f:
        try:
            if member is None:
                found = _datasets(h5py, f)
                if len(found) != 1:
                    raise VolumeFormatError(
                        f"{path}: HDF5 file holds {len(found)} datasets of 3 or more "
                        f"dimensions ({', '.join(found) or 'none'}): name one as "
                        f"FILE.h5:/PATH")
                member = found[0]
            where = f"{path}:{member}"
            ds = f.get(member)
            if not isinstance(ds, h5py.Dataset):
                raise VolumeFormatError(
                    f"{where}: no such HDF5 dataset; datasets of 3 or more dimensions: "
                    f"{', '.join(_datasets(h5py, f)) or 'none'}")
            if ds.dtype.kind not in "biuf":
                raise VolumeFormatError(f"{where}: unsupported HDF5 data type {ds.dtype}: "
                                        f"expected bool, integer or float")
            spatial = drop_size1(where, ds.shape, "HDF5 dataset in (Z, Y, X) order")
            check_samples(where, spatial[::-1], "HDF5")
            # h5py allocates the whole array: the stored bytes must be able to hold it
            # (a dataset never written reads as its fill value from a tiny file)
            check_claim(where, claimed=int(np.prod(ds.shape, dtype=object))
                        * ds.dtype.itemsize, stored=int(ds.id.get_storage_size()),
                        ratio=1 if ds.compression is None else CODEC_RATIO,
                        what=f"HDF5 dataset of shape {ds.shape} {ds.dtype}")
            spacing = _spacing(where, ds)
            data = np.asarray(ds[()]).reshape(spatial)
        except VolumeFormatError:
            raise
        except Exception as e:  # noqa: BLE001 -- h5py / HDF5 filters: anything
            raise library_error(path, "HDF5 data", e) from e
    return make_volume(where, data, spacing=spacing, nan=nan)
