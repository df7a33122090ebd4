"""Mitsuba scene dicts as XML files that load to the same scene, bit for bit.

:func:`to_xml` writes the dicts :func:`isomitsuba.autoscene.volume_scene` builds:
nested plugin dicts (``{"type": ...}``), numbers, booleans, strings, 3-vectors (lists
of three numbers), RGB values (``{"type": "rgb", "value": ...}``) and transforms
(``mi.ScalarTransform4d`` / ``4f`` or a 4x4 nested list under ``to_world``). Numbers are
written with ``repr`` (the shortest decimal that parses back to the same float64) and
transforms as their full matrix, so nothing is rounded on the way: the XML loads to the
same properties as the dict. Anything else (tensors, plugin objects) is refused with
the key that holds it.
"""

from __future__ import annotations

from xml.sax.saxutils import quoteattr

import numpy as np

from .errors import ParameterError

# Plugin type -> XML tag, for the types scene dicts of this project use. Mitsuba's
# loader needs the tag (the category); a dict only says the type.
TAGS = {
    **{t: "integrator" for t in ("isodirect", "isopath", "isoaov", "multisample",
                                 "direct", "path", "aov")},
    **{t: "sensor" for t in ("perspective", "orthographic", "thinlens")},
    **{t: "film" for t in ("hdrfilm",)},
    **{t: "sampler" for t in ("independent", "stratified", "multijitter", "subpixel")},
    **{t: "rfilter" for t in ("box", "gaussian", "tent")},
    **{t: "bsdf" for t in ("diffuse", "roughplastic", "plastic", "conductor",
                           "dielectric", "twosided")},
    **{t: "emitter" for t in ("directional", "point", "constant", "area", "envmap")},
    **{t: "shape" for t in ("isosurface", "sphere", "cube", "rectangle", "obj", "ply")},
}


def _number(value) -> str:
    return repr(float(value))


def _matrix(value) -> list[float] | None:
    """The 16 entries of a transform (row-major), or None if ``value`` is none."""
    matrix = getattr(value, "matrix", value)
    try:
        m = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return m.reshape(-1).tolist() if m.shape == (4, 4) else None


def _element(name: str, value, indent: str, where: str) -> list[str]:
    """The XML lines of one property (``name`` = its key)."""
    attr = f"name={quoteattr(name)}"
    if isinstance(value, dict):
        return _plugin(value, indent, f"{where}.{name}", name)
    if isinstance(value, bool):
        return [f'{indent}<boolean {attr} value="{str(value).lower()}"/>']
    if isinstance(value, (int, np.integer)):
        return [f'{indent}<integer {attr} value="{int(value)}"/>']
    if isinstance(value, (float, np.floating)):
        return [f'{indent}<float {attr} value="{_number(value)}"/>']
    if isinstance(value, str):
        return [f"{indent}<string {attr} value={quoteattr(value)}/>"]
    if name == "to_world" and _matrix(value) is not None:
        entries = " ".join(_number(v) for v in _matrix(value))
        return [f"{indent}<transform {attr}>", f'{indent}    <matrix value="{entries}"/>',
                f"{indent}</transform>"]
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(
            isinstance(v, (int, float, np.number)) for v in value):
        x, y, z = (_number(v) for v in value)
        return [f'{indent}<vector {attr} x="{x}" y="{y}" z="{z}"/>']
    raise ParameterError(f"scene dict entry {where}.{name} ({type(value).__name__}) has "
                         f"no XML form here: expected a number, string, boolean, "
                         f"3-vector, transform or nested plugin dict")


def _plugin(d: dict, indent: str, where: str, key: str | None) -> list[str]:
    kind = d.get("type")
    if kind == "rgb":
        value = d["value"]
        text = (" ".join(_number(v) for v in value) if np.ndim(value)
                else _number(value))
        return [f'{indent}<rgb name={quoteattr(key)} value="{text}"/>']
    if kind not in TAGS:
        raise ParameterError(f"scene dict entry {where}: plugin type {kind!r} has no known "
                             f"XML tag; known: {', '.join(sorted(TAGS))}")
    tag = TAGS[kind]
    ident = f" id={quoteattr(key)}" if key is not None and tag in ("shape", "emitter") else ""
    lines = [f"{indent}<{tag} type={quoteattr(kind)}{ident}>"]
    for name, value in d.items():
        if name != "type":
            lines += _element(name, value, indent + "    ", where)
    return lines + [f"{indent}</{tag}>"]


def to_xml(scene: dict) -> str:
    """The XML text of a scene dict (see the module docstring for what it holds)."""
    if scene.get("type") != "scene":
        raise ParameterError(f'expected a scene dict ({{"type": "scene", ...}}), got type '
                             f'{scene.get("type")!r}')
    lines = ['<?xml version="1.0" encoding="utf-8"?>', '<scene version="3.0.0">']
    for name, value in scene.items():
        if name == "type":
            continue
        if not isinstance(value, dict):
            raise ParameterError(f"scene dict entry {name!r}: expected a plugin dict")
        lines += _plugin(value, "    ", "scene", name)
    return "\n".join(lines + ["</scene>", ""])
