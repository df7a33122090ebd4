"""Zarr and OME-Zarr stores: chunked arrays, read lazily (extra ``isomitsuba[dask]``).

A store is a folder (``name.zarr``, ``name.ome.zarr``, or any folder holding Zarr
metadata: ``.zarray`` / ``.zgroup`` for Zarr v2, ``zarr.json`` for v3) that is

- a bare 3-D array in tensor order (Z, Y, X): no geometry (spacing 1, origin 0); or
- an OME-Zarr image (NGFF 0.4 ``multiscales`` or 0.5 ``ome.multiscales``): a pyramid of
  levels, ``0`` the finest. Its axes must be ``z``, ``y``, ``x`` in that order, after
  leaving out non-spatial axes (``t``, ``c``) of length 1. A level's ``scale`` is the
  node spacing and its ``translation`` the position of node (0, 0, 0) (OME-Zarr places
  a sample's value at ``index * scale + translation``, as isomitsuba's node-centred
  grids do), both turned into point order (X, Y, Z).

:func:`open_zarr` gives the chosen level as a dask array (nothing read yet: each
distributed brick reads its own chunks, see ``isomitsuba/distributed``);
:func:`read_zarr` reads it into a :class:`Volume` (the registry's reader). The level
is ``level`` or, with a ``memory`` budget in bytes, the finest level whose float32
samples fit in it (default: level 0).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import MissingReaderError
from .volume import MAX_SAMPLES, Volume

FORMAT_NAMES = ("Zarr",)           # its name in the registry (readers.FORMATS)
METADATA = (".zarray", ".zgroup", "zarr.json")
SPATIAL = ("z", "y", "x")
BYTES_PER_SAMPLE = 4        # float32, as a Volume holds them


def is_store(path) -> bool:
    """Whether ``path`` is a folder with Zarr metadata at its top."""
    path = Path(path)
    return path.is_dir() and any((path / m).is_file() for m in METADATA)


def _zarr():
    try:
        import zarr
    except ImportError as e:
        raise MissingReaderError(f"reading Zarr stores needs the zarr package ({e}); "
                                 f"install the extra: pip install 'isomitsuba[dask]'") from e
    return zarr


@dataclass(frozen=True)
class Level:
    """One pyramid level: its array path in the store, its shape (Z, Y, X) and geometry
    in point order (X, Y, Z)."""

    path: str
    shape: tuple
    spacing: tuple
    origin: tuple


@dataclass
class ZarrSource:
    """An opened store: its levels, the chosen one, and that level as a dask array."""

    path: Path
    levels: list
    level: int
    array: object            # dask.array.Array, (Z, Y, X)

    @property
    def spacing(self):
        return self.levels[self.level].spacing

    @property
    def origin(self):
        return self.levels[self.level].origin


def _multiscales(attrs) -> list | None:
    """The ``multiscales`` list of NGFF 0.4 (top level) or 0.5 (under ``ome``)."""
    if "multiscales" in attrs:
        return attrs["multiscales"]
    ome = attrs.get("ome")
    if isinstance(ome, dict) and "multiscales" in ome:
        return ome["multiscales"]
    return None


def _transform(dataset, kind, n):
    for t in dataset.get("coordinateTransformations", []):
        if t.get("type") == kind:
            return [float(v) for v in t[kind]]
    return [1.0 if kind == "scale" else 0.0] * n


def _levels(path, group, multiscales) -> tuple[list, list]:
    """(levels, indexer keeping the spatial axes) of an OME-Zarr image group."""
    ms = multiscales[0]
    axes = [a["name"] if isinstance(a, dict) else str(a) for a in ms.get("axes", SPATIAL)]
    datasets = ms.get("datasets") or []
    if not datasets:
        raise VolumeFormatError(f"{path}: OME-Zarr multiscales lists no datasets")
    first = group[datasets[0]["path"]]
    if len(axes) != first.ndim:
        raise VolumeFormatError(f"{path}: OME-Zarr axes {axes} do not match the array's "
                                f"{first.ndim} dimensions")
    keep, index = [], []
    for i, (name, n) in enumerate(zip(axes, first.shape)):
        if name in SPATIAL:
            keep.append(i)
            index.append(slice(None))
        elif n == 1:
            index.append(0)
        else:
            raise VolumeDataError(
                f"{path}: expected a 3-D volume with axes z, y, x; axis {name!r} has "
                f"{n} entries (axes {', '.join(axes)}, shape {first.shape}): extract "
                f"one {name} first")
    if [axes[i] for i in keep] != list(SPATIAL):
        raise VolumeDataError(
            f"{path}: expected a 3-D volume with axes z, y, x in that order, found "
            f"{', '.join(axes)} (shape {first.shape})")
    levels = []
    for ds in datasets:
        arr = group[ds["path"]]
        scale = [_transform(ds, "scale", arr.ndim)[i] for i in keep]
        shift = [_transform(ds, "translation", arr.ndim)[i] for i in keep]
        levels.append(Level(ds["path"], tuple(arr.shape[i] for i in keep),
                            tuple(scale[::-1]), tuple(shift[::-1])))
    return levels, tuple(index)


def _choose(path, levels, level, memory) -> int:
    if level is not None and memory is not None:
        raise VolumeFormatError(f"{path}: give level or memory, not both")
    sizes = ", ".join(f"{i}: {'x'.join(map(str, l.shape[::-1]))}"
                      for i, l in enumerate(levels))
    if level is not None:
        if not (isinstance(level, (int, np.integer)) and 0 <= level < len(levels)):
            raise VolumeFormatError(f"{path}: level {level!r} out of range: the store has "
                                    f"levels 0..{len(levels) - 1} (X x Y x Z: {sizes})")
        return int(level)
    if memory is not None:
        for i, l in enumerate(levels):
            if int(np.prod(l.shape)) * BYTES_PER_SAMPLE <= memory:
                return i
        raise VolumeFormatError(f"{path}: no level fits in {int(memory)} bytes of float32 "
                                f"samples (levels, X x Y x Z: {sizes})")
    return 0


def open_zarr(path: str | os.PathLike, *, level=None, memory=None) -> ZarrSource:
    """Open a Zarr / OME-Zarr store lazily (see the module docstring)."""
    import dask.array as da

    zarr = _zarr()
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "Zarr store not found", str(path))
    try:
        node = zarr.open(str(path), mode="r")
    except Exception as e:          # zarr raises a variety of errors for a bad store
        raise VolumeFormatError(f"{path}: not a readable Zarr store: {e}") from e
    if isinstance(node, zarr.Array):
        if node.ndim != 3:
            raise VolumeDataError(f"{path}: expected a 3-D array in (Z, Y, X) order, found "
                                  f"{node.ndim}-D with shape {node.shape}")
        levels, index = [Level("", tuple(node.shape), (1.0,) * 3, (0.0,) * 3)], None
        arrays = [node]
    else:
        multiscales = _multiscales(dict(node.attrs))
        if not multiscales:
            names = sorted(node.array_keys()) if hasattr(node, "array_keys") else []
            raise VolumeFormatError(
                f"{path}: a Zarr group without OME-Zarr multiscales metadata; open one of "
                f"its arrays instead ({', '.join(f'{path}/{n}' for n in names) or 'none'})")
        levels, index = _levels(path, node, multiscales)
        arrays = [node[l.path] for l in levels]
    chosen = _choose(path, levels, level, memory)
    array = da.from_zarr(arrays[chosen])
    if index is not None:
        array = array[index]
    kind = np.dtype(array.dtype)
    if kind.kind not in "biuf":
        raise VolumeFormatError(f"{path}: unsupported Zarr dtype {kind}: expected bool, "
                                f"integer or float")
    return ZarrSource(path, levels, chosen, array)


def read_zarr(path: str | os.PathLike, *, level=None, memory=None, nan=None) -> Volume:
    """Read one level of a Zarr / OME-Zarr store into a :class:`Volume` (``nan``: the
    value of NaN / inf samples, as for every reader; default: refused)."""
    source = open_zarr(path, level=level, memory=memory)
    count = int(np.prod(source.array.shape))
    if count > MAX_SAMPLES:
        raise VolumeDataError(
            f"{path}: level {source.level} has {count} samples, more than the limit of "
            f"{MAX_SAMPLES} for one process: choose a coarser level (level= or memory=) "
            f"or render it distributed (isomitsuba render --bricks)")
    try:
        return Volume(np.asarray(source.array.compute()), spacing=source.spacing,
                      origin=source.origin, nan=nan)
    except VolumeDataError as e:
        raise VolumeDataError(f"{path}: {e}") from e
