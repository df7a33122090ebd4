"""Analytic test fields sampled on node grids.

Conventions: arrays in tensor order (Z, Y, X); points (X, Y, Z); node-centred samples
(node ``i`` of ``n`` spanning ``[-1, 1]`` sits at ``-1 + 2 i / (n - 1)``).
"""

from __future__ import annotations

import numpy as np

# Marschner-Lobb parameters (Marschner and Lobb, "An evaluation of reconstruction
# filters for volume rendering", Visualization 1994): alpha and f_M
ML_ALPHA, ML_FM = 0.25, 6.0


def sample(fn, nx: int, ny: int | None = None, nz: int | None = None) -> np.ndarray:
    """``fn(x, y, z)`` at the nodes ``(x, y, z) = (i, j, k)`` of an ``nz x ny x nx`` grid
    (``ny``, ``nz`` default to ``nx``): float64 arrays in, the result in (Z, Y, X)."""
    ny, nz = ny or nx, nz or nx
    z, y, x = np.meshgrid(np.arange(nz, dtype=np.float64), np.arange(ny, dtype=np.float64),
                          np.arange(nx, dtype=np.float64), indexing="ij")
    return fn(x, y, z)


def ball(n: int, radius: float = 1.0) -> np.ndarray:
    """``radius - |p|`` on ``n^3`` nodes spanning ``[-1, 1]^3``, float32 (Z, Y, X):
    positive inside, so the surface at 0 is a sphere whose normals (which face lower
    values) point outwards."""
    g = np.linspace(-1, 1, n, dtype=np.float64)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return (radius - np.sqrt(x * x + y * y + z * z)).astype(np.float32)


def ml_density(p: np.ndarray) -> np.ndarray:
    """The Marschner-Lobb signal at points ``p`` (..., 3) in ``[-1, 1]^3``, float64."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.sqrt(x * x + y * y)
    rho_r = np.cos(2 * np.pi * ML_FM * np.cos(np.pi * r / 2))
    return (1 - np.sin(np.pi * z / 2) + ML_ALPHA * (1 + rho_r)) / (2 * (1 + ML_ALPHA))


def ml_gradient(p: np.ndarray) -> np.ndarray:
    """Analytic gradient of :func:`ml_density` at points ``p`` (..., 3), (..., 3)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.sqrt(x * x + y * y)
    # d rho_r / dr = pi^2 f_M sin(2 pi f_M cos(pi r / 2)) sin(pi r / 2)
    drho = np.pi ** 2 * ML_FM * np.sin(2 * np.pi * ML_FM * np.cos(np.pi * r / 2)) \
        * np.sin(np.pi * r / 2)
    k = ML_ALPHA / (2 * (1 + ML_ALPHA))
    with np.errstate(invalid="ignore", divide="ignore"):
        per_r = np.where(r > 0, drho / np.where(r > 0, r, 1.0), 0.0)   # x / r, y / r
    gz = -(np.pi / 2) * np.cos(np.pi * z / 2) / (2 * (1 + ML_ALPHA))
    return np.stack([k * per_r * x, k * per_r * y, gz], axis=-1)


def ml_volume(n: int) -> np.ndarray:
    """Marschner-Lobb sampled at n^3 nodes (node-centred on [-1, 1]^3), float32 (Z, Y, X)."""
    c = np.linspace(-1.0, 1.0, n)
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    return ml_density(np.stack([x, y, z], axis=-1)).astype(np.float32)


def ml_to_world(n: int) -> np.ndarray:
    """Grid -> world (4 x 4, float64) for an n^3 Marschner-Lobb grid: node (0, 0, 0) at
    (-1, -1, -1), node (n-1, n-1, n-1) at (1, 1, 1)."""
    s = 2.0 / (n - 1)
    return np.array([[s, 0, 0, -1.0], [0, s, 0, -1.0], [0, 0, s, -1.0], [0, 0, 0, 1.0]])


def gyroid_ball(n: int, dtype, out: np.ndarray | None = None) -> np.ndarray:
    """A gyroid (period 2 pi / 12) clipped to the ball of radius sqrt(0.8) on n^3 nodes
    spanning [-1, 1]^3, (Z, Y, X) in ``dtype``: ``(f + 1.6) * 62.5`` in 0 .. 200, so the
    gyroid's zero level is 100 (rounded to integers for integer types); -1.6 (0) outside
    the ball. Built a slab of 32 planes at a time (no float64 volume): structured data
    at any size for the scale tests and benchmark. ``out``: an (n, n, n) array of
    ``dtype`` to fill instead of a new one (e.g. a memory-mapped ``.npy``, so that a
    volume larger than the memory can be written)."""
    if out is None:
        out = np.empty((n, n, n), dtype)
    elif out.shape != (n, n, n) or out.dtype != np.dtype(dtype):
        raise ValueError(f"out is {out.shape} {out.dtype}, expected {(n, n, n)} {np.dtype(dtype)}")
    g = np.linspace(-1, 1, n, dtype=np.float32)
    y, x = np.meshgrid(g, g, indexing="ij")
    k = np.float32(12.0)
    for z0 in range(0, n, 32):
        z = g[z0:z0 + 32, None, None]
        f = (np.sin(k * x) * np.cos(k * y) + np.sin(k * y) * np.cos(k * z)
             + np.sin(k * z) * np.cos(k * x))
        f = np.where(x * x + y * y + z * z < 0.8, f, -1.6)
        v = (f + 1.6) * 62.5
        out[z0:z0 + 32] = v if np.dtype(dtype).kind == "f" else np.round(v)
    return out
