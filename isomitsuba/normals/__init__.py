"""Normal estimators, behind one registry (see :class:`.base.NormalEstimator`).

- ``exact``: analytic gradient of the hit cell's trilinear interpolant (:mod:`.exact`);
- ``grid``: stored central-difference vertex gradients, interpolated (:mod:`.grid`);
- ``smooth``: gradient of a virtual voxel centred on the hit (:mod:`.smooth`).

Adding an estimator is one class (``name``, ``precompute``, ``gradient``) and one line in
:data:`NORMALS`. Importable without a Mitsuba variant.
"""

from ..errors import check_choice
from . import exact, grid, smooth
from .base import NormalEstimator

NORMALS = {
    "exact": exact.Exact,
    "grid": grid.Grid,
    "smooth": smooth.Smooth,
}


def make_normals(name: str) -> NormalEstimator:
    """The normal estimator ``name`` (unknown names are refused with the valid ones)."""
    return NORMALS[check_choice("normals", name, NORMALS)]()


__all__ = ["NORMALS", "NormalEstimator", "make_normals"]
