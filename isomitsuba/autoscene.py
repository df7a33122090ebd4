"""A scene around a volume: camera framing its iso-surface, named views, a light rig.

:func:`volume_scene` turns a volume file (or a :class:`Volume`) into a Mitsuba scene
dict that ``mi.load_dict`` renders and :func:`isomitsuba.scenexml.to_xml` saves
(``isomitsuba render VOLUME --iso V -o out.exr``).

Frames and units. The volume is placed by its own geometry (``Volume.grid_to_object``,
no ``to_world``): files with an anatomical frame (NIfTI, DICOM, NRRD patient spaces)
sit in **RAS+ millimetres** (x to the patient's right, y anterior, z superior), other
files in their own units with x, y, z read the same way. The views look at the centre
of the iso-surface's occupied box (the box of the min-max bricks that hold the
surface, as the shape clips rays to it) from

=========  ==============================  ==============
view       camera on the side of           image up
=========  ==============================  ==============
front      +y (anterior: facing the face)  +z (superior)
back       -y (posterior)                  +z
left       -x (the patient's left)         +z
right      +x (the patient's right)        +z
top        +z (superior, looking down)     +y (anterior)
bottom     -z (inferior, looking up)       +y
iso        (+1, +1, +1): right, front, up  +z
=========  ==============================  ==============

The camera distance is the smallest at which all eight corners of the box lie inside
the field of view (:data:`FOV` degrees across the wider image side) shrunk by
:data:`MARGIN` (the box's widest corner lands at 1 / MARGIN of the half-image). The lights are directional (so independent of the world's units) and
fixed to the camera: a key light from the upper left of the camera, a weaker fill
from the right and a rim light from behind, with shadows.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ParameterError, check_choice
from .volume import Volume

#: name -> (direction from the target to the camera, image up), world frame
VIEWS = {
    "front": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "back": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "bottom": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
    "iso": ((1.0, 1.0, 1.0), (0.0, 0.0, 1.0)),
}
INTEGRATORS = ("isodirect", "isopath")
FOV = 30.0            # degrees, across the wider image side
MARGIN = 1.08         # camera distance beyond the tightest fit
DEFAULT_SPP = 4
REFLECTANCE = (0.8, 0.72, 0.62)
# Camera-relative light rig: (direction the light comes from in the camera's
# (right, up, back) frame, irradiance)
LIGHTS = {"key": ((-0.6, 0.7, 0.8), 1.1), "fill": ((0.9, -0.1, 0.5), 0.35),
          "rim": ((0.2, 0.6, -1.0), 0.5)}
# Brick size of the occupied box: the shape's own (shape.OCCUPIED_BRICK)
_OCCUPIED_BRICK = 2


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: where it is, what it looks at, which way is up (world)."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float        # degrees, along the wider image side (Mitsuba's fov_axis "larger")
    near: float
    far: float


# ------------------------------------------------------------------ bounds
def surface_bounds(volume: Volume, iso: float) -> tuple[np.ndarray, np.ndarray]:
    """World-space (X, Y, Z) corners ``(lo, hi)`` of the axis-aligned box around the
    iso-surface's occupied box (the bricks whose value range holds ``iso``), placed by
    ``volume.grid_to_object()``."""
    from .traversal.macrocell import brick_minmax, occupied_box
    iso = volume.check_iso(iso)
    mins, maxs = brick_minmax(volume.data, _OCCUPIED_BRICK)
    lo, hi = occupied_box(mins, maxs, iso, _OCCUPIED_BRICK, volume.shape_xyz)
    corners = np.array([[x, y, z, 1.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    world = corners @ volume.grid_to_object().T
    return world[:, :3].min(axis=0), world[:, :3].max(axis=0)


# ------------------------------------------------------------------ camera
def look_at(bounds, view: str = "iso", *, aspect: float = 1.0, fov: float = FOV) -> Camera:
    """The camera that frames the box ``bounds = (lo, hi)`` (world, X, Y, Z) from the
    named ``view`` (see :data:`VIEWS`), for an image ``aspect`` = width / height."""
    check_choice("view", view, VIEWS)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
    centre = 0.5 * (lo + hi)
    direction, up = (np.asarray(v, dtype=np.float64) for v in VIEWS[view])
    back = direction / np.linalg.norm(direction)          # target -> camera
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    # The tightest distance: every corner inside the frustum
    tan_x = np.tan(np.radians(fov) / 2) if aspect >= 1 else \
        np.tan(np.radians(fov) / 2) * aspect
    tan_y = tan_x / aspect
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])]) - centre
    along, across_x, across_y = corners @ back, np.abs(corners @ right), \
        np.abs(corners @ up)
    # (MARGIN shrinks the field of view the box must fit in)
    distance = float(np.max(MARGIN * np.maximum(across_x / tan_x, across_y / tan_y)
                            + along))
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    distance = max(distance, 1e-3 * radius, 1e-6)
    near = max(distance - 2 * radius, 1e-3 * distance)
    return Camera(origin=tuple(float(v) for v in centre + distance * back),
                  target=tuple(float(v) for v in centre), up=tuple(float(v) for v in up),
                  fov=float(fov), near=float(near), far=float(distance + 2 * radius))


def camera_frame(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, back) unit vectors of a camera, world frame."""
    back = np.subtract(camera.origin, camera.target)
    back /= np.linalg.norm(back)
    right = np.cross(camera.up, back)
    right /= np.linalg.norm(right)
    return right, np.cross(back, right), back


def lights(camera: Camera) -> dict:
    """The directional light rig of :data:`LIGHTS`, fixed to ``camera`` (scene-dict
    entries)."""
    right, up, back = camera_frame(camera)
    rig = {}
    for name, ((a, b, c), irradiance) in LIGHTS.items():
        source = a * right + b * up + c * back
        travel = -source / np.linalg.norm(source)
        rig[f"light_{name}"] = {"type": "directional",
                                "direction": [float(v) for v in travel],
                                "irradiance": {"type": "rgb", "value": float(irradiance)}}
    return rig


def _matrix(camera: Camera) -> list[list[float]]:
    """Mitsuba's look-at camera-to-world matrix (camera looks along +z, x to the
    image's left), float64, as nested lists (exact in XML and in a dict alike)."""
    right, up, back = camera_frame(camera)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = -right, up, -back, camera.origin
    return m.tolist()


# ------------------------------------------------------------------ scene
def _size(size) -> tuple[int, int]:
    width, height = (size, size) if np.ndim(size) == 0 else tuple(size)
    if not all(isinstance(v, (int, np.integer)) and 1 <= v <= 16384 for v in (width, height)):
        raise ParameterError(f"size must be a positive integer (or width, height) up to "
                             f"16384, got {size!r}")
    return int(width), int(height)


def resolve_source(source, reader_options: dict) -> tuple[Volume, str | None]:
    """``(volume, absolute path or None)`` of a volume file, a data-set name (found
    like a scene's ``filename``) or a :class:`Volume`."""
    from .data import resolve_data_file
    from .volume.params import READER_PARAMETERS, load_volume
    valid = READER_PARAMETERS + ("spacing",)
    unknown = sorted(set(reader_options) - set(valid))
    if unknown:
        raise ParameterError(f"unknown volume_scene option(s) {', '.join(unknown)}; valid "
                             f"reader options: {', '.join(valid)}")
    if isinstance(source, Volume):
        if reader_options:
            raise ParameterError(
                f"reader options ({', '.join(sorted(reader_options))}) apply to volume "
                f"files, not to a Volume object")
        return source, None
    path = Path(source)
    path = path if path.exists() else Path(resolve_data_file(str(source)))
    path = str(path.resolve())
    return load_volume({"filename": path, **reader_options}), path


# Dr.Jit tensor types by stored sample type (Dr.Jit 1.5 has no 16-bit integer tensors)
_TENSORS = {"uint8": "TensorXu8", "int8": "TensorXi8", "float16": "TensorXf16",
            "float32": "TensorXf"}


def data_tensor(volume: Volume):
    """The samples of ``volume`` as a tensor of the current variant for the shape's
    ``data``, in their own type where Dr.Jit has a tensor of it (uint8, int8, float16,
    float32: on the LLVM backend the tensor maps the Volume's memory, no copy), else
    ``mi.TensorXf`` (uint16 and int16 are widened to float32: a copy of 4 bytes per
    sample; pass a file instead to keep them at 2)."""
    import importlib
    import mitsuba as mi
    name = _TENSORS.get(volume.data.dtype.name)
    if name is None:
        return mi.TensorXf(volume.data)
    module = importlib.import_module(type(mi.TensorXf(0.0)).__module__)
    return getattr(module, name)(volume.data)


def volume_scene(source: str | os.PathLike | Volume, *, iso: float | None = None,
                 view: str = "iso", size=512, spp: int = DEFAULT_SPP,
                 integrator: str = "isodirect", method: str | None = None,
                 normals: str | None = None, traversal: str | None = None,
                 **reader_options) -> dict:
    """A Mitsuba scene dict that renders the iso-surface of a volume.

    Parameters
    ----------
    source : path, data-set name or Volume
        A volume file in any format ``read_volume`` reads (a DICOM folder too).
    iso : float, optional
        The iso-value. Default: the first suggested value (:mod:`isomitsuba.isovalues`).
    view : str
        One of :data:`VIEWS` (module docstring: which side, which way up).
    size : int or (width, height)
        Image size in pixels. (Default: 512)
    spp : int
        Samples per pixel. (Default: 4)
    integrator : ``"isodirect"`` (Phong with shadows) or ``"isopath"``.
    method, normals, traversal : str, optional
        The ``isosurface`` shape's parameters of those names (Default: the shape's).
    **reader_options
        Further ``isosurface`` parameters that say how to read the file: ``channel``,
        ``dims``, ``dtype``, ``byteorder``, ``spacing``, ... (see ``isomitsuba/shape.py``).

    The dict holds plain numbers, strings and nested lists only (with a file source),
    so :func:`isomitsuba.scenexml.to_xml` writes an XML file that loads to the same
    scene, bit for bit. With a :class:`Volume` source the shape gets ``data`` and a
    ``to_world`` instead (a tensor of the samples' own type, :func:`data_tensor`: needs a
    variant set).
    """
    volume, path = resolve_source(source, {k: v for k, v in reader_options.items()
                                           if v is not None})
    check_choice("view", view, VIEWS)
    check_choice("integrator", integrator, INTEGRATORS)
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1:
        raise ParameterError(f"spp must be a positive integer, got {spp!r}")
    width, height = _size(size)
    if iso is None:
        from .isovalues import suggest
        suggestions = suggest(volume.data)
        if not suggestions:
            volume.check_iso(volume.value_range[0])   # refuses: constant volume
        iso = suggestions[0].value
    iso = volume.check_iso(iso)
    camera = look_at(surface_bounds(volume, iso), view, aspect=width / height)

    # ---------------- The iso-surface
    shape = {"type": "isosurface", "iso": iso,
             "bsdf": {"type": "diffuse",
                      "reflectance": {"type": "rgb", "value": list(REFLECTANCE)}}}
    for key, value in (("method", method), ("normals", normals), ("traversal", traversal)):
        if value is not None:
            shape[key] = value
    if path is not None:
        shape["filename"] = path
        shape.update({k: v for k, v in reader_options.items() if v is not None})
    else:
        import mitsuba as mi
        shape["data"] = data_tensor(volume)
        shape["to_world"] = mi.ScalarTransform4d(volume.grid_to_object().tolist())

    # ---------------- Camera, film, lights
    import mitsuba as mi
    sensor = {"type": "perspective", "fov": camera.fov, "fov_axis": "larger",
              "near_clip": camera.near, "far_clip": camera.far,
              "to_world": mi.ScalarTransform4d(_matrix(camera)),
              "sampler": {"type": "independent", "sample_count": int(spp)},
              "film": {"type": "hdrfilm", "width": width, "height": height,
                       "rfilter": {"type": "box"}}}
    return {"type": "scene",
            "integrator": {"type": integrator},
            "sensor": sensor,
            **lights(camera),
            "volume": shape}
