"""Ray builders of the tests and studies (numpy; grid space unless said otherwise).

Conventions: points and directions in point order (X, Y, Z); grid space puts node
(i, j, k) at (i, j, k); arrays of rays are (N, 3).
"""

from __future__ import annotations

import numpy as np

# BrainSmall's grid centre (128 x 128 x 84 nodes), grid space
BRAIN_CENTRE = np.array([63.5, 63.5, 41.5])


def brain_rays(rng, n: int, spread: float, distance: float = 150.0):
    """``n`` rays at BrainSmall from uniform directions ``distance`` cells from its
    centre, aimed at points uniform within ``+-spread`` cells of it: float32 origins and
    (unnormalised) directions, (N, 3) each."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (BRAIN_CENTRE + distance * u).astype(np.float32)
    d = (BRAIN_CENTRE + rng.uniform(-spread, spread, (n, 3)) - o).astype(np.float32)
    return o, d



def parallel_rays(lo: float, hi: float, count: int, direction, z0: float):
    """``count``^2 parallel rays from a square of origins ``[lo, hi]^2`` in the plane
    ``z = z0`` along ``direction``: float32 origins and directions, (N, 3) each."""
    g = np.linspace(lo, hi, count)
    x, y = np.meshgrid(g, g)
    o = np.stack([x.ravel(), y.ravel(), np.full(x.size, z0)], axis=1).astype(np.float32)
    d = np.tile(np.asarray([direction], np.float32), (len(o), 1))
    return o, d


def shape_hits(mi, shape, o, d):
    """``(t, n, p, hit_error)`` of the rays ``o + t d`` (numpy (N, 3) arrays) on the
    :class:`~isomitsuba.shape.IsoSurface` ``shape``: the preliminary ``t`` (inf: no
    hit) and the surface interaction's normal and point, (N, 3) each. Needs a variant."""
    ray = mi.Ray3f(mi.Point3f(np.asarray(o, np.float32).T),
                   mi.Vector3f(np.asarray(d, np.float32).T))
    pi = shape.ray_intersect_preliminary(ray)
    si = shape.compute_surface_interaction(ray, pi)
    return (np.array(pi.t), np.array(si.n).T, np.array(si.p).T,
            np.array(shape.hit_error(si, pi.is_valid())))
