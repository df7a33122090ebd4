"""The study's object scenes: N triangle meshes in front of a fixed camera.

``object_scene(n)`` returns a Mitsuba scene dict of ``n`` native meshes (``n`` in
1 ... 61; the study used 1, 7, 13, 19, 25, 31, 61) laid out on a hexagonal spiral
in the plane z = 0, centre first, seen by a perspective camera on the +z axis. The
kinds cycle through large UV spheres, cubes, tori, cylinders, small spheres and tiny
spheres; the tiny ones (radius :data:`TINY_RADIUS`, ~0.6 pixels across at 512^2) and
the small ones (~1.8 pixels) fall between primary rays. Lights: one directional and
one point light (local illumination, no environment), black background.

Positions are deterministic; :func:`object_kinds` names the kind of each object in
scene order, so that a benchmark can count the small objects a mode loses.
"""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np

MAX_OBJECTS = 61                       # the study's largest scene (1 + 6 + 12 + ... + 24)
SPACING = 0.9                          # between neighbours on the spiral (world units)
FOV = 40.0                             # degrees, the camera's x field of view
CAMERA_DISTANCE = 12.0
TINY_RADIUS = 0.005                    # ~0.6 px across at 512^2
SMALL_RADIUS = 0.015                   # ~1.8 px across
KINDS = ("sphere", "cube", "torus", "cylinder", "small", "tiny")


def hex_spiral(n: int) -> np.ndarray:
    """The first ``n`` points of a hexagonal spiral (centre, then ring after ring),
    unit spacing, as an (n, 2) array."""
    points = [(0.0, 0.0)]
    axes = [(math.cos(math.pi / 3 * k), math.sin(math.pi / 3 * k)) for k in range(6)]
    ring = 1
    while len(points) < n:
        for side in range(6):
            corner = np.multiply(axes[side], ring)
            step = np.array(axes[(side + 2) % 6])
            for i in range(ring):
                points.append(tuple(corner + i * step))
        ring += 1
    return np.array(points[:n])


def object_kinds(n: int) -> list[str]:
    """Kind of each of the ``n`` objects, in scene order (the centre is a sphere)."""
    return [KINDS[i % len(KINDS)] for i in range(n)]


def _grid_surface(fn, nu, nv, wrap_v):
    """Vertices and faces of a parametric surface sampled on nu x nv (u periodic)."""
    rows = nv + (0 if wrap_v else 1)
    u = np.arange(nu) / nu
    v = np.arange(rows) / nv
    uu, vv = np.meshgrid(u, v)
    verts = fn(uu.ravel(), vv.ravel())
    faces = []
    for j in range(nv):
        for i in range(nu):
            a, b = j * nu + i, j * nu + (i + 1) % nu
            c, d = ((j + 1) % rows) * nu + i, ((j + 1) % rows) * nu + (i + 1) % nu
            faces += [(a, b, d), (a, d, c)]
    return verts, np.array(faces)


def uv_sphere(radius, nu=48, nv=24):
    """A UV sphere (poles included as rings of coincident vertices)."""
    def fn(u, v):
        phi, theta = 2 * math.pi * u, math.pi * v
        return radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                  np.cos(theta)], axis=1)
    return _grid_surface(fn, nu, nv, wrap_v=False)


def torus(major, minor, nu=48, nv=16):
    def fn(u, v):
        phi, psi = 2 * math.pi * u, 2 * math.pi * v
        r = major + minor * np.cos(psi)
        return np.stack([r * np.cos(phi), r * np.sin(phi), minor * np.sin(psi)], axis=1)
    return _grid_surface(fn, nu, nv, wrap_v=True)


def cylinder(radius, height, nu=32):
    """A closed cylinder along z."""
    angles = 2 * math.pi * np.arange(nu) / nu
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    verts = np.concatenate([np.c_[ring, np.full(nu, -height / 2)],
                            np.c_[ring, np.full(nu, height / 2)],
                            [[0, 0, -height / 2], [0, 0, height / 2]]])
    faces = []
    for i in range(nu):
        j = (i + 1) % nu
        faces += [(i, j, nu + j), (i, nu + j, nu + i),
                  (2 * nu, j, i), (2 * nu + 1, nu + i, nu + j)]
    return verts, np.array(faces)


def cube(half):
    corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)],
                       dtype=np.float64) * half
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2),
             (1, 3, 7, 5)]
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    return corners, np.array(faces)


def _rotation(seed):
    """A fixed pseudo-random rotation, so that the objects do not all face the camera."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def object_geometry(kind: str):
    """Vertices (object space, centred) and faces of one object of ``kind``."""
    if kind == "sphere":
        return uv_sphere(0.38)
    if kind == "cube":
        return cube(0.26)
    if kind == "torus":
        return torus(0.28, 0.09)
    if kind == "cylinder":
        return cylinder(0.2, 0.5)
    if kind == "small":
        return uv_sphere(SMALL_RADIUS, 12, 6)
    if kind == "tiny":
        return uv_sphere(TINY_RADIUS, 8, 4)
    raise ValueError(f"unknown object kind {kind!r}; valid kinds: {', '.join(KINDS)}")


def object_scene(n: int, width: int = 512, height: int = 512, spp: int = 9,
                 pattern: str = "regular", integrator: dict | None = None) -> dict:
    """The scene dict of ``n`` objects (see module doc), with a ``subpixel`` sampler of
    ``spp`` samples in ``pattern`` and ``integrator`` (default ``multisample``)."""
    if not 1 <= n <= MAX_OBJECTS:
        raise ValueError(f"object_scene: n must be in 1..{MAX_OBJECTS}, got {n}")
    scene = {
        "type": "scene",
        "integrator": integrator or {"type": "multisample"},
        "sensor": {
            "type": "perspective", "fov": FOV, "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(
                origin=[0, 0, CAMERA_DISTANCE], target=[0, 0, 0], up=[0, 1, 0]),
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "subpixel", "pattern": pattern, "sample_count": spp},
        },
        "sun": {"type": "directional", "direction": [-0.4, -0.5, -1.0],
                "irradiance": {"type": "rgb", "value": 2.0}},
        "lamp": {"type": "point", "position": [3.0, 4.0, 6.0],
                 "intensity": {"type": "rgb", "value": 30.0}},
    }
    centres = hex_spiral(n) * SPACING
    for i, (kind, (x, y)) in enumerate(zip(object_kinds(n), centres)):
        verts, faces = object_geometry(kind)
        # Small objects sit off-centre in their slot, so they are not on a pixel centre
        jitter = np.array([0.17, -0.11, 0.0]) if kind in ("small", "tiny") else 0
        verts = verts @ _rotation(i).T + np.array([x, y, 0.15 * math.sin(i)]) + jitter
        hue = (0.61803398875 * i) % 1.0
        colour = [0.25 + 0.6 * abs(math.sin(math.pi * (hue + k / 3))) for k in range(3)]
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": "diffuse",
                                      "reflectance": {"type": "rgb", "value": colour}})
        mesh = mi.Mesh(f"object_{i:02d}", len(verts), len(faces), props)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(np.asarray(verts, np.float32).ravel())
        params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
        params.update()
        scene[f"object_{i:02d}"] = mesh
    return scene
