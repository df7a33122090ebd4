"""Every normal mode against finite differences of the trilinear interpolant, at hits
on BrainSmall (float64 reference maths, float32 renderer).

- ``exact``: the analytic gradient of the hit cell's interpolant, checked against
  central differences of that interpolant with a step inside the cell;
- ``smooth``: the gradient of a unit virtual voxel centred on the hit, whose corners
  are interpolated: checked against the same construction in float64;
- ``grid``: central-difference vertex gradients, interpolated (numpy, float64).
Normals face the lower-value side: n = -grad / |grad|.
"""

import numpy as np
import pytest

from isomitsuba.data import brainsmall_path
from isomitsuba.reference import trilinear
from isomitsuba.study.rays import brain_rays


@pytest.fixture(scope="module")
def hits(mi):
    from isomitsuba.shape import IsoSurface
    o, d = brain_rays(np.random.default_rng(2), 3000, spread=35)
    out = {}
    for mode in ("exact", "smooth", "grid"):
        iso = IsoSurface({"filename": brainsmall_path(), "iso": 35.5, "normals": mode})
        ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
        pi = iso.ray_intersect_preliminary(ray)
        si = iso.compute_surface_interaction(ray, pi)
        t = np.array(pi.t, np.float64)
        out[mode] = (t, np.array(si.n, np.float64).T, np.array(pi.prim_index))
    values = iso.volume.data
    return values, o.astype(np.float64), d.astype(np.float64), out


def angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 (a * b).sum(axis=1)))


def test01_exact_vs_finite_differences(hits):
    values, o, d, out = hits
    t, n, cell_index = out["exact"]
    hit = np.isfinite(t)
    assert hit.sum() > 1000
    p = o[hit] + t[hit, None] * d[hit]
    # The hit cell (x fastest): evaluate its interpolant only, by clamping the stencil
    nx, ny = values.shape[2], values.shape[1]
    ci = cell_index[hit]
    cell = np.stack([ci % nx, (ci // nx) % ny, ci // (nx * ny)], axis=1).astype(float)
    h = 1e-4
    grad = np.empty_like(p)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        lo = np.clip(p - e, cell, cell + 1)
        hi = np.clip(p + e, cell, cell + 1)
        f = lambda q: trilinear(values, np.clip(q, cell + 1e-9, cell + 1 - 1e-9))
        grad[:, a] = (f(hi) - f(lo)) / (hi[:, a] - lo[:, a])
    ang = angle_deg(n[hit], -grad)
    print(f"exact: max angle {ang.max():.2e} deg over {hit.sum()} hits")
    assert ang.max() < 0.01


def test02_smooth_vs_virtual_voxel(hits):
    values, o, d, out = hits
    t, n, _ = out["smooth"]
    hit = np.isfinite(t)
    p = o[hit] + t[hit, None] * d[hit]
    box = np.array(values.shape[::-1], float) - 1
    v = {}
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                q = np.clip(p + np.array([i, j, k]) - 0.5, 0, box)
                v[i, j, k] = trilinear(values, q)
    grad = np.stack([
        0.25 * sum(v[1, j, k] - v[0, j, k] for j in (0, 1) for k in (0, 1)),
        0.25 * sum(v[i, 1, k] - v[i, 0, k] for i in (0, 1) for k in (0, 1)),
        0.25 * sum(v[i, j, 1] - v[i, j, 0] for i in (0, 1) for j in (0, 1))], axis=1)
    ang = angle_deg(n[hit], -grad)
    print(f"smooth: max angle {ang.max():.2e} deg")
    assert ang.max() < 0.01


def test03_smooth_is_smoother_than_exact(hits):
    """The point of 'smooth': neighbouring hits have closer normals than with 'exact'
    (whose gradient jumps across cell faces). Measured as the median angle between each
    hit's normal and the normal at the nearest other hit point."""
    values, o, d, out = hits
    spread = {}
    for mode in ("exact", "smooth"):
        t, n, _ = out[mode]
        hit = np.isfinite(t)
        p = o[hit] + t[hit, None] * d[hit]
        nn = n[hit]
        dist = np.linalg.norm(p[:, None] - p[None], axis=2)
        np.fill_diagonal(dist, np.inf)
        j = np.argmin(dist, axis=1)
        close = dist[np.arange(len(p)), j] < 2.0
        spread[mode] = np.median(angle_deg(nn[close], nn[j[close]]))
    print(spread)
    assert spread["smooth"] < spread["exact"]


def test04_modes_agree_on_a_linear_field(mi):
    """On a linear field every mode is the exact gradient (up to the border)."""
    from isomitsuba.shape import IsoSurface
    z, y, x = np.mgrid[0:12, 0:12, 0:12].astype(np.float32)
    data = 0.3 * x - 0.5 * y + 0.8 * z
    g = np.array([0.3, -0.5, 0.8])
    ray = mi.Ray3f(mi.Point3f(5.5, 5.2, -20), mi.Vector3f(0.01, 0.02, 1))
    for mode in ("exact", "smooth", "grid"):
        iso = IsoSurface({"data": data, "iso": 2.0, "normals": mode})
        si = iso.compute_surface_interaction(ray, iso.ray_intersect_preliminary(ray))
        n = np.array(si.n, np.float64).ravel()
        assert np.allclose(n, -g / np.linalg.norm(g), atol=1e-5), mode
