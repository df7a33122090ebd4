"""The ``isosurface`` shape: a level set of a trilinearly interpolated volume, ray cast
directly (no triangle mesh in between).

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - filename
     - string
     - Volume file (``.den``, ``.vol``, ``.npy``); relative paths are resolved like any
       Mitsuba file. Exactly one of ``filename`` and ``data`` is required.
   * - dims, dtype, byteorder
     - string
     - Raw files only, when the name does not say (``name_WxHxD_dtype.raw``):
       ``"X,Y,Z"`` (or ``"XxYxZ"``) samples, a numpy dtype name (``uint8``, ``uint16``, ``float32``,
       ...) and ``"<"`` / ``">"``. (Default: from the file name)
   * - channel
     - integer
     - NRRD / NIfTI files with several channels: the one to use. (Default: refused)
   * - data
     - tensor
     - Samples in tensor order (Z, Y, X), e.g. ``mi.TensorXf(array)`` in a Python dict.
   * - iso
     - float
     - Iso-value; must lie strictly inside the data range. (Default: middle of the range)
   * - spacing
     - float or vector
     - Node spacing along (X, Y, Z) in object units, for anisotropic voxels; overrides
       the file's. (Default: from the file, else 1)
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
       (Default: 2, the fastest on BrainSmall in ``scripts/bench_core.py``)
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
``eps`` with ``method="marmitt"``) are accepted and ignored, so that one scene template
can expose them all; unknown names are errors.

Normals point out of the inside (``n = -grad f / |grad f|`` for ``inside="above"``, the
default: towards lower values; ``+grad f / |grad f|`` for ``"below"``).

``mi.traverse(scene)`` lists ``ID.iso``, ``ID.data``, ``ID.to_world`` and the BSDF's
parameters (``ID``: the shape's id); ``params.update()`` applies them
(:mod:`isomitsuba.parameters`). In ``llvm_ad_*`` variants they are differentiable:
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
registered plugin returns :class:`IsoSurfaceStandIn`, a native mesh that carries the
BSDF and the bounding box but whose single triangle is degenerate (never hit); the
project's integrators find stand-ins in the scene and intersect their iso-surfaces
themselves (see ``docs/bridge.md``).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

from .cell import METHODS, NORMALS, make_method
from .cell.cubic import cubic_coefficients, eval_cubic
from .cell.normals import (exact_gradient, interpolated_gradient, vertex_gradients,
                           virtual_voxel_gradient)
from . import attach, parameters
from .errors import ParameterError, check_choice
from .traversal import dda, march
from .traversal.dda import CORNERS, BrickLevel, GridBuffers, Hit, first_cell, gather
from .traversal.macrocell import brick_minmax, empty_distance, occupied_box
from .traversal.march import first_segment, place_hit
from .volume import Volume
from .volume.params import READER_PARAMETERS, get as _get, load_volume

TRAVERSALS = ("macrocell", "dda", "octree", "nested", "march")
# Which side of the iso-value is the inside of the object (normals point away from it)
INSIDE = ("above", "below")
# Parameters of the intersection methods, accepted where the chosen method has them
METHOD_PARAMETERS = tuple(sorted({p for m in METHODS.values() for p in m.parameters}))
PARAMETERS = ("filename", "data", "iso", "spacing", "method", "normals", "traversal",
              "brick", "depth", "factors", "step", "to_world", "inside") + METHOD_PARAMETERS + \
    READER_PARAMETERS


DEFAULT_BRICK = 2
# Brick size of the box that rays are clipped to per iso-value (all traversals alike, so
# that they enter the grid at the same point and stay bit-identical)
OCCUPIED_BRICK = 2


def _parse_brick(value) -> int:
    """Cells per brick edge: a power of two >= 2."""
    try:
        brick = int(value)
    except (TypeError, ValueError):
        brick = 0
    if brick < 2 or brick & (brick - 1) or str(value).strip() != str(brick):
        raise ParameterError(f'isosurface: brick must be a power of two >= 2, got "{value}"')
    return brick


def _pyramid_sizes(traversal, depth, factors) -> tuple:
    """Brick sizes (cells per edge, coarsest first) of the octree / nested grids."""
    if traversal == "octree":
        depth = int(depth)
        if not 1 <= depth <= 10:
            raise ParameterError(f"isosurface: depth must be in 1..10, got {depth}")
        return tuple(2 ** level for level in range(depth, 0, -1))
    if traversal == "nested":
        try:
            f = [int(v) for v in str(factors).split(",")]
        except ValueError:
            f = []
        if not f or any(v < 2 or v & (v - 1) for v in f):
            raise ParameterError(f'isosurface: factors must be powers of two >= 2 '
                                 f'separated by commas (e.g. "4,4"), got "{factors}"')
        return tuple(int(np.prod(f[i:])) for i in range(len(f)))
    return ()


def _check_unknown(props):
    """Refuse parameters the shape does not know (children such as a BSDF are fine)."""
    keys = props.keys()
    bsdfs = [key for key in keys if isinstance(props[key], mi.BSDF)]
    if len(bsdfs) > 1:                       # Mitsuba's shapes refuse a second one too
        raise ParameterError(f"isosurface: only a single BSDF child object can be "
                             f"specified per shape, got {len(bsdfs)} ({', '.join(bsdfs)})")
    for key in keys:
        if key in PARAMETERS or key in bsdfs:
            continue
        raise ParameterError(
            f'isosurface: unknown parameter "{key}"; valid parameters: '
            f'{", ".join(PARAMETERS)} and a nested <bsdf>')


def _buffer(array: np.ndarray):
    """A flat float32 Dr.Jit buffer: a Dr.Jit-owned copy in JIT variants (arrays mapped
    straight from numpy get scalar gathers), a dynamic array in scalar variants."""
    flat = np.ascontiguousarray(array, dtype=np.float32).ravel()
    if dr.is_jit_v(mi.Float):
        return dr.copy(mi.Float(flat))
    return dr.scalar.ArrayXf(flat)


class IsoSurface:
    """Iso-surface of a volume, written to Mitsuba's Python-shape API (see module doc).

    Construct it from ``mi.Properties`` (as the plugin system does) or from a dict with
    the same keys, where ``data`` may also be a numpy array.
    """

    def __init__(self, props):
        _check_unknown(props)
        self.volume = load_volume(props)
        self.method = check_choice("method", str(_get(props, "method", "marmitt")), METHODS)
        # Sub-parameters of the other methods are accepted and ignored, so that one scene
        # template can expose all of them (e.g. scenes/brain.xml); typos still fail
        self._method = make_method(self.method, **{
            p: _get(props, p) for p in METHODS[self.method].parameters
            if _get(props, p) is not None})
        self._bracket, self._refine = self._method.bracket, self._method.refine
        self.normals = check_choice("normals", str(_get(props, "normals", "exact")), NORMALS)
        self.traversal = check_choice("traversal", str(_get(props, "traversal", "macrocell")),
                                      TRAVERSALS)
        self.inside = check_choice("inside", str(_get(props, "inside", "above")), INSIDE)
        brick = _parse_brick(_get(props, "brick", DEFAULT_BRICK))
        self.brick = brick if self.traversal == "macrocell" else 0
        self.pyramid = _pyramid_sizes(self.traversal, _get(props, "depth", 4),
                                      _get(props, "factors", "4,4"))
        self.step = float(_get(props, "step", 0.5))
        if not 1e-3 <= self.step <= 100:
            raise ParameterError(f"isosurface: step must be in [0.001, 100] cells, got "
                                 f"{self.step}")
        lo, hi = self.volume.value_range
        iso = self.volume.check_iso(0.5 * (lo + hi) if _get(props, "iso") is None
                                    else _get(props, "iso"))

        self.set_to_world(_get(props, "to_world"))
        self._grid = self._build_grid()
        # Iterations a traversal loop may take (opaque: no kernel per grid size); a lane
        # that reaches it ends with no hit and is counted (traversal_exhausted)
        self.step_budget = (march.step_budget(self.volume.shape_xyz, self.step)
                            if self.traversal == "march"
                            else dda.step_budget(self.volume.shape_xyz))
        self._budget = dr.opaque(mi.UInt32, self.step_budget)
        self.set_iso(iso)
        # mi.traverse parameters (isomitsuba.parameters), made when first traversed
        self.parameters = None
        # Hits report this shape pointer (the stand-in in 3.9.1); none until bound
        self._no_shape = dr.zeros(mi.ShapePtr) if dr.is_jit_v(mi.Float) else None
        self._shape_ptr = self._no_shape

    # ------------------------------------------------------------------ setup
    def _build_grid(self) -> GridBuffers:
        """Upload exactly the data the chosen methods read."""
        v = self.volume.data
        grid = GridBuffers(values=_buffer(v), shape_xyz=self.volume.shape_xyz)
        # Min-max bricks of OCCUPIED_BRICK^3 cells on the CPU, for every traversal: each
        # iso-value clips the rays to the box of the bricks that may hold it
        self._occ_min, self._occ_max = brick_minmax(v, OCCUPIED_BRICK)
        if self.brick:
            # The min-max bricks stay on the CPU: the kernel reads only the distances
            # derived from them per iso-value (set_iso)
            self._brick_min, self._brick_max = (
                (self._occ_min, self._occ_max) if self.brick == OCCUPIED_BRICK
                else brick_minmax(v, self.brick))
            grid.brick, grid.bricks_xyz = self.brick, self._brick_min.shape[::-1]
        levels = []
        for size in self.pyramid:
            mins, maxs = brick_minmax(v, size)
            levels.append(BrickLevel(size, _buffer(mins), _buffer(maxs), mins.shape[::-1]))
        grid.levels = tuple(levels)
        if self.normals == "grid":
            grid.gradients = _buffer(vertex_gradients(v))
        dr.eval(grid.values, grid.gradients, [(l.mins, l.maxs) for l in levels])
        return grid

    def set_to_world(self, to_world=None):
        """Place the grid: grid space -> object space (spacing) -> world (``to_world``,
        a transform or 4x4 matrix; None: identity). Every placement is an opaque kernel
        input, so moving the shape compiles nothing."""
        to_world = (mi.ScalarTransform4d() if to_world is None else
                    mi.ScalarTransform4d(np.array(to_world.matrix, dtype=np.float64)))
        self.to_world = to_world
        self._grid_to_world_s = to_world @ mi.ScalarTransform4d(
            self.volume.grid_to_object())
        # Opaque, so that moving the shape does not bake constants into the kernel. The
        # ray setup runs in float64: a camera ~200 cells away would otherwise lose
        # ~1e-5 cells to rounding before the traversal even starts.
        self._to_grid = mi.Transform4d(self._grid_to_world_s.inverse())
        self._grid_to_world = mi.Transform4f(
            np.array(self._grid_to_world_s.matrix, dtype=np.float32))
        self._grid_to_world64 = mi.Transform4d(self._grid_to_world_s)
        self._to_grid32 = mi.Transform4f(np.array(self._grid_to_world_s.inverse().matrix,
                                                  dtype=np.float32))
        dr.make_opaque(self._to_grid, self._grid_to_world, self._grid_to_world64,
                       self._to_grid32)

        # The largest world length of a unit grid step (spectral norm), for hit_error
        self._stretch = float(np.linalg.norm(
            np.array(self._grid_to_world_s.matrix, dtype=np.float64)[:3, :3], 2))
        # World distance a spawned ray needs beyond 2 hit_error (see cell/__init__.py)
        self.spawn_floor = self._method.spawn_floor * self._stretch

    def set_data(self, data):
        """Replace the samples (an array or tensor in tensor order (Z, Y, X)), keeping
        the spacing, origin, placement and iso-value (which must still lie inside the
        new data range). The grid store and the empty-space structure are rebuilt; for
        samples of the same shape no kernel is recompiled."""
        data = np.asarray(data, dtype=np.float32)
        old = self.volume
        if data.shape != old.data.shape:
            raise ParameterError(f"isosurface: new data must have the shape "
                                 f"{old.data.shape} (Z, Y, X) of the old, got {data.shape}")
        self.volume = old._derived(data, to_object=old.grid_to_object())
        self._grid = self._build_grid()
        self.set_iso(self._iso_value)

    @property
    def iso(self) -> float:
        """The current iso-value."""
        return self._iso_value

    def set_iso(self, iso: float):
        """Change the iso-value (must lie strictly inside the data range).

        The value is an opaque kernel input, so no kernel is recompiled. Only the
        per-brick empty-space distances are rebuilt (milliseconds: numpy on the
        iso-independent min-max bricks, one byte per brick uploaded), and the box of
        the bricks that may hold the surface, to which rays are clipped.
        """
        self._iso_value = self.volume.check_iso(iso)
        self._iso = dr.opaque(mi.Float, self._iso_value)
        lo, hi = occupied_box(self._occ_min, self._occ_max, self._iso_value,
                              OCCUPIED_BRICK, self.volume.shape_xyz)
        if dr.is_jit_v(mi.Float):
            self._occupied = (dr.opaque(mi.Vector3d, lo), dr.opaque(mi.Vector3d, hi))
        else:
            self._occupied = (mi.Vector3d(lo), mi.Vector3d(hi))
        if self.brick:
            dist = empty_distance(self._brick_min, self._brick_max, self._iso_value).ravel()
            self._grid.distance = (dr.copy(mi.UInt8(dist)) if dr.is_jit_v(mi.Float)
                                   else dist)

    def bind(self, shape):
        """Report hits as belonging to ``shape`` (the native stand-in in 3.9.1)."""
        self._shape_ptr = mi.ShapePtr(shape) if dr.is_jit_v(mi.Float) else shape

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
        return self._to_grid @ mi.Point3d(o), self._to_grid @ mi.Vector3d(d)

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
        nx, ny, _ = self.volume.shape_xyz
        c = mi.Vector3d(mi.Vector3i(cell % nx, (cell // nx) % ny, cell // (nx * ny)))
        top = mi.Vector3d([n - 1 for n in self.volume.shape_xyz])
        box = (dr.maximum(c - radius, 0), dr.minimum(c + (radius + 1), top))
        return self._trace(ray, active, box)[0]

    def _trace(self, ray, active, box=None):
        """(preliminary intersection, traversal steps, budget exhausted) of ``ray``;
        ``box`` (grid-space corners, per lane) limits the search further to a part of
        the grid. Not differentiated (AD suspended; hits are attached afterwards by
        isomitsuba.attach)."""
        with dr.suspend_grad():
            return self._trace_detached(ray, active, box)

    def _trace_detached(self, ray, active, box=None):
        o64, d64 = self._grid_ray(ray)
        active = mi.Bool(active)

        # ---- Unit direction in grid space (float64): the loop measures the ray in
        # cells, so cubic coefficients and tolerances do not scale with |d|; a zero
        # (or non-finite) direction is a miss
        d_len = dr.norm(d64)
        active &= (d_len > 0) & dr.isfinite(d_len) & dr.all(dr.isfinite(o64))
        d64 = d64 * dr.rcp(d_len)

        # ---- Clip the ray to the box of the bricks that may hold the surface (float64,
        # once per ray): what lies outside it needs no traversal
        lo, hi = self._occupied
        if box is not None:
            lo, hi = dr.maximum(box[0], lo), dr.minimum(box[1], hi)
        inv_d = dr.rcp(d64)
        t0, t1 = (lo - o64) * inv_d, (hi - o64) * inv_d
        inside = (o64 >= lo) & (o64 <= hi)
        t_min = dr.select(d64 == 0, dr.select(inside, -dr.inf, dr.inf), dr.minimum(t0, t1))
        t_max = dr.select(d64 == 0, dr.select(inside, dr.inf, -dr.inf), dr.maximum(t0, t1))
        t_near = dr.maximum(dr.max(t_min), 0)
        t_far = dr.minimum(dr.min(t_max), mi.Float64(ray.maxt) * d_len)
        active &= t_near <= t_far

        # ---- Traverse in float32 from the entry point, bracketing the first root ...
        o_e64 = dr.fma(d64, t_near, o64)
        o_e, d = mi.Vector3f(o_e64), mi.Vector3f(d64)
        s_end = mi.Float(t_far - t_near)
        if self.traversal == "march":
            found, cell, sigma, steps, exhausted = self._march(o_e, d, s_end, active)
            s64 = t_near + mi.Float64(sigma)
        else:
            hit = first_cell(self._grid, o_e, d, s_end, self._iso, self._bracket, active,
                             self._budget)
            sigma = self._refine_found(hit, o_e64, d64, d)
            s64 = t_near + (mi.Float64(hit.s_cell) + mi.Float64(sigma))
            found, cell, steps, exhausted = hit.found, hit.cell, hit.steps, hit.exhausted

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

    @dr.syntax
    def _refine_found(self, hit, o_e64, d64, d):
        """:meth:`_refine_hit` where the loop found a bracket, 0 elsewhere: a symbolic
        `if`, so SIMD packets without a hit (background) skip the refinement."""
        # Unpacked: the `if` passes plain arrays in, not the Hit dataclass
        found, cell, s_cell, lo, hi, steps, exhausted = (
            hit.found, hit.cell, hit.s_cell, hit.lo, hit.hi, hit.steps, hit.exhausted)
        sigma = mi.Float(0)
        if found:
            sigma = self._refine_hit(Hit(found, cell, s_cell, lo, hi, steps, exhausted),
                                     o_e64, d64, d)
        return sigma

    def _refine_hit(self, hit, o_e64, d64, d):
        """The hit in the loop's bracketed cell, in its local parameter.

        The cell's cubic is rebuilt from a float64-exact local origin and bracketed
        again (the loop's float32 origin is off by ~1e-6 cells); where that finds no
        root (a root within rounding of a face, whose sign the loop carried from the
        previous cell) or finds another piece of the cubic, the loop's bracket is used,
        widened by a few float32 ulps of the largest grid coordinate."""
        c = self._grid.corners(hit.cell, self._iso, hit.found)
        origin = mi.Vector3f(dr.fma(d64, mi.Float64(hit.s_cell), o_e64) -
                             mi.Vector3d(hit.cell))
        k = cubic_coefficients(c, origin, d)
        if not self._method.exact:
            return self._refine(k, hit.lo, hit.hi, 0.0)
        # Local exit of the cell along the unit direction
        bound = dr.select(d > 0, mi.Vector3f(1), mi.Vector3f(0))
        s1 = dr.maximum(dr.min(dr.select(d == 0, dr.inf, (bound - origin) * dr.rcp(d))), 0)
        again, lo, hi = self._bracket(k, mi.Float(0), s1, eval_cubic(k, mi.Float(0)),
                                      eval_cubic(k, s1))
        # Only the same piece counts: at a face root the loop's carried sign can put the
        # crossing at the entry, where the rebuilt cubic sees a later piece instead. The
        # tolerance is a few float32 ulps of the largest grid coordinate: how far the
        # loop's rounding can move a bracket (a fixed 1e-4 cells made hits at iso-valued
        # nodes up to 1e-4 late in small grids)
        slack = 8 * max(self.volume.shape_xyz) * 2.0 ** -24
        again &= (dr.abs(lo - hit.lo) <= slack) & (dr.abs(hi - hit.hi) <= slack)
        margin = dr.select(again, 0.0, slack)
        return self._refine(k, dr.select(again, lo, hit.lo), dr.select(again, hi, hit.hi),
                            margin)

    def _march(self, o, d, s_end, active):
        """The stepping-ray traversal: (found, cell, s) from the grid entry ``o``."""
        step = mi.Float(self.step)                       # d is a unit vector: cells
        found, lo, hi, f_lo, f_hi, steps, exhausted = first_segment(
            self._grid, o, d, s_end, self._iso, step, active, self._budget)
        s = place_hit(self._grid, o, d, self._iso, self.method, lo, hi, f_lo, f_hi, found)
        cells = mi.Vector3i([n - 2 for n in self.volume.shape_xyz])
        cell = dr.clip(mi.Vector3i(dr.floor(dr.fma(d, s, o))), 0, cells)
        return found, cell, s, steps, exhausted

    def ray_test(self, ray, active=True):
        return self.ray_intersect_preliminary(ray, active=active).is_valid() & active

    def compute_surface_interaction(self, ray, pi, ray_flags=int(mi.RayFlags.All),
                                    recursion_depth=0, active=True):
        """Surface interaction at the preliminary hit ``pi``; normals point out of the
        inside (to lower values for ``inside="above"``, to higher for ``"below"``)."""
        active = mi.Bool(active) & pi.is_valid()
        o, d = self._grid_ray(ray)
        # t to float64 accuracy (see _trace), so the point lies on the surface
        t64 = mi.Float64(pi.t) + mi.Float64(pi.prim_uv.x)
        p_grid64 = dr.fma(d, t64, o)
        p_grid = mi.Vector3f(p_grid64)
        nx, ny, _ = self.volume.shape_xyz
        idx = pi.prim_index
        cell = mi.Vector3i(idx % nx, (idx // nx) % ny, idx // (nx * ny))
        u = dr.clip(p_grid - mi.Vector3f(cell), 0, 1)

        grad = self._gradient(cell, u, mi.Vector3f(p_grid), active)
        # Out of the inside: down the gradient where values above iso are inside
        if self.inside == "below":
            grad = -grad
        n = dr.normalize(self._grid_to_world @ mi.Normal3f(-grad[0], -grad[1], -grad[2]))
        # A vanishing gradient (flat cell) has no direction: face the ray instead
        n = dr.select(dr.all(dr.isfinite(n)), n, -dr.normalize(ray.d))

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
        if dr.is_diff_v(mi.Float) and attach.enabled(self):   # gradients: isomitsuba.attach
            si = attach.attach(self, ray, si, active)
        if hasattr(si, "p_err"):            # Mitsuba after 3.9.1: the hit's error bound
            si.p_err = self.hit_error(si, active)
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
        nx, ny, _ = self.volume.shape_xyz
        idx = si.prim_index
        cell = mi.Vector3i(idx % nx, (idx // nx) % ny, idx // (nx * ny))
        # float32 suffices: its rounding moves u by ~2^-24 |p_grid|, which the
        # coordinate term below covers
        p_grid = self._to_grid32 @ si.p
        u = dr.clip(p_grid - mi.Vector3f(cell), 0, 1)
        c = self._grid.corners(cell, self._iso, active)
        x = [dr.lerp(c[2 * m], c[2 * m + 1], u.x) for m in range(4)]
        y = [dr.lerp(x[2 * m], x[2 * m + 1], u.y) for m in range(2)]
        f = dr.lerp(y[0], y[1], u.z)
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
        if active:
            if dr.hint(self.normals == "grid", mode="scalar"):
                grad = mi.Vector3f(interpolated_gradient(self._corner_gradients(cell, active),
                                                         u))
            elif dr.hint(self.normals == "smooth", mode="scalar"):
                grad = mi.Vector3f(virtual_voxel_gradient(
                    lambda q: self._grid.sample(q, active), p_grid))
            else:
                grad = mi.Vector3f(exact_gradient(self._grid.corners(cell, self._iso, active),
                                                  u))
        return grad

    def _corner_gradients(self, cell, active):
        nx, ny, _ = self.volume.shape_xyz
        base = self._grid.node_index(cell)
        return [[gather(self._grid.gradients, 3 * (base + (i + nx * (j + ny * k))) + a, active)
                 for a in range(3)] for i, j, k in CORNERS]

    def __repr__(self):
        return (f"IsoSurface[iso={self.iso}, method={self.method}, normals={self.normals}, "
                f"traversal={self.traversal}, brick={self.brick}, {self.volume}]")


class IsoSurfaceStandIn(mi.Mesh):
    """Native stand-in for an :class:`IsoSurface` in Mitsuba 3.9.1 scenes.

    A mesh with one degenerate triangle along the iso-surface's bounding-box diagonal:
    it gives the scene the right bounds and carries the BSDF, but Embree never hits a
    zero-area triangle. Integrators of this project find it in ``scene.shapes()`` and
    use :attr:`isosurface` to intersect the real surface.
    """

    def __init__(self, props):
        self.isosurface = IsoSurface(props)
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
