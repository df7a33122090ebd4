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

The loop (:func:`first_cell`) is shared by every cell-walking traversal: they differ
only in the *skip structure* whose ``box(idx, iso, active)`` says which box the loop looks
at (:class:`EveryCell` here; :class:`~.macrocell.BrickDistance`,
:class:`~.pyramid.MinMaxPyramid`). :class:`CellTraversal` runs the loop and hands the
bracketed cell to the cell method (``place_found``); :class:`DDA` is the plain one.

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
from ..cell.roots import fmax, fmin
from ..grid import GridStore
from .base import Traversal


@dataclass
class EveryCell:
    """The skip structure of the plain DDA: the box is always the current cell."""

    def box(self, idx, iso, active):
        return mi.Bool(True), idx, mi.Vector3i(1)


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


# The loop's helpers work one axis at a time: a scalar Dr.Jit op traces in about half
# the time of one component of a vector op (a select: a third), and the loop is traced
# anew every frame; the ops, and so the kernel, are the same


def local_origin(o, d, s_cell, cell):
    """The ray point at ``s_cell`` in the local coordinates of ``cell`` ([0, 1]^3)."""
    return mi.Vector3f(*(dr.fma(d[a], s_cell, o[a]) - mi.Float(cell[a]) for a in range(3)))


def entry_cell(o, d, cells):
    """The cell that contains the ray just after its entry point ``o``: a coordinate
    exactly on a cell boundary belongs to the cell the ray is heading into."""
    idx = []
    for a in range(3):
        f = dr.floor(o[a])
        i = mi.Int32(f)
        i = dr.select((d[a] < 0) & (o[a] == f), i - 1, i)
        idx.append(dr.clip(i, 0, cells[a] - 1))
    return mi.Vector3i(*idx)


@dr.syntax
def first_cell(grid: GridStore, skip, o, d, s_end, iso, bracket, active, budget) -> Hit:
    """Walk rays ``o + s d`` (grid space, ``s`` in ``[0, s_end]``, ``o`` inside the grid)
    and return the first cell where ``bracket`` finds a root of the iso-surface;
    ``skip.box`` says which box each step looks at (see the module doc).

    At most ``budget`` iterations (a ``mi.UInt32``, opaque: :func:`step_budget`): a
    lane still walking then ends with no hit and ``exhausted`` set."""
    cells = [n - 1 for n in grid.shape_xyz]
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
    cell = mi.Vector3i(0)                 # the cell of the bracket (where found)
    s_cell = mi.Float(0)                  # ray parameter where the ray enters `cell`
    active = mi.Bool(active)

    # Loop state: what the body writes. What it only reads is excluded, else
    # @dr.syntax makes it state too and Dr.Jit (OptimizeLoops) traces the body a second
    # time to drop it again, every frame (20 of 32 variables; ~1 ms of a 512^2 frame)
    while dr.hint(active, max_iterations=sum(cells) + 8, label="isosurface_dda",
                  exclude=[grid, skip, o, d, s_end, iso, bracket, budget, cells, pos,
                           inv_d]):
        # ---- Which box to look at: the cell, or the empty cube of bricks around it
        occupied, box_lo, box_size = skip.box(idx, iso, active)

        # ---- Where the ray leaves the box (per axis, see local_origin)
        box_hi = [box_lo[a] + box_size[a] for a in range(3)]
        t_axis = []
        for a in range(3):
            bound = mi.Float(dr.select(pos[a], box_hi[a], box_lo[a]))
            t_axis.append(dr.select(d[a] == 0, dr.inf, (bound - o[a]) * inv_d[a]))
        s_next = fmin(fmin(fmin(t_axis[0], t_axis[1]), t_axis[2]), s_end)

        # ---- Cell test: bracket the first root of the cell's cubic on [s, s_next].
        # A symbolic `if`: the LLVM backend branches around it for SIMD packets in
        # which no lane tests a cell (all leap), which is most packets in empty space
        test = active & occupied
        hit, b_lo, b_hi, f1 = mi.Bool(False), mi.Float(0), mi.Float(0), mi.Float(0)
        if dr.hint(test, exclude=[grid, o, d, iso, bracket, carried, f_in, idx, s, s_next,
                                  test]):
            c = grid.corners(idx, iso, test)
            k = cubic_coefficients(c, local_origin(o, d, s, idx), d)
            s1 = fmax(s_next - s, mi.Float(0))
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
        tx, ty, tz = t_axis
        exit_x = (tx <= ty) & (tx <= tz)
        exit_y = (ty < tx) & (ty <= tz)   # ties: x, then y
        exit_z = (tz < tx) & (tz < ty)
        exits = (exit_x, exit_y, exit_z)
        nxt, in_grid = [], mi.Bool(True)
        for a in range(3):
            beyond = dr.select(pos[a], box_hi[a], box_lo[a] - 1)
            inside = dr.clip(mi.Int32(dr.floor(dr.fma(d[a], s_next, o[a]))),
                             box_lo[a], dr.minimum(box_hi[a], cells[a]) - 1)
            stay = dr.select(occupied, idx[a], inside)
            nxt.append(dr.select(exits[a], beyond, stay))
            in_grid &= (nxt[a] >= 0) & (nxt[a] < cells[a])
        nxt = mi.Vector3i(*nxt)
        # The walk goes on to `nxt` whatever the cell test says, and the bracketed cell
        # is kept apart: the next iteration's address arithmetic and gathers do not wait
        # for the test (one SIMD packet at a time per thread: the loop's dependency
        # chain is its speed limit), and a lane with a hit leaves the loop anyway
        cell = mi.Vector3i(*(dr.select(hit, idx[a], cell[a]) for a in range(3)))
        s_cell = dr.select(hit, s, s_cell)
        idx, s = nxt, s_next
        f_in, carried = f1, occupied
        steps += 1
        active &= (hit == False) & (s < s_end) & in_grid  # noqa: E712
        # ---- The step budget: a walk that has not ended by now never will
        active &= steps < budget

    # Ended by the budget: no other reason to stop holds (derived here, not carried in
    # the loop: one state variable fewer)
    exhausted = ~found & (s < s_end) & (steps >= budget)
    for a in range(3):
        exhausted &= (idx[a] >= 0) & (idx[a] < cells[a])
    # Lanes without a hit report where they stopped
    return Hit(found, dr.select(found, cell, idx), dr.select(found, s_cell, s), lo, hi,
               steps, exhausted)


class CellTraversal(Traversal):
    """A traversal that walks cells with :func:`first_cell` and its skip structure
    ``self.skip`` (set by :meth:`build`), then places the hit in the bracketed cell by
    the cell method (``place_found``: float64 re-bracketing and refinement)."""

    skip = EveryCell()

    def step_budget(self, shape_xyz) -> int:
        return step_budget(shape_xyz)

    def find(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        hit = first_cell(grid, self.skip, o, d, s_end, iso, method.bracket, active, budget)
        sigma = method.place_found(grid, hit.found, hit.cell, hit.s_cell, hit.lo, hit.hi,
                                   o64, d64, d, iso)
        return (hit.found, hit.cell, mi.Float64(hit.s_cell) + mi.Float64(sigma), hit.steps,
                hit.exhausted)

    def occluded(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        # The loop's bracket decides the hit; the placement inside it does not
        return first_cell(grid, self.skip, o, d, s_end, iso, method.bracket, active,
                          budget).found


class DDA(CellTraversal):
    """Every cell along the ray, no empty-space skipping."""

    name = "dda"
