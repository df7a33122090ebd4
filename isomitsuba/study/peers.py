"""Mitsuba's own routes to the iso-surface, the peers the benchmarks measure it against:
``sdfgrid`` on ``iso - volume`` and a marching-cubes mesh.

Conventions: volume tensors (Z, Y, X); points (X, Y, Z); world = :data:`.scenes.BRAIN_TO_WORLD`
@ grid. ``sdfgrid`` is node-centred on the unit cube (its node i at i / (N - 1)).
Mitsuba 3.9.1 builds its per-voxel boxes by transforming only the min and max corners,
so a ``to_world`` with a rotation yields inverted boxes (an empty image); the rotation
being a signed axis permutation, it is applied to the samples instead.
"""

from __future__ import annotations

import numpy as np

from .scenes import BRAIN_TO_WORLD

PAD_N = 128                          # sdfgrid cube edge, in nodes


def sdf_samples(volume: np.ndarray, iso: float, padded: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``iso - volume`` (negative inside tissue, sdfgrid's convention: its normal is the
    gradient, pointing outside) laid out for an axis-aligned sdfgrid, and its to_world.

    The (Z, Y, X) volume is padded along Z to PAD_N nodes with the value of air
    (``iso - 0 > 0``) on the z = nz-1 side, then permuted so that sdfgrid axis x' runs
    along world +x, y' along world +y, z' along world +z:
    ``x' = (Nz - 1) - z``, ``y' = x``, ``z' = (Ny - 1) - y``.
    Returns the tensor (Z', Y', X') and the 4x4 sdfgrid to_world (unit cube -> world).
    """
    nz, ny, nx = volume.shape
    field = (iso - volume).astype(np.float32)
    if padded:
        n_z = max(PAD_N, nz)
        grid = np.full((n_z, ny, nx), iso - 0.0, dtype=np.float32)
        grid[:nz] = field
    else:
        n_z, grid = nz, field
    # A[z', y', x'] = grid[(n_z-1) - x', (ny-1) - z', y']
    a = np.ascontiguousarray(grid[::-1, ::-1, :].transpose(1, 2, 0))
    # World of sdfgrid node (x', y', z') = BRAIN_TO_WORLD @ (y', (ny-1) - z', (n_z-1) - x')
    perm = np.array([[0, 1, 0, 0],
                     [0, 0, -1, ny - 1],
                     [-1, 0, 0, n_z - 1],
                     [0, 0, 0, 1]], dtype=np.float64)
    node_to_world = BRAIN_TO_WORLD @ perm
    unit = np.diag([a.shape[2] - 1, a.shape[1] - 1, a.shape[0] - 1, 1.0])
    return a, node_to_world @ unit


def marching_cubes_world(volume: np.ndarray, iso: float):
    """skimage marching cubes, converted (z, y, x) -> (x, y, z) -> world (float64 maths)."""
    from skimage.measure import marching_cubes
    verts, faces, normals, _ = marching_cubes(volume, level=iso)
    xyz = verts[:, ::-1].astype(np.float64)
    world = xyz @ BRAIN_TO_WORLD[:3, :3].T + BRAIN_TO_WORLD[:3, 3]
    # Normals of a similarity: rotate, then normalise
    n_world = normals[:, ::-1].astype(np.float64) @ BRAIN_TO_WORLD[:3, :3].T
    n_world /= np.maximum(np.linalg.norm(n_world, axis=1, keepdims=True), 1e-30)
    return world.astype(np.float32), faces.astype(np.uint32), n_world.astype(np.float32)


def make_mesh(mi, name, verts, faces, normals, bsdf):
    """A ``mi.Mesh`` of float32 world ``verts`` (N, 3), ``faces`` (M, 3) and optional
    vertex ``normals``."""
    props = mi.Properties()
    props["bsdf"] = bsdf
    has_n = normals is not None
    mesh = mi.Mesh(name, len(verts), len(faces), props, has_vertex_normals=has_n)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(verts.ravel())
    params["faces"] = mi.UInt32(faces.ravel())
    if has_n:
        params["vertex_normals"] = mi.Float(normals.ravel())
    params.update()
    return mesh
