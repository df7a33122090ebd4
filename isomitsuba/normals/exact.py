"""``exact`` normals: the analytic gradient of the hit cell's trilinear interpolant.

Discontinuous across cell faces (each cell has its own interpolant); no extra storage,
the cell's 8 corner gathers.
"""

from __future__ import annotations

import drjit as dr

from .base import NormalEstimator


def exact_gradient(c, u):
    """Gradient of the trilinear interpolant of corners ``c`` (``c[i + 2j + 4k]``) at the
    local point ``u`` in [0, 1]^3."""
    x, y, z = u[0], u[1], u[2]
    # Interpolate the corner differences along the two other axes
    def bilerp(v00, v10, v01, v11, a, b):
        return dr.lerp(dr.lerp(v00, v10, a), dr.lerp(v01, v11, a), b)
    gx = bilerp(c[1] - c[0], c[3] - c[2], c[5] - c[4], c[7] - c[6], y, z)
    gy = bilerp(c[2] - c[0], c[3] - c[1], c[6] - c[4], c[7] - c[5], x, z)
    gz = bilerp(c[4] - c[0], c[5] - c[1], c[6] - c[2], c[7] - c[3], x, y)
    return gx, gy, gz


class Exact(NormalEstimator):
    """Analytic gradient of the cell's interpolant at the hit."""

    name = "exact"

    def gradient(self, grid, cell, u, p_grid, iso, active):
        return exact_gradient(grid.corners(cell, iso, active), u)
