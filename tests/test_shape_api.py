"""The post-3.9.1 Python-shape API surface of IsoSurface, exercised exactly as a Mitsuba
that can call Python shapes would (docs/bridge.md, "Upgrading past Mitsuba 3.9.1"):
``bbox``, ``primitive_count``, ``ray_intersect_preliminary``,
``compute_surface_interaction`` and the hit's error bound (``p_err`` on Mitsuba's newer
``SurfaceInteraction``; ``IsoSurface.hit_error`` fills it), on a bare ``IsoSurface``:
no stand-in, no bridge, no scene. The switch to a true ``mi.Shape`` then stays a
base-class change."""

import inspect
import re

import numpy as np
import pytest

from isomitsuba.reference import first_hit_world
from isomitsuba.study.fields import ball

pytestmark = pytest.mark.usefixtures("variant")

API = ("bbox", "primitive_count", "ray_intersect_preliminary",
       "compute_surface_interaction", "ray_test")
N = 20
SHIFT = np.array([0.5, -0.25, 2.0])
SCALE = 2 / (N - 1)


def binding_parameters(mi, name):
    """(name, default) of ``mi.Shape.<name>``'s parameters after ``self``, from the
    nanobind signature line of its docstring."""
    line = getattr(mi.Shape, name).__doc__.splitlines()[0]
    inside = line[line.index("(") + 1:line.rindex(") ->")]
    out = []
    for part in [p.strip() for p in inside.split(",")][1:]:
        pname, _, default = part.partition("=")
        out.append((pname.split(":")[0].strip(), default.strip() or None))
    return out


@pytest.fixture(scope="module")
def shape(mi):
    from isomitsuba.shape import IsoSurface
    return IsoSurface({"data": ball(N), "iso": 0.2, "to_world": mi.ScalarTransform4f()
                       .translate(SHIFT.tolist()).translate(-1).scale(SCALE)})


def test01_signatures_match_mitsubas_shape(mi, shape):
    """Same parameter names in the same order, same defaults, as mi.Shape's methods;
    compute_surface_interaction also takes C++'s recursion_depth (before active), which
    the 3.9.1 binding leaves out."""
    for name in API:
        ours = list(inspect.signature(getattr(shape, name)).parameters.values())
        theirs = binding_parameters(mi, name)
        names = [p.name for p in ours if p.name != "recursion_depth"]
        assert names == [n for n, _ in theirs], name
        for p in ours:
            default = dict(theirs).get(p.name)
            if default is not None:
                assert str(p.default) == default, (name, p.name, p.default, default)
    order = list(inspect.signature(shape.compute_surface_interaction).parameters)
    assert order.index("recursion_depth") == order.index("active") - 1


def test02_bbox_and_primitive_count(mi, shape):
    bb = shape.bbox()
    assert isinstance(bb, mi.ScalarBoundingBox3f)
    assert np.allclose(np.array(bb.min), SHIFT - 1, atol=1e-5)
    assert np.allclose(np.array(bb.max), SHIFT + 1, atol=1e-5)
    assert shape.primitive_count() == 1


def rays(mi, n=2000, seed=4):
    """Rays from a sphere of radius 4 around the ball towards random points near it."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = SHIFT + 4 * o / np.linalg.norm(o, axis=1, keepdims=True)
    d = SHIFT + rng.uniform(-0.9, 0.9, size=(n, 3)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o, d, mi.Ray3f(mi.Point3f(*o.T.astype(np.float32)),
                          mi.Vector3f(*d.T.astype(np.float32)))


def test03_intersection_and_interaction(mi, dr, shape):
    o, d, ray = rays(mi)
    pi = shape.ray_intersect_preliminary(ray)
    assert isinstance(pi, mi.PreliminaryIntersection3f)
    si = shape.compute_surface_interaction(ray, pi)
    assert isinstance(si, mi.SurfaceInteraction3f)
    valid = np.array(pi.is_valid())
    assert np.array_equal(valid, np.array(si.is_valid()))
    assert np.array_equal(np.array(shape.ray_test(ray)), valid)

    # Against the float64 reference (world rays, grid-space field)
    to_grid = np.linalg.inv(np.array(shape._grid_to_world_s.matrix, dtype=np.float64))
    o32 = np.array(ray.o, dtype=np.float64).T
    d32 = np.array(ray.d, dtype=np.float64).T
    t_ref = first_hit_world(ball(N), 0.2, o32, d32, to_grid)
    assert np.array_equal(valid, np.isfinite(t_ref))
    assert valid.mean() > 0.3
    t = np.array(pi.t)[valid]
    assert np.abs(t - t_ref[valid]).max() < 1e-4
    p = np.array(si.p).T[valid]
    assert np.abs(p - (o32 + t_ref[:, None] * d32)[valid]).max() < 1e-4
    n = np.array(si.n).T[valid]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)
    radial = ((p - SHIFT) * n).sum(1) / np.linalg.norm(p - SHIFT, axis=1)
    assert (radial > 0.99).all()                      # out of the ball (inside="above")
    assert np.array_equal(np.array(si.shape == pi.shape), np.ones_like(valid))


@pytest.mark.parametrize("traversal", ["macrocell", "dda", "octree", "march"])
def test03b_ray_test_is_the_hit_within_maxt(mi, traversal):
    """ray_test (which skips the placement of the hit) says "hit" exactly where the
    preliminary intersection finds one within [0, maxt], for every kind of traversal,
    with maxt anywhere along the rays (before, across and beyond the surface); rays
    whose hit lies within 1e-5 of maxt (rounding of the placed hit) are left out."""
    from isomitsuba.shape import IsoSurface
    shape = IsoSurface({"data": ball(N), "iso": 0.2, "traversal": traversal,
                        "to_world": mi.ScalarTransform4f().translate(SHIFT.tolist())
                        .translate(-1).scale(SCALE)})
    _, _, ray = rays(mi, n=4000, seed=7)
    t_full = np.array(shape.ray_intersect_preliminary(ray).t)
    maxt = np.random.default_rng(8).uniform(2.0, 6.0, 4000).astype(np.float32)
    ray.maxt = mi.Float(maxt)
    want = np.array(shape.ray_intersect_preliminary(ray).is_valid())
    got = np.array(shape.ray_test(ray))
    clear = ~(np.abs(t_full - maxt) <= 1e-5 * maxt)
    assert np.array_equal(got[clear], want[clear])
    assert want[clear].sum() > 500 and (~want[clear]).sum() > 500
    assert (np.isfinite(t_full) & ~want).sum() > 200       # hits beyond maxt occur


def test04_error_bound(mi, dr, shape):
    """The bound that fills p_err after 3.9.1: it covers the hit's distance from the
    exact surface (float64 reference), and p_err is set where Mitsuba has the field."""
    o, d, ray = rays(mi, seed=5)
    pi = shape.ray_intersect_preliminary(ray)
    si = shape.compute_surface_interaction(ray, pi)
    valid = np.array(pi.is_valid())
    bound = np.array(shape.hit_error(si, pi.is_valid()))[valid]
    to_grid = np.linalg.inv(np.array(shape._grid_to_world_s.matrix, dtype=np.float64))
    o32 = np.array(ray.o, dtype=np.float64).T
    d32 = np.array(ray.d, dtype=np.float64).T
    t_ref = first_hit_world(ball(N), 0.2, o32, d32, to_grid)[valid]
    exact = o32[valid] + t_ref[:, None] * d32[valid]
    n = np.array(si.n).T[valid]
    along_normal = np.abs(((np.array(si.p).T[valid] - exact) * n).sum(1))
    assert (bound > 0).all() and (along_normal <= bound).all()
    if hasattr(si, "p_err"):
        assert np.array_equal(np.array(si.p_err)[valid], bound)
