"""Schwarze's closed-form cubic solve (Cardano / trigonometric), as in the study.

J. Schwarze, "Cubic and quartic roots", Graphics Gems I (1990). The cubic is normalised
by its leading coefficient, depressed, and solved by Cardano's formula (one real root)
or the trigonometric form (three real roots); the smallest root in the cell's interval
is the hit.

``eps`` is the study's threshold: a leading coefficient with ``|a| <= eps * scale``
(``scale`` = the largest coefficient magnitude) is taken as zero and the cubic solved as
a quadratic (or linear) equation, and a discriminant within ``eps`` of zero as a double
root (relative to the discriminant's terms). Chosen too small, normalising by a tiny
``a`` amplifies rounding (the solve is "unstable" near degenerate cubics); too large, a
genuinely cubic cell is solved as a quadratic. The method is exact in exact arithmetic but not numerically, so ``exact`` is
False: measured failure rates are in ``docs/robustness.md``.
"""

from __future__ import annotations

import drjit as dr

from .base import Method


class Schwarze(Method):
    """Closed-form roots of the cell's cubic; the first in the interval is the hit."""

    name = "schwarze"
    parameters = {"eps": 1e-5}   # chosen in docs/results-methods.md (eps sweep)
    exact = False
    # Its roots move by ~1e-2 cells under rounding, so a ray spawned just off the
    # surface can find a spurious root right at its origin (docs/robustness.md)
    spawn_floor = 1e-2

    def bracket(self, k, s0, s1, f0, f1):
        # Solved on the interval mapped to [0, 1] (s = s0 + L u): eps then compares
        # coefficients of one scale, whatever units the ray parameter has
        length = dr.maximum(s1 - s0, 1e-30)
        roots = _cubic_roots(_shift_scale(k, s0, length), self.eps)
        roots = [dr.fma(r, length, s0) for r in roots]
        first = s1 + 1.0                           # beyond the interval: no root
        for r in roots:
            inside = dr.isfinite(r) & (r >= s0) & (r <= s1)
            first = dr.select(inside & (r < first), r, first)
        hit = first <= s1
        # An exact zero at an end counts, as for the other methods
        first = dr.select(f0 == 0, s0, first)
        hit |= (f0 == 0) | (f1 == 0)
        first = dr.select(hit & (first > s1), s1, first)
        return hit, first, first

    def refine(self, k, lo, hi, margin=0.0):
        return lo


def _shift_scale(k, s0, length):
    """The cubic ``k`` in ``u`` where ``s = s0 + length * u``."""
    a, b, c, d = k
    # Taylor coefficients at s0, then scaled by powers of the length
    d0 = dr.fma(dr.fma(dr.fma(a, s0, b), s0, c), s0, d)
    c0 = dr.fma(dr.fma(3 * a, s0, 2 * b), s0, c)
    b0 = dr.fma(3 * a, s0, b)
    return a * length * length * length, b0 * length * length, c0 * length, d0


def _cubic_roots(k, eps):
    """The real roots of ``a s^3 + b s^2 + c s + d`` as three candidates (NaN where a
    candidate is not a real root), following Schwarze's case analysis."""
    a, b, c, d = k
    scale = dr.maximum(dr.maximum(dr.abs(a), dr.abs(b)), dr.maximum(dr.abs(c), dr.abs(d)))
    nan = dr.nan + 0 * a

    # ---- Degenerate: quadratic b s^2 + c s + d (or linear) when |a| is negligible
    quad_disc = c * c - 4 * b * d
    sq = dr.sqrt(dr.maximum(quad_disc, 0))
    q = -0.5 * (c + dr.copysign(sq, c))
    linear = dr.abs(b) <= eps * scale
    qr1 = dr.select(linear, -d * dr.rcp(c), q * dr.rcp(b))
    qr2 = dr.select(linear, nan, d * dr.rcp(q))
    qok = linear | (quad_disc >= 0)
    qr1, qr2 = dr.select(qok, qr1, nan), dr.select(qok, qr2, nan)

    # ---- Cubic: normalise, depress (s = y - A/3), Cardano or trigonometric
    inv_a = dr.rcp(a)
    A, B, C = b * inv_a, c * inv_a, d * inv_a
    sq_a = A * A
    p = (1 / 3) * (-(1 / 3) * sq_a + B)
    qq = 0.5 * ((2 / 27) * A * sq_a - (1 / 3) * A * B + C)
    cb_p = p * p * p
    D = qq * qq + cb_p
    shift = A * (1 / 3)

    # One real root (D > 0), or a double one (D ~ 0)
    sqrt_d = dr.sqrt(dr.maximum(D, 0))
    u = dr.cbrt(sqrt_d - qq)
    v = -dr.cbrt(sqrt_d + qq)
    one = u + v - shift
    double_u = dr.cbrt(-qq)
    d1, d2 = 2 * double_u - shift, -double_u - shift
    # Three real roots (D < 0)
    phi = (1 / 3) * dr.acos(dr.clip(-qq * dr.rsqrt(dr.maximum(-cb_p, 1e-38)), -1, 1))
    t = 2 * dr.sqrt(dr.maximum(-p, 0))
    t1 = t * dr.cos(phi) - shift
    t2 = -t * dr.cos(phi + dr.pi / 3) - shift
    t3 = -t * dr.cos(phi - dr.pi / 3) - shift

    zero_d = dr.abs(D) <= eps * (qq * qq + dr.abs(cb_p))       # relative: scale-free
    three = ~zero_d & (D < 0)
    r1 = dr.select(zero_d, d1, dr.select(three, t1, one))
    r2 = dr.select(zero_d, d2, dr.select(three, t2, nan))
    r3 = dr.select(three, t3, nan)

    degenerate = dr.abs(a) <= eps * scale
    return (dr.select(degenerate, qr1, r1), dr.select(degenerate, qr2, r2),
            dr.select(degenerate, nan, r3))
