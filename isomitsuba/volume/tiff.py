"""TIFF stacks (``.tif``, ``.tiff``; multi-page, ImageJ and OME-TIFF), read with tifffile.

The file's first image series is the volume; tifffile names its axes (``ZYX``,
``IYX`` for plain page stacks, ``TZCYX`` for ImageJ hyperstacks, ...). Size-1 axes are
dropped; one channel axis (``C`` or ``S``) larger than 1 needs ``channel``; the last
three remaining axes are (Z, Y, X). Spacing (X, Y, Z): OME ``PhysicalSizeX/Y/Z``, else
ImageJ's ``spacing`` (Z) with the X/Y resolution tags (1 / pixels per unit), else 1.
The series' shape and type are checked before its pages are decoded.
"""

from __future__ import annotations

import logging
import os
import re

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import (CODEC_RATIO, channel_index, check_claim, check_samples, library_error,
                      make_volume, no_channels, require)
from .volume import Volume

MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")
_CHANNEL_AXES = "CS"


def _ome_spacing(xml: str):
    """(X, Y, Z) from an OME-XML ``Pixels`` element, or None."""
    pixels = re.search(r"<(?:\w+:)?Pixels\b[^>]*>", xml or "")
    if pixels is None:
        return None
    values = [re.search(rf'PhysicalSize{a}="([^"]+)"', pixels.group(0)) for a in "XYZ"]
    if not any(values):
        return None
    return tuple(float(v.group(1)) if v else 1.0 for v in values)


def _imagej_spacing(tif):
    """(X, Y, Z) from ImageJ metadata and the resolution tags, or None."""
    meta = tif.imagej_metadata
    if not meta:
        return None
    page = tif.pages[0]
    xy = []
    for tag in ("XResolution", "YResolution"):
        value = page.tags.get(tag)
        num, den = value.value if value is not None else (1, 1)
        xy.append(den / num if num else 1.0)
    return (xy[0], xy[1], float(meta.get("spacing", 1.0)))


def read_tiff(path: str | os.PathLike, *, channel: int | None = None, nan=None) -> Volume:
    """Read a TIFF stack's first series into a :class:`Volume` (see module docstring)."""
    tifffile = require("tifffile", package="tifffile", extra="tiff", what="TIFF stacks")
    # tifffile logs every oddity of a broken file; the refusal below says what matters
    log = logging.getLogger("tifffile")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        return _read(tifffile, path, channel, nan)
    finally:
        log.setLevel(level)


def _read(tifffile, path, channel, nan) -> Volume:
    try:
        tif = tifffile.TiffFile(path)
    except Exception as e:  # noqa: BLE001 -- tifffile on hostile bytes
        raise library_error(path, "TIFF file", e) from e
    with tif:
        try:
            series = tif.series[0] if tif.series else None
            if series is None or not series.shape:
                raise VolumeFormatError(f"{path}: TIFF file holds no image series")
            shape, axes, dtype = tuple(series.shape), series.axes, np.dtype(series.dtype)
            spacing = _ome_spacing(tif.ome_metadata) if tif.is_ome else _imagej_spacing(tif)
        except VolumeFormatError:
            raise
        except Exception as e:  # noqa: BLE001
            raise library_error(path, "TIFF metadata", e) from e
        if dtype.kind not in "biuf":
            raise VolumeFormatError(f"{path}: unsupported TIFF sample type {dtype}: "
                                    f"expected integer or float")
        check_samples(path, shape, "TIFF", axes=axes)
        # The pages must hold what the series claims (ImageJ's description can claim
        # any number of images): byte for byte uncompressed, else a codec's bound
        try:
            plain = int(series.keyframe.compression) == 1
        except Exception as e:  # noqa: BLE001
            raise library_error(path, "TIFF metadata", e) from e
        check_claim(path, claimed=int(np.prod(shape, dtype=object)) * dtype.itemsize,
                    stored=os.path.getsize(path), ratio=1 if plain else CODEC_RATIO,
                    what=f"TIFF series {axes} {shape}")
        # ---------------- Axes: drop size 1, pick the channel, keep three
        index, kept = [], []
        for n, a in zip(shape, axes):
            if n == 1:
                index.append(0)
            elif a in _CHANNEL_AXES:
                index.append(channel_index(path, n, channel, f"TIFF series ({axes})"))
                channel = -1  # used
            else:
                index.append(slice(None))
                kept.append(a)
        if channel is not None and channel != -1:
            no_channels(path, channel, "this TIFF series")
        if len(kept) != 3:
            raise VolumeDataError(
                f"{path}: expected a 3-D TIFF stack, found axes {axes} with shape {shape} "
                f"({len(kept)} of size > 1 besides channels: {''.join(kept)})")
        try:
            data = series.asarray()[tuple(index)]
        except Exception as e:  # noqa: BLE001 -- codecs
            raise library_error(path, "TIFF data", e) from e
    return make_volume(path, data, spacing=spacing, nan=nan)
