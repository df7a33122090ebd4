"""Amanatides–Woo 3D-DDA over cells, leaping over empty space with min-max bricks.

One symbolic Dr.Jit loop walks every ray through the grid. Each iteration looks at a
*box* around the current cell:

- the cell itself, where its brick may hold the iso-value: it gets the per-cell bracket
  test and the ray steps to the neighbouring cell;
- else the largest cube of bricks around the current brick that is known to be empty
  (its Chebyshev distance to the nearest brick that may hold the iso-value, see
  :mod:`.macrocell`): the ray leaps to where it leaves that cube.

Both cases share one exit computation. The cell test sits in a symbolic ``if``: Dr.Jit's
LLVM backend branches around it for SIMD packets in which no lane tests a cell, so
packets that only leap do not pay for the corner gathers and the bracket.

Grid space: node (i, j, k) at point (i, j, k); cell (i, j, k) spans [i, i+1] x ... .
The loop works on the ray ``o + s d`` re-based at its entry into the grid (``s = 0``),
and reports the first cell whose bracket test succeeds, with the bracket in that cell's
local parameter ``sigma = s - s_cell``.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..cell.cubic import cubic_coefficients, eval_cubic

# Corner offsets in the order c[i + 2j + 4k]
CORNERS = [(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)]


def gather(source, index, active, dtype=None):
    """``dr.gather`` of one value per lane (``mi.Float`` unless ``dtype``); in scalar
    variants (one ray at a time) a plain indexed read, as Dr.Jit has no scalar gather
    into a Python number."""
    if dr.is_jit_v(mi.Float):
        return dr.gather(mi.Float if dtype is None else dtype, source, index, active)
    return source[index] if active else 0


@dataclass
class BrickLevel:
    """One level of a min-max pyramid (octree / nested grids): ``size`` cells per brick
    edge (a power of two), bounds flat in (Mz, My, Mx) order over ``dims_xyz`` bricks.
    Compared with the iso-value in the kernel, so nothing depends on it."""
    size: int
    mins: object
    maxs: object
    dims_xyz: tuple


@dataclass
class GridBuffers:
    """Dr.Jit-side data of one grid, as the traversal and the cell tests read it.

    ``values`` are the node samples, flat in (Z, Y, X) order. ``distance`` holds, per
    brick of ``brick``^3 cells (flat in (Mz, My, Mx) order over ``bricks_xyz`` =
    (Mx, My, Mz)), the Chebyshev distance in bricks to the nearest brick that may hold
    the iso-value (0: this one may); it is rebuilt when the iso-value changes. Only what
    the chosen methods need is set (no bricks for a plain DDA, no gradients unless
    ``grid`` normals).

    Every field is a dataclass field: Dr.Jit rebuilds dataclasses from their fields
    when it traces a loop, and would drop anything else.
    """
    values: object
    shape_xyz: tuple             # nodes along X, Y, Z
    brick: int = 0               # cells per brick edge (power of two); 0: no bricks
    distance: object = None
    bricks_xyz: tuple = (1, 1, 1)
    gradients: object = None     # (Z, Y, X, 3) vertex gradients, only for 'grid' normals
    levels: tuple = ()           # min-max pyramid, coarsest first (octree / nested only)

    def node_index(self, idx):
        nx, ny, _ = self.shape_xyz
        return mi.UInt32(idx.x) + nx * (mi.UInt32(idx.y) + ny * mi.UInt32(idx.z))

    def box(self, idx, iso, active):
        """The box the traversal looks at for cell ``idx``: ``(occupied, lo, size)``,
        with ``lo`` and ``size`` in cells per axis. That is the cell itself where its
        brick may hold the iso-value, else the cube of bricks within Chebyshev distance
        ``D - 1`` of its brick (all empty), clipped to the grid; with a min-max pyramid,
        the coarsest empty node around the cell."""
        if self.levels:
            return self._pyramid_box(idx, iso, active)
        if not self.brick:
            return mi.Bool(True), idx, mi.Vector3i(1)
        shift = self.brick.bit_length() - 1
        bx, by, _ = self.bricks_xyz
        m = idx >> shift
        b = mi.UInt32(m.x) + bx * (mi.UInt32(m.y) + by * mi.UInt32(m.z))
        dist = mi.Int32(gather(self.distance, b, active, getattr(mi, "UInt8", None)))
        occupied = dist == 0
        cells = mi.Vector3i([n - 1 for n in self.shape_xyz])
        lo = dr.maximum((m - (dist - 1)) << shift, 0)
        hi = dr.minimum((m + dist) << shift, cells)
        return (occupied, dr.select(occupied, idx, lo),
                dr.select(occupied, mi.Vector3i(1), hi - lo))

    def _pyramid_box(self, idx, iso, active):
        """Octree / nested grids without a stack: every step looks the cell up in every
        level and takes the coarsest node whose [min, max] misses the iso-value (a
        restart from the root, instead of the study's local rays into the children)."""
        occupied, box_lo, box_size = mi.Bool(True), idx, mi.Vector3i(1)
        for level in reversed(self.levels):          # fine to coarse: coarse wins
            shift = level.size.bit_length() - 1
            bx, by, _ = level.dims_xyz
            m = idx >> shift
            b = mi.UInt32(m.x) + bx * (mi.UInt32(m.y) + by * mi.UInt32(m.z))
            full = ((gather(level.mins, b, active) <= iso) &
                    (gather(level.maxs, b, active) >= iso))
            box_lo = dr.select(full, box_lo, m << shift)
            box_size = dr.select(full, box_size, mi.Vector3i(level.size))
            occupied &= full
        return occupied, box_lo, box_size

    def sample(self, p, active):
        """The trilinear interpolant at grid-space points ``p``, clamped to the grid."""
        hi = mi.Vector3f([n - 1 for n in self.shape_xyz])
        p = dr.clip(p, 0, hi)
        cell = dr.clip(mi.Vector3i(dr.floor(p)), 0, mi.Vector3i(hi) - 1)
        u = p - mi.Vector3f(cell)
        c = self.corners(cell, 0, active)
        x = [dr.lerp(c[2 * m], c[2 * m + 1], u.x) for m in range(4)]
        y = [dr.lerp(x[2 * m], x[2 * m + 1], u.y) for m in range(2)]
        return dr.lerp(y[0], y[1], u.z)

    def corners(self, idx, iso, active):
        """The 8 corner values of cell ``idx`` minus ``iso``, ordered c[i + 2j + 4k]."""
        nx, ny, _ = self.shape_xyz
        base = self.node_index(idx)
        return [gather(self.values, base + (i + nx * (j + ny * k)), active) - iso
                for i, j, k in CORNERS]


@dataclass
class Hit:
    """First bracketed cell of each ray (valid where ``found``)."""
    found: mi.Bool
    cell: mi.Vector3i      # cell index (X, Y, Z)
    s_cell: mi.Float       # ray parameter (from the grid entry) where it enters the cell
    lo: mi.Float           # bracket in the cell's local parameter
    hi: mi.Float
    steps: mi.UInt32       # loop iterations: cells tested + empty-space leaps
    exhausted: mi.Bool     # the step budget ended the walk (reported as no hit)
    DRJIT_STRUCT = {"found": mi.Bool, "cell": mi.Vector3i, "s_cell": mi.Float,
                    "lo": mi.Float, "hi": mi.Float, "steps": mi.UInt32,
                    "exhausted": mi.Bool}


def step_budget(shape_xyz) -> int:
    """Loop iterations a DDA walk through a grid of ``shape_xyz`` nodes may take.

    Every iteration ends where the ray leaves its box, on a grid plane, and the planes
    of each axis are crossed in order: a ray crosses at most ``sum(cells) + 3`` planes
    inside the grid, and a tie (a ray through an edge or a vertex) costs one
    zero-length iteration per extra plane, so a walk takes at most ``sum(cells) + 4``
    iterations. Twice that plus 8 leaves room for rounding, and the budget is never
    reached by a ray the loop handles correctly (``tests/test_bounds.py`` measures the
    largest walk); a step that does not advance (a bug) ends at the budget instead of
    looping forever."""
    return 2 * (sum(n - 1 for n in shape_xyz) + 4) + 8


def local_origin(o, d, s_cell, cell):
    """The ray point at ``s_cell`` in the local coordinates of ``cell`` ([0, 1]^3)."""
    return mi.Vector3f(dr.fma(d, s_cell, o) - mi.Vector3f(cell))


def entry_cell(o, d, cells):
    """The cell that contains the ray just after its entry point ``o``: a coordinate
    exactly on a cell boundary belongs to the cell the ray is heading into."""
    f = dr.floor(o)
    idx = mi.Vector3i(f)
    idx = dr.select((d < 0) & (o == f), idx - 1, idx)
    return dr.clip(idx, 0, mi.Vector3i(cells) - 1)


@dr.syntax
def first_cell(grid: GridBuffers, o, d, s_end, iso, bracket, active, budget) -> Hit:
    """Walk rays ``o + s d`` (grid space, ``s`` in ``[0, s_end]``, ``o`` inside the grid)
    and return the first cell where ``bracket`` finds a root of the iso-surface.

    At most ``budget`` iterations (a ``mi.UInt32``, opaque: :func:`step_budget`): a
    lane still walking then ends with no hit and ``exhausted`` set."""
    cells = [n - 1 for n in grid.shape_xyz]
    n_cells = mi.Vector3i(*cells)
    pos = d > 0
    inv_d = dr.rcp(d)

    # ------------------------- Loop state -------------------------
    idx = entry_cell(o, d, cells)         # current cell
    s = mi.Float(0)                       # ray parameter where it enters `idx`
    found = mi.Bool(False)                # a bracket was found in `idx`
    lo = mi.Float(0)                      # bracket, local to the cell
    hi = mi.Float(0)
    steps = mi.UInt32(0)                  # iterations, for statistics
    f_in = mi.Float(0)                    # field at the entry of `idx`, from the previous cell
    carried = mi.Bool(False)              # f_in is valid (the previous box was a tested cell)
    exhausted = mi.Bool(False)            # ended by the step budget
    active = mi.Bool(active)

    while dr.hint(active, max_iterations=sum(cells) + 8, label="isosurface_dda"):
        # ---- Which box to look at: the cell, or the empty cube of bricks around it
        occupied, box_lo, box_size = grid.box(idx, iso, active)

        # ---- Where the ray leaves the box
        bound = mi.Vector3f(box_lo + dr.select(pos, box_size, mi.Vector3i(0)))
        t_axis = dr.select(d == 0, dr.inf, (bound - o) * inv_d)
        s_next = dr.minimum(dr.min(t_axis), s_end)

        # ---- Cell test: bracket the first root of the cell's cubic on [s, s_next].
        # A symbolic `if`: the LLVM backend branches around it for SIMD packets in
        # which no lane tests a cell (all leap), which is most packets in empty space
        test = active & occupied
        hit, b_lo, b_hi, f1 = mi.Bool(False), mi.Float(0), mi.Float(0), mi.Float(0)
        if test:
            c = grid.corners(idx, iso, test)
            k = cubic_coefficients(c, local_origin(o, d, s, idx), d)
            s1 = dr.maximum(s_next - s, 0)
            # Two cells evaluate their shared face point with different rounding;
            # taking the entry value from the previous cell keeps the signs along the
            # ray consistent, so a root on (or within rounding of) a face is never lost
            f0 = dr.select(carried, f_in, eval_cubic(k, mi.Float(0)))
            f1 = eval_cubic(k, s1)
            hit, b_lo, b_hi = bracket(k, mi.Float(0), s1, f0, f1)
            hit &= test
        found |= hit
        lo = dr.select(hit, b_lo, lo)
        hi = dr.select(hit, b_hi, hi)

        # ---- Advance to the neighbouring cell (or brick) across the exit face
        exit_x = (t_axis.x <= t_axis.y) & (t_axis.x <= t_axis.z)
        exit_y = (t_axis.y < t_axis.x) & (t_axis.y <= t_axis.z)   # ties: x, then y
        exit_z = (t_axis.z < t_axis.x) & (t_axis.z < t_axis.y)
        beyond = dr.select(pos, box_lo + box_size, box_lo - 1)
        inside = dr.clip(mi.Vector3i(dr.floor(dr.fma(d, s_next, o))),
                         box_lo, dr.minimum(box_lo + box_size, n_cells) - 1)
        stay = dr.select(occupied, idx, inside)
        nxt = mi.Vector3i(dr.select(exit_x, beyond.x, stay.x),
                          dr.select(exit_y, beyond.y, stay.y),
                          dr.select(exit_z, beyond.z, stay.z))
        idx = dr.select(hit, idx, nxt)
        s = dr.select(hit, s, s_next)
        f_in, carried = f1, occupied
        steps += 1
        active &= (hit == False) & (s < s_end) & dr.all((idx >= 0) & (idx < n_cells))  # noqa: E712
        # ---- The step budget: a walk that has not ended by now never will
        exhausted = active & (steps >= budget)
        active &= steps < budget

    return Hit(found, idx, s, lo, hi, steps, exhausted)
