"""The :class:`Volume` type: scalar samples on a node-centred regular grid.

Conventions (used everywhere in isomitsuba, converted only at boundaries):

- ``data`` is a C-contiguous ``float32`` array in *tensor order* ``(Z, Y, X)``: x varies
  fastest in memory, as in VolPack ``.den``, Mitsuba ``.vol`` and Dr.Jit tensors.
- ``spacing`` and ``origin`` are in *point order* ``(X, Y, Z)``, world units.
- Samples are **node-centred**: ``data[k, j, i]`` lies at ``origin + (i, j, k) * spacing``.
  A grid of ``nx`` samples along x spans ``(nx - 1) * spacing[0]`` and has ``nx - 1``
  cells. (Mitsuba's ``sdfgrid`` is node-centred too; ``gridvolume``/``Texture3f`` are
  cell-centred, with sample i at ``(i + 1/2) / n``.)
- "Grid space" (cell units) is the frame where node ``(i, j, k)`` sits at point
  ``(i, j, k)``: ``p_grid = (p_world_local - origin) / spacing``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError, VolumeDataError

# Refuse volumes beyond this many samples before allocating (4 GiB of float32).
MAX_SAMPLES = 1 << 30


def _triple(name: str, value, *, positive: bool) -> tuple[float, float, float]:
    """Validate a per-axis (X, Y, Z) triple; a scalar is broadcast to all axes."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3:
        raise VolumeDataError(f"{name} must be a scalar or 3 values (X, Y, Z), got {value!r}")
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        what = "positive and finite" if positive else "finite"
        raise VolumeDataError(f"{name} must be {what}, got {tuple(arr.tolist())}")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True, eq=False)
class Volume:
    """Scalar samples on a node-centred grid (see the module docstring for conventions).

    Parameters
    ----------
    data : array_like, shape (nz, ny, nx)
        Samples in tensor order (Z, Y, X); converted to C-contiguous float32.
    spacing : float or (sx, sy, sz)
        Distance between neighbouring nodes along X, Y, Z (world units). Default 1.
    origin : (ox, oy, oz)
        Position of node (0, 0, 0). Default (0, 0, 0).
    """

    data: np.ndarray
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        arr = np.asarray(self.data)
        if arr.ndim != 3:
            raise VolumeDataError(
                f"volume data must be a 3-D array in (Z, Y, X) order, got {arr.ndim}-D "
                f"with shape {arr.shape}")
        if min(arr.shape) < 2:
            raise VolumeDataError(
                f"volume needs at least 2 samples along every axis (one cell), got shape "
                f"(Z, Y, X) = {arr.shape}")
        if arr.size > MAX_SAMPLES:
            raise VolumeDataError(
                f"volume of {arr.size} samples exceeds the limit of {MAX_SAMPLES}")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise VolumeDataError(f"volume data must be numeric, got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        bad = ~np.isfinite(arr)
        if bad.any():
            k, j, i = np.argwhere(bad)[0]
            raise VolumeDataError(
                f"volume contains {int(bad.sum())} NaN/inf samples (first at "
                f"x={i}, y={j}, z={k}: {arr[k, j, i]}); clean the data first")
        arr.setflags(write=False)
        object.__setattr__(self, "data", arr)
        # Cached: iso-value checks (every set_iso) must not rescan the samples
        object.__setattr__(self, "_range", (float(arr.min()), float(arr.max())))
        object.__setattr__(self, "spacing", _triple("spacing", self.spacing, positive=True))
        object.__setattr__(self, "origin", _triple("origin", self.origin, positive=False))

    # ------------------------------------------------------------------ geometry
    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Number of samples along (X, Y, Z)."""
        nz, ny, nx = self.data.shape
        return nx, ny, nz

    @property
    def cells_xyz(self) -> tuple[int, int, int]:
        """Number of cells along (X, Y, Z): one fewer than samples."""
        return tuple(n - 1 for n in self.shape_xyz)

    @property
    def extent(self) -> tuple[float, float, float]:
        """World-space size of the grid along (X, Y, Z)."""
        return tuple(c * s for c, s in zip(self.cells_xyz, self.spacing))

    @property
    def value_range(self) -> tuple[float, float]:
        """(min, max) of the samples."""
        return self._range

    # ---------------------------------------------------------------- iso-value
    def check_iso(self, iso: float) -> float:
        """Return ``iso`` as a float if it lies strictly inside the data range.

        An iso-value at or outside ``[min, max]`` defines no surface (or only a
        degenerate one); that is almost always a mistake, so it is refused.
        """
        iso = float(iso)
        lo, hi = self.value_range
        if not np.isfinite(iso) or not (lo < iso < hi):
            raise ParameterError(
                f"iso-value {iso} must lie strictly within the volume's data range "
                f"({lo}, {hi})")
        return iso

    def __repr__(self) -> str:
        lo, hi = self.value_range
        return (f"Volume(shape_xyz={self.shape_xyz}, spacing={self.spacing}, "
                f"origin={self.origin}, range=[{lo:g}, {hi:g}])")
