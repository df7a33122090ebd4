"""Root-finding steps shared by the cell methods, the stepping traversal and the tests:
the sign test, the secant point and Illinois regula falsi.

Each works on a bracket ``[lo, hi]`` of a scalar function with end values ``f_lo``,
``f_hi`` (the field minus the iso-value along a ray), lane-wise, in the bracket's own
parameter (a cell's local ray parameter, or the ray parameter from the grid entry).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi


def brackets(f_lo, f_hi):
    """True where [f_lo, f_hi] contains a zero: a sign change or an end exactly 0.
    Written with comparisons, not a product, which would underflow for tiny values."""
    return ((f_lo <= 0) & (f_hi >= 0)) | ((f_lo >= 0) & (f_hi <= 0))


def secant(lo, hi, f_lo, f_hi):
    """Zero of the line through (lo, f_lo) and (hi, f_hi), clamped to [lo, hi] (rounding
    can put a root at an end one ulp outside); the middle where that is not finite (a
    flat line)."""
    x = dr.fma(-f_lo, (hi - lo) * dr.rcp(f_hi - f_lo), lo)
    return dr.select(dr.isfinite(x), dr.clip(x, lo, hi), 0.5 * (lo + hi))


def illinois(f, lo, hi, f_lo, f_hi, iterations: int):
    """A root of ``f`` (``f(s)``: values at parameters ``s``) in the bracket ``[lo, hi]``
    by ``iterations`` steps of Illinois regula falsi: the secant step, halving the stale
    end's value when the same end is kept twice, so that it cannot stall. A small fixed
    count, unrolled into the kernel."""
    x = secant(lo, hi, f_lo, f_hi)
    side = mi.Int32(0)
    for _ in range(iterations):
        fx = f(x)
        same_lo = (fx <= 0) == (f_lo <= 0)
        lo, f_lo = dr.select(same_lo, x, lo), dr.select(same_lo, fx, f_lo)
        hi, f_hi = dr.select(same_lo, hi, x), dr.select(same_lo, f_hi, fx)
        f_hi = dr.select(same_lo & (side == 1), 0.5 * f_hi, f_hi)
        f_lo = dr.select(~same_lo & (side == -1), 0.5 * f_lo, f_lo)
        side = dr.select(same_lo, mi.Int32(1), mi.Int32(-1))
        x = dr.select(fx == 0, x, secant(lo, hi, f_lo, f_hi))
    return x


def fmin(a, b):
    """``min(a, b)`` as a compare and a blend. ``dr.minimum`` is LLVM's
    ``llvm.minimum`` (IEEE 754-2019: NaN propagating, -0 < +0), which x86 has no
    instruction for: LLVM lowers it to a sequence, which cost ~10 % of the frame's
    kernel on AVX-512 in the traversal loop (docs/perf.md). Here a NaN in ``b`` is not
    propagated and ``min(+0, -0)`` is ``+0``: use it only where neither matters (the
    loop's exits and the cubic's split: images bit-identical)."""
    return dr.select(b < a, b, a)


def fmax(a, b):
    """``max(a, b)`` as a compare and a blend (see :func:`fmin`)."""
    return dr.select(b > a, b, a)
