"""Min-max macrocell grid and the empty-space distance the traversal leaps by.

A macrocell ("brick") groups ``brick^3`` cells. Its minimum and maximum are taken over
all samples on its cells' corners, i.e. over the nodes ``[m*brick, (m+1)*brick]``
(inclusive: bricks share their boundary nodes). The trilinear interpolant inside a cell
is bounded by its corner values, so a brick with ``iso`` outside ``[min, max]`` holds no
surface.

The min-max grid does not depend on the iso-value and is built once. What the traversal
kernel reads is derived from it per iso-value, in a few milliseconds: for every brick
the Chebyshev (chessboard) distance, in bricks, to the nearest brick that may hold the
surface. A ray in a brick at distance ``D > 0`` can leap across the whole cube of
``(2D - 1)^3`` bricks around it, which is empty by construction. That is one byte per
brick, and far fewer loop iterations than stepping brick by brick.

:class:`Macrocell` is the traversal (``brick`` cells per brick edge), with
:class:`BrickDistance` as the skip structure of the cell loop (:mod:`.dda`);
:class:`MinMaxBricks` caches the min-max bricks of a volume per brick size, for every
traversal that needs them and for the box rays are clipped to.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import ParameterError
from ..grid import gather
from .dda import CellTraversal


def brick_minmax(values: np.ndarray, brick: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-brick (min, max) of a node grid ``values`` (Z, Y, X).

    Returns two float32 arrays of shape ``(Mz, My, Mx)`` with ``M = ceil(cells / brick)``
    per axis; bricks beyond the last cell take the border values (edge padding), which
    the traversal never visits anyway.
    """
    if brick < 1:
        raise ValueError(f"brick size must be >= 1, got {brick}")
    lo = hi = np.asarray(values, dtype=np.float32)
    for axis in range(3):
        cells = values.shape[axis] - 1
        m = -(-cells // brick)
        pad = [(0, 0)] * 3
        pad[axis] = (0, m * brick + 1 - values.shape[axis])
        lo, hi = np.pad(lo, pad, mode="edge"), np.pad(hi, pad, mode="edge")
        # Reduce the brick + 1 nodes of every brick along this axis
        take = lambda a, o: np.take(a, np.arange(m) * brick + o, axis=axis)
        lo = np.minimum.reduce([take(lo, o) for o in range(brick + 1)])
        hi = np.maximum.reduce([take(hi, o) for o in range(brick + 1)])
    return np.ascontiguousarray(lo), np.ascontiguousarray(hi)


def occupied_box(mins: np.ndarray, maxs: np.ndarray, iso: float, brick: int,
                 shape_xyz) -> tuple[list, list]:
    """Grid-space corners ``(lo, hi)`` (X, Y, Z) of the bounding box of the bricks
    whose ``[min, max]`` contains ``iso``: every crossing of the surface lies inside it,
    so rays can be clipped to it instead of to the whole grid."""
    reach = (mins <= iso) & (maxs >= iso)            # (Mz, My, Mx)
    lo, hi = [], []
    for axis, n in zip((2, 1, 0), shape_xyz):       # X, Y, Z
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(reach.any(axis=other))
        if len(hit) == 0:                            # no surface: an empty box
            return [0.0] * 3, [-1.0] * 3
        lo.append(float(hit[0] * brick))
        hi.append(float(min((hit[-1] + 1) * brick, n - 1)))
    return lo, hi


# Distances are capped (a smaller distance only means a shorter, still safe, leap); this
# bounds the rebuild time on an iso-value change and fits a byte.
MAX_DISTANCE = 32


def empty_distance(mins: np.ndarray, maxs: np.ndarray, iso: float,
                   cap: int = MAX_DISTANCE) -> np.ndarray:
    """Chebyshev distance (in bricks, capped at ``cap``) from every brick to the nearest
    brick whose ``[min, max]`` contains ``iso``; 0 for those bricks. uint8, same shape.

    Exact, by repeated 3x3x3 dilation of the occupied set (separable, in place, one
    pass per axis): a brick's distance is the number of dilations it takes to reach it.
    """
    reach = (mins <= iso) & (maxs >= iso)
    dist = (~reach).astype(np.uint8)
    if not reach.any():
        return np.full(reach.shape, cap, dtype=np.uint8)
    for _ in range(1, cap):
        if reach.all():
            break
        for axis in range(reach.ndim):
            lo = [slice(None)] * reach.ndim
            hi = [slice(None)] * reach.ndim
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            # numpy buffers overlapping operands, so these read the values before the
            # update; together they OR in both neighbours along the axis
            reach[tuple(hi)] |= reach[tuple(lo)]
            reach[tuple(lo)] |= reach[tuple(hi)]
        dist += ~reach
    return dist


class MinMaxBricks:
    """The (min, max) bricks of one volume (numpy, (Z, Y, X)), built on first use per
    brick size and kept: ``bricks(size) -> (mins, maxs)`` (:func:`brick_minmax`)."""

    def __init__(self, values: np.ndarray):
        self.values = values
        self._built = {}

    def __call__(self, size: int):
        if size not in self._built:
            self._built[size] = brick_minmax(self.values, size)
        return self._built[size]


@dataclass
class BrickDistance:
    """Skip structure of :class:`Macrocell`: per brick of ``brick``^3 cells (flat in
    (Mz, My, Mx) order over ``bricks_xyz`` = (Mx, My, Mz)), the Chebyshev distance in
    bricks to the nearest brick that may hold the iso-value (0: this one may), uint8;
    ``cells_xyz``: cells along X, Y, Z. Every field is a dataclass field (see
    :class:`~isomitsuba.grid.GridStore`)."""
    brick: int
    bricks_xyz: tuple
    cells_xyz: tuple
    distance: object = None

    def box(self, idx, iso, active):
        """The box the loop looks at for cell ``idx``: ``(occupied, lo, size)``, with
        ``lo`` and ``size`` in cells per axis. That is the cell itself where its brick
        may hold the iso-value, else the cube of bricks within Chebyshev distance
        ``D - 1`` of its brick (all empty), clipped to the grid."""
        shift = self.brick.bit_length() - 1
        bx, by, _ = self.bricks_xyz
        m = idx >> shift
        b = mi.UInt32(m.x) + bx * (mi.UInt32(m.y) + by * mi.UInt32(m.z))
        dist = mi.Int32(gather(self.distance, b, active, getattr(mi, "UInt8", None)))
        occupied = dist == 0
        cells = mi.Vector3i(self.cells_xyz)
        lo = dr.maximum((m - (dist - 1)) << shift, 0)
        hi = dr.minimum((m + dist) << shift, cells)
        return (occupied, dr.select(occupied, idx, lo),
                dr.select(occupied, mi.Vector3i(1), hi - lo))


DEFAULT_BRICK = 2      # chosen by scripts/bench_core.py (docs/results-core.md)


class Macrocell(CellTraversal):
    """DDA that leaps over cubes of empty min-max bricks of ``brick``^3 cells (distance
    field rebuilt per iso-value)."""

    name = "macrocell"
    parameters = {"brick": DEFAULT_BRICK}

    @classmethod
    def parse(cls, name, value):
        # "brick": a power of two >= 2, written as an integer
        try:
            brick = int(value)
        except (TypeError, ValueError):
            brick = 0
        if brick < 2 or brick & (brick - 1) or str(value).strip() != str(brick):
            raise ParameterError(f'isosurface: brick must be a power of two >= 2, got '
                                 f'"{value}"')
        return brick

    def build(self, values, bricks):
        # The min-max bricks stay on the CPU: the kernel reads only the distances
        # derived from them per iso-value (set_iso)
        self._mins, self._maxs = bricks(self.brick)
        self.skip = BrickDistance(self.brick, self._mins.shape[::-1],
                                  tuple(n - 1 for n in values.shape[::-1]))

    def set_iso(self, iso):
        dist = empty_distance(self._mins, self._maxs, iso).ravel()
        self.skip.distance = dr.copy(mi.UInt8(dist)) if dr.is_jit_v(mi.Float) else dist
