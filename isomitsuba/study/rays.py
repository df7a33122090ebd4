"""Ray builders of the tests and studies (numpy; grid space unless said otherwise).

Conventions: points and directions in point order (X, Y, Z); grid space puts node
(i, j, k) at (i, j, k); arrays of rays are (N, 3).
"""

from __future__ import annotations

import numpy as np

# BrainSmall's grid centre (128 x 128 x 84 nodes), grid space
BRAIN_CENTRE = np.array([63.5, 63.5, 41.5])


def brain_rays(rng, n: int, spread: float, distance: float = 150.0):
    """``n`` rays at BrainSmall from uniform directions ``distance`` cells from its
    centre, aimed at points uniform within ``+-spread`` cells of it: float32 origins and
    (unnormalised) directions, (N, 3) each."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (BRAIN_CENTRE + distance * u).astype(np.float32)
    d = (BRAIN_CENTRE + rng.uniform(-spread, spread, (n, 3)) - o).astype(np.float32)
    return o, d

