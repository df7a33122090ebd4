"""Min-max macrocell grid and the empty-space distance the traversal leaps by.

A macrocell ("brick") groups ``brick^3`` cells. Its minimum and maximum are taken over
all samples on its cells' corners, i.e. over the nodes ``[m*brick, (m+1)*brick]``
(inclusive: bricks share their boundary nodes). The trilinear interpolant inside a cell
is bounded by its corner values, so a brick with ``iso`` outside ``[min, max]`` holds no
surface.

The min-max grid does not depend on the iso-value and is built once. What the traversal
kernel reads is derived from it per iso-value, in a few milliseconds: for every brick
the Chebyshev (chessboard) distance, in bricks, to the nearest brick that may hold the
surface. A ray in a brick at distance ``D > 0`` can leap across the whole cube of
``(2D - 1)^3`` bricks around it, which is empty by construction. That is one byte per
brick, and far fewer loop iterations than stepping brick by brick. At the default brick
of 2 a second byte says which of the brick's 8 cells straddle the iso-value
(:func:`cell_straddle_bits`): in a brick that may hold the surface, the loop steps
over the other cells without gathering their corners (about half the cells it used
to test in BrainSmall; the kernel 5 % faster, path tracing on AVX2 kernels 9 %,
docs/perf.md).

That rebuild is proportional to the number of bricks: ~0.2 s for the 16.7 M bricks of
a 512^3 volume. Above :data:`TWO_LEVEL_BRICKS` bricks (``levels="auto"``) the
traversal uses two levels instead (:class:`TwoLevel`): the fine bricks' bounds (and
those of the 3^3 and 5^3 bricks around each) become iso-independent 16-bit (8-bit)
codes compared with the iso-value's codes in the kernel (:func:`two_level_words`, one
uint64 gather), and only a coarse level of ``coarse``^3-cell bricks (<= 64 per axis,
:func:`coarse_size`) keeps the per-iso Chebyshev distance. The clip box is found coarse bricks first
(:func:`clip_box`), the same box as the flat scan.

:class:`Macrocell` is the traversal (``brick`` cells per brick edge, ``levels``,
``coarse``), with :class:`BrickDistance` or :class:`TwoLevel` as the skip structure
of the cell loop (:mod:`.dda`);
:class:`MinMaxBricks` caches the min-max bricks of a volume per brick size, for every
traversal that needs them and for the box rays are clipped to.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from ..errors import ParameterError
from ..grid import gather
from .dda import CellTraversal


def for_slabs(fn, n: int, step: int = 1) -> None:
    """``fn(start, stop)`` over ``[0, n)`` in slabs of ``step``, on this process's CPUs:
    numpy releases the GIL inside its ufuncs, and the callers' slabs write disjoint
    parts of their output, so the per-volume builds (O(samples)) use every core."""
    ranges = [(a, min(a + step, n)) for a in range(0, n, step)]
    workers = min(len(ranges), len(os.sched_getaffinity(0)) if hasattr(
        os, "sched_getaffinity") else (os.cpu_count() or 1))
    if workers <= 1:
        for a, b in ranges:
            fn(a, b)
        return
    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(lambda r: fn(*r), ranges):    # re-raises a slab's error
            pass


# Sample types whose brick bounds are kept in their own type (brick_minmax)
INTEGER_BOUNDS = ("uint8", "int8", "uint16", "int16")


def brick_minmax(values: np.ndarray, brick: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-brick (min, max) of a node grid ``values`` (Z, Y, X).

    Returns two arrays of shape ``(Mz, My, Mx)`` with ``M = ceil(cells / brick)`` per
    axis; a last brick that reaches beyond the last cell takes the nodes there are (as
    edge padding would). O(samples), vectorized: one axis at a time (Z first, so each
    pass reads a smaller array), each ``brick`` elementwise min / max of strided views
    of the samples in their own type (no float32 copy of the volume). The bounds keep
    the samples' type for 8- and 16-bit integers (:data:`INTEGER_BOUNDS`: a quarter /
    half the memory of float32 bounds, and exact), float32 otherwise (exact for every
    stored type); compare them with the iso-value, or widen them, never do float
    arithmetic in their own type.
    """
    if brick < 1:
        raise ValueError(f"brick size must be >= 1, got {brick}")
    values = np.asarray(values)
    nz = values.shape[0]
    mz = max(-(-(nz - 1) // brick), 1)
    my, mx = (max(-(-(n - 1) // brick), 1) for n in values.shape[1:])
    kind = values.dtype if values.dtype.name in INTEGER_BOUNDS else np.float32
    lo = np.empty((mz, my, mx), kind)
    hi = np.empty((mz, my, mx), kind)
    # One layer of bricks at a time (one per CPU at once): the temporaries are a few
    # node planes, not a fraction of the volume
    def layers(k0, k1):
        for k in range(k0, k1):
            slab = values[k * brick:min((k + 1) * brick, nz - 1) + 1]
            for out, op in ((lo, np.minimum), (hi, np.maximum)):
                plane = op.reduce(slab, axis=0)[None]
                for axis in (1, 2):
                    plane = _reduce_bricks(plane, axis, brick, op)
                out[k] = plane[0]

    for_slabs(layers, mz, max(1, mz // 64))
    return lo, hi


def _reduce_bricks(a: np.ndarray, axis: int, brick: int, op) -> np.ndarray:
    """``op`` (np.minimum / np.maximum) over the ``brick + 1`` nodes of every brick
    along ``axis`` (bricks share their boundary nodes; the last one may be shorter)."""
    a = np.moveaxis(a, axis, 0)
    nodes = a.shape[0]
    full = (nodes - 1) // brick                   # bricks with all brick + 1 nodes
    parts = []
    if full:
        # node offset o of every full brick: a strided view; brick + 1 elementwise ops
        out = op(a[0:full * brick:brick], a[1:full * brick + 1:brick])
        for o in range(2, brick + 1):
            op(out, a[o:full * brick + 1:brick], out=out)
        parts.append(out)
    if full * brick < nodes - 1:                  # a last, shorter brick
        parts.append(op.reduce(a[full * brick:], axis=0)[None])
    out = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return np.moveaxis(out, 0, axis)


def coarsen_minmax(mins: np.ndarray, maxs: np.ndarray,
                   factor: int) -> tuple[np.ndarray, np.ndarray]:
    """The (min, max) bricks ``factor`` times coarser than the bricks ``mins``, ``maxs``
    ((Z, Y, X)): each coarse brick takes the extremes of the ``factor^3`` bricks it
    covers (fewer at the far ends). Equal to :func:`brick_minmax` at the coarse size
    (bricks share their boundary nodes, so the fine ones cover the coarse ones' nodes);
    O(fine bricks), one axis at a time."""
    out = []
    for a, op in ((mins, np.minimum), (maxs, np.maximum)):
        for axis in (0, 1, 2):                   # Z first: later passes read less
            a = _reduce_blocks(a, axis, factor, op)
        out.append(a)
    return out[0], out[1]


def _reduce_blocks(a: np.ndarray, axis: int, factor: int, op) -> np.ndarray:
    """``op`` over every ``factor`` consecutive elements along ``axis`` (the last block
    may be shorter): elementwise ops on strided views, as :func:`_reduce_bricks`."""
    a = np.moveaxis(a, axis, 0)
    n = a.shape[0]
    full = n // factor
    parts = []
    if full:
        out = op(a[0:full * factor:factor], a[1:full * factor:factor]) if factor > 1 \
            else a[:full].copy()
        for o in range(2, factor):
            op(out, a[o:full * factor:factor], out=out)
        parts.append(out)
    if full * factor < n:
        parts.append(op.reduce(a[full * factor:], axis=0)[None])
    out = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return np.moveaxis(out, 0, axis)


def occupied_box(mins: np.ndarray, maxs: np.ndarray, iso: float, brick: int,
                 shape_xyz) -> tuple[list, list]:
    """Grid-space corners ``(lo, hi)`` (X, Y, Z) of the bounding box of the bricks
    whose ``[min, max]`` contains ``iso``: every crossing of the surface lies inside it,
    so rays can be clipped to it instead of to the whole grid."""
    reach = (mins <= iso) & (maxs >= iso)            # (Mz, My, Mx)
    lo, hi = [], []
    for axis, n in zip((2, 1, 0), shape_xyz):       # X, Y, Z
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(reach.any(axis=other))
        if len(hit) == 0:                            # no surface: an empty box
            return [0.0] * 3, [-1.0] * 3
        lo.append(float(hit[0] * brick))
        hi.append(float(min((hit[-1] + 1) * brick, n - 1)))
    return lo, hi


# Volumes whose clip-box bricks number more than this find the clip box coarse level
# first (clip_box): below it the flat scan of occupied_box takes well under a millisecond
HIER_CLIP_BRICKS = 2 ** 18


def clip_box(bricks: "MinMaxBricks", iso: float, brick: int,
             shape_xyz) -> tuple[list, list]:
    """:func:`occupied_box` of the ``brick``-cell bricks of ``bricks``, found through the
    coarse bricks of :func:`coarse_size` where there are many (the same box, at a cost
    proportional to the coarse bricks plus a few fine slabs)."""
    mins, maxs = bricks(brick)
    if mins.size <= HIER_CLIP_BRICKS:
        return occupied_box(mins, maxs, iso, brick, shape_xyz)
    coarse = coarse_size(shape_xyz, brick)
    return occupied_box_coarse_first(mins, maxs, *bricks(coarse), coarse // brick, iso,
                                     brick, shape_xyz)


def occupied_box_coarse_first(mins, maxs, cmins, cmaxs, factor: int, iso: float,
                              brick: int, shape_xyz) -> tuple[list, list]:
    """:func:`occupied_box` of the fine bricks ``mins``, ``maxs``, exactly, from the
    coarse bricks ``cmins``, ``cmaxs`` (``factor`` fine bricks per coarse edge,
    :func:`coarsen_minmax`) first: a fine brick whose range holds ``iso`` lies in a
    coarse brick whose range holds it, so per axis only the fine bricks of the first
    (last) coarse slabs that hold it are scanned, cropped to the coarse box on the
    other axes; a slab whose fine bricks all miss passes the search to the next one."""
    empty = [0.0] * 3, [-1.0] * 3
    creach = (cmins <= iso) & (cmaxs >= iso)            # (Cz, Cy, Cx)
    if not creach.any():
        return empty
    hits = [np.flatnonzero(creach.any(axis=tuple(a for a in range(3) if a != axis)))
            for axis in range(3)]                       # coarse slabs per tensor axis

    def first_fine(axis, slabs):
        # The first fine slab along `axis` with a brick holding iso, scanning the
        # coarse slabs in the order given (each cropped to the coarse bricks in it that
        # hold iso); None if none has
        other = tuple(a for a in range(3) if a != axis)
        for c in slabs:
            here = np.take(creach, c, axis=axis)             # 2D: the other two axes
            sl = [None] * 3
            for a, rows in zip(other, (here.any(axis=1), here.any(axis=0))):
                r = np.flatnonzero(rows)
                sl[a] = slice(r[0] * factor, (r[-1] + 1) * factor)
            sl[axis] = slice(c * factor, (c + 1) * factor)
            sl = tuple(sl)
            h = np.flatnonzero(((mins[sl] <= iso) & (maxs[sl] >= iso)).any(axis=other))
            if len(h):
                return c * factor + h, c
        return None, None

    lo, hi = [], []
    for axis, n in zip((2, 1, 0), shape_xyz):           # X, Y, Z
        first, c_first = first_fine(axis, hits[axis])
        if first is None:                                # no fine brick holds iso
            return empty
        last, _ = first_fine(axis, [c for c in hits[axis][::-1] if c >= c_first])
        lo.append(float(first[0] * brick))
        hi.append(float(min((last[-1] + 1) * brick, n - 1)))
    return lo, hi


def coarse_size(shape_xyz, brick: int) -> int:
    """Cells per coarse brick edge of the two-level structures: the smallest power of
    two >= 4 ``brick`` that leaves at most :data:`COARSE_PER_AXIS` coarse bricks along
    every axis (so that the per-iso rebuild on them takes a few milliseconds)."""
    cells = max(max(n - 1 for n in shape_xyz), 1)
    size = 4 * brick
    while -(-cells // size) > COARSE_PER_AXIS:
        size *= 2
    return size


# Coarse bricks per axis at most (coarse_size): 64^3 distances rebuild in ~3 ms
COARSE_PER_AXIS = 64


# Distances are capped (a smaller distance only means a shorter, still safe, leap); this
# bounds the rebuild time on an iso-value change and fits a byte.
MAX_DISTANCE = 32


def empty_distance(mins: np.ndarray, maxs: np.ndarray, iso: float,
                   cap: int = MAX_DISTANCE) -> np.ndarray:
    """Chebyshev distance (in bricks, capped at ``cap``) from every brick to the nearest
    brick whose ``[min, max]`` contains ``iso``, as a safe lower bound; 0 for those
    bricks. uint8, same shape. Work proportional to the number of bricks (vectorized
    numpy on the iso-independent min-max bricks, never on the samples)."""
    return chebyshev_distance((mins <= iso) & (maxs >= iso), cap)


# Distances up to this are exact; beyond it a coarser grid of COARSEN^3 bricks gives
# a lower bound (chebyshev_distance)
EXACT_DISTANCE = 8
COARSEN = 4


def chebyshev_distance(reach: np.ndarray, cap: int) -> np.ndarray:
    """uint8 lower bound on the Chebyshev distance of every brick to the nearest True
    one of ``reach`` (0 there), capped at ``cap``; exact up to :data:`EXACT_DISTANCE`.

    Exact part: repeated 3x3x3 dilations (separable, in place, one pass per axis): a
    brick's distance is the number of dilations it takes to reach it. Beyond it, the
    same on the grid coarsened by :data:`COARSEN` (a coarse brick holds the surface
    where any of its bricks does): a brick in a coarse brick at coarse distance ``Dc``
    is at least ``COARSEN * Dc - (COARSEN - 1)`` bricks from every occupied one. So
    the iso-value rebuild costs ~EXACT_DISTANCE passes over the bricks, not ``cap``.
    """
    if not reach.any():
        return np.full(reach.shape, cap, dtype=np.uint8)
    exact = min(cap, EXACT_DISTANCE)
    dist = _dilation_distance(reach.copy(), exact)
    if cap <= exact or max(reach.shape) <= COARSEN:
        return dist
    # ---- The coarse lower bound, for distances beyond the exact ones
    pad = [(0, -n % COARSEN) for n in reach.shape]
    coarse = np.pad(reach, pad).reshape(
        [m for n in reach.shape for m in (-(-n // COARSEN), COARSEN)]).any(axis=(1, 3, 5))
    dc = chebyshev_distance(coarse, -(-(cap + COARSEN - 1) // COARSEN)).astype(np.int16)
    bound = np.maximum(COARSEN * dc - (COARSEN - 1), 0)
    for axis, n in enumerate(reach.shape):
        bound = np.repeat(bound, COARSEN, axis=axis)[(slice(None),) * axis + (slice(n),)]
    return np.minimum(np.maximum(dist, bound), cap).astype(np.uint8)


def _dilation_distance(reach: np.ndarray, cap: int) -> np.ndarray:
    """Exact Chebyshev distance to the True bricks of ``reach`` (modified in place),
    capped at ``cap``, by ``cap - 1`` dilations at most."""
    dist = (~reach).astype(np.uint8)
    for _ in range(1, cap):
        if reach.all():
            break
        for axis in range(reach.ndim):
            lo = [slice(None)] * reach.ndim
            hi = [slice(None)] * reach.ndim
            lo[axis], hi[axis] = slice(None, -1), slice(1, None)
            # numpy buffers overlapping operands, so these read the values before the
            # update; together they OR in both neighbours along the axis
            reach[tuple(hi)] |= reach[tuple(lo)]
            reach[tuple(lo)] |= reach[tuple(hi)]
        dist += ~reach
    return dist


class MinMaxBricks:
    """The (min, max) bricks of one volume (numpy, (Z, Y, X)), built on first use per
    brick size and kept: ``bricks(size) -> (mins, maxs)`` (:func:`brick_minmax`)."""

    def __init__(self, values: np.ndarray):
        self.values = values
        self._built = {}

    def __call__(self, size: int):
        if size not in self._built:
            # A coarser size from a finer one it is a multiple of (the same values:
            # the finer bricks cover the coarser ones' nodes), O(finer bricks), else
            # from the samples
            finer = [s for s in self._built if s < size and size % s == 0]
            if finer:
                s = max(finer)
                self._built[size] = coarsen_minmax(*self._built[s], size // s)
            else:
                self._built[size] = brick_minmax(self.values, size)
        return self._built[size]


def cell_straddle_bits(values: np.ndarray, iso: float) -> np.ndarray:
    """Per brick of 2^3 cells of the node grid ``values`` ((Z, Y, X), any stored
    type), one byte: bit ``dx + 2 dy + 4 dz`` set where cell ``(2 bx + dx, 2 by + dy,
    2 bz + dz)`` has corners on both sides of ``iso`` or at it (its min <= iso <= max),
    i.e. where its trilinear interpolant may reach ``iso``; clear for the others and
    for cells beyond the grid. ``iso`` is rounded to float32 first, as the kernel
    compares the samples with it (the samples are exact in float32). Shape ``(Mz, My,
    Mx)`` as :func:`brick_minmax` at brick 2. O(samples) per iso-value: two compares
    per sample, then separable ORs of bytes over each cell's corners, in four slabs of
    brick layers (:func:`for_slabs`, on every CPU)."""
    values = np.asarray(values)
    iso = np.float32(iso)
    le, ge = iso, iso
    if values.dtype.kind in "iu":
        # Integer samples: the same tests against integers, without widening them
        le, ge = math.floor(iso), math.ceil(iso)
    nz, ny, nx = values.shape
    cz, cy, cx = nz - 1, ny - 1, nx - 1
    mz, my, mx = -(-cz // 2), -(-cy // 2), -(-cx // 2)
    bits = np.zeros((mz, my, mx), np.uint8)

    def layers(k0, k1):
        v = values[2 * k0:min(2 * k1, nz - 1) + 1]      # nodes of the slab's cells
        # Per node 1 (<= iso) | 2 (>= iso), OR-ed over each cell's corners (one axis
        # at a time, bytes): 3 where the cell has corners on both sides or at iso
        side = (v <= le).view(np.uint8) | ((v >= ge).view(np.uint8) << 1)
        side = side[..., :-1] | side[..., 1:]
        side = side[:, :-1] | side[:, 1:]
        cell = (side[:-1] | side[1:]) == 3              # (cells of the slab, cy, cx)
        out = bits[k0:k1]
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    part = cell[dz::2, dy::2, dx::2]
                    out[:part.shape[0], :part.shape[1], :part.shape[2]] |= \
                        part.astype(np.uint8) << (dx + 2 * dy + 4 * dz)

    for_slabs(layers, mz, max(1, -(-mz // 4)))
    return bits


def cell_bits_entries(grid, dist: np.ndarray, bricks_xyz, iso):
    """The :class:`BrickDistance` entries of brick 2 (:func:`pack_halves`' layout: two
    16-bit entries to a UInt32 word, the distance ``dist`` (uint8 per brick, flat) in
    the low byte, :func:`cell_straddle_bits` in the high one), with the bits computed
    in a Dr.Jit kernel from the grid store ``grid`` (its samples in their stored type,
    :meth:`~isomitsuba.grid.GridStore.value`): per word, the 27 nodes of each of its
    two bricks gathered and compared with ``iso`` (an opaque ``mi.Float``: an
    iso-value change compiles nothing), each cell's 8 corners OR-ed. The same bits as
    the numpy function (``tests/test_macrocell.py``), without a pass over the samples
    on the CPU: O(bricks) kernel lanes. The sizes are opaque too: one kernel for every
    volume of a sample type (the render kernel is compiled per grid size anyway, this
    one is not)."""
    lanes = -(-int(np.prod(bricks_xyz)) // 2)
    mx, my, mz = (dr.opaque(mi.UInt32, m) for m in bricks_xyz)
    nx, ny, nz = (dr.opaque(mi.UInt32, m) for m in grid.shape_xyz)
    n = mx * my * mz
    dist_words = pack_bytes(dist, True)
    p = dr.arange(mi.UInt32, lanes)
    words = mi.UInt32(0)
    for half in (0, 1):
        b = 2 * p + half
        valid = b < n
        base = (2 * (b % mx), 2 * ((b // mx) % my), 2 * (b // (mx * my)))
        le, ge = {}, {}
        for k in range(3):
            for j in range(3):
                for i in range(3):
                    x, y, z = (dr.minimum(base[a] + o, size - 1) for a, o, size in
                               zip(range(3), (i, j, k), (nx, ny, nz)))
                    v = grid.value(x + nx * (y + ny * z), valid)
                    le[i, j, k], ge[i, j, k] = v <= iso, v >= iso
        bits = mi.UInt32(0)
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    inside = ((base[0] + dx < nx - 1) & (base[1] + dy < ny - 1) &
                              (base[2] + dz < nz - 1))
                    below, above = mi.Bool(False), mi.Bool(False)
                    for c in CELL_CORNERS:
                        key = (dx + c[0], dy + c[1], dz + c[2])
                        below |= le[key]
                        above |= ge[key]
                    bits |= dr.select(inside & below & above,
                                      mi.UInt32(1 << (dx + 2 * dy + 4 * dz)), 0)
        entry = mi.UInt32(gather_byte(dist_words, b, valid)) | (bits << 8)
        words |= dr.select(valid, entry << (16 * half), 0)
    return words


CELL_CORNERS = [(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)]


def pack_halves(values: np.ndarray, jit: bool):
    """The uint16 ``values`` (flat) as the device array :func:`gather_half` reads: two
    per little-endian UInt32 word (as :func:`pack_bytes`). Scalar variants keep them."""
    values = np.ascontiguousarray(values, dtype=np.uint16).ravel()
    if not jit:
        return values
    if len(values) % 2:
        values = np.concatenate([values, np.zeros(1, np.uint16)])
    return dr.copy(mi.UInt32(values.view("<u4")))


def gather_half(words, index, active):
    """Entry ``index`` of :func:`pack_halves`'s array, as ``mi.UInt32``."""
    if not dr.is_jit_v(mi.Float):
        return int(gather(words, index, active))
    word = gather(words, index >> 1, active, mi.UInt32)
    return (word >> ((index & 1) << 4)) & 0xFFFF


def pack_bytes(values: np.ndarray, jit: bool):
    """The uint8 ``values`` (flat) as the device array the kernel reads with
    :func:`gather_byte`: four per little-endian UInt32 word (byte ``i % 4`` of word
    ``i // 4``), one byte per value as before, but a native 32-bit gather instead of a
    byte gather, which LLVM emits as one scalar load per lane (measured: ~3 % of the
    frame's kernel on AVX-512, ~4-7 % on AVX2, docs/perf.md). Scalar variants keep the
    numpy bytes."""
    values = np.ascontiguousarray(values, dtype=np.uint8).ravel()
    if not jit:
        return values
    pad = (-len(values)) % 4
    if pad:
        values = np.concatenate([values, np.zeros(pad, np.uint8)])
    return dr.copy(mi.UInt32(values.view("<u4")))


def gather_byte(words, index, active):
    """Byte ``index`` of :func:`pack_bytes`'s array, as ``mi.Int32``."""
    if not dr.is_jit_v(mi.Float):
        return mi.Int32(gather(words, index, active))
    word = gather(words, index >> 2, active, mi.UInt32)
    return mi.Int32((word >> ((index & 3) << 3)) & 0xFF)


@dataclass
class BrickDistance:
    """Skip structure of :class:`Macrocell`: per brick of ``brick``^3 cells (flat in
    (Mz, My, Mx) order over ``bricks_xyz`` = (Mx, My, Mz)), the Chebyshev distance in
    bricks to the nearest brick that may hold the iso-value (0: this one may), one byte
    each, four to a UInt32 word (:func:`pack_bytes`); with ``cell_bits`` (brick 2) two
    bytes each, two to a word (:func:`pack_halves`): the distance in the low byte, the
    brick's :func:`cell_straddle_bits` in the high one. ``cells_xyz``: cells along X,
    Y, Z. Every field is a dataclass field (see :class:`~isomitsuba.grid.GridStore`)."""
    brick: int
    bricks_xyz: tuple
    cells_xyz: tuple
    distance: object = None
    cell_bits: bool = False

    def box(self, idx, iso, active):
        """The box the loop looks at for cell ``idx``: ``(occupied, lo, size)``, with
        ``lo`` and ``size`` in cells per axis. That is the cell itself where its brick
        may hold the iso-value (``occupied`` where, with ``cell_bits``, the cell's own
        corners straddle it too: else the loop steps over it untested), else the cube
        of bricks within Chebyshev distance ``D - 1`` of its brick (all empty), clipped
        to the grid."""
        shift = self.brick.bit_length() - 1
        bx, by, _ = self.bricks_xyz
        # One axis at a time: scalar ops trace faster (see traversal/dda.py)
        m = [idx[a] >> shift for a in range(3)]
        b = mi.UInt32(m[0]) + bx * (mi.UInt32(m[1]) + by * mi.UInt32(m[2]))
        if self.cell_bits:
            entry = gather_half(self.distance, b, active)
            dist = mi.Int32(entry & 0xFF)
            near = dist == 0
            bit = mi.UInt32((idx[0] & 1) | ((idx[1] & 1) << 1) | ((idx[2] & 1) << 2))
            occupied = near & (((entry >> (bit + 8)) & 1) != 0)
        else:
            dist = gather_byte(self.distance, b, active)
            occupied = near = dist == 0
        box_lo, box_size = [], []
        for a in range(3):
            lo = dr.maximum((m[a] - (dist - 1)) << shift, 0)
            hi = dr.minimum((m[a] + dist) << shift, self.cells_xyz[a])
            box_lo.append(dr.select(near, idx[a], lo))
            box_size.append(dr.select(near, 1, hi - lo))
        return occupied, mi.Vector3i(*box_lo), mi.Vector3i(*box_size)


# ------------------------------------------------------------------ two levels ----------

CODE_MAX = 0xFFFF      # brick bounds are 16-bit codes, (min, max) packed in one word


@dataclass
class BoundCodes:
    """How :func:`brick_codes` turns brick bounds into 16-bit codes: code ``q`` stands
    for the value ``offset + q * step``. Integer samples spanning at most 65536 values
    get ``step`` 1 and ``margin`` 0: the codes are the values, exactly. Others get
    ``step`` = range / 65535 and a margin of one code on each side (the float32
    rounding of the code is far below one code), so a brick's min code never stands
    for more than its min, its max code never for less than its max: a conservative
    bound, never one that skips a brick holding the iso-value."""
    offset: float
    step: float
    margin: int
    byte_shift: int = 8      # 8-bit codes: the 16-bit ones >> this (byte_codes)

    def iso_codes(self, iso: float) -> tuple[int, int]:
        """``(q_lo, q_hi)``: a brick whose ``[min, max]`` holds ``iso`` has min code
        <= ``q_lo`` and max code >= ``q_hi`` (the kernel's test, two integer compares).
        ``iso`` rounded to float32 first, as the kernel compares the samples with it."""
        x = (float(np.float32(iso)) - self.offset) / self.step
        q_lo = int(np.floor(x)) + self.margin
        q_hi = int(np.ceil(x)) - self.margin
        return min(max(q_lo, 0), CODE_MAX), min(max(q_hi, 0), CODE_MAX)


def bound_codes(lo: float, hi: float, integer: bool) -> BoundCodes:
    """The :class:`BoundCodes` of samples in ``[lo, hi]`` (``integer``: integer
    samples, coded exactly where they span at most 65536 values)."""
    if integer and hi - lo <= CODE_MAX:
        top = int(hi - lo)                      # the largest code
        return BoundCodes(lo, 1.0, 0, max(top.bit_length() - 8, 0))
    return BoundCodes(lo, (hi - lo) / CODE_MAX if hi > lo else 1.0, 1, 8)


def brick_codes(mins: np.ndarray, maxs: np.ndarray, codes: BoundCodes) -> np.ndarray:
    """Per brick of ``mins``, ``maxs`` (any shape, any type of :func:`brick_minmax`)
    one uint32 word, flat: the min code (rounded down, :class:`BoundCodes`) in the low
    16 bits, the max code (rounded up) in the high ones."""
    off = np.float32(codes.offset)
    mins = np.asarray(mins, np.float32)       # integer bounds: exact in float32
    maxs = np.asarray(maxs, np.float32)
    if codes.step == 1.0 and not codes.margin:
        # integer samples: the codes are exact, no rounding to do
        q_min = mins.ravel() - off
        q_max = maxs.ravel() - off
    else:
        inv = np.float32(1.0 / codes.step)
        q_min = np.floor((mins.ravel() - off) * inv)
        q_max = np.ceil((maxs.ravel() - off) * inv)
    if codes.margin:
        q_min -= codes.margin
        q_max += codes.margin
    np.clip(q_min, 0, CODE_MAX, out=q_min)
    np.clip(q_max, 0, CODE_MAX, out=q_max)
    words = q_max.astype(np.uint32)
    words <<= 16
    words |= q_min.astype(np.uint32)
    return words


def dilate_minmax(mins: np.ndarray, maxs: np.ndarray, radius: int):
    """Per brick, the (min, max) over the cube of ``2 radius + 1`` bricks around it
    (clipped to the grid): separable, ``2 radius`` elementwise ops per axis."""
    out = []
    for a, op in ((mins, np.minimum), (maxs, np.maximum)):
        for axis in range(3):
            b = a.copy()
            n = a.shape[axis]
            for r in range(1, min(radius, n - 1) + 1):
                lo = [slice(None)] * 3
                hi = [slice(None)] * 3
                lo[axis], hi[axis] = slice(None, n - r), slice(r, None)
                op(b[tuple(hi)], a[tuple(lo)], out=b[tuple(hi)])
                op(b[tuple(lo)], a[tuple(hi)], out=b[tuple(lo)])
            a = b
        out.append(a)
    return out[0], out[1]


# Radii, in fine bricks, of the two cubes around a fine brick whose bounds its
# two-level word also holds (TwoLevel): an empty cube of 2r + 1 bricks is leapt at once
NEAR_RADII = (1, 2)
# Brick planes (Z) coded at a time by two_level_words (bounds its temporaries)
SLAB = 16


def byte_codes(words: np.ndarray, shift: int) -> tuple[np.ndarray, np.ndarray]:
    """The 16-bit code pairs of :func:`brick_codes` words as 8-bit ones, ``(min, max)``
    uint8 arrays: the min rounded down, the max rounded up (at most 255), code ``c``
    standing for the 16-bit codes ``[c << shift, (c + 1) << shift)`` (``shift``:
    :attr:`BoundCodes.byte_shift`, so that the codes in use fit a byte); still a
    conservative bound. Codes are monotone in the values, so the bound of a cube of
    bricks is the min / max of their codes (:func:`two_level_words` dilates these)."""
    q_min = ((words & CODE_MAX) >> shift).astype(np.uint8)
    q_max = np.minimum(((words >> 16) + ((1 << shift) - 1)) >> shift, 255).astype(np.uint8)
    return q_min, q_max


def two_level_words(mins: np.ndarray, maxs: np.ndarray, codes: BoundCodes,
                    radii=NEAR_RADII) -> np.ndarray:
    """The fine words of :class:`TwoLevel`, flat uint64 in (Z, Y, X) order: bits 0-31
    the 16-bit codes of the brick's own (min, max) (:func:`brick_codes`), bits 32-47
    and 48-63 the 8-bit codes (:func:`byte_codes`; min in the low byte) of the (min,
    max) over the cubes of ``2 r + 1`` bricks around it for the two radii ``r``
    (:func:`dilate_minmax` on the 8-bit codes). A slab of :data:`SLAB` brick planes at
    a time per CPU (with the larger radius of halo; :func:`for_slabs`); little-endian
    words, as the grid store's."""
    r1, r2 = radii
    nz = mins.shape[0]
    plane = mins[0].size
    words = np.empty(mins.size, np.uint64)
    halves = words.view(np.uint32).reshape(-1, 2)       # (low, high) 32 bits

    def slab(z0, z1):
        h0, h1 = max(z0 - r2, 0), min(z1 + r2, nz)
        own = brick_codes(mins[h0:h1], maxs[h0:h1], codes)
        b_min, b_max = (b.reshape((h1 - h0,) + mins.shape[1:])
                        for b in byte_codes(own, codes.byte_shift))
        near = dilate_minmax(b_min, b_max, r1)
        wide = dilate_minmax(*near, r2 - r1)             # the r1 cube grown by r2 - r1
        inner = slice(z0 - h0, z1 - h0)
        high = wide[1][inner].astype(np.uint32)
        for part in (wide[0], near[1], near[0]):
            high <<= 8
            high |= part[inner]
        rows = slice(z0 * plane, z1 * plane)
        halves[rows, 0] = own[(z0 - h0) * plane:(z1 - h0) * plane]
        halves[rows, 1] = high.ravel()

    for_slabs(slab, nz, SLAB)
    return words


@dataclass
class TwoLevel:
    """Skip structure of :class:`Macrocell` at ``levels=2``: a coarse level of
    ``coarse``^3-cell bricks (``coarse_xyz`` per axis) with the per-iso Chebyshev
    distance of :class:`BrickDistance` (uint8, ``distance``), over a fine level of
    ``brick``^3-cell bricks (``bricks_xyz``) whose bounds are iso-independent codes,
    one uint64 word per brick (``words``, built once, :func:`two_level_words`): the
    brick's (min, max) in 16-bit codes and those of the cubes of ``2 r + 1`` bricks
    around it (``radii``) in 8-bit ones, compared in the kernel with the opaque codes
    of the iso-value (``q_lo``, ``q_hi``: :meth:`BoundCodes.iso_codes`; ``q_lo8``,
    ``q_hi8`` the same as 8-bit codes). Only the coarse distances and the four codes
    change with the iso-value. Flat arrays in (Z, Y, X) order; every
    field a dataclass field (see :class:`~isomitsuba.grid.GridStore`)."""
    brick: int
    bricks_xyz: tuple
    coarse: int
    coarse_xyz: tuple
    cells_xyz: tuple
    radii: tuple = NEAR_RADII
    words: object = None
    distance: object = None
    q_lo: object = None
    q_hi: object = None
    q_lo8: object = None       # the same as 8-bit codes (byte_codes)
    q_hi8: object = None

    def box(self, idx, iso, active):
        """``(occupied, lo, size)`` for cell ``idx``: where the coarse brick is at
        Chebyshev distance ``D > 0`` from every coarse brick that may hold the
        iso-value, the empty cube of coarse bricks within ``D - 1`` of it (as
        :class:`BrickDistance`); else the cell itself where its fine brick's codes
        may hold the iso-value, else the larger empty cube of ``2 r + 1`` fine bricks
        around that brick (``radii``), else the brick alone."""
        cells = mi.Vector3i(self.cells_xyz)
        # ---- Coarse level: the leap over a cube of empty coarse bricks
        cshift = self.coarse.bit_length() - 1
        cx, cy, _ = self.coarse_xyz
        mc = idx >> cshift
        cb = mi.UInt32(mc.x) + cx * (mi.UInt32(mc.y) + cy * mi.UInt32(mc.z))
        dist = gather_byte(self.distance, cb, active)
        far = dist > 0
        # ---- Fine level: the brick's codes against the iso-value's (one gather)
        shift = self.brick.bit_length() - 1
        bx, by, _ = self.bricks_xyz
        m = idx >> shift
        b = mi.UInt32(m.x) + bx * (mi.UInt32(m.y) + by * mi.UInt32(m.z))
        near = active & (dist == 0)
        w = gather(self.words, b, near, mi.UInt64)
        own, around = mi.UInt32(w & 0xFFFFFFFF), mi.UInt32(w >> 32)
        occupied = near & ((own & CODE_MAX) <= self.q_lo) & ((own >> 16) >= self.q_hi)
        # the cubes around the brick, 8-bit codes: empty where the iso-value's
        # (rounded down, so never a cube that may hold it) lies outside
        miss1 = ((around & 0xFF) > self.q_lo8) | (((around >> 8) & 0xFF) < self.q_hi8)
        miss2 = (((around >> 16) & 0xFF) > self.q_lo8) | ((around >> 24) < self.q_hi8)
        r1, r2 = self.radii
        r = dr.select(miss2, mi.Int32(r2), dr.select(miss1, mi.Int32(r1), 0))
        lo = dr.select(far, dr.maximum((mc - (dist - 1)) << cshift, 0),
                       dr.maximum((m - r) << shift, 0))
        hi = dr.select(far, dr.minimum((mc + dist) << cshift, cells),
                       dr.minimum((m + r + 1) << shift, cells))
        return (occupied, dr.select(occupied, idx, lo),
                dr.select(occupied, mi.Vector3i(1), hi - lo))


# Two levels where the fine bricks number more than this (levels="auto"), i.e. above
# 128^3 at brick 2, so BrainSmall and 128^3 keep one level: measured in
# docs/results-levels.md: at 256^3 and 512^3 two levels cost
# ~10-20 % more CPU per frame and make the iso-value change 10-50x cheaper
TWO_LEVEL_BRICKS = 2 ** 18

DEFAULT_BRICK = 2      # chosen by scripts/bench_core.py (docs/results-core.md)


class Macrocell(CellTraversal):
    """DDA that leaps over cubes of empty min-max bricks of ``brick``^3 cells (distance
    field rebuilt per iso-value)."""

    name = "macrocell"
    parameters = {"brick": DEFAULT_BRICK, "levels": "auto", "coarse": "auto"}

    @classmethod
    def parse(cls, name, value):
        if name == "levels":
            # "auto" (by the number of bricks: TWO_LEVEL_BRICKS), 1 or 2
            text = str(value).strip()
            if text not in ("auto", "1", "2"):
                raise ParameterError(f'isosurface: levels must be "auto", 1 or 2, got '
                                     f'"{value}"')
            return text if text == "auto" else int(text)
        if name == "coarse" and str(value).strip() == "auto":
            return "auto"
        # "brick", "coarse": a power of two >= 2, written as an integer
        try:
            size = int(value)
        except (TypeError, ValueError):
            size = 0
        if size < 2 or size & (size - 1) or str(value).strip() != str(size):
            extra = ' or "auto"' if name == "coarse" else ""
            raise ParameterError(f'isosurface: {name} must be a power of two >= 2{extra}, '
                                 f'got "{value}"')
        return size

    def bind_grid(self, grid):
        # The cell bits are built in a kernel on the grid store (set_iso)
        self._grid = grid

    def build(self, values, bricks):
        self._values = None
        self._grid = None
        cells = tuple(n - 1 for n in values.shape[::-1])
        self._mins, self._maxs = bricks(self.brick)
        self.two_level = (self._mins.size > TWO_LEVEL_BRICKS if self.levels == "auto"
                          else self.levels == 2)
        if not self.two_level:
            # The min-max bricks stay on the CPU: the kernel reads only the distances
            # derived from them per iso-value (set_iso)
            self.skip = BrickDistance(self.brick, self._mins.shape[::-1], cells,
                                      cell_bits=self.brick == 2)
            if self.skip.cell_bits:
                # The samples (the grid store's host view on LLVM, not a copy), for the
                # per-iso cell bits
                self._values = values
            return
        coarse = coarse_size(values.shape[::-1], self.brick) if self.coarse == "auto" \
            else self.coarse
        if coarse <= self.brick:
            raise ParameterError(f"isosurface: coarse ({coarse}) must be larger than "
                                 f"brick ({self.brick})")
        # The fine bounds as codes in the kernel (once per volume); the coarse bounds
        # stay on the CPU, for the per-iso distances
        self._cmins, self._cmaxs = bricks(coarse)
        self._codes = bound_codes(float(self._cmins.min()), float(self._cmaxs.max()),
                                  np.dtype(values.dtype).kind in "iu")
        words = two_level_words(self._mins, self._maxs, self._codes)
        jit = dr.is_jit_v(mi.Float)
        self.skip = TwoLevel(self.brick, self._mins.shape[::-1], coarse,
                             self._cmins.shape[::-1], cells, NEAR_RADII,
                             words=dr.copy(mi.UInt64(words)) if jit else words)
        del words
        if jit:
            dr.eval(self.skip.words)

    def set_iso(self, iso):
        jit = dr.is_jit_v(mi.Float)
        if not self.two_level:
            if not self.skip.cell_bits:
                dist = empty_distance(self._mins, self._maxs, iso).ravel()
                self.skip.distance = pack_bytes(dist, jit)
                return
            dist = empty_distance(self._mins, self._maxs, iso).ravel()
            if jit and self._grid is not None:
                # The bits in a kernel on the grid store (O(bricks) lanes); never
                # differentiated, whatever the samples' gradients
                with dr.suspend_grad():
                    self.skip.distance = cell_bits_entries(
                        self._grid, dist, self.skip.bricks_xyz, dr.opaque(mi.Float, iso))
                dr.eval(self.skip.distance)
                return
            entries = dist.astype(np.uint16)
            entries |= cell_straddle_bits(self._values, iso).ravel().astype(np.uint16) << 8
            self.skip.distance = pack_halves(entries, jit)
            return
        dist = empty_distance(self._cmins, self._cmaxs, iso).ravel()
        q_lo, q_hi = self._codes.iso_codes(iso)
        self.skip.distance = pack_bytes(dist, jit)
        q_lo8, q_hi8 = q_lo >> self._codes.byte_shift, q_hi >> self._codes.byte_shift
        for key, q in (("q_lo", q_lo), ("q_hi", q_hi), ("q_lo8", q_lo8), ("q_hi8", q_hi8)):
            setattr(self.skip, key, dr.opaque(mi.UInt32, q) if jit else q)

    def describe(self) -> str:
        levels = getattr(self, "two_level", None)
        if levels is None:
            return super().describe()
        extra = f", coarse={self.skip.coarse}" if levels else ""
        return f"{self.name}(brick={self.brick}, levels={2 if levels else 1}{extra})"
