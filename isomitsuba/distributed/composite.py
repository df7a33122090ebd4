"""The client side of data-parallel rendering: a scene whose iso-surfaces are traced by
bricks on Dask workers, their hits composited by nearest ``t`` (see :mod:`.bricks`).

:func:`render_bricks` renders one sensor of an XML scene; :func:`bricked_scene` loads
the scene (a context manager: the bricks live on the workers while it is open) for
renders of your own. Inside, each ``<shape type="isosurface">`` is a
:class:`BrickedSurface`: the same Python-shape API as
:class:`~isomitsuba.shape.IsoSurface`, answered by the cluster.

The volume comes from the shape's ``filename`` (Zarr / OME-Zarr stores open lazily,
so each worker reads only its bricks' chunks; other formats are read on the client and
sent to the workers) or from a dask array of the caller's (``volume=``, tensor order
(Z, Y, X), with ``spacing`` / ``origin`` in point order (X, Y, Z)).
"""

from __future__ import annotations

import contextlib
import itertools
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from . import bricks as B
from .cluster import ClusterError, connect

_SESSION = None          # the session whose scene is being loaded (see bricked_scene)
_COUNTER = itertools.count()


@dataclass
class LazyVolume:
    """A volume whose samples stay where they are: a (Z, Y, X) dask array and its
    geometry (spacing, origin in point order; no general affine)."""

    array: object
    spacing: tuple = (1.0, 1.0, 1.0)
    origin: tuple = (0.0, 0.0, 0.0)
    to_object: object = None

    def grid_to_object(self) -> np.ndarray:
        from ..volume import Volume
        return Volume.grid_to_object(self)   # only reads spacing, origin, to_object

    @property
    def shape_xyz(self):
        nz, ny, nx = self.array.shape
        return nx, ny, nz


def open_lazy(path, *, level=None, memory=None) -> LazyVolume:
    """A Zarr / OME-Zarr store as a :class:`LazyVolume` (``level`` or a ``memory``
    budget in bytes picks the pyramid level; see :mod:`isomitsuba.volume.omezarr`)."""
    from ..volume import omezarr
    store = omezarr.open_zarr(path, level=level, memory=memory)
    return LazyVolume(store.array, store.spacing, store.origin)


def _source(props, session, resolve):
    """The shape's volume: a Zarr store opened lazily (where the session's ``level`` /
    ``memory`` apply), anything else read here as the shape would read it."""
    import dask.array as da

    from ..volume import omezarr
    from ..volume.params import READER_PARAMETERS, get, load_volume
    filename = get(props, "filename")
    path = None if filename is None else resolve(str(filename))
    if path is not None and omezarr.is_store(path):
        refused = [k for k in READER_PARAMETERS if get(props, k) is not None]
        if refused:
            raise ParameterError(f"{path}: {', '.join(refused)} do not apply to a Zarr "
                                 f"store rendered in bricks")
        spacing = get(props, "spacing")
        lazy = open_lazy(path, level=session.level, memory=session.memory)
        if spacing is not None:
            lazy.spacing = tuple(np.broadcast_to(np.asarray(spacing, float).ravel(), 3))
        return lazy
    if session.level is not None or session.memory is not None:
        raise ParameterError("level / memory apply to Zarr stores only")
    volume = load_volume(props)
    return LazyVolume(da.from_array(volume.data, chunks=volume.data.shape), volume.spacing,
                      volume.origin, volume.to_object)


# ------------------------------------------------------------------ the session
class Session:
    """The client, the bricks of every iso-surface loaded through it, their futures."""

    def __init__(self, client, bricks_xyz, *, volume=None, level=None, memory=None,
                 variant, jit_threads=None):
        self.client = client
        self.bricks_xyz = B.parse_bricks(bricks_xyz)
        self.volume, self.level, self.memory = volume, level, memory
        self.variant, self.jit_threads = variant, jit_threads
        self.futures = []                       # kept alive: the built bricks' results
        self.keys = []                          # the bricks' cache keys on the workers
        self.error = None                       # what a BrickedSurface raised on loading

    def close(self):
        """Release the bricks: their results, and what the workers keep of them."""
        for f in self.futures:
            f.release()
        self.futures.clear()
        if self.keys:
            try:
                self.client.run(B.release, list(self.keys))
            except Exception:           # a worker gone: its cache went with it
                pass
            self.keys.clear()


class BrickedSurface:
    """An iso-surface whose rays are traced by bricks on the cluster (module doc).

    Hits of :meth:`ray_intersect_preliminary` carry the ray's lane in ``prim_index``;
    :meth:`compute_surface_interaction` turns them into interactions with the whole
    grid's node index, as IsoSurface gives. :meth:`hit_error` answers for the
    interactions of the latest :meth:`ray_intersect_preliminary` (the same wavefront),
    as the bridge's ``spawn_offset`` asks for them.
    """

    def __init__(self, props, session: Session):
        import drjit as dr
        import mitsuba as mi

        from ..cell import METHODS
        from ..data import resolve_data_file
        from ..shape_props import check_unknown, to_world_matrix
        from ..volume.params import get as _get
        check_unknown(props)
        self.session = session
        source = session.volume
        if source is None:
            source = _source(props, session, resolve_data_file)
        if source.array.ndim != 3:
            raise ParameterError(f"volume must be 3-D (Z, Y, X), got shape "
                                 f"{source.array.shape}")
        self.shape_xyz = source.shape_xyz
        self.method = str(_get(props, "method", "marmitt"))
        if self.method not in METHODS:
            raise ParameterError(f'Invalid method "{self.method}", must be one of: '
                                 f'{", ".join(METHODS)}')
        shape_params = {k: _get(props, k) for k in B.shape_keys() if _get(props, k) is not None}

        # ---- Placement: grid -> world of the whole volume; each brick adds its offset
        self.grid_to_world = to_world_matrix(_get(props, "to_world")) @ source.grid_to_object()
        stretch = float(np.linalg.norm(self.grid_to_world[:3, :3], 2))
        self.spawn_floor = METHODS[self.method].spawn_floor * stretch

        # ---- Bricks: blocks computed (read) on the workers and kept there
        client = session.client
        lo, hi = (float(v) for v in client.compute(
            [source.array.min(), source.array.max()], sync=True))
        self._range = (lo, hi)
        bricks = B.split(source.array, session.bricks_xyz)
        token = f"{source.array.name}-{next(_COUNTER)}-{sorted(shape_params.items())}"
        metas = [{"key": f"{token}-{index}", "offset": offset, "shape": shape_params,
                  "grid_to_world": self.grid_to_world.tolist(),
                  "shape_xyz": self.shape_xyz, "variant": session.variant,
                  "jit_threads": session.jit_threads}
                 for index, (offset, _) in bricks.items()]
        self._largest = max(piece.nbytes // piece.dtype.itemsize
                            for _, piece in bricks.values()) * 4
        # Read and build every brick now, where Dask places each read (one graph: a
        # block is freed once built); the passes then trace each brick on its worker
        import dask
        from distributed import wait
        built = client.compute([dask.delayed(B.build_brick)(piece.to_delayed().item(), meta)
                                for (_, piece), meta in zip(bricks.values(), metas)])
        session.futures.extend(built)
        session.keys.extend(m["key"] for m in metas)
        wait(built)
        for f in built:
            if f.status == "error":
                self.session.error = _cluster_error(f.exception(), self._largest)
                raise self.session.error
        self._blocks = list(zip(built, metas))
        iso = _get(props, "iso")
        self.set_iso(0.5 * (lo + hi) if iso is None else iso)
        self._no_shape = dr.zeros(mi.ShapePtr)
        self._shape_ptr = self._no_shape
        self._hit = None

    # ------------------------------------------------------------- parameters
    @property
    def iso(self) -> float:
        return self._iso_value

    def set_iso(self, iso: float):
        """The iso-value of the next passes; must lie strictly inside the volume's data
        range (checked here, against the whole volume)."""
        iso = float(iso)
        lo, hi = self._range
        if not np.isfinite(iso) or not lo < iso < hi:
            raise ParameterError(f"iso-value {iso} must lie strictly within the volume's "
                                 f"data range ({lo}, {hi})")
        self._iso_value = iso

    def bind(self, shape):
        import mitsuba as mi
        self._shape_ptr = mi.ShapePtr(shape)

    @property
    def shape_ptr(self):
        """The shape pointer hits report (the bound stand-in), as IsoSurface has it."""
        return self._shape_ptr

    def bbox(self):
        import mitsuba as mi
        bb = mi.ScalarBoundingBox3f()
        for corner in itertools.product((0, 1), repeat=3):
            p = self.grid_to_world @ np.array([c * (n - 1) for c, n in
                                               zip(corner, self.shape_xyz)] + [1.0])
            bb.expand(mi.ScalarPoint3f(p[:3]))
        return bb

    def primitive_count(self) -> int:
        return 1

    def traversal_steps(self, ray, active=True):
        raise ParameterError("the steps AOV (traversal steps per ray) is not available "
                             "for bricked iso-surfaces: a ray's steps are split over bricks")

    # ------------------------------------------------------------- the passes
    def _pass(self, ray, active, mode):
        """Send the active rays to every brick; (lanes sent, per-brick results)."""
        import drjit as dr

        n = dr.width(ray)
        dr.eval(ray, active)
        lanes = np.flatnonzero(np.broadcast_to(np.array(active, dtype=bool), (n,)))
        rays = {"o": np.ascontiguousarray(np.broadcast_to(
                    np.array(ray.o, dtype=np.float32), (3, n)).T[lanes]),
                "d": np.ascontiguousarray(np.broadcast_to(
                    np.array(ray.d, dtype=np.float32), (3, n)).T[lanes]),
                "maxt": np.ascontiguousarray(np.broadcast_to(
                    np.array(ray.maxt, dtype=np.float32), (n,))[lanes])}
        if lanes.size == 0:
            return n, lanes, []
        client = self.session.client
        futures, shared = [], None
        try:   # the broadcast too: it fails if the bricks' worker died after building
            [shared] = client.scatter([rays], broadcast=True, hash=False)
            # Each brick is traced where it was built: without the restriction Dask may
            # move a task to an idle worker, which lacks the brick. A brick being rebuilt
            # (its worker died) is placed by Dask as it sees fit
            holders = client.who_has([built for built, _ in self._blocks])
            for built, meta in self._blocks:
                # one worker, the same each pass
                where = sorted(holders.get(built.key, ()))[:1] or None
                futures.append(client.submit(
                    B.trace_brick, built, meta, shared, self._iso_value, mode, pure=False,
                    retries=1, workers=where, allow_other_workers=False if where else None))
            results = client.gather(futures)
        except Exception as e:
            # Kept on the session too: mi.render wraps what its integrator raises
            self.session.error = _cluster_error(e, self._largest)
            raise self.session.error from e
        finally:
            for f in futures:
                f.release()
            if shared is not None:
                shared.release()
        return n, lanes, results

    def ray_intersect_preliminary(self, ray, prim_index=0, active=True):
        """Nearest hit over the bricks (``t = inf`` where none)."""
        import drjit as dr
        import mitsuba as mi

        n, lanes, results = self._pass(ray, mi.Bool(active), "hit")
        # ---- Composite: the nearest t (float64, with its residual) over the bricks
        best = np.full(n, np.inf)
        hit = {"t": np.full(n, np.inf, np.float32), "dt": np.zeros(n, np.float32),
               "p": np.zeros((n, 3), np.float32), "n": np.zeros((n, 3), np.float32),
               "uv": np.zeros((n, 2), np.float32), "err": np.zeros(n, np.float32),
               "prim": np.zeros(n, np.uint32)}
        for r in results:
            if r["idx"].size == 0:
                continue
            at = lanes[r["idx"]]
            t64 = r["t"].astype(np.float64) + r["dt"]
            closer = t64 < best[at]
            at = at[closer]
            best[at] = t64[closer]
            for key in hit:
                hit[key][at] = r[key][closer]
        found = np.isfinite(best)
        # Per lane, one flat array per component (gathered in compute_surface_interaction)
        self._hit = {"width": n, "err": mi.Float(hit["err"]), "prim": mi.UInt32(hit["prim"]),
                     **{k: [mi.Float(np.ascontiguousarray(c)) for c in hit[k].T]
                        for k in ("p", "n", "uv")}}
        pi = dr.zeros(mi.PreliminaryIntersection3f, n)
        valid = mi.Bool(found)
        pi.valid = valid
        pi.t = mi.Float(hit["t"])
        pi.prim_uv = mi.Point2f(mi.Float(hit["dt"]), 0)
        pi.prim_index = dr.select(valid, dr.arange(mi.UInt32, n), 0)   # the lane
        pi.shape = dr.select(valid, self._shape_ptr, self._no_shape)
        return pi

    def compute_surface_interaction(self, ray, pi, ray_flags=0, recursion_depth=0,
                                    active=True):
        """The interaction of the composited hit ``pi`` (its lane's record)."""
        import drjit as dr
        import mitsuba as mi

        active = mi.Bool(active) & pi.is_valid()
        lane = pi.prim_index
        h = self._hit

        def get(kind, key):
            return kind(*(dr.gather(mi.Float, c, lane, active) for c in h[key]))
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.t = dr.select(active, pi.t, dr.inf)
        si.p = get(mi.Point3f, "p")
        si.n = get(mi.Normal3f, "n")
        si.sh_frame = mi.Frame3f(si.n)
        si.dp_du, si.dp_dv = si.sh_frame.s, si.sh_frame.t
        si.uv = get(mi.Point2f, "uv")
        si.wi = dr.select(active, si.to_local(-ray.d), -ray.d)
        si.shape = pi.shape
        si.prim_index = dr.gather(mi.UInt32, h["prim"], lane, active)
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        return si

    def hit_error(self, si, active=True):
        """The bricks' :meth:`IsoSurface.hit_error` of the latest composited hits."""
        import drjit as dr
        import mitsuba as mi

        if self._hit is None or dr.width(si.p) != self._hit["width"]:
            raise RuntimeError("BrickedSurface.hit_error: the interactions are not those "
                               "of the latest ray_intersect_preliminary")
        lanes = dr.arange(mi.UInt32, self._hit["width"])
        return dr.gather(mi.Float, self._hit["err"], lanes, mi.Bool(active))

    def ray_test(self, ray, active=True):
        """Whether any brick blocks ``ray`` within ``[0, maxt]``."""
        import mitsuba as mi

        n, lanes, results = self._pass(ray, mi.Bool(active), "test")
        blocked = np.zeros(n, bool)
        for r in results:
            blocked[lanes[r["idx"]]] = True
        return mi.Bool(blocked)

    def __repr__(self):
        return (f"BrickedSurface[iso={self.iso}, method={self.method}, bricks="
                f"{self.session.bricks_xyz}, shape_xyz={self.shape_xyz}]")


def _cluster_error(e, largest: int):
    """A clear error for what the cluster reported while tracing bricks (``largest``:
    float32 bytes of the largest brick)."""
    from distributed import KilledWorker
    from distributed.client import FutureCancelledError
    # A brick is traced on the worker that built it (workers=..., no other allowed): if
    # that worker died after the build, the scheduler says "No valid workers found"
    gone = isinstance(e, TimeoutError) and "No valid workers found" in str(e)
    if gone or isinstance(e, (KilledWorker, FutureCancelledError)):
        return ClusterError(
            f"a worker died while building or tracing a brick (out of memory? the largest "
            f"brick holds "
            f"{largest / 2**20:.0f} MiB of float32 samples, and a worker needs about three "
            f"times that while building it); use more bricks (--bricks), more workers, or workers with a "
            f"larger memory_limit ({str(e).split('. ')[0]})")
    return e


# ------------------------------------------------------------------ loading
def _stand_in_type():
    """IsoSurfaceStandIn for the current variant, placing a BrickedSurface."""
    from ..integrators.standin import IsoSurfaceStandIn

    class Bricked:
        """Makes the BrickedSurface of the session being loaded."""

        @staticmethod
        def from_props(props):
            try:
                return BrickedSurface(props, _SESSION)
            except Exception as e:      # Mitsuba wraps it in a RuntimeError: keep it
                _SESSION.error = e
                raise

    class BrickedStandIn(IsoSurfaceStandIn):
        """A native stand-in whose iso-surface is traced by bricks (module doc)."""

        surface_type = Bricked
    return BrickedStandIn


@contextlib.contextmanager
def bricked_scene(scene, bricks, *, cluster=None, volume=None, level=None, memory=None,
                  variant="llvm_ad_rgb", jit_threads=None, **params):
    """Load the XML ``scene`` (``params`` as its ``$key``) with every iso-surface split
    into ``bricks`` = (X, Y, Z) counts on ``cluster``; yield ``(scene, session)``.

    ``volume``: a :class:`LazyVolume` (or a (Z, Y, X) dask array) to use instead of the
    shapes' files. The bricks are released and a cluster started here is closed on
    exit."""
    global _SESSION
    import mitsuba as mi

    import isomitsuba
    bricks = B.parse_bricks(bricks)
    if volume is not None and not isinstance(volume, LazyVolume):
        volume = LazyVolume(volume)
    isomitsuba.set_variant(variant)
    from ..integrators.standin import IsoSurfaceStandIn   # after the variant (Mitsuba types)
    with connect(cluster) as client:
        session = Session(client, bricks, volume=volume, level=level, memory=memory,
                          variant=variant, jit_threads=jit_threads)
        stand_in = _stand_in_type()
        _SESSION = session
        mi.register_shape("isosurface", lambda props: stand_in(props))
        try:
            loaded = mi.load_file(str(scene), **{k: str(v) for k, v in params.items()})
        except RuntimeError:
            if session.error is not None:   # raised by a BrickedSurface: as it was
                raise session.error from None
            raise
        finally:
            mi.register_shape("isosurface", lambda props: IsoSurfaceStandIn(props))
            _SESSION = None
        try:
            name = type(loaded.integrator()).__name__
            if name not in B.INTEGRATORS:
                raise ParameterError(
                    f"{scene}: bricked rendering runs the isodirect and isoaov integrators "
                    f"(their iso-surface queries are outside symbolic loops); the scene "
                    f"has {name}")
            yield loaded, session
        finally:
            session.close()


def render_bricks(scene, bricks, *, sensor=0, spp=None, seed=0, **kwargs):
    """Render one sensor of ``scene`` with its iso-surfaces split into ``bricks`` on a
    cluster (see :func:`bricked_scene` for the other arguments); returns the film's
    ``mi.Bitmap`` (same channels as ``mi.render``)."""
    import drjit as dr
    import mitsuba as mi

    with bricked_scene(scene, bricks, **kwargs) as (loaded, session):
        sensors = loaded.sensors()
        if not 0 <= sensor < len(sensors):
            raise ParameterError(f"{scene}: sensor index {sensor} out of range: the scene "
                                 f"has {len(sensors)} sensor(s)")
        try:
            dr.eval(mi.render(loaded, sensor=sensor, seed=seed, spp=spp or 0))
        except RuntimeError:
            if session.error is not None:     # what the cluster reported, as it was
                raise session.error from None
            raise
        return sensors[sensor].film().bitmap()
