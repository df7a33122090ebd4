"""Rendering-level tests: iso-surfaces together with native Mitsuba shapes, through the
3.9.1 bridge (isomitsuba/integrators/bridge.py) and the ``isodirect`` integrator.

Expected values are analytic: ray/sphere and ray/plane distances, the shadow disk of a
sphere under a point light. The iso-surfaces are sphere fields ``R - |x|`` sampled on
a node grid (higher inside, so that the normals, which face the lower values, point
outwards, as the one-sided BSDFs need); the trilinear interpolant of a concave function
lies below it, so the iso-surface lies inside the true sphere, at most
DELTA = h / (4 (R/h - sqrt 3)) below it (h: cell size; derivation in
tests/test_shape.py, sphere field test). Images are small (at most
64 x 64) and rays few, to keep the file at a few seconds.

Measured on the dev machine (64^3 sphere, R = 0.5, h = 0.0254, DELTA = 3.5e-4, 64 x 64
pixels): iso-surface depth minus native-sphere depth in [2.8e-5, 7.3e-3], the maximum at
grazing pixels and within each pixel's bound t(R - DELTA) - t(R); no pixel is hit by one
sphere and not by the other.

Not covered: a BSDF-shaded surface seen from its higher-value side is black (normals
face the lower values and Mitsuba's BSDFs are one-sided; Phong is two-sided), which is
why the sphere fields here are R - |x|.
"""

import numpy as np
import pytest


# ------------------------------------------------------------------ Fixtures ------------


pytestmark = pytest.mark.usefixtures("variant")


@pytest.fixture
def mods(variant):
    """Variant-specific modules, looked up after the variant is set."""
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.integrators import bridge
    return mi, dr, bridge


# ------------------------------------------------------------------ Geometry ------------

N_NODES = 64          # sphere fields: 64^3 nodes ...
HALF = 0.8            # ... spanning [-0.8, 0.8]^3
R = 0.5               # sphere radius (iso-surface and native)
CELL = 2 * HALF / (N_NODES - 1)
DELTA = CELL / (4 * (R / CELL - np.sqrt(3.0)))      # discretisation bound, world units
EPS = 1e-4                                          # float32 slack, world units

RED, GREEN, BLUE, GREY = [0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8], [0.5] * 3
AMBIENT = 0.1                                       # isodirect's default ambient weight


def sphere_field(centre=(0.0, 0.0, 0.0)):
    """R - |x - centre| in world units at the nodes of the N_NODES^3 grid that
    ``grid_to_world`` places on [-HALF, HALF]^3; (Z, Y, X), float32."""
    axis = -HALF + CELL * np.arange(N_NODES)
    z, y, x = np.meshgrid(axis, axis, axis, indexing="ij")
    cx, cy, cz = centre
    return (R - np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)).astype(np.float32)


def grid_to_world(mi):
    return mi.ScalarTransform4f().translate([-HALF] * 3).scale(CELL)


def iso_sphere(mi, colour, **extra):
    return {"type": "isosurface", "data": mi.TensorXf(sphere_field()), "iso": 0.0,
            "to_world": grid_to_world(mi), **extra,
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour}}}


def diffuse(colour):
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": colour}}


def make_scene(mi, shapes, origin, target, width=48, height=48, fov=30.0,
               integrator=None, emitters=None, up=(0, 1, 0)):
    scene = {"type": "scene",
             "integrator": integrator or {"type": "isodirect"},
             "sensor": {"type": "perspective", "fov": fov,
                        "to_world": mi.ScalarTransform4f().look_at(origin, target, up),
                        "film": {"type": "hdrfilm", "width": width, "height": height,
                                 "rfilter": {"type": "box"}},
                        "sampler": {"type": "independent", "sample_count": 4}}}
    scene.update(emitters or {"light": {"type": "point", "position": list(origin),
                                        "intensity": {"type": "rgb", "value": 20}}})
    scene.update(shapes)
    return mi.load_dict(scene)


def stand_in(scene):
    """The iso-surface's stand-in shape, found by its ``isosurface`` attribute (it keeps
    the scene id too, test_shape.py::test03)."""
    return [s for s in scene.shapes() if hasattr(s, "isosurface")][0]


def native(scene, name):
    return [s for s in scene.shapes() if s.id() == name][0]


def film_rays(mi, scene, corners=False):
    """Camera rays through pixel centres ((H, W) of them), or through pixel corners
    ((H+1, W+1)); returns the mi.Ray3f and numpy o, d (N, 3), row-major."""
    sensor = scene.sensors()[0]
    w, h = sensor.film().size()
    nx, ny, off = (w + 1, h + 1, 0.0) if corners else (w, h, 0.5)
    jj, ii = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    pos = mi.Point2f(((ii + off) / w).ravel().astype(np.float32),
                     ((jj + off) / h).ravel().astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    return (mi.Ray3f(ray), np.array(ray.o, dtype=np.float64).T,
            np.array(ray.d, dtype=np.float64).T, (ny, nx))


def sphere_t(o, d, centre, radius):
    """First hit t >= 0 of rays (unit d) with a sphere; inf where they miss."""
    oc = o - np.asarray(centre, dtype=np.float64)
    b = np.sum(oc * d, axis=1)
    disc = b * b - (np.sum(oc * oc, axis=1) - radius * radius)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where((disc >= 0) & (t >= 0), t, np.inf)


def impact(o, d, centre):
    """Distance of the (unit-direction) rays' lines from ``centre``."""
    oc = o - np.asarray(centre, dtype=np.float64)
    return np.sqrt(np.maximum(np.sum(oc * oc, axis=1) - np.sum(oc * d, axis=1) ** 2, 0))


def plane_t(o, d, axis, value, half_size):
    """Hit t of rays with the square {x[axis] = value, |other coordinates| <= half_size}."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (value - o[:, axis]) / d[:, axis]
    p = o + t[:, None] * d
    others = [a for a in range(3) if a != axis]
    inside = np.all(np.abs(p[:, others]) <= half_size, axis=1) & (t > 0)
    return np.where(inside, t, np.inf), p


def iso_sphere_expectation(o, d, centre=(0, 0, 0)):
    """(sure_hit, sure_miss, t_lo, t_hi) of the iso-surface sphere for unit rays."""
    b = impact(o, d, centre)
    return (b < R - DELTA - EPS, b > R + EPS, sphere_t(o, d, centre, R),
            sphere_t(o, d, centre, R - DELTA))


def pixel_classes(corner_classes):
    """Per pixel: the class its 4 corners agree on, or -1 (a pixel on an edge)."""
    c = corner_classes
    same = (c[:-1, :-1] == c[1:, :-1]) & (c[:-1, :-1] == c[:-1, 1:]) & \
        (c[:-1, :-1] == c[1:, 1:])
    return np.where(same, c[:-1, :-1], -1)


def dominant(image):
    """Per pixel: 0/1/2 = the dominant channel (R/G/B), -1 for a black pixel."""
    lit = image.max(axis=-1) > 1e-3
    return np.where(lit, np.argmax(image, axis=-1), -1)


# ------------------------------------------------------------------ Occlusion -----------

def test01_native_sphere_hides_isosurface(mods):
    """A native sphere in front of an iso-surface sphere: where both are on a ray, the
    native one is hit; elsewhere the iso-surface, at its analytic distance."""
    mi, dr, bridge = mods
    ball_c = np.array([0.25, 0.15, 1.0])
    scene = make_scene(mi, {"iso": iso_sphere(mi, GREEN),
                            "ball": {"type": "sphere", "center": ball_c.tolist(),
                                     "radius": 0.25, "bsdf": diffuse(RED)}},
                       origin=(0, 0, 4), target=(0, 0, 0))
    ray, o, d, _ = film_rays(mi, scene)
    si = bridge.ray_intersect(scene, ray, bridge.isosurfaces(scene))
    t = np.array(si.t, dtype=np.float64)
    on_iso = np.array(si.shape == mi.ShapePtr(stand_in(scene)))
    on_ball = np.array(si.shape == mi.ShapePtr(native(scene, "ball")))

    # ---- Per ray, against the analytic distances
    t_ball = sphere_t(o, d, ball_c, 0.25)
    sure_hit, sure_miss, t_lo, t_hi = iso_sphere_expectation(o, d)
    ball = np.isfinite(t_ball)
    assert (ball & sure_hit).sum() > 50                      # they overlap in the image
    assert np.all(on_ball[ball])                             # ... and the ball wins
    assert np.allclose(t[ball], t_ball[ball], atol=EPS)
    iso_only = ~ball & sure_hit
    assert iso_only.sum() > 200 and np.all(on_iso[iso_only])
    assert np.all((t[iso_only] >= t_lo[iso_only] - EPS) & (t[iso_only] <= t_hi[iso_only] + EPS))
    assert not np.isfinite(t[~ball & sure_miss]).any()

    # ---- In the rendered image: red where the ball covers a whole pixel, green where
    # only the iso-surface does, black where neither
    _, oc, dc, cshape = film_rays(mi, scene, corners=True)
    c_ball = np.isfinite(sphere_t(oc, dc, ball_c, 0.25 - EPS))
    c_no_ball = impact(oc, dc, ball_c) > 0.25 + EPS
    c_hit, c_miss, _, _ = iso_sphere_expectation(oc, dc)
    cls = np.select([c_ball, c_no_ball & c_hit, c_no_ball & c_miss], [0, 1, 2], -1)
    cls = pixel_classes(cls.reshape(cshape))
    image = np.array(mi.render(scene, spp=4, seed=1))
    dom = dominant(image)
    assert (cls == 0).sum() > 50 and (cls == 1).sum() > 200
    assert np.all(dom[cls == 0] == 0)                         # red ball
    assert np.all(dom[cls == 1] == 1)                         # green iso-surface
    assert np.all(dom[cls == 2] == -1)                        # background


def test02_isosurface_hides_native_shapes(mods):
    """The reverse: an iso-surface sphere in front of a native rectangle (a wall) and of
    a native sphere it partly covers."""
    mi, dr, bridge = mods
    ball_c = np.array([0.45, 0.3, -0.7])
    wall = {"type": "rectangle", "bsdf": diffuse(BLUE),
            "to_world": mi.ScalarTransform4f().translate([0, 0, -1.0]).scale(2.0)}
    scene = make_scene(mi, {"iso": iso_sphere(mi, GREEN), "wall": wall,
                            "ball": {"type": "sphere", "center": ball_c.tolist(),
                                     "radius": 0.3, "bsdf": diffuse(RED)}},
                       origin=(0, 0, 4), target=(0, 0, 0))
    ray, o, d, _ = film_rays(mi, scene)
    si = bridge.ray_intersect(scene, ray, bridge.isosurfaces(scene))
    t = np.array(si.t, dtype=np.float64)
    on_iso = np.array(si.shape == mi.ShapePtr(stand_in(scene)))
    on_wall = np.array(si.shape == mi.ShapePtr(native(scene, "wall")))
    on_ball = np.array(si.shape == mi.ShapePtr(native(scene, "ball")))

    sure_hit, sure_miss, t_lo, t_hi = iso_sphere_expectation(o, d)
    t_wall, _ = plane_t(o, d, 2, -1.0, 2.0)
    t_ball = sphere_t(o, d, ball_c, 0.3)
    # The iso-surface is nearest wherever it is hit: it hides both the ball and the wall
    assert (sure_hit & np.isfinite(t_ball)).sum() > 20
    assert np.all(on_iso[sure_hit])
    assert np.all((t[sure_hit] >= t_lo[sure_hit] - EPS) & (t[sure_hit] <= t_hi[sure_hit] + EPS))
    ball = sure_miss & np.isfinite(t_ball)
    assert ball.sum() > 20 and np.all(on_ball[ball])
    assert np.allclose(t[ball], t_ball[ball], atol=EPS)
    wall_only = sure_miss & ~np.isfinite(t_ball) & (impact(o, d, ball_c) > 0.3 + EPS)
    assert np.all(on_wall[wall_only]) and np.allclose(t[wall_only], t_wall[wall_only],
                                                      atol=EPS)

    # ---- Rendered: green over red over blue
    _, oc, dc, cshape = film_rays(mi, scene, corners=True)
    c_hit, c_miss, _, _ = iso_sphere_expectation(oc, dc)
    c_ball = np.isfinite(sphere_t(oc, dc, ball_c, 0.3 - EPS))
    c_no_ball = impact(oc, dc, ball_c) > 0.3 + EPS
    cls = np.select([c_hit, c_miss & c_ball, c_miss & c_no_ball], [1, 0, 2], -1)
    cls = pixel_classes(cls.reshape(cshape))
    dom = dominant(np.array(mi.render(scene, spp=4, seed=2)))
    assert (cls == 0).sum() > 10 and (cls == 1).sum() > 300 and (cls == 2).sum() > 300
    assert np.all(dom[cls == 1] == 1)                         # green iso-surface
    assert np.all(dom[cls == 0] == 0)                         # red ball where it shows
    assert np.all(dom[cls == 2] == 2)                         # blue wall


# ------------------------------------------------------------------ Shadows -------------

LIGHT = np.array([0.0, 3.0, 0.0])
FLOOR_Y = -1.0
# Shadow of a sphere (radius R at the origin) under a point light at height 3 on the
# floor 4 below the light: a disk of radius 4 tan(asin(R / 3)) = 0.676
SHADOW_RHO = (LIGHT[1] - FLOOR_Y) * R / np.sqrt(LIGHT[1] ** 2 - R ** 2)
SHADOW_MARGIN = 0.03


def floor_classes(mi, scene, occluder_centre=(0, 0, 0)):
    """Per pixel: 1 = the whole pixel sees floor in the shadow disk, 2 = floor outside
    it, -1 = anything else (the occluding sphere, an edge), from the pixel corners."""
    _, oc, dc, cshape = film_rays(mi, scene, corners=True)
    t_floor, p = plane_t(oc, dc, 1, FLOOR_Y, 2.0)
    sees_floor = np.isfinite(t_floor) & (impact(oc, dc, occluder_centre) > R + EPS)
    rho = np.hypot(p[:, 0], p[:, 2])
    cls = np.select([sees_floor & (rho < SHADOW_RHO - SHADOW_MARGIN),
                     sees_floor & (rho > SHADOW_RHO + SHADOW_MARGIN)], [1, 2], -1)
    return pixel_classes(cls.reshape(cshape))


def shadow_scene(mi, iso_occluder, shadows, width=64, height=48):
    light = {"light": {"type": "point", "position": LIGHT.tolist(),
                       "intensity": {"type": "rgb", "value": 10}}}
    integrator = {"type": "isodirect", "shadows": shadows}
    if iso_occluder:       # iso-surface sphere over a native floor
        shapes = {"occluder": iso_sphere(mi, GREY),
                  "floor": {"type": "rectangle", "bsdf": diffuse(GREY),
                            "to_world": mi.ScalarTransform4f().translate([0, FLOOR_Y, 0])
                            .rotate([1, 0, 0], -90).scale(2.0)}}
    else:                  # native sphere over an iso-surface floor: f = y on a slab
        # The floor lies between node layers (y = -1.03, -0.93): an iso-value equal to a
        # whole layer of samples leaves holes (test_shape.py, watertightness test)
        nxz, ny = 33, 5
        y = np.linspace(FLOOR_Y - 0.23, FLOOR_Y + 0.17, ny)
        data = np.broadcast_to(y[None, :, None], (nxz, ny, nxz)).astype(np.float32)
        place = (mi.ScalarTransform4f().translate([-2.0, FLOOR_Y - 0.23, -2.0])
                 .scale([4.0 / (nxz - 1), 0.4 / (ny - 1), 4.0 / (nxz - 1)]))
        shapes = {"occluder": {"type": "sphere", "radius": R, "bsdf": diffuse(GREY)},
                  "floor": {"type": "isosurface", "data": mi.TensorXf(data),
                            "iso": FLOOR_Y, "to_world": place, "bsdf": diffuse(GREY)}}
    return make_scene(mi, shapes, origin=(0, 1.2, 3.5), target=(0, -0.9, 0),
                      width=width, height=height, fov=45, integrator=integrator,
                      emitters=light)


@pytest.mark.parametrize("iso_occluder", [True, False], ids=["iso-casts", "native-casts"])
def test03_shadows(mods, iso_occluder):
    """A sphere between a point light and a floor; one of the two is an iso-surface.
    Floor pixels inside the analytic shadow disk are dark (ambient only) with shadows,
    lit without; floor pixels outside the disk are lit either way (in particular the
    iso-surface floor does not shadow itself)."""
    mi, dr, bridge = mods
    on = shadow_scene(mi, iso_occluder, True)
    off = shadow_scene(mi, iso_occluder, False)
    cls = floor_classes(mi, on)
    assert (cls == 1).sum() > 40 and (cls == 2).sum() > 400
    img_on = np.array(mi.render(on, spp=4, seed=3))
    img_off = np.array(mi.render(off, spp=4, seed=3))
    ambient = AMBIENT * GREY[0]                   # Phong ambient term of a grey floor
    dark, lit = cls == 1, cls == 2
    assert np.allclose(img_on[dark], ambient, atol=1e-4), img_on[dark].max()
    assert img_off[dark].min() > ambient + 0.05
    assert img_on[lit].min() > ambient + 0.05
    assert np.allclose(img_on[lit], img_off[lit], atol=1e-5)

    # ---- Per ray: shadow rays from floor points to the light (bridge.ray_test)
    rng = np.random.default_rng(3)
    rho = np.sqrt(rng.uniform(0, 1.5 ** 2, 2000))
    phi = rng.uniform(0, 2 * np.pi, 2000)
    p = np.stack([rho * np.cos(phi), np.full(2000, FLOOR_Y + 1e-3), rho * np.sin(phi)], 1)
    to_light = LIGHT - p
    ray = mi.Ray3f(mi.Point3f(p.astype(np.float32).T),
                   mi.Vector3f(to_light.astype(np.float32).T))
    ray.maxt = mi.Float(np.full(2000, 1 - 1e-4, dtype=np.float32))   # up to the light
    blocked = np.array(bridge.ray_test(on, ray, bridge.isosurfaces(on)))
    assert np.all(blocked[rho < SHADOW_RHO - SHADOW_MARGIN])
    assert not np.any(blocked[rho > SHADOW_RHO + SHADOW_MARGIN])


def test04_ray_test_respects_maxt(mods):
    """bridge.ray_test only counts iso-surface hits within [0, maxt]."""
    mi, dr, bridge = mods
    scene = make_scene(mi, {"iso": iso_sphere(mi, GREY)}, origin=(0, 0, 4),
                       target=(0, 0, 0))
    ray, o, d, _ = film_rays(mi, scene)
    sure_hit, sure_miss, t_lo, t_hi = iso_sphere_expectation(o, d)
    isos = bridge.isosurfaces(scene)
    for scale, expect in ((0.999, False), (1.001, True)):
        short = mi.Ray3f(ray)
        # just before the near sphere / just beyond the inner one
        edge = np.where(scale < 1, t_lo, t_hi) * scale
        short.maxt = mi.Float(np.where(np.isfinite(edge), edge, 10.0).astype(np.float32))
        hit = np.array(bridge.ray_test(scene, short, isos))
        assert np.all(hit[sure_hit] == expect)
        assert not hit[sure_miss].any()


# ------------------------------------------------------------------ Shading modes -------

@pytest.mark.parametrize("shading", ["phong", "bsdf"])
@pytest.mark.parametrize("light", ["point", "directional"])
def test05_shading_modes(mods, shading, light):
    """Both shading modes under a point or a directional light: finite, non-negative,
    lit on the side facing the light, dark (bsdf) or ambient (phong) on the other."""
    mi, dr, bridge = mods
    emitter = ({"type": "point", "position": [0, 4, 0], "intensity": {"type": "rgb",
                                                                     "value": 20}}
               if light == "point" else
               {"type": "directional", "direction": [0, -1, 0],
                "irradiance": {"type": "rgb", "value": 2}})
    scene = make_scene(mi, {"iso": iso_sphere(mi, GREY)}, origin=(0, 0, 4),
                       target=(0, 0, 0), integrator={"type": "isodirect",
                                                     "shading": shading},
                       emitters={"light": emitter})
    image = np.array(mi.render(scene, spp=4, seed=5))
    assert np.all(np.isfinite(image)) and image.min() >= 0

    # ---- Pixels wholly on the sphere, classified by the height of their corners' hit
    # points: both lights reach exactly the points with n . l > 0, i.e. y > 0 (directional
    # light along -y) or y > R^2 / 4 (point light at (0, 4, 0))
    _, oc, dc, cshape = film_rays(mi, scene, corners=True)
    t = sphere_t(oc, dc, (0, 0, 0), R)
    y = np.where(np.isfinite(t), oc[:, 1] + t * dc[:, 1], np.nan)
    cls = np.select([y > 0.2, y < -0.05], [1, 0], -1)
    cls = pixel_classes(np.where(impact(oc, dc, (0, 0, 0)) < R - DELTA - EPS, cls, -1)
                        .reshape(cshape))
    lit, unlit = cls == 1, cls == 0
    assert lit.sum() > 40 and unlit.sum() > 40
    unlit_value = AMBIENT * GREY[0] if shading == "phong" else 0.0
    assert np.allclose(image[unlit], unlit_value, atol=1e-5)
    assert image[lit].min() > unlit_value + 0.05


def test06_unknown_shading_mode(mods):
    mi, dr, bridge = mods
    with pytest.raises(RuntimeError, match=r'Invalid shading "toon", must be one of: '
                       r'phong, bsdf'):
        mi.load_dict({"type": "isodirect", "shading": "toon"})


# ------------------------------------------------------------------ Native comparison ---

def test07_depth_matches_native_sphere(mods):
    """An iso-surface sphere field (64^3) and Mitsuba's own sphere of the same radius,
    same camera: depth from bridge.ray_intersect vs scene.ray_intersect per pixel centre.
    The iso depth lies between the native one and the analytic depth of the sphere of
    radius R - DELTA; hit masks may differ only at the silhouette."""
    mi, dr, bridge = mods
    # Off-centre target: a film grid symmetric about the sphere puts whole groups of
    # pixels at one impact parameter
    kw = dict(origin=(0.3, 0.4, 3.0), target=(0.013, -0.021, 0), width=64, height=64,
              fov=25)
    iso_scene = make_scene(mi, {"iso": iso_sphere(mi, GREY)}, **kw)
    nat_scene = make_scene(mi, {"ball": {"type": "sphere", "radius": R}}, **kw)
    ray, o, d, _ = film_rays(mi, iso_scene)
    t_iso = np.array(bridge.ray_intersect(iso_scene, ray,
                                          bridge.isosurfaces(iso_scene)).t, np.float64)
    t_nat = np.array(nat_scene.ray_intersect(ray).t, np.float64)
    hit_iso, hit_nat = np.isfinite(t_iso), np.isfinite(t_nat)

    # ---- Hit masks: differ only for rays passing within [R - DELTA, R] of the centre
    differ = hit_iso != hit_nat
    b = impact(o, d, (0, 0, 0))
    assert differ.sum() <= 8
    assert np.all((b[differ] > R - DELTA - EPS) & (b[differ] < R + EPS))
    assert hit_nat.sum() > 1000

    # ---- Depth: 0 <= t_iso - t_native <= t(R - DELTA) - t(R)
    both = hit_iso & hit_nat
    diff = t_iso[both] - t_nat[both]
    bound = sphere_t(o, d, (0, 0, 0), R - DELTA)[both] - sphere_t(o, d, (0, 0, 0), R)[both]
    print(f"depth iso - native: min {diff.min():.3g}, max {diff.max():.3g}, "
          f"DELTA {DELTA:.3g}; mask differences {differ.sum()}")
    assert diff.min() >= -EPS
    assert np.all(diff <= bound + EPS)
    # Head-on pixels: within DELTA / cos of the native depth
    cos = np.sqrt(np.maximum(1 - (b[both] / R) ** 2, 0))
    head_on = cos > 0.5
    assert np.all(diff[head_on] <= DELTA / cos[head_on] + EPS)


# ------------------------------------------------------------------ Determinism ---------

def test08_deterministic(mods):
    mi, dr, bridge = mods
    scene = shadow_scene(mi, True, True, width=32, height=24)
    a = np.array(mi.render(scene, spp=2, seed=7))
    b = np.array(mi.render(scene, spp=2, seed=7))
    assert a.max() > 0.1                              # not trivially black
    assert np.array_equal(a, b)
    # A fresh copy of the scene renders the same image too
    c = np.array(mi.render(shadow_scene(mi, True, True, width=32, height=24), spp=2, seed=7))
    assert np.array_equal(a, c)
