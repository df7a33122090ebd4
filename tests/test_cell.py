"""Per-cell routines on single cells: the cubic, Marmitt's bracketing, the refinement,
and the batch API, against closed-form fields (trilinear interpolation reproduces any
field of the form a + b x + c y + d z + e xy + f yz + g xz + h xyz exactly)."""

import numpy as np
import pytest


CORNER_OFFSETS = np.array([(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)], float)


@pytest.fixture(scope="module")
def mods(variant):
    import drjit as dr
    import mitsuba as mi
    from isomitsuba import cell
    return mi, dr, cell


def corners_of(f):
    """The 8 corner values c[i + 2j + 4k] of a field f(x, y, z) on the unit cell."""
    return np.array([f(*p) for p in CORNER_OFFSETS], np.float64)


def test01_cubic_matches_trilinear_along_ray(mods):
    mi, dr, cell = mods
    from isomitsuba.cell.cubic import cubic_coefficients, eval_cubic
    rng = np.random.default_rng(0)
    c = rng.normal(size=(500, 8))
    o, d = rng.uniform(0, 1, (500, 3)), rng.normal(size=(500, 3))
    s = rng.uniform(0, 1, 500)
    k = cubic_coefficients([mi.Float(c[:, q]) for q in range(8)], mi.Vector3f(o.T),
                           mi.Vector3f(d.T))
    got = np.array(eval_cubic(k, mi.Float(s)), np.float64)
    p = o + s[:, None] * d
    w = np.prod(np.where(CORNER_OFFSETS[None], p[:, None], 1 - p[:, None]), axis=2)
    want = (w * c).sum(axis=1)
    assert np.abs(got - want).max() < 1e-5 * (1 + np.abs(c).max())


def test02_three_roots_first_is_returned(mods):
    mi, dr, cell = mods
    # f = (x - 0.2)(x - 0.5)(x - 0.8) is not trilinear in x; instead use a product of
    # three axes along the diagonal: f = (x - a)(y - b)(z - c) crosses zero three times
    # along o + t (1, 1, 1) when a, b, c differ.
    a, b, cz = 0.2, 0.5, 0.8
    c = corners_of(lambda x, y, z: (x - a) * (y - b) * (z - cz))
    t = cell.intersect_cells(c[None], 0.0, [[0, 0, 0]], [[1, 1, 1]], 0.0, 1.0)
    assert t[0] == pytest.approx(0.2, abs=1e-6)
    # From t = 0.3 the next root is 0.5, from 0.6 it is 0.8
    t = cell.intersect_cells(np.stack([c, c]), 0.0, [[0, 0, 0]] * 2, [[1, 1, 1]] * 2,
                             [0.3, 0.6], 1.0)
    assert t == pytest.approx([0.5, 0.8], abs=1e-6)


def test03_double_crossing_inside_one_cell(mods):
    mi, dr, cell = mods
    # f = (x - 1/2)(y - 1/2) along o + t (1, -1, 0) from (0, 1, z): f(t) = -(t - 1/2)^2,
    # a tangent touch at t = 1/2; at iso = -0.04 the crossings are at t = 0.3 and 0.7
    c = corners_of(lambda x, y, z: (x - 0.5) * (y - 0.5))
    t = cell.intersect_cells(c[None], -0.04, [[0, 1, 0.5]], [[1, -1, 0]], 0.0, 1.0)
    assert t[0] == pytest.approx(0.3, abs=1e-6)
    # Both ends on the same side (f(0) = f(1) = -0.25 < iso): found only by the split
    t = cell.intersect_cells(c[None], -0.3, [[0, 1, 0.5]], [[1, -1, 0]], 0.0, 1.0)
    assert np.isinf(t[0])


def test04_tangent_touch_counts_only_at_exact_zero(mods):
    mi, dr, cell = mods
    c = corners_of(lambda x, y, z: (x - 0.5) * (y - 0.5))
    # f(t) = -(t - 1/2)^2 touches iso = 0 at t = 1/2 exactly (0.5 is exact in float32)
    t = cell.intersect_cells(c[None], 0.0, [[0, 1, 0.5]], [[1, -1, 0]], 0.0, 1.0)
    assert t[0] == pytest.approx(0.5, abs=1e-6)
    # Just above the maximum: a miss
    t = cell.intersect_cells(c[None], 1e-4, [[0, 1, 0.5]], [[1, -1, 0]], 0.0, 1.0)
    assert np.isinf(t[0])


def test05_degenerate_cubics(mods):
    mi, dr, cell = mods
    n = 4
    o = np.array([[0.1, 0.2, 0.3]] * n)
    # Linear field along the ray (leading two coefficients 0): f = x, root at x = 0.6
    lin = corners_of(lambda x, y, z: x)
    # Quadratic along the ray: f = x y on the diagonal direction (1, 1, 0)
    quad = corners_of(lambda x, y, z: x * y)
    # Constant: no root, or all root if equal to iso
    const = np.full(8, 2.0)
    corners = np.stack([lin, quad, const, const])
    d = np.array([[1, 0, 0], [1, 1, 0], [1, 0, 0], [1, 0, 0]], float)
    iso = np.array([0.6, 0.25, 1.0, 2.0])
    t = cell.intersect_cells(corners, iso, o, d, 0.0, 0.9)
    # (0.1 + t)(0.2 + t) = 0.25  ->  t = (-0.3 + sqrt(0.09 + 4 * 0.23)) / 2
    assert t[0] == pytest.approx(0.5, abs=1e-6)
    assert t[1] == pytest.approx((-0.3 + np.sqrt(0.09 + 0.92)) / 2, abs=1e-6)
    assert np.isinf(t[2])
    assert t[3] == pytest.approx(0.0, abs=1e-7)        # f == iso everywhere: hit at entry


def test06_refine_converges_at_a_convex_bracket_end(mods):
    """Regression: a root at the end of a convex monotone piece made every Newton step
    overshoot; six bisections left 8.4e-3 cells of error (BrainSmall camera ray)."""
    mi, dr, cell = mods
    from isomitsuba.cell.marmitt import refine
    from isomitsuba.cell.cubic import eval_cubic
    k = tuple(mi.Float(v) for v in (615004.0, 44939.4, 699.853, -28.5881))
    lo, hi = 0.0, 0.0172455
    s = float(np.array(refine(k, mi.Float(lo), mi.Float(hi)))[0])
    f = lambda x: ((615004.0 * x + 44939.4) * x + 699.853) * x - 28.5881
    # The float64 root by bisection
    a, b = lo, hi
    for _ in range(80):
        m = 0.5 * (a + b)
        a, b = (m, b) if f(m) < 0 else (a, m)
    assert abs(s - a) < 1e-7
    assert abs(float(np.array(eval_cubic(k, mi.Float(s)))[0])) < 1e-2


def test07_random_cells_against_dense_sampling(mods):
    mi, dr, cell = mods
    rng = np.random.default_rng(7)
    n = 400
    c = rng.normal(size=(n, 8))
    o = rng.uniform(0, 1, (n, 3))
    d = rng.normal(size=(n, 3))
    t = cell.intersect_cells(c, 0.0, o, d, 0.0, 1.0)
    # Dense samples of the interpolant along each ray (float64), corner by corner and
    # 100 rays at a time (the (rays, samples, 8, 3) weights of all 400 at once: 2.3 GB)
    ts = np.linspace(0, 1, 20001)
    sign = np.empty((n, len(ts)), dtype=bool)
    for a in range(0, n, 100):
        p = o[a:a + 100, None] + ts[None, :, None] * d[a:a + 100, None]   # (rays, t, 3)
        f = np.zeros(p.shape[:2])
        for q, bits in enumerate(CORNER_OFFSETS):
            w = np.prod([p[..., k] if bit else 1 - p[..., k] for k, bit in enumerate(bits)],
                        axis=0)
            f += c[a:a + 100, q, None] * w
        sign[a:a + 100] = np.signbit(f)
    change = np.argmax(sign[:, 1:] != sign[:, :1], axis=1)
    has = (sign[:, 1:] != sign[:, :1]).any(axis=1)
    # Every sampled crossing is found, no earlier than the sample before it
    assert np.isfinite(t[has]).all()
    assert (t[has] <= ts[change[has] + 1] + 1e-5).all()
    assert (t[has] >= ts[change[has]] - 1e-5).all()


def test08_method_validation(mods):
    mi, dr, cell = mods
    from isomitsuba.errors import ParameterError
    with pytest.raises(ParameterError, match=r'Invalid method "bogus", must be one of: marmitt'):
        cell.make_method("bogus")
    with pytest.raises(ParameterError, match=r'unknown parameter\(s\) eps'):
        cell.make_method("marmitt", eps=1e-3)


# ------------------------------------------------------------------ The method matrix ---

def single_crossing_cells(n, seed):
    """Cells whose field is linear along the ray, with one crossing in (0, 1)."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, 3))
    root = rng.uniform(0.05, 0.95, n)
    o = rng.uniform(0, 1, (n, 3))
    d = rng.normal(size=(n, 3))
    d *= (0.9 / np.abs(d).max(axis=1))[:, None]        # stays within reach of the cell
    # f(p) = g . (p - o - root d): linear in p (trilinear-exact), zero at t = root
    p_root = o + root[:, None] * d
    c = np.stack([((CORNER_OFFSETS[q] - p_root) * g).sum(axis=1) for q in range(8)], axis=1)
    return c, o, d, root, g


@pytest.mark.parametrize("method,bound", [
    ("marmitt", 1e-6), ("schwarze", 1e-5), ("linear", 1e-6), ("neubauer", 1e-6)])
def test09_linear_fields(mods, method, bound):
    """Along a ray where the field is linear, linear interpolation is exact, so these
    methods must find the root to float32 accuracy. The bound is on the field error at
    the hit relative to the corner magnitudes, |dt| |g . d| / max|c|: float32 corners
    carry ~6e-8 relative error, and a ray almost parallel to the level set (small
    g . d) turns that into a large dt. 1e-6 allows a few roundings; the closed-form solve
    gets 1e-5 (it divides by a leading coefficient that is zero up to rounding)."""
    mi, dr, cell = mods
    c, o, d, root, g = single_crossing_cells(500, 11)
    t = cell.intersect_cells(c, 0.0, o, d, 0.0, 1.0, method=method)
    assert np.isfinite(t).all()
    slope = np.abs((g * d).sum(axis=1))
    assert (np.abs(t - root) * slope / np.abs(c).max(axis=1)).max() <= bound


def test09b_midpoint_error_is_half_the_interval_at_most(mods):
    mi, dr, cell = mods
    c, o, d, root, g = single_crossing_cells(500, 12)
    t = cell.intersect_cells(c, 0.0, o, d, 0.0, 1.0, method="midpoint")
    assert np.all(t == 0.5)                   # the middle of [0, 1], whatever the root
    # ... so the error is |root - 1/2|, up to the bound 1/2: the roots spread over the
    # interval, and the bound is nearly reached
    assert root.min() < 0.1 and root.max() > 0.9


@pytest.mark.parametrize("method,finds", [
    ("marmitt", True), ("schwarze", True), ("linear", False), ("neubauer", False),
    ("midpoint", False)])
def test10_double_crossing_by_design(mods, method, finds):
    """A ray entering and leaving a cell on the same side of the iso-value: the exact
    methods find the crossing pair, the end-value methods miss it by design."""
    mi, dr, cell = mods
    c = corners_of(lambda x, y, z: (x - 0.5) * (y - 0.5))
    t = cell.intersect_cells(c[None], -0.04, [[0, 1, 0.5]], [[1, -1, 0]], 0.0, 1.0,
                             method=method)
    if finds:
        assert t[0] == pytest.approx(0.3, abs=1e-4)
    else:
        assert np.isinf(t[0])


def test11_neubauer_converges_with_iterations(mods):
    """Repeated linear interpolation approaches the root monotonically on a single
    monotone crossing: more iterations, smaller error (measured medians)."""
    mi, dr, cell = mods
    rng = np.random.default_rng(5)
    n = 2000
    c = rng.normal(size=(n, 8))
    o, d = rng.uniform(0, 1, (n, 3)), rng.normal(size=(n, 3))
    ref = cell.intersect_cells(c, 0.0, o, d, 0.0, 1.0, method="marmitt")
    errs = []
    for it in (1, 2, 4, 8):
        t = cell.intersect_cells(c, 0.0, o, d, 0.0, 1.0, method="neubauer", iterations=it)
        both = np.isfinite(t) & np.isfinite(ref)
        errs.append(np.median(np.abs(t - ref)[both]))
    assert errs[0] > errs[1] > errs[2] > errs[3]
    assert errs[3] < 1e-3


def test12_schwarze_three_roots(mods):
    """The closed-form solve finds the first of three well-separated roots."""
    mi, dr, cell = mods
    c = corners_of(lambda x, y, z: (x - 0.2) * (y - 0.5) * (z - 0.8))
    t = cell.intersect_cells(c[None], 0.0, [[0, 0, 0]], [[1, 1, 1]], 0.0, 1.0,
                             method="schwarze")
    assert t[0] == pytest.approx(0.2, abs=1e-4)


def test13_method_parameters(mods):
    mi, dr, cell = mods
    from isomitsuba.errors import ParameterError
    assert cell.make_method("neubauer", iterations=5).iterations == 5
    assert cell.make_method("schwarze", eps=1e-3).eps == pytest.approx(1e-3)
    with pytest.raises(ParameterError, match=r'method "linear": unknown parameter\(s\) '
                                             r'eps; valid: none'):
        cell.make_method("linear", eps=1e-3)


def test14_bracket_shortcut_agrees_with_the_split(mods):
    """Marmitt's bracket skips the split at the derivative's roots where Bernstein
    bounds show the cubic monotone or of one sign on the interval: on random cubics,
    cubics with close root pairs and tangent touches (the cases the shortcut's
    one-sign test could get wrong) and cubics on tiny and huge value scales, it finds
    a hit exactly where the split does, with the split's bracket, except where the
    split puts a derivative root within rounding of the interval's end (the shortcut
    then keeps the whole interval: a bracket a few ulps longer that holds the same
    root; 2 of ~7800 hits here)."""
    mi, dr, cell = mods
    from isomitsuba.cell import marmitt
    from isomitsuba.cell.cubic import eval_cubic
    rng = np.random.default_rng(14)
    n = 4000
    # (a) random coefficients; (b) a double root at r in the interval, nudged by eps
    # either way (two close roots, or none), anywhere from the middle of the interval
    # to just inside its end (where the Bernstein bound next to the end is what sees it)
    k_rand = rng.normal(size=(n, 4)) * 10.0 ** rng.uniform(-3, 3, (n, 1))
    r = rng.uniform(0.05, 1.0, n)
    a = rng.uniform(0.5, 2.0, n) * rng.choice([-1, 1], n)
    eps = rng.choice([-1, 1], n) * 10.0 ** rng.uniform(-9, -2, n)
    # (s - r)^2 (a s + 1) + eps, expanded
    k_pair = np.stack([a, 1 - 2 * a * r, a * r * r - 2 * r, r * r + eps], axis=1)
    ks = np.concatenate([k_rand, k_pair, k_pair * 1e30, k_pair * 1e-30])
    s1 = np.concatenate([rng.uniform(0.01, 1.8, n),
                         r + rng.uniform(0, 1, n) ** 3 * rng.uniform(0, 1.2, n)] * 2)
    k = tuple(mi.Float(ks[:, i]) for i in range(4))
    s0, s1 = mi.Float(0), mi.Float(s1)
    f0, f1 = eval_cubic(k, s0), eval_cubic(k, s1)
    got = [np.array(v) for v in marmitt.bracket(k, s0, s1, f0, f1)]
    want = [np.array(v) for v in marmitt._split_bracket(k, s0, s1, f0, f1)]
    assert np.array_equal(got[0], want[0])
    hit = want[0]
    assert hit.sum() > n // 2 and (~hit).sum() > n // 2       # both outcomes covered
    same = (got[1] == want[1]) & (got[2] == want[2])
    assert (hit & ~same).sum() <= hit.sum() // 1000
    # Where they differ, the shortcut's bracket holds the split's, and is longer by a
    # few ulps of the interval's end at most
    end = np.array(s1)
    odd = hit & ~same
    assert np.all(got[1][odd] <= want[1][odd]) and np.all(got[2][odd] >= want[2][odd])
    assert np.all((want[1] - got[1] + got[2] - want[2])[odd] <= 4 * 2.0 ** -23 * end[odd])
