"""Scenes of the study: the BrainSmall placement, camera and light shared by the
benchmarks, the reports and the tests, and camera helpers.

Conventions: volume tensors (Z, Y, X); points and node indices (X, Y, Z); grid space puts
node (i, j, k) at (i, j, k); world space is Mitsuba's, z up. A perspective sensor looks
down its local +z, its local +x is the image's left and +y the image's top.

``scenes/brain.xml`` places the head the same way, written as XML transforms (translate,
scale, rotate x -90, rotate z 90) for people to read and edit; :data:`BRAIN_TO_WORLD` is
the exact signed permutation that it is, without the ~1e-17 cos(90 deg) residues of the
rotations, so that benchmarks and the float64 reference see exact numbers. Two spellings
of one placement, on purpose (``tests/test_architecture.py`` checks that they agree).
The camera and lights differ: brain.xml is a display scene (a wider 3/4 view, a fill
light), :data:`CAMERA` the benchmarks' closer view.
"""

from __future__ import annotations

import numpy as np

# ------------------------------------------------------------------ BrainSmall ----------

SCALE = 0.015748                     # world units per cell (2 units / 127 cells)
# Grid (X, Y, Z) -> world: x_w = -s (z - 41.5), y_w = s (x - 63.5), z_w = -s (y - 63.5)
BRAIN_TO_WORLD = np.array([[0.0, 0.0, -SCALE, 41.5 * SCALE],
                           [SCALE, 0.0, 0.0, -63.5 * SCALE],
                           [0.0, -SCALE, 0.0, 63.5 * SCALE],
                           [0.0, 0.0, 0.0, 1.0]])
CAMERA = dict(origin=[1.6, -4.0, 1.2], target=[0.1, -0.1, 0.1], up=[0.0, 0.0, 1.0], fov=24.0)
LIGHT = dict(position=[-2.0, -3.0, 3.0], intensity=30.0)
FILL_DIRECTION = [0.5, 1.0, -0.5]    # only brain.xml has this weak fill light
REFLECTANCE = [0.8, 0.6, 0.5]
PHONG = dict(ambient=0.1, specular=0.3, exponent=32.0)


def transform4f(mi, m):
    """A ``mi.ScalarTransform4f`` of the 4 x 4 array ``m`` (rounded to float32)."""
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float32))


def bsdf_dict() -> dict:
    """The study's diffuse BSDF (reflectance :data:`REFLECTANCE`)."""
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": REFLECTANCE}}


def scene_dict(mi, res: int, shadows: bool = False, camera: dict = CAMERA,
               light: dict = LIGHT) -> dict:
    """Camera (``res`` x ``res``, 1 spp, box filter), point light and ``isodirect`` Phong
    integrator of the study, without shapes (added per experiment)."""
    to_world = mi.ScalarTransform4f().look_at(origin=camera["origin"], target=camera["target"],
                                              up=camera["up"])
    return {
        "type": "scene",
        "integrator": {"type": "isodirect", "shading": "phong", "shadows": shadows, **PHONG},
        "sensor": {"type": "perspective", "fov": camera["fov"], "to_world": to_world,
                   "sampler": {"type": "independent", "sample_count": 1},
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}}},
        "light": {"type": "point", "position": light["position"],
                  "intensity": {"type": "rgb", "value": light["intensity"]}},
    }


def brain_shape(mi, **props) -> dict:
    """The ``isosurface`` dict of BrainSmall at :data:`BRAIN_TO_WORLD` with the study's
    BSDF; ``props`` are further shape parameters (``iso``, ``method``, ...)."""
    from ..data import brainsmall_path
    return {"type": "isosurface", "filename": brainsmall_path(),
            "to_world": transform4f(mi, BRAIN_TO_WORLD), "bsdf": bsdf_dict(), **props}


# ------------------------------------------------------------------ Cameras -------------


def project(mi, sensor, point):
    """Pixel ``(x, y)`` (continuous, origin at the top left corner) of the world
    ``point`` for a perspective ``sensor``."""
    params = mi.traverse(sensor)
    to_world = np.array(params["to_world"].matrix)[..., 0]
    q = np.linalg.inv(to_world) @ np.append(point, 1.0)
    w, h = (int(v) for v in sensor.film().size())
    tan = np.tan(np.radians(float(params["x_fov"][0])) / 2)
    x = w / 2 - w / 2 * (q[0] / q[2]) / tan
    y = h / 2 - w / 2 * (q[1] / q[2]) / tan
    return x, y


def pixel_rays(mi, dr, sensor, res: int):
    """Camera rays of ``sensor`` through the centres of ``res`` x ``res`` pixels, row-major
    (the order of ``mi.render``), evaluated."""
    idx = dr.arange(mi.UInt32, res * res)
    pos = mi.Point2f((mi.Float(idx % res) + 0.5) / res, (mi.Float(idx // res) + 0.5) / res)
    rays, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    dr.eval(rays)
    return rays
