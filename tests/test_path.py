"""The isopath integrator: Mitsuba's path estimator over native shapes and iso-surfaces.

1. On a scene of native shapes only, it must agree with Mitsuba's own ``path``
   integrator (same estimator; measured: identical means to 1e-7).
2. An iso-surface sphere (distance field on a grid) in a Cornell box renders like a
   native sphere of the same radius: the images agree up to the discretisation of the
   sphere (a grid of 48^3 nodes over the sphere's box) and Monte Carlo noise.
3. Parameter validation.
4. Dielectrics and conductors: rays that start inside the iso sphere hit its inside,
   rays spawned from its surface do not hit it again, a ray refracted through it leaves
   it as through the native sphere (up to the trilinear normals' first-order error),
   and images with dielectric and conductor BSDFs (smooth and rough) match the native
   sphere's. A glass sphere around an opaque one, two iso-values of one field, matches
   the native pair; ``scenes/skin.xml`` shows the BrainSmall head's inner surface
   through its glass skin.

Image comparisons render both scenes with the same seed: the paths use the same random
numbers, so the difference is the geometry's (plus paths that diverge): below the noise
between two seeds, which each test measures as its scale.
"""

from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study.fields import ball as ball_field


ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def mods(variant):
    import drjit as dr
    import mitsuba as mi
    return mi, dr


def box(mi, spp=64, res=48):
    sc = mi.cornell_box()
    sc["sensor"]["film"]["width"] = res
    sc["sensor"]["film"]["height"] = res
    sc["sensor"]["sampler"]["sample_count"] = spp
    return sc


def test01_native_scene_matches_mitsuba_path(mods):
    mi, dr = mods
    scene = mi.load_dict(box(mi))
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 6})))
    got = np.array(mi.render(scene, integrator=mi.load_dict({"type": "isopath",
                                                             "max_depth": 6})))
    assert np.allclose(got.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=1e-4)
    assert np.abs(got - ref).mean() < 1e-3


def iso_ball(mi, n, centre, r, bsdf, iso=0.0):
    """The iso-value ``iso`` of the sphere field of radius 0.8 on n^3 nodes, placed so
    that iso 0 is the sphere of radius ``r`` about ``centre`` (iso v: radius
    r (0.8 - v) / 0.8)."""
    # Nodes (0..n-1)^3 -> [-1, 1]^3, then scaled by r / 0.8 and moved to the centre
    return {"type": "isosurface", "data": mi.TensorXf(ball_field(n, 0.8)), "iso": iso,
            "to_world": mi.ScalarTransform4f().translate(centre).scale(r / 0.8)
            .translate(-1).scale(2 / (n - 1)), "bsdf": bsdf}


def test02_iso_sphere_renders_like_a_native_sphere(mods):
    mi, dr = mods
    centre, r, n = [0.3, -0.6, 0.2], 0.35, 48
    native = box(mi, spp=128)
    native["ball"] = {"type": "sphere", "center": centre, "radius": r,
                      "bsdf": {"type": "ref", "id": "white"}}
    iso = box(mi, spp=128)
    iso["ball"] = iso_ball(mi, n, centre, r, {"type": "ref", "id": "white"})
    integ = mi.load_dict({"type": "isopath", "max_depth": 5})
    a = np.array(mi.render(mi.load_dict(native), integrator=integ))
    b = np.array(mi.render(mi.load_dict(iso), integrator=integ))
    # Mean radiance within 2 %, and per-pixel differences are noise-sized on average
    assert np.allclose(a.mean(axis=(0, 1)), b.mean(axis=(0, 1)), rtol=0.02)
    noise = np.abs(a - np.array(mi.render(mi.load_dict(native), integrator=integ,
                                          seed=7))).mean()
    assert np.abs(a - b).mean() < 1.5 * noise


def test03_iso_surface_occludes_and_is_lit(mods):
    """The iso sphere hides the back wall where it stands and is lit by the ceiling
    light: blue, unlike the wall behind it, and brighter on top than below."""
    mi, dr = mods
    sc = box(mi, spp=32)
    scene_empty = mi.load_dict(sc)
    sc["ball"] = {"type": "isosurface", "data": mi.TensorXf(ball_field(32, 0.8)),
                  "iso": 0.0, "to_world": mi.ScalarTransform4f().scale(0.5).translate(-1)
                  .scale(2 / 31), "bsdf": {"type": "diffuse",
                                           "reflectance": {"type": "rgb",
                                                           "value": [0.1, 0.1, 0.9]}}}
    integ = mi.load_dict({"type": "isopath"})
    empty = np.array(mi.render(scene_empty, integrator=integ))
    ball = np.array(mi.render(mi.load_dict(sc), integrator=integ))
    centre = ball[20:28, 20:28]
    assert centre[..., 2].mean() > 2 * centre[..., 0].mean()        # blue sphere seen
    assert empty[20:28, 20:28, 2].mean() < empty[20:28, 20:28, 0].mean() * 2
    top, bottom = ball[15:19, 21:27].mean(), ball[29:33, 21:27].mean()
    assert top > 1.5 * bottom > 0


@pytest.mark.parametrize("kw,msg", [({"max_depth": 0}, "max_depth"),
                                    ({"rr_depth": 0}, "rr_depth")])
def test04_validation(mods, kw, msg):
    mi, dr = mods
    with pytest.raises(Exception, match=msg):
        mi.load_dict({"type": "isopath", **kw})


# ------------------------------------------------------------------ dielectrics, conductors
def ball_scenes(mi, n, bsdf, r=0.8):
    """(iso, native) scenes of one sphere of radius ``r`` at the origin, nothing else."""
    iso = mi.load_dict({"type": "scene", "ball": iso_ball(mi, n, [0, 0, 0], r, bsdf)})
    native = mi.load_dict({"type": "scene", "ball": {"type": "sphere", "radius": r,
                                                     "bsdf": bsdf}})
    return iso, native


def unit_vectors(rng, count):
    v = rng.normal(size=(count, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test05_rays_from_inside_hit_the_inside(mods):
    """Rays from inside the iso sphere (radius 0.8, 48^3 nodes) find its inside: a hit
    on every ray at the exact sphere's distance, the normal facing outwards (the ray's
    own side: wi.z < 0, as a dielectric expects for a ray leaving it).

    The trilinear interpolant of the convex |p| lies above it, so the iso-surface lies
    inside the sphere: t is short, by at most the interpolation error (h^2 / 8) times
    the Laplacian 2 / r, 6.2e-4 (h = 2/47, r >= 0.8 - sqrt(3) h in a cell the surface
    crosses), over the cosine at the hit (>= 0.87 from |o| <= R/2): 7.2e-4. Measured:
    6.3e-4 short at most, 3.8e-5 at least; normals within 2.1 degrees."""
    mi, dr = mods
    from isomitsuba.integrators import bridge
    R = 0.8
    scene, _ = ball_scenes(mi, 48, {"type": "dielectric"}, R)
    rng = np.random.default_rng(5)
    o = unit_vectors(rng, 2000) * (0.5 * R * rng.uniform(size=(2000, 1)) ** (1 / 3))
    d = unit_vectors(rng, 2000)
    si = bridge.ray_intersect(scene, mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T)),
                              bridge.isosurfaces(scene))
    od = (o * d).sum(1)
    t_ref = -od + np.sqrt(od ** 2 - (o * o).sum(1) + R * R)
    t, p, n = np.array(si.t), np.array(si.p).T, np.array(si.n).T
    assert np.array(si.is_valid()).all()
    assert np.all((t <= t_ref + 1e-5) & (t >= t_ref - 7.2e-4)), np.abs(t - t_ref).max()
    assert ((n * p).sum(1) / np.linalg.norm(p, axis=1)).min() > 0.999
    assert np.array(si.wi.z).max() < 0


def test06_spawned_rays_do_not_hit_their_own_surface(mods):
    """pbrt's reintersect test on the iso sphere: rays spawned (``bridge.spawn_ray``, as
    the integrators do) from 1000 hits (outside, then inside) into the sphere cross it to its far side; rays spawned out of it (and
    shadow rays to points outside) meet nothing."""
    mi, dr = mods
    from isomitsuba.integrators import bridge
    scene, _ = ball_scenes(mi, 48, {"type": "dielectric"})
    isos = bridge.isosurfaces(scene)
    rng = np.random.default_rng(6)
    d = unit_vectors(rng, 1000)
    o = -2 * d + 0.5 * unit_vectors(rng, 1000)          # hit from outside, most of them
    si = bridge.ray_intersect(scene, mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T)), isos)
    hit = np.array(si.is_valid())
    assert hit.mean() > 0.9
    for side in ("outside", "inside"):
        p, n = np.array(si.p).T, np.array(si.n).T
        # Random directions into the sphere (off grazing: |cos| >= 0.05), and out of it
        w = unit_vectors(rng, 1000)
        w = np.where(((w * n).sum(1) > 0)[:, None], -w, w)
        w = np.where((np.abs((w * n).sum(1)) < 0.05)[:, None], -n, w)
        into = bridge.ray_intersect(scene, bridge.spawn_ray(si, mi.Vector3f(w.T), isos),
                                    isos, hit)
        chord = -2 * (p * w).sum(1)                      # to the far side of |x| = |p|
        bad = hit & ~(np.array(into.is_valid()) & (np.array(into.t) > 0.5 * chord))
        assert not bad.any(), f"{side}: cases {np.flatnonzero(bad)[:10]} hit themselves"
        out = bridge.ray_intersect(scene, bridge.spawn_ray(si, mi.Vector3f(-w.T), isos),
                                   isos, hit)
        bad = hit & np.array(out.is_valid())
        assert not bad.any(), f"{side}: cases {np.flatnonzero(bad)[:10]} hit themselves"
        shadow = bridge.spawn_ray_to(si, mi.Point3f((p - w).T), isos)
        bad = hit & np.array(bridge.ray_test(scene, shadow, isos, hit))
        assert not bad.any(), f"{side}: cases {np.flatnonzero(bad)[:10]} are shadowed"
        si = into                                        # now from the inside


def refracted_twice(mi, scene, o, d):
    """Trace rays into ``scene`` through two smooth-dielectric transmissions (sample1 =
    0.999 picks transmission unless Fresnel reflects nearly all); return the exit ray's
    (origin, direction) and, per hit, (valid, wi.z, sampled type)."""
    from isomitsuba.integrators import bridge
    isos = bridge.isosurfaces(scene)
    ray, ctx, hits = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T)), mi.BSDFContext(), []
    for _ in range(2):
        si = bridge.ray_intersect(scene, ray, isos)
        bs, _ = si.bsdf(ray).sample(ctx, si, mi.Float(0.999), mi.Point2f(0.5, 0.5))
        hits.append((np.array(si.is_valid()), np.array(si.wi.z), np.array(bs.sampled_type)))
        ray = bridge.spawn_ray(si, si.to_world(bs.wo), isos)
    return np.array(ray.o).T, np.array(ray.d).T, hits


def test07_refraction_through_iso_sphere_matches_native(mods):
    """1000 rays refracted into and out of a glass sphere (radius 0.8, impact parameter
    up to 0.9 r): in and out, transmitted, the second hit from the inside, for the iso
    sphere as for the native one; the exit directions differ by the trilinear normals'
    error, first order in the cell size. Measured (median / max angle; median distance
    of the exit points): 48^3 nodes 0.69 / 3.7 degrees, 0.011; 96^3 nodes 0.33 / 1.4
    degrees, 0.0055."""
    mi, dr = mods
    rng = np.random.default_rng(7)
    R = 0.8
    d = unit_vectors(rng, 1000)
    u = unit_vectors(rng, 1000)
    u -= (u * d).sum(1, keepdims=True) * d
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = -3 * d + 0.9 * R * np.sqrt(rng.uniform(size=(1000, 1))) * u
    medians = []
    for n in (48, 96):
        iso, native = ball_scenes(mi, n, {"type": "dielectric"}, R)
        (pi, di, hits_i), (pn, dn, hits_n) = (refracted_twice(mi, s, o, d)
                                              for s in (iso, native))
        for hits in (hits_i, hits_n):
            (valid1, wz1, type1), (valid2, wz2, type2) = hits
            assert valid1.all() and valid2.all()
            assert (wz1 > 0).all() and (wz2 < 0).all()       # entering, then leaving
            assert np.all(type1 == int(mi.BSDFFlags.DeltaTransmission))
            assert np.all(type2 == int(mi.BSDFFlags.DeltaTransmission))
        angle = np.degrees(np.arccos(np.clip((di * dn).sum(1), -1, 1)))
        medians.append(np.median(angle))
        assert np.median(angle) < 48 / n and angle.max() < 4.5 * 48 / n, (n, angle.max())
        assert np.median(np.linalg.norm(pi - pn, axis=1)) < 1 / n
    assert medians[1] < 0.6 * medians[0]                     # first-order convergence


# The glass and metal comparisons: a sphere in the Cornell box's middle, with the box's
# walls, light and blocks seen in it and through it
BALL_CENTRE, BALL_R = [0.0, -0.2, 0.1], 0.45


def render_pair(mi, native_shapes, iso_shapes, spp=64):
    """(native, native with another seed, iso) images of the Cornell box with ``shapes``
    added, under isopath, 48 x 48."""
    integ = mi.load_dict({"type": "isopath", "max_depth": 8})
    images = []
    for shapes, seed in ((native_shapes, 0), (native_shapes, 7), (iso_shapes, 0)):
        sc = box(mi, spp=spp)
        sc.update(shapes)
        images.append(np.array(mi.render(mi.load_dict(sc), integrator=integ, seed=seed)))
    return images


@pytest.mark.parametrize("bsdf", [
    {"type": "dielectric"}, {"type": "roughdielectric", "alpha": 0.2},
    {"type": "thindielectric"}, {"type": "conductor"},
    {"type": "roughconductor", "alpha": 0.2}, {"type": "plastic"},
    {"type": "roughplastic", "alpha": 0.2},
    {"type": "twosided", "bsdf": {"type": "conductor"}}], ids=lambda b: b["type"])
def test08_dielectric_and_conductor_iso_sphere_like_native(mods, bsdf):
    """An iso sphere (48^3 nodes) of glass or metal renders like the native sphere: same
    mean, and a same-seed difference far below the noise between two seeds, on average
    and at the 90th percentile (the silhouette and paths that diverge are the rest).
    Measured (same-seed difference / two-seed noise): mean 0.05 .. 0.16, 90th percentile
    0.01 .. 0.07, means within 0.6 %; with the normals flipped (the field negated, the
    inside out) 1.3 .. 1.8 and 0.86 .. 1.3, means 8 .. 21 % off (thindielectric, which
    has no inside, excepted)."""
    mi, dr = mods
    a, a7, b = render_pair(
        mi, {"ball": {"type": "sphere", "center": BALL_CENTRE, "radius": BALL_R,
                      "bsdf": bsdf}},
        {"ball": iso_ball(mi, 48, BALL_CENTRE, BALL_R, bsdf)})
    diff, noise = np.abs(a - b), np.abs(a - a7)
    assert np.allclose(a.mean(axis=(0, 1)), b.mean(axis=(0, 1)), rtol=0.01)
    assert diff.mean() < 0.25 * noise.mean(), (diff.mean(), noise.mean())
    assert np.percentile(diff, 90) < 0.15 * np.percentile(noise, 90)


def test08b_open_surface_back_side_and_twosided(mods):
    """An open iso-surface (a plane field cut by the grid box: a square) seen from its
    back, i.e. its higher-value side: one-sided ``diffuse`` is black there, as on
    Mitsuba's native ``rectangle``; ``twosided`` lights it like the rectangle."""
    mi, dr = mods
    n = 9
    g = np.linspace(-1, 1, n, dtype=np.float32)
    z = np.broadcast_to(g[:, None, None], (n, n, n))
    # f = -z: lower values above the plane z = 0, so its normal faces +z, as the
    # rectangle's; camera and light look at it from below
    place = mi.ScalarTransform4f().translate(-1).scale(2 / (n - 1))
    means = {}
    for name, bsdf in (("diffuse", {"type": "diffuse"}),
                       ("twosided", {"type": "twosided", "bsdf": {"type": "diffuse"}})):
        for kind, shape in (("iso", {"type": "isosurface", "data": mi.TensorXf(-z),
                                     "iso": 0.0, "to_world": place, "bsdf": bsdf}),
                            ("native", {"type": "rectangle", "bsdf": bsdf})):
            scene = mi.load_dict({
                "type": "scene", "integrator": {"type": "isopath", "max_depth": 3},
                "sensor": {"type": "perspective", "fov": 30,
                           "to_world": mi.ScalarTransform4f().look_at(
                               origin=[0.3, 0.2, -4], target=[0, 0, 0], up=[0, 1, 0]),
                           "film": {"type": "hdrfilm", "width": 32, "height": 32},
                           "sampler": {"type": "independent", "sample_count": 16}},
                "light": {"type": "point", "position": [0.5, 0.5, -3],
                          "intensity": {"type": "rgb", "value": 20}},
                "square": shape})
            means[name, kind] = float(np.array(mi.render(scene)).mean())
    assert means["diffuse", "iso"] == means["diffuse", "native"] == 0.0
    assert means["twosided", "native"] > 0.05
    assert means["twosided", "iso"] == pytest.approx(means["twosided", "native"], rel=0.01)


def test09_glass_skin_around_opaque_core(mods):
    """Two iso-values of one field with different BSDFs: a glass sphere (iso 0) around
    a red diffuse one of half its radius (iso 0.4), against the native pair. The core
    is seen through the glass (the image differs from the glass alone where the core
    is, and is redder there), and the pair renders like the native pair.

    The core is lit only through the glass, by BSDF-sampled paths, and the iso-surface's
    tangent frames differ from the native sphere's (any frame serves an isotropic BSDF),
    so those paths diverge even with the same seed: the same-seed difference is noise,
    falling with spp as the noise does, and not with the grid. Measured (same-seed
    difference / two-seed noise, mean and 90th percentile): 0.44 / 0.34, 0.39 / 0.26,
    0.40 / 0.26 at 24^3, 48^3, 96^3 nodes; 0.45 / 0.54 at 256 spp; 0.47 / 0.37 for the
    native pair with the core sphere rotated (same geometry, other frames); 0.05 / 0.08
    for the cores without the glass. Means within 0.7 %. Red share of the middle: 0.77
    (native 0.77), glass alone 0.56."""
    mi, dr = mods
    red = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.1, 0.1]}}
    glass = {"type": "dielectric"}
    native = {"skin": {"type": "sphere", "center": BALL_CENTRE, "radius": BALL_R,
                       "bsdf": glass},
              "core": {"type": "sphere", "center": BALL_CENTRE, "radius": BALL_R / 2,
                       "bsdf": red}}
    iso = {"skin": iso_ball(mi, 48, BALL_CENTRE, BALL_R, glass),
           "core": iso_ball(mi, 48, BALL_CENTRE, BALL_R, red, iso=0.4)}
    a, a7, b = render_pair(mi, native, iso)
    diff, noise = np.abs(a - b), np.abs(a - a7)
    assert np.allclose(a.mean(axis=(0, 1)), b.mean(axis=(0, 1)), rtol=0.02)
    assert diff.mean() < 0.6 * noise.mean(), (diff.mean(), noise.mean())
    assert np.percentile(diff, 90) < 0.6 * np.percentile(noise, 90)
    # The core's image through the glass: the sphere's middle, redder than glass alone
    sc = box(mi)
    sc["skin"] = iso["skin"]
    alone = np.array(mi.render(mi.load_dict(sc), integrator=mi.load_dict(
        {"type": "isopath", "max_depth": 8})))
    middle = (slice(20, 29), slice(20, 29))
    red_share = lambda img: img[middle][..., 0].sum() / img[middle].sum()  # noqa: E731
    assert red_share(b) > red_share(alone) + 0.1, (red_share(b), red_share(alone))


@pytest.mark.skipif(not (ROOT / "data" / "brainsmall.den").exists(),
                    reason="data/brainsmall.den missing (run `make setup`)")
def test10_skin_scene(mods):
    """scenes/skin.xml: the BrainSmall skin (iso 30) as glass around its inner surface
    (iso 60, reddish diffuse): the head's middle is red (measured: red share 0.63, 32 x
    32 at 8 spp), grey with the inner surface moved to iso 200, where it nearly vanishes
    (0.33, like the background)."""
    mi, dr = mods
    shares = []
    for inner in (60, 200):
        scene = mi.load_file(str(ROOT / "scenes" / "skin.xml"), resx=32, resy=32, spp=8,
                             inner=inner)
        # (scene.shapes() need not keep the XML's order)
        bsdfs = {s.isosurface.iso: str(s.bsdf()).split("[")[0] for s in scene.shapes()
                 if hasattr(s, "isosurface")}
        assert bsdfs == {30: "SmoothDielectric", inner: "SmoothDiffuse"}
        img = np.array(mi.render(scene))
        shares.append((img[12:20, 12:20, 0] / img[12:20, 12:20].sum(-1)).mean())
    assert shares[0] > 0.5 and abs(shares[1] - 1 / 3) < 0.05, shares
