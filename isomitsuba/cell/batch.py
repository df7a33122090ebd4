"""Per-cell intersection on batches of cells, for experiments, tests and benchmarks.

The traversal calls the methods inside its loop; this runs one method on many
independent cells at once, with the same float32 arithmetic as the renderer.
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np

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
        The ray interval inside the cell (e.g. its entry and exit).
    method : str
        A name from :data:`isomitsuba.cell.METHODS`; ``params`` are its parameters.

    Returns
    -------
    (N,) float64 numpy array of hit parameters ``t`` in ``[t0, t1]``, ``inf`` where none.
    Needs a Mitsuba variant to be set.
    """
    from . import make_method
    m = make_method(method, **params)
    corners = np.asarray(corners, dtype=np.float32)
    n = len(corners)
    as_n = lambda v: np.broadcast_to(np.asarray(v, dtype=np.float32), (n,))
    origin = np.asarray(origin, dtype=np.float32).reshape(n, 3)
    direction = np.asarray(direction, dtype=np.float32).reshape(n, 3)
    iso, t0, t1 = as_n(iso), as_n(t0), as_n(t1)

    c = [mi.Float(corners[:, q] - iso) for q in range(8)]
    d = mi.Vector3f(direction.T)
    start = mi.Vector3f((origin + t0[:, None] * direction).T)   # re-based at t0
    k = cubic_coefficients(c, start, d)
    s1 = mi.Float(t1 - t0)
    hit, lo, hi = m.bracket(k, mi.Float(0), s1, eval_cubic(k, mi.Float(0)), eval_cubic(k, s1))
    s = m.refine(k, lo, hi)
    t = np.where(np.array(hit, dtype=bool), t0 + np.array(s, dtype=np.float64), np.inf)
    return t
