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


def cubic_coefficients(c, o, d):
    """Cubic ``(a, b, c, d)`` of the cell interpolant along ``o + s d`` (see module doc).

    Each step is ``(1 - w) p + w q = p + (q - p) w`` for polynomials ``p``, ``q`` and
    ``w(s) = o + d s``: the constant part ``p_i + (q_i - p_i) o``, then the ``s`` part
    fused into the next coefficient. Written out, not as a loop over coefficient lists:
    it is traced every frame, and the lists cost as much Python time as the ops."""
    ox, oy, oz = o[0], o[1], o[2]
    dx, dy, dz = d[0], d[1], d[2]
    # Along x: four linear polynomials e0 + e1 s, one per (j, k) edge
    e = []
    for m in range(4):
        q = c[2 * m + 1] - c[2 * m]
        e.append((c[2 * m] + q * ox, dr.fma(q, dx, 0)))
    # Along y: two quadratics
    f = []
    for k in range(2):
        (p0, p1), (q0, q1) = e[2 * k], e[2 * k + 1]
        q0, q1 = q0 - p0, q1 - p1
        f.append((p0 + q0 * oy, dr.fma(q0, dy, p1 + q1 * oy), dr.fma(q1, dy, 0)))
    # Along z: the cubic
    (p0, p1, p2), (q0, q1, q2) = f
    q0, q1, q2 = q0 - p0, q1 - p1, q2 - p2
    return (dr.fma(q2, dz, 0), dr.fma(q1, dz, p2 + q2 * oz), dr.fma(q0, dz, p1 + q1 * oz),
            p0 + q0 * oz)


def eval_cubic(k, s):
    """Value of the cubic ``k = (a, b, c, d)`` at ``s`` (Horner, fused)."""
    a, b, c, d = k
    return dr.fma(dr.fma(dr.fma(a, s, b), s, c), s, d)


def eval_cubic_deriv(k, s):
    """Derivative of the cubic ``k`` at ``s``."""
    a, b, c, _ = k
    return dr.fma(dr.fma(3 * a, s, 2 * b), s, c)
