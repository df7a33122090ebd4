"""The ``isosurface`` plugin in Mitsuba 3.9.1: a native stand-in for each iso-surface.

Mitsuba 3.9.1 cannot subclass ``mi.Shape`` from Python (its ray tracer would not call a
Python shape), so the registered plugin returns :class:`IsoSurfaceStandIn`: a native mesh
that carries the BSDF and the bounding box but is never hit, holding the
:class:`~isomitsuba.shape.IsoSurface` that the project's integrators intersect
themselves through :mod:`.bridge` (see ``docs/bridge.md``). Once ``IsoSurface`` derives
from ``mi.Shape`` (Mitsuba after 3.9.1), this module goes and the shape registers itself.
"""

from __future__ import annotations

import mitsuba as mi

from .. import parameters
from ..shape import IsoSurface


class IsoSurfaceStandIn(mi.Mesh):
    """Native stand-in for an :class:`~isomitsuba.shape.IsoSurface` in Mitsuba 3.9.1
    scenes.

    A mesh with one degenerate triangle along the iso-surface's bounding-box diagonal:
    it gives the scene the right bounds and carries the BSDF, but Embree never hits a
    zero-area triangle. Integrators of this project find it in ``scene.shapes()`` and
    use :attr:`isosurface` to intersect the real surface.
    """

    #: What it stands in for, made by ``surface_type.from_props(props)`` (a subclass may
    #: place another type with the same API: the bricks of ``isomitsuba.distributed``)
    surface_type = IsoSurface

    def __init__(self, props):
        self.isosurface = self.surface_type.from_props(props)
        mesh_props = mi.Properties()
        for key in props.keys():            # pass the BSDF on, mark everything read
            value = props[key]
            if isinstance(value, mi.BSDF):
                mesh_props["bsdf"] = value
        name = props.id() if props.id() else "isosurface"
        super().__init__(name, 3, 1, mesh_props)
        if props.id():
            self.set_id(props.id())         # so mi.traverse names it like the XML id
        parameters.place_mesh(self)
        # A mesh attribute keeps Mitsuba's loader (optimize=True) from merging stand-ins
        # that share a BSDF into one plain mesh, which would lose their iso-surfaces
        self.add_attribute("vertex_isosurface", 1, [0.0, 0.0, 0.0])
        self.isosurface.bind(self)

    def traverse(self, callback):
        """``mi.traverse``: the BSDF and the iso-surface's ``iso``, ``data``,
        ``to_world`` (:mod:`isomitsuba.parameters`)."""
        parameters.traverse(self, callback)

    def parameters_changed(self, keys=[]):
        parameters.parameters_changed(self, keys)

    def __repr__(self):
        return f"IsoSurfaceStandIn[{self.isosurface}]"


mi.register_shape("isosurface", lambda props: IsoSurfaceStandIn(props))
