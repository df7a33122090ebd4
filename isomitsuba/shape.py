"""The ``isosurface`` shape: a level set of a trilinearly interpolated volume, ray cast
directly (no triangle mesh in between).

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - filename
     - string
     - Volume file in any format of ``docs/volumes.md``: ``.den`` (VolPack), ``.vol``
       (Mitsuba grid volume), ``.npy``, ``FILE.npz:array``, NRRD, NIfTI and nibabel's
       other formats, raw (``name_WxHxD_dtype.raw``), a DICOM series (a folder or one
       of its files), MetaImage, TIFF, HDF5 ``FILE.h5:/dataset``. Relative paths are
       resolved like any Mitsuba file. Exactly one of ``filename`` and ``data`` is
       required.
   * - dims, dtype, byteorder
     - string
     - Raw files only, when the name does not say (``name_WxHxD_dtype.raw``):
       ``"X,Y,Z"`` (or ``"XxYxZ"``) samples, a numpy dtype name (``uint8``,
       ``uint16``, ``float32``, ...) and ``"<"`` / ``">"``. (Default: from the name)
   * - channel
     - integer
     - Files with several channels (NRRD, NIfTI, TIFF, MetaImage, ...): the one to
       use. (Default: refused)
   * - nan
     - float or string
     - The value of NaN / +-inf samples, e.g. the background outside a resampled
       scan's field of view, or ``"min"``: the smallest finite sample. (Default: such
       samples are refused)
   * - cap
     - boolean
     - Close surfaces that reach the grid boundary: the volume is padded by one node
       of its minimum on every side (one grid step further out), for every method and
       traversal; the valid iso-values stay the same. (Default: false)
   * - data
     - tensor
     - Samples in tensor order (Z, Y, X), e.g. ``mi.TensorXf(array)`` in a Python dict.
   * - iso
     - float
     - Iso-value; must lie strictly inside the data range. (Default: middle of the range)
   * - spacing
     - float or vector
     - Node spacing along (X, Y, Z) in object units, for anisotropic voxels (one
       number, a vector, or a string ``"1,1,2"``); overrides the file's. (Default: from
       the file, else 1)
   * - method
     - string
     - Intersection method: ``marmitt`` (exact: split at the cubic's extrema, refine),
       ``schwarze`` (closed-form cubic roots), ``neubauer`` (repeated linear
       interpolation), ``linear``, ``midpoint``; see ``isomitsuba/cell``.
       (Default: ``marmitt``)
   * - iterations
     - integer
     - ``neubauer`` only: linear interpolation steps. (Default: 3)
   * - eps
     - float
     - ``schwarze`` only: threshold below which the leading coefficient and the
       discriminant count as zero, relative to their scale. (Default: 1e-5)
   * - normals
     - string
     - ``exact`` (analytic gradient of the cell's interpolant), ``grid`` (central
       differences at vertices, trilinearly interpolated) or ``smooth`` (gradient of a
       virtual voxel centred on the hit). (Default: ``exact``)
   * - traversal
     - string
     - ``dda`` (every cell), ``macrocell`` (DDA that leaps over empty min-max
       bricks), ``octree`` (min-max octree of ``depth`` levels), ``nested`` (nested
       min-max grids with refinement ``factors``), ``march`` (the study's stepping ray,
       fixed ``step``).
       (Default: ``macrocell``)
   * - brick
     - integer
     - Cells per brick edge for ``macrocell``, a power of two. The traversal leaps over
       cubes of empty bricks (Chebyshev distance field, rebuilt per iso-value).
       (Default: 2, chosen in ``docs/results-core.md``)
   * - levels
     - string
     - ``macrocell`` only: ``1`` (a Chebyshev distance per brick, rebuilt per
       iso-value), ``2`` (per brick iso-independent (min, max) codes compared in the
       kernel, under coarse bricks whose distances alone are rebuilt per iso-value:
       iso changes in milliseconds at any size) or ``auto`` (two levels above 2^18
       bricks, i.e. volumes over 128^3 at brick 2). (Default: ``auto``)
   * - coarse
     - string
     - ``macrocell`` with two levels: cells per coarse brick edge, a power of two
       larger than ``brick``, or ``auto`` (>= 4 ``brick``, at most 64 coarse bricks
       per axis). (Default: ``auto``)
   * - depth
     - integer
     - ``octree`` only: levels below the root, nodes of 2^depth ... 2 cells. (Default: 4)
   * - factors
     - string
     - ``nested`` only: refinement factor of each level, coarsest first, powers of two
       (``"4,4"``: grids of 16^3- and 4^3-cell bricks). (Default: ``"4,4"``)
   * - step
     - float
     - ``march`` only: sampling step in cells. (Default: 0.5)
   * - inside
     - string
     - Which side of the iso-value is the object's inside: ``above`` (values above
       ``iso``: dense tissue in CT/MRI) or ``below`` (values below: distance fields,
       ``|p|``). Normals point out of it, so one-sided BSDFs (``diffuse``,
       ``conductor``) show their front from outside and a ``dielectric`` holds its
       glass inside. (Default: ``above``)
   * - to_world
     - transform
     - Object-to-world transform. Object space is the volume's own frame: node
       (i, j, k) at ``origin + (i, j, k) * spacing``, ``origin`` from the file (e.g. a
       ``.vol`` bounding box), else 0. (Default: identity)
   * - (bsdf)
     - BSDF
     - The surface's BSDF. (Default: ``diffuse``)

Parameters that belong to another method or traversal than the chosen one (e.g.
``eps`` with ``method="marmitt"``) are accepted and ignored (a traversal's are still
checked), so that one scene template can expose them all; unknown names are errors.
The properties are parsed once into typed values (:mod:`isomitsuba.shape_props`):
``IsoSurface(props)`` is ``IsoSurface.from_props(props)``, and the constructor also
takes the typed values directly (``IsoSurface(volume, iso=..., method=..., ...)``).

Normals point out of the inside (``n = -grad f / |grad f|`` for ``inside="above"``, the
default: towards lower values; ``+grad f / |grad f|`` for ``"below"``).

``mi.traverse(scene)`` lists ``ID.iso``, ``ID.data``, ``ID.to_world`` and the BSDF's
parameters (``ID``: the shape's id); ``params.update()`` applies them
(:mod:`isomitsuba.parameters`; ``ID.data`` is made on first use, a float32 view of the
samples: no copy of the volume until evaluated). In ``llvm_ad_*`` variants they are differentiable:
``mi.render(scene, params)`` then ``dr.forward`` / ``dr.backward`` through ``isodirect``,
``isopath`` and ``isoaov``; the intersection is detached and the hit point and normal
re-attached by the implicit function theorem (:mod:`isomitsuba.attach`). **Silhouettes
and other visibility changes are not differentiated** (``docs/differentiable.md``).

In XML::

    <shape type="isosurface">
        <string name="filename" value="brainsmall.den"/>
        <float name="iso" value="35"/>
        <bsdf type="diffuse"/>
    </shape>

In Python::

    mi.load_dict({"type": "isosurface", "data": mi.TensorXf(array), "iso": 0.5})

**Mitsuba 3.9.1 bridge.** :class:`IsoSurface` implements the Python-shape API that
Mitsuba adopts after 3.9.1 (``bbox``, ``primitive_count``, ``ray_intersect_preliminary``,
``compute_surface_interaction``, ``ray_test``); changing its base class to ``mi.Shape``
makes it a true shape. 3.9.1 cannot call Python shapes from its ray tracer, so the
registered plugin returns :class:`~isomitsuba.integrators.standin.IsoSurfaceStandIn`
(next to the bridge that uses it), a native mesh that carries the
BSDF and the bounding box but whose single triangle is degenerate (never hit); the
project's integrators find stand-ins in the scene and intersect their iso-surfaces
themselves (see ``docs/bridge.md``).
"""

from __future__ import annotations

import weakref

import drjit as dr
import mitsuba as mi
import numpy as np

from . import attach
from .cell import make_method
from .grid import (CORNERS, VALUE_EXP, GridStore, host_samples, pow2_scale, trilinear,
                   upload, upload_samples)
from .normals import make_normals
from .normals.exact import exact_gradient
from .errors import ParameterError, check_choice
from .shape_props import (INSIDE, METHOD_PARAMETERS, PARAMETERS,  # noqa: F401
                          READER_PARAMETERS, IsoSurfaceArgs, parse_props, to_world_matrix)
from .traversal import TRAVERSALS, make_traversal  # noqa: F401  (TRAVERSALS: re-export)
from .traversal.macrocell import (DEFAULT_BRICK, MinMaxBricks, clip_box,  # noqa: F401
                                  occupied_box)
from .volume import Volume

# Brick size of the box that rays are clipped to per iso-value (all traversals alike, so
# that they enter the grid at the same point and stay bit-identical)
OCCUPIED_BRICK = 2


# Grid stores per Volume (while it lives), normal estimator name and variant: (grid
# store, its min-max bricks, the value scale)
_GRIDS = weakref.WeakKeyDictionary()


class IsoSurface:
    """Iso-surface of a volume, written to Mitsuba's Python-shape API (see module doc).

    ``IsoSurface(volume, *, iso=None, method="marmitt", normals="exact",
    traversal="macrocell", to_world=None)``: ``volume`` a :class:`~isomitsuba.volume.Volume`
    (or a (Z, Y, X) array), ``iso`` the iso-value (default: the middle of the data
    range), ``method`` / ``normals`` / ``traversal`` a registry name or an instance
    (:mod:`isomitsuba.cell`, :mod:`isomitsuba.normals`, :mod:`isomitsuba.traversal`),
    ``to_world`` the object -> world transform (a Mitsuba transform or a 4 x 4 array).
    ``IsoSurface(props)`` with a ``mi.Properties`` or a dict of the scene keys is
    :meth:`from_props`.

    Attributes: ``volume``; ``method``, ``normals``, ``traversal`` (the names);
    ``cell_method``, ``normal_estimator``, ``grid_traversal`` (the instances); ``iso``
    (the current iso-value); ``spawn_floor`` (world units); ``shape_ptr`` (the shape
    pointer hits report).
    """

    # What no primal kernel reads: the iso-value as a Python number (kernels read the
    # opaque ``_iso``) and the ``mi.traverse`` values (read only where gradients are
    # enabled, isomitsuba.attach; they reach the kernels through set_iso / set_data /
    # set_to_world): a frozen frame need not record again when they change
    # (isomitsuba.integrators.frozen)
    FROZEN_SKIP = ("_iso_value", "parameters")
    # Its trace is Dr.Jit operations only, no host round trip, so a frame may be
    # recorded and replayed (distributed.composite.BrickedSurface asks workers instead)
    FREEZABLE = True

    def __init__(self, volume, *, iso=None, method="marmitt", normals="exact",
                 traversal="macrocell", to_world=None, inside="above"):
        if isinstance(volume, dict) or isinstance(volume, getattr(mi, "Properties", ())):
            args = parse_props(volume)
            volume, iso, method, normals, traversal, to_world, inside = (
                args.volume, args.iso, args.method, args.normals, args.traversal,
                args.to_world, args.inside)
        self.volume = volume if isinstance(volume, Volume) else Volume(np.asarray(volume))
        self.cell_method = make_method(method) if isinstance(method, str) else method
        self.normal_estimator = make_normals(normals) if isinstance(normals, str) else normals
        self.grid_traversal = (make_traversal(traversal) if isinstance(traversal, str)
                               else traversal)
        self.method = self.cell_method.name
        self.normals = self.normal_estimator.name
        self.traversal = self.grid_traversal.name
        self.inside = check_choice("inside", str(inside), INSIDE)
        lo, hi = self.volume.value_range
        iso = self.volume.check_iso(0.5 * (lo + hi) if iso is None else iso)

        self.set_to_world(to_world)
        self._grid = self._build_grid()
        # Iterations a traversal loop may take (opaque: no kernel per grid size); a lane
        # that reaches it ends with no hit and is counted (traversal_exhausted)
        self.step_budget = self.grid_traversal.step_budget(self.volume.shape_xyz)
        self._budget = dr.opaque(mi.UInt32, self.step_budget)
        self.set_iso(iso)
        # mi.traverse parameters (isomitsuba.parameters), made when first traversed
        self.parameters = None
        # Hits report this shape pointer (the stand-in in 3.9.1); none until bound
        self._no_shape = dr.zeros(mi.ShapePtr) if dr.is_jit_v(mi.Float) else None
        self._shape_ptr = self._no_shape

    @classmethod
    def from_props(cls, props) -> "IsoSurface":
        """The iso-surface of a ``mi.Properties`` or a dict with the scene keys (see
        the module doc; :func:`~isomitsuba.shape_props.parse_props` checks them)."""
        args: IsoSurfaceArgs = parse_props(props)
        return cls(args.volume, iso=args.iso, method=args.method, normals=args.normals,
                   traversal=args.traversal, to_world=args.to_world, inside=args.inside)

    # ------------------------------------------------------------------ setup
    def _build_grid(self) -> GridStore:
        """Upload what the chosen normal estimator and traversal read, once per volume:
        shapes of one :class:`Volume` (e.g. several iso-surfaces of one file) share the
        grid store and the min-max bricks (:data:`_GRIDS`); each traversal builds its
        own structures from the shared bricks."""
        key = (self.normal_estimator.name, mi.variant())
        shared = _GRIDS.setdefault(self.volume, {}).get(key)
        if shared is not None:
            grid, self._bricks, self._value_scale = shared
            self.grid_traversal.build(self._bricks.values, self._bricks)
        else:
            grid = self._upload_grid()
            _GRIDS[self.volume][key] = (grid, self._bricks, self._value_scale)
        self.grid_traversal.bind_grid(grid)
        return grid

    def _upload_grid(self) -> GridStore:
        v = self.volume.data
        # ---- float32 extremes: samples beyond [2^-32, 2^32] in magnitude are scaled by
        # a power of two (exact, and a no-op for ordinary data) so that corner
        # differences, cubic coefficients and squared gradients stay finite; the
        # iso-value is scaled alike (set_iso)
        lo, hi = self.volume.value_range
        self._value_scale = float(pow2_scale(max(abs(lo), abs(hi)), -VALUE_EXP, VALUE_EXP))
        if self._value_scale != 1.0:
            v = v * np.float32(self._value_scale)
        # ---- One copy of the samples: file (a memory map) or tensor -> the device buffer;
        # what the CPU builds from them next reads that buffer (zero-copy on LLVM), so
        # the file's pages are touched once (grid.upload_samples, docs/volumes.md)
        values, dtype = upload_samples(v)
        host = host_samples(values, dtype, v.shape)
        v = v if host is None else host
        extra = {k: upload(a) for k, a in self.normal_estimator.precompute(v).items()}
        grid = GridStore(values=values, shape_xyz=self.volume.shape_xyz, dtype=dtype,
                         **extra)
        # Min-max bricks on the CPU, built per size on first use: the clip box of every
        # traversal (OCCUPIED_BRICK) and the traversal's own structures
        self._bricks = MinMaxBricks(v)
        self.grid_traversal.build(v, self._bricks)
        dr.eval(grid.values, grid.gradients)
        return grid

    def set_to_world(self, to_world=None):
        """Place the grid: grid space -> object space (spacing) -> world (``to_world``,
        a transform or 4x4 matrix; None: identity). Every placement is an opaque kernel
        input, so moving the shape compiles nothing."""
        self.to_world = mi.ScalarTransform4d(to_world_matrix(to_world))
        self._grid_to_world_s = self.to_world @ \
            mi.ScalarTransform4d(self.volume.grid_to_object())
        # Opaque, so that moving the shape does not bake constants into the kernel. The
        # ray setup runs in float64: a camera ~200 cells away would otherwise lose
        # ~1e-5 cells to rounding before the traversal even starts. Suffixes: 64 for
        # float64 transforms, 32 for float32 ones, _s for the scalar (CPU) original.
        self._to_grid64 = mi.Transform4d(self._grid_to_world_s.inverse())
        self._grid_to_world32 = mi.Transform4f(
            np.array(self._grid_to_world_s.matrix, dtype=np.float32))
        self._grid_to_world64 = mi.Transform4d(self._grid_to_world_s)
        self._to_grid32 = mi.Transform4f(np.array(self._grid_to_world_s.inverse().matrix,
                                                  dtype=np.float32))
        dr.make_opaque(self._to_grid64, self._grid_to_world32, self._grid_to_world64,
                       self._to_grid32)

        # The largest world length of a unit grid step (spectral norm), for hit_error
        self._stretch = float(np.linalg.norm(
            np.array(self._grid_to_world_s.matrix, dtype=np.float64)[:3, :3], 2))
        # World distance a spawned ray needs beyond 2 hit_error (see cell/base.py)
        self.spawn_floor = self.cell_method.spawn_floor * self._stretch

    def set_data(self, data):
        """Replace the samples (an array or tensor in tensor order (Z, Y, X)), keeping
        the spacing, origin, placement and iso-value (which must still lie inside the
        new data range). The grid store and the traversal's structures are rebuilt; for
        samples of the same shape no kernel is recompiled."""
        data = np.asarray(data, dtype=np.float32)
        old = self.volume
        if data.shape != old.data.shape:
            raise ParameterError(f"isosurface: new data must have the shape "
                                 f"{old.data.shape} (Z, Y, X) of the old, got {data.shape}")
        self.volume = old._derived(data, to_object=old.grid_to_object())
        self._grid = self._build_grid()
        self.set_iso(self._iso_value)

    def host_samples(self) -> np.ndarray:
        """The volume's samples ((Z, Y, X), in their stored type) for work on the CPU
        (histograms, statistics) without reading a memory-mapped file again: the grid
        store's zero-copy host view where the device memory is host memory (LLVM) and
        the samples are stored unscaled, else the Volume's data (which, for a file,
        touches its pages again: they then count in the process's memory)."""
        if self._value_scale == 1.0:
            view = host_samples(self._grid.values, self._grid.dtype, self.volume.data.shape)
            if view is not None:
                return view
        return self.volume.data

    @property
    def brick(self) -> int:
        """Cells per brick edge of the ``macrocell`` traversal; 0 for the others."""
        return getattr(self.grid_traversal, "brick", 0) if self.traversal == "macrocell" \
            else 0

    @property
    def iso(self) -> float:
        """The current iso-value."""
        return self._iso_value

    def set_iso(self, iso: float):
        """Change the iso-value (must lie strictly inside the data range).

        The value is an opaque kernel input, so no kernel is recompiled. Only what the
        traversal derives from the iso-value is rebuilt (``macrocell``: the empty-space
        distances, numpy on the iso-independent min-max bricks, one byte per brick
        uploaded, or per coarse brick with two levels), and the box of the bricks that
        may hold the surface, to which rays are clipped (coarse bricks first in large
        volumes: :func:`~isomitsuba.traversal.macrocell.clip_box`).
        """
        self._iso_value = self.volume.check_iso(iso)
        # In the grid store's units (scaled like the samples: _build_grid)
        iso_grid = self._iso_value if self._value_scale == 1.0 else \
            float(np.float32(self._iso_value) * np.float32(self._value_scale))
        self._iso = dr.opaque(mi.Float, iso_grid)
        lo, hi = clip_box(self._bricks, iso_grid, OCCUPIED_BRICK, self.volume.shape_xyz)
        if dr.is_jit_v(mi.Float):
            self._occupied = (dr.opaque(mi.Vector3d, lo), dr.opaque(mi.Vector3d, hi))
        else:
            self._occupied = (mi.Vector3d(lo), mi.Vector3d(hi))
        self.grid_traversal.set_iso(iso_grid)

    def bind(self, shape):
        """Report hits as belonging to ``shape`` (the native stand-in in 3.9.1)."""
        self._shape_ptr = mi.ShapePtr(shape) if dr.is_jit_v(mi.Float) else shape

    @property
    def shape_ptr(self):
        """The shape pointer that hits report in ``si.shape`` (``mi.ShapePtr``; the bound
        stand-in, or a null pointer before :meth:`bind`)."""
        return self._shape_ptr

    def unbind(self):
        """Report hits with no shape: a fresh null ``mi.ShapePtr`` for ``si.shape`` (and
        for misses). For callers that attach hits to a shape of their own (the
        distributed bricks: the client's composite); :meth:`bind` undoes it."""
        self._no_shape = dr.zeros(mi.ShapePtr) if dr.is_jit_v(mi.Float) else None
        self._shape_ptr = self._no_shape

    # --------------------------------------------------------- shape interface
    def bbox(self):
        """World-space bounds (a ``ScalarBoundingBox3f``)."""
        # Scalar variants have no separate Scalar* bounding box type
        bb = getattr(mi, "ScalarBoundingBox3f", mi.BoundingBox3f)()
        for corner in CORNERS:
            p = self._grid_to_world_s @ mi.ScalarPoint3d(
                [c * (n - 1) for c, n in zip(corner, self.volume.shape_xyz)])
            bb.expand(mi.ScalarPoint3f(p))
        return bb

    def primitive_count(self) -> int:
        return 1

    def _grid_ray(self, ray):
        """The ray in grid space, in float64; same parameter t as in world space.
        Detached: the intersection is not differentiated (see isomitsuba.attach)."""
        o, d = (dr.detach(ray.o), dr.detach(ray.d)) if dr.is_diff_v(mi.Float) else \
            (ray.o, ray.d)
        return self._to_grid64 @ mi.Point3d(o), self._to_grid64 @ mi.Vector3d(d)

    def ray_intersect_preliminary(self, ray, prim_index=0, active=True):
        """First hit along ``ray`` within ``[0, ray.maxt]`` (``t = inf`` where none)."""
        return self._trace(ray, active)[0]

    def traversal_steps(self, ray, active=True):
        """Loop iterations of the traversal per ray (cells tested plus empty-space leaps,
        or samples for ``march``): the cost measure of the benchmarks."""
        return self._trace(ray, active)[1]

    def traversal_exhausted(self, ray, active=True):
        """Rays whose traversal loop ran out of its step budget (:attr:`step_budget`)
        and so ended with no hit: never one unless a step fails to advance (a bug)."""
        return self._trace(ray, active)[2]

    def ray_intersect_block(self, ray, cell, radius=1, active=True):
        """First hit of ``ray`` among the cells within ``radius`` cells (Chebyshev) of
        ``cell`` (the node index a hit reports as ``prim_index``), ``t = inf`` where
        none: the direct intersection of the study's hit-reuse multisampling, which
        tests sub-pixel rays against the cells around the pixel's primary hit only."""
        c = mi.Vector3d(self._grid.cell_of(cell))
        top = mi.Vector3d([n - 1 for n in self.volume.shape_xyz])
        box = (dr.maximum(c - radius, 0), dr.minimum(c + (radius + 1), top))
        return self._trace(ray, active, box)[0]

    def _trace(self, ray, active, box=None, test_only=False):
        """(preliminary intersection, traversal steps, budget exhausted) of ``ray``;
        ``box`` (grid-space corners, per lane) limits the search further to a part of
        the grid; ``test_only``: only whether there is a hit (a mask), not where. Not
        differentiated (AD suspended; hits are attached afterwards by
        isomitsuba.attach)."""
        with dr.suspend_grad():
            return self._trace_detached(ray, active, box, test_only)

    def _trace_detached(self, ray, active, box=None, test_only=False):
        o64, d64 = self._grid_ray(ray)
        active = mi.Bool(active)

        # ---- Unit direction in grid space (float64): the loop measures the ray in
        # cells, so cubic coefficients and tolerances do not scale with |d|; a zero
        # (or non-finite) direction is a miss
        d_len = dr.norm(d64)
        active &= (d_len > 0) & dr.isfinite(d_len)
        inv_len = dr.rcp(d_len)
        for a in range(3):          # per axis, as below
            active &= dr.isfinite(o64[a])
        d64 = mi.Vector3d(*(d64[a] * inv_len for a in range(3)))

        # ---- Clip the ray to the box of the bricks that may hold the surface (float64,
        # once per ray): what lies outside it needs no traversal
        lo, hi = self._occupied
        if box is not None:
            lo, hi = dr.maximum(box[0], lo), dr.minimum(box[1], hi)
        # One axis at a time: scalar Dr.Jit ops trace in about half the time of vector
        # ones (~35 us a frame here), and dr.minimum / maximum give the same result in
        # any order
        t_near, t_far = mi.Float64(0), mi.Float64(ray.maxt) * d_len
        for a in range(3):
            o_a, d_a, lo_a, hi_a = o64[a], d64[a], lo[a], hi[a]
            inv_d = dr.rcp(d_a)
            t0, t1 = (lo_a - o_a) * inv_d, (hi_a - o_a) * inv_d
            # A ray parallel to the slab is inside it everywhere or nowhere
            flat, inside = d_a == 0, (o_a >= lo_a) & (o_a <= hi_a)
            t_near = dr.maximum(t_near, dr.select(flat, dr.select(inside, -dr.inf, dr.inf),
                                                  dr.minimum(t0, t1)))
            t_far = dr.minimum(t_far, dr.select(flat, dr.select(inside, dr.inf, -dr.inf),
                                                dr.maximum(t0, t1)))
        active &= t_near <= t_far

        # ---- Traverse in float32 from the entry point; the traversal calls the cell
        # method for the hit (in float64 from the entry)
        o_e64 = mi.Vector3d(*(dr.fma(d64[a], t_near, o64[a]) for a in range(3)))
        o_e, d = mi.Vector3f(o_e64), mi.Vector3f(d64)
        s_end = mi.Float(t_far - t_near)
        if test_only:
            # A shadow ray: the traversal's bracket inside [0, maxt] is the answer
            return self.grid_traversal.occluded(
                self._grid, self.cell_method, o_e64, d64, o_e, d, s_end, self._iso,
                active, self._budget)
        found, cell, s_hit, steps, exhausted = self.grid_traversal.find(
            self._grid, self.cell_method, o_e64, d64, o_e, d, s_end, self._iso, active,
            self._budget)
        s64 = t_near + s_hit

        # ---- Back to the world ray's parameter; keep the float32 rounding residual
        t64 = s64 * dr.rcp(d_len)
        t = mi.Float(t64)
        found &= t <= ray.maxt
        pi = dr.zeros(mi.PreliminaryIntersection3f)
        pi.valid = found
        pi.t = dr.select(found, t, dr.inf)
        # prim_uv.x carries t64 - t, so that the surface interaction can place the hit
        # point to float64 accuracy (a float32 t ~1e5 cells away is off by ~4e-3 cells)
        pi.prim_uv = mi.Point2f(mi.Float(t64 - mi.Float64(t)), 0)
        pi.prim_index = dr.select(found, self._grid.node_index(cell), 0)
        if dr.is_jit_v(mi.Float):
            pi.shape = dr.select(found, self._shape_ptr, self._no_shape)
        elif found and self._shape_ptr is not None:
            pi.shape = self._shape_ptr
        return pi, dr.select(active, steps, 0), active & exhausted

    def ray_test(self, ray, active=True):
        """Whether ``ray`` hits the surface within ``[0, ray.maxt]``: the traversal's
        bracket, without placing the hit in it (which shadow rays have no use for)."""
        return self._trace(ray, active, test_only=True) & active

    # Misses of compute_surface_interaction are the escaped ray's interaction (JIT
    # variants): bridge.ray_intersect then needs no select against one
    escaped_misses = True

    def compute_surface_interaction(self, ray, pi, ray_flags=int(mi.RayFlags.All),
                                    recursion_depth=0, active=True):
        """Surface interaction at the preliminary hit ``pi``; normals point out of the
        inside (to lower values for ``inside="above"``, to higher for ``"below"``).
        Where ``pi`` is no hit or ``active`` is off, the interaction is the escaped
        ray's, as Mitsuba's scene queries return it: ``t = inf``, ``wi = -ray.d``, the
        ray's time and wavelengths, zeros elsewhere (in JIT variants)."""
        active = mi.Bool(active) & pi.is_valid()
        # Without AD unless the ray or the hit carries gradients (a differentiated
        # camera: the fallback normal and wi follow ray.d): the rest is detached (grid,
        # placement, the traced hit), and AD-tracked ops cost ~1.7x to trace
        with dr.suspend_grad(when=not dr.grad_enabled(ray, pi)):
            si = self._surface_interaction(ray, pi, active)
        if dr.is_diff_v(mi.Float) and attach.enabled(self):   # gradients: isomitsuba.attach
            si = attach.attach(self, ray, si, active)
        if hasattr(si, "p_err"):            # Mitsuba after 3.9.1: the hit's error bound
            si.p_err = self.hit_error(si, active)
        if dr.is_jit_v(mi.Float):
            si = self._escaped_where_missed(si, active)
        return si

    def _escaped_where_missed(self, si, active):
        """``si`` with zeros where not ``active`` (``t``, ``wi``, ``time`` and
        ``wavelengths`` are the escaped ray's there already), per component: scalar ops
        trace faster (see traversal/dda.py)."""
        def keep(v):
            return type(v)(*(dr.select(active, c, 0) for c in v))
        si.p, si.n, si.uv = keep(si.p), keep(si.n), keep(si.uv)
        frame = si.sh_frame
        si.sh_frame = mi.Frame3f(keep(frame.s), keep(frame.t), keep(frame.n))
        si.dp_du, si.dp_dv = si.sh_frame.s, si.sh_frame.t
        si.shape = dr.select(active, si.shape, self._no_shape)
        si.prim_index = dr.select(active, si.prim_index, 0)
        return si

    def _surface_interaction(self, ray, pi, active):
        """:meth:`compute_surface_interaction` before the gradients are attached."""
        o, d = self._grid_ray(ray)
        # t to float64 accuracy (see _trace), so the point lies on the surface
        t64 = mi.Float64(pi.t) + mi.Float64(pi.prim_uv.x)
        # One axis at a time: scalar ops trace faster (see traversal/dda.py)
        p_grid64 = mi.Point3d(*(dr.fma(d[a], t64, o[a]) for a in range(3)))
        p_grid = mi.Vector3f(p_grid64)
        cell = self._grid.cell_of(pi.prim_index)
        u = mi.Vector3f(*(dr.clip(p_grid[a] - mi.Float(cell[a]), 0, 1) for a in range(3)))

        grad = self._gradient(cell, u, p_grid, active)
        # Out of the inside: down the gradient where values above iso are inside
        if self.inside == "below":
            grad = -grad
        n = self._grid_to_world32 @ mi.Normal3f(-grad[0], -grad[1], -grad[2])
        # A vanishing gradient (flat cell) has no direction: face the ray instead (per
        # axis: dr.normalize(v) is v * dr.rsqrt(dr.squared_norm(v)))
        r_n, r_d = dr.rsqrt(dr.squared_norm(n)), dr.rsqrt(dr.squared_norm(ray.d))
        n = [n[a] * r_n for a in range(3)]
        finite = dr.isfinite(n[0]) & dr.isfinite(n[1]) & dr.isfinite(n[2])
        n = mi.Normal3f(*(dr.select(finite, n[a], -(ray.d[a] * r_d)) for a in range(3)))

        si = dr.zeros(mi.SurfaceInteraction3f)
        si.t = dr.select(active, pi.t, dr.inf)
        si.p = mi.Point3f(self._grid_to_world64 @ mi.Point3d(p_grid64))
        si.n = mi.Normal3f(n)
        si.sh_frame = mi.Frame3f(si.n)
        si.dp_du, si.dp_dv = si.sh_frame.s, si.sh_frame.t
        si.uv = mi.Point2f(u.x, u.y)
        # Escaped rays carry the world-space -d, as Mitsuba's own interactions do
        si.wi = dr.select(active, si.to_local(-ray.d), -ray.d)
        si.shape = pi.shape
        si.prim_index = pi.prim_index
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        return si

    def hit_error(self, si, active=True):
        """World-space bound on the distance of the hit point ``si.p`` from the
        iso-surface (what a spawned ray's origin must clear).

        In the cell of the hit (``si.prim_index``), first order: the field's residual
        at the point plus its float32 evaluation error (``4e-6`` of the cell's largest
        ``|corner - iso|``, the backward error of ``docs/robustness.md``) over the
        gradient, plus the rounding of the grid coordinates; capped at the cell
        diagonal (every method's hit lies in a cell that the surface crosses). Times
        the grid's largest world stretch, plus the float32 rounding of ``si.p``."""
        active = mi.Bool(active)
        cell = self._grid.cell_of(si.prim_index)
        # float32 suffices: its rounding moves u by ~2^-24 |p_grid|, which the
        # coordinate term below covers
        p_grid = self._to_grid32 @ si.p
        u = dr.clip(p_grid - mi.Vector3f(cell), 0, 1)
        c = self._grid.corners(cell, self._iso, active)
        f = trilinear(c, u)
        scale = c[0]
        for v in c:
            scale = dr.maximum(scale, dr.abs(v))
        g = dr.norm(mi.Vector3f(exact_gradient(c, u)))
        coords = mi.Float(dr.max(dr.abs(p_grid)))
        # rcp, not '/': a flat cell (g == 0) gives inf (capped below), not an exception
        # in scalar variants
        cells = (dr.minimum((dr.abs(f) + 4e-6 * scale) * dr.rcp(g), dr.sqrt(3))
                 + coords * 2.0 ** -22)
        cells = dr.select(dr.isfinite(cells), cells, dr.sqrt(3))
        world = dr.max(dr.abs(si.p)) * 2.0 ** -23
        return dr.select(active, cells * self._stretch + world, 0)

    @dr.syntax
    def _gradient(self, cell, u, p_grid, active):
        """Field gradient (grid units) at the hit by the chosen normal estimator, where
        ``active`` (a symbolic `if`: packets without a hit skip the gathers)."""
        grad = mi.Vector3f(0)
        # Read-only inputs excluded from the `if`'s state (see Method.place_found)
        if dr.hint(active, exclude=[self, cell, u, p_grid]):
            grad = mi.Vector3f(self.normal_estimator.gradient(self._grid, cell, u, p_grid,
                                                              self._iso, active))
        return grad

    def __repr__(self):
        return (f"IsoSurface[iso={self.iso}, method={self.method}, normals={self.normals}, "
                f"traversal={self.grid_traversal.describe()}, {self.volume}]")


def __getattr__(name):
    # Compatibility: the 3.9.1 stand-in moved next to the bridge that uses it
    if name == "IsoSurfaceStandIn":
        from .integrators.standin import IsoSurfaceStandIn
        return IsoSurfaceStandIn
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["IsoSurface", "OCCUPIED_BRICK", "TRAVERSALS", "PARAMETERS",
           "METHOD_PARAMETERS", "READER_PARAMETERS", "DEFAULT_BRICK"]
