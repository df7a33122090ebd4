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
"""

from __future__ import annotations

import numpy as np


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
