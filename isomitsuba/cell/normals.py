"""Surface normal estimators at a hit inside a cell.

All estimators return the *unnormalised* gradient direction in grid space; the shape
orients (out of the shape's ``inside``: towards lower values by default), transforms
and normalises it (for CT/MRI data with dense tissue inside: outward, towards the air).

- ``exact``: analytic gradient of the cell's trilinear interpolant at the hit.
- ``grid``:  central-difference gradients stored at the vertices (one-sided at the
  border), trilinearly interpolated at the hit. Needs a gradient grid (3 floats per
  node), which is built only when this mode is chosen.
- ``smooth``: the study's "smooth exact" normal: the gradient of a *virtual voxel* of
  cell size centred on the hit, whose 8 corners are trilinearly interpolated from the
  grid (corners clamped to the grid box). Continuous across cell faces, unlike
  ``exact``; no extra storage, 64 gathers per hit instead of 8.
"""

from __future__ import annotations

import drjit as dr
import numpy as np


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


def virtual_voxel_gradient(sample, p):
    """Gradient at ``p`` of the trilinear interpolant of a unit voxel centred on ``p``,
    whose corners ``p + (+-1/2, +-1/2, +-1/2)`` take the values ``sample(point)``.

    At the voxel's centre that is the average of the 4 corner differences per axis."""
    v = {}
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                v[i, j, k] = sample(p + type(p)(i - 0.5, j - 0.5, k - 0.5))
    gx = 0.25 * sum(v[1, j, k] - v[0, j, k] for j in (0, 1) for k in (0, 1))
    gy = 0.25 * sum(v[i, 1, k] - v[i, 0, k] for i in (0, 1) for k in (0, 1))
    gz = 0.25 * sum(v[i, j, 1] - v[i, j, 0] for i in (0, 1) for j in (0, 1))
    return gx, gy, gz
