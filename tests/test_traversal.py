"""Every traversal against 'dda' with 'marmitt' (which visits every cell), on random
rays through BrainSmall, and the traversal options' validation.

Empty-space skipping (macrocell, octree, nested) must not change the first hit: the
results are compared bit for bit. The stepping ray ('march') is not first-hit exact by
design: it may step over a crossing pair closer than a step; its hits are checked to be
roots, and its misses to be such pairs (the reference has a hit there, but the field has
the same sign at both ends of every step)."""

import numpy as np
import pytest

from isomitsuba.study.rays import brain_rays
from isomitsuba.data import brainsmall_path
from isomitsuba.errors import ParameterError
from isomitsuba.reference import trilinear


@pytest.fixture(scope="module")
def setup(mi):
    from isomitsuba.shape import IsoSurface
    o, d = brain_rays(np.random.default_rng(4), 5000, spread=50)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))

    def trace(**kw):
        iso = IsoSurface({"filename": brainsmall_path(), "iso": 65.5, **kw})
        return np.array(iso.ray_intersect_preliminary(ray).t, np.float64), iso

    base, iso = trace(traversal="dda")
    return trace, base, o.astype(np.float64), d.astype(np.float64), iso.volume.data


@pytest.mark.parametrize("kw", [
    dict(traversal="macrocell"), dict(traversal="macrocell", brick=8),
    dict(traversal="octree"), dict(traversal="octree", depth=2),
    dict(traversal="octree", depth=7), dict(traversal="nested"),
    dict(traversal="nested", factors="8,2"), dict(traversal="nested", factors="2,2,2")])
def test01_skipping_does_not_change_the_first_hit(setup, kw):
    trace, base, o, d, values = setup
    t, _ = trace(**kw)
    assert np.isfinite(base).sum() > 2000
    assert np.array_equal(np.isfinite(t), np.isfinite(base))
    fin = np.isfinite(t)
    assert np.array_equal(t[fin], base[fin])


def test01b_cell_bits_at_an_iso_value_of_the_samples(mi):
    """macrocell at brick 2 steps over cells whose corners do not straddle the
    iso-value; at an iso-value the samples take (corners exactly at it count as
    crossings) it still finds dda's hits, bit for bit."""
    from isomitsuba.shape import IsoSurface
    o, d = brain_rays(np.random.default_rng(5), 3000, spread=50)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    t = {}
    for traversal in ("dda", "macrocell"):
        iso = IsoSurface({"filename": brainsmall_path(), "iso": 65, "traversal": traversal})
        t[traversal] = np.array(iso.ray_intersect_preliminary(ray).t, np.float64)
    assert iso.grid_traversal.skip.cell_bits
    assert np.isfinite(t["dda"]).sum() > 1000
    assert np.array_equal(t["macrocell"], t["dda"])


@pytest.mark.parametrize("step", [0.25, 1.0])
def test02_march_hits_are_roots_and_misses_are_thin(setup, step):
    trace, base, o, d, values = setup
    t, _ = trace(traversal="march", step=step)
    hit = np.isfinite(t)
    # Every reported hit lies on the surface (field within float32 rounding of iso)
    f = trilinear(values, o[hit] + t[hit, None] * d[hit]) - 65.5
    assert np.abs(f).max() < 1e-2
    # It is never *before* the true first hit (it samples the same field)
    assert (t[hit & np.isfinite(base)] >= base[hit & np.isfinite(base)] - 1e-4).all()
    # No hit where there is none
    assert not (hit & ~np.isfinite(base)).any()
    # Misses and late hits happen where a crossing pair fits between two samples: the
    # field at the sample before and after the true hit has the same sign
    lost = np.isfinite(base) & (~hit | (t > base + 1e-3))
    if lost.any():
        h = step / np.linalg.norm(d[lost], axis=1)
        before = trilinear(values, o[lost] + (base[lost] - h)[:, None] * d[lost]) - 65.5
        after = trilinear(values, o[lost] + (base[lost] + h)[:, None] * d[lost]) - 65.5
        assert np.mean(np.sign(before) == np.sign(after)) > 0.9
    print(f"march step {step}: {lost.sum()} of {np.isfinite(base).sum()} first hits "
          f"lost or late")


def test03_march_loses_fewer_hits_with_smaller_steps(setup):
    trace, base, o, d, values = setup
    lost = []
    for step in (2.0, 0.5, 0.125):
        t, _ = trace(traversal="march", step=step)
        lost.append(int(np.sum(np.isfinite(base) & ~(np.abs(t - base) < 1e-3))))
    assert lost[0] > lost[1] > lost[2]


@pytest.mark.parametrize("kw,pattern", [
    (dict(traversal="kdtree"), r'Invalid traversal "kdtree", must be one of: macrocell, '
                               r'dda, octree, nested, march'),
    (dict(traversal="octree", depth=0), r"depth must be in 1..10, got 0"),
    (dict(traversal="nested", factors="3,2"), r'factors must be powers of two >= 2 '
                                              r'separated by commas \(e\.g\. "4,4"\), got "3,2"'),
    (dict(traversal="march", step=0.0), r"step must be in \[0\.001, 100\] cells, got 0\.0"),
])
def test04_validation(setup, kw, pattern):
    trace, *_ = setup
    with pytest.raises(ParameterError, match=pattern):
        trace(**kw)


def test05_rays_start_in_the_empty_part_of_the_grid(mi):
    """Rays are clipped to the box of the bricks that may hold the surface: a ball in
    one corner of a larger grid, rays starting inside the grid's empty part (outside
    that box) and pointing in all directions, every traversal against the float64
    reference, and fewer loop steps than the whole grid would take."""
    from isomitsuba.reference import first_hit
    from isomitsuba.shape import IsoSurface
    n = 40
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float64),) * 3, indexing="ij")
    field = (6 - np.sqrt((x - 8) ** 2 + (y - 9) ** 2 + (z - 7) ** 2)).astype(np.float32)
    rng = np.random.default_rng(8)
    o = rng.uniform(20, 38, (3000, 3))
    aim = np.array([8.0, 9.0, 7.0]) + rng.uniform(-8, 8, (3000, 3))
    d = np.where(rng.uniform(size=(3000, 1)) < 0.8, aim - o, rng.normal(size=(3000, 3)))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o, d = o.astype(np.float32), d.astype(np.float32)
    ref = first_hit(field.astype(np.float64), 0.0, o.astype(np.float64),
                    d.astype(np.float64))
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    for traversal in ("dda", "macrocell", "octree", "march"):
        iso = IsoSurface({"data": field, "iso": 0.0, "traversal": traversal,
                          **({"step": 0.1} if traversal == "march" else {})})
        t = np.array(iso.ray_intersect_preliminary(ray).t, np.float64)
        assert np.isfinite(ref).sum() > 1000
        assert np.array_equal(np.isfinite(t), np.isfinite(ref)), traversal
        hit = np.isfinite(ref)
        assert np.abs(t[hit] - ref[hit]).max() < 1e-3, traversal
    # dda visits every cell: clipped to the ball's box it takes far fewer steps than
    # the distance to the far side of the grid
    steps = np.array(IsoSurface({"data": field, "iso": 0.0, "traversal": "dda"})
                     .traversal_steps(ray))
    assert steps[~np.isfinite(ref)].mean() < 20


def test06_march_step_is_a_kernel_input(mi, dr):
    """The march step is an opaque input: a second shape with another step launches
    only the kernels the first one compiled (no new kernel hash), and its hits differ."""
    from isomitsuba.shape import IsoSurface
    from isomitsuba.study.fields import ball
    from isomitsuba.traversal import make_traversal
    rng = np.random.default_rng(6)
    u = rng.normal(size=(512, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (16 + 60 * u).astype(np.float32)                 # ball of 33^3 nodes, centre 16
    d = (16 + rng.uniform(-8, 8, (512, 3)) - o).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    values = ball(33, 0.6)

    def hashes_and_t(step):
        shape = IsoSurface(values, iso=0.0, method="linear",
                           traversal=make_traversal("march", step=step))
        dr.kernel_history()
        t = np.array(shape.ray_intersect_preliminary(ray).t)
        return {k["hash"] for k in dr.kernel_history()
                if k["type"] == dr.KernelType.JIT}, t

    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes_and_t(0.5)                        # a first launch compiles lazily
        first, t1 = hashes_and_t(0.5)
        later, t2 = hashes_and_t(0.37)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    assert first and later <= first, later - first
    assert np.isfinite(t1).sum() > 200
    assert not np.array_equal(t1, t2)
