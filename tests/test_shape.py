"""Tests of the ``isosurface`` shape (isomitsuba/shape.py) on its own: creation, analytic
fields, BrainSmall against the float64 reference, normals, kernel reuse and validation.

Expected values come from closed forms (a plane, a sphere) or from
:mod:`isomitsuba.reference` (float64, no shared code), never from the code under test.
Grid space: node (i, j, k) = data[k, j, i] sits at the point (i, j, k); object space is
grid * spacing, world = to_world * object. Ray parameters t are world parameters.

Measured on the dev machine (2 cores, LLVM; commit ce1a781), float32 renderer vs the
float64 reference, in cells (unit rays in a spacing-1 grid), 4000 random rays per case:

- BrainSmall iso 35: hit/miss agreement 4000/4000, |dt| median 1.5e-6, p99 3.7e-6,
  max 4.3e-6; iso 65: median 1.7e-6, p99 3.8e-6, max 6.1e-6. (Among 40000 rays a few
  were off by up to 9e-3 cells before the refine fix 1e509b6: test10.)
- Normals at BrainSmall hits: 'exact' vs -reference.gradient max 5.3e-6 deg;
  'grid' vs numpy central differences max 9.9e-6 deg.
- Plane field: |dt| / t max 5.8e-8 (8e-8 with a world transform); normals 6e-6 deg.
- Sphere (R = 20 cells, 64^3): the hit lies between radius R - 0.01249 and R - 0.0003
  (bound 1 / (4 (R - sqrt 3)) = 0.0137, see test06); exact normals within 1.92 deg of
  the radial direction, grid normals within 0.032 deg.
- dda and macrocell (bricks 2 to 32) give bit-identical t.

Regression tests for bugs found while writing this file: test03 (the stand-in lost its
id), test08 (macrocell dropped rays in the upper boundary plane), test09 (holes where
the surface lies on a node layer), test10 (refine convergence at a bracket end).
"""

import numpy as np
import pytest

from isomitsuba.study.fields import sample

# ------------------------------------------------------------------ Fixtures ------------


pytestmark = pytest.mark.usefixtures("variant")


@pytest.fixture
def mods(variant):
    """Variant-specific modules, looked up after the variant is set (they are reloaded
    on every variant change)."""
    import drjit as dr
    import mitsuba as mi

    from isomitsuba import shape
    return mi, dr, shape


# ------------------------------------------------------------------ Helpers -------------

def f32(a):
    """Round to float32 and back: the rays the renderer really traces."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def trace(mi, iso, o, d, maxt=None):
    """Intersect (N, 3) rays with ``iso``; returns t, n, p (float64) and the hit cell."""
    ray = mi.Ray3f(mi.Point3f(np.asarray(o, np.float32).T),
                   mi.Vector3f(np.asarray(d, np.float32).T))
    if maxt is not None:
        ray.maxt = mi.Float(np.asarray(maxt, np.float32))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    nx, ny, _ = iso.volume.shape_xyz
    idx = np.array(pi.prim_index, dtype=np.int64)
    cell = np.stack([idx % nx, (idx // nx) % ny, idx // (nx * ny)], axis=1)
    return (np.array(pi.t, dtype=np.float64), np.array(si.n, dtype=np.float64).T,
            np.array(si.p, dtype=np.float64).T, cell)


def angle_deg(a, b):
    """Angle between rows of a and b in degrees; atan2 form, accurate near 0 (arccos of a
    float32 dot product cannot resolve angles below ~0.03 degrees)."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1),
                                 np.sum(a * b, axis=1)))


def rays_at_box(rng, n, hi, radius):
    """Rays from uniform points on a sphere of ``radius`` around the box [0, hi] towards
    uniform points inside it; unit directions, float32-representable."""
    centre = 0.5 * np.asarray(hi, dtype=np.float64)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = centre + radius * u
    d = rng.uniform(0, 1, (n, 3)) * hi - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return f32(o), f32(d)


def sphere_t(o, d, centre, radius):
    """First intersection t of rays (unit d) with a sphere, inf where they miss."""
    oc = o - centre
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - radius * radius)
    return np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)


def central_differences(v):
    """Vertex gradients (Z, Y, X, 3), components (X, Y, Z): (v[i+1] - v[i-1]) / 2 inside,
    one-sided v[1] - v[0] / v[-1] - v[-2] at the border (written out, not np.gradient)."""
    g = np.zeros(v.shape + (3,))
    for axis, comp in ((2, 0), (1, 1), (0, 2)):
        a = np.moveaxis(v, axis, 0)
        out = np.empty_like(a)
        out[1:-1] = 0.5 * (a[2:] - a[:-2])
        out[0], out[-1] = a[1] - a[0], a[-1] - a[-2]
        g[..., comp] = np.moveaxis(out, 0, axis)
    return g


TRAVERSALS = [("dda", 4), ("macrocell", 2), ("macrocell", 4), ("macrocell", 8),
              ("macrocell", 16)]


# ------------------------------------------------------------------ Creation ------------

def test01_create_load_dict(mods):
    mi, dr, shape = mods
    data = np.arange(60, dtype=np.float32).reshape(5, 4, 3)       # nz=5, ny=4, nx=3
    to_world = mi.ScalarTransform4f().translate([1, 2, 3]).scale([2, 3, 4])
    s = mi.load_dict({"type": "isosurface", "data": mi.TensorXf(data),
                      "spacing": [0.5, 1.0, 2.0], "to_world": to_world})
    assert isinstance(s, shape.IsoSurfaceStandIn)
    iso = s.isosurface
    assert isinstance(iso, shape.IsoSurface)
    # Defaults: middle of the range, marmitt, exact normals, macrocell with 2^3 bricks
    assert iso.iso == pytest.approx(29.5)
    assert (iso.method, iso.normals, iso.traversal, iso.brick) == \
        ("marmitt", "exact", "macrocell", 2)
    assert iso.volume.shape_xyz == (3, 4, 5)
    # Object extent (2*0.5, 3*1, 4*2) = (1, 3, 8); scaled (2, 9, 32); shifted by (1, 2, 3)
    for bb in (iso.bbox(), s.bbox()):
        assert np.allclose(np.array(bb.min), [1, 2, 3], atol=1e-5)
        assert np.allclose(np.array(bb.max), [3, 11, 35], atol=1e-5)
    assert iso.primitive_count() == 1
    # No <bsdf>: the documented default, a diffuse BSDF
    assert "Diffuse" in str(s.bsdf())
    # A nested BSDF in the dict
    s2 = mi.load_dict({"type": "isosurface", "data": mi.TensorXf(data),
                       "surface": {"type": "roughconductor", "alpha": 0.2}})
    assert "RoughConductor" in str(s2.bsdf())
    assert s2.isosurface.iso == pytest.approx(29.5)


def test02_create_xml_nested_bsdf(mods, tmp_path):
    mi, dr, shape = mods
    data = np.arange(60, dtype=np.float32).reshape(5, 4, 3)
    path = tmp_path / "ramp.npy"
    np.save(path, data)
    scene = mi.load_string(f"""
        <scene version="3.0.0">
            <shape type="isosurface" id="head">
                <string name="filename" value="{path}"/>
                <float name="iso" value="30"/>
                <vector name="spacing" x="0.5" y="1" z="2"/>
                <string name="normals" value="grid"/>
                <string name="traversal" value="macrocell"/>
                <integer name="brick" value="8"/>
                <transform name="to_world">
                    <scale x="2" y="3" z="4"/>
                    <translate x="1" y="2" z="3"/>
                </transform>
                <bsdf type="diffuse">
                    <rgb name="reflectance" value="0.2, 0.4, 0.6"/>
                </bsdf>
            </shape>
        </scene>""")
    s = scene.shapes()[0]
    iso = s.isosurface
    assert (iso.iso, iso.normals, iso.brick) == (30.0, "grid", 8)
    assert iso.volume.spacing == (0.5, 1.0, 2.0)
    bb = s.bbox()
    assert np.allclose(np.array(bb.min), [1, 2, 3], atol=1e-5)
    assert np.allclose(np.array(bb.max), [3, 11, 35], atol=1e-5)
    # The nested BSDF is the stand-in's BSDF
    bsdf = s.bsdf()
    assert "Diffuse" in type(bsdf).__name__ or "Diffuse" in str(bsdf)
    refl = np.array(mi.traverse(bsdf)["reflectance.value"]).ravel()
    assert np.allclose(refl, [0.2, 0.4, 0.6], atol=1e-6)


def test03_stand_in_keeps_scene_id(mods):
    """The stand-in keeps the shape's id ("head"), so ``mi.traverse(scene)`` names the
    iso-surface's parameters "head.bsdf..." like a native shape's (it once named them
    after a pointer, "object_94...bsdf.reflectance.value")."""
    mi, dr, shape = mods
    data = np.arange(8, dtype=np.float32).reshape(2, 2, 2)
    scene = mi.load_dict({"type": "scene",
                          "head": {"type": "isosurface", "data": mi.TensorXf(data)},
                          "ball": {"type": "sphere"}})
    ids = sorted(s.id() for s in scene.shapes())
    assert ids == ["ball", "head"]
    assert "head.bsdf.reflectance.value" in mi.traverse(scene).keys()


# ------------------------------------------------------------------ Analytic fields -----

# A plane field with dyadic coefficients: every node value is exact in float32, so the
# trilinear interpolant *is* the plane and only float32 arithmetic remains.
PLANE_N = np.array([0.375, 0.5, -0.25])
PLANE_C = 1.0


@pytest.mark.parametrize("normals", ["exact", "grid"])
@pytest.mark.parametrize("traversal,brick", TRAVERSALS)
def test04_plane_field(mods, normals, traversal, brick):
    mi, dr, shape = mods
    n = 16
    f = sample(lambda x, y, z: PLANE_N[0] * x + PLANE_N[1] * y + PLANE_N[2] * z + PLANE_C,
               n, n, n)
    iso_value = PLANE_C + PLANE_N @ np.full(3, 7.3)          # through the box's middle
    iso = shape.IsoSurface({"data": f, "iso": iso_value, "normals": normals,
                            "traversal": traversal, "brick": brick})
    rng = np.random.default_rng(4)
    o, d = rays_at_box(rng, 4000, np.full(3, n - 1.0), radius=40.0)

    # ---- Analytic plane intersection, and whether it lies inside the grid box
    t_exp = (iso_value - PLANE_C - o @ PLANE_N) / (d @ PLANE_N)
    p_exp = o + t_exp[:, None] * d
    margin = np.min(np.minimum(p_exp, (n - 1) - p_exp), axis=1)   # < 0: outside the box
    inside = (margin >= 0) & (t_exp >= 0)
    clear = np.abs(margin) > 1e-3                  # away from the box edges: unambiguous

    t, nrm, p, _ = trace(mi, iso, o, d)
    hit = np.isfinite(t)
    assert np.array_equal(hit[clear], inside[clear])
    assert hit.sum() > 1000

    # Tolerance: |dt| <= 2.4e-7 * t, two float32 ulps of t (measured max 6e-8, half an
    # ulp: t ~ 40 cells, so ~1e-5 cells)
    both = hit & inside
    rel = np.abs(t[both] - t_exp[both]) / t_exp[both]
    expected = -PLANE_N / np.linalg.norm(PLANE_N)
    ang = angle_deg(nrm[both], np.broadcast_to(expected, nrm[both].shape))
    print(f"plane {normals} {traversal} {brick}: |dt|/t max {rel.max():.3g}, "
          f"normals max {ang.max():.3g} deg")
    assert rel.max() < 2.4e-7, f"relative hit error {rel.max():.3g}"
    # Normal = -n/|n| (lower-value side), component-wise within 1e-5 (measured 7e-7 deg
    # for exact normals, 7e-6 deg for grid normals: ~1.2e-7 per component)
    assert np.abs(nrm[both] - expected).max() < 1e-5
    assert np.allclose(np.linalg.norm(nrm[both], axis=1), 1, atol=1e-6)


def test05_plane_field_world_transform(mods):
    """Anisotropic spacing, a rotating/scaling to_world and non-unit world directions:
    t is the world ray parameter and the normal transforms as a covector."""
    mi, dr, shape = mods
    n = 12
    f = sample(lambda x, y, z: PLANE_N[0] * x + PLANE_N[1] * y + PLANE_N[2] * z + PLANE_C,
               n, n, n)
    spacing = np.array([0.5, 2.0, 1.25])
    to_world = (mi.ScalarTransform4f().translate([3, -1, 2])
                @ mi.ScalarTransform4f().rotate([1, 2, 3], 37.0)
                @ mi.ScalarTransform4f().scale([1.5, 0.75, 1.0]))
    iso_value = PLANE_C + PLANE_N @ np.full(3, 5.6)
    iso = shape.IsoSurface({"data": f, "iso": iso_value, "spacing": spacing.tolist(),
                            "to_world": to_world, "traversal": "macrocell", "brick": 2})

    # ---- World <-> grid, in float64: x_world = A g + b
    m = np.array(to_world.matrix, dtype=np.float64) @ np.diag(list(spacing) + [1.0])
    a_mat, b_vec = m[:3, :3], m[:3, 3]
    corners = np.array([[i, j, k] for i in (0, n - 1) for j in (0, n - 1)
                        for k in (0, n - 1)], dtype=np.float64) @ a_mat.T + b_vec
    rng = np.random.default_rng(5)
    g_target = rng.uniform(0, n - 1, (3000, 3))
    w_target = g_target @ a_mat.T + b_vec
    u = rng.normal(size=(3000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = f32(w_target - 60 * u)
    d = f32(u * rng.uniform(0.2, 5.0, (3000, 1)))                 # non-unit directions

    # ---- Analytic hit: the plane n . g = iso - c, in world parameters
    a_inv = np.linalg.inv(a_mat)
    og, dg = (o - b_vec) @ a_inv.T, d @ a_inv.T
    t_exp = (iso_value - PLANE_C - og @ PLANE_N) / (dg @ PLANE_N)
    pg = og + t_exp[:, None] * dg
    margin = np.min(np.minimum(pg, (n - 1) - pg), axis=1)
    inside = (margin >= 0) & (t_exp >= 0)
    clear = np.abs(margin) > 1e-3

    t, nrm, p, _ = trace(mi, iso, o, d)
    hit = np.isfinite(t)
    assert np.array_equal(hit[clear], inside[clear])
    both = hit & inside
    assert both.sum() > 500
    rel = np.abs(t[both] - t_exp[both]) / t_exp[both]
    print(f"plane, world transform: |dt|/t max {rel.max():.3g}")
    assert rel.max() < 2.4e-7, f"relative hit error {rel.max():.3g}"
    # World hit point on the plane
    assert np.abs(p[both] - (o[both] + t_exp[both, None] * d[both])).max() < 1e-3
    # World normal: -A^{-T} n, normalised
    nw = -(a_inv.T @ PLANE_N)
    nw /= np.linalg.norm(nw)
    assert np.abs(nrm[both] - nw).max() < 1e-4
    # The world bbox is that of the transformed grid corners
    bb = iso.bbox()
    assert np.allclose(np.array(bb.min), corners.min(axis=0), atol=1e-4)
    assert np.allclose(np.array(bb.max), corners.max(axis=0), atol=1e-4)


SPHERE_NODES = 64
SPHERE_C = np.full(3, 31.5)
SPHERE_R = 20.0
# r is convex, so the trilinear interpolant of r - R is >= r - R (Jensen): the surface
# lies *inside* the true sphere. The interpolation error is at most
# sum_i h^2/8 |d_ii r| with d_ii r = (1 - x_i^2/r^2)/r, summing to 2/r; over the cells
# around the surface r >= R - sqrt(3): the surface lies in [R - DELTA, R].
SPHERE_DELTA = 1.0 / (4.0 * (SPHERE_R - np.sqrt(3.0)))           # 0.0137 cells
F32_EPS = 1e-4                                                   # float32 slack, cells


@pytest.fixture(scope="module")
def sphere_field():
    return sample(lambda x, y, z: np.sqrt((x - SPHERE_C[0]) ** 2 + (y - SPHERE_C[1]) ** 2
                                          + (z - SPHERE_C[2]) ** 2) - SPHERE_R,
                  SPHERE_NODES, SPHERE_NODES, SPHERE_NODES)


def sphere_rays(rng, n):
    """Rays from radius 60 around the centre with impact parameters uniform in [0, 1.3 R]."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = SPHERE_C + 60 * u
    w = rng.normal(size=(n, 3))
    w -= np.sum(w * u, axis=1, keepdims=True) * u
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    target = SPHERE_C + rng.uniform(0, 1.3 * SPHERE_R, (n, 1)) * w
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return f32(o), f32(d)


@pytest.mark.parametrize("normals,max_angle", [("exact", 2.75), ("grid", 0.1)])
@pytest.mark.parametrize("traversal,brick", TRAVERSALS)
def test06_sphere_field(mods, sphere_field, normals, max_angle, traversal, brick):
    mi, dr, shape = mods
    iso = shape.IsoSurface({"data": sphere_field, "iso": 0.0, "normals": normals,
                            "traversal": traversal, "brick": brick})
    o, d = sphere_rays(np.random.default_rng(6), 4000)
    t, nrm, p, _ = trace(mi, iso, o, d)
    hit = np.isfinite(t)

    # ---- Hits and misses: impact parameter b > R misses, b < R - DELTA hits
    oc = o - SPHERE_C
    b = np.sqrt(np.maximum(np.sum(oc * oc, axis=1) - np.sum(oc * d, axis=1) ** 2, 0))
    assert not hit[b > SPHERE_R + F32_EPS].any()
    assert hit[b < SPHERE_R - SPHERE_DELTA - F32_EPS].all()

    # ---- Hit points between the spheres of radius R - DELTA and R (one-sided)
    radial = np.linalg.norm(p[hit] - SPHERE_C, axis=1) - SPHERE_R
    assert radial.max() <= F32_EPS, f"outside the true sphere by {radial.max():.3g}"
    assert radial.min() >= -SPHERE_DELTA - F32_EPS, f"radial error {radial.min():.4g}"

    # ---- Hit distance within [t(R), t(R - DELTA)] (inf where the inner sphere is missed)
    t_outer = sphere_t(o, d, SPHERE_C, SPHERE_R)
    t_inner = sphere_t(o, d, SPHERE_C, SPHERE_R - SPHERE_DELTA)
    assert np.all(t[hit] >= t_outer[hit] - F32_EPS)
    assert np.all(t[hit] <= t_inner[hit] + F32_EPS)

    # ---- Normals face the lower values, i.e. inwards, within a few degrees.
    # exact: the gradient of a trilinear cell is a forward difference located up to half
    # a cell off, per component <= 0.5 / r; three components: sqrt(3)/(2(R - sqrt 3))
    # rad = 2.7 deg (measured 1.92). grid: central differences are O(h^2) (0.032 deg).
    ang = angle_deg(nrm[hit], SPHERE_C - p[hit])
    print(f"sphere {normals} {traversal} {brick}: radial error in [{radial.min():.4g}, "
          f"{radial.max():.3g}] cells, normals max {ang.max():.3g} deg")
    assert ang.max() < max_angle, f"normal error {ang.max():.3g} deg"


def test07_traversal_does_not_change_the_hit(mods, sphere_field, brain):
    """dda and macrocell with bricks 2, 4, 8: the same first hit (bit-identical measured;
    asserted within 1e-6 cells), on the sphere and on BrainSmall (83 cells along z: the
    last brick is partial for every brick size)."""
    mi, dr, shape = mods
    rng = np.random.default_rng(7)
    cases = [(sphere_field, 0.0, *sphere_rays(rng, 3000))]
    for level in (35.0, 65.0):
        cases.append((brain, level, *rays_at_box(rng, 3000, np.array([127.0, 127, 83]), 100)))
    for data, level, o, d in cases:
        base = trace(mi, shape.IsoSurface({"data": data, "iso": level, "traversal": "dda"}),
                     o, d)[0]
        assert np.isfinite(base).sum() > 500
        for brick in (2, 4, 8, 16, 32):
            t = trace(mi, shape.IsoSurface({"data": data, "iso": level,
                                            "traversal": "macrocell", "brick": brick}),
                      o, d)[0]
            assert np.array_equal(np.isfinite(t), np.isfinite(base)), (level, brick)
            fin = np.isfinite(t)
            assert np.abs(t[fin] - base[fin]).max() <= 1e-6, (level, brick)


def test08_macrocell_ray_in_upper_boundary_plane(mods):
    """A ray lying in the grid's upper boundary plane z = nz-1, where the cell count
    along z (7) is not a multiple of the brick (4), must survive skipping an empty
    brick: the non-exit axes are clamped to the brick and to the cells [0, 6] (it once
    clamped to the brick [4, 7] only, so the index became 7 = n_cells and the loop
    stopped). 'dda' and reference.first_hit find the hit at t = 7."""
    mi, dr, shape = mods
    data = sample(lambda x, y, z: x, 9, 9, 8)          # f = x on 9 x 9 x 8 nodes
    from isomitsuba.reference import first_hit
    o, d = np.array([[-1.0, 4.5, 7.0]]), np.array([[1.0, 0.0, 0.0]])
    assert first_hit(data, 6.0, o, d)[0] == pytest.approx(7.0)
    for traversal in ("dda", "macrocell"):
        iso = shape.IsoSurface({"data": data, "iso": 6.0, "traversal": traversal, "brick": 4})
        t = trace(mi, iso, o, d)[0][0]
        assert t == pytest.approx(7.0, abs=1e-5), f"{traversal}: t = {t}"


@pytest.mark.parametrize("traversal", ["dda", "macrocell"])
def test09_surface_on_a_node_layer_is_watertight(mods, traversal):
    """Where the iso-value equals the samples of a whole layer of nodes (f = y, iso = 4:
    the surface is the cell face y = 4), no ray may pass through. Each cell evaluates
    its own cubic at the shared face, with its own float32 rounding, so the value there
    can come out +eps in one cell and -eps in the next; the traversal carries the face
    value from one cell to the next, so the sign sequence along the ray is consistent.
    (Integer data with an integer iso-value hits this; before the fix ~0.5 % of these
    rays passed through, e.g. o = (7.890177249908447, 23.38235855102539,
    8.177638053894043), d = (-0.18808142840862274, -0.9691179394721985,
    -0.15948599576950073): reference t = 20.0, renderer inf.)

    Accuracy is asserted along the surface normal, |dt * d_y| < 1e-5 cells: for rays
    almost parallel to the plane (d_y ~ 2e-5) a float32 position error of 1e-7 cells
    is a depth error of ~5e-3 cells."""
    mi, dr, shape = mods
    from isomitsuba.reference import first_hit
    data = sample(lambda x, y, z: y, 9, 9, 9)
    rng = np.random.default_rng(1)
    target = rng.uniform(0, 8, (4000, 3))
    target[:, 1] = 4.0
    u = rng.normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o, d = f32(target - 20 * u), f32(u)
    t_ref = first_hit(data, 4.0, o, d)
    assert np.isfinite(t_ref).all()
    iso = shape.IsoSurface({"data": data, "iso": 4.0, "traversal": traversal})
    t = trace(mi, iso, o, d)[0]
    lost = np.nonzero(~np.isfinite(t))[0]
    # The same rays aimed at the plane y = 4.25, between node layers: no holes
    off = shape.IsoSurface({"data": data, "iso": 4.25, "traversal": traversal})
    assert np.isfinite(trace(mi, off, o + [0.0, 0.25, 0.0], d)[0]).all()
    assert len(lost) == 0, (f"{len(lost)} of 4000 rays pass through the plane y = 4, "
                            f"e.g. o = {o[lost[0]].tolist()}, d = {d[lost[0]].tolist()}")
    assert np.abs((t - t_ref) * d[:, 1]).max() < 1e-5


# Rays (grid space = world: BrainSmall, spacing 1) whose refined hit is off by far more
# than float32 round-off; found among 40000 random rays. iso, origin, direction, maxt.
UNCONVERGED = [
    (65.0, [89.32804870605469, -19.96941566467285, -7.139164447784424],
     [-0.2774232029914856, 0.8592718243598938, 0.42975378036499023], np.inf),
    (35.0, [92.44026947021484, -28.4139404296875, 68.22618103027344],
     [-0.41452756524086, 0.9057160019874573, 0.08857426792383194], np.inf),
    (65.0, [61.9182014465332, 69.64783477783203, 68.55870056152344],
     [-0.4009108245372772, -0.21239754557609558, -0.4246806800365448], 22.723575592041016),
]


@pytest.mark.parametrize("level,o,d,maxt", UNCONVERGED)
def test10_refine_converges(mods, brain, level, o, d, maxt):
    """Regression test: marmitt.refine used to stop after 6 safeguarded Newton steps
    that never converged when the root sits near one end of a long monotone bracket of
    a convex piece (every Newton step from the inside overshoots, so each step fell back
    to bisection, leaving ~bracket/64). These head-on rays (|cos| 0.95, 0.75, 0.98 to
    the gradient, not grazing) were off by 8.9e-3, 1.4e-4 and 1.4e-4 cells, while the
    float32 round-off of t is ~4e-6 here; fixed by the secant fallback in 1e509b6.
    (The 3rd ray's cubic, k = (0.43395, 0.47106, 3.22017, -9.21908) on [0, 1.72945]:
    the root is 1.72902; the old refine gave 1.72924.)"""
    mi, dr, shape = mods
    from isomitsuba.reference import first_hit, trilinear
    o, d = np.array([o]), np.array([d])
    t_ref = first_hit(brain.astype(np.float64), level, o, d, tmax=maxt)[0]
    assert np.isfinite(t_ref)
    for traversal in ("dda", "macrocell"):
        iso = shape.IsoSurface({"data": brain, "iso": level, "traversal": traversal})
        t = trace(mi, iso, o, d, maxt=None if np.isinf(maxt) else [maxt])[0][0]
        residual = trilinear(brain.astype(np.float64), o + t * d)[0] - level
        assert abs(t - t_ref) < 1e-5, \
            f"{traversal}: t = {t!r}, reference {t_ref!r}, f - iso = {residual:.3g}"


# ------------------------------------------------------------------ BrainSmall ----------

def grazing_cosine(values, o, d, t):
    """|d . grad f| / (|d| |grad f|) at o + t d (grid space): small = a grazing hit."""
    from isomitsuba.reference import gradient
    g = gradient(values, o + t[:, None] * d)
    return np.abs(np.sum(g * d, axis=1)) / (np.linalg.norm(g, axis=1)
                                            * np.linalg.norm(d, axis=1) + 1e-300)


@pytest.mark.parametrize("level", [35.0, 65.0])
def test11_brainsmall_vs_reference(mods, brain, level):
    mi, dr, shape = mods
    from isomitsuba.reference import first_hit
    values = brain.astype(np.float64)
    iso = shape.IsoSurface({"data": brain, "iso": level})
    o, d = rays_at_box(np.random.default_rng(int(level)), 4000,
                       np.array([127.0, 127, 83]), radius=100.0)
    t, _, _, _ = trace(mi, iso, o, d)
    t_ref = first_hit(values, level, o, d)

    # ---- Hit/miss agreement; a disagreement is allowed only where the hit that exists
    # grazes the surface (|cos| < 1e-3 between ray and gradient), at most 0.1 % of rays
    hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
    differ = np.nonzero(hit != hit_ref)[0]
    if len(differ):
        t_any = np.where(hit_ref, t_ref, t)[differ]
        cos = grazing_cosine(values, o[differ], d[differ], t_any)
        print("hit/miss disagreements:", list(zip(differ, t[differ], t_ref[differ], cos)))
        assert np.all(cos < 1e-3)
        assert len(differ) <= 4
    assert hit_ref.sum() > 1500

    # ---- Hit distance, cells (unit rays, spacing 1). Measured (4000 rays): iso 35
    # median 1.9e-6, p99 3.8e-6, max 7.5e-6; iso 65 median 2.0e-6, p99 3.9e-6, max 6e-5
    both = hit & hit_ref
    err = np.abs(t[both] - t_ref[both])
    print(f"iso {level}: {both.sum()} hits, |dt| median {np.median(err):.3g}, "
          f"p99 {np.percentile(err, 99):.3g}, max {err.max():.3g} cells")
    # (40000 rays: max 1.1e-5; before the refine fix 1e509b6, 9e-3)
    assert np.median(err) < 5e-6
    assert np.percentile(err, 99) < 1e-5
    assert err.max() < 1e-4


@pytest.mark.parametrize("level", [35.0, 65.0])
def test12_brainsmall_exact_normals(mods, brain, level):
    """'exact' normals vs -reference.gradient (evaluated in the hit's own cell): measured
    max 7.7e-6 deg; asserted < 1e-3 deg (the brief's 0.1 deg, with room to spare)."""
    mi, dr, shape = mods
    from isomitsuba.reference import gradient
    iso = shape.IsoSurface({"data": brain, "iso": level, "normals": "exact"})
    o, d = rays_at_box(np.random.default_rng(10), 3000, np.array([127.0, 127, 83]), 100.0)
    t, nrm, p, cell = trace(mi, iso, o, d)
    hit = np.isfinite(t)
    # The gradient jumps across cell faces: evaluate inside the cell the renderer used
    q = cell[hit] + np.clip(p[hit] - cell[hit], 0.0, 1.0 - 1e-9)
    g = gradient(brain.astype(np.float64), q)
    assert np.linalg.norm(g, axis=1).min() > 0.1
    ang = angle_deg(nrm[hit], -g)
    print(f"iso {level}: exact normals max {ang.max():.3g} deg, p99 "
          f"{np.percentile(ang, 99):.3g} deg")
    assert ang.max() < 1e-3


@pytest.mark.parametrize("level", [35.0, 65.0])
def test13_brainsmall_grid_normals(mods, brain, level):
    """'grid' normals vs a numpy implementation: central-difference vertex gradients
    (one-sided at the border), trilinearly interpolated at the hit. Measured max 1.0e-5
    deg; asserted < 1e-3 deg."""
    mi, dr, shape = mods
    values = brain.astype(np.float64)
    grad = central_differences(values)
    iso = shape.IsoSurface({"data": brain, "iso": level, "normals": "grid"})
    o, d = rays_at_box(np.random.default_rng(11), 3000, np.array([127.0, 127, 83]), 100.0)
    t, nrm, p, cell = trace(mi, iso, o, d)
    hit = np.isfinite(t)
    cell, u = cell[hit], np.clip(p[hit] - cell[hit], 0.0, 1.0)
    g = np.zeros((len(u), 3))
    for ci in (0, 1):
        for cj in (0, 1):
            for ck in (0, 1):
                w = (np.where(ci, u[:, 0], 1 - u[:, 0]) * np.where(cj, u[:, 1], 1 - u[:, 1])
                     * np.where(ck, u[:, 2], 1 - u[:, 2]))
                g += w[:, None] * grad[cell[:, 2] + ck, cell[:, 1] + cj, cell[:, 0] + ci]
    ang = angle_deg(nrm[hit], -g)
    print(f"iso {level}: grid normals max {ang.max():.3g} deg")
    assert ang.max() < 1e-3


def test14_rays_from_inside_with_maxt(mods, brain):
    """Origins inside the grid, non-unit directions and a finite ray.maxt, against
    reference.first_hit(tmax=maxt); both traversals."""
    mi, dr, shape = mods
    from isomitsuba.reference import first_hit
    # Before 1e509b6 two of these rays were off by 8e-5 and 1.4e-4 cells (test10)
    rng = np.random.default_rng(12)
    hi = np.array([127.0, 127, 83])
    o = f32(rng.uniform(0, 1, (3000, 3)) * hi)
    d = f32(rng.normal(size=(3000, 3)) * rng.uniform(0.1, 10, (3000, 1)))
    maxt = f32(rng.uniform(0, 30, 3000) / np.linalg.norm(d, axis=1))
    t_ref = first_hit(brain.astype(np.float64), 65.0, o, d, tmax=maxt)
    for traversal in ("dda", "macrocell"):
        iso = shape.IsoSurface({"data": brain, "iso": 65.0, "traversal": traversal})
        t = trace(mi, iso, o, d, maxt=maxt)[0]
        assert np.array_equal(np.isfinite(t), np.isfinite(t_ref)), traversal
        both = np.isfinite(t)
        assert both.sum() > 200
        assert np.all(t[both] <= maxt[both])
        err = np.abs(t[both] - t_ref[both]) * np.linalg.norm(d[both], axis=1)   # cells
        print(f"inside {traversal}: |dt| p99 {np.percentile(err, 99):.3g}, "
              f"max {err.max():.3g} cells")
        # measured p99 7.3e-7, max 9.6e-7 cells; bounds about 3x and 4x that
        assert np.percentile(err, 99) < 2e-6
        assert err.max() < 4e-6, f"{traversal}: {err.max():.3g} cells"


def test15_axis_aligned_rays(mods, brain):
    """Rays along the axes on node lines and half-way lines (direction components exactly
    0, origins on cell faces/edges), against the reference. Rays lying in the upper
    boundary planes are left to test08 (the macrocell bug)."""
    mi, dr, shape = mods
    from isomitsuba.reference import first_hit
    rng = np.random.default_rng(13)
    hi = np.array([127.0, 127, 83])
    n = 3000
    axis, sign = rng.integers(0, 3, n), rng.choice([-1.0, 1.0], n)
    o = np.minimum(rng.integers(0, 128, (n, 3)) + np.where(rng.random((n, 3)) < 0.5, 0.5, 0),
                   hi).astype(np.float64)
    d = np.zeros((n, 3))
    d[np.arange(n), axis] = sign
    o[np.arange(n), axis] = np.where(sign > 0, -5.0, hi[axis] + 5.0)
    on_upper_face = np.any((o == hi) & (d == 0), axis=1)
    o, d = o[~on_upper_face], d[~on_upper_face]
    t_ref = first_hit(brain.astype(np.float64), 65.0, o, d)
    for traversal in ("dda", "macrocell"):
        iso = shape.IsoSurface({"data": brain, "iso": 65.0, "traversal": traversal})
        t = trace(mi, iso, o, d)[0]
        assert np.array_equal(np.isfinite(t), np.isfinite(t_ref)), traversal
        both = np.isfinite(t)
        # t is in cells here (unit directions): measured max 3.7e-6; bound 4x that
        assert np.abs(t[both] - t_ref[both]).max() < 1.5e-5


# ------------------------------------------------------------------ Kernel reuse --------

def jit_kernels(dr):
    """(hash, cache_hit, operation_count) of the LLVM JIT kernels launched since the
    last call (the history also lists memsets, reductions, ...: skipped)."""
    return [(k["hash"], bool(k["cache_hit"]), k["operation_count"])
            for k in dr.kernel_history()
            if k["backend"] == dr.JitBackend.LLVM and k["type"] == dr.KernelType.JIT]


def test16_kernel_reuse_across_iso_and_camera(mods):
    """set_iso and a camera move must reuse the compiled render kernel.

    Mitsuba's perspective camera keeps the transform it was loaded with as a literal
    until its first parameter update (the first update after loading recompiles even
    with Mitsuba's own 'direct' integrator), so the camera is "moved" to its own place
    once before the first, reference, render. A kernel found in Dr.Jit's on-disk cache
    also reports cache_hit, so the hashes are compared too."""
    mi, dr, shape = mods
    n = 32
    c = (n - 1) / 2
    f = sample(lambda x, y, z: np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2), n, n, n)
    look = mi.ScalarTransform4f().look_at
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "isodirect"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": look([0, 0, 4], [0, 0, 0], [0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 64, "height": 64,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "iso": {"type": "isosurface", "data": mi.TensorXf(f.astype(np.float32)),
                "iso": 10.0, "to_world": mi.ScalarTransform4f().translate([-1, -1, -1])
                .scale(2 / (n - 1))},
        "light": {"type": "point", "position": [2, 2, 4],
                  "intensity": {"type": "rgb", "value": 20}}})
    params = mi.traverse(scene)
    iso = [s for s in scene.shapes() if hasattr(s, "isosurface")][0].isosurface

    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()                                    # clear
        params["sensor.to_world"] = look([0, 0, 4], [0, 0, 0], [0, 1, 0])   # see above
        params.update()
        iso.set_iso(10.0)          # the same iso-value: its own kernels (cell bits) known
        img0 = np.array(mi.render(scene, spp=1, seed=0))
        first = jit_kernels(dr)

        iso.set_iso(13.0)
        img1 = np.array(mi.render(scene, spp=1, seed=0))
        after_iso = jit_kernels(dr)

        params["sensor.to_world"] = look([0.6, 0.3, 4], [0, 0, 0], [0, 1, 0])
        params.update()
        img2 = np.array(mi.render(scene, spp=1, seed=0))
        after_camera = jit_kernels(dr)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)

    # The render kernel is the largest one; the camera update adds two small kernels
    # (its transforms), which the first update above launched already, and set_iso the
    # macrocell's cell bits, which the first set_iso above launched
    assert first, "no JIT kernel recorded for the first render"
    render_kernel = max(first, key=lambda k: k[2])[0]
    known = {h for h, _, _ in first}
    for label, kernels in (("set_iso", after_iso), ("camera move", after_camera)):
        hashes = {h for h, _, _ in kernels}
        assert render_kernel in hashes, f"{label}: the render kernel changed"
        assert hashes <= known, f"{label} compiled a new kernel: {hashes - known}"
        assert all(hit for _, hit, _ in kernels), f"{label}: kernel cache miss"
    # ... and the images did change (larger sphere; other viewpoint)
    assert np.abs(img1 - img0).max() > 0.1
    assert np.abs(img2 - img1).max() > 0.1
    assert (img1.max(axis=-1) > 0).sum() > (img0.max(axis=-1) > 0).sum()


# ------------------------------------------------------------------ Validation ----------

def tiny(mi):
    data = np.random.default_rng(0).uniform(0, 1, (4, 4, 4)).astype(np.float32)
    return data, mi.TensorXf(data)


def load(mi, **kw):
    return mi.load_dict({"type": "isosurface", **kw})


def test17_unknown_parameter(mods):
    mi, dr, shape = mods
    data, tensor = tiny(mi)
    # Through the plugin system (Mitsuba wraps it in a RuntimeError) and directly
    with pytest.raises(RuntimeError, match=r'unknown parameter "isovalue".*valid parameters: '
                       r'filename, data, iso, spacing, method, normals, traversal, brick, '
                       r'levels, coarse, depth, factors, step, to_world, inside, eps, '
                       r'iterations, dims, dtype, byteorder, channel, origin, nan, cap and a '
                       r'nested <bsdf>'):
        load(mi, data=tensor, isovalue=0.5)
    from isomitsuba.errors import ParameterError
    with pytest.raises(ParameterError, match=r'unknown parameter "isovalue".*valid '
                       r'parameters: .*iso.*nested <bsdf>'):
        shape.IsoSurface({"data": data, "isovalue": 0.5})
    # A parameter renamed for one spelling across CLI, XML and Python names its new name
    with pytest.raises(RuntimeError, match=r'parameter "dimensions" is now called "dims"'):
        load(mi, data=tensor, dimensions="2,2,2")


@pytest.mark.parametrize("name,value,valid", [
    ("method", "newton", r"marmitt, midpoint, linear, neubauer, schwarze"),
    ("normals", "central", r"exact, grid, smooth"),
    ("traversal", "kdtree", r"macrocell, dda, octree, nested, march"),
])
def test18_unknown_choice(mods, name, value, valid):
    mi, dr, shape = mods
    data, tensor = tiny(mi)
    pattern = rf'Invalid {name} "{value}", must be one of: {valid}'
    with pytest.raises(RuntimeError, match=pattern):
        load(mi, data=tensor, **{name: value})
    from isomitsuba.errors import ParameterError
    with pytest.raises(ParameterError, match=pattern):
        shape.IsoSurface({"data": data, name: value})


@pytest.mark.parametrize("level", [2.0, -1.0, 1.0, 0.0, float("nan")])
def test19_iso_outside_data_range(mods, level):
    mi, dr, shape = mods
    data = np.linspace(0, 1, 64, dtype=np.float32).reshape(4, 4, 4)  # range exactly [0, 1]
    with pytest.raises(RuntimeError, match=r"iso-value .* must lie strictly within the "
                       r"volume's data range \(0\.0, 1\.0\)"):
        load(mi, data=mi.TensorXf(data), iso=level)
    # set_iso refuses it too and keeps the old value
    iso = shape.IsoSurface({"data": data, "iso": 0.25})
    from isomitsuba.errors import ParameterError
    with pytest.raises(ParameterError, match=r"strictly within"):
        iso.set_iso(level)
    assert iso.iso == 0.25


@pytest.mark.parametrize("brick", [3, 6, 0, 1, -4, "4,8", "8x", "", 2.5])
def test20_brick_not_a_power_of_two(mods, brick):
    mi, dr, shape = mods
    data, tensor = tiny(mi)
    pattern = rf'brick must be a power of two >= 2, got "{brick}"' 
    with pytest.raises(RuntimeError, match=pattern):
        load(mi, data=tensor, brick=brick)
    from isomitsuba.errors import ParameterError
    with pytest.raises(ParameterError, match=pattern):
        shape.IsoSurface({"data": data, "brick": brick})


def test21_brick_accepted(mods):
    mi, dr, shape = mods
    data, tensor = tiny(mi)
    assert load(mi, data=tensor, brick=8).isosurface.brick == 8
    assert load(mi, data=tensor, brick="16").isosurface.brick == 16
    # 'dda' walks every cell: no bricks whatever 'brick' says
    assert load(mi, data=tensor, traversal="dda", brick=8).isosurface.brick == 0


def test22_filename_and_data(mods, tmp_path):
    mi, dr, shape = mods
    data, tensor = tiny(mi)
    path = tmp_path / "v.npy"
    np.save(path, data)
    for kw in ({"data": tensor, "filename": str(path)}, {}):
        with pytest.raises(RuntimeError, match=r'give exactly one of "filename" and "data"'):
            load(mi, **kw)


def test23_missing_file(mods, tmp_path):
    mi, dr, shape = mods
    missing = tmp_path / "nowhere.npy"
    with pytest.raises(RuntimeError, match=r"not found.*nowhere\.npy"):
        load(mi, filename=str(missing))
    with pytest.raises(FileNotFoundError, match=r"nothere\.den.*not found; looked in"):
        shape.IsoSurface({"filename": "nothere.den"})


def test24_nan_data(mods):
    mi, dr, shape = mods
    data, _ = tiny(mi)
    data[1, 2, 3] = np.nan
    with pytest.raises(RuntimeError, match=r"1 NaN/inf samples \(first at x=3, y=2, z=1"):
        load(mi, data=mi.TensorXf(data))
    from isomitsuba.errors import VolumeDataError
    data[1, 2, 3] = np.inf
    with pytest.raises(VolumeDataError, match=r"NaN/inf"):
        shape.IsoSurface({"data": data})
