"""What runs inside a Dask worker process: the Mitsuba variant and a per-process cache.

A worker process keeps what it built (a loaded scene, a brick's
:class:`~isomitsuba.shape.IsoSurface`) in :data:`CACHE` between tasks, so that the
frames or passes it receives reuse the scene and the compiled kernels (Dr.Jit also keeps
its kernels on disk, ``~/.drjit``, so a restarted worker compiles nothing it compiled
before). Dask decides which worker runs which task; a worker that dies takes its cache
with it and the retried task rebuilds what it needs.
"""

from __future__ import annotations

import os
from collections import OrderedDict

#: key -> object, least recently used first; see :func:`cached`.
CACHE: OrderedDict = OrderedDict()
#: Objects built per kind (``"scene"``, ``"brick"``), for tests and reports.
BUILDS: dict[str, int] = {}


def ensure_variant(variant: str, jit_threads: int | None = None):
    """Set the Mitsuba variant in this process (through :func:`isomitsuba.set_variant`,
    which checks the libLLVM first) and, if given, Dr.Jit's thread count."""
    import drjit as dr
    import mitsuba as mi

    import isomitsuba
    if mi.variant() != variant:
        isomitsuba.set_variant(variant)
    if jit_threads is not None and dr.thread_count() != jit_threads:
        dr.set_thread_count(jit_threads)


def cached(kind: str, key, build, keep: int):
    """``CACHE[key]``, built by ``build()`` on a miss; at most ``keep`` objects of
    ``kind`` are kept (the least recently used go first; None: all)."""
    key = (kind, key)
    if key in CACHE:
        CACHE.move_to_end(key)
        return CACHE[key]
    value = build()
    BUILDS[kind] = BUILDS.get(kind, 0) + 1
    CACHE[key] = value
    mine = [k for k in CACHE if k[0] == kind]
    for old in mine[:max(0, len(mine) - keep)] if keep is not None else ():
        del CACHE[old]
    return value


def report() -> dict:
    """This worker's process id, builds per kind and cached objects per kind."""
    kinds = {}
    for kind, _ in CACHE:
        kinds[kind] = kinds.get(kind, 0) + 1
    return {"pid": os.getpid(), "builds": dict(BUILDS), "cached": kinds}
