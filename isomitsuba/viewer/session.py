"""One browser tab's view: its scene, the live parameters, and the progressive render.

A :class:`Session` owns a :class:`~.document.SceneDocument` and the Mitsuba scene
loaded from it. What the user changes continuously goes into the loaded scene as
opaque parameters, so no kernel is recompiled: the camera (sensor ``to_world``), the
iso-values (:meth:`IsoSurface.set_iso`), the surfaces' colours and the lights that
follow the camera. Structural choices (method, normals, traversal, shading, shadows,
a surface added or removed, another file) edit the document and reload the scene.

Rendering is progressive: while the camera moves, one sample per pixel at a reduced
resolution (``drag_scale`` of the film, chosen from the frame time); when it stops,
one-sample passes with seeds 0, 1, 2 ... at full resolution, averaged as
``isomitsuba render --passes N`` does (float64 sum of each pass, divided by N), up to
``max_spp``. An iso change renders at full resolution at once.

Not thread-safe: a session's methods must all run on one thread (the server's render
thread), as Dr.Jit's scene objects are not shared between threads.
"""

from __future__ import annotations

import io
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np

from ..cli import _write as write_images
from ..cli import _clean_message
from ..isovalues import suggest
from ..errors import check_choice
from ..integrators.direct import SHADING
from ..cell import METHODS, NORMALS
from ..shape import TRAVERSALS
from .camera import OrbitCamera
from .document import DocumentError, SceneDocument

HISTOGRAM_BINS = 128
DRAG_SCALES = (1.0, 0.5, 0.25)      # film fractions used while the camera moves
DRAG_BUDGET_S = 1 / 20              # aim for >= 20 frames/s while dragging
JPEG_QUALITY = 88


class ViewerError(ValueError):
    """A request the session refuses (the page shows the message; nothing changes)."""


@dataclass
class Frame:
    """An encoded image for the page, with what it took."""
    data: bytes
    mime: str                 # image/png (the last pass, lossless), else image/jpeg
    width: int
    height: int
    spp: int                  # samples per pixel accumulated in it
    render_ms: float          # the last pass: render + readback
    rays_per_s: float         # camera rays of the last pass per second
    seq: int                  # the interaction count the frame reflects
    info: dict = field(default_factory=dict)


def _matrix(transform) -> np.ndarray:
    """A Mitsuba transform's matrix as a float64 4x4 numpy array."""
    return np.array(transform.matrix, dtype=np.float64).reshape(4, 4)


def _srgb8(image: np.ndarray) -> np.ndarray:
    """Linear RGB float image -> sRGB uint8 (Mitsuba's conversion, as the CLI's PNG)."""
    bitmap = mi.Bitmap(np.ascontiguousarray(image[..., :3], dtype=np.float32),
                       mi.Bitmap.PixelFormat.RGB)
    return np.array(bitmap.convert(pixel_format=mi.Bitmap.PixelFormat.RGB,
                                   component_format=mi.Struct.Type.UInt8, srgb_gamma=True))


def _encode(rgb8: np.ndarray, mime: str) -> bytes:
    from PIL import Image
    out = io.BytesIO()
    if mime == "image/png":
        Image.fromarray(rgb8).save(out, format="PNG", compress_level=1)
    else:
        Image.fromarray(rgb8).save(out, format="JPEG", quality=JPEG_QUALITY)
    return out.getvalue()


class Session:
    """A scene, its live parameters and its progressive render (see module doc)."""

    def __init__(self, document: SceneDocument, *, max_spp: int = 64):
        self.document = document.copy()
        self.max_spp = int(max_spp)
        self.seq = 0                         # interactions applied so far
        self.camera = None
        self.follow = document.lights_follow  # lights follow the camera
        self._moving = False                 # a camera gesture is under way
        self.scene = None
        self._load()

    # ------------------------------------------------------------------ loading
    def _load(self):
        """(Re)load the scene from the document, keeping the camera and light mode."""
        scene = mi.load_string(self.document.to_xml())
        # In document order (the scene may order its shapes otherwise), by id
        by_id = {s.id(): s.isosurface for s in scene.shapes() if hasattr(s, "isosurface")}
        try:
            isos = [by_id[el.get("id")] for el in self.document.surfaces()]
        except KeyError:
            isos = []
        if len(isos) != len(by_id):
            raise DocumentError("the scene's iso-surfaces could not be matched to the "
                                "document (nested in a shape group?)")
        self.scene, self.isos = scene, isos
        self.params = mi.traverse(scene)
        self.sensor = scene.sensors()[0]
        self.film = self.sensor.film()
        self.full_size = tuple(int(v) for v in self.film.size())
        sensor_id = self.document.sensor().get("id")
        self._key_camera = f"{sensor_id}.to_world"
        self._lights = self._light_state()
        if self.camera is None:
            # A new scene; a reload keeps the camera and lights, which the document holds
            bb = scene.bbox()
            self.camera = OrbitCamera(_matrix(self.params[self._key_camera]),
                                      0.5 * (np.array(bb.min) + np.array(bb.max)))
            self._follow_from = (_matrix(self.params[self._key_camera]), self._lights)
        self._drag_scale = DRAG_SCALES[1]
        self._reset()
        self._volume_stats()

    def _light_state(self) -> dict:
        """Current placement of the movable lights: id -> ('position', p) or
        ('to_world', 4x4)."""
        state = {}
        for el in self.document.emitters():
            key = el.get("id")
            if f"{key}.position" in self.params:
                state[key] = ("position", np.array(self.params[f"{key}.position"],
                                                   dtype=np.float64).ravel())
            elif f"{key}.to_world" in self.params:
                state[key] = ("to_world", _matrix(self.params[f"{key}.to_world"]))
        return state

    def _volume_stats(self):
        """Data range, histogram and suggested iso-values of the first surface's volume
        (from the samples the shape holds: a memory-mapped file is not read again)."""
        volume = self.isos[0].volume
        samples = self.isos[0].host_samples()
        lo, hi = (float(v) for v in volume.value_range)
        counts, edges = np.histogram(samples, bins=HISTOGRAM_BINS, range=(lo, hi))
        self.stats = {
            "range": [lo, hi],
            "histogram": counts.tolist(),
            "suggestions": [{"values": [s.value], "how": s.how} for s in suggest(samples)],
            "shape": list(volume.shape_xyz),
        }

    def _reset(self):
        """Drop the accumulated samples (the view changed)."""
        self._sum, self._spp = None, 0

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        """What the page shows besides the image: JSON-serialisable."""
        doc = self.document
        first = doc.surfaces()[0]
        integrator = doc.integrator()
        return {
            "file": doc.label,
            "surfaces": [{"id": s.get("id"), "iso": iso.iso,
                          "colour": doc.colour(i)}
                         for i, (s, iso) in enumerate(zip(doc.surfaces(), self.isos))],
            "options": {
                "method": {"value": doc.get(first, "method", "marmitt"),
                           "choices": list(METHODS)},
                "normals": {"value": doc.get(first, "normals", "exact"),
                            "choices": list(NORMALS)},
                "traversal": {"value": doc.get(first, "traversal", "macrocell"),
                              "choices": list(TRAVERSALS)},
                "shading": {"value": doc.get(integrator, "shading", "phong")
                            if integrator is not None else "phong",
                            "choices": list(SHADING)},
            },
            "shadows": str(doc.get(integrator, "shadows", "true")).lower() == "true"
            if integrator is not None else True,
            "integrator": integrator.get("type") if integrator is not None else None,
            "follow": self.follow,
            "lights": len(self._lights),
            "size": list(self.full_size),
            "max_spp": self.max_spp,
            **self.stats,
        }

    # ------------------------------------------------------------------ requests
    def apply(self, message: dict) -> bool:
        """Apply one request of the page; returns whether the page's state (pickers,
        surfaces, ...) changed. Raises :class:`ViewerError` for a bad request, leaving
        the session as it was."""
        kind = message.get("type")
        handler = getattr(self, f"_on_{kind}", None)
        if handler is None:
            raise ViewerError(f"unknown request {kind!r}")
        try:
            changed = handler(message)
        except ViewerError:
            raise
        except (ValueError, KeyError, TypeError, OSError, RuntimeError, ImportError) as e:
            # Bad values, files that do not load, scenes Mitsuba refuses
            raise ViewerError(_clean_message(e).strip("'\"")) from None
        self.seq += 1
        return bool(changed)

    def _number(self, message, key) -> float:
        try:
            value = float(message[key])
        except (KeyError, TypeError, ValueError):
            raise ViewerError(f"{message.get('type')}: {key} must be a number, got "
                              f"{message.get(key)!r}") from None
        if not np.isfinite(value):
            raise ViewerError(f"{message.get('type')}: {key} must be finite, got {value}")
        return value

    def _surface_index(self, message) -> int:
        i = int(message.get("surface", 0))
        if not 0 <= i < len(self.isos):
            raise ViewerError(f"no surface {i}: there are {len(self.isos)}")
        return i

    def _on_camera(self, message):
        dx, dy = self._number(message, "dx"), self._number(message, "dy")
        op = message.get("op")
        if op == "orbit":
            self.camera.orbit(dx, dy)
        elif op == "pan":
            self.camera.pan(dx, dy)
        elif op == "zoom":
            self.camera.zoom(dy)
        else:
            raise ViewerError(f"camera: op must be orbit, pan or zoom, got {op!r}")
        self._apply_camera()
        self._moving = True
        return False

    def _on_still(self, message):
        """The gesture ended: refine at full resolution from now on."""
        self._moving = False
        self._reset()
        return False

    def _apply_camera(self):
        to_world = self.camera.to_world()
        self.params[self._key_camera] = mi.ScalarTransform4f(to_world.astype(np.float32))
        self.document.set_transform(self.document.sensor(), to_world)
        if self.follow:
            self._move_lights(to_world)
        self.params.update()
        self._reset()

    def _move_lights(self, to_world):
        """Lights rigidly attached to the camera: moved by (now) x (when follow began)^-1."""
        start, lights = self._follow_from
        delta = to_world @ np.linalg.inv(start)
        by_id = {el.get("id"): el for el in self.document.emitters()}
        for key, (kind, value) in lights.items():
            if kind == "position":
                p = delta[:3, :3] @ value + delta[:3, 3]
                self.params[f"{key}.position"] = mi.Point3f(*(float(np.float32(v))
                                                              for v in p))
                self.document.set_position(by_id[key], p)
            else:
                m = delta @ value
                self.params[f"{key}.to_world"] = mi.ScalarTransform4f(m.astype(np.float32))
                self.document.set_transform(by_id[key], m)

    def _on_iso(self, message):
        i = self._surface_index(message)
        value = self._number(message, "value")
        try:
            self.isos[i].set_iso(value)
        except ValueError as e:
            raise ViewerError(f"surface {i}: {e}") from None
        self.document.set_iso(i, value)
        self._moving = False
        self._reset()
        return False

    def _on_colour(self, message):
        i = self._surface_index(message)
        rgb = message.get("rgb")
        if not (isinstance(rgb, list) and len(rgb) == 3
                and all(isinstance(c, (int, float)) and 0 <= c <= 1 for c in rgb)):
            raise ViewerError(f"colour: rgb must be three numbers in [0, 1], got {rgb!r}")
        key = f"{self.document.surface(i).get('id')}.bsdf.reflectance.value"
        if self.document.colour(i) is None or key not in self.params:
            # Another kind of BSDF: replacing it by a diffuse one is structural
            self.document.set_colour(i, rgb)
            self._reload()
            return True
        self.params[key] = mi.Color3f(*(float(np.float32(c)) for c in rgb))
        self.params.update()
        self.document.set_colour(i, rgb)
        self._reset()
        return True

    def _on_follow(self, message):
        self.follow = bool(message.get("value"))
        self._lights = self._light_state()
        self._follow_from = (_matrix(self.params[self._key_camera]), self._lights)
        return True

    def _on_option(self, message):
        name, value = message.get("name"), str(message.get("value"))
        if name in ("method", "normals", "traversal"):
            check_choice(name, value, {"method": METHODS, "normals": NORMALS,
                                       "traversal": TRAVERSALS}[name])
            self._edit(lambda doc: doc.set_option(name, value))
        elif name == "shading":
            check_choice(name, value, SHADING)
            self._edit(lambda doc: doc.set_integrator("shading", "string", value))
        elif name == "shadows":
            flag = "true" if value.lower() in ("true", "1") else "false"
            self._edit(lambda doc: doc.set_integrator("shadows", "boolean", flag))
        else:
            raise ViewerError(f"option: unknown option {name!r}")
        return True

    def _on_add_surface(self, message):
        lo, hi = self.stats["range"]
        iso = self._number(message, "iso") if "iso" in message else 0.5 * (lo + hi)
        self.isos[0].volume.check_iso(iso)
        self._edit(lambda doc: doc.add_surface(iso))
        return True

    def _on_remove_surface(self, message):
        i = self._surface_index(message)
        self._edit(lambda doc: doc.remove_surface(i))
        return True

    def _on_open(self, message):
        """Another volume file or scene, in place of this one (see server.load_source)."""
        from .server import load_source
        document = load_source(str(message.get("path", "")).strip())
        old = self.document, self.camera
        self.document, self.camera = document.copy(), None
        try:
            self._load()
        except Exception:
            self.document, self.camera = old
            self._reload()
            raise
        return True

    def _edit(self, change):
        """Apply ``change(document)`` and reload; on failure, back to the old document."""
        old = self.document.copy()
        change(self.document)
        try:
            self._reload()
        except Exception:
            self.document = old
            self._reload()
            raise

    def _reload(self):
        self.scene = None                   # release the old scene before loading
        self._load()

    # ------------------------------------------------------------------ rendering
    @property
    def idle(self) -> bool:
        """Nothing left to render until the next request."""
        return not self._moving and self._spp >= self.max_spp

    @property
    def refining(self) -> bool:
        """The next pass adds a sample to a still view that already has one."""
        return not self._moving and 1 <= self._spp < self.max_spp

    def _scaled(self, scale: float) -> tuple[int, int]:
        return tuple(max(16, int(round(v * scale))) for v in self.full_size)

    def _set_size(self, size):
        if tuple(int(v) for v in self.film.size()) != tuple(size):
            key = f"{self.document.sensor().get('id')}.film.size"
            self.params[key] = mi.ScalarVector2u(*size)
            self.params[key.replace("film.size", "film.crop_size")] = mi.ScalarVector2u(*size)
            self.params.update()

    def render_pass(self) -> Frame:
        """Render the next pass (see module doc) and encode it for the page."""
        moving = self._moving
        if moving:
            w, h = self._scaled(self._drag_scale)
            seed = 0
        else:
            w, h = self.full_size
            seed = self._spp
        self._set_size((w, h))
        t0 = time.perf_counter()
        dr.eval(mi.render(self.scene, sensor=self.sensor, seed=seed, spp=1))
        dr.sync_thread()
        image = np.array(self.film.bitmap(), dtype=np.float64)
        seconds = time.perf_counter() - t0
        if moving:
            # Adapt the drag resolution to keep frames within DRAG_BUDGET_S
            i = DRAG_SCALES.index(self._drag_scale)
            if seconds > DRAG_BUDGET_S and i + 1 < len(DRAG_SCALES):
                self._drag_scale = DRAG_SCALES[i + 1]
            elif seconds * 4 < DRAG_BUDGET_S * 0.7 and i > 0:
                self._drag_scale = DRAG_SCALES[i - 1]
            mean, spp, mime = image, 1, "image/jpeg"
        else:
            self._sum = image if self._sum is None else self._sum + image
            self._spp += 1
            # JPEG while refining (under a millisecond to encode), PNG for the last pass
            mean, spp = self.mean(), self._spp
            mime = "image/png" if spp >= self.max_spp else "image/jpeg"
        data = _encode(_srgb8(mean), mime)
        return Frame(data, mime, w, h, spp, 1000 * seconds, w * h / seconds, self.seq)

    def warm_up(self):
        """Render once at every resolution a session uses (full and each drag scale),
        so that their kernels are compiled (or loaded from Dr.Jit's cache) before the
        user interacts; the view is left as it was."""
        for scale in DRAG_SCALES:
            self._set_size(self._scaled(scale))
            dr.eval(mi.render(self.scene, sensor=self.sensor, seed=0, spp=1))
            dr.sync_thread()
        self._set_size(self.full_size)

    def mean(self) -> np.ndarray:
        """The accumulated full-resolution image (float32, linear RGB), as
        ``isomitsuba render --passes N`` computes it."""
        if self._sum is None:
            raise ViewerError("no image yet: the view is still being rendered")
        return (self._sum / self._spp).astype(np.float32)

    # ------------------------------------------------------------------ output
    def export_scene(self) -> tuple[str, int]:
        """(XML of the current view, its samples per pixel N): ``isomitsuba render
        FILE -o OUT.exr --passes N`` reproduces the accumulated image bit for bit."""
        if not self._spp:
            raise ViewerError("no image yet: the view is still being rendered")
        n = self._spp
        comment = (f"Exported by isomitsuba view from {self.document.label}: {n} samples "
                   f"per pixel in {n} one-sample passes.\n"
                   f"Reproduce the viewer's image bit for bit with\n"
                   f"    isomitsuba render FILE.xml -o OUT.exr --passes {n}")
        return self.document.to_xml(spp=n, comment=comment), n

    def save_image(self) -> tuple[bytes, bytes]:
        """(EXR, PNG) files of the accumulated image, as ``isomitsuba render`` writes
        them (linear float EXR, sRGB 8-bit PNG)."""
        mean = self.mean()
        with tempfile.TemporaryDirectory(prefix="isomitsuba-view-") as tmp:
            exr, png = Path(tmp) / "view.exr", Path(tmp) / "view.png"
            write_images(mi.Bitmap(mean, mi.Bitmap.PixelFormat.RGB), exr, png)
            return exr.read_bytes(), png.read_bytes()

    def close(self):
        """Drop the scene (its device buffers)."""
        self.scene = self.params = self.isos = self.sensor = self.film = None
