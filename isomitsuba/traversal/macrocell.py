"""Min-max macrocell grid for empty-space skipping.

A macrocell ("brick") groups ``brick^3`` cells. It stores the minimum and maximum of
all samples on its cells' corners, i.e. over the nodes ``[m*brick, (m+1)*brick]``
(inclusive: bricks share their boundary nodes). The trilinear interpolant inside a cell
is bounded by its corner values, so a brick with ``iso`` outside ``[min, max]`` holds no
surface and the traversal can skip it whole.

Storing min *and* max, rather than an occupancy bit per iso-value, makes the structure
independent of the iso-value: changing the iso-value rebuilds nothing, the comparison
happens in the traversal kernel against an opaque iso-value.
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
