"""The viewer's scene as a Mitsuba XML document: what a session loads, and what
"export scene" writes.

A :class:`SceneDocument` wraps the element tree of a scene (an existing ``SCENE.xml``,
or one made around a volume by :func:`volume_document`). The session changes it as
the user does (camera, iso-values, colours, lights, methods, surfaces added or
removed) and loads it with ``mi.load_string``; :meth:`SceneDocument.to_xml` with the
accumulated samples per pixel gives a file that ``isomitsuba render FILE --passes N``
reproduces bit for bit (the session accumulates N one-sample passes with seeds
0..N-1, as ``--passes`` does).

Conventions: the document's elements carry ids the session addresses them by
(``view`` for the sensor, ``light_<i>`` for point / directional emitters,
``surface_<i>`` for iso-surfaces; ids already in the file are kept). Relative file
names are made absolute against the scene's folder, so the export renders from any
folder. Floats are written with ``repr`` (exact round trip); matrices row-major, as
Mitsuba's ``<matrix value="...">`` reads them.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..data import resolve_data_file

# Emitters whose placement the viewer can move with the camera
MOVABLE_EMITTERS = ("point", "directional", "spot")
SHAPE_OPTIONS = ("method", "normals", "traversal")
# Colours given to surfaces added in the viewer, in turn (linear RGB reflectance)
PALETTE = ((0.8, 0.72, 0.62), (0.35, 0.55, 0.85), (0.9, 0.85, 0.4), (0.45, 0.8, 0.45),
           (0.85, 0.4, 0.4), (0.7, 0.5, 0.85))


class DocumentError(ValueError):
    """The scene cannot be used by the viewer (no iso-surface, no sensor, bad XML)."""


def _num(value: float) -> str:
    return repr(float(value))


def _f32(value: float) -> str:
    """A float32 value, written exactly (what Mitsuba's float32 parameters hold)."""
    return repr(float(np.float32(value)))


class SceneDocument:
    """A Mitsuba scene's XML element tree, with the edits the viewer makes."""

    def __init__(self, root: ET.Element, base: Path, label: str):
        if root.tag != "scene":
            raise DocumentError(f"{label}: not a Mitsuba scene (root element <{root.tag}>)")
        self.root, self.base, self.label = root, Path(base), label
        self.lights_follow = False      # whether the lights start out following the camera
        self._defaults = {d.get("name"): d.get("value") for d in root.iter("default")}
        self._absolute_filenames()
        if not self.surfaces():
            raise DocumentError(f"{label}: no <shape type=\"isosurface\"> at the top level "
                                f"of the scene: nothing for the viewer to explore")
        sensors = root.findall("sensor")
        if not sensors:
            raise DocumentError(f"{label}: the scene has no <sensor>")
        self._name(sensors[0], "view")
        for i, e in enumerate(self.emitters()):
            self._name(e, f"light_{i}")
        for i, s in enumerate(self.surfaces()):
            self._name(s, f"surface_{i}")

    @classmethod
    def from_file(cls, path) -> "SceneDocument":
        path = Path(path)
        try:
            root = ET.parse(path).getroot()
        except ET.ParseError as e:
            raise DocumentError(f"{path}: not valid XML ({e})") from None
        return cls(root, path.resolve().parent, str(path))

    def copy(self) -> "SceneDocument":
        new = SceneDocument(copy.deepcopy(self.root), self.base, self.label)
        new.lights_follow = self.lights_follow
        return new

    # ------------------------------------------------------------ helpers
    def _absolute_filenames(self):
        for el in self.root.iter("string"):
            value = el.get("value", "")
            if el.get("name") == "filename" and not value.startswith("$"):
                candidate = self.base / value
                if Path(value).is_absolute():
                    continue
                if candidate.exists():
                    el.set("value", str(candidate.resolve()))
                elif self._parent_type(el) == "isosurface":
                    # A data-set name (brainsmall.den): where the volume lookup finds it
                    try:
                        el.set("value", str(Path(resolve_data_file(value)).resolve()))
                    except FileNotFoundError:
                        pass                # the scene load reports it

    def _parent_type(self, el: ET.Element):
        parent = next((p for p in self.root.iter() if el in list(p)), None)
        return None if parent is None else parent.get("type")

    @staticmethod
    def _name(el: ET.Element, name: str):
        if not el.get("id"):
            el.set("id", name)

    def _resolve(self, value):
        """A property value with ``$name`` replaced by the scene's default."""
        if isinstance(value, str) and value.startswith("$"):
            return self._defaults.get(value[1:])
        return value

    def _child(self, el: ET.Element, name: str):
        return next((c for c in el if c.get("name") == name), None)

    def _set(self, el: ET.Element, name: str, tag: str, **attrs) -> ET.Element:
        """Replace (or add) the property ``name`` of ``el`` by ``<tag name=... attrs>``."""
        new = ET.Element(tag, {"name": name, **attrs})
        old = self._child(el, name)
        if old is None:
            el.insert(0, new)
        else:
            el[list(el).index(old)] = new
        return new

    def get(self, el: ET.Element, name: str, default=None):
        """The value of property ``name`` of ``el`` (defaults resolved), or ``default``."""
        child = self._child(el, name)
        value = None if child is None else self._resolve(child.get("value"))
        return default if value is None else value

    # ------------------------------------------------------------ parts
    def surfaces(self) -> list[ET.Element]:
        return [s for s in self.root.findall("shape") if s.get("type") == "isosurface"]

    def surface(self, i: int) -> ET.Element:
        shapes = self.surfaces()
        if not 0 <= i < len(shapes):
            raise DocumentError(f"no surface {i}: the scene has {len(shapes)}")
        return shapes[i]

    def sensor(self) -> ET.Element:
        return self.root.find("sensor")

    def emitters(self) -> list[ET.Element]:
        """The emitters the viewer can move (point, directional, spot), in scene order."""
        return [e for e in self.root.findall("emitter") if e.get("type") in MOVABLE_EMITTERS]

    def integrator(self):
        return self.root.find("integrator")

    # ------------------------------------------------------------ edits
    def set_iso(self, i: int, iso: float):
        self._set(self.surface(i), "iso", "float", value=_num(iso))

    def set_colour(self, i: int, rgb):
        """Give surface ``i`` a diffuse BSDF of reflectance ``rgb`` (linear, 0..1)."""
        shape = self.surface(i)
        for old in shape.findall("bsdf") + shape.findall("ref"):
            shape.remove(old)
        bsdf = ET.SubElement(shape, "bsdf", {"type": "diffuse"})
        ET.SubElement(bsdf, "rgb", {"name": "reflectance",
                                    "value": ", ".join(_f32(c) for c in rgb)})

    def colour(self, i: int):
        """Surface ``i``'s diffuse reflectance, or None if its BSDF is not a plain one."""
        bsdf = self.surface(i).find("bsdf")
        if bsdf is None:
            return (0.5, 0.5, 0.5)              # Mitsuba's default diffuse BSDF
        rgb = self._child(bsdf, "reflectance")
        if bsdf.get("type") != "diffuse" or rgb is None or rgb.tag != "rgb":
            return None
        values = [float(v) for v in self._resolve(rgb.get("value")).replace(",", " ").split()]
        return tuple(values * 3 if len(values) == 1 else values)

    def set_option(self, name: str, value: str):
        """``method``, ``normals`` or ``traversal`` of every iso-surface."""
        for shape in self.surfaces():
            self._set(shape, name, "string", value=str(value))

    def set_integrator(self, name: str, tag: str, value: str):
        integrator = self.integrator()
        if integrator is None:
            integrator = ET.SubElement(self.root, "integrator", {"type": "isodirect"})
        self._set(integrator, name, tag, value=str(value))

    def add_surface(self, iso: float) -> int:
        """A copy of the first surface at ``iso`` with the next palette colour."""
        shapes = self.surfaces()
        new = copy.deepcopy(shapes[0])
        used = {el.get("id") for el in self.root.iter() if el.get("id")}
        k = len(shapes)
        while f"surface_{k}" in used:
            k += 1
        new.set("id", f"surface_{k}")
        index = list(self.root).index(shapes[-1]) + 1
        self.root.insert(index, new)
        n = len(shapes)
        self.set_iso(n, iso)
        self.set_colour(n, PALETTE[n % len(PALETTE)])
        return n

    def remove_surface(self, i: int):
        if len(self.surfaces()) == 1:
            raise DocumentError("the last surface cannot be removed")
        self.root.remove(self.surface(i))

    def set_transform(self, el: ET.Element, matrix: np.ndarray):
        """``el``'s ``to_world`` as the float32 matrix ``matrix`` (4x4, row-major)."""
        transform = self._set(el, "to_world", "transform")
        ET.SubElement(transform, "matrix",
                      {"value": " ".join(_f32(v) for v in np.asarray(matrix).ravel())})
        # A directional or spot emitter given by a direction / target takes its
        # placement from to_world instead
        for name in ("direction", "target", "origin"):
            old = self._child(el, name)
            if old is not None and el.tag == "emitter":
                el.remove(old)

    def set_position(self, el: ET.Element, p):
        """A point emitter's ``position`` (float32, world units)."""
        self._set(el, "position", "point", **{a: _f32(v) for a, v in zip("xyz", p)})

    # ------------------------------------------------------------ output
    def to_xml(self, spp: int | None = None, *, comment: str | None = None) -> str:
        """The scene as XML text; ``spp`` sets the sensor's sample count."""
        root = copy.deepcopy(self.root)
        doc = SceneDocument.__new__(SceneDocument)
        doc.root, doc._defaults = root, self._defaults
        if spp is not None:
            sensor = root.find("sensor")
            sampler = sensor.find("sampler")
            if sampler is None:
                sampler = ET.SubElement(sensor, "sampler", {"type": "independent"})
            doc._set(sampler, "sample_count", "integer", value=str(int(spp)))
        ET.indent(root, space="    ")
        text = ET.tostring(root, encoding="unicode")
        head = '<?xml version="1.0" encoding="utf-8"?>\n'
        if comment:
            head += "<!--\n" + comment.replace("--", "- -") + "\n-->\n"
        return head + text + "\n"


# ------------------------------------------------------------ a scene around a volume
# The viewer's camera roams further than autoscene's framing: widen its clip range
NEAR_FACTOR, FAR_FACTOR = 0.01, 100.0


def volume_document(path, iso: float | None = None, **reader_options) -> SceneDocument:
    """The scene of ``isomitsuba render VOLUME`` (:func:`isomitsuba.autoscene.volume_scene`:
    framing camera, camera-fixed light rig, ``isodirect``) around the volume file
    ``path``, one sample per pixel, with the near / far clip range widened by
    ``NEAR_FACTOR`` / ``FAR_FACTOR`` so that zooming does not clip the surface.
    ``iso`` defaults to autoscene's (the first suggested value)."""
    from ..autoscene import volume_scene
    from ..scenexml import to_xml

    scene = volume_scene(str(path), iso=iso, spp=1, **reader_options)
    scene["sensor"]["near_clip"] *= NEAR_FACTOR
    scene["sensor"]["far_clip"] *= FAR_FACTOR
    document = SceneDocument(ET.fromstring(to_xml(scene).split("?>", 1)[1].strip()),
                             Path(path).resolve().parent, str(path))
    document.lights_follow = True           # autoscene's rig is fixed to the camera
    return document
