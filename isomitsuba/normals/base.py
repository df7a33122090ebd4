"""The interface of a normal estimator.

An estimator returns the *unnormalised* field gradient at a hit, in grid space (grid
units, point order X, Y, Z); the shape orients it (out of its ``inside``: towards lower
values by default, for CT/MRI data with dense tissue inside: outward, towards the air),
transforms and normalises it.
"""

from __future__ import annotations


class NormalEstimator:
    """Base class of the normal estimators.

    ``name``: the registry key. :meth:`precompute` says what the estimator needs stored
    per node beyond the samples (the shape uploads it into the grid store once per
    volume); :meth:`gradient` runs once per hit.
    """

    name = ""

    def precompute(self, values) -> dict:
        """Per-node data to store in the :class:`~isomitsuba.grid.GridStore`, by field
        name (``{"gradients": (Z, Y, X, 3) array}``), from the samples ``values``
        (numpy, (Z, Y, X)); nothing by default."""
        return {}

    def gradient(self, grid, cell, u, p_grid, iso, active):
        """The field gradient ``(gx, gy, gz)`` at the hit in ``cell``: local point ``u``
        (``[0, 1]^3``), grid point ``p_grid``; ``iso`` is the iso-value."""
        raise NotImplementedError
