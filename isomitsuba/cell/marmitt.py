"""Marmitt et al.'s exact intersection: split the cubic at its extrema, bracket, refine.

Marmitt, Kleer, Wald, Friedrich, Slusallek, "Fast and Accurate Ray-Voxel Intersection
Techniques for Iso-Surface Ray Tracing", VMV 2004.

On ``[s0, s1]`` the cubic is monotone between the real roots of its derivative, so
splitting there yields at most three intervals, each with at most one root; the first
interval whose end values differ in sign (or touch zero) holds the first root. The
traversal only *brackets* inside its loop; :func:`refine` runs once per ray afterwards,
which is far cheaper than refining in every visited cell.

Convention: a value exactly 0 at an interval end counts as a crossing, so a ray that
touches the surface tangentially at an extremum with f == 0 reports a hit; tangent
touches that stay on one side in float32 are misses.
"""

from __future__ import annotations

import drjit as dr

from .base import Method
from .cubic import eval_cubic, eval_cubic_deriv
from .roots import brackets, fmax, fmin, secant


def _derivative_roots(k, s0, s1):
    """Both roots of the derivative 3a s^2 + 2b s + c, sorted, with roots that are
    complex or outside (s0, s1) replaced by s1 (which collapses their interval)."""
    a, b, c, _ = k
    # Scaled to a largest coefficient of 1 (the roots do not change): the discriminant
    # of values around 1e-20 or 1e20 would underflow or overflow float32
    scale = dr.rcp(fmax(fmax(dr.abs(a), dr.abs(b)), dr.abs(c)))
    qa, qb, c = 3 * a * scale, 2 * b * scale, c * scale
    disc = dr.fma(qb, qb, -4 * qa * c)
    # Numerically stable quadratic formula; q == 0 only when qb == disc == 0
    q = -0.5 * (qb + dr.copysign(dr.sqrt(fmax(disc, type(disc)(0))), qb))
    # rcp, not '/': inf/NaN (dropped below) instead of an exception in scalar variants.
    # A linear derivative (qa == 0) needs no special case: then q = -qb, so r2 = c / q
    # is its root, and r1 = q / qa is infinite.
    r1 = q * dr.rcp(qa)
    r2 = c * dr.rcp(q)
    valid = disc >= 0
    r1 = dr.select(valid & (r1 > s0) & (r1 < s1), r1, s1)
    r2 = dr.select(valid & (r2 > s0) & (r2 < s1), r2, s1)
    return fmin(r1, r2), fmax(r1, r2)


def bracket(k, s0, s1, f0=None, f1=None):
    """First root bracket of the cubic ``k`` on ``[s0, s1]``.

    Returns ``(hit, lo, hi)``: where ``hit``, the first root lies in ``[lo, hi]`` and
    the cubic is monotone there. ``f0``/``f1`` may pass already known end values.

    Most cells the loop tests need no split: a cubic whose derivative has Bernstein
    coefficients of one strict sign on ``[s0, s1]`` is monotone there (its only
    bracket is the whole interval), and one whose own Bernstein coefficients are of
    one strict sign has no root there (the convex hull property). Only the other
    lanes solve for the derivative's roots, in a symbolic ``if`` that SIMD packets
    without such a lane branch around. Both tests are sufficient conditions, and
    where they hold the split (in exact arithmetic) finds no derivative root inside
    and brackets ``[s0, s1]`` by its end values, which is what the shortcut returns.
    """
    if f0 is None:
        f0 = eval_cubic(k, s0)
    if f1 is None:
        f1 = eval_cubic(k, s1)
    a, b, _, _ = k
    # Bernstein coefficients on [s0, s1] of the derivative (a quadratic) and of the
    # cubic, from the end values and slopes
    h = s1 - s0
    d0, d2 = eval_cubic_deriv(k, s0), eval_cubic_deriv(k, s1)
    d1 = dr.fma(dr.fma(3 * a, s0, b), h, d0)
    b1, b2 = dr.fma(d0, h * (1.0 / 3.0), f0), dr.fma(-d2, h * (1.0 / 3.0), f1)
    simple = (((d0 > 0) & (d1 > 0) & (d2 > 0)) | ((d0 < 0) & (d1 < 0) & (d2 < 0)) |
              ((f0 > 0) & (b1 > 0) & (b2 > 0) & (f1 > 0)) |
              ((f0 < 0) & (b1 < 0) & (b2 < 0) & (f1 < 0)))
    # `== False`, not `~`: scalar variants' masks are Python bools
    return dr.if_stmt((k, s0, s1, f0, f1), simple == False,  # noqa: E712
                      _split_bracket, _whole_bracket, label="marmitt_split")


def _whole_bracket(k, s0, s1, f0, f1):
    """:func:`bracket` of a cubic that is monotone or of one sign on ``[s0, s1]``."""
    return brackets(f0, f1), s0, s1


def _split_bracket(k, s0, s1, f0, f1):
    """:func:`bracket` by the split at the derivative's roots."""
    e1, e2 = _derivative_roots(k, s0, s1)
    fe1, fe2 = eval_cubic(k, e1), eval_cubic(k, e2)
    hit_a, hit_b, hit_c = brackets(f0, fe1), brackets(fe1, fe2), brackets(fe2, f1)
    lo = dr.select(hit_a, s0, dr.select(hit_b, e1, e2))
    hi = dr.select(hit_a, e1, dr.select(hit_b, e2, s1))
    return hit_a | hit_b | hit_c, lo, hi


def refine(k, lo, hi, margin=0.0, iterations: int = 12):
    """Root of the cubic ``k`` inside the monotone bracket ``[lo, hi]``.

    ``margin`` widens the bracket on both sides first (the traversal's float32 bracket
    may be off by rounding); an end of the original bracket where the cubic is exactly
    zero is returned as it is (e.g. a flat cell at the iso-value: its entry).

    Safeguarded Newton, started at the bracket's secant point: every step shrinks an
    inclusive bracket, and a Newton step that leaves it is replaced by bisection, so it
    cannot diverge. The secant start matters when the root sits at the end of a convex
    piece: from the midpoint, Newton overshoots there every time and bisection gains one
    bit per step; from the secant point it converges at once. Plain regula falsi stalls
    on one-sided convergence. At most ``iterations`` steps, in a loop that each lane
    leaves once it has converged (:func:`_newton`); a root next to a derivative root (a
    close root pair: the flat end of its piece, where Newton keeps leaving the bracket)
    needs the most (``tests/test_stability.py``; the measurements behind the start point
    and the count are in ``docs/methods.md``, "Measured choices").
    """
    exact_lo, exact_hi = eval_cubic(k, lo) == 0, eval_cubic(k, hi) == 0
    lo0, hi0 = lo, hi
    lo, hi = lo - margin, hi + margin
    f_lo, f_hi = eval_cubic(k, lo), eval_cubic(k, hi)
    # Orientation of the monotone bracket; from both ends, so that a bracket widened
    # slightly past its end still orients correctly
    rising = f_hi >= f_lo

    x = _newton(k, secant(lo, hi, f_lo, f_hi), lo, hi, rising, iterations)
    return dr.select(exact_lo, lo0, dr.select(exact_hi, hi0, x))


# A Newton step this small (in the cell's local parameter, which spans at most sqrt 3)
# is below float32 resolution there: the lane has converged
CONVERGED = 2.0 ** -23


@dr.syntax
def _newton(k, x, lo, hi, rising, iterations):
    """Safeguarded Newton from ``x`` in the inclusive bracket ``[lo, hi]``: a symbolic
    loop of at most ``iterations`` steps that each lane leaves once its step falls
    below :data:`CONVERGED` (or it sits on an exact root); SIMD packets stop when
    their last lane converges."""
    n = dr.zeros(dr.uint32_array_t(type(x)), dr.width(x)) if dr.is_jit_v(x) else 0
    going = x == x                        # every lane (x is finite: clipped above)
    # Read-only inputs are not loop state (see traversal/dda.py: no second trace)
    while dr.hint(going, max_iterations=iterations, label="marmitt_refine",
                  exclude=[k, rising, iterations]):
        fx = eval_cubic(k, x)
        below = (fx <= 0) == rising         # the root lies above x
        lo = dr.select(below, x, lo)
        hi = dr.select(below, hi, x)
        xn = x - fx * dr.rcp(eval_cubic_deriv(k, x))
        xn = dr.select((xn >= lo) & (xn <= hi), xn, 0.5 * (lo + hi))
        step = dr.abs(xn - x)
        x = dr.select(fx == 0, x, xn)       # an exact root stays put
        n += 1
        going &= (fx != 0) & (step > CONVERGED) & (n < iterations)
    return x


class Marmitt(Method):
    """Exact first hit: bracket in the loop, refine once per ray (the functions above)."""

    name = "marmitt"
    parameters = {}           # name -> default; none for this method
    exact = True              # returns the first root of the cell's interpolant
    spawn_floor = 0.0         # least spawn offset (cells) beyond the hit's error bound

    def bracket(self, k, s0, s1, f0, f1):
        return bracket(k, s0, s1, f0, f1)

    def refine(self, k, lo, hi, margin=0.0):
        return refine(k, lo, hi, margin)
