"""Data-parallel rendering of one frame: the volume split into bricks on Dask workers,
first hits composited on the client (sort-last, exact for an opaque first hit).

Layout. Along each tensor axis the ``n - 1`` cells are split into ``b`` runs of
``round(k (n - 1) / b)`` cells; brick ``k`` holds the nodes from the first of its cells
to one past its last (a one-sample ghost layer on the high side, made with
``dask.array.overlap``), so every cell lies wholly in exactly one brick and the bricks
meet on shared node planes. Brick ``(i, j, k)`` (point order X, Y, Z) is an
:class:`~isomitsuba.shape.IsoSurface` of its samples placed by the whole volume's grid
-> world transform times a translation by its first node, so that a brick's hit is the
hit the whole grid gives in that cell, to float rounding.

Passes. The client renders with Mitsuba as usual; its scene holds a
:class:`BrickedSurface` in place of each iso-surface (loaded through
:func:`bricked_scene`), whose Python-shape methods send their rays to the cluster:

- ``ray_intersect_preliminary``: the rays are broadcast once (``client.scatter``), each
  brick traces them on the worker that holds its samples (Dask places the task with its
  block) and returns its hits (ray index, ``t`` and its float64 residual, point,
  normal, cell uv, node index, :meth:`IsoSurface.hit_error`); the client keeps the
  nearest ``t`` per ray;
- ``ray_test`` (shadow rays): each brick returns the rays it blocks; a ray is blocked
  iff any brick blocks it (an OR).

So ``isodirect`` (shadows included) runs unchanged on the client; three round trips per
frame for ``scenes/brain.xml`` (primary hits, one shadow pass per emitter). The methods
evaluate their rays, so they work where the integrator calls them outside symbolic
loops: ``isodirect`` and ``isoaov``; ``isopath`` is refused.

Workers keep each brick's IsoSurface (:mod:`.worker`) while its block is alive; a new
iso-value is set with :meth:`IsoSurface.set_iso` (no recompilation). Nothing here
schedules, sends or retries by itself.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np

from ..errors import ParameterError
from ..volume import Volume
from . import worker

#: Bricks a worker keeps built (least recently used dropped first).
BRICKS_KEPT = 64
#: Shape parameters passed on to every brick (the rest place or load the volume).
SHAPE_KEYS = ("method", "normals", "traversal", "brick", "depth", "factors", "step",
              "iterations", "eps")
#: Integrators whose iso-surface queries run outside symbolic loops (see module doc).
INTEGRATORS = ("IsoDirectIntegrator", "IsoAOVIntegrator")


class BrickLayoutError(ParameterError):
    """A brick layout that does not divide the volume."""


# ------------------------------------------------------------------ layout
def parse_bricks(text) -> tuple[int, int, int]:
    """``"X,Y,Z"`` (or a 3-sequence) as brick counts along (X, Y, Z)."""
    try:
        counts = tuple(int(v) for v in (text.split(",") if isinstance(text, str) else text))
    except (TypeError, ValueError):
        counts = ()
    if len(counts) != 3 or min(counts) < 1:
        raise BrickLayoutError(f"--bricks expects three counts X,Y,Z >= 1 (e.g. 2,2,2), "
                               f"got {text!r}")
    return counts


def layout(shape_xyz, bricks_xyz) -> tuple[tuple[int, ...], ...]:
    """Node chunk sizes per tensor axis (Z, Y, X) before the ghost layer (see the
    module docstring); refuses a count larger than the cells along its axis."""
    bricks_xyz = parse_bricks(bricks_xyz)
    chunks = []
    for axis, n, b in zip("XYZ", shape_xyz, bricks_xyz):
        cells = n - 1
        if b > cells:
            raise BrickLayoutError(
                f"bricks {','.join(map(str, bricks_xyz))} do not divide the volume: "
                f"{cells} cells along {axis} cannot make {b} bricks of at least one cell "
                f"(at most {cells})")
        starts = [round(k * cells / b) for k in range(b)]
        chunks.append(tuple(np.diff(starts + [n]).tolist()))
    return tuple(chunks[::-1])


def split(array, bricks_xyz):
    """The (Z, Y, X) dask array as overlapping bricks: a dask array whose blocks are the
    bricks (ghost layer included) and each block's first node, in point order."""
    import dask.array as da

    nz, ny, nx = array.shape
    chunks = layout((nx, ny, nz), bricks_xyz)
    ghosted = da.overlap.overlap(array.rechunk(chunks), depth={0: (0, 1), 1: (0, 1),
                                                                2: (0, 1)},
                                 boundary="none")
    starts = [np.concatenate([[0], np.cumsum(c)[:-1]]) for c in chunks]   # (Z, Y, X)
    offsets = {(i, j, k): (int(starts[2][k]), int(starts[1][j]), int(starts[0][i]))
               for i in range(len(chunks[0])) for j in range(len(chunks[1]))
               for k in range(len(chunks[2]))}
    return ghosted, offsets


# ------------------------------------------------------------------ on a worker
class AnyIsoVolume(Volume):
    """A brick's samples: any finite iso-value is accepted (the client checked it against
    the whole volume's range; a brick may hold only part of it)."""

    def check_iso(self, iso: float) -> float:
        iso = float(iso)
        if not np.isfinite(iso):
            raise ParameterError(f"iso-value {iso} must be finite")
        return iso


def _brick_surface(block, meta, iso):
    """This brick's IsoSurface (built on a cache miss), with ``iso`` set; None for a
    brick whose samples cannot hold the surface (iso outside [min, max], or constant)."""
    import mitsuba as mi

    worker.ensure_variant(meta["variant"], meta.get("jit_threads"))
    from ..shape import IsoSurface     # after the variant: it defines Mitsuba types

    def build():
        lo, hi = float(np.min(block)), float(np.max(block))
        if lo == hi:
            return None, (lo, hi)
        m = np.array(meta["grid_to_world"], dtype=np.float64) @ _translate(meta["offset"])
        props = {"data": block, "iso": 0.5 * (lo + hi),
                 "to_world": mi.ScalarTransform4d(m), **meta["shape"]}
        surface = IsoSurface(props)
        # The client checked iso against the whole volume's range: a brick takes any
        # iso-value in its own [min, max]. The samples it keeps are the block itself
        # where that is float32 (the constructor's copy is dropped)
        surface.volume = AnyIsoVolume(block)
        return surface, (lo, hi)

    surface, (lo, hi) = worker.cached("brick", meta["key"], build, BRICKS_KEPT)
    if surface is None or not lo <= iso <= hi:
        return None
    if surface.iso != iso:
        surface.set_iso(iso)
    return surface


def _translate(offset_xyz) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset_xyz
    return m


def trace_brick(block, meta, rays, iso, mode):
    """Trace ``rays`` against one brick (a Dask task, run where ``block`` lives).

    ``rays``: dict of numpy arrays ``o``, ``d`` (N, 3) and ``maxt`` (N,), world space.
    ``mode`` ``"hit"``: the hits, as numpy arrays keyed ``idx`` (ray indices), ``t``,
    ``dt`` (float64 residual of t), ``p``, ``n``, ``uv``, ``prim`` (node index in the
    whole grid), ``err`` (hit_error); ``"test"``: ``idx`` of the rays the brick blocks.
    """
    import drjit as dr
    import mitsuba as mi

    surface = _brick_surface(block, meta, iso)
    if surface is None:
        return {"idx": np.zeros(0, np.int64)}
    # A fresh null shape pointer per pass: the hits report no shape here (the client's
    # composite gives them its own), and a pointer kept across passes of different
    # widths was seen resized to an earlier pass's width (Dr.Jit 1.5)
    surface._shape_ptr = surface._no_shape = dr.zeros(mi.ShapePtr)
    ray = mi.Ray3f(mi.Point3f(rays["o"].T), mi.Vector3f(rays["d"].T), mi.Float(rays["maxt"]),
                   0.0, mi.Color0f())
    pi = surface.ray_intersect_preliminary(ray)
    valid = pi.is_valid()
    if mode == "test":
        dr.eval(valid)
        return {"idx": np.flatnonzero(np.array(valid, dtype=bool))}
    si = surface.compute_surface_interaction(ray, pi, active=valid)
    err = surface.hit_error(si, valid)
    dr.eval(valid, pi.t, pi.prim_uv, pi.prim_index, si.p, si.n, si.uv, err)
    idx = np.flatnonzero(np.array(valid, dtype=bool))
    # Node index of the cell in the whole grid: the brick's (x, y, z) plus its offset
    nx, ny, _ = surface.volume.shape_xyz
    local = np.array(pi.prim_index, dtype=np.int64)[idx]
    x, y, z = local % nx + meta["offset"][0], (local // nx) % ny + meta["offset"][1], \
        local // (nx * ny) + meta["offset"][2]
    gx, gy, _ = meta["shape_xyz"]
    return {"idx": idx,
            "t": np.array(pi.t, dtype=np.float32)[idx],
            "dt": np.array(pi.prim_uv.x, dtype=np.float32)[idx],
            "p": np.array(si.p, dtype=np.float32).T[idx],
            "n": np.array(si.n, dtype=np.float32).T[idx],
            "uv": np.array(si.uv, dtype=np.float32).T[idx],
            "err": np.array(err, dtype=np.float32)[idx],
            "prim": (x + gx * (y + gy * z)).astype(np.uint32)}


def held() -> dict:
    """What this worker holds of the bricks (run it with ``client.run``): bricks built,
    bytes of their samples in numpy (the Dask blocks), bytes of their Dr.Jit grid
    buffers, and the process's peak resident memory."""
    import resource

    import drjit as dr
    surfaces = [v[0] for k, v in worker.CACHE.items() if k[0] == "brick" and v[0] is not None]
    device = 0
    for s in surfaces:
        grid = s._grid
        for buf in (grid.values, grid.gradients, getattr(grid, "distance", None)):
            if buf is not None and dr.width(buf) > 1:
                device += dr.width(buf) * dr.itemsize_v(buf)
    return {"bricks": len(surfaces),
            "samples": sum(s.volume.data.nbytes for s in surfaces),
            "device": device,
            "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
