"""``mi.traverse`` parameters of an iso-surface and how ``params.update()`` applies them.

Each ``isosurface`` shape of id ``ID`` (the XML ``id`` or the scene dict's key) exposes

=================  ===================  ================================================
key                type                 ``params.update()`` applies it by
=================  ===================  ================================================
``ID.iso``         ``Float`` (1 value)  :meth:`IsoSurface.set_iso`: the empty-space
                                        distances only; opaque, so 0 kernels recompiled
``ID.data``        ``TensorXf`` (Z,Y,X) :meth:`IsoSurface.set_data`: the grid store and
                                        the empty-space structure rebuilt (same shape:
                                        0 recompiles; another shape is refused)
``ID.to_world``    ``Transform4f``      :meth:`IsoSurface.set_to_world`, and the
                                        stand-in's mesh (the scene's bounds) re-placed
``ID.bsdf.*``      the BSDF's own       Mitsuba (as for any shape)
=================  ===================  ================================================

Several iso-surfaces keep their own keys (their ids). The degenerate stand-in mesh's
own buffers (``faces``, ``vertex_positions``, ...) are not exposed: writing them would
change nothing that is rendered.

**How, in Mitsuba 3.9.1.** ``mi.traverse`` and ``SceneParameters.update`` are Python
(``mitsuba/python/util.py``): they call ``node.traverse(callback)`` and
``node.parameters_changed(keys)`` on the Python object, so the stand-in (a Python
subclass of ``mi.Mesh``) overrides both and delegates here. Values are put with
``callback.put(name, value, flags)`` and no C++ type, so ``params[key] = v`` copies
``v`` into the very object held here (``mi.set_property``), which the shape then reads.
C++ code that traverses the scene (e.g. Dr.Jit's frozen functions) sees the C++
``Mesh::traverse`` only. The ``scalar_*`` variants have no such objects (their
``Float`` is a Python ``float``): there the keys are listed but read-only.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

ISO_KEYS = ("iso", "data", "to_world")


class _MeshParameters(mi.TraversalCallback):
    """The values a mesh puts in ``Mesh::traverse`` (name -> (pointer, C++ type))."""

    def __init__(self):
        mi.TraversalCallback.__init__(self)
        self.values = {}

    def put(self, name, value, flags, cpptype=None):
        self.values[name] = (value, cpptype)


def _values(standin):
    """The traversable objects of ``standin``'s iso-surface, made on first use and kept
    as ``IsoSurface.parameters`` (where :mod:`isomitsuba.attach` finds those with
    gradients enabled)."""
    iso = standin.isosurface
    if getattr(iso, "parameters", None) is None:
        iso.parameters = {
            "iso": dr.opaque(mi.Float, iso.iso) if dr.is_jit_v(mi.Float) else iso.iso,
            "data": mi.TensorXf(iso.volume.data),
            "to_world": mi.Transform4f(np.array(iso.to_world.matrix, dtype=np.float32)),
        }
    return iso.parameters


def traverse(standin, callback):
    """``IsoSurfaceStandIn.traverse``: the BSDF, then ``iso``, ``data``, ``to_world``."""
    values = _values(standin)
    flags = +mi.ParamFlags.Differentiable
    if not dr.is_jit_v(mi.Float):
        flags |= mi.ParamFlags.ReadOnly
    callback.put("bsdf", standin.bsdf(), +mi.ParamFlags.Differentiable)
    for key in ISO_KEYS:
        callback.put(key, values[key], flags)


def parameters_changed(standin, keys):
    """``IsoSurfaceStandIn.parameters_changed``: apply the changed iso-surface keys."""
    iso, values = standin.isosurface, _values(standin)
    if "data" in keys:
        iso.set_data(np.array(dr.detach(values["data"])))
    if "to_world" in keys:
        matrix = np.array(dr.detach(values["to_world"].matrix), dtype=np.float64)
        iso.set_to_world(mi.ScalarTransform4d(matrix.reshape(4, 4)))
        place_mesh(standin)
    if "iso" in keys:
        # The traversal reads its own (opaque, detached) copy; the parameter object, and
        # gradients enabled on it, reach the hit through isomitsuba.attach. (A data
        # change keeps the current iso-value: set_data re-applies it.)
        iso.set_iso(float(dr.detach(values["iso"])[0]))


def place_mesh(standin):
    """Lay the stand-in's one degenerate triangle along the iso-surface's bounding-box
    diagonal (min corner, centre, max corner): the scene's bounds, never hit."""
    bb = standin.isosurface.bbox()
    mesh = _MeshParameters()
    mi.Mesh.traverse(standin, mesh)
    positions = np.array([bb.min, 0.5 * (bb.min + bb.max), bb.max], dtype=np.float32)
    for name, value in (("vertex_positions", positions.ravel()),
                        ("faces", np.array([0, 1, 2], dtype=np.uint32))):
        ptr, cpptype = mesh.values[name]
        current = ptr if cpptype is None else mi.get_property(ptr, cpptype, standin)
        new = type(current)(value)
        if cpptype is None:
            mi.set_property(ptr, new)
        else:
            mi.set_property(ptr, cpptype, new)
    mi.Mesh.parameters_changed(standin, ["vertex_positions", "faces"])
