"""``grid`` normals: central-difference gradients stored at the vertices (one-sided at the
border), trilinearly interpolated at the hit.

Needs a gradient grid (3 floats per node, :meth:`Grid.precompute`), built only when this
estimator is chosen; 24 gathers per hit.
"""

from __future__ import annotations

import numpy as np

from .base import NormalEstimator


def vertex_gradients(values: np.ndarray) -> np.ndarray:
    """Central-difference gradient at every node, in grid units, (Z, Y, X, 3) float32
    with components in point order (X, Y, Z); one-sided differences at the border."""
    gz, gy, gx = np.gradient(values.astype(np.float64))
    return np.stack([gx, gy, gz], axis=-1).astype(np.float32)


def interpolated_gradient(g, u):
    """Trilinear interpolation of 8 corner gradients ``g[m] = (gx, gy, gz)`` at ``u``."""
    w = [(1 - u[0]) * (1 - u[1]) * (1 - u[2]), u[0] * (1 - u[1]) * (1 - u[2]),
         (1 - u[0]) * u[1] * (1 - u[2]),       u[0] * u[1] * (1 - u[2]),
         (1 - u[0]) * (1 - u[1]) * u[2],       u[0] * (1 - u[1]) * u[2],
         (1 - u[0]) * u[1] * u[2],             u[0] * u[1] * u[2]]
    return tuple(sum(w[m] * g[m][a] for m in range(8)) for a in range(3))


class Grid(NormalEstimator):
    """Vertex gradients (central differences), interpolated at the hit."""

    name = "grid"

    def precompute(self, values) -> dict:
        return {"gradients": vertex_gradients(values)}

    def gradient(self, grid, cell, u, p_grid, iso, active):
        return interpolated_gradient(grid.corner_gradients(cell, active), u)
