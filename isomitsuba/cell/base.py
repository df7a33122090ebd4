"""The interface of an intersection method, and what every method shares.

A method finds the hit inside one cell along a ray. The traversal loop calls
:meth:`Method.bracket` on every candidate cell; once a ray has a bracket, the shape calls
:meth:`Method.place_in_cell` (which rebuilds the cell's cubic from a float64-exact origin,
re-brackets it and calls :meth:`Method.refine`); traversals that sample the field at
points instead of walking cells (``march``) call :meth:`Method.place_on_segment`.

Conventions: ``k`` is the cell's cubic along the ray (:mod:`.cubic`) in the cell's local
ray parameter ``s`` (0 at the point the traversal re-based the ray at, unit direction in
cells); corner values are minus the iso-value; grid space as in :mod:`isomitsuba.grid`.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from .cubic import cubic_coefficients, eval_cubic
from .roots import illinois


class Method:
    """Base class of the intersection methods (see the module doc).

    Class attributes: ``name`` (the registry key), ``parameters`` (tunable parameters and
    their defaults; :func:`isomitsuba.cell.make_method` sets them as attributes),
    ``exact`` (whether it returns the first root of the cell's interpolant), and
    ``spawn_floor`` (the least offset, in cells, that a ray spawned from its hits needs
    beyond the hit's error bound not to find the surface it leaves again; 0 for methods
    that detect crossings by sign tests).
    """

    name = ""
    parameters: dict = {}
    exact = False
    spawn_floor = 0.0
    # Illinois steps of place_on_segment (the stepping traversal's refinement)
    segment_iterations = 16

    def bracket(self, k, s0, s1, f0, f1):
        """``(hit, lo, hi)``: whether the method finds a crossing of the cubic ``k`` on
        ``[s0, s1]`` (end values ``f0``, ``f1``), and the bracket that holds it. Runs in
        the traversal loop, for every candidate cell."""
        raise NotImplementedError

    def refine(self, k, lo, hi, margin=0.0):
        """The hit inside the bracket ``[lo, hi]`` of the cubic ``k``; ``margin``: how
        far the loop's float32 bracket may be off (local parameter). Once per ray."""
        raise NotImplementedError

    def place_in_cell(self, grid, cell, s_cell, lo, hi, found, o_e64, d64, d, iso):
        """The hit in the cell the loop bracketed, in that cell's local parameter.

        ``cell``: the cell; ``s_cell``: where the ray enters it (from the grid entry
        ``o_e64``, float64, unit direction ``d64``; ``d`` is it in float32); ``[lo, hi]``:
        the loop's bracket. Exact methods rebuild the cell's cubic from a float64-exact
        local origin and bracket it again (the loop's float32 origin is off by ~1e-6
        cells); where that finds no root (a root within rounding of a face, whose sign
        the loop carried from the previous cell) or finds another piece of the cubic,
        the loop's bracket is used, widened by a few float32 ulps of the largest grid
        coordinate. Other methods refine the loop's bracket on the rebuilt cubic."""
        c = grid.corners(cell, iso, found)
        # One axis at a time: scalar ops trace faster (see traversal/dda.py)
        s64 = mi.Float64(s_cell)
        origin = [mi.Float(dr.fma(d64[a], s64, o_e64[a]) - mi.Float64(cell[a]))
                  for a in range(3)]
        k = cubic_coefficients(c, origin, d)
        if not self.exact:
            return self.refine(k, lo, hi, 0.0)
        # Local exit of the cell along the unit direction
        t = []
        for a in range(3):
            bound = dr.select(d[a] > 0, mi.Float(1), mi.Float(0))
            t.append(dr.select(d[a] == 0, dr.inf, (bound - origin[a]) * dr.rcp(d[a])))
        s1 = dr.maximum(dr.minimum(dr.minimum(t[0], t[1]), t[2]), 0)
        again, lo2, hi2 = self.bracket(k, mi.Float(0), s1, eval_cubic(k, mi.Float(0)),
                                       eval_cubic(k, s1))
        # Only the same piece counts: at a face root the loop's carried sign can put the
        # crossing at the entry, where the rebuilt cubic sees a later piece instead. The
        # tolerance is a few float32 ulps of the largest grid coordinate: how far the
        # loop's rounding can move a bracket
        slack = 8 * max(grid.shape_xyz) * 2.0 ** -24
        again &= (dr.abs(lo2 - lo) <= slack) & (dr.abs(hi2 - hi) <= slack)
        margin = dr.select(again, 0.0, slack)
        return self.refine(k, dr.select(again, lo2, lo), dr.select(again, hi2, hi), margin)

    @dr.syntax
    def place_found(self, grid, found, cell, s_cell, lo, hi, o_e64, d64, d, iso):
        """:meth:`place_in_cell` where ``found``, 0 elsewhere: a symbolic ``if``, so SIMD
        packets without a hit (background) skip the refinement."""
        sigma = mi.Float(0)
        # Only `sigma` is written: the read-only inputs are excluded from the `if`'s
        # state, which @dr.syntax would otherwise pass through dr.if_stmt (~80 us of
        # tracing per frame, most of it for the grid store)
        if dr.hint(found, exclude=[self, grid, cell, s_cell, lo, hi, o_e64, d64, d, iso]):
            sigma = self.place_in_cell(grid, cell, s_cell, lo, hi, found, o_e64, d64, d,
                                       iso)
        return sigma

    def place_on_segment(self, f, lo, hi, f_lo, f_hi):
        """The hit inside a segment ``[lo, hi]`` of the ray whose end values ``f_lo``,
        ``f_hi`` bracket the iso-value, for traversals that sample the field (``f(s)``:
        the field minus the iso-value at ray parameter ``s``) instead of walking cells.
        By default a root of the field along the segment: Illinois regula falsi on
        trilinear samples (:data:`segment_iterations` steps), which converges to *a*
        root of the segment."""
        return illinois(f, lo, hi, f_lo, f_hi, self.segment_iterations)
