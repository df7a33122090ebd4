"""``mi.traverse`` parameters of an iso-surface and how ``params.update()`` applies them.

Each ``isosurface`` shape of id ``ID`` (the XML ``id`` or the scene dict's key) exposes

=================  ===================  ================================================
key                type                 ``params.update()`` applies it by
=================  ===================  ================================================
``ID.iso``         ``Float`` (1 value)  :meth:`IsoSurface.set_iso`: the empty-space
                                        distances only; opaque, so 0 kernels recompiled
``ID.data``        ``TensorXf`` (Z,Y,X) :meth:`IsoSurface.set_data`: the grid store and
                   float32, made when   the empty-space structure rebuilt (same shape:
                   first read/written   0 recompiles; another shape is refused)
``ID.to_world``    ``Transform4f``      :meth:`IsoSurface.set_to_world`, and the
                                        stand-in's mesh (the scene's bounds) re-placed
``ID.bsdf.*``      the BSDF's own       Mitsuba (as for any shape)
=================  ===================  ================================================

Several iso-surfaces keep their own keys (their ids). The degenerate stand-in mesh's
own buffers (``faces``, ``vertex_positions``, ...) are not exposed: writing them would
change nothing that is rendered.

**``ID.data`` costs no copy until it is used.** The grid store keeps the samples in
their own type (``grid.upload_samples``); a float32 tensor of them would be 4x an
8-bit volume and 2x a 16-bit one. So ``mi.traverse`` puts a :class:`DataParameter`
placeholder, and the tensor is made on the first ``params["ID.data"]`` read or write
(``mi.render(scene, params)`` reads every key): a float32 ``TensorXf`` (Z, Y, X), as
Mitsuba users expect (``dr.enable_grad`` on it, assign to it), exact for every stored
type and *viewing* the store:

===================================  ============================================
stored samples                       ``params["ID.data"]``
===================================  ============================================
float32                              the store's buffer itself: 0 bytes, always
uint8, int8, uint16, int16, float16  an unevaluated Dr.Jit expression widening the
                                     stored samples: 0 bytes until something
                                     evaluates it (``np.array``, printing the
                                     values, a gradient render of it), 4 bytes a
                                     sample after
===================================  ============================================

(Float32 samples scaled by a power of two, ``IsoSurface._upload_grid``, are widened like
the integer types.) ``params.update()`` (its ``dr.schedule`` of every value would
evaluate the view) leaves an unchanged view out, and afterwards points an evaluated one
that has no gradients enabled back at a fresh view (in place: the same object),
releasing the float copy. A write is applied by ``set_data`` (the store becomes
float32); the tensor then views the new store, unless gradients are enabled on it (an
optimizer's variable stays as it is). ``iso``-value and placement gradients read the
store itself (:mod:`isomitsuba.attach`), so only gradients of the samples make the float
copy. Measured (``tests/test_parameters.py`` test08-10): ``mi.traverse`` plus an
``ID.iso`` update of a 256^3 uint8 / uint16 volume took +80 / +96 MiB RSS before (a
float copy, and the memory map's pages it read), +0 now.

**How, in Mitsuba 3.9.1.** ``mi.traverse`` and ``SceneParameters.update`` are Python
(``mitsuba/python/util.py``): they call ``node.traverse(callback)`` and
``node.parameters_changed(keys)`` on the Python object, so the stand-in (a Python
subclass of ``mi.Mesh``) overrides both and delegates here. Values are put with
``callback.put(name, value, flags)`` and no C++ type, so ``params[key] = v`` copies
``v`` into the very object held here (``mi.set_property``), which the shape then reads.
``SceneParameters`` returns the object put there, so a value made on first read needs
its item access, listing and ``update`` wrapped (:func:`install`, once at import; they
act only on ``ID.data`` entries). C++ code that traverses the scene (e.g. Dr.Jit's
frozen functions) sees the C++ ``Mesh::traverse`` only. The ``scalar_*`` variants have
no such objects (their ``Float`` is a Python ``float``): there the keys are listed but
read-only, and ``ID.data`` is a float32 copy made on first read.
"""

from __future__ import annotations

import functools

import drjit as dr
import mitsuba as mi
import numpy as np
from mitsuba.python.util import _jit_id_hash

ISO_KEYS = ("iso", "data", "to_world")


class _MeshParameters(mi.TraversalCallback):
    """The values a mesh puts in ``Mesh::traverse`` (name -> (pointer, C++ type))."""

    def __init__(self):
        mi.TraversalCallback.__init__(self)
        self.values = {}

    def put(self, name, value, flags, cpptype=None):
        self.values[name] = (value, cpptype)


# ---------------------------------------------------------------- ID.data
class DataParameter:
    """``ID.data`` of one iso-surface: nothing until first read or written, then
    :attr:`tensor`, a float32 ``TensorXf`` (Z, Y, X) that views the grid store (see the
    module docstring). In :mod:`mi.traverse`'s parameters the key holds this object
    until then (``SceneParameters`` resolves it: :func:`install`), the tensor after."""

    def __init__(self, iso):
        self.iso = iso
        self.tensor = None          # the TensorXf, once read or written
        self._view_index = None     # the JIT variable of tensor while it is our view

    def resolve(self):
        """:attr:`tensor`, made on first use: the view of the current grid store."""
        if self.tensor is None:
            self.tensor = self.view()
            self._view_index = self.tensor.array.index if dr.is_jit_v(mi.Float) else None
        return self.tensor

    def view(self):
        """A float32 ``TensorXf`` of the store's samples, exact for every stored type:
        the store's own buffer (float32, unscaled: zero-copy), otherwise an unevaluated
        Dr.Jit expression widening the stored samples (no memory until evaluated). In
        scalar variants a float32 copy of the Volume's samples."""
        iso = self.iso
        shape = tuple(iso.volume.data.shape)
        if not dr.is_jit_v(mi.Float):
            return mi.TensorXf(np.asarray(iso.volume.data, dtype=np.float32))
        grid, scale = iso._grid, iso._value_scale
        if grid.dtype == "float32" and scale == 1.0:
            flat = grid.values
        else:
            flat = grid.value(dr.arange(mi.UInt32, int(np.prod(shape))), True)
            if scale != 1.0:
                flat = flat * (1.0 / scale)             # a power of two: exact
        return mi.TensorXf(flat, shape)

    def is_view(self) -> bool:
        """Whether :attr:`tensor` is still our view, detached (not written, no grads)."""
        t = self.tensor
        return (t is not None and dr.is_jit_v(mi.Float) and not dr.grad_enabled(t)
                and t.array.index == self._view_index)

    def rebind(self):
        """Point :attr:`tensor` (in place: whoever holds it sees it) at a fresh view of
        the current store, unless gradients are enabled on it: the float copy a write
        or an evaluation left there is released."""
        if dr.grad_enabled(self.tensor):
            self._view_index = None
            return
        mi.set_property(self.tensor, self.view())
        self._view_index = self.tensor.array.index if dr.is_jit_v(mi.Float) else None

    def release(self):
        """After ``params.update()``: drop the float copy of an evaluated view (e.g. once
        gradients are disabled again), keeping the object. A zero-copy view stays."""
        if self.is_view() and self.tensor.array.state == dr.VarState.Evaluated and \
                self.tensor.array.index != self.iso._grid.values.index:
            self.rebind()


def _data_parameter(entry):
    """The :class:`DataParameter` whose tensor (or itself, unresolved) a
    ``SceneParameters`` entry holds, else None."""
    value, node = entry[0], entry[2]
    if isinstance(value, DataParameter):
        return value
    values = getattr(getattr(node, "isosurface", None), "parameters", None)
    data = values.get("data") if isinstance(values, dict) else None
    return data if isinstance(data, DataParameter) and data.tensor is value else None


# ---------------------------------------------------------------- SceneParameters hooks
def _resolving(method):
    """``SceneParameters.__getitem__`` / ``__setitem__`` that first turn an unresolved
    ``ID.data`` entry into its tensor (not for a write that will be refused: read-only
    in scalar variants)."""
    @functools.wraps(method)
    def wrapper(self, key, *args):
        entry = self.properties.get(key)
        if entry is not None and isinstance(entry[0], DataParameter) and not (
                args and entry[3] & mi.ParamFlags.ReadOnly):
            self.properties[key] = (entry[0].resolve(), *entry[1:])
        return method(self, key, *args)

    wrapper._iso_data = True
    return wrapper


def _listing(method):
    """``SceneParameters.__repr__``: an unresolved ``ID.data`` listed as the
    ``TensorXf`` it becomes, without making it."""
    @functools.wraps(method)
    def wrapper(self):
        shown = mi.SceneParameters(dict(self.properties), self.hierarchy)
        for key, entry in shown.properties.items():
            if isinstance(entry[0], DataParameter):
                shown.properties[key] = (mi.TensorXf(), *entry[1:])
        return method(shown)

    wrapper._iso_data = True
    return wrapper


def _updating(method):
    """``SceneParameters.update``: ``ID.data`` views that nobody changed are kept out of
    the update (whose ``dr.schedule`` of every value would evaluate them, i.e. make the
    float copy), and evaluated views are released after it."""
    @functools.wraps(method)
    def wrapper(self, values=None):
        if values is not None:              # as update() does first
            for k, v in values.items():
                if k in self:
                    self[k] = v
        held = {}
        for key, entry in self.properties.items():
            data = _data_parameter(entry)
            if data is None or isinstance(entry[0], DataParameter) or not data.is_view():
                continue
            read = self.update_candidates.get(key)
            if read is None or read == _jit_id_hash(entry[0]):
                held[key] = entry
        try:
            for key, entry in held.items():
                self.properties[key] = (_data_parameter(entry), *entry[1:])
                self.update_candidates.pop(key, None)
            out = method(self)
        finally:
            self.properties.update(held)
        for entry in self.properties.values():
            data = _data_parameter(entry)
            if data is not None and data.tensor is not None:
                data.release()
        return out

    wrapper._iso_data = True
    return wrapper


def install():
    """Wrap ``mi.SceneParameters``' item access, listing and update for ``ID.data``
    (idempotent; every other entry behaves as before)."""
    cls = mi.SceneParameters
    for name, wrap in (("__getitem__", _resolving), ("__setitem__", _resolving),
                       ("__repr__", _listing), ("update", _updating)):
        if not getattr(getattr(cls, name), "_iso_data", False):
            setattr(cls, name, wrap(getattr(cls, name)))


install()


# ---------------------------------------------------------------- traverse / update
def _values(standin):
    """The traversable objects of ``standin``'s iso-surface, made on first use and kept
    as ``IsoSurface.parameters`` (where :mod:`isomitsuba.attach` finds those with
    gradients enabled); ``data`` is a :class:`DataParameter`."""
    iso = standin.isosurface
    if getattr(iso, "parameters", None) is None:
        iso.parameters = {
            "iso": dr.opaque(mi.Float, iso.iso) if dr.is_jit_v(mi.Float) else iso.iso,
            "data": DataParameter(iso),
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
        value = values[key]
        if key == "data" and value.tensor is not None:
            value = value.tensor
        callback.put(key, value, flags)


def parameters_changed(standin, keys):
    """``IsoSurfaceStandIn.parameters_changed``: apply the changed iso-surface keys."""
    iso, values = standin.isosurface, _values(standin)
    data = values["data"]
    if "data" in keys and data.tensor is not None:
        iso.set_data(np.array(dr.detach(data.tensor)))
        # The tensor now views the new store (float32: zero-copy), unless gradients
        # are enabled on it: the written tensor stays the caller's alone
        data.rebind()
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
