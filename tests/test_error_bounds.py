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

import isomitsuba
from isomitsuba.data import brainsmall_path
from isomitsuba.study import cases as R


@pytest.fixture(scope="module", autouse=True)
def variant():
    isomitsuba.set_variant("llvm_ad_rgb")


def family(name, n=20000, seed=3):
    cases = getattr(R, "cells_" + name)(np.random.default_rng(seed), n)
    return cases, R.cell_reference(cases)


def cubic_parts(cases):
    """Float64 coefficients (lowest first) of each case's cubic in t, and its value
    at a parameter."""
    k = R.cubic64(cases.c - cases.iso[:, None], cases.o, cases.d)
    at = lambda t: ((k[:, 3] * t + k[:, 2]) * t + k[:, 1]) * t + k[:, 0]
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
    d1 = lambda s: (3 * k[:, 3] * s + 2 * k[:, 2]) * s + k[:, 1]
    d2 = lambda s: 6 * k[:, 3] * s + 2 * k[:, 2]
    # f' is a parabola: its extremum at -k2 / (3 k3), if inside
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s_ext = np.clip(np.where(k[:, 3] != 0, -k[:, 2] / (3 * k[:, 3]), t0), t0, t1)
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
def brain_rays():
    import mitsuba as mi
    from isomitsuba.shape import IsoSurface
    from isomitsuba.reference import first_hit
    rng = np.random.default_rng(4)
    centre = np.array([63.5, 63.5, 41.5])
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (centre + 150 * u).astype(np.float32)
    d = (centre + rng.uniform(-50, 50, (4000, 3)) - o).astype(np.float32)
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
def test04_march_bounds(brain_rays, step):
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
    trace, t1, t2 = brain_rays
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
