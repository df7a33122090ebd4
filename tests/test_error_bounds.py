"""Asserted error and hit/miss bounds for every method and for ``march``, derived from
what each does (stated per test), so that a regression in them fails.

Single cells run through ``intersect_cells`` (the renderer's float32 arithmetic) on the
case families of :mod:`isomitsuba.study.cases`, against the float64 reference on the
same float32 inputs; whole rays run through ``IsoSurface`` on BrainSmall. Depths in
cells (the directions of the families are unit length or the reference's scale is
applied).
"""

import numpy as np
import pytest

from isomitsuba.data import brainsmall_path
from isomitsuba.study import cases as R
from isomitsuba.study.rays import brain_rays

pytestmark = pytest.mark.usefixtures("variant")


def family(name, n=20000, seed=3):
    cases = getattr(R, "cells_" + name)(np.random.default_rng(seed), n)
    return cases, R.cell_reference(cases)


def cubic_parts(cases):
    """Float64 coefficients (a, b, c, d), highest degree first, of each case's cubic in
    t, and its value at a parameter."""
    k = R.cubic64(cases.c - cases.iso[:, None], cases.o, cases.d)
    at = lambda t: ((k[:, 0] * t + k[:, 1]) * t + k[:, 2]) * t + k[:, 3]
    return k, at


def test01_marmitt_depth_on_random_cells():
    """marmitt is exact: on 20000 random cells, hit/miss as the reference and depth
    p99 <= 1e-6, max <= 1e-5 cells (measured p99 3.4e-7, max 2.5e-6: about 3x and 4x;
    a Newton loop stopped at 4e-3 cells gives p99 7.0e-5, max 5.3e-4)."""
    cases, ref = family("random")
    t = R.run_cells(cases, "marmitt")
    assert np.array_equal(np.isfinite(t), np.isfinite(ref))
    both = np.isfinite(t)
    err = np.abs(t[both] - ref[both]) * np.linalg.norm(cases.d[both], axis=1)
    assert both.sum() > 8000
    assert np.percentile(err, 99) <= 1e-6 and err.max() <= 1e-5, err.max()


@pytest.mark.parametrize("method", ["midpoint", "linear", "neubauer"])
@pytest.mark.parametrize("name", ["random", "three_roots", "close_pair"])
def test02_sign_test_methods_hit_exactly_where_the_ends_bracket(method, name):
    """midpoint, linear and neubauer detect a crossing by the signs at the cell's
    entry and exit only: a hit exactly where f(t0) and f(t1) bracket 0 (in float64; the
    cases with |f| < 1e-6 S at an end, S the cell's largest |corner - iso|, are left
    to rounding), a miss elsewhere. So their misses are exactly the reference hits
    with an even number of crossings (all of close_pair's pairs), and every hit lies
    in [t0, t1]."""
    cases, ref = family(name, n=5000)
    t = R.run_cells(cases, method)
    _, at = cubic_parts(cases)
    f0, f1 = at(cases.t0.astype(np.float64)), at(cases.t1.astype(np.float64))
    scale = np.abs(cases.c - cases.iso[:, None]).max(axis=1)
    clear = (np.abs(f0) > 1e-6 * scale) & (np.abs(f1) > 1e-6 * scale)
    brackets = np.sign(f0) != np.sign(f1)
    assert clear.sum() > 0.9 * len(t)
    assert np.array_equal(np.isfinite(t)[clear], brackets[clear])
    hit = np.isfinite(t)
    assert ((t[hit] >= cases.t0[hit]) & (t[hit] <= cases.t1[hit] * (1 + 1e-6))).all()
    # Reference hits lost: exactly those whose ends lie on one side
    lost = np.isfinite(ref) & ~hit & clear
    assert np.array_equal(lost, np.isfinite(ref) & ~brackets & clear)


@pytest.mark.parametrize("method", ["midpoint", "linear", "neubauer"])
def test03_interpolation_error_bounds(method):
    """Where the cell's cubic is monotone on [t0, t1] with one root r (random cells):

    - midpoint returns the middle: |t - r| <= (t1 - t0) / 2;
    - linear returns the root of the chord: the chord misses f by at most
      max|f''| (t1 - t0)^2 / 8 (linear interpolation error), so
      |t - r| <= max|f''| (t1 - t0)^2 / (8 min|f'|);
    - neubauer's regula falsi keeps a bracket of the root inside [t0, t1] on which f is
      still monotone, so its last chord obeys the same bound.

    (Plus 1e-6 cells of float32 rounding.) max|f''| and min|f'| are taken over
    [t0, t1] from the float64 cubic (at the ends and the derivative's extremum)."""
    cases, ref = family("random")
    t = R.run_cells(cases, method)
    k, at = cubic_parts(cases)
    t0, t1 = cases.t0.astype(np.float64), cases.t1.astype(np.float64)
    d1 = lambda s: (3 * k[:, 0] * s + 2 * k[:, 1]) * s + k[:, 2]
    d2 = lambda s: 6 * k[:, 0] * s + 2 * k[:, 1]
    # f' is a parabola: its extremum at -b / (3 a), if inside
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s_ext = np.clip(np.where(k[:, 0] != 0, -k[:, 1] / (3 * k[:, 0]), t0), t0, t1)
    d1_all = np.stack([d1(t0), d1(t1), d1(s_ext)])
    monotone = (np.sign(d1_all) == np.sign(d1_all[0])).all(axis=0)
    min_d1 = np.abs(d1_all).min(axis=0)
    max_d2 = np.maximum(np.abs(d2(t0)), np.abs(d2(t1)))
    one_root = monotone & (np.sign(at(t0)) != np.sign(at(t1))) & (min_d1 > 1e-3)
    sel = one_root & np.isfinite(ref)
    assert sel.sum() > 3000
    err = np.abs(t[sel] - ref[sel])
    length = (t1 - t0)[sel]
    if method == "midpoint":
        bound = length / 2
    else:
        bound = max_d2[sel] * length ** 2 / (8 * min_d1[sel])
    assert np.isfinite(t[sel]).all()
    assert (err <= bound + 1e-6).all(), (err - bound).max()


@pytest.fixture(scope="module")
def brain_hits(mi):
    """4000 unit rays at BrainSmall (iso 65.5), their first and second roots (float64
    reference) and a tracer for shape parameters."""
    from isomitsuba.shape import IsoSurface
    from isomitsuba.reference import first_hit
    o, d = brain_rays(np.random.default_rng(4), 4000, spread=50)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    probe = IsoSurface({"filename": brainsmall_path(), "iso": 65.5})
    values = probe.volume.data
    o64, d64 = o.astype(np.float64), d.astype(np.float64)
    t1 = first_hit(values, 65.5, o64, d64)
    # The second root along the ray, just past the first
    t2 = first_hit(values, 65.5, o64, d64, tmin=np.where(np.isfinite(t1), t1 + 1e-6, 0.0))
    trace = lambda **kw: np.array(IsoSurface({"filename": brainsmall_path(), "iso": 65.5,
                                              **kw}).ray_intersect_preliminary(ray).t,
                                  np.float64)
    return trace, t1, t2


@pytest.mark.parametrize("step", [0.5, 2.0])
def test04_march_bounds(brain_hits, step):
    """The march samples every ``step`` cells and refines inside the first segment with
    a sign change (16 Illinois steps). So (4000 BrainSmall rays, iso 65.5):

    - it never reports a hit where the reference has none, nor before the first root;
    - a first hit it loses (a miss, or a hit past the first root) has a second root
      within one step of the first (the pair fits between two samples);
    - where it finds the first root (the segment holds one root) the depth is the
      root's to 1e-4 cells (measured max 6.0e-5 at step 0.5, 7.1e-5 at step 2: a few
      float32 ulps of s ~ 150; one Illinois step instead of 16 gives ~0.03);
    - it loses at most 5 % of the first hits at step 0.5 and 25 % at step 2 (measured
      64 and 324 of 2151: 3.0 % and 15 %)."""
    trace, t1, t2 = brain_hits
    t = trace(traversal="march", step=step)
    hit, ref = np.isfinite(t), np.isfinite(t1)
    assert ref.sum() > 1500
    assert not (hit & ~ref).any()
    assert (t[hit] >= t1[hit] - 1e-4).all()
    with np.errstate(invalid="ignore"):             # inf - inf where both miss
        first = hit & (np.abs(t - t1) <= 1e-3)
    lost = ref & ~first
    assert (t2[lost] - t1[lost] <= step * (1 + 1e-6)).all()
    assert np.abs(t[first] - t1[first]).max() <= 1e-4
    assert lost.sum() <= (0.05 if step == 0.5 else 0.25) * ref.sum()


def test05_schwarze_failure_rate_on_random_cells():
    """schwarze claims no exactness (a closed form, ill-conditioned near degenerate
    cubics), so its bounds are measured ones, about 1.5-2x: on 10000 random cells no
    NaN, no hit outside the interval, failures (missed, wrong root, inaccurate; the
    report's scoring) <= 6 % (measured 4.0 %, docs/robustness.md 3.9 % of 20000),
    hit/miss disagreements <= 70 (measured 36), depth p99 <= 1.6e-3 cells (measured
    8.1e-4)."""
    cases = R.cells_random(np.random.default_rng(3), 10000)
    refs = R.reference_set(cases)
    t = R.run_cells(cases, "schwarze")
    s = R.score_cells(cases, t, refs)
    assert s["nan"] == 0 and s["outside"] == 0
    assert s["fail"] <= 0.06 * s["n"], s["fail"]
    ref = refs[:, 0]
    assert (np.isfinite(t) != np.isfinite(ref)).sum() <= 70
    both = np.isfinite(t) & np.isfinite(ref)
    err = np.abs(t[both] - ref[both]) * np.linalg.norm(cases.d[both], axis=1)
    assert np.percentile(err, 99) <= 1.6e-3


def test06_march_places_hits_by_the_method_rule(brain_hits):
    """march with ``midpoint`` puts the hit in the middle of the first segment whose
    ends bracket the iso-value, so where that segment holds the first root alone (no
    second root within a step), |t - root| <= step / 2 (step 2 cells; plus 1e-4 of
    rounding); with ``linear`` on the chord, inside the segment: |t - root| <= step."""
    trace, t1, t2 = brain_hits
    step = 2.0
    with np.errstate(invalid="ignore"):             # inf - inf: no root at all
        alone = np.isfinite(t1) & ~(t2 - t1 <= step)
    for method, bound in (("midpoint", step / 2), ("linear", step)):
        t = trace(traversal="march", step=step, method=method)
        assert np.isfinite(t[alone]).all()
        err = np.abs(t[alone] - t1[alone])
        assert err.max() <= bound + 1e-4, (method, err.max())
        assert np.median(err) > 1e-3              # not exact: the rule, not a root
