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
    per axis; a last brick that reaches beyond the last cell takes the nodes there are
    (as edge padding would). O(samples), vectorized: one axis at a time (Z first, so each
    pass reads a smaller array), each ``brick`` elementwise min / max of strided views
    of the samples in their own type (no float32 copy of the volume); float32 at the end, exact for every
    stored type.
    """
    if brick < 1:
        raise ValueError(f"brick size must be >= 1, got {brick}")
    values = np.asarray(values)
    nz = values.shape[0]
    mz = max(-(-(nz - 1) // brick), 1)
    my, mx = (max(-(-(n - 1) // brick), 1) for n in values.shape[1:])
    lo = np.empty((mz, my, mx), np.float32)
    hi = np.empty((mz, my, mx), np.float32)
    # One layer of bricks at a time: the temporaries are a few node planes, not a
    # fraction of the volume
    for k in range(mz):
        slab = values[k * brick:min((k + 1) * brick, nz - 1) + 1]
        for out, op in ((lo, np.minimum), (hi, np.maximum)):
            plane = op.reduce(slab, axis=0)[None]
            for axis in (1, 2):
                plane = _reduce_bricks(plane, axis, brick, op)
            out[k] = plane[0]
    return lo, hi


def _reduce_bricks(a: np.ndarray, axis: int, brick: int, op) -> np.ndarray:
    """``op`` (np.minimum / np.maximum) over the ``brick + 1`` nodes of every brick
    along ``axis`` (bricks share their boundary nodes; the last one may be shorter)."""
    a = np.moveaxis(a, axis, 0)
    nodes = a.shape[0]
    full = (nodes - 1) // brick                   # bricks with all brick + 1 nodes
    parts = []
    if full:
        # node offset o of every full brick: a strided view; brick + 1 elementwise ops
        out = op(a[0:full * brick:brick], a[1:full * brick + 1:brick])
        for o in range(2, brick + 1):
            op(out, a[o:full * brick + 1:brick], out=out)
        parts.append(out)
    if full * brick < nodes - 1:                  # a last, shorter brick
        parts.append(op.reduce(a[full * brick:], axis=0)[None])
    out = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return np.moveaxis(out, 0, axis)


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
    brick whose ``[min, max]`` contains ``iso``, as a safe lower bound; 0 for those
    bricks. uint8, same shape. Work proportional to the number of bricks (vectorized
    numpy on the iso-independent min-max bricks, never on the samples)."""
    return chebyshev_distance((mins <= iso) & (maxs >= iso), cap)


# Distances up to this are exact; beyond it a coarser grid of COARSEN^3 bricks gives
# a lower bound (chebyshev_distance)
EXACT_DISTANCE = 8
COARSEN = 4


def chebyshev_distance(reach: np.ndarray, cap: int) -> np.ndarray:
    """uint8 lower bound on the Chebyshev distance of every brick to the nearest True
    one of ``reach`` (0 there), capped at ``cap``; exact up to :data:`EXACT_DISTANCE`.

    Exact part: repeated 3x3x3 dilations (separable, in place, one pass per axis): a
    brick's distance is the number of dilations it takes to reach it. Beyond it, the
    same on the grid coarsened by :data:`COARSEN` (a coarse brick holds the surface
    where any of its bricks does): a brick in a coarse brick at coarse distance ``Dc``
    is at least ``COARSEN * Dc - (COARSEN - 1)`` bricks from every occupied one. So
    the iso-value rebuild costs ~EXACT_DISTANCE passes over the bricks, not ``cap``.
    """
    if not reach.any():
        return np.full(reach.shape, cap, dtype=np.uint8)
    exact = min(cap, EXACT_DISTANCE)
    dist = _dilation_distance(reach.copy(), exact)
    if cap <= exact or max(reach.shape) <= COARSEN:
        return dist
    # ---- The coarse lower bound, for distances beyond the exact ones
    pad = [(0, -n % COARSEN) for n in reach.shape]
    coarse = np.pad(reach, pad).reshape(
        [m for n in reach.shape for m in (-(-n // COARSEN), COARSEN)]).any(axis=(1, 3, 5))
    dc = chebyshev_distance(coarse, -(-(cap + COARSEN - 1) // COARSEN)).astype(np.int16)
    bound = np.maximum(COARSEN * dc - (COARSEN - 1), 0)
    for axis, n in enumerate(reach.shape):
        bound = np.repeat(bound, COARSEN, axis=axis)[(slice(None),) * axis + (slice(n),)]
    return np.minimum(np.maximum(dist, bound), cap).astype(np.uint8)


def _dilation_distance(reach: np.ndarray, cap: int) -> np.ndarray:
    """Exact Chebyshev distance to the True bricks of ``reach`` (modified in place),
    capped at ``cap``, by ``cap - 1`` dilations at most."""
    dist = (~reach).astype(np.uint8)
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
