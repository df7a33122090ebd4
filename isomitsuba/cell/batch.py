"""Per-cell intersection on batches of cells, for experiments, tests and benchmarks.

The traversal calls the methods inside its loop; this runs one method on many
independent cells at once, with the same float32 arithmetic as the renderer.
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

from ..grid import VALUE_EXP, pow2_scale
from .cubic import cubic_coefficients, eval_cubic


def intersect_cells(corners, iso, origin, direction, t0, t1, method="marmitt", **params):
    """First hit of each ray with the iso-surface inside its own cell.

    Parameters
    ----------
    corners : (N, 8) array
        Corner values of each cell, ordered ``c[i + 2j + 4k]`` for the corner at local
        offset ``(i, j, k)`` (x fastest, like the tensor).
    iso : float or (N,) array
        Iso-value(s).
    origin, direction : (N, 3) arrays
        The ray ``origin + t * direction`` in local cell coordinates (the cell spans
        ``[0, 1]^3``), point order (X, Y, Z).
    t0, t1 : float or (N,) arrays
        The ray interval inside the cell (e.g. its entry and exit); ``t0 > t1`` (or a
        NaN bound) is an empty interval: no hit.
    method : str
        A name from :data:`isomitsuba.cell.METHODS`; ``params`` are its parameters.

    Returns
    -------
    (N,) float64 numpy array of hit parameters ``t`` in ``[t0, t1]``, ``inf`` where none.
    Needs a Mitsuba variant to be set.

    float32 extremes: a cell whose largest ``|corner|`` or ``|iso|`` lies outside
    ``[2^-32, 2^32]`` has its values scaled by a power of two (exact) to ``[1, 2)``
    before any arithmetic, as the grid store does (:func:`~isomitsuba.grid.pow2_scale`),
    so corners up to +-3.4e38 do not overflow the cubic's coefficients; a direction
    whose largest component lies outside ``[2^-8, 2^8]`` is rescaled by a power of two
    to ``[1, 2)`` (``t`` still in the caller's units). Both are no-ops (bit for bit) for
    values and directions of ordinary size. A zero direction finds no hit.
    """
    from . import make_method
    m = make_method(method, **params)
    corners = np.asarray(corners, dtype=np.float32)
    n = len(corners)
    as_n = lambda v: np.broadcast_to(np.asarray(v, dtype=np.float32), (n,))
    origin = np.asarray(origin, dtype=np.float32).reshape(n, 3)
    direction = np.asarray(direction, dtype=np.float32).reshape(n, 3)
    iso, t0, t1 = as_n(iso), as_n(t0), as_n(t1)

    # ---- Scale each cell's values by a power of two (exact): corner - iso stays finite
    value_scale = pow2_scale(np.maximum(np.abs(corners).max(axis=1), np.abs(iso)),
                             -VALUE_EXP, VALUE_EXP)
    with np.errstate(over="ignore", under="ignore"):
        c = [mi.Float(corners[:, q] * value_scale - iso * value_scale) for q in range(8)]
    # ---- Rescale far-from-unit directions by a power of two, t by its inverse (exact)
    d_scale = pow2_scale(np.abs(direction).max(axis=1), -8, 8)
    direction = direction * d_scale[:, None]
    t0s = (t0.astype(np.float64) / d_scale).astype(np.float32)
    t1s = (t1.astype(np.float64) / d_scale).astype(np.float32)
    empty = ~(t0s <= t1s) | ~np.any(direction != 0, axis=1)

    d = mi.Vector3f(direction.T)
    start = mi.Vector3f((origin + t0s[:, None] * direction).T)   # re-based at t0
    k = cubic_coefficients(c, start, d)
    s1 = mi.Float(np.where(empty, 0, t1s - t0s).astype(np.float32))
    hit, lo, hi = m.bracket(k, mi.Float(0), s1, eval_cubic(k, mi.Float(0)), eval_cubic(k, s1))
    s = m.refine(k, lo, hi)
    hit = np.array(hit, dtype=bool) & ~empty
    t = np.where(hit, t0s + np.array(s, dtype=np.float64), np.inf) * d_scale
    return t

