"""The study's "stepping ray": sample the field at a fixed step, stop at a sign change.

The ray (grid space, re-based at its grid entry, ``s`` in ``[0, s_end]``) samples the
trilinear field every ``step`` cells; the first pair of samples whose values bracket the
iso-value is the hit segment. Inside it the hit is placed by the cell method's
``place_on_segment`` (:class:`~isomitsuba.cell.base.Method`): the segment's middle
(``midpoint``), one linear interpolation (``linear``), or a root of the field along the
segment (every other method: Illinois regula falsi on trilinear samples, which converges
to *a* root of the segment, the first one unless two crossings lie within one step).

By design this misses crossing pairs closer than a step (the ray steps over thin
features: the study's "dots on the iso-surface"), so it is not a first-hit exact
traversal; its cost falls as ``1 / step``.
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi

from ..cell.roots import brackets
from ..errors import ParameterError
from .base import Traversal


def step_budget(shape_xyz, step: float) -> int:
    """Samples a march through a grid of ``shape_xyz`` nodes may take at ``step`` cells:
    the clipped ray is at most the grid's diagonal long, so it ends after
    ``ceil(diagonal / step)`` samples; twice that plus 8 leaves room for rounding."""
    diagonal = math.sqrt(sum((n - 1) ** 2 for n in shape_xyz))
    return 2 * math.ceil(diagonal / step) + 8


@dr.syntax
def first_segment(grid, o, d, s_end, iso, step, active, budget):
    """First segment ``[lo, hi]`` (ray parameter) whose end samples bracket ``iso``.

    Returns ``(found, lo, hi, f_lo, f_hi, steps, exhausted)``; ``step`` is in
    ray-parameter units. At most ``budget`` samples (a ``mi.UInt32``, opaque:
    :func:`step_budget`): a lane still marching then ends with no hit and
    ``exhausted`` set.
    """
    # ------------------------- Loop state -------------------------
    s = mi.Float(0)                          # current sample
    f_s = grid.sample(o, active) - iso       # field at s, minus iso
    found = mi.Bool(False)
    lo = mi.Float(0)                         # hit segment and its end values
    hi = mi.Float(0)
    f_lo = mi.Float(0)
    f_hi = mi.Float(0)
    steps = mi.UInt32(0)
    exhausted = mi.Bool(False)               # ended by the step budget
    active = mi.Bool(active)

    # Read-only inputs are not loop state (see dda.first_cell: no second trace)
    while dr.hint(active, label="isosurface_march",
                  exclude=[grid, o, d, s_end, iso, step, budget]):
        # From the step count, not s + step: accumulating would stall once s is so
        # large that s + step rounds back to s (grids of ~2^24 steps)
        s_next = dr.minimum(mi.Float(steps + 1) * step, s_end)
        f_next = grid.sample(dr.fma(d, s_next, o), active) - iso
        hit = active & brackets(f_s, f_next)
        found |= hit
        lo, hi = dr.select(hit, s, lo), dr.select(hit, s_next, hi)
        f_lo, f_hi = dr.select(hit, f_s, f_lo), dr.select(hit, f_next, f_hi)
        s, f_s = s_next, f_next
        steps += 1
        active &= (hit == False) & (s < s_end)  # noqa: E712
        # ---- The step budget: a march that has not ended by now never will
        exhausted = active & (steps >= budget)
        active &= steps < budget

    return found, lo, hi, f_lo, f_hi, steps, exhausted


class March(Traversal):
    """The study's stepping ray: samples every ``step`` cells (0.001 .. 100), the hit
    placed inside the first bracketing segment by the cell method. Not exact: it steps
    over crossing pairs closer than a step."""

    name = "march"
    parameters = {"step": 0.5}
    exact = False

    @classmethod
    def parse(cls, name, value):
        try:
            step = float(value)
        except (TypeError, ValueError):
            raise ParameterError(f'isosurface: step must be a number of cells in '
                                 f'[0.001, 100], got "{value}"') from None
        if not 1e-3 <= step <= 100:
            raise ParameterError(f"isosurface: step must be in [0.001, 100] cells, got "
                                 f"{step}")
        return step

    def step_budget(self, shape_xyz) -> int:
        return step_budget(shape_xyz, self.step)

    def occluded(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        # The bracketing segment decides the hit; the placement inside it does not
        return first_segment(grid, o, d, s_end, iso, dr.opaque(mi.Float, self.step), active,
                             budget)[0]

    def find(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        # d is a unit vector: cells. Opaque, so that each step value does not compile
        # its own kernel (a literal would be baked into the IR)
        step = dr.opaque(mi.Float, self.step)
        found, lo, hi, f_lo, f_hi, steps, exhausted = first_segment(
            grid, o, d, s_end, iso, step, active, budget)
        s = method.place_on_segment(lambda x: grid.sample(dr.fma(d, x, o), found) - iso,
                                    lo, hi, f_lo, f_hi)
        cells = mi.Vector3i([n - 2 for n in grid.shape_xyz])
        cell = dr.clip(mi.Vector3i(dr.floor(dr.fma(d, s, o))), 0, cells)
        return found, cell, mi.Float64(s), steps, exhausted
