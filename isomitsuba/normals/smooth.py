"""``smooth`` normals: the study's "smooth exact" normal, the gradient of a *virtual voxel*
of cell size centred on the hit, whose 8 corners are trilinearly interpolated from the
grid (corners clamped to the grid box).

Continuous across cell faces, unlike ``exact``; no extra storage, 64 gathers per hit
instead of 8.
"""

from __future__ import annotations

from .base import NormalEstimator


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


class Smooth(NormalEstimator):
    """Gradient of a virtual voxel centred on the hit."""

    name = "smooth"

    def gradient(self, grid, cell, u, p_grid, iso, active):
        return virtual_voxel_gradient(lambda q: grid.sample(q, active), p_grid)
