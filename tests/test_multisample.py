"""The study's multisampling: the ``subpixel`` sampler, the hit-reuse candidates and
their direct intersection, and the ``multisample`` integrator's four modes."""

import numpy as np
import pytest

import isomitsuba


@pytest.fixture(scope="module")
def mods(variant):
    import drjit
    import mitsuba
    return mitsuba, drjit


def camera(mi, res=48, spp=9, pattern="regular", z=5.0, fov=40):
    return {"type": "perspective", "fov": fov,
            "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, z], target=[0, 0, 0],
                                                       up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": res, "height": res,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "subpixel", "pattern": pattern, "sample_count": spp}}


def lit(mi, res=48, spp=9, pattern="regular", **shapes):
    scene = {"type": "scene", "sensor": camera(mi, res, spp, pattern),
             "sun": {"type": "directional", "direction": [-0.3, -0.4, -1],
                     "irradiance": {"type": "rgb", "value": 2.0}}}
    scene.update(shapes)
    return mi.load_dict(scene)


def render(mi, scene, mode, **kw):
    integ = mi.load_dict({"type": "multisample", "mode": mode, **kw})
    return np.array(mi.render(scene, integrator=integ)), integ.stats


def square_mesh(mi, half, z=0.0, name="square"):
    m = mi.Mesh(name, 4, 2)
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float(np.array(
        [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]],
        dtype=np.float32).ravel())
    params["faces"] = mi.UInt32(np.array([0, 1, 2, 0, 2, 3], dtype=np.uint32))
    params.update()
    return m


def sphere_mesh(mi, radius, centre, name="ball", nu=24, nv=12):
    from isomitsuba.objectscene import uv_sphere
    v, f = uv_sphere(radius, nu, nv)
    m = mi.Mesh(name, len(v), len(f))
    params = mi.traverse(m)
    params["vertex_positions"] = mi.Float((v + np.array(centre)).astype(np.float32).ravel())
    params["faces"] = mi.UInt32(f.astype(np.uint32).ravel())
    params.update()
    return m


# ------------------------------------------------------------------ sampler
def test01_regular_and_jittered_patterns(mods):
    mi, dr = mods
    spp, pixels = 9, 50
    for pattern in ("regular", "jittered"):
        s = mi.load_dict({"type": "subpixel", "pattern": pattern, "sample_count": spp})
        s.seed(7, spp * pixels)
        p = np.array(s.next_2d()).T.reshape(pixels, spp, 2)
        later = np.array(s.next_2d()).T
        strata = np.floor(p * 3).astype(int)
        # Sample i of every pixel lies in stratum (i % 3, i // 3)
        assert (strata[..., 0] == np.arange(spp) % 3).all()
        assert (strata[..., 1] == np.arange(spp) // 3).all()
        if pattern == "regular":
            assert np.allclose(p - strata / 3, 1 / 6)
        else:                 # one uniform sample per stratum, different per pixel
            assert np.ptp(p[:, 0, 0]) > 0.25
        # Later dimensions: uniform, independent of the pattern
        assert ((later >= 0) & (later < 1)).all() and abs(later.mean() - 0.5) < 0.05


def test02_sampler_from_xml_gives_coverage_in_ninths(mods, tmp_path):
    """Under Mitsuba's own render loop, a straight edge inside the pixels covers each of
    them by a whole number of sub-samples of the regular 3x3 pattern."""
    mi, dr = mods
    xml = tmp_path / "edge.xml"
    xml.write_text("""<scene version="3.0.0">
  <integrator type="isodirect"><boolean name="shadows" value="false"/>
    <float name="ambient" value="1"/><float name="specular" value="0"/></integrator>
  <sensor type="orthographic">
    <transform name="to_world"><lookat origin="0,0,5" target="0,0,0" up="0,1,0"/></transform>
    <sampler type="subpixel"><integer name="sample_count" value="9"/></sampler>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/>
      <rfilter type="box"/><string name="pixel_format" value="rgb"/></film>
  </sensor>
  <shape type="rectangle">
    <transform name="to_world"><scale value="2"/><rotate z="1" angle="20"/>
      <translate x="1.9"/></transform>
    <bsdf type="diffuse"><rgb name="reflectance" value="1"/></bsdf>
  </shape>
</scene>""")
    img = np.array(mi.render(mi.load_file(str(xml))))[..., 0]
    ninths = img * 9
    assert np.allclose(ninths, np.round(ninths), atol=1e-4)
    partial = (img > 0) & (img < 1)
    assert partial.sum() >= 10            # the edge crosses pixels: fractions occur


def test03_sampler_validation(mods):
    mi, dr = mods
    with pytest.raises(Exception, match="square"):
        mi.load_dict({"type": "subpixel", "sample_count": 8})
    with pytest.raises(Exception, match="regular, jittered"):
        mi.load_dict({"type": "subpixel", "pattern": "poisson"})


# --------------------------------------------------------------- candidates
def test04_triangle_test_matches_embree(mods):
    """The direct Moller-Trumbore test of a stored triangle gives Embree's hit."""
    mi, dr = mods
    from isomitsuba import hitreuse
    scene = mi.load_dict({"type": "scene",
                          "ball": sphere_mesh(mi, 1.0, [0.1, -0.2, 0.3])})
    table = hitreuse.TriangleTable.of_scene(scene)
    rng = np.random.default_rng(1)
    n = 4000
    o = rng.normal(size=(n, 3)) * 0.3 + [0, 0, 5]
    d = rng.normal(size=(n, 3)) * 0.15 + [0, 0, -1]
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)),
                   mi.Vector3f((d / np.linalg.norm(d, axis=1)[:, None]).T.astype(np.float32)))
    si = scene.ray_intersect(ray)
    tri = table.index_of(si)
    hit, t, b1, b2 = table.intersect(ray, tri, True)
    valid = np.array(si.is_valid())
    assert valid.sum() > 1000
    assert (np.array(hit) == valid).mean() > 0.999      # edges: either side may win
    both = valid & np.array(hit)
    assert np.allclose(np.array(t)[both], np.array(si.t)[both], rtol=1e-5)
    pi = table.preliminary(t, tri, b1, b2, hit)
    s2 = pi.compute_surface_interaction(ray, mi.RayFlags.All, pi.is_valid())
    assert np.allclose(np.array(s2.p)[:, both], np.array(si.p)[:, both], atol=1e-5)


def test05_iso_block_finds_the_full_traversal_hit(mods):
    """Rays tested against the 3^3 cells around their own hit find it again (to float32
    accuracy); around another cell far away they miss."""
    mi, dr = mods
    from isomitsuba.shape import IsoSurface
    g = np.linspace(-1, 1, 32)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    iso = IsoSurface({"data": (0.8 - np.sqrt(x * x + y * y + z * z)).astype(np.float32),
                      "iso": 0.0})
    rng = np.random.default_rng(3)
    n = 3000
    o = np.array([15.5, 15.5, -40]) + rng.normal(size=(n, 3)) * [5, 5, 0]
    ray = mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(0, 0, 1))
    full = iso.ray_intersect_preliminary(ray)
    hit = np.array(full.is_valid())
    block = iso.ray_intersect_block(ray, full.prim_index, 1, full.is_valid())
    assert hit.sum() > 1000
    assert (np.array(block.is_valid()) == hit).all()
    dt = np.abs(np.array(block.t)[hit] - np.array(full.t)[hit])
    assert dt.max() < 1e-4                     # world = grid units here: cells
    far = iso.ray_intersect_block(ray, mi.UInt32(0), 1, full.is_valid())
    assert not np.array(far.is_valid()).any()


# ------------------------------------------------------------------- modes
def test06_large_triangles_hit_reuse_equals_supersampling(mods):
    """A quad of two triangles larger than the view: every sub-ray finds its triangle
    among the candidates, so hit-reuse renders what supersampling renders."""
    mi, dr = mods
    scene = lit(mi, wall=square_mesh(mi, 3.0))
    ref, _ = render(mi, scene, "supersample")
    got, stats = render(mi, scene, "hitreuse")
    fb, fstats = render(mi, scene, "fallback")
    assert ref.min() > 0.05
    assert np.allclose(got, ref, atol=1e-5) and np.allclose(fb, ref, atol=1e-5)
    assert fstats["fallback_rays"] == 0


def test07_tiny_object_miss_case(mods):
    """The study's admitted miss case. A sphere between the primary rays is lost by
    hit-reuse; over the background the fallback finds it (those sub-rays had no
    candidate), in front of another object nothing but supersampling finds it."""
    mi, dr = mods
    # Pixel pitch at the origin: 2 * 5 * tan(20 deg) / 48 = 0.076; the ball is 0.03
    # across, off the pixel centres
    tiny = lambda: sphere_mesh(mi, 0.015, [0.45 * 0.076 + 0.02, 0.02, 0.5], "tiny", 8, 4)
    over_background = lit(mi, tiny=tiny())
    in_front = lit(mi, tiny=tiny(), wall=square_mesh(mi, 3.0, z=-0.5))
    for scene, fallback_finds in ((over_background, True), (in_front, False)):
        tiny_id = [int(isomitsuba.hitreuse.registry_id(x)[0]) for x in scene.shapes()
                   if x.face_count() == 8 * 4 * 2][0]
        single = render(mi, scene, "single", record_hits=True)[1]["seen"]
        full = render(mi, scene, "supersample", record_hits=True)[1]["seen"]
        reuse = render(mi, scene, "hitreuse", record_hits=True)[1]["seen"]
        fb = render(mi, scene, "fallback", record_hits=True)[1]["seen"]
        assert tiny_id not in single and tiny_id in full
        assert tiny_id not in reuse
        assert (tiny_id in fb) == fallback_finds


def test08_objects_error_ordering(mods):
    """On the object scene, against a 64-spp jittered reference: fallback is at least as
    close as hit-reuse (it only adds hits), and supersampling is the closest."""
    mi, dr = mods
    from isomitsuba.objectscene import object_scene
    err = {}
    ref_scene = mi.load_dict(object_scene(13, 96, 96, spp=64, pattern="jittered"))
    ref, _ = render(mi, ref_scene, "supersample")
    scene = mi.load_dict(object_scene(13, 96, 96, spp=9))
    for mode in ("single", "supersample", "hitreuse", "fallback"):
        img, stats = render(mi, scene, mode)
        err[mode] = np.sqrt(np.mean((img - ref) ** 2))
    assert err["supersample"] < err["single"]
    assert err["fallback"] <= err["hitreuse"]
    assert err["supersample"] <= err["fallback"] + 1e-6


def test09_iso_surface_hit_reuse(mods):
    """An iso-surface sphere: hit-reuse searches the 3^3 cells around each primary hit.
    Sub-rays that leave that block near the silhouette are lost by hit-reuse and
    recovered by the fallback, which then matches supersampling closely."""
    mi, dr = mods
    g = np.linspace(-1, 1, 24)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    field = (0.8 - np.sqrt(x * x + y * y + z * z)).astype(np.float32)
    place = mi.ScalarTransform4f().translate(-1).scale(2 / 23)
    scene = lit(mi, res=40, ball={"type": "isosurface", "data": mi.TensorXf(field),
                                  "iso": 0.0, "to_world": place})
    ref, _ = render(mi, scene, "supersample")
    reuse, _ = render(mi, scene, "hitreuse")
    fb, stats = render(mi, scene, "fallback")
    covered = ref.max(axis=2) > 0
    assert covered.mean() > 0.1
    assert np.abs(fb - ref).max() < 1e-5
    # Hit-reuse only loses sub-rays (a convex surface: a hit in the block is the first),
    # and only next to the silhouette (a pixel next to background)
    assert (reuse <= ref + 1e-6).all()
    lost = np.abs(reuse - ref).max(axis=2) > 1e-5
    background = np.pad(~covered, 1)
    near = np.zeros_like(covered)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= background[1 + dy:41 + dy, 1 + dx:41 + dx]
    assert lost.any() and not (lost & ~near).any()
    assert stats["fallback_rays"] > 0
    # Pixels whose own centre ray misses still get sub-ray hits from the candidate
    # cells of their neighbours' primary hits (radius 1)
    single, _ = render(mi, scene, "single")
    assert ((single.max(axis=2) == 0) & (reuse.max(axis=2) > 0)).sum() > 10


def test09b_passes_cover_every_stratum(mods):
    """A render split into passes of whole strata (pass_samples) takes the same 4x4
    sub-pixel positions as one pass: with the regular pattern and a deterministic
    shading the images agree to float rounding."""
    mi, dr = mods
    scene = lit(mi, res=24, spp=16, ball=sphere_mesh(mi, 1.0, [0.2, 0.1, 0.0]))
    one, _ = render(mi, scene, "supersample", pass_samples=16)
    split, _ = render(mi, scene, "supersample", pass_samples=3)     # 3+3+3+3+3+1
    assert one.max() > 0.1 and (one.max(axis=2) == 0).any()
    assert np.allclose(split, one, atol=1e-6)


def test10_validation(mods):
    mi, dr = mods
    with pytest.raises(Exception, match="single, supersample, hitreuse, fallback"):
        mi.load_dict({"type": "multisample", "mode": "adaptive"})
    with pytest.raises(Exception, match="radius"):
        mi.load_dict({"type": "multisample", "radius": 7})


@pytest.mark.slow
def test11_from_xml_and_the_command_line(mods, tmp_path):
    """A Mitsuba XML scene with the ``multisample`` integrator and the ``subpixel``
    sampler renders through ``isomitsuba render`` (Mitsuba's cube is a mesh of 12
    large triangles: nearly every sub-ray finds its triangle among the candidates)."""
    mi, dr = mods
    import subprocess
    import sys
    xml = tmp_path / "cube.xml"
    xml.write_text("""<scene version="3.0.0">
  <default name="mode" value="hitreuse"/>
  <integrator type="multisample"><string name="mode" value="$mode"/></integrator>
  <sensor type="perspective"><float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="3,2,4" target="0,0,0" up="0,1,0"/></transform>
    <sampler type="subpixel"><string name="pattern" value="jittered"/></sampler>
    <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
      <rfilter type="box"/><string name="pixel_format" value="rgb"/></film>
  </sensor>
  <emitter type="directional"><vector name="direction" x="-1" y="-2" z="-1.5"/></emitter>
  <shape type="cube"/>
</scene>""")
    images = {}
    for mode in ("supersample", "hitreuse"):
        out = tmp_path / f"{mode}.exr"
        proc = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", str(xml),
                               "-o", str(out), "-D", f"mode={mode}"],
                              capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        images[mode] = np.array(mi.Bitmap(str(out)))
    ref, got = images["supersample"], images["hitreuse"]
    covered = ref.max(axis=2) > 0
    assert covered.sum() > 100
    # The same jittered positions (same seed): equal but where a sub-ray lands in a
    # triangle that no primary ray of the neighbourhood hit (near the cube's corners
    # and face diagonals): measured 3 of ~300 pixels
    differ = np.abs(got - ref).max(axis=2) > 1e-4
    assert differ.sum() <= 0.03 * covered.sum()


@pytest.mark.slow
def test12_benchmark_script_smoke(mods):
    """scripts/bench_multisample.py end to end at 32^2 on one object scene and the brain
    (seconds, a child process), without writing docs; and its projection helper against
    a render."""
    mi, dr = mods
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parent.parent / "scripts" / "bench_multisample.py"
    proc = subprocess.run([sys.executable, str(script), "--res", "32", "--objects", "7",
                           "--runs", "1", "--ref-spp", "16", "--no-doc"],
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    from isomitsuba.objectscene import object_scene
    from isomitsuba.study.scenes import project
    # The centre object (a sphere at the origin) projects to the image centre, and a
    # point 1 unit to the +x side lands right of it at the focal length's pixel scale
    scene = mi.load_dict(object_scene(1, 64, 64))
    x, y = project(mi, scene.sensors()[0], np.array([0.0, 0.0, 0.0]))
    assert abs(x - 32) < 1e-6 and abs(y - 32) < 1e-6
    x, y = project(mi, scene.sensors()[0], np.array([1.0, 0.5, 0.0]))
    assert x > 32 and y < 32
    assert x - 32 == pytest.approx(32 / (12 * np.tan(np.radians(20))), rel=1e-6)


def test13_object_scenes(mods):
    """The study's object scenes: the hexagonal spiral's points are distinct and a unit
    apart from their nearest neighbour, every N up to 61 loads with N meshes, and the
    tiny / small objects are below / about two pixels across at 512^2."""
    mi, dr = mods
    from isomitsuba import objectscene as osc
    p = osc.hex_spiral(61)
    dist = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(61) * 9
    assert np.allclose(dist.min(axis=1), 1.0) and dist.min() > 0.99
    scene = mi.load_dict(osc.object_scene(61, 32, 32))
    assert sum(s.is_mesh() for s in scene.shapes()) == 61
    assert osc.object_kinds(7) == ["sphere", "cube", "torus", "cylinder", "small", "tiny",
                                   "sphere"]
    px = 512 / (2 * osc.CAMERA_DISTANCE * np.tan(np.radians(osc.FOV / 2)))   # per unit
    assert 2 * osc.TINY_RADIUS * px < 1 < 2 * osc.SMALL_RADIUS * px < 2.5
    for bad in (0, 62):
        with pytest.raises(ValueError, match="1..61"):
            osc.object_scene(bad)


def test14_edge_neighbours(mods):
    """Edge adjacency of closed meshes: every triangle has three neighbours, the
    relation is symmetric, and neighbours share exactly two vertices; the UV sphere's
    pole seams (duplicated vertices) are its only border edges."""
    mi, dr = mods
    from isomitsuba.hitreuse import MISS, edge_neighbours
    from isomitsuba.objectscene import cube, torus, uv_sphere
    for v, f in (cube(1.0), torus(1.0, 0.3, 24, 8)):
        e = edge_neighbours(f).reshape(-1, 3)
        assert (e != MISS).all()
        for t in range(len(f)):
            for k in range(3):
                other = int(e[t, k])
                assert t in e[other] and len(set(f[t]) & set(f[other])) == 2
    v, f = uv_sphere(1.0, 12, 6)
    e = edge_neighbours(f).reshape(-1, 3)
    assert (e == MISS).sum() == 2 * 12                   # one seam edge per pole triangle


def test15_edge_candidates_reduce_the_hit_reuse_error(mods):
    """With the triangles across the hit triangles' edges as candidates too, fewer
    sub-rays fall between candidates: hit-reuse's error against supersampling drops.
    Measured: here (96^2, 13 objects, triangles far below a pixel) 0.162 -> 0.121; at
    256^2 with 61 objects 0.186 -> 0.057 against a 64-spp reference."""
    mi, dr = mods
    from isomitsuba.objectscene import object_scene
    scene = mi.load_dict(object_scene(13, 96, 96))
    ref, _ = render(mi, scene, "supersample")
    plain, _ = render(mi, scene, "hitreuse")
    edges, _ = render(mi, scene, "hitreuse", edges=True)
    rmse = lambda a: float(np.sqrt(np.mean((a - ref) ** 2)))  # noqa: E731
    assert rmse(edges) < 0.85 * rmse(plain)
