"""The trilinear interpolant of one cell restricted to a ray: a cubic in the ray parameter.

Conventions
-----------
- ``c`` holds the 8 corner values *minus the iso-value*, ordered ``c[i + 2*j + 4*k]`` for
  the corner at local offset ``(i, j, k)`` (x fastest, like the tensor).
- ``o`` is the ray point at local parameter ``s = 0`` in *local cell coordinates* (the
  cell spans ``[0, 1]^3``), ``d`` the direction in cell units per unit of ``s``.
- The cubic is returned as ``(a, b, c, d)`` with ``f(s) = ((a s + b) s + c) s + d``.

Re-basing the ray at the cell (rather than at the camera) keeps the coefficients well
conditioned: ``s`` stays within the cell's chord length, at most ``sqrt(3)`` cells / |d|.
The coefficients are built by interpolating *polynomials in s* along x, then y, then z,
which costs fewer operations than expanding the 8 products.
"""

from __future__ import annotations

import drjit as dr


def _lerp_poly(p, q, w0, w1):
    """(1 - w) p + w q for polynomials p, q (coefficient lists, lowest first) and
    w(s) = w0 + w1 s; returns a polynomial one degree higher."""
    diff = [qi - pi for pi, qi in zip(p, q)]
    out = [pi + di * w0 for pi, di in zip(p, diff)] + [0]
    for n, di in enumerate(diff):
        out[n + 1] = dr.fma(di, w1, out[n + 1])
    return out


def cubic_coefficients(c, o, d):
    """Cubic ``(a, b, c, d)`` of the cell interpolant along ``o + s d`` (see module doc)."""
    # Along x: four linear polynomials e_jk(s), one per (j, k) edge
    e = [_lerp_poly([c[2 * m]], [c[2 * m + 1]], o[0], d[0]) for m in range(4)]
    # Along y: two quadratics, then along z: one cubic
    f = [_lerp_poly(e[2 * k], e[2 * k + 1], o[1], d[1]) for k in range(2)]
    g = _lerp_poly(f[0], f[1], o[2], d[2])
    return g[3], g[2], g[1], g[0]


def eval_cubic(k, s):
    """Value of the cubic ``k = (a, b, c, d)`` at ``s`` (Horner, fused)."""
    a, b, c, d = k
    return dr.fma(dr.fma(dr.fma(a, s, b), s, c), s, d)


def eval_cubic_deriv(k, s):
    """Derivative of the cubic ``k`` at ``s``."""
    a, b, c, _ = k
    return dr.fma(dr.fma(3 * a, s, 2 * b), s, c)
