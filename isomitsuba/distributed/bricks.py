"""Data-parallel rendering of one frame: the volume split into bricks on Dask workers,
first hits composited on the client (sort-last, exact for an opaque first hit).

Layout. Along each tensor axis the ``n - 1`` cells are split into ``b`` runs of
``round(k (n - 1) / b)`` cells; brick ``k`` holds the nodes from the first of its cells
to one past its last (a one-sample ghost layer on the high side: a slice of the source,
see :func:`split`), so every cell lies wholly in exactly one brick and the bricks meet
on shared node planes. Brick ``(i, j, k)`` (point order X, Y, Z) is an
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

Each brick is read and built once, where Dask places its read (:func:`build_brick`);
the worker keeps its IsoSurface (:mod:`.worker`; the samples only in its Dr.Jit
buffers) and every pass runs on that worker; a new iso-value is set with
:meth:`IsoSurface.set_iso` (no recompilation). Nothing here schedules, sends or retries
by itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from . import worker



def shape_keys() -> tuple:
    """The shape parameters passed on to every brick: method, normals, traversal and
    their sub-parameters (the rest place or load the volume)."""
    from ..shape_props import METHOD_PARAMETERS, TRAVERSAL_PARAMETERS
    return ("method", "normals", "traversal") + METHOD_PARAMETERS + TRAVERSAL_PARAMETERS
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


def split(array, bricks_xyz) -> dict:
    """The (Z, Y, X) dask array's bricks: ``{(i, j, k) tensor block index: (first node
    (x, y, z), brick as a one-chunk dask array, ghost layer included)}``.

    Each brick is a slice of the source, so reading it reads only the source chunks it
    touches (Dask fuses the slice into a Zarr read). ``dask.array.overlap`` would give
    the same blocks, but computes each neighbouring block whole to cut its ghost plane:
    a worker then holds several bricks' samples at once while reading."""
    nz, ny, nx = array.shape
    chunks = layout((nx, ny, nz), bricks_xyz)
    starts = [np.concatenate([[0], np.cumsum(c)[:-1]]).astype(int) for c in chunks]
    bricks = {}
    for i, j, k in np.ndindex(*(len(c) for c in chunks)):
        lo = (starts[0][i], starts[1][j], starts[2][k])
        hi = tuple(min(a + c + 1, n) for a, c, n in
                   zip(lo, (chunks[0][i], chunks[1][j], chunks[2][k]), array.shape))
        piece = array[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        bricks[(i, j, k)] = ((int(lo[2]), int(lo[1]), int(lo[0])),
                             piece.rechunk(piece.shape))
    return bricks


# ------------------------------------------------------------------ on a worker
@dataclass(frozen=True)
class BrickSamples:
    """What a built brick's IsoSurface keeps of its samples: their shape and range only
    (the samples themselves live in its Dr.Jit buffers). Any finite iso-value is taken:
    the client checked it against the whole volume's range."""

    shape_xyz: tuple
    value_range: tuple

    def check_iso(self, iso: float) -> float:
        iso = float(iso)
        if not np.isfinite(iso):
            raise ParameterError(f"iso-value {iso} must be finite")
        return iso


def build_brick(block, meta) -> dict:
    """Build this brick's IsoSurface into the worker's cache (a Dask task, run where
    ``block`` was read); returns its sample range and bytes. A constant brick holds no
    surface and builds nothing. Once built, the block is not needed: Dask frees it, and
    reads it again only if this task's result is lost with its worker."""
    worker.ensure_variant(meta["variant"], meta.get("jit_threads"))
    from ..shape import IsoSurface     # after the variant: it defines Mitsuba types

    lo, hi = float(np.min(block)), float(np.max(block))

    def build():
        if lo == hi:
            return None, (lo, hi)
        m = np.array(meta["grid_to_world"], dtype=np.float64) @ _translate(meta["offset"])
        surface = IsoSurface.from_props({"data": block, "iso": 0.5 * (lo + hi),
                                         "to_world": m, **meta["shape"]})
        surface.volume = BrickSamples(surface.volume.shape_xyz, (lo, hi))
        return surface, (lo, hi)

    worker.cached("brick", meta["key"], build, keep=None)
    return {"range": (lo, hi), "bytes": int(block.size) * 4}


def release(keys) -> int:
    """Drop the bricks ``keys`` from this worker's cache (run with ``client.run``)."""
    gone = [k for k in list(worker.CACHE) if k[0] == "brick" and k[1] in set(keys)]
    for k in gone:
        del worker.CACHE[k]
    return len(gone)


def _translate(offset_xyz) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = offset_xyz
    return m


def trace_brick(built, meta, rays, iso, mode):
    """Trace ``rays`` against one brick (a Dask task, pinned to the worker where
    :func:`build_brick` ran; ``built`` is its result).

    ``rays``: dict of numpy arrays ``o``, ``d`` (N, 3) and ``maxt`` (N,), world space.
    ``mode`` ``"hit"``: the hits, as numpy arrays keyed ``idx`` (ray indices), ``t``,
    ``dt`` (float64 residual of t), ``p``, ``n``, ``uv``, ``prim`` (node index in the
    whole grid), ``err`` (hit_error); ``"test"``: ``idx`` of the rays the brick blocks.
    """
    import drjit as dr
    import mitsuba as mi

    key = ("brick", meta["key"])
    if key not in worker.CACHE:
        raise RuntimeError(f"brick {meta['offset']} is not built on this worker (it "
                           f"restarted?): render again")
    surface, (lo, hi) = worker.CACHE[key]
    if surface is None or not lo <= iso <= hi:
        return {"idx": np.zeros(0, np.int64)}
    if surface.iso != iso:
        surface.set_iso(iso)
    # A fresh null shape pointer per pass: the hits report no shape here (the client's
    # composite gives them its own), and a pointer kept across passes of different
    # widths was seen resized to an earlier pass's width (Dr.Jit 1.5)
    surface.unbind()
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
    float32 bytes of their samples, bytes of their Dr.Jit grid buffers (the samples,
    plus per-brick empty-space distances), and the process's peak resident memory."""
    import resource

    import drjit as dr
    surfaces = [v[0] for k, v in worker.CACHE.items() if k[0] == "brick" and v[0] is not None]
    device = 0
    for s in surfaces:
        for buf in vars(s._grid).values():      # the grid store's Dr.Jit buffers
            if dr.is_array_v(buf) and dr.width(buf) > 1:
                device += dr.width(buf) * dr.itemsize_v(buf)
    return {"bricks": len(surfaces),
            "samples": sum(4 * int(np.prod(s.volume.shape_xyz)) for s in surfaces),
            "device": device,
            "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}
