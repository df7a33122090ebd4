"""float32 extremes (issue 12, item 6): sample values up to +-3e38 (and down to 1e-30),
far origins, ray directions far from unit length, empty intervals.

The grid store scales samples whose largest magnitude lies outside ``[2^-32, 2^32]`` by
a power of two (exact) before any arithmetic; ``intersect_cells`` does the same per cell
and rescales far-from-unit directions by a power of two. Fields here are ordinary
fields times a power of two, so the scaled samples are *exactly* the ordinary ones and
the hits and normals must be bit-identical, not merely close.
"""

import numpy as np
import pytest

from isomitsuba.study.fields import ball

pytestmark = pytest.mark.usefixtures("variant")

N = 24


def base_field():
    """A ball (positive inside) with values in about [-1.75, 1.89]: times 2^127 that
    spans -3.0e38 .. 3.2e38, within float32's 3.4e38."""
    return (ball(N, 0.9) * np.float32(2.1)).astype(np.float32)


def camera_rays(n=40):
    """n x n parallel rays along +z through the grid (grid space: nodes 0 .. N-1)."""
    g = np.linspace(2.0, N - 3.0, n)
    x, y = np.meshgrid(g, g)
    o = np.stack([x.ravel(), y.ravel(), np.full(x.size, -5.0)], axis=1).astype(np.float32)
    d = np.tile(np.array([[0.15, -0.1, 1.0]], np.float32), (len(o), 1))
    return o, d


def hits_and_normals(mi, data, iso, o, d, **kw):
    from isomitsuba.shape import IsoSurface
    shape = IsoSurface(data, iso=iso, **kw)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    pi = shape.ray_intersect_preliminary(ray)
    si = shape.compute_surface_interaction(ray, pi)
    return np.array(pi.t), np.array(si.n).T, np.array(si.p).T


# ------------------------------------------------------------------ sample values ------

@pytest.mark.parametrize("exponent", [127, 60, -100])
@pytest.mark.parametrize("normals", ["exact", "grid", "smooth"])
def test01_huge_and_tiny_samples_same_hits_and_normals(mi, exponent, normals):
    """The ball times 2^127 (samples -3.0e38 .. 3.2e38: squared gradients overflow
    float32, corner differences nearly do), 2^60 and 2^-100 (squared gradients
    underflow): t, normals and points bit-identical to the unscaled field, and finite.
    Before the scaling, 2^127 gave NaN normals (every hit) and 2^-100 gave normals
    facing the ray (the gradient's square flushed to 0)."""
    base = base_field()
    scale = np.float32(2.0 ** exponent)
    huge = base * scale
    assert np.isfinite(huge).all() and np.array_equal(huge / scale, base)
    o, d = camera_rays()
    t0, n0, p0 = hits_and_normals(mi, base, 0.25, o, d, normals=normals)
    t1, n1, p1 = hits_and_normals(mi, huge, float(np.float32(0.25) * scale), o, d,
                                  normals=normals)
    hit = np.isfinite(t0)
    assert hit.sum() > 500
    assert np.isfinite(n1[hit]).all()
    assert np.array_equal(t0, t1)
    assert np.array_equal(n0[hit], n1[hit])
    assert np.array_equal(p0[hit], p1[hit])
    # and the normals are right: outward, within a few degrees of the sphere's
    c = (N - 1) / 2
    radial = p1[hit] - c
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert np.min(np.sum(n1[hit] * radial, axis=1)) > 0.98


def test02_opposite_extremes_in_one_cell(mi):
    """A step from -3e38 to +3e38 within one cell (its corner differences overflow
    float32 unscaled): the hit lies where the linear interpolant crosses, the normal
    is -x."""
    data = np.zeros((2, 2, 2), np.float32)
    data[:, :, 0], data[:, :, 1] = 3e38, -3e38         # f = 3e38 (1 - 2 x)
    o = np.array([[-1.0, 0.3, 0.6]], np.float32)
    d = np.array([[1.0, 0.0, 0.0]], np.float32)
    t, n, p = hits_and_normals(mi, data, 0.0, o, d)
    assert t[0] == pytest.approx(1.5, abs=1e-6)
    np.testing.assert_allclose(n[0], [1.0, 0.0, 0.0], atol=1e-6)  # faces lower values


def test03_cells_with_huge_corners(mi):
    """intersect_cells on random cells times 2^126 and 2^-100: hit/miss and t
    identical to the unscaled cells (the per-cell scaling is exact)."""
    from isomitsuba.cell import intersect_cells
    c, o, d, exit_ = _random_cells(np.random.default_rng(3), 5000)
    base = intersect_cells(c, 0.0, o, d, 0.0, exit_, "marmitt")
    assert np.isfinite(base).sum() > 1000
    for e in (126, -100):
        t = intersect_cells(c * np.float32(2.0 ** e), 0.0, o, d, 0.0, exit_, "marmitt")
        # scaled to [1, 2) per cell, whereas the base cells keep their own scale: the
        # same up to float32 rounding of the method's arithmetic
        assert np.array_equal(np.isfinite(t), np.isfinite(base)), e
        both = np.isfinite(t)
        assert np.max(np.abs(t[both] - base[both])) < 1e-5, e


def _random_cells(rng, n):
    """Random cells with corner values in [-1, 1) and rays through them: corners (n,
    8), origins on the cell's boundary (n, 3), unit directions (n, 3), exit t (n,)."""
    c = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
    o = rng.uniform(0, 1, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # exit of the unit cube along d
    with np.errstate(divide="ignore"):
        t_hi = np.where(d > 0, (1 - o) / d, np.where(d < 0, -o / d, np.inf)).min(axis=1)
    return c, o.astype(np.float32), d.astype(np.float32), t_hi.astype(np.float32)


# ------------------------------------------------------------------ ray directions -----

@pytest.mark.parametrize("k", [2.0 ** 100, 2.0 ** -100, 3.7e30, 2.9e-31])
def test04_direction_length_cells(mi, k):
    """intersect_cells with directions k times unit length (t0, t1 divided by k): the
    same hits, t * k equal to the unit-length t (exactly for powers of two, to 1e-5
    cells otherwise). Before the rescaling, 2^100 lost every hit (the cubic's
    coefficients overflow) and 2^-100 lost them to underflow."""
    from isomitsuba.cell import intersect_cells
    c, o, d, exit_ = _random_cells(np.random.default_rng(4), 5000)
    base = intersect_cells(c, 0.0, o, d, 0.0, exit_, "marmitt")
    assert np.isfinite(base).sum() > 1000
    dk = (d.astype(np.float64) * k).astype(np.float32)
    t = intersect_cells(c, 0.0, o, dk, 0.0, exit_ / k, "marmitt") * k
    assert np.array_equal(np.isfinite(t), np.isfinite(base))
    both = np.isfinite(t)
    assert np.max(np.abs(t[both] - base[both])) < 1e-5


@pytest.mark.parametrize("k", [2.0 ** 100, 2.0 ** -100, 3.7e30, 2.9e-31])
def test05_direction_length_shape(mi, k):
    """The shape with ray directions k times unit length: the same hit points and
    normals, t in the caller's units (t * k = the unit-length t)."""
    base = base_field()
    o, d = camera_rays()
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    t0, n0, p0 = hits_and_normals(mi, base, 0.25, o, d)
    t1, n1, p1 = hits_and_normals(mi, base, 0.25, o, (d * k).astype(np.float32))
    hit = np.isfinite(t0)
    assert hit.sum() > 500 and np.array_equal(np.isfinite(t1), hit)
    np.testing.assert_allclose(t1[hit] * k, t0[hit], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(p1[hit], p0[hit], atol=1e-5)
    np.testing.assert_allclose(n1[hit], n0[hit], atol=1e-5)


# ------------------------------------------------------------------ far origins --------

@pytest.mark.parametrize("distance", [1e7, 1e9])
def test06_far_origins_points_on_the_surface(mi, distance):
    """Cameras 1e7 and 1e9 cells away (beyond test_stability's 1e6): the hit point
    (float64 t through the prim_uv residual) is the one a ray from 5 cells away along
    the same line finds, to 1e-4 cells (the float32 near origin's own rounding is
    ~1e-6; float64's at 1e9 is ~1e-7), and the normal too."""
    base = base_field()
    o, d = camera_rays(16)
    d64 = d.astype(np.float64) / np.linalg.norm(d, axis=1, keepdims=True)
    far = (o - d64 * distance).astype(np.float32)
    # The rays as given: float32 origin and direction, the line they span in float64
    d32 = (d64 * 1.0).astype(np.float32)
    line = d32.astype(np.float64)
    line /= np.linalg.norm(line, axis=1, keepdims=True)
    # the near origin on that line, 5 cells before the target's projection, as float32
    shift = np.sum((o - far) * line, axis=1, keepdims=True) - 5.0
    near = (far + line * shift).astype(np.float32)
    t_f, n_f, p_f = hits_and_normals(mi, base, 0.25, far, d32)
    t_n, n_n, p_n = hits_and_normals(mi, base, 0.25, near, d32)
    hit = np.isfinite(t_n)
    assert hit.sum() > 20 and np.array_equal(np.isfinite(t_f), hit)
    assert np.isfinite(n_f[hit]).all()
    assert np.max(np.abs(p_f[hit] - p_n[hit])) < 1e-4
    assert np.max(np.abs(n_f[hit] - n_n[hit])) < 1e-3
    np.testing.assert_allclose(t_f[hit], t_n[hit] + shift[hit, 0], rtol=1e-6)


# ------------------------------------------------------------------ empty intervals ----

def test07_reversed_or_nan_interval_is_empty(mi):
    """t0 > t1 (and a NaN bound) is an empty interval: no hit, whatever the cell.
    A cell crossed at t = 0.5 on [0, 1] reports it; on [1, 0], [0.6, 0.4] or [nan, 1]
    nothing. A zero direction is no hit either."""
    from isomitsuba.cell import intersect_cells
    c = np.array([[-1, 1, -1, 1, -1, 1, -1, 1]], np.float32)     # f = 2x - 1
    o, d = [[0.0, 0.5, 0.5]], [[1.0, 0.0, 0.0]]
    assert intersect_cells(c, 0.0, o, d, 0.0, 1.0)[0] == pytest.approx(0.5, abs=1e-6)
    for method in ("marmitt", "schwarze", "neubauer", "linear", "midpoint"):
        for t0, t1 in ((1.0, 0.0), (0.6, 0.4), (float("nan"), 1.0), (0.0, float("nan"))):
            assert intersect_cells(c, 0.0, o, d, t0, t1, method)[0] == np.inf, \
                (method, t0, t1)
        assert intersect_cells(c, 0.0, [[0.5, 0.5, 0.5]], [[0.0, 0.0, 0.0]], 0.0, 1.0,
                               method)[0] == np.inf
