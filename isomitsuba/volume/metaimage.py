"""MetaImage (``.mha``, or a ``.mhd`` header with its data file), read with SimpleITK.

The header's size, type and channel count are read first (``ReadImageInformation``)
and checked, then the image. ``sitk.GetArrayFromImage`` returns (Z, Y, X) arrays (x
fastest, as here). Geometry: ITK's physical space is LPS millimetres; the grid ->
LPS affine is ``Direction @ diag(Spacing)`` with ``Origin`` as translation, converted
to **RAS+** (x and y negated), the frame of the other medical readers. Several
components per pixel need ``channel``.
"""

from __future__ import annotations

import os

import numpy as np

from ._common import (channel_index, check_samples, library_error, make_volume,
                      no_channels, require)
from ..errors import VolumeDataError
from .volume import Volume

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def read_metaimage(path: str | os.PathLike, *, channel: int | None = None,
                   nan=None) -> Volume:
    """Read a MetaImage file into a :class:`Volume` (see module docstring)."""
    sitk = require("SimpleITK", package="SimpleITK", extra="itk", what="MetaImage files")
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
        size = tuple(int(n) for n in reader.GetSize())
        components = int(reader.GetNumberOfComponents())
        spacing = np.array(reader.GetSpacing(), dtype=np.float64)
        origin = np.array(reader.GetOrigin(), dtype=np.float64)
        direction = np.array(reader.GetDirection(), dtype=np.float64)
    except Exception as e:  # noqa: BLE001 -- ITK on hostile bytes: RuntimeError, ...
        raise library_error(path, "MetaImage header", e) from e
    if len(size) != 3:
        raise VolumeDataError(f"{path}: expected a 3-D MetaImage, found {len(size)}-D "
                              f"with size {size}")
    check_samples(path, size + (components,), "MetaImage", axes="X, Y, Z, components")
    if components > 1:
        index = channel_index(path, components, channel, "MetaImage file")
    else:
        no_channels(path, channel, "this MetaImage file")
    try:
        array = sitk.GetArrayFromImage(reader.Execute())
    except Exception as e:  # noqa: BLE001
        raise library_error(path, "MetaImage data", e) from e
    if components > 1:
        array = array[..., index]
    lps = np.eye(4)
    lps[:3, :3] = direction.reshape(3, 3) * spacing
    lps[:3, 3] = origin
    return make_volume(path, array, to_object=LPS_TO_RAS @ lps, frame="RAS", nan=nan)
