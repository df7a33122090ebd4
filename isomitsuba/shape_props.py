"""The ``isosurface`` shape's properties, parsed once into typed values.

:func:`parse_props` reads a ``mi.Properties`` (as the plugin system passes it) or a plain
dict with the same keys, checks every parameter (an error names it, echoes the value and
lists what is allowed) and returns :class:`IsoSurfaceArgs`: what the
:class:`~isomitsuba.shape.IsoSurface` constructor takes (the pbrt-v4 ``Sphere::Create`` ->
``Sphere(...)`` split). The parameters themselves are documented in the shape's
docstring (:mod:`isomitsuba.shape`).

Parameters of another method or traversal than the chosen one are checked by their
owner and otherwise ignored, so that one scene template can expose them all (e.g.
``scenes/brain.xml``); unknown names are errors.

Importable without a Mitsuba variant (``mi.BSDF`` is looked up when called).
"""

from __future__ import annotations

from dataclasses import dataclass

import mitsuba as mi
import numpy as np

from .cell import METHODS, Method, make_method
from .errors import ParameterError, check_choice
from .normals import NORMALS, NormalEstimator, make_normals
from .traversal import TRAVERSALS, Traversal, make_traversal, parameter_owners
from .volume import Volume
from .volume.params import READER_PARAMETERS, get, load_volume



def parameters() -> tuple:
    """Every parameter the shape takes, from the registries as they are now (a method
    or traversal registered later brings its parameters along): the shape's own, the
    traversals' (registry order), ``to_world``, the methods' (sorted), the readers'
    (:mod:`isomitsuba.volume.params`)."""
    methods = tuple(sorted({p for m in METHODS.values() for p in m.parameters}))
    return (("filename", "data", "iso", "spacing", "method", "normals", "traversal")
            + tuple(parameter_owners()) + ("to_world", "inside") + methods
            + READER_PARAMETERS)


# Which side of the iso-value is the inside of the object (normals point away from it)
INSIDE = ("above", "below")

# As imported (the registries' built-in entries); check_unknown uses parameters()
PARAMETERS = parameters()
METHOD_PARAMETERS = tuple(sorted({p for m in METHODS.values() for p in m.parameters}))
TRAVERSAL_PARAMETERS = tuple(parameter_owners())


@dataclass
class IsoSurfaceArgs:
    """Typed constructor arguments of :class:`~isomitsuba.shape.IsoSurface`."""
    volume: Volume
    iso: float | None            # None: the middle of the data range
    method: Method
    normals: NormalEstimator
    traversal: Traversal
    to_world: np.ndarray         # object -> world, 4 x 4 float64
    inside: str = "above"        # the side of the iso-value that is inside (INSIDE)


# Parameters renamed when every reader option got one spelling (issue 14): old -> new
RENAMED = {"dimensions": "dims", "shape_xyz": "dims"}


def check_unknown(props):
    """Refuse parameters the shape does not know (children such as a BSDF are fine)."""
    valid = parameters()
    bsdfs = [key for key in props.keys() if isinstance(props[key], mi.BSDF)]
    if len(bsdfs) > 1:                       # Mitsuba's shapes refuse a second one too
        raise ParameterError(f"isosurface: only a single BSDF child object can be "
                             f"specified per shape, got {len(bsdfs)} ({', '.join(bsdfs)})")
    for key in props.keys():
        if key in valid or key in bsdfs:
            continue
        if key in RENAMED:
            raise ParameterError(f'isosurface: parameter "{key}" is now called '
                                 f'"{RENAMED[key]}" (same value, "X,Y,Z")')
        raise ParameterError(
            f'isosurface: unknown parameter "{key}"; valid parameters: '
            f'{", ".join(valid)} and a nested <bsdf>')


def to_world_matrix(to_world) -> np.ndarray:
    """Object -> world as a 4 x 4 float64 array: from a Mitsuba transform, an array-like,
    or None (identity)."""
    if to_world is None:
        return np.eye(4)
    m = np.array(getattr(to_world, "matrix", to_world), dtype=np.float64)
    m = m.reshape(4, 4) if m.size == 16 else m
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ParameterError(f"isosurface: to_world must be a finite 4x4 transform, got "
                             f"shape {m.shape}")
    return m


def parse_props(props) -> IsoSurfaceArgs:
    """Check ``props`` (``mi.Properties`` or dict) and return the typed arguments."""
    check_unknown(props)
    volume = load_volume(props)
    # ---- The cell method, with its own parameters (those of the others are ignored)
    name = check_choice("method", str(get(props, "method", "marmitt")), METHODS)
    method = make_method(name, **{p: get(props, p) for p in METHODS[name].parameters
                                  if get(props, p) is not None})
    normals = make_normals(str(get(props, "normals", "exact")))
    # ---- The traversal: every given traversal parameter is checked by its owner, the
    # chosen traversal takes its own
    name = check_choice("traversal", str(get(props, "traversal", "macrocell")), TRAVERSALS)
    owners = parameter_owners()
    given = {p: get(props, p) for p in owners if get(props, p) is not None}
    for p, value in given.items():
        owners[p].parse(p, value)
    traversal = make_traversal(name, **{p: v for p, v in given.items()
                                        if p in TRAVERSALS[name].parameters})
    inside = check_choice("inside", str(get(props, "inside", "above")), INSIDE)
    return IsoSurfaceArgs(volume=volume, iso=get(props, "iso"), method=method,
                          normals=normals, traversal=traversal,
                          to_world=to_world_matrix(get(props, "to_world")), inside=inside)


__all__ = ["IsoSurfaceArgs", "INSIDE", "PARAMETERS", "METHOD_PARAMETERS", "TRAVERSAL_PARAMETERS",
           "READER_PARAMETERS", "parameters", "parse_props", "NORMALS"]
