"""Tests of the float64 reference (isomitsuba/reference.py) against analytic fields.

Every expected value here is computed in closed form (or by brute-force sampling), never
by the code under test. Grid-space conventions: values[k, j, i] sits at (x, y, z) = (i, j, k).
"""

import numpy as np
import pytest

from isomitsuba.errors import ParameterError, VolumeDataError
from isomitsuba.reference import first_hit, first_hit_world, gradient, trilinear
from isomitsuba.study.fields import sample


# ------------------------------------------------------------------ Helpers -------------

def box_interval(o, d, shape):
    """Reference slab test: [t0, t1] of each ray inside the closed grid box (t0 > t1: miss)."""
    nz, ny, nx = shape
    upper = np.array([nx - 1, ny - 1, nz - 1], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ta = (0.0 - o) / d
        tb = (upper - o) / d
    lo = np.where(d != 0, np.minimum(ta, tb), np.where((o >= 0) & (o <= upper), -np.inf, np.inf))
    hi = np.where(d != 0, np.maximum(ta, tb), np.where((o >= 0) & (o <= upper), np.inf, -np.inf))
    return lo.max(axis=1), hi.min(axis=1)


def rays_through_box(rng, n, shape, distance=30.0):
    """Random rays from outside the box aimed at uniform points inside it."""
    nz, ny, nx = shape
    target = rng.uniform([0, 0, 0], [nx - 1, ny - 1, nz - 1], size=(n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return target - distance * d, d


def first_valid_root(roots, lo, hi):
    """Smallest entry of each row of roots within [lo, hi] (inf where none)."""
    ok = np.isfinite(roots) & (roots >= lo[:, None]) & (roots <= hi[:, None])
    return np.where(ok, roots, np.inf).min(axis=1)


# ------------------------------------------------------------------ Interpolant ---------

def test01_trilinear_reproduces_nodes_and_linear_fields():
    rng = np.random.default_rng(1)
    vals = rng.uniform(-1, 1, size=(4, 5, 6))
    # Nodes: (x, y, z) = (i, j, k) returns values[k, j, i] exactly.
    k, j, i = np.meshgrid(np.arange(4), np.arange(5), np.arange(6), indexing="ij")
    nodes = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1).astype(np.float64)
    assert np.array_equal(trilinear(vals, nodes), vals.ravel())

    # A linear field is reproduced everywhere, its gradient is constant.
    a, b = np.array([0.7, -1.3, 2.1]), 0.4
    lin = sample(lambda x, y, z: a[0] * x + a[1] * y + a[2] * z + b, 6, 5, 4)
    p = rng.uniform([0, 0, 0], [5, 4, 3], size=(1000, 3))
    np.testing.assert_allclose(trilinear(lin, p), p @ a + b, rtol=0, atol=1e-13)
    np.testing.assert_allclose(gradient(lin, p), np.broadcast_to(a, p.shape), rtol=0, atol=1e-13)


def test02_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    vals = rng.uniform(0, 1, size=(5, 6, 7))
    # Stay 1e-3 away from cell faces, where the gradient of the interpolant jumps.
    p = np.floor(rng.uniform([0, 0, 0], [6, 5, 4], size=(500, 3))) + rng.uniform(0.01, 0.99, (500, 3))
    h = 1e-6
    fd = np.stack([(trilinear(vals, p + h * e) - trilinear(vals, p - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=1)
    np.testing.assert_allclose(gradient(vals, p), fd, rtol=0, atol=1e-8)


# ------------------------------------------------------------------ Exact fields --------

def test03_plane_field_exact_t():
    # f = a.p + b is reproduced exactly by trilinear interpolation: one root per ray,
    # t = (iso - b - a.o) / (a.d), if that point lies in the box.
    rng = np.random.default_rng(3)
    shape = (9, 12, 10)
    a, b, iso = np.array([0.3, -0.8, 0.5]), 1.25, 0.9
    vals = sample(lambda x, y, z: a[0] * x + a[1] * y + a[2] * z + b, 10, 12, 9)
    o, d = rays_through_box(rng, 5000, shape)
    t_plane = (iso - b - o @ a) / (d @ a)
    t0, t1 = box_interval(o, d, shape)
    t0 = np.maximum(t0, 0.0)
    expected = np.where((t_plane >= t0) & (t_plane <= t1), t_plane, np.inf)

    t = first_hit(vals, iso, o, d)
    hit = np.isfinite(expected)
    assert 0.3 < hit.mean() < 0.95, "the test should exercise both hits and misses"
    # Near the box boundary a root may land just inside or outside: skip a 1e-9 margin.
    edge = (np.abs(t_plane - t0) < 1e-9) | (np.abs(t_plane - t1) < 1e-9)
    assert np.array_equal(np.isfinite(t[~edge]), hit[~edge])
    np.testing.assert_allclose(t[hit & ~edge], expected[hit & ~edge], rtol=1e-12, atol=1e-12)


def test04_double_crossing_in_one_cell():
    # f = (x - 1/2)(y - 1/2) is bilinear, so exact on one cell. Along o = (0, 1, 1/2),
    # d = (1, -1, 0): f(t) = -(t - 1/2)^2, roots of f = -0.04 at t = 0.3 and 0.7.
    vals = sample(lambda x, y, z: (x - 0.5) * (y - 0.5), 2, 2, 2)
    o, d = [[0.0, 1.0, 0.5]], [[1.0, -1.0, 0.0]]
    np.testing.assert_allclose(first_hit(vals, -0.04, o, d), [0.3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(first_hit(vals, -0.04, o, d, tmin=0.4), [0.7], rtol=0, atol=1e-15)
    assert first_hit(vals, -0.04, o, d, tmin=0.71)[0] == np.inf
    assert first_hit(vals, -0.04, o, d, tmax=0.29)[0] == np.inf
    # Above the maximum along the ray: no root at all.
    assert first_hit(vals, 1e-3, o, d)[0] == np.inf
    # Tangent contact at the derivative root t = 1/2, where f is exactly 0.0 in float64:
    # counts as a hit by the documented convention.
    assert first_hit(vals, 0.0, o, d)[0] == 0.5


def test05_quadratic_roots_across_cells():
    # f = (x - 1.5)(y - 1.5) on a 4x4x3 grid is bilinear, hence trilinear-exact in every
    # cell. Along a ray, f = iso is the quadratic dx dy t^2 + (dx Y + dy X) t + X Y - iso.
    rng = np.random.default_rng(5)
    shape = (3, 4, 4)
    vals = sample(lambda x, y, z: (x - 1.5) * (y - 1.5), 4, 4, 3)
    o, d = rays_through_box(rng, 3000, shape, distance=8.0)
    iso = 0.3
    X, Y = o[:, 0] - 1.5, o[:, 1] - 1.5
    qa, qb, qc = d[:, 0] * d[:, 1], d[:, 0] * Y + d[:, 1] * X, X * Y - iso
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.maximum(disc, 0.0))
    q = -0.5 * (qb + np.copysign(sq, qb))
    roots = np.stack([q / qa, qc / q], axis=1)
    roots[disc < 0] = np.inf
    t0, t1 = box_interval(o, d, shape)
    t0 = np.maximum(t0, 0.0)
    expected = first_valid_root(roots, t0, t1)

    t = first_hit(vals, iso, o, d)
    # Leave out rays whose roots sit within 1e-9 of the box boundary or of each other.
    fuzzy = ((np.abs(roots - t0[:, None]) < 1e-9) | (np.abs(roots - t1[:, None]) < 1e-9)).any(axis=1)
    fuzzy |= (disc >= 0) & (disc < 1e-12)
    assert np.array_equal(np.isfinite(t[~fuzzy]), np.isfinite(expected[~fuzzy]))
    hit = np.isfinite(expected) & ~fuzzy
    assert hit.mean() > 0.3
    np.testing.assert_allclose(t[hit], expected[hit], rtol=1e-11, atol=1e-11)


def test06_three_roots_in_one_cell_and_across_grid():
    # f = (x - a)(y - b)(z - c) is trilinear-exact; the roots of f = 0 along a ray are its
    # crossings of the planes x = a, y = b, z = c.
    rng = np.random.default_rng(6)
    for shape, centre in [((2, 2, 2), (0.3, 0.5, 0.7)),       # all three roots in one cell
                          ((5, 7, 6), (2.3, 3.6, 1.2))]:      # roots spread over cells
        nz, ny, nx = shape
        vals = sample(lambda x, y, z: (x - centre[0]) * (y - centre[1]) * (z - centre[2]),
                      nx, ny, nz)
        o, d = rays_through_box(rng, 2000, shape, distance=5.0)
        with np.errstate(divide="ignore"):
            roots = (np.asarray(centre) - o) / d
        t0, t1 = box_interval(o, d, shape)
        t0 = np.maximum(t0, 0.0)
        for tmin in (t0, t0 + 0.4 * (t1 - t0)):   # the second start lands between roots
            expected = first_valid_root(roots, tmin, t1)
            t = first_hit(vals, 0.0, o, d, tmin=tmin)
            fuzzy = (np.abs(roots - tmin[:, None]) < 1e-9).any(axis=1)
            fuzzy |= (np.abs(roots - t1[:, None]) < 1e-9).any(axis=1)
            assert np.array_equal(np.isfinite(t[~fuzzy]), np.isfinite(expected[~fuzzy]))
            hit = np.isfinite(expected) & ~fuzzy
            assert hit.mean() > 0.5
            # Two nearly coincident roots are ill-conditioned (error ~ 1e-16 / separation).
            gaps = np.diff(np.sort(np.where(np.isfinite(roots), roots, 1e30), axis=1), axis=1)
            sharp = hit & (gaps.min(axis=1) > 1e-3)
            np.testing.assert_allclose(t[sharp], expected[sharp], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(t[hit], expected[hit], rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------------ Sphere --------------

def test07_sphere_distance_field_within_discretisation_error():
    # f = |p - c| - r on a 32^3 grid. Trilinear interpolation of a convex function never
    # undershoots it (I f >= f, one axis at a time), and overshoots by at most
    # h^2/8 (max|f_xx| + max|f_yy| + max|f_zz|) <= 3 / (8 rho) with h = 1 and rho the
    # smallest distance to c within the cell. A cell holding a root contains a point with
    # f in [-eps, 0], so rho >= r - eps - sqrt(3) = 8.2 for r = 10, giving eps <= 0.046.
    # Hence every hit lies in the shell r - eps <= |p - c| <= r, no ray that misses the
    # true sphere hits, and every ray that passes within r - eps of c hits.
    rng = np.random.default_rng(7)
    n, r, eps = 32, 10.0, 0.05
    c = np.array([15.5, 15.3, 15.7])
    vals = sample(lambda x, y, z: np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r,
                  n, n, n)
    m = 4000
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Offset perpendicular to d by an impact parameter b in [0, 14].
    side = np.cross(d, rng.normal(size=(m, 3)))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    b = rng.uniform(0, 14, size=m)
    o = c + b[:, None] * side - 40.0 * d

    t = first_hit(vals, 0.0, o, d)
    hit = np.isfinite(t)
    assert not hit[b > r].any(), "rays missing the true sphere must miss"
    assert hit[b < r - eps].all(), "rays passing deeper than eps must hit"
    p = o[hit] + t[hit, None] * d[hit]
    rho = np.linalg.norm(p - c, axis=1)
    assert rho.max() <= r + 1e-9 and rho.min() >= r - eps
    # The interpolated surface is first reached no earlier than the true sphere.
    t_true = 40.0 - np.sqrt(r * r - b[hit] ** 2)
    assert np.all(t[hit] >= t_true - 1e-9)
    # Rays outside the sphere's bounding box miss too (a special case of b > r).
    o_far = np.array([[c[0] + r + 0.5, -5.0, c[2]], [-5.0, c[1], c[2] - r - 0.5]])
    d_far = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    assert np.all(first_hit(vals, 0.0, o_far, d_far) == np.inf)


# ------------------------------------------------------------------ Edge cases ----------

def test08_axis_aligned_inside_clipped_and_missing_rays():
    # f = x + 2y + 3z on a box [0, 4] x [0, 3] x [0, 2]: along x at fixed (y, z),
    # f = iso at x = iso - 2y - 3z.
    vals = sample(lambda x, y, z: x + 2 * y + 3 * z, 5, 4, 3)
    cases = [
        # origin,           direction,        iso,  tmin, tmax,  expected t
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 0.0, np.inf, 5.5),    # two zero components
        ((-3.0, 0.0, 0.0), (1.0, 0.0, 0.0), 3.25, 0.0, np.inf, 6.25),  # along a box edge
        ((-3.0, 3.0, 2.0), (1.0, 0.0, 0.0), 13.5, 0.0, np.inf, 4.5),   # along the upper edge
        ((-3.0, 3.0, 1.0), (1.0, 0.0, 0.0), 10.0, 0.0, np.inf, 4.0),   # root on the box face
        ((10.0, 2.0, 0.0), (-2.0, 0.0, 0.0), 5.0, 0.0, np.inf, 4.5),   # negative direction
        ((2.0, -4.0, 1.0), (0.0, 0.5, 0.0), 8.0, 0.0, np.inf, 11.0),   # along y, scaled d
        ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0), 3.5, 0.0, np.inf, 0.5),     # starts inside
        ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0), 2.75, 0.0, np.inf, np.inf),  # surface behind
        ((0.5, 0.5, 0.5), (-1.0, 0.0, 0.0), 2.75, 0.0, np.inf, 0.25),   # ... turned round
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 0.0, 5.5, 5.5),       # tmax on the root
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 0.0, 5.49, np.inf),   # tmax before it
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 5.5, np.inf, 5.5),    # tmin on the root
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 5.51, np.inf, np.inf),  # tmin after it
        ((-3.0, 1.0, 1.0), (1.0, 0.0, 0.0), 7.5, 4.0, 2.0, np.inf),    # empty interval
        ((-3.0, 1.0, 1.0), (-1.0, 0.0, 0.0), 7.5, 0.0, np.inf, np.inf),  # pointing away
        ((-3.0, 3.5, 1.0), (1.0, 0.0, 0.0), 7.5, 0.0, np.inf, np.inf),   # parallel, outside
        ((-3.0, 5.0, 1.0), (1.0, -0.5, 0.0), 30.0, 0.0, np.inf, np.inf),  # crosses, no root
        ((-1.0, 8.0, 2.0), (1.0, -1.0, 0.0), 16.0, 0.0, np.inf, 5.0),  # touches corner only
        ((-1.0, 8.0, 2.0), (1.0, -1.0, 0.0), 15.0, 0.0, np.inf, np.inf),
        ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 6.0, 0.25, np.inf, 0.25),   # d = 0, f(o) == iso
        ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), 6.5, 0.0, np.inf, np.inf),  # d = 0, f(o) != iso
        ((9.0, 1.0, 1.0), (0.0, 0.0, 0.0), 14.0, 0.0, np.inf, np.inf),  # d = 0, outside
    ]
    for n, (o, d, iso, tmin, tmax, expected) in enumerate(cases):
        t = first_hit(vals, iso, [o], [d], tmin=tmin, tmax=tmax)[0]
        assert t == pytest.approx(expected, rel=1e-14, abs=1e-14), f"case {n}: {o} {d} iso={iso}"


def test09_per_ray_interval_and_broadcasting():
    vals = sample(lambda x, y, z: x + 2 * y + 3 * z, 5, 4, 3)
    o = np.array([[-3.0, 1.0, 1.0]] * 3)
    t = first_hit(vals, 7.5, o, [1.0, 0.0, 0.0], tmin=[0.0, 5.6, 0.0], tmax=[np.inf, 9.0, 5.0])
    assert t.tolist() == [5.5, np.inf, np.inf]


# ------------------------------------------------------------------ Random fields -------

def test10_random_field_self_consistency():
    # For random rays through a random 8^3 field, each returned t is a root to float64
    # precision, and dense sampling finds no sign change before it (nor anywhere along a
    # ray reported as a miss).
    rng = np.random.default_rng(10)
    shape = (8, 8, 8)
    vals = rng.uniform(0, 1, size=shape)
    iso = 0.35
    m, samples = 300, 20000
    o, d = rays_through_box(rng, m, shape, distance=12.0)
    t0, t1 = box_interval(o, d, shape)
    t0 = np.maximum(t0, 0.0)
    # Half the rays start part-way through the box.
    tmin = np.where(np.arange(m) % 2 == 0, 0.0, t0 + 0.4 * np.maximum(t1 - t0, 0.0))
    t = first_hit(vals, iso, o, d, tmin=tmin)
    hit = np.isfinite(t)
    assert 0.3 < hit.mean() < 1.0

    f_hit = trilinear(vals, o[hit] + t[hit, None] * d[hit]) - iso
    assert np.abs(f_hit).max() < 1e-9
    for n in np.nonzero(t1 > t0)[0]:
        start = max(t0[n], tmin[n])
        if start >= t1[n]:
            continue
        stop = t[n] if hit[n] else t1[n]
        ts = np.linspace(start, stop, samples, endpoint=not hit[n])
        f = trilinear(vals, o[n] + ts[:, None] * d[n]) - iso
        f = f[np.abs(f) > 1e-12]
        assert np.all(np.sign(f) == np.sign(f[0])), f"ray {n}: sign change before t = {t[n]}"


def test11_first_hit_world_matches_grid_rays():
    rng = np.random.default_rng(11)
    shape = (6, 7, 8)
    vals = rng.uniform(0, 1, size=shape)
    # World -> grid: anisotropic scale and translation, then also a rotation.
    scale_translate = np.array([[2.0, 0, 0, 1.0],
                                [0, 0.5, 0, -3.0],
                                [0, 0, 4.0, 0.25],
                                [0, 0, 0, 1.0]])
    angle = 0.7
    rotate = np.eye(4)
    rotate[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    for to_grid in (scale_translate, rotate @ scale_translate):
        og, dg = rays_through_box(rng, 500, shape, distance=10.0)
        to_world = np.linalg.inv(to_grid)
        ow = og @ to_world[:3, :3].T + to_world[:3, 3]
        dw = dg @ to_world[:3, :3].T
        t_world = first_hit_world(vals, 0.5, ow, dw, to_grid)
        # The same t as the grid rays, up to the round-off of the round trip through
        # world space (an assert that first_hit_world equals first_hit on the rays it
        # maps itself restated its implementation, and is gone)
        t_grid = first_hit(vals, 0.5, og, dg)
        both = np.isfinite(t_world) & np.isfinite(t_grid)
        assert np.array_equal(np.isfinite(t_world), np.isfinite(t_grid))
        np.testing.assert_allclose(t_world[both], t_grid[both], rtol=1e-9, atol=1e-9)


def test12_bad_input_is_refused():
    vals = np.zeros((3, 3, 3))
    with pytest.raises(VolumeDataError, match="3-D"):
        first_hit(np.zeros((3, 3)), 0.0, [[0, 0, 0]], [[1, 0, 0]])
    with pytest.raises(VolumeDataError, match="at least 2"):
        first_hit(np.zeros((1, 3, 3)), 0.0, [[0, 0, 0]], [[1, 0, 0]])
    with pytest.raises(VolumeDataError, match="NaN"):
        first_hit(np.full((2, 2, 2), np.nan), 0.0, [[0, 0, 0]], [[1, 0, 0]])
    with pytest.raises(ParameterError, match="origins"):
        first_hit(vals, 0.0, [[0, 0]], [[1, 0, 0]])
    with pytest.raises(ParameterError, match="tmin"):
        first_hit(vals, 0.0, [[0, 0, 0]], [[1, 0, 0]], tmin=-np.inf)
    with pytest.raises(ParameterError, match="affine"):
        first_hit_world(vals, 0.0, [[0, 0, 0]], [[1, 0, 0]], np.ones((4, 4)))
