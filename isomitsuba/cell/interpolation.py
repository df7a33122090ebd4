"""The study's interpolation methods: midpoint, linear, repeated linear (Neubauer).

All three detect a crossing only by a sign change between the cell's entry and exit
values, so they miss a double crossing inside one cell *by design* (the ray enters and
leaves on the same side). Their hit is an approximation of the root:

- ``midpoint``: the middle of the cell's ray interval (error up to half the chord);
- ``linear``: one linear interpolation between the entry and exit values (exact for a
  field linear along the ray, else an error of the order of the cubic's curvature);
- ``neubauer``: ``iterations`` steps of repeated linear interpolation (regula falsi on
  the cell's cubic): Neubauer et al., "Cell-based first-hit ray casting", VisSym 2002.

Their ``bracket`` runs in the traversal loop, their ``refine`` once per ray.
"""

from __future__ import annotations

import drjit as dr

from .base import Method
from .cubic import eval_cubic
from .roots import brackets, secant


class _EndSignChange(Method):
    """Shared detection: a sign change (or an exact zero) between entry and exit."""

    exact = False
    parameters = {}
    spawn_floor = 0.0      # sign tests: an origin on the right side is never re-hit

    def bracket(self, k, s0, s1, f0, f1):
        return brackets(f0, f1), s0, s1


class Midpoint(_EndSignChange):
    """The hit is the middle of the cell's ray interval (of a stepping ray's segment)."""

    name = "midpoint"

    def refine(self, k, lo, hi, margin=0.0):
        return 0.5 * (lo + hi)

    def place_on_segment(self, f, lo, hi, f_lo, f_hi):
        return 0.5 * (lo + hi)


class Linear(_EndSignChange):
    """One linear interpolation between the entry and exit values (of the cell's ray
    interval, or of a stepping ray's segment)."""

    name = "linear"

    def refine(self, k, lo, hi, margin=0.0):
        return secant(lo, hi, eval_cubic(k, lo), eval_cubic(k, hi))

    def place_on_segment(self, f, lo, hi, f_lo, f_hi):
        return secant(lo, hi, f_lo, f_hi)


class Neubauer(_EndSignChange):
    """Repeated linear interpolation: ``iterations`` regula falsi steps on the cubic."""

    name = "neubauer"
    parameters = {"iterations": 3}

    def refine(self, k, lo, hi, margin=0.0):
        f_lo, f_hi = eval_cubic(k, lo), eval_cubic(k, hi)
        x = secant(lo, hi, f_lo, f_hi)
        for _ in range(self.iterations - 1):     # a small fixed count, unrolled
            fx = eval_cubic(k, x)
            keep_lo = (fx <= 0) == (f_lo <= 0)   # same side as lo: the root is above x
            lo, f_lo = dr.select(keep_lo, x, lo), dr.select(keep_lo, fx, f_lo)
            hi, f_hi = dr.select(keep_lo, hi, x), dr.select(keep_lo, f_hi, fx)
            x = secant(lo, hi, f_lo, f_hi)
        return x
