"""Outputs pinned to closed forms: every ``isoaov`` channel on planes and spheres, and
``isodirect``'s Phong and ``bsdf`` shading of a plane and a sphere under a point and a
directional light (cosine, 1/r^2 falloff, specular lobe, two-sided shading, shadows).

The integrators are called on rays chosen here (``integrator.sample``), so every ray's
expected value is computed from its own origin and direction.

Fields (grid space, node (i, j, k) = data[k, j, i] at the point (i, j, k)):

- plane: ``f = x`` on 12^3 nodes, iso 5.3: the plane x = 5.3, exactly (trilinear
  interpolation reproduces linear fields), normal -x (towards lower values);
- sphere: ``f = -(x^2 + y^2 + z^2)`` about the grid centre (higher inside, so normals
  face out), iso -R^2. Its trilinear interpolant is minus the sum of the per-axis
  linear interpolants of x^2, y^2, z^2, which lie above the parabolas by ``u (1 - u)``
  (u: the offset in the cell), at most 3/4 in all: the surface lies *inside* the
  sphere, at a radius in ``[sqrt(R^2 - 3/4), R]`` (biased inwards), and its normal is
  along ``(2 floor(x) + 1, ...)`` (about the centre), within 1 per component of the
  sphere's ``2 p``.

World placement: ``to_world = translate(-0.55) scale(0.1)`` (the 12^3-node grid spans
[-0.55, 0.55]^3), so 1 cell = 0.1 world units.
"""

import numpy as np
import pytest

N = 12
SCALE = 0.1
SHIFT = -0.55
PLANE_ISO = 5.3
PLANE_X = SHIFT + SCALE * PLANE_ISO          # world x of the plane: -0.02
RADIUS = 4.6                                 # sphere, grid units
CENTRE = (N - 1) / 2                         # grid centre 5.5
# marmitt's depth error on rays a few tens of cells long: <= 2e-5 cells
# (docs/robustness.md); in world units at 0.1 per cell, plus float32 rounding of t ~ 3
DEPTH_TOL = 2e-5 * SCALE + 3 * 2.0 ** -23 * 4


def place(mi, shift=(SHIFT,) * 3, scale=SCALE):
    return mi.ScalarTransform4f().translate(list(shift)).scale(scale)


def plane_data():
    return np.broadcast_to(np.arange(N, dtype=np.float32), (N, N, N)).copy()


def sphere_data():
    g = (np.arange(N) - CENTRE) ** 2
    return -(g[:, None, None] + g[None, :, None] + g[None, None, :]).astype(np.float32)


def rays_at(mi, origin, targets):
    """Unit rays from ``origin`` (3,) to ``targets`` (M, 3): (mi ray, o (M, 3), d (M, 3))
    in float64 of the float32 values the renderer gets."""
    o = np.broadcast_to(np.asarray(origin, np.float64), targets.shape)
    d = targets - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o32.T), mi.Vector3f(d32.T))
    return ray, o32.astype(np.float64), d32.astype(np.float64)


def sample(mi, scene, ray):
    """(rgb (M, 3), valid (M,), aovs (K, M)) of the scene's integrator on ``ray``."""
    n = dr_width(ray)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, n)
    rgb, valid, aovs = scene.integrator().sample(scene, sampler, ray)
    rgb = np.array(rgb, np.float64).reshape(3, -1).T              # (M, 3), or (1, 3): 0
    rgb = np.broadcast_to(rgb, (n, 3))
    return rgb, np.array(valid, bool), np.array([np.array(a, np.float64) for a in aovs])


def dr_width(ray):
    import drjit
    return drjit.width(ray.o)


# ----------------------------------------------------------------- isoaov

AOVS = "dd:depth,pp:position,nn:normal,id:iso,cc:cell,st:steps"


@pytest.fixture(scope="module")
def aov_scene(mi):
    """Two plane iso-surfaces one behind the other (A: 12^3 nodes at 0.1 per cell, B:
    the same field 0.2 per cell, shifted to x in [0.6, 2.8] and twice as tall, so rays
    above A reach it), and a native sphere off to the side; traversal 'dda'."""
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "isoaov", "aovs": AOVS},
        "a": {"type": "isosurface", "data": mi.TensorXf(plane_data()), "iso": PLANE_ISO,
              "traversal": "dda", "to_world": place(mi)},
        "b": {"type": "isosurface", "data": mi.TensorXf(plane_data()), "iso": PLANE_ISO,
              "traversal": "dda", "to_world": place(mi, (0.6, -1.1, -1.1), 0.2)},
        "s": {"type": "sphere", "center": [0, 0, 3], "radius": 0.5},
    })


def plane_walk(o, d, t_hit, entry_x):
    """Closed-form DDA iterations (traversal 'dda') from the clipped entry at grid
    x = ``entry_x`` to the hit: 1 + the cell faces crossed on the way (rays in grid
    space, d.x > 0, no ties)."""
    s_entry = (entry_x - o[:, 0]) / d[:, 0]
    p_in = o + s_entry[:, None] * d
    p_hit = o + t_hit[:, None] * d
    return 1 + np.abs(np.floor(p_hit) - np.floor(p_in)).sum(axis=1)


def test01_aov_channels_on_planes(mi, aov_scene):
    """Plane x = -0.02 (A) and x = 0.6 + 0.2 * 5.3 = 1.66 (B), rays from (-3, 0, 0) and,
    for B only, from (-3, 1.2, 0):
    depth = (x_plane - o.x) / d.x within marmitt's 2e-5 cells; position = o + t d with
    x on the plane; normal exactly (-1, 0, 0); iso id 1 / 2 by the scene's shape order, 0 on the
    native sphere and on misses; cell = the node index of (5, floor y, floor z) in the
    hit grid, -1 off iso-surfaces; steps = the closed-form DDA walk of each plane,
    summed over both (rays that hit A walk B too: the channel counts every
    iso-surface's traversal)."""
    rng = np.random.default_rng(1)
    m = 400
    on_a = np.stack([np.full(m, PLANE_X), rng.uniform(-0.5, 0.5, m), rng.uniform(-0.5, 0.5, m)], 1)
    above_a = np.stack([np.full(m, 1.66), rng.uniform(0.65, 1.0, m), rng.uniform(-1, 1, m)], 1)
    native = np.stack([np.full(50, 0.0), rng.uniform(-0.2, 0.2, 50), rng.uniform(2.8, 3.2, 50)], 1)
    miss = np.stack([np.full(50, 0.0), rng.uniform(3, 4, 50), rng.uniform(-1, 1, 50)], 1)
    ray, o, d = rays_at(mi, (-3.0, 0.0, 0.0), np.concatenate([on_a, native, miss]))
    ray_b, o_b, d_b = rays_at(mi, (-3.0, 1.2, 0.0), above_a)      # y > 0.7: past A's box
    _, valid, aov = sample(mi, aov_scene, ray)
    _, valid_b, aov_b = sample(mi, aov_scene, ray_b)
    # One array, rays in the order on_a, above_a, native, miss
    join = lambda x, y: np.concatenate([x[..., :m], y, x[..., m:]], axis=-1)
    valid, aov = join(valid, valid_b), join(aov, aov_b)
    o, d = join(o.T, o_b.T).T, join(d.T, d_b.T).T
    depth, pos, nrm, which, cell, steps = aov[0], aov[1:4].T, aov[4:7].T, aov[7], aov[8], aov[9]
    a, b = slice(0, m), slice(m, 2 * m)
    nat, off = slice(2 * m, 2 * m + 50), slice(2 * m + 50, None)

    # ---- Which surface, and the miss / native values
    # Ids number the iso-surfaces in the scene's shape order (the loader's, not the dict's)
    order = [sh.id() for sh in aov_scene.shapes() if hasattr(sh, "isosurface")]
    id_a, id_b = order.index("a") + 1, order.index("b") + 1
    assert (which[a] == id_a).all() and (which[b] == id_b).all()
    assert (which[nat] == 0).all() and (which[off] == 0).all()
    assert valid[: 2 * m + 50].all() and not valid[off].any()
    assert (depth[off] == 0).all() and (pos[off] == 0).all() and (nrm[off] == 0).all()
    assert (cell[nat] == -1).all() and (cell[off] == -1).all()

    # ---- Depth and position
    for part, x_plane in ((a, PLANE_X), (b, 0.6 + 0.2 * PLANE_ISO)):
        t = (x_plane - o[part, 0]) / d[part, 0]
        tol = DEPTH_TOL * (2 if x_plane > 1 else 1)
        assert np.abs(depth[part] - t).max() <= tol
        assert np.abs(pos[part] - (o[part] + t[:, None] * d[part])).max() <= 2 * tol
        assert np.abs(pos[part, 0] - x_plane).max() <= 2 * tol * d[part, 0].max()
    # The native sphere's depth: the nearer root of |o + t d - c| = 0.5
    oc = o[nat] - [0, 0, 3]
    bq = (oc * d[nat]).sum(1)
    t_s = -bq - np.sqrt(bq ** 2 - ((oc ** 2).sum(1) - 0.25))
    assert np.abs(depth[nat] - t_s).max() < 1e-5

    # ---- Normals: exactly -x on both planes; the sphere's outward normal
    assert (nrm[a] == [-1, 0, 0]).all() and (nrm[b] == [-1, 0, 0]).all()
    p_s = o[nat] + t_s[:, None] * d[nat]
    assert np.abs(nrm[nat] - (p_s - [0, 0, 3]) / 0.5).max() < 1e-4

    # ---- Cells: node index of the hit cell in its own grid
    for part, shift, scale in ((a, SHIFT, SCALE), (b, np.array([0.6, -1.1, -1.1]), 0.2)):
        g = (pos[part] - shift) / scale
        idx = np.floor(g).astype(int)
        idx[:, 0] = 5
        assert np.array_equal(cell[part], idx[:, 0] + N * (idx[:, 1] + N * idx[:, 2]))

    # ---- Steps: both planes' walks, in their grids (rays through A continue to B)
    def walk(part, shift, scale, entry_x=4.0):
        og, dg = (o[part] - shift) / scale, d[part] / scale
        dg_unit = dg / np.linalg.norm(dg, axis=1, keepdims=True)
        s_hit = (PLANE_ISO - og[:, 0]) / dg_unit[:, 0]
        return plane_walk(og, dg_unit, s_hit, entry_x)
    # Both grids' occupied 2^3-brick box spans x in [4, 6]: the walk starts at x = 4
    expected = walk(a, SHIFT, SCALE) + walk(a, np.array([0.6, -1.1, -1.1]), 0.2)
    assert np.array_equal(steps[a], expected)
    # Rays above A miss A's box entirely (0 steps) and walk B only
    assert np.array_equal(steps[b], walk(b, np.array([0.6, -1.1, -1.1]), 0.2))
    assert (steps[off] == 0).all()


def test01b_steps_of_axis_rays_entering_on_a_cell_face(mi):
    """Rays along -x and +x on plane A's grid with the identity placement (grid = world),
    x = 5.3, from x = 11.5 and x = -2.5 (exact in float32): both enter the occupied
    bricks' box (x in [4, 6]) exactly on a cell face. Going -x the walk starts in the
    cell below the face, cell 5, and hits at once: 1 step; going +x it starts in cell 4,
    then cell 5: 2 steps. Depth 11.5 - 5.3 and 5.3 + 2.5."""
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "isoaov", "aovs": AOVS},
                          "a": {"type": "isosurface", "data": mi.TensorXf(plane_data()),
                                "iso": PLANE_ISO, "traversal": "dda"}})
    rng = np.random.default_rng(5)
    yz = rng.uniform(0.5, 10.5, (2, 200)).astype(np.float32)
    for x0, dx, steps, depth in ((11.5, -1.0, 1, 11.5 - PLANE_ISO), (-2.5, 1.0, 2, PLANE_ISO + 2.5)):
        ray = mi.Ray3f(mi.Point3f(np.full(200, x0, np.float32), yz[0], yz[1]),
                       mi.Vector3f(dx, 0, 0))
        _, valid, aov = sample(mi, scene, ray)
        assert valid.all()
        assert (aov[9] == steps).all(), (x0, np.unique(aov[9]))
        assert np.abs(aov[0] - depth).max() <= 1e-5


def test02_aov_channels_on_a_sphere(mi):
    """Sphere -|p - c|^2 = -R^2 (R = 4.6 cells, c = grid centre, world centre 0),
    rays from (0.2, -3, 0.1) at it: the hit point's radius lies in
    [sqrt(R^2 - 3/4), R] (the interpolant's inward bias, module doc), plus marmitt's
    2e-5 cells; depth is the distance to that point along the ray; the normal is the
    normalised (2 floor(x) + 1, ...) (minus the interpolant's gradient at the hit: exact),
    within asin(sqrt 3 / 2r) of the radial direction; iso id 1; cell = floor of the
    hit point; a ray that misses the sphere reports zeros and cell -1."""
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "isoaov", "aovs": AOVS},
        "s": {"type": "isosurface", "data": mi.TensorXf(sphere_data()), "iso": -RADIUS ** 2,
              "to_world": place(mi)},
    })
    rng = np.random.default_rng(2)
    u = rng.normal(size=(600, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    targets = 0.44 * u * rng.uniform(0, 1, (600, 1)) ** (1 / 3)     # inside the sphere
    targets = np.concatenate([targets, [[0.5, 0.0, 0.5]]])          # outside: a miss
    ray, o, d = rays_at(mi, (0.2, -3.0, 0.1), targets)
    _, valid, aov = sample(mi, scene, ray)
    depth, pos, nrm, which, cell = aov[0], aov[1:4].T, aov[4:7].T, aov[7], aov[8]
    hit = slice(0, 600)
    assert valid[hit].all() and not valid[600]
    assert which[600] == 0 and cell[600] == -1 and depth[600] == 0 and (nrm[600] == 0).all()

    p = o[hit] + depth[hit, None] * d[hit]                        # depth along the ray
    assert np.abs(p - pos[hit]).max() < 1e-5
    g = (pos[hit] - SHIFT) / SCALE - CENTRE                         # grid, about the centre
    r = np.linalg.norm(g, axis=1)
    assert r.max() <= RADIUS + 2e-5
    assert r.min() >= np.sqrt(RADIUS ** 2 - 0.75) - 2e-5
    # The interpolant's exact gradient in the hit cell, and the radial bound
    gp = (pos[hit] - SHIFT) / SCALE
    grad = 2 * (np.floor(gp) - CENTRE) + 1                        # of -f: outwards
    n_exact = grad / np.linalg.norm(grad, axis=1, keepdims=True)
    assert np.abs(nrm[hit] - n_exact).max() < 1e-5
    cos_radial = (nrm[hit] * g).sum(1) / r
    assert (cos_radial >= np.cos(np.arcsin(np.sqrt(3) / (2 * r)))).all()
    assert (which[hit] == 1).all()
    idx = np.floor(gp).astype(int)
    assert np.array_equal(cell[hit], idx[:, 0] + N * (idx[:, 1] + N * idx[:, 2]))


# ----------------------------------------------------------------- isodirect

RHO = 0.6           # diffuse reflectance
AMBIENT, SPECULAR, EXPONENT = 0.1, 0.3, 8.0
POINT = np.array([-1.0, 0.3, 0.5])
POINT_I = 2.0
DIRECTION = np.array([1.0, -0.4, -0.3]) / np.linalg.norm([1.0, -0.4, -0.3])  # light travels
DIRECTIONAL_E = 1.5
SPHERE_POINT = (-1.0, -2.0, 1.0)
OCCLUDER, OCCLUDER_R = np.array([-0.5, 0.15, 0.25]), 0.08


def direct_scene(mi, shading, lights, field="plane", occluder=False, point=POINT):
    scene = {"type": "scene",
             "integrator": {"type": "isodirect", "shading": shading, "ambient": AMBIENT,
                            "specular": SPECULAR, "exponent": EXPONENT},
             "iso": {"type": "isosurface", "iso": PLANE_ISO if field == "plane" else -RADIUS ** 2,
                     "data": mi.TensorXf(plane_data() if field == "plane" else sphere_data()),
                     "to_world": place(mi),
                     "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                                 "value": [RHO] * 3}}}}
    if "point" in lights:
        scene["point"] = {"type": "point", "position": list(point),
                          "intensity": {"type": "rgb", "value": [POINT_I] * 3}}
    if "directional" in lights:
        scene["sun"] = {"type": "directional", "direction": DIRECTION.tolist(),
                        "irradiance": {"type": "rgb", "value": [DIRECTIONAL_E] * 3}}
    if occluder:
        scene["ball"] = {"type": "sphere", "center": OCCLUDER.tolist(), "radius": OCCLUDER_R,
                         "bsdf": {"type": "diffuse"}}
    return mi.load_dict(scene)


def lights_at(p, lights, point=POINT):
    """Per light: (unit direction to it (M, 3), radiance factor (M,): I / r^2 or E,
    distance (M,): inf for the directional one)."""
    out = []
    if "point" in lights:
        v = np.asarray(point) - p
        r = np.linalg.norm(v, axis=1)
        out.append((v / r[:, None], POINT_I / r ** 2, r))
    if "directional" in lights:
        out.append((np.broadcast_to(-DIRECTION, p.shape), np.full(len(p), DIRECTIONAL_E),
                    np.full(len(p), np.inf)))
    return out


def blocked(p, l, dist):
    """Whether the segment from p along l (length dist) passes through the occluder,
    and whether it passes within 2e-3 of its silhouette (excluded: rounding)."""
    oc = OCCLUDER - p
    s = np.clip((oc * l).sum(1), 0, dist)
    miss = np.linalg.norm(oc - s[:, None] * l, axis=1) - OCCLUDER_R
    return miss < 0, np.abs(miss) < 2e-3


def phong(p, n, view, lights, occluded=None, point=POINT):
    """The module's Phong model, two-sided: ambient * rho + sum over visible lights
    with cos > 0 of light * (rho cos + specular * max(r . v, 0)^exponent)."""
    n = np.where(((n * view).sum(1) < 0)[:, None], -n, n)
    out = np.full(len(p), AMBIENT * RHO)
    for k, (l, light, dist) in enumerate(lights_at(p, lights, point)):
        cos = (n * l).sum(1)
        refl = 2 * cos[:, None] * n - l
        spec = np.maximum((refl * view).sum(1), 0) ** EXPONENT
        lit = cos > 0
        if occluded is not None:
            lit &= ~occluded[k]
        out += np.where(lit, light * (RHO * cos + SPECULAR * spec), 0)
    return out


def plane_rays(mi, origin, m=600, seed=3):
    rng = np.random.default_rng(seed)
    targets = np.stack([np.full(m, PLANE_X), rng.uniform(-0.5, 0.5, m),
                        rng.uniform(-0.5, 0.5, m)], 1)
    ray, o, d = rays_at(mi, origin, targets)
    t = (PLANE_X - o[:, 0]) / d[:, 0]
    return ray, o + t[:, None] * d, d


@pytest.mark.parametrize("lights", [("point",), ("directional",), ("point", "directional")])
def test03_phong_on_a_plane(mi, lights):
    """Plane x = -0.02, normal -x, viewed from (-3, 0.1, -0.2): the radiance is the
    closed-form Phong sum at the exact hit point (module doc), to 1e-4 relative (the
    hit point is off by <= 2e-6 world units). The point light at (-1, 0.3, 0.5) gives a
    1/r^2 falloff and, at the mirror point of the camera, a specular lobe; the
    directional light comes in at cos 0.85 (constant on the plane; its highlight is out
    of view). Under the point light the radiance spans > 2x."""
    scene = direct_scene(mi, "phong", lights)
    ray, p, d = plane_rays(mi, (-3.0, 0.1, -0.2))
    rgb, valid, _ = sample(mi, scene, ray)
    expected = phong(p, np.tile([-1.0, 0, 0], (len(p), 1)), -d, lights)
    assert valid.all()
    assert np.allclose(rgb, expected[:, None], rtol=1e-4, atol=1e-6)
    if "point" in lights:          # falloff and cosine vary; the highlight is in view
        assert expected.max() > 2 * expected.min()
        l, light, _ = lights_at(p, ("point",))[0]
        refl = 2 * (-l[:, 0])[:, None] * [-1.0, 0, 0] - l
        assert (light * SPECULAR * np.maximum((refl * -d).sum(1), 0) ** EXPONENT).max() > 0.1


def test04_phong_is_two_sided_and_unlit_from_behind(mi):
    """The same plane seen from behind (camera at x = +3): Phong flips the normal to +x,
    towards the viewer; both lights lie on the -x side, so only the ambient term is
    left: exactly 0.1 * 0.6."""
    scene = direct_scene(mi, "phong", ("point", "directional"))
    ray, p, d = plane_rays(mi, (3.0, 0.1, -0.2))
    rgb, valid, _ = sample(mi, scene, ray)
    assert valid.all()
    assert np.allclose(rgb, AMBIENT * RHO, rtol=1e-6)


def test05_phong_shadows(mi):
    """A native sphere (radius 0.08) between the plane and the point light: hit points
    whose segment to the light passes through it get only the ambient term and the
    directional light's share; the others the full sum (points within 2e-3 of the
    shadow's edge are left out). Some hundred points lie in the shadow."""
    lights = ("point", "directional")
    scene = direct_scene(mi, "phong", lights, occluder=True)
    ray, p, d = plane_rays(mi, (-3.0, 0.1, -0.2), m=3000)
    rgb, valid, _ = sample(mi, scene, ray)
    (l, _, dist), (l2, _, dist2) = lights_at(p, lights)
    shade, edge = blocked(p, l, dist)
    shade2, edge2 = blocked(p, l2, np.full(len(p), 100.0))
    # Camera rays that hit the ball itself are not plane points
    oc = OCCLUDER - ray_origin(ray)
    view_blocked, _ = blocked(ray_origin(ray), d, np.linalg.norm(p - ray_origin(ray), axis=1))
    keep = ~edge & ~edge2 & ~view_blocked
    expected = phong(p, np.tile([-1.0, 0, 0], (len(p), 1)), -d, lights, [shade, shade2])
    assert shade[keep].sum() > 100
    assert np.allclose(rgb[keep], expected[keep, None], rtol=1e-4, atol=1e-6)


def ray_origin(ray):
    return np.array(ray.o, np.float64).T


@pytest.mark.parametrize("lights", [("point",), ("directional",)])
def test06_bsdf_shading_on_a_plane(mi, lights):
    """``shading = bsdf`` under one light (sampled with probability 1, a delta light:
    no noise): the diffuse BSDF's rho / pi * cos times the light's I / r^2 or E, to
    1e-4 relative."""
    scene = direct_scene(mi, "bsdf", lights)
    ray, p, d = plane_rays(mi, (-3.0, 0.1, -0.2))
    rgb, valid, _ = sample(mi, scene, ray)
    l, light, _ = lights_at(p, lights)[0]
    expected = RHO / np.pi * np.maximum(-l[:, 0], 0) * light
    assert valid.all() and expected.min() > 0
    assert np.allclose(rgb, expected[:, None], rtol=1e-4, atol=1e-7)


def test07_bsdf_shading_shadow(mi):
    """``shading = bsdf`` with the occluder: 0 in its shadow, rho / pi cos I / r^2 out
    of it."""
    scene = direct_scene(mi, "bsdf", ("point",), occluder=True)
    ray, p, d = plane_rays(mi, (-3.0, 0.1, -0.2), m=3000)
    rgb, valid, _ = sample(mi, scene, ray)
    l, light, dist = lights_at(p, ("point",))[0]
    shade, edge = blocked(p, l, dist)
    view_blocked, _ = blocked(ray_origin(ray), d, np.linalg.norm(p - ray_origin(ray), axis=1))
    keep = ~edge & ~view_blocked
    expected = np.where(shade, 0, RHO / np.pi * -l[:, 0] * light)
    assert shade[keep].sum() > 100
    assert np.allclose(rgb[keep], expected[keep, None], rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("shading", ["phong", "bsdf"])
def test08_sphere_shading(mi, shading):
    """The sphere (R = 4.6 cells) under a point light at (-1, -2, 1), seen from
    (0.2, -3, 0.1): the
    radiance is the closed form at each hit's own point and normal (``isoaov``'s
    position and normal, pinned to the sphere by test02), to 1e-4 relative; the lit
    side has cos from 0 to 1, so the cosine, the falloff and the highlight all vary."""
    scene = direct_scene(mi, shading, ("point",), field="sphere", point=SPHERE_POINT)
    aov = mi.load_dict({"type": "scene", "integrator": {"type": "isoaov",
                                                         "aovs": "pp:position,nn:normal"},
                        "iso": {"type": "isosurface", "iso": -RADIUS ** 2,
                                "data": mi.TensorXf(sphere_data()), "to_world": place(mi)}})
    rng = np.random.default_rng(4)
    u = rng.normal(size=(800, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ray, o, d = rays_at(mi, (0.2, -3.0, 0.1), 0.44 * u * rng.uniform(0, 1, (800, 1)))
    rgb, valid, _ = sample(mi, scene, ray)
    _, _, geo = sample(mi, aov, ray)
    p, n = geo[0:3].T, geo[3:6].T
    assert valid.all()
    l, light, _ = lights_at(p, ("point",), SPHERE_POINT)[0]
    if shading == "phong":
        expected = phong(p, n, -d, ("point",), point=SPHERE_POINT)
    else:
        expected = RHO / np.pi * np.maximum((n * l).sum(1), 0) * light
    cos = (n * l).sum(1)
    assert (cos > 0.9).any() and (cos < 0).any()      # lit and unlit sides in view
    # Grazing light (|cos| < 1e-3) is left out: the shadow ray's start decides there
    keep = np.abs(cos) > 1e-3
    assert np.allclose(rgb[keep], expected[keep, None], rtol=1e-4, atol=1e-6)
