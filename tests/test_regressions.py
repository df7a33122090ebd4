"""Regression tests for documented fixes that no other test pins down: each fails when
its fix is undone (the mutant named in the docstring, ``scripts/mutants.py``).

The fixes of ``docs/robustness.md`` ("Bugs found and fixed") and where their tests are:

1. marmitt refine, 12 steps: ``test_stability.py::test05`` (mutant ``marmitt-refine-8``);
2. late hits from a fixed bracket widening: ``test_stability.py::test09``
   (``refine-fixed-slack``);
3. the derivative's discriminant scaled: test11 here, at the method itself
   (``marmitt-deriv-unscaled``; ``test_stability.py::test06`` goes through
   ``intersect_cells`` and the shape, which now rescale extreme values first);
4. a zero direction is a miss: ``test_stability.py::test14`` (``zero-direction-hit``,
   equivalent: see ``docs/testing.md``);
5. march counts its steps: ``test_stability.py::test15`` (``march-accumulates``);
6. the grid-space direction normalised: ``test_stability.py::test17``
   (``direction-unnormalised``);
7. ``si.p`` placed in float64: test03 here (``si-p-float32``, ``t-residual-dropped``);
8. schwarze on the interval mapped to [0, 1]: test01 here (``schwarze-unmapped``);

and the hit's error bound, ``hit_error``'s float32 evaluation term: test02 here
(``hit-error-no-eval-term``); the step budget: ``test_bounds.py``.

Grid space: node (i, j, k) = data[k, j, i] at the point (i, j, k); cells are the
unit of every distance below.
"""

import numpy as np
import pytest

from isomitsuba.study.rays import brain_rays


def random_cells(rng, n):
    """n random cells (corners uniform in [-1, 1], iso 0), rays entering through a face
    at a uniform point, unit directions into the cell; (corners, o, d, exit)."""
    c = rng.uniform(-1, 1, (n, 8))
    o = rng.uniform(0, 1, (n, 3))
    face = rng.integers(0, 3, n)
    o[np.arange(n), face] = 0
    d = rng.normal(size=(n, 3))
    d[np.arange(n), face] = np.abs(d[np.arange(n), face])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        exit_ = np.where(d > 0, (1 - o) / d, np.where(d < 0, -o / d, np.inf)).min(1)
    return c, o, d, exit_


def corner_weights(u):
    """Trilinear weights (8, N) of corners c[i + 2j + 4k] at local points u (3, N)."""
    w = np.ones((8, u.shape[1]))
    for m in range(8):
        for a, bit in enumerate((m & 1, (m >> 1) & 1, (m >> 2) & 1)):
            w[m] *= u[a] if bit else 1 - u[a]
    return w


def test01_schwarze_does_not_depend_on_the_direction_length(mi):
    """Fix #8: schwarze solves on the cell's interval mapped to [0, 1], so scaling the
    direction by k (and the interval by 1/k) changes nothing but rounding. 20000 random
    cells through ``intersect_cells`` with directions 1000x shorter and 1000x longer:
    hit/miss identical (the claim), depth (t * |d|, cells) p99 <= 1e-3 and max <= 0.03
    (measured p99 4.9e-4, max 1.3e-2: the closed form's conditioning; about 2x). Without
    the mapping, 1000x shorter directions change 2345 hit/miss answers (p99 0.43)."""
    from isomitsuba.cell import intersect_cells
    c, o, d, exit_ = random_cells(np.random.default_rng(5), 20000)
    base = intersect_cells(c, 0.0, o, d, 0.0, exit_, "schwarze")
    assert np.isfinite(base).sum() > 5000
    for k in (1e-3, 1e3):
        t = intersect_cells(c, 0.0, o, d * k, 0.0, exit_ / k, "schwarze") * k
        assert np.array_equal(np.isfinite(t), np.isfinite(base)), k
        both = np.isfinite(t)
        dt = np.abs(t[both] - base[both])
        assert np.percentile(dt, 99) <= 1e-3 and dt.max() <= 0.03, (k, dt.max())


def test02_hit_error_covers_the_float32_evaluation(mi):
    """hit_error's 4e-6 S term (S: the cell's largest |corner - iso|) bounds the float32
    evaluation of the field; it matters where the values are large against the gradient
    at the hit. Field K (x - 3.5)(y - 3.5), K = 1e6, iso 10 (a saddle: |grad f| ~ 6e3
    at the hits, S ~ 2.5e5), 8^3 nodes; 20000 rays at the branch near the saddle, rays
    spawned (``bridge.spawn_ray``, as the integrators do) into the incoming side: no
    spawned ray hits the surface within 1e-3 cells (the other branch is >= 6e-3 away).
    Without the term the offset is ~20x smaller and 43 of them do."""
    import drjit as dr  # noqa: F401
    from isomitsuba.integrators import bridge
    from isomitsuba.shape import IsoSurface
    n, K, c = 8, 1e6, 1e-5
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    iso = IsoSurface({"data": (K * (x - 3.5) * (y - 3.5)).astype(np.float32),
                      "iso": K * c, "traversal": "dda"})
    rng = np.random.default_rng(0)
    m = 20000
    a = rng.uniform(0.003, 0.05, m) * rng.choice([-1, 1], m)
    target = np.stack([3.5 + a, 3.5 + c / a, rng.uniform(1, 6, m)], 1)
    ang = rng.uniform(0, 2 * np.pi, m)
    d = np.stack([np.cos(ang), np.sin(ang), rng.uniform(-0.3, 0.3, m)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = target - 0.7 * d
    ray = mi.Ray3f(mi.Point3f(o.astype(np.float32).T), mi.Vector3f(d.astype(np.float32).T))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    hit = np.isfinite(np.array(pi.t))
    assert hit.sum() > 19000
    n_ = np.array(si.n).T
    facing = np.where(((n_ * d).sum(1) < 0)[:, None], n_, -n_)
    w = rng.normal(size=(m, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where(((w * facing).sum(1) < 0)[:, None], -w, w)
    spawned = bridge.spawn_ray(si, mi.Vector3f(w.astype(np.float32).T), [iso])
    t = np.array(iso.ray_intersect_preliminary(spawned).t)
    self_hits = hit & (t < 1e-3)
    assert self_hits.sum() == 0, np.flatnonzero(self_hits)[:10]


@pytest.mark.parametrize("distance", [1e4, 1e5])
def test03_hit_points_lie_on_the_surface_for_far_cameras(mi, distance):
    """Fix #7: the hit keeps the float32 rounding residual of t, and si.p is placed in
    float64 grid space. Plane x = 5.3 (field x on 12^3 nodes), cameras ``distance``
    cells away (ulp(t)/2 is 4.9e-4 cells at 1e4, 3.9e-3 at 1e5): |si.p.x - 5.3| <= 2e-6
    cells (the float32 rounding of a coordinate ~5 is 2.4e-7; measured max 4.8e-7).
    ``si.p = ray(t)`` in float32, or the residual dropped, puts it ~1e-3 cells off."""
    from isomitsuba.shape import IsoSurface
    n = 12
    data = np.broadcast_to(np.arange(n, dtype=np.float32), (n, n, n)).copy()
    iso = IsoSurface({"data": data, "iso": 5.3})
    rng = np.random.default_rng(3)
    target = np.stack([np.full(2000, 5.3), rng.uniform(1, 10, 2000), rng.uniform(1, 10, 2000)], 1)
    u = rng.normal(size=(2000, 3)) * [0.3, 1, 1] - [1, 0, 0]     # from the -x side
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = target + distance * u
    d = -u
    ray = mi.Ray3f(mi.Point3f(o.astype(np.float32).T), mi.Vector3f(d.astype(np.float32).T))
    si = iso.compute_surface_interaction(ray, iso.ray_intersect_preliminary(ray))
    x = np.array(si.p)[0]
    assert np.isfinite(np.array(si.t)).all()
    assert np.abs(x - 5.3).max() <= 2e-6


def test04_schwarze_exact_zero_at_the_entry_is_the_first_root(mi):
    """An exact zero at the cell entry is the first root, for schwarze as for the
    other methods (docs/robustness.md, conventions). Field x (y - b)(z - e), iso 0,
    ray from the corner (0, 0, 0) along the diagonal: roots at 0, b sqrt 3 and
    e sqrt 3; the closed form alone rounds the root at 0 to either side (1323 of 2000
    cells lost it)."""
    from isomitsuba.cell import intersect_cells
    rng = np.random.default_rng(6)
    b, e = rng.uniform(0.1, 0.5, 2000), rng.uniform(0.6, 0.95, 2000)
    c = np.zeros((2000, 8))
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                c[:, i + 2 * j + 4 * k] = i * (j - b) * (k - e)
    d = np.tile(np.ones(3) / np.sqrt(3), (2000, 1))
    t = intersect_cells(c, 0.0, np.zeros((2000, 3)), d, 0.0, np.sqrt(3), "schwarze")
    assert (t == 0).all()


@pytest.mark.parametrize("method", ["linear", "neubauer"])
def test05_interpolated_hits_stay_in_their_interval(mi, method):
    """The secant point is clamped to its bracket (rounding can put it an ulp outside):
    cells with a root within 1e-9 .. 1e-6 of a face (``cells_root_near_face`` of the
    robustness report): every hit's local parameter lies in [0, s1] exactly, s1 the
    float32 interval length."""
    from isomitsuba.cell import intersect_cells
    rng = np.random.default_rng(1)
    n = 20000
    c, o, d, exit_ = random_cells(rng, n)
    # The iso-value: the field within 1e-9 .. 1e-6 of the exit face
    s_root = exit_ * (1 - 10 ** rng.uniform(-9, -6, n))
    iso = (corner_weights((o + s_root[:, None] * d).T) * c.T).sum(0)
    t = intersect_cells(c, iso, o, d, 0.0, exit_, method)
    s1 = np.float32(exit_).astype(np.float64)
    fin = np.isfinite(t)
    assert fin.sum() > n / 2
    assert (t[fin] >= 0).all() and (t[fin] <= s1[fin]).all()


def test06_grid_normals_interpolate_vertex_gradients_trilinearly(mi):
    """``interpolated_gradient`` is the trilinear interpolant of the 8 corner
    gradients: against numpy at 1000 random points with random gradients (float32,
    1e-5)."""
    import drjit as dr  # noqa: F401
    from isomitsuba.cell.normals import interpolated_gradient
    rng = np.random.default_rng(2)
    g = rng.normal(size=(8, 3, 1000))
    u = rng.uniform(0, 1, (3, 1000))
    got = interpolated_gradient([[mi.Float(g[m, a]) for a in range(3)] for m in range(8)],
                                [mi.Float(u[a]) for a in range(3)])
    expected = np.einsum("mn,man->an", corner_weights(u), g)
    assert np.abs(np.array([np.array(v) for v in got]) - expected).max() < 1e-5


def test07_hit_error_covers_the_float32_world_point(mi):
    """hit_error's ``2^-23 max|p|`` term: a grid far from the world origin (a 16^3 ball
    of radius 5.3 cells, cells of 0.01 units, placed at (1000, 1000, 1000), so si.p's
    float32 rounding is ~6e-3 cells). 5000 camera hits, rays spawned into the incoming
    side with ``bridge.spawn_ray``: none hits the ball within 0.05 cells. Without the
    term 1609 of 4869 do."""
    from isomitsuba.integrators import bridge
    from isomitsuba.shape import IsoSurface
    n, shift, h = 16, 1e3, 1e-2
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    ball = 5.3 - np.sqrt((x - 7.5) ** 2 + (y - 7.5) ** 2 + (z - 7.5) ** 2)
    iso = IsoSurface({"data": ball.astype(np.float32), "iso": 0.0,
                      "to_world": mi.ScalarTransform4f().translate([shift] * 3).scale(h)})
    rng = np.random.default_rng(0)
    m = 5000
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = shift + h * (7.5 + rng.uniform(-4, 4, (m, 3)) - 30 * u)
    ray = mi.Ray3f(mi.Point3f(o.astype(np.float32).T), mi.Vector3f(u.astype(np.float32).T))
    si = iso.compute_surface_interaction(ray, iso.ray_intersect_preliminary(ray))
    hit = np.isfinite(np.array(si.t))
    assert hit.sum() > 4500
    n_ = np.array(si.n).T
    facing = np.where(((n_ * u).sum(1) < 0)[:, None], n_, -n_)
    w = rng.normal(size=(m, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where(((w * facing).sum(1) < 0)[:, None], -w, w)
    spawned = bridge.spawn_ray(si, mi.Vector3f(w.astype(np.float32).T), [iso])
    t_cells = np.array(iso.ray_intersect_preliminary(spawned).t) / h
    assert (hit & (t_cells < 0.05)).sum() == 0


def test08_no_hit_beyond_maxt(mi):
    """A hit is reported only within [0, ray.maxt]: 20000 BrainSmall rays (iso 65.5)
    traced again with maxt at their hit's t and 1 .. 5 float32 ulps below it: every
    reported t <= maxt. The traversal stops at maxt, but the refinement can place a
    root a few ulps past it (without the final check, 265 such hits with marmitt)."""
    from isomitsuba.data import brainsmall_path
    from isomitsuba.shape import IsoSurface
    o, d = brain_rays(np.random.default_rng(4), 20000, spread=50)
    surf = IsoSurface({"filename": brainsmall_path(), "iso": 65.5})
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    t = np.array(surf.ray_intersect_preliminary(ray).t)
    hit = np.isfinite(t)
    assert hit.sum() > 8000
    maxt = np.where(hit, t, 1).astype(np.float32)
    for _ in range(6):
        ray.maxt = mi.Float(maxt)
        t2 = np.array(surf.ray_intersect_preliminary(ray).t)
        assert not (np.isfinite(t2) & (t2 > maxt)).any()
        maxt = np.nextafter(maxt, np.float32(0))


def test09_isopath_russian_roulette_matches_path(mi):
    """isopath is Mitsuba's path estimator, Russian roulette included: on the Cornell
    box (native shapes, 32^2, 16 spp) with rr_depth 1 and max_depth 8 it gives Mitsuba's
    ``path`` image (measured: mean |difference| 2.3e-9). Survivors not reweighted by
    1 / q darken it by 14 % (mean |difference| 0.015)."""
    sc = mi.cornell_box()
    sc["sensor"]["film"]["width"] = sc["sensor"]["film"]["height"] = 32
    sc["sensor"]["sampler"]["sample_count"] = 16
    scene = mi.load_dict(sc)
    render = lambda kind: np.array(mi.render(scene, integrator=mi.load_dict(
        {"type": kind, "max_depth": 8, "rr_depth": 1})))
    ref, got = render("path"), render("isopath")
    assert np.allclose(got.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=1e-4)
    assert np.abs(got - ref).mean() < 1e-6


def test10_triangle_test_against_float64(mi):
    """hitreuse's direct ray-triangle test (Moller-Trumbore, edges widened by
    EDGE_MARGIN) against a float64 test, for rays at a sphere mesh tested against the
    triangle they hit, its neighbour in the list or a random one: the answers agree wherever the float64 hit point is more
    than 1e-4 (barycentric) from an edge, in front of the origin."""
    from isomitsuba import hitreuse
    from isomitsuba.objectscene import uv_sphere
    v, f = uv_sphere(1.0, 24, 12)
    mesh = mi.Mesh("ball", len(v), len(f))
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(v.astype(np.float32).ravel())
    params["faces"] = mi.UInt32(f.astype(np.uint32).ravel())
    params.update()
    table = hitreuse.TriangleTable.of_scene(mi.load_dict({"type": "scene", "ball": mesh}))
    # (rays that miss the mesh get index MISS, replaced by a random triangle below)
    rng = np.random.default_rng(1)
    n = 20000
    o = rng.normal(size=(n, 3)) * 0.5 + [0, 0, 4]
    d = rng.normal(size=(n, 3)) * 0.25 + [0, 0, -1]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = o.astype(np.float32), d.astype(np.float32)
    # Each ray against the triangle Embree hits, the next one in the list (a
    # neighbour: a near miss) or a random one
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    scene = mi.load_dict({"type": "scene", "ball": mesh})
    own = np.array(table.index_of(scene.ray_intersect(ray))).astype(np.int64)
    pick = rng.integers(0, 3, n)
    tri = np.where(pick == 0, own, np.where(pick == 1, own + 1, rng.integers(0, len(f), n)))
    tri = np.where((tri >= 0) & (tri < len(f)), tri, rng.integers(0, len(f), n))
    hit, t, b1, b2 = table.intersect(ray, mi.UInt32(tri.astype(np.uint32)), True)
    # float64 Moller-Trumbore
    p0, p1, p2 = (v[f[tri, k]].astype(np.float32).astype(np.float64) for k in range(3))
    e1, e2 = p1 - p0, p2 - p0
    od, dd = o.astype(np.float64), d.astype(np.float64)
    pv = np.cross(dd, e2)
    det = (e1 * pv).sum(1)
    tv = od - p0
    qv = np.cross(tv, e1)
    with np.errstate(divide="ignore", invalid="ignore"):   # rays parallel to a triangle
        c1 = (tv * pv).sum(1) / det
        c2 = (dd * qv).sum(1) / det
        tt = (e2 * qv).sum(1) / det
    inside = (c1 >= 0) & (c2 >= 0) & (c1 + c2 <= 1) & (tt > 0)
    clear = (np.minimum(np.minimum(np.abs(c1), np.abs(c2)), np.abs(1 - c1 - c2)) > 1e-4) \
        & (np.abs(tt) > 1e-4)
    hit = np.array(hit)
    assert inside[clear].sum() > 50 and (~inside[clear]).sum() > 1000
    assert np.array_equal(hit[clear], inside[clear])


@pytest.mark.parametrize("scale", [1e-25, 1e20])
def test11_marmitt_bracket_at_extreme_value_scales(mi, scale):
    """Fix #3 at the method itself (``intersect_cells`` and the grid store now rescale
    extreme values first, so only a direct call sees them): marmitt's bracket on the
    saddle (x - 0.5)(y - 0.5) times ``scale``, iso -0.04 scale, ray (0, 1, 0.5) +
    t (1, -1, 0) (crossings at 0.3 and 0.7, both ends on one side): the first crossing
    is bracketed. Without scaling the derivative's coefficients its discriminant
    (~scale^2) leaves float32's range and the pair is missed."""
    from isomitsuba.cell import make_method
    from isomitsuba.cell.cubic import cubic_coefficients, eval_cubic
    from isomitsuba.study import cases as R
    n = 1024                       # wide kernels: Dr.Jit's worker threads flush denormals
    c = R.corners_of(lambda x, y, z: scale * (x - 0.5) * (y - 0.5), 1)[0] + 0.04 * scale
    k = cubic_coefficients([mi.Float(np.full(n, v, np.float32)) for v in c],
                           mi.Vector3f(0, 1, 0.5), mi.Vector3f(1, -1, 0))
    s0, s1 = mi.Float(0), mi.Float(1)
    hit, lo, hi = make_method("marmitt").bracket(k, s0, s1, eval_cubic(k, s0),
                                                 eval_cubic(k, s1))
    assert np.array(hit).all()
    assert (np.array(lo) <= 0.3).all() and (np.array(hi) >= 0.3).all()
    assert (np.array(hi) < 0.7).all()
