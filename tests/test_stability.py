"""Numerical stability on hard cases: no cracks, no pinholes, no self-hits, no NaN.

Float32 renderer against the float64 reference (:mod:`isomitsuba.reference`), on single
cells (``cell.intersect_cells``) and small grids (``shape.IsoSurface``). The case
generators and the scoring are those of :mod:`isomitsuba.study.cases`, which
``scripts/robustness_report.py`` runs with more cases to write the failure rates of
every method into ``docs/robustness.md``; the definitions (exact, within rounding,
pinhole, skipped, off surface, clear crossing) are in that module's docstring.

What is asserted follows what each method and traversal claims:

- methods whose ``exact`` attribute is True (``marmitt``): no failure on any family;
- the others (``midpoint``, ``linear``, ``neubauer``: a crossing only where the entry
  and exit values differ in sign; ``schwarze``: closed form, not numerically exact):
  no NaN, hits inside the cell's interval, exactness only where the method claims it
  (``linear`` and ``neubauer`` on fields linear along the ray); their failure rates are
  printed (``pytest -s``) and tabulated in ``docs/robustness.md``, and their error and
  hit/miss bounds are asserted in ``tests/test_error_bounds.py``;
- every traversal but ``march`` (the study's stepping ray, which steps over crossing
  pairs by design) is an exact first-hit traversal: watertight, and bit-identical to
  ``dda``.

Library bugs found while writing this file were strict ``xfail`` tests; all are fixed
and their tests pass unmarked, each with its minimal reproduction in the docstring:

- test05 (and test04 close_pair / tangent): marmitt.refine stopped short of the root
  when it lay next to a derivative root (a close root pair, a near-double root);
- test09: the refine bracket's 1e-4-cell margin let hits land 1e-4 cells late;
- test06 (and test04 values_1e-20 / values_1e20): marmitt's derivative discriminant
  under/overflowed in float32 for values ~1e-20 / ~1e19;
- test14: a zero direction got a finite bogus t (midpoint, linear, schwarze, march);
- test15: the 'march' traversal never returned once a ray had run 2^24 steps (32768
  cells at step 1e-3);
- test17: grid-space directions shorter than ~1e-11 or longer than ~1e13 cells per unit;
- test18: schwarze's hits depended on the world units (length of the grid direction);
  what its closed form still moves (<= 3e-3 cells) is asserted there;
- test21: self-intersection for cameras ~1e5 cells away (si.p rounding > spawn offset);
  spawned rays now offset by the hit's own error bound (bridge.spawn_ray).

Grid space: node (i, j, k) = data[k, j, i] at the point (i, j, k); directions and points
(X, Y, Z); depth errors in cells.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.cell import METHODS
from isomitsuba.study import cases as R
from isomitsuba.traversal import TRAVERSALS

REPO = Path(__file__).resolve().parent.parent


f32 = R.f32

EXACT = [m for m, cls in METHODS.items() if cls.exact]
# Families where an inexact method claims exactness (module docs of cell/interpolation.py)
CLAIMED_EXACT = {"linear": {"two_leading_zero"}, "neubauer": {"two_leading_zero"}}

# Fixed: marmitt.refine with 8 steps stopped short next to a derivative root (close
# root pairs, tangents); it takes 12 now.
# Fixed (their tests now pass unmarked): the derivative's discriminant under/overflowed
# in float32 for values ~1e-20 / ~1e20 (the coefficients are now scaled first).

# ------------------------------------------------------------------ Fixtures ------------


pytestmark = pytest.mark.usefixtures("variant")


@pytest.fixture
def mods(variant):
    """Variant-specific modules, looked up after the variant is set."""
    import drjit as dr
    import mitsuba as mi

    from isomitsuba import shape
    return mi, dr, shape


def traversals():
    """Every traversal of the registry (importable without a variant)."""
    return list(TRAVERSALS)


def exact_traversals():
    # 'march' is the study's stepping ray: it steps over crossing pairs by design
    return [t for t, cls in TRAVERSALS.items() if cls.exact]


# ------------------------------------------------------------------ Helpers -------------

def one_cell(fn, iso, o, d, t0=0.0, t1=1.0, method="marmitt"):
    """intersect_cells on one cell with corners fn(x, y, z): the hit t (inf: none)."""
    c = R.corners_of(fn, 1)
    return float(R.run_cells(R.make_cases(c, iso, [o], [d], [t0], [t1]), method)[0])


def check_claims(method, t, t0, t1):
    """What every method claims: no NaN, hits inside [t0, t1]."""
    t, t0, t1 = (np.broadcast_to(np.asarray(a, np.float64), np.shape(t)) for a in (t, t0, t1))
    assert not np.isnan(t).any(), f"{method}: NaN t"
    hit = np.isfinite(t)
    assert np.all((t[hit] >= t0[hit] - 1e-6) & (t[hit] <= t1[hit] + 1e-6)), \
        f"{method}: a hit outside its cell interval"


def describe(s):
    return ", ".join(f"{k} {v}" for k, v in s.items()
                     if not isinstance(v, np.ndarray) and k != "n") + f" of {s['n']}"


# ------------------------------------------------------------------ Single cells --------

@pytest.mark.parametrize("method", list(METHODS))
def test01_tangent_touch_convention(method):
    """f = (x - 1/2)(y - 1/2) along (0, 1, 1/2) + t (1, -1, 0) is -(t - 1/2)^2.

    Convention (docs/robustness.md): a tangent touch counts as a hit only where float32
    evaluates the field to exactly the iso-value; iso just above the maximum is a miss;
    just below it, the first of the two crossings is returned."""
    saddle = lambda x, y, z: (x - 0.5) * (y - 0.5)
    o, d = [0.0, 1.0, 0.5], [1.0, -1.0, 0.0]
    cases = {0.0: 0.5, 1e-4: np.inf, -0.04: 0.3, -1e-4: 0.49}
    got = {iso: one_cell(saddle, iso, o, d, method=method) for iso in cases}
    print(method, got)
    check_claims(method, list(got.values()), 0.0, 1.0)
    if method in EXACT:
        for iso, want in cases.items():
            assert got[iso] == pytest.approx(want, abs=1e-5), f"iso {iso}: {got[iso]}"
    else:
        # Entry and exit values are equal: a sign test cannot see these crossings
        assert np.isinf(got[1e-4])


@pytest.mark.parametrize("method", list(METHODS))
def test02_three_crossings_first_is_returned(method):
    """f = (x - 0.2)(y - 0.5)(z - 0.8) along the diagonal crosses at t = 0.2, 0.5, 0.8."""
    f = lambda x, y, z: (x - 0.2) * (y - 0.5) * (z - 0.8)
    got = [one_cell(f, 0.0, [0, 0, 0], [1, 1, 1], t0, 1.0, method) for t0 in (0.0, 0.3, 0.6)]
    print(method, got)
    check_claims(method, got, [0.0, 0.3, 0.6], 1.0)
    if method in EXACT:
        assert got == pytest.approx([0.2, 0.5, 0.8], abs=1e-6)


@pytest.mark.parametrize("method", list(METHODS))
def test03_degenerate_cubics(method):
    """Leading coefficient 0 (d_z = 0: a quadratic), the two leading 0 (along x:
    linear), constant along the ray (!= iso: miss; == iso: a hit at the entry), and a
    flat cell (all eight corners at the iso-value)."""
    o = [0.1, 0.2, 0.3]
    got = {
        # x y along (1, 1, 0) from (0.1, 0.2): (0.1 + t)(0.2 + t) = 0.25
        "quadratic": one_cell(lambda x, y, z: x * y, 0.25, o, [1, 1, 0], 0, 0.75, method),
        "linear": one_cell(lambda x, y, z: x, 0.6, o, [1, 0, 0], 0, 0.9, method),
        "constant, not iso": one_cell(lambda x, y, z: x, 0.6, o, [0, 1, 0], 0, 0.8, method),
        "constant = iso": one_cell(lambda x, y, z: x - 0.25 + 0 * y, -0.125, [0.125, 0.2, 0.3],
                                   [0, 1, 0], 0.0, 0.8, method),
        "flat cell at iso": one_cell(lambda x, y, z: 2.0 + 0 * x, 2.0, o, [1, 0, 0], 0, 0.9,
                                     method),
    }
    want = {"quadratic": (-0.3 + np.sqrt(0.09 + 4 * 0.23)) / 2, "linear": 0.5,
            "constant, not iso": np.inf, "constant = iso": 0.0, "flat cell at iso": 0.0}
    print(method, got)
    check_claims(method, list(got.values()), 0.0, 0.9)
    if method in EXACT:
        for key, value in want.items():
            assert got[key] == pytest.approx(value, abs=1e-6), key
    if method in EXACT or "two_leading_zero" in CLAIMED_EXACT.get(method, ()):
        assert got["linear"] == pytest.approx(0.5, abs=1e-6)
    assert np.isinf(got["constant, not iso"])      # no sign change anywhere: a miss


def _cell_family_params():
    for key in R.CELL_FAMILIES:
        for m in METHODS:
            yield pytest.param(m, key, id=f"{m}-{key}")


_REFS = {}


def _family(key, n=1000):
    """Cases and references of a cell family (cached: shared by all methods)."""
    if key not in _REFS:
        cases = R.CELL_FAMILIES[key][1](np.random.default_rng(R.family_seed(key)), n)
        _REFS[key] = cases, R.reference_set(cases)
    return _REFS[key]


@pytest.mark.parametrize("method,family", list(_cell_family_params()))
def test04_cell_families(method, family):
    """Every single-cell family of the report (1000 cases each): exact methods fail on
    none; every method is NaN-free and stays inside the cell's interval."""
    cases, refs = _family(family)
    t = R.run_cells(cases, method)
    s = R.score_cells(cases, t, refs)
    print(f"{method} {family}: {describe(s)}")
    check_claims(method, t, cases.t0, cases.t1)
    if method in EXACT or family in CLAIMED_EXACT.get(method, ()):
        bad = np.nonzero(s["fail_mask"])[0]
        assert len(bad) == 0, (
            f"{len(bad)} failures, e.g. case {bad[0]}: corners {cases.c[bad[0]].tolist()}, "
            f"iso {cases.iso[bad[0]]}, o {cases.o[bad[0]].tolist()}, "
            f"d {cases.d[bad[0]].tolist()}, [{cases.t0[bad[0]]}, {cases.t1[bad[0]]}]: "
            f"t {t[bad[0]]}, reference {refs[bad[0], 0]}")


def test05_refine_near_a_close_root_pair(mods):
    """Minimal reproduction. f = (x - 0.58)(y - 0.59)(z - 0.87) along the diagonal from
    (0, 0, 0): roots at t = 0.58, 0.59, 0.87; the first is well conditioned (float32
    limit ~2e-5: |f'| = 2.9e-3, values ~0.3) and the ray is not grazing (cos 0.58).
    With 8 refine steps marmitt returned 0.578989 (error 1.0e-3; the bracket is
    [0, 0.584956]); it takes 12 now. Through the shape (the cell as a 2^3 grid,
    ray (-1, -1, -1) + t (1, 1, 1)) t = 1.57899, reference 1.5800.
    Second case: the saddle of test01 at iso -1e-6 (roots 0.499, 0.501) gives 0.49788."""
    mi, dr, shape = mods
    f = lambda x, y, z: (x - 0.58) * (y - 0.59) * (z - 0.87)
    t = one_cell(f, 0.0, [0, 0, 0], [1, 1, 1])
    saddle = one_cell(lambda x, y, z: (x - 0.5) * (y - 0.5), -1e-6, [0, 1, 0.5], [1, -1, 0])
    data = R.corners_of(f, 1)[0].reshape(2, 2, 2)
    t_shape = R.trace(shape.IsoSurface({"data": data, "iso": 0.0}), [[-1, -1, -1]],
                      [[1, 1, 1]])[0]
    print(f"marmitt: {t!r} (exact 0.58), saddle {saddle!r} (exact 0.499), "
          f"shape {t_shape!r} (exact 1.58)")
    assert abs(t - 0.58) < 5e-5
    assert abs(saddle - 0.499) < 5e-5
    assert abs(t_shape - 1.58) < 5e-5


@pytest.mark.parametrize("scale", [1e-25, 1e-18, 1.0, 1e18, 1e20])
def test06_double_crossing_at_any_value_scale(mods, scale):
    """Minimal reproduction. The saddle of test01 scaled by ``scale``, iso -0.04 * scale:
    crossings at t = 0.3 and 0.7, entry and exit values on the same side. marmitt found
    them for scales 1e-18 .. 1e18 only and returned inf at 1e-25 and 1e19 (cubic coefficients
    ~scale, the derivative's discriminant ~scale^2: outside float32's normal range, and
    Dr.Jit's worker threads flush denormals; on random cells the misses start at ~1e-19
    and ~1e18, docs/robustness.md). The same through
    the shape (a 2^3 grid of these corners, ray (0, 1, 0.5) + t (1, -1, 0)).
    """
    mi, dr, shape = mods
    saddle = lambda x, y, z: scale * (x - 0.5) * (y - 0.5)
    # 1024 copies: wide kernels run on Dr.Jit's worker threads, which flush denormals
    # (as in a render); a one-lane kernel may not, which moves the threshold
    c = np.repeat(R.corners_of(saddle, 1), 1024, axis=0)
    cases = R.make_cases(c, -0.04 * scale, [[0, 1, 0.5]] * 1024, [[1, -1, 0]] * 1024, 0.0, 1.0)
    t = R.run_cells(cases, "marmitt")
    assert np.all(t == t[0])
    t = float(t[0])
    data = R.corners_of(saddle, 1)[0].reshape(2, 2, 2)
    t_shape = R.trace(shape.IsoSurface({"data": data, "iso": -0.04 * scale}),
                      [[0, 1, 0.5]], [[1, -1, 0]])[0]
    print(f"scale {scale:g}: cell t = {t}, shape t = {t_shape} (exact 0.3)")
    assert t == pytest.approx(0.3, abs=1e-6)
    assert t_shape == pytest.approx(0.3, abs=1e-6)


# ------------------------------------------------------------------ Small grids ---------

@pytest.fixture(scope="module")
def torus():
    return f32(R.torus_field())


@pytest.fixture(scope="module")
def sphere():
    return f32(R.sphere_field())


def assert_no_failures(s, label, o, d, t, t_ref):
    failed = s["failed"]
    assert len(failed) == 0, (
        f"{label}: {describe(s)}; e.g. ray {failed[0]}: o {o[failed[0]].tolist()}, "
        f"d {d[failed[0]].tolist()}: t {t[failed[0]]}, reference {t_ref[failed[0]]}")


@pytest.mark.parametrize("traversal", traversals())
def test07_axis_parallel_and_tiny_components(mods, torus, traversal):
    """Directions with components exactly 0, -0, denormal (1e-45, 1e-40) and tiny
    (1e-30, 1e-10); origins on node lines and cell faces: the same hits as the
    reference (no NaN, no lost ray, no endless loop)."""
    mi, dr, shape = mods
    rng = np.random.default_rng(17)
    n = 3000
    hi = np.array(torus.shape[::-1]) - 1.0
    d = rng.normal(size=(n, 3))
    small = rng.random((n, 3)) < 0.5
    small[np.all(small, axis=1), 0] = False
    tiny = rng.choice([0.0, -0.0, 1e-45, 1e-40, 1e-30, 1e-10], (n, 3))
    d = f32(np.where(small, tiny * rng.choice([-1, 1], (n, 3)), d))
    # Rays with small components start inside the box (half of them on cell faces and
    # node lines), the others 40 cells from the centre, aimed at it
    inside = rng.uniform(0, 1, (n, 3)) * hi
    inside[: n // 2] = np.round(inside[: n // 2] * 2) / 2
    outside = 0.5 * hi - 40 * d / np.linalg.norm(d, axis=1, keepdims=True)
    o = f32(np.where(small.any(axis=1)[:, None], inside, outside))
    t = R.trace(R.make_iso(torus, 0.0, traversal=traversal), o, d)
    t_ref = R.first_hit(torus, 0.0, o, d)
    s = R.score_rays(torus, 0.0, o, d, t, t_ref)
    print(f"{traversal}: {describe(s)}")
    assert s["nan"] == 0 and s["ref_hits"] > 500
    if traversal in exact_traversals():
        assert_no_failures(s, traversal, o, d, t, t_ref)


@pytest.mark.parametrize("kind", ["faces", "edges", "vertices"])
@pytest.mark.parametrize("traversal", traversals())
def test08_roots_on_cell_faces_no_cracks(mods, traversal, kind):
    """Rays aimed at surface points on cell faces, on cell edges, and at nodes whose
    value is the iso-value (integer data): no pinholes, i.e. a root on a face shared by
    two cells is reported by one of them (the roots lie within the rays' float32
    rounding, ~1e-7 .. 1e-6 cells, of the face). At iso-valued vertices 3 of 1500 rays
    hit a vertex the reference misses by a touch (the float32 field rounds it across:
    reported "off surface", e.g. macrocell ray 677, reference inf); no hit is late
    (test09)."""
    mi, dr, shape = mods
    values, iso, o, d = R.face_crack_cases(np.random.default_rng(7), kind, 1500)
    t = R.trace(R.make_iso(values, iso, traversal=traversal), o, d)
    t_ref = R.first_hit(values, iso, o, d)
    s = R.score_rays(values, iso, o, d, t, t_ref)
    print(f"{traversal} {kind}: {describe(s)}")
    assert s["nan"] == 0
    if traversal in exact_traversals():
        assert s["pinholes"] == 0, f"pinholes at {s['failed'][:5]}"
        if kind != "vertices":
            assert_no_failures(s, f"{traversal} {kind}", o, d, t, t_ref)


# Fixed: the fallback bracket was widened by a fixed 1e-4 cells, and at iso-valued
# nodes (where re-bracketing on the float64-exact cubic fails) hits landed up to 1e-4
# cells late; the widening is now a few float32 ulps of the largest grid coordinate.
def test09_no_late_hits_at_vertices(mods):
    """Rays aimed at nodes at the iso-value (integer data): no hit after a clear
    crossing. Minimal reproduction: data R.integer_field() (17^3, seed 1), iso 1, ray
    o = (10.604765892028809, 9.969155311584473, 9.880706787109375),
    d = (-0.5658355951309204, 0.028858952224254608, -0.8240128755569458) (through the
    node (10, 10, 9)): t = 1.0689019, reference 1.0688014 (1.0e-4 cells late, the
    margin); ray 660 likewise. With refine(..., margin=0) both are right to 3e-8 cells
    (and one 20000-ray edge case of the report too)."""
    mi, dr, shape = mods
    values, iso, o, d = R.face_crack_cases(np.random.default_rng(7), "vertices", 1500)
    t = R.trace(R.make_iso(values, iso), o, d)
    t_ref = R.first_hit(values, iso, o, d)
    s = R.score_rays(values, iso, o, d, t, t_ref)
    print(describe(s))
    both = np.isfinite(t) & np.isfinite(t_ref)
    gap = np.where(both, t - np.where(both, t_ref, 0), 0) * np.linalg.norm(d, axis=1)
    late = np.nonzero(both & R.clear_crossing(values, iso, o, d, t_ref) & (gap > R.GRID_TOL))[0]
    assert len(late) == 0, f"late hits: {[(i, t[i] - t_ref[i]) for i in late]}"


def _seam_configs():
    for tr in exact_traversals():
        if tr == "dda":
            continue
        if tr == "macrocell":
            for brick in (2, 4, 8):
                yield pytest.param(tr, {"brick": brick}, id=f"macrocell-{brick}")
        else:
            yield pytest.param(tr, {}, id=tr)


@pytest.mark.parametrize("traversal,extra", list(_seam_configs()))
def test10_no_seams_at_brick_boundaries(mods, torus, traversal, extra):
    """Rays through brick boundary planes (multiples of 2 .. 16 cells; 30 % lying in
    such a plane): every empty-space traversal returns bit-identically the hits of
    'dda' (no seam at macrocell, octree or nested-grid boundaries)."""
    mi, dr, shape = mods
    o, d = R.brick_seam_rays(np.random.default_rng(11), 4000, np.array(torus.shape[::-1]) - 1.0)
    base = R.trace(R.make_iso(torus, 0.0, traversal="dda"), o, d)
    t = R.trace(R.make_iso(torus, 0.0, traversal=traversal, **extra), o, d)
    assert np.isfinite(base).sum() > 1000
    differ = np.nonzero(~((t == base) | (np.isinf(t) & np.isinf(base))))[0]
    assert len(differ) == 0, (f"{len(differ)} rays differ from dda, e.g. {differ[0]}: "
                              f"o {o[differ[0]].tolist()}, d {d[differ[0]].tolist()}: "
                              f"{t[differ[0]]} vs {base[differ[0]]}")


@pytest.mark.parametrize("method", list(METHODS))
def test11_origins_inside_volume_and_surface(mods, torus, method):
    """Origins uniform in the grid box (some inside the torus, f < 0, where the first
    hit is the way out) and rays from the torus's core circle (inside the surface)."""
    mi, dr, shape = mods
    values, o, d = R.inside_origin_cases(np.random.default_rng(8), torus, 3000)
    phi = np.random.default_rng(9).uniform(0, 2 * np.pi, 500)
    core = R._C + np.stack([9 * np.cos(phi), 9 * np.sin(phi), 0 * phi], axis=1)
    u = np.random.default_rng(10).normal(size=(500, 3))
    o = np.concatenate([o, f32(core)])
    d = np.concatenate([d, f32(u / np.linalg.norm(u, axis=1, keepdims=True))])
    t = R.trace(R.make_iso(values, 0.0, method), o, d)
    t_ref = R.first_hit(values, 0.0, o, d)
    s = R.score_rays(values, 0.0, o, d, t, t_ref)
    print(f"{method}: {describe(s)}")
    assert s["nan"] == 0
    assert np.isfinite(t_ref[-500:]).all()                 # from the core, always a hit
    if method in EXACT:
        assert_no_failures(s, method, o, d, t, t_ref)


@pytest.mark.parametrize("distance", [1e4, 1e5, 1e6])
def test12_far_origins(mods, sphere, distance):
    """Cameras 1e4 .. 1e6 cells away: the ray setup runs in float64, so the only loss is
    the float32 t itself. Bound: |dt| <= ulp(t)/2 + 1e-6 cells (measured max excess
    over ulp/2: < 1e-6 cells); hit/miss identical."""
    mi, dr, shape = mods
    values, o, d = R.far_origin_cases(np.random.default_rng(9), sphere, distance, 1500)
    t = R.trace(R.make_iso(values, 0.0), o, d)
    t_ref = R.first_hit(values, 0.0, o, d)
    assert np.array_equal(np.isfinite(t), np.isfinite(t_ref))
    err, excess = R.far_origin_errors(t, t_ref, d)
    print(f"distance {distance:g}: |dt| max {err.max():.3g} cells, excess over ulp/2 "
          f"{excess.max():.3g}")
    assert np.isfinite(t).sum() > 500
    assert excess.max() <= 1e-6


# ------------------------------------------------------------------ Degenerate rays -----

DEGENERATE_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import shape
    from isomitsuba.cell import METHODS
    n = 8
    z, y, x = np.meshgrid(*[np.arange(n, dtype=float)] * 3, indexing="ij")
    # f = x - 2 below x = 2, 0 on [2, 4] (a plateau at the iso-value), x - 4 above
    data = np.where(x < 2, x - 2, np.where(x > 4, x - 4, 0.0)).astype(np.float32)
    nan, inf = float("nan"), float("inf")
    rays = json.loads(sys.argv[1])
    out = {}
    for tr in shape.TRAVERSALS:
        for m in METHODS:
            iso = shape.IsoSurface({"data": data, "iso": 0.0, "traversal": tr, "method": m})
            o = np.array([r[1] for r in rays], np.float32)
            d = np.array([r[2] for r in rays], np.float32)
            ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
            pi = iso.ray_intersect_preliminary(ray)
            t, valid = np.array(pi.t), np.array(pi.valid)
            out[tr + "/" + m] = {r[0]: [float(t[i]), bool(valid[i])]
                                 for i, r in enumerate(rays)}
    print(json.dumps(out))
""")

NAN, INF = float("nan"), float("inf")
DEGENERATE_RAYS = [
    # name, origin, direction
    ("zero direction, outside", [-3, 3.5, 3.5], [0, 0, 0]),
    ("zero direction, f != iso", [1.5, 3.5, 3.5], [0, 0, 0]),
    ("zero direction, f == iso", [3.0, 3.5, 3.5], [0, 0, 0]),
    ("NaN direction component", [-3, 3.5, 3.5], [NAN, 0, 0]),
    ("NaN direction", [-3, 3.5, 3.5], [NAN, NAN, NAN]),
    ("NaN origin", [NAN, 3.5, 3.5], [1, 0, 0]),
    ("inf direction", [-3, 3.5, 3.5], [INF, 0, 0]),
    ("inf origin", [-INF, 3.5, 3.5], [1, 0, 0]),
    ("origin 3e38 away", [-3e38, 3.5, 3.5], [1, 0, 0]),
    ("-0 components", [-3, 3.5, 3.5], [1, -0.0, -0.0]),
    ("denormal components", [-3, 3.5, 3.5], [1, 1e-45, -1e-40]),
]


@pytest.fixture(scope="module")
def degenerate_outcomes(variant):
    """t and valid of DEGENERATE_RAYS for every traversal and method, computed in a
    child process with a timeout, so that an endless loop fails instead of hanging."""
    rays = json.dumps([[name, o, d] for name, o, d in DEGENERATE_RAYS])   # NaN, Infinity
    try:
        done = subprocess.run([sys.executable, "-c", DEGENERATE_SCRIPT, rays], capture_output=True,
                              text=True, timeout=240, cwd=REPO)
    except subprocess.TimeoutExpired:
        pytest.fail("degenerate rays: the child process did not finish in 240 s (a hang)")
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test13_degenerate_rays_never_hang_nor_nan(degenerate_outcomes):
    """Zero, NaN and inf directions, NaN and inf origins, -0 and denormal components,
    for every traversal and method: the call returns (child process, timeout), t is
    never NaN, rays with a NaN or inf component miss (t = inf, not valid), and the -0
    / denormal rays hit the plateau at x = 2 (t = 5) where the method is exact. (Zero
    directions: test14.)"""
    for key, rays in degenerate_outcomes.items():
        traversal, method = key.split("/")
        for name, (t, valid) in rays.items():
            assert not np.isnan(t), f"{key} {name}: NaN t"
            if "NaN" in name or "inf" in name or "3e38" in name:
                assert np.isinf(t) and not valid, f"{key} {name}: t = {t}"
        if method in EXACT and traversal != "march":
            assert rays["-0 components"][0] == pytest.approx(5.0)
            assert rays["denormal components"][0] == pytest.approx(5.0)


def _zero_direction_params():
    for tr in traversals():
        for m in METHODS:
            # Fixed: midpoint/linear/march returned t = 1.7e38 and schwarze 3.4e38 (valid)
            # for a zero direction; the ray setup now makes it a miss
            yield pytest.param(tr, m, id=f"{tr}-{m}")


@pytest.mark.slow
@pytest.mark.parametrize("traversal,method", list(_zero_direction_params()))
def test14_zero_direction_defined_outcome(degenerate_outcomes, traversal, method):
    """Documented outcome of a zero direction vector: a miss (t = inf), except from a
    point where the field equals the iso-value exactly, where t = 0 is allowed (the
    reference's convention: the ray is that single point). Minimal reproduction of the
    bugs: data 8^3, f = x - 2 below x = 2, 0 on the plateau 2 <= x <= 4, x - 4 above,
    iso 0. Ray o = (3, 3.5, 3.5), d = (0, 0, 0): 'midpoint' and 'linear' (and every
    method with 'march') return t = 1.7014117e38, valid. Ray o = (1.5, 3.5, 3.5),
    d = 0 (f = -0.5): 'schwarze' returns t = 3.4028235e38, valid."""
    rays = degenerate_outcomes[f"{traversal}/{method}"]
    for name in ("zero direction, outside", "zero direction, f != iso"):
        t, valid = rays[name]
        assert np.isinf(t) and not valid, f"{name}: t = {t}, valid = {valid}"
    t, valid = rays["zero direction, f == iso"]
    assert t == 0.0 or (np.isinf(t) and not valid), f"t = {t}, valid = {valid}"


MARCH_HANG = textwrap.dedent("""
    import sys
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import shape
    length, step = int(sys.argv[1]), float(sys.argv[2])
    # 0 at y = 0 and 1 at y = 1 (every brick holds 0.5: the ray is not clipped), and 1
    # on the last layer: along y = 0.25 the field is 0.25, then rises to 1 in the last cell
    data = np.zeros((2, 2, length), np.float32)
    data[:, 1, :] = 1.0
    data[:, :, -1] = 1.0
    iso = shape.IsoSurface({"data": data, "iso": 0.5, "traversal": "march", "step": step})
    ray = mi.Ray3f(mi.Point3f(-1, 0.25, 0.5), mi.Vector3f(1, 0, 0))
    print(float(np.array(iso.ray_intersect_preliminary(ray).t)[0]))
""")


@pytest.mark.slow
@pytest.mark.slow
@pytest.mark.skipif("march" not in traversals(), reason="no 'march' traversal")
def test15_march_never_hangs_on_long_grids():
    """Minimal reproduction: nodes (2, 2, 34000), 0 at y = 0 and 1 at y = 1 and on the
    last layer, iso 0.5, traversal 'march' with step 1e-3, ray (-1, 0.25, 0.5) + t (1, 0,
    0): the field is 0.25 up to the last cell, where it reaches 0.5 a third of the way:
    expected t = 33999 + 1/3 (3.4e7 samples, ~7 s). Accumulating s + step, the march stalls at s = 32768 (at
    16384 .. 32768 cells the step silently doubles to one float32 ulp); the step budget
    then ends it with no hit. (The earlier reproduction, zeros up to the last layer, no
    longer walked the grid: the ray is clipped to the bricks that hold the iso-value.)"""
    try:
        done = subprocess.run([sys.executable, "-c", MARCH_HANG, "34000", "0.001"],
                              capture_output=True, text=True, timeout=120, cwd=REPO)
    except subprocess.TimeoutExpired:
        pytest.fail("march: no answer within 120 s (~7 s expected): an endless loop")
    assert done.returncode == 0, done.stderr[-2000:]
    assert float(done.stdout.split()[-1]) == pytest.approx(33999 + 1 / 3, abs=1e-2)


def test16_nan_and_inf_samples_are_refused(mods):
    """NaN/inf samples: the Volume refuses them when the shape is built
    (VolumeDataError), so no kernel ever reads one. The batch per-cell API does not
    validate: a NaN or inf corner makes that cell a miss (t = inf) for every method."""
    mi, dr, shape = mods
    from isomitsuba.errors import VolumeDataError
    data = np.random.default_rng(0).uniform(0, 1, (4, 4, 4)).astype(np.float32)
    for bad in (np.nan, np.inf, -np.inf):
        data[1, 2, 3] = bad
        with pytest.raises(VolumeDataError, match=r"NaN/inf samples \(first at x=3, y=2, z=1"):
            shape.IsoSurface({"data": data, "iso": 0.5})
    c = np.random.default_rng(1).normal(size=(4, 8))
    c[0, 3], c[1, :], c[2, 5], c[3, 5] = np.nan, np.nan, np.inf, -np.inf
    cases = R.make_cases(c, 0.0, [[0.1, 0.2, 0.3]] * 4, [[1, 0.5, 0.2]] * 4, 0.0, 0.9)
    for m in METHODS:
        assert np.isinf(R.run_cells(cases, m)).all(), m


def _direction_params():
    # Fixed by normalising the grid-space direction in the float64 ray setup. Before,
    # the cubic was built from the unnormalised direction: its coefficients scaled as
    # |d|^3 .. |d| and under/overflowed in float32 (depth errors ~6e-3 cells at |d|
    # 1e-12, wrong hits at 1e14), and margin = 1e-4 / norm(d) was inf below |d| ~1e-19
    # (every ray missed)
    for e in (-20, -15, -12, -10, 0, 10, 13, 14, 15):
        yield pytest.param(e, id=f"1e{e}")


@pytest.mark.parametrize("exponent", list(_direction_params()))
def test17_direction_length(mods, exponent):
    """Unit world rays in a grid whose cells are 10^-k world units have grid-space
    directions of length 10^k (t is the world parameter). Minimal reproduction: a 16^3
    sphere distance field, iso 5, ray o = (3.5, 3.5, 3.5) - 40 u, d = 1e-20 u: the
    shape returns inf (margin inf -> NaN refine); at d = 1e-12 u or 1e14 u hits are off
    by 6e-3 cells or wrong. Works for 1e-10 <= |d| <= 1e13."""
    mi, dr, shape = mods
    values, iso, o, d = R.direction_scale_cases(np.random.default_rng(10), exponent, 1000)
    t = R.trace(R.make_iso(values, iso), o, d)
    t_ref = R.first_hit(values, iso, o, d)
    s = R.score_rays(values, iso, o, d, t, t_ref)
    print(f"|d| 1e{exponent}: {describe(s)}")
    assert s["ref_hits"] > 100
    assert_no_failures(s, f"|d| 1e{exponent}", o, d, t, t_ref)


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("exponent", [-3, 3])
def test18_hits_do_not_depend_on_world_units(mods, method, exponent):
    """The same rays with grid-space directions 10^exponent times longer (a grid whose
    cells are 10^-exponent world units): the hits in cells are the same (hit/miss
    identical, depth within 1e-5 cells: measured max 2.3e-6 for every method but
    schwarze). Fixed: schwarze's eps compared coefficients of different degree, so at
    |d| = 1e-3 cubic cells were solved as quadratics (direction_scale_cases(rng(10),
    -3, 2000) of the report: 4 hit/miss changes and a depth change of 9.4 cells); it
    now solves on the interval mapped to [0, 1]. What remains is the closed form's
    conditioning, the study's "unstable", and what schwarze claims is asserted: hit/miss
    identical, depth within 5e-3 cells (docs/robustness.md: up to 3e-3; measured
    2.96e-3 at 1e-3 and 4.2e-4 at 1e3, the margin for other CPUs' rounding)."""
    mi, dr, shape = mods
    rays = [R.direction_scale_cases(np.random.default_rng(10), e, 2000) for e in (0, exponent)]
    iso = R.make_iso(rays[0][0], rays[0][1], method)
    base, scaled = (R.trace(iso, o, d) * np.linalg.norm(d, axis=1) for _, _, o, d in rays)
    differ = np.isfinite(base) != np.isfinite(scaled)
    both = np.isfinite(base) & np.isfinite(scaled)
    dt = np.abs(base[both] - scaled[both])
    print(f"{method} 1e{exponent}: {differ.sum()} hit/miss changes, max |dt| {dt.max():.3g}")
    assert differ.sum() == 0
    assert dt.max() <= (5e-3 if method == "schwarze" else 1e-5)


# ------------------------------------------------------------------ Whole images --------

@pytest.mark.parametrize("surface", ["sphere", "torus"])
@pytest.mark.parametrize("method", list(METHODS))
def test19_watertight_from_100_views(mods, method, surface):
    """Closed analytic surfaces sampled on 32^3 grids, camera rays of 100 random views
    (16 x 16 each, 25600 rays), against the reference: exact methods have no pinhole,
    no skipped root and no hit off the surface (max depth error measured 4e-6 cells);
    the others are measured (docs/robustness.md: no pinholes for the interpolation
    methods at this sampling, ~1 in 25000 for schwarze)."""
    mi, dr, shape = mods
    field = R.sphere_field() if surface == "sphere" else R.torus_field()
    s, (o, d, t) = R.watertight(field, method, n_views=100, res=16)
    print(f"{method} {surface}: {describe(s)}")
    assert s["nan"] == 0 and s["clear"] > 3000
    if method in EXACT:
        assert len(s["failed"]) == 0, f"pinholes/skipped/off surface at {s['failed'][:5]}"
        assert s["max"] < 2e-5


@pytest.mark.parametrize("traversal", traversals())
def test20_watertight_every_traversal(mods, traversal):
    """marmitt with every traversal, 25 random views of the torus: no pinholes."""
    mi, dr, shape = mods
    s, _ = R.watertight(R.torus_field(), "marmitt", traversal, n_views=25, res=16)
    print(f"{traversal}: {describe(s)}")
    assert s["nan"] == 0
    if traversal in exact_traversals():
        assert len(s["failed"]) == 0, f"{traversal}: rays {s['failed'][:5]}"


def _self_hit_params():
    for scale in (1e-3, 1.0, 1000.0):
        yield pytest.param("marmitt", scale, 60.0, id=f"marmitt-scale{scale:g}-camera60")
    # Fixed: si.p = ray(t) in float32 was off the surface by ~6e-8 * t along the ray
    # (0.004 cells for a camera 1e5 cells away, 12 % self-hits); the hit now carries
    # t's float32 residual and si.p is placed in float64 grid space
    yield pytest.param("marmitt", 1.0, 1e5, id="marmitt-scale1-camera1e5")
    for method in ("linear", "neubauer", "midpoint", "schwarze"):
        yield pytest.param(method, 1.0, 60.0, id=f"{method}-scale1-camera60")


@pytest.mark.parametrize("method,scale,camera", list(_self_hit_params()))
def test21_no_self_intersection(mods, method, scale, camera):
    """pbrt-style reintersection test, 1000 random cases: camera hits on the sphere,
    shadow/bounce rays spawned with bridge.spawn_ray (what the integrators use) into
    the incoming side (30 % grazing, 1e-3 .. 3e-2 above the tangent plane) must not
    hit the surface again within 0.05 cells, and the spawned origin must lie on the
    incoming side. The origin is offset by twice the hit's error bound
    (IsoSurface.hit_error; at least the method's spawn_floor); the bound itself must
    hold where it is more than first order. Mitsuba's own si.spawn_ray gives 3-4 %
    self-hits with linear and ~1 % with midpoint here (docs/robustness.md)."""
    mi, dr, shape = mods
    s = R.self_intersection(R.sphere_field(), scale, camera, n=1000, method=method)
    print(f"{method}, scale {scale:g}, camera {camera:g}: {describe(s)}")
    assert s["n"] == 1000
    assert s["self_hits"] == 0, f"self-hits in cases {s['failed'][:10].tolist()}"
    assert s["wrong_side"] == 0
    if method in ("marmitt", "linear", "neubauer"):
        assert s["bound_violations"] == 0
    assert s["max_error_over_bound"] < 2          # the spawn offset's factor
    if method == "marmitt":
        # Tight: ~1.4e-5 cells, where Mitsuba's offset is 9e-4 .. 0.09 cells
        assert s["min_ratio"] > 2 and s["min_offset_cells"] < 1e-4


def test21b_thin_occluder_above_the_surface(mods):
    """A grid at world scale 1e-3 (cells of 1e-3 units) and a native occluder 0.01
    cells above the surface: a shadow ray spawned with the hit's error bound sees it,
    Mitsuba's (1 + max|p|) * 8.9e-5 offset (0.09 cells) starts beyond it."""
    mi, dr, shape = mods
    from isomitsuba.integrators import bridge
    h = 1e-3
    field = R.sphere_field()
    centre = 0.5 * (np.array(field.shape[::-1]) - 1.0)
    iso = R.make_iso(R.f32(field), 0.0, "marmitt", to_world=mi.ScalarTransform4f().scale(h))
    o = (centre + [0.0, 0.0, 40.0]) * h
    ray = mi.Ray3f(mi.Point3f(*o.tolist()), mi.Vector3f(0, 0, -1))
    si = iso.compute_surface_interaction(ray, iso.ray_intersect_preliminary(ray))
    assert bool(si.is_valid()[0])
    p, n = np.array(si.p)[:, 0], np.array(si.n)[:, 0]
    lid = mi.load_dict({"type": "scene", "lid": {
        "type": "rectangle", "to_world": mi.ScalarTransform4f().translate((p + 0.01 * h * n).tolist())
        .scale(2 * h)}})
    ours = bridge.spawn_ray(si, si.n, [iso])
    theirs = si.spawn_ray(si.n)
    assert bool(lid.ray_test(ours)[0])
    assert not bool(lid.ray_test(theirs)[0])


def test22_determinism(mods):
    """The same scene (iso-surface, shadows, 4 spp) renders bit-identically twice, and
    the same rays give bit-identical t."""
    mi, dr, shape = mods
    field = R.torus_field().astype(np.float32)
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "isodirect"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at([15, -60, 40], [15, 15, 15],
                                                             [0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 48, "height": 48,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "iso": {"type": "isosurface", "data": mi.TensorXf(field), "iso": 0.0},
        "light": {"type": "point", "position": [40, -20, 60],
                  "intensity": {"type": "rgb", "value": 5000}}})
    a = np.array(mi.render(scene, seed=3))
    b = np.array(mi.render(scene, seed=3))
    assert (a > 0).mean() > 0.05
    assert np.array_equal(a, b)
    o, d = R.camera_views(np.random.default_rng(2), 4, 32, np.full(3, 31.0), 64)
    iso = R.make_iso(field, 0.0)
    t1, t2 = R.trace(iso, o, d), R.trace(iso, o, d)
    assert np.array_equal(t1, t2)
