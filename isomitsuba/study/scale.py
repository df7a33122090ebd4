"""The scale benchmark (``scripts/bench_scale.py``): volumes at users' sizes and sample
types, the memory each peer would take, one timed case per child process, one JSON
record per case, the markdown report and the plot.

A *case* is one data set at one size in one sample type, for one peer:

- data sets (:data:`DATASETS`): ``gyroid``, a gyroid clipped to a ball on N^3 nodes
  (:func:`.fields.gyroid_ball`, a surface through the whole ball), and ``brain4x``,
  BrainSmall (128 x 128 x 84 nodes, 8-bit MRI) resampled by a cubic B-spline
  (``scipy.ndimage``, clipped to 0 .. 255) to N x N x round(84 N / 128) nodes: N = 512
  is BrainSmall upsampled 4x, a real anatomy at CT size (512 x 512 x 336). Sample types
  (:data:`DTYPES`): ``uint8`` (the spline rounded), ``uint16`` (the spline x 257,
  rounded: the 8-bit range spread over 16 bits), ``float32`` (the spline itself). Each
  volume is written once, a slab at a time, to a memory-mapped ``.npy`` in a cache
  folder (not the repository) and reused by later runs;
- peers (:data:`PEERS`): ``isosurface`` (the shape loads the file), Mitsuba's
  ``sdfgrid`` on ``iso - volume`` (float32), scikit-image marching cubes + ``mi.Mesh``
  (Embree);
- before a case runs, :func:`estimate` predicts the peak memory of its process from a
  model and from the cases already measured (records); a case whose estimate is over the
  allowance (a fraction of ``MemAvailable``, or of ``$ISOMITSUBA_MEMORY``) is skipped with
  the numbers in its record, and a case that runs anyway past the allowance is killed by
  the parent (``scripts/bench_scale.py``), so that the shared machine is never driven
  out of memory.

Conventions: volume tensors (Z, Y, X); points, node indices and shapes in the text
(X, Y, Z); grid space puts node (i, j, k) at (i, j, k); ``to_world`` maps grid space to
the world (the gyroid: the ball centred at the origin, radius sqrt(0.8) for every N;
the brain: :data:`.scenes.BRAIN_TO_WORLD` of the 128 x 128 x 84 original for every N).
Importable without a Mitsuba variant; :func:`time_case` (the child) imports Mitsuba.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..volume.volume import ACCELERATION_PEAK_BYTES_PER_SAMPLE, memory_available
from .scenes import BRAIN_TO_WORLD, CAMERA

DATASETS = ("gyroid", "brain4x")
PEERS = ("isosurface", "sdfgrid", "mesh")
DTYPES = ("uint8", "uint16", "float32")
SIZES = (128, 256, 384, 512, 768, 1024)
GIB = 2 ** 30

# Iso-values in the units of uint8 samples (uint16: x 257), first and after the change
GYROID_ISO = (100.5, 80.5)           # the gyroid's zero level is 100 (samples 0 .. 200)
BRAIN_ISO = (40.5, 60.5)             # skin, then a value inside the skin (BrainSmall 0 .. 202)
UINT16_SCALE = 257                   # 255 x 257 = 65535
BRAIN_NODES = (128, 128, 84)         # BrainSmall (X, Y, Z)
GYROID_CAMERA = dict(origin=[2.2, -3.0, 1.6], target=[0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0],
                     fov=30.0)
# Version of the generated volumes: part of the cache file names, raised whenever the
# generation changes, so that a stale cache is never measured
DATA_VERSION = 1

# ---- memory model (bytes); the estimates are the larger of these models and the
# extrapolation of the cases measured so far
DEFAULT_BASE = int(0.35 * GIB)       # a child before the load: Python, Mitsuba, Dr.Jit, frames
SDF_BYTES_PER_SAMPLE = 64            # sdfgrid before any is measured: the float32 field and
                                     # its copies, Mitsuba's own buffers (~52 measured)
SDF_MIN_SLOPE = 16                   # ... and at least this per sample beyond the measured
MESH_BYTES_PER_FACE = 300            # mesh before any is measured: vertices, faces, Mitsuba's
                                     # copies, Embree's BVH, the old and the new mesh
MESH_MIN_SLOPE = 64                  # ... and at least this per face beyond the measured
ISO_OVERHEAD = int(0.05 * GIB)       # isosurface beyond the samples: kernels, frames (~0.03)
DEFAULT_FRACTION = 0.6               # a case may take this fraction of the memory available


# ------------------------------------------------------------------ Data sets -----------

@dataclass
class Dataset:
    """One volume of a case: ``shape`` (Z, Y, X), iso-values in the sample's units, its
    placement (grid -> world, 4 x 4, nested lists) and camera."""

    name: str
    n: int
    dtype: str
    path: str
    shape: tuple
    iso: float
    iso2: float
    to_world: list
    camera: dict

    @property
    def count(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64))

    @property
    def itemsize(self) -> int:
        return np.dtype(self.dtype).itemsize

    @property
    def label(self) -> str:
        z, y, x = self.shape
        return f"{x}x{y}x{z}"


def dataset(name: str, n: int, dtype: str, cache: Path) -> Dataset:
    """The description of data set ``name`` at size ``n`` in ``dtype`` (its file in
    ``cache``/data, not written here: :func:`materialise`)."""
    if name not in DATASETS:
        raise ValueError(f"unknown data set {name!r}; choose from {', '.join(DATASETS)}")
    if dtype not in DTYPES:
        raise ValueError(f"unknown sample type {dtype!r}; choose from {', '.join(DTYPES)}")
    if n < 8:
        raise ValueError(f"size {n} is too small (at least 8 nodes per axis)")
    scale = UINT16_SCALE if dtype == "uint16" else 1
    path = str(Path(cache) / "data" / f"{name}_{n}_{dtype}_v{DATA_VERSION}.npy")
    if name == "gyroid":
        s = 2.0 / (n - 1)
        m = np.array([[s, 0, 0, -1], [0, s, 0, -1], [0, 0, s, -1], [0, 0, 0, 1.0]])
        iso = GYROID_ISO
        shape, camera = (n, n, n), GYROID_CAMERA
    else:
        nx, ny, nz = n, n, max(2, round(BRAIN_NODES[2] * n / BRAIN_NODES[0]))
        # Node (i, j, k) of the resampled grid is node (i sx, j sy, k sz) of BrainSmall
        sxyz = [(a - 1) / (b - 1) for a, b in zip(BRAIN_NODES, (nx, ny, nz))]
        m = BRAIN_TO_WORLD @ np.diag(sxyz + [1.0])
        iso = BRAIN_ISO
        shape, camera = (nz, ny, nx), CAMERA
    # The gyroid's integer types hold rounded values 0 .. 200: iso x 257 for uint16 would
    # need the data x 257 too, which only the brain has
    if name == "gyroid":
        scale = 1
    return Dataset(name, n, dtype, path, shape, iso[0] * scale, iso[1] * scale, m.tolist(),
                   dict(camera))


def _brain_coefficients() -> np.ndarray:
    """Cubic B-spline coefficients of BrainSmall (float64, (Z, Y, X))."""
    from scipy import ndimage

    from ..data import brainsmall_path
    from ..volume import read_volume
    v = read_volume(brainsmall_path()).data.astype(np.float64)
    return ndimage.spline_filter(v, order=3, mode="nearest")


def _brain_slab(coeffs, shape, z0: int, z1: int) -> np.ndarray:
    """Planes ``z0 .. z1 - 1`` of BrainSmall resampled to ``shape`` (Z, Y, X), float32
    in BrainSmall's units, clipped to 0 .. 255."""
    from scipy import ndimage
    scale = [(a - 1) / (b - 1) for a, b in zip(coeffs.shape, shape)]
    out = ndimage.affine_transform(coeffs, scale, offset=[z0 * scale[0], 0.0, 0.0],
                                   output_shape=(z1 - z0,) + tuple(shape[1:]), order=3,
                                   mode="nearest", prefilter=False, output=np.float32)
    return np.clip(out, 0.0, 255.0, out=out)


def _written_together(ds: Dataset) -> list:
    """The volumes :func:`materialise` writes for ``ds``: the brain's three sample types
    come from one resampling (the spline is the slow part), so every missing one is
    written at once; a gyroid is written alone."""
    if Path(ds.path).exists():
        return []
    if ds.name != "brain4x":
        return [ds]
    cache = Path(ds.path).parent.parent
    others = [dataset(ds.name, ds.n, t, cache) for t in DTYPES if t != ds.dtype]
    return [ds] + [d for d in others if not Path(d.path).exists()]


def pending_bytes(ds: Dataset) -> int:
    """Bytes of disk :func:`materialise` would write for ``ds`` (0: cached)."""
    return sum(d.count * d.itemsize for d in _written_together(ds))


def materialise(ds: Dataset, progress=lambda s: None) -> float:
    """Write the volume of ``ds`` to ``ds.path`` unless it is there (the brain: with its
    other missing sample types, :func:`_written_together`); returns the seconds spent (0
    for a cached file). Written a slab at a time into memory-mapped ``.npy`` files under
    temporary names, renamed when complete: an interrupted run leaves no partial volume
    behind."""
    todo = _written_together(ds)
    if not todo:
        return 0.0
    t0 = time.perf_counter()
    tmps, outs = [], []
    try:
        for d in todo:
            path = Path(d.path)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmps.append(path.with_name(path.name + f".{os.getpid()}.part"))
            progress(f"  writing {d.name} {d.label} {d.dtype} to {path} "
                     f"({d.count * d.itemsize / GIB:.2f} GiB)")
            outs.append(np.lib.format.open_memmap(tmps[-1], mode="w+", dtype=d.dtype,
                                                  shape=d.shape))
        if ds.name == "gyroid":
            from .fields import gyroid_ball
            gyroid_ball(ds.n, ds.dtype, out=outs[0])
        else:
            coeffs = _brain_coefficients()
            for z0 in range(0, ds.shape[0], 16):
                z1 = min(ds.shape[0], z0 + 16)
                v = _brain_slab(coeffs, ds.shape, z0, z1)
                for d, out in zip(todo, outs):
                    if d.dtype == "float32":
                        out[z0:z1] = v
                    elif d.dtype == "uint16":
                        out[z0:z1] = np.round(v * UINT16_SCALE)
                    else:
                        out[z0:z1] = np.round(v)
        for d, out, tmp in zip(todo, outs, tmps):
            out.flush()
            tmp.rename(d.path)
        outs.clear()
    except BaseException:
        outs.clear()
        for tmp in tmps:
            tmp.unlink(missing_ok=True)
        raise
    return time.perf_counter() - t0


# ------------------------------------------------------------------ Records -------------

@dataclass
class Record:
    """One case's outcome: ``status`` is ``ok`` (``times`` measured), ``skipped`` (the
    estimate was over the allowance), ``killed`` (its RSS went past the allowance) or
    ``failed`` (``reason`` says why)."""

    data: str
    n: int
    dtype: str
    peer: str
    shape: tuple
    count: int
    itemsize: int
    status: str = "ok"
    reason: str = ""
    estimate: int = 0
    estimate_how: str = ""
    available: int = 0
    allowance: int = 0
    load_start: list = field(default_factory=list)
    load_end: list = field(default_factory=list)
    date: str = ""
    wall_s: float = 0.0               # the child's wall time (a case's cost in a run)
    write_s: float = 0.0              # writing its volume (0: cached)
    times: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        return case_key(self.data, self.n, self.dtype, self.peer)


def case_key(data, n, dtype, peer) -> str:
    return f"{data}_{n}_{dtype}_{peer}"


def record_path(folder, key) -> Path:
    return Path(folder) / f"{key}.json"


def save_record(folder, rec: Record) -> Path:
    """Write ``rec`` as ``folder/<key>.json`` (atomically: a rename)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = record_path(folder, rec.key)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(asdict(rec), indent=1))
    tmp.rename(path)
    return path


def load_record(path) -> Record:
    d = json.loads(Path(path).read_text())
    d["shape"] = tuple(d["shape"])
    return Record(**d)


def load_records(folder) -> dict:
    """Every record of ``folder`` by key."""
    out = {}
    for p in sorted(Path(folder).glob("*.json")):
        try:
            r = load_record(p)
        except (ValueError, TypeError, KeyError):
            continue                          # not a record (e.g. run.json)
        out[r.key] = r
    return out


# ------------------------------------------------------------------ Memory --------------

def _excess(r: Record) -> int:
    """Bytes a measured case took beyond its process before the load."""
    return max(0, int(r.times["peak_rss"]) - int(r.times["rss_before"]))


def _base(measured) -> int:
    """A child's RSS before the load: the largest measured, else :data:`DEFAULT_BASE`."""
    return max([int(r.times["rss_before"]) for r in measured], default=DEFAULT_BASE)


def _extrapolate(points, x: float, slope_floor: float,
                 one_point_slope: float | None = None) -> float | None:
    """``y`` at ``x`` from measured ``(x, y)`` points (memory grows with size): at or
    below the largest measured ``x``, the ``y`` of the smallest measured ``x`` at or above
    it (an upper bound); beyond, the line through the two largest ``x``, its slope at
    least ``slope_floor`` (from one point: that point + ``one_point_slope``, by default
    ``slope_floor``, per unit); None without points."""
    pts = sorted(set(points))
    if not pts:
        return None
    above = [y for xi, y in pts if xi >= x]
    if above:
        return max(above[0], max(y for xi, y in pts if xi <= x) if pts[0][0] <= x else 0)
    x1, y1 = pts[-1]
    slope = slope_floor if one_point_slope is None else max(slope_floor, one_point_slope)
    lower = [(xi, y) for xi, y in pts if xi < x1]
    if lower:
        x0, y0 = lower[-1]
        slope = max(slope_floor, (y1 - y0) / (x1 - x0))
    return y1 + slope * (x - x1)


def mesh_faces(volume: np.ndarray, iso: float, limit: int = 128) -> tuple[int, int]:
    """``(faces, stride)``: the marching-cubes face count of ``volume`` predicted from
    the mesh of every ``stride``-th sample (stride such that at most ``limit`` nodes per
    axis remain; faces grow as the surface, stride^2)."""
    from skimage.measure import marching_cubes
    stride = max(1, math.ceil(max(volume.shape) / limit))
    sub = np.array(volume[::stride, ::stride, ::stride], dtype=np.float32)   # a copy
    if not (sub.min() < iso < sub.max()):
        return 0, stride
    _, faces, _, _ = marching_cubes(sub, level=iso)
    return int(len(faces)) * stride * stride, stride


def predicted_faces(records, ds: Dataset) -> int | None:
    """Marching-cubes faces of ``ds`` from the largest measured mesh of the same data set
    (faces grow as the surface: N^2); None without one. For plans, before the volume is
    written (:func:`mesh_faces` counts them on the volume itself)."""
    near = [r for r in records if r.status == "ok" and r.peer == "mesh" and r.data == ds.name
            and r.times.get("faces")]
    if not near:
        return None
    r = max(near, key=lambda r: r.n)
    return int(r.times["faces"] * (ds.n / r.n) ** 2)


def predicted_wall(records, ds: Dataset, peer: str) -> float | None:
    """Seconds the case would take: the largest measured case of the same data set, peer
    and sample type, scaled by the samples (an upper bound where frames dominate)."""
    near = [r for r in records if r.status == "ok" and (r.data, r.peer, r.dtype)
            == (ds.name, peer, ds.dtype) and r.wall_s]
    if not near:
        return None
    r = max(near, key=lambda r: r.count)
    return r.wall_s * max(1.0, ds.count / r.count)


def cube_count(shape) -> int:
    """Samples of the cube a grid of ``shape`` is padded to for ``sdfgrid``."""
    return int(max(shape)) ** 3


def estimate(peer: str, ds: Dataset, records, faces: int | None = None) -> tuple[int, str]:
    """Predicted peak RSS (bytes) of the child that runs ``peer`` on ``ds``, and how it
    was found. ``records``: the cases measured so far (any data set); ``faces``: the
    predicted marching-cubes face count (the mesh peer).

    - ``isosurface``: the samples x 1.25 (the bound of issue 12: one copy, and a
      quarter for what the loader holds while it uploads) + the acceleration structures'
      peak (:data:`.volume.ACCELERATION_PEAK_BYTES_PER_SAMPLE`) + :data:`ISO_OVERHEAD`,
      or the line through the
      two largest measured cases of the same sample type, whichever is larger;
    - ``sdfgrid``: the line through the two largest measured cases of the same sample
      type in samples of the padded cube (:func:`cube_count`; measure 128^3 and 256^3
      first), at least :data:`SDF_MIN_SLOPE` + the sample size per sample beyond the
      largest; :data:`SDF_BYTES_PER_SAMPLE` + the sample size per sample from one
      measured case or none;
    - ``mesh``: the samples as read + their float32 copy (scikit-image) + the line in
      faces through the two largest measured cases of the same sample type (of the same
      data set where there are), at least :data:`MESH_MIN_SLOPE` per face beyond;
      :data:`MESH_BYTES_PER_FACE` per face from one measured case or none.

    The base is the largest RSS before the load measured (:data:`DEFAULT_BASE` without
    one); the lines are drawn in bytes beyond it.
    """
    ok = [r for r in records if r.status == "ok" and r.peer == peer and r.times]
    same = [r for r in ok if r.dtype == ds.dtype]
    base = _base(ok)
    volume_bytes = ds.count * ds.itemsize
    if peer == "isosurface":
        per_sample = 1.25 * ds.itemsize + ACCELERATION_PEAK_BYTES_PER_SAMPLE
        model = ISO_OVERHEAD + per_sample * ds.count
        fit = _extrapolate([(r.count, _excess(r)) for r in same], ds.count, per_sample)
        how = f"{per_sample:g} B/sample"
        if fit is not None and fit > model:
            model, how = fit, f"extrapolated from {len(same)} measured"
        return int(base + model), how
    if peer == "sdfgrid":
        # in samples of the cube the grid is padded to (see _sdf_layout)
        fit = _extrapolate([(cube_count(r.shape), _excess(r)) for r in same],
                           cube_count(ds.shape), SDF_MIN_SLOPE + ds.itemsize,
                           SDF_BYTES_PER_SAMPLE + ds.itemsize)
        if fit is None:
            per_sample = SDF_BYTES_PER_SAMPLE + ds.itemsize
            return (int(base + per_sample * cube_count(ds.shape)),
                    f"{per_sample} B/sample of the padded cube (none measured)")
        return int(base + fit), f"extrapolated from {len(same)} measured"
    if peer == "mesh":
        def volume_part(count, dtype):        # the samples as read and their float32 copy
            return count * np.dtype(dtype).itemsize + (0 if dtype == "float32" else 4 * count)
        faces = 0 if faces is None else int(faces)
        near = [r for r in same if r.data == ds.name and r.times.get("faces")] or \
               [r for r in same if r.times.get("faces")]
        fit = _extrapolate([(r.times["faces"], _excess(r) - volume_part(r.count, r.dtype))
                            for r in near], faces, MESH_MIN_SLOPE, MESH_BYTES_PER_FACE)
        if fit is None:
            fit, how = MESH_BYTES_PER_FACE * faces, f"{MESH_BYTES_PER_FACE} B/face (none measured)"
        else:
            how = f"extrapolated from {len(near)} measured"
        return (int(base + volume_part(ds.count, ds.dtype) + max(0.0, fit)),
                f"{faces} faces, {how}")
    raise ValueError(f"unknown peer {peer!r}; choose from {', '.join(PEERS)}")


def allowance(fraction: float = DEFAULT_FRACTION, memory: int | None = None) -> tuple[int, int]:
    """``(available, allowed)``: the memory available (``memory`` if given, else
    ``$ISOMITSUBA_MEMORY`` or ``MemAvailable``) and the bytes a case may take."""
    available = int(memory) if memory is not None else (memory_available() or 0)
    return available, int(fraction * available)


def rss_of(pid: int) -> int:
    """Resident bytes of process ``pid`` (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


MIN_FREE_MEMORY = 1 * GIB            # a watched child is killed if the machine gets this close


def real_available() -> int:
    """MemAvailable itself (not ``$ISOMITSUBA_MEMORY``): the watchdog's view of the machine."""
    try:
        with open("/proc/meminfo") as f:
            return next(int(line.split()[1]) * 1024 for line in f
                        if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        return 1 << 62


def run_watched(cmd, allowed: int, timeout: float, cwd=None) -> tuple[str, str, dict]:
    """Run ``cmd`` (a child that reports with :func:`.report.print_times`), polling its
    RSS every 0.1 s: killed if it passes ``allowed`` bytes, if the machine gets within
    :data:`MIN_FREE_MEMORY` of running out, or after ``timeout`` seconds. Returns
    ``(status, reason, times)``: ``ok`` with what it reported, ``killed`` with why,
    or ``failed`` with its exit status and last line of stderr."""
    import subprocess

    from .report import TIMES_PREFIX
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd)
    t0, peak, why = time.monotonic(), 0, None
    try:
        while True:
            try:
                out, err = proc.communicate(timeout=0.1)
                break
            except subprocess.TimeoutExpired:
                rss = rss_of(proc.pid)
                peak = max(peak, rss)
                if rss > allowed:
                    why = (f"RSS {rss / GIB:.2f} GiB passed the allowance of "
                           f"{allowed / GIB:.2f} GiB")
                elif real_available() < MIN_FREE_MEMORY:
                    why = f"the machine had under {MIN_FREE_MEMORY / GIB:.0f} GiB available"
                elif time.monotonic() - t0 > timeout:
                    why = f"over the timeout of {timeout:g} s"
                if why:
                    proc.kill()
                    proc.communicate()
                    return "killed", why, {"peak_rss_seen": peak}
    finally:
        if proc.poll() is None:               # the parent was interrupted: no orphan
            proc.kill()
            proc.communicate()
    for line in out.splitlines():
        if line.startswith(TIMES_PREFIX):
            return "ok", "", json.loads(line[len(TIMES_PREFIX):])
    last = (err.strip().splitlines() or ["no output"])[-1][:300]
    return "failed", f"exit status {proc.returncode}: {last}", {}


# ------------------------------------------------------------------ The child -----------

def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) * 1024 for line in f if line.startswith(key + ":"))


def time_case(mi, dr, spec: dict) -> dict:
    """In a fresh process: build ``spec["peer"]``'s scene of the volume ``spec`` names,
    time the first frame, ``spec["runs"]`` frames, an iso-value change (the rebuild and
    the frame after it) and return the times (s), the process's peak RSS and RSS before
    the load (bytes), the image coverage (pixels hit) before and after the change, the
    JIT kernels compiled by the change and, for the mesh, the marching-cubes times and
    counts."""
    from .peers import make_mesh
    from .report import jit_summary
    from .scenes import bsdf_dict, scene_dict, transform4f

    peer, path, res, runs = spec["peer"], spec["path"], int(spec["res"]), int(spec["runs"])
    iso, iso2 = float(spec["iso"]), float(spec["iso2"])
    m = np.array(spec["to_world"], dtype=np.float64)
    rss_before = _status("VmRSS")
    extra = {}
    t0 = time.perf_counter()
    scene = scene_dict(mi, res, camera=spec["camera"])
    state = {}
    if peer == "isosurface":
        scene["shape"] = {"type": "isosurface", "filename": path, "iso": iso,
                          "to_world": transform4f(mi, m), "bsdf": bsdf_dict()}
        state["scene"] = mi.load_dict(scene)
        surface = [s for s in state["scene"].shapes() if hasattr(s, "isosurface")][0].isosurface

        def change(v):
            surface.set_iso(v)
    elif peer == "sdfgrid":
        vol = np.load(path, mmap_mode="r")
        # sdfgrid is node-centred on the unit cube, (Z, Y, X) as here; placements with a
        # rotation (the brain's) are applied to the samples (study.peers.sdf_samples)
        field_, unit = _sdf_layout(vol, iso, m)
        del vol
        scene["shape"] = {"type": "sdfgrid", "grid": mi.TensorXf(field_[..., None]),
                          "to_world": transform4f(mi, unit), "bsdf": bsdf_dict()}
        del field_
        state["scene"] = mi.load_dict(scene)
        params = mi.traverse(state["scene"])

        def change(v):
            f2, _ = _sdf_layout(np.load(path, mmap_mode="r"), v, m)
            params["shape.grid"] = mi.TensorXf(f2[..., None])
            params.update()
    elif peer == "mesh":
        from skimage.measure import marching_cubes
        # copy-on-write: scikit-image wants a writeable buffer, and float32 is not copied
        vol = np.load(path, mmap_mode="c")

        def mesh_world(v):
            t = time.perf_counter()
            verts, faces, _, _ = marching_cubes(vol, level=v)
            mc = time.perf_counter() - t
            xyz = verts[:, ::-1].astype(np.float64)
            world = (xyz @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
            return world, faces.astype(np.uint32), mc

        # face normals, as bench_core's primary mesh
        world, faces, extra["mc_s"] = mesh_world(iso)
        extra["verts"], extra["faces"] = len(world), len(faces)
        scene["shape"] = make_mesh(mi, "mc", world, faces, None, mi.load_dict(bsdf_dict()))
        del world, faces
        state["scene"] = mi.load_dict(scene)
        mparams = mi.traverse(state["scene"])
        vkey = [k for k in mparams.keys() if k.endswith("vertex_positions")][0]
        fkey = [k for k in mparams.keys() if k.endswith(".faces")][0]

        def change(v):
            # the new mesh uploaded into the old one (bench_core's iso change)
            world2, faces2, extra["mc2_s"] = mesh_world(v)
            mparams[vkey] = mi.Float(world2.ravel())
            mparams[fkey] = mi.UInt32(faces2.ravel())
            mparams.update()
    else:
        raise ValueError(f"unknown peer {peer!r}")
    dr.eval()
    dr.sync_thread()
    load = time.perf_counter() - t0

    def frame():
        t = time.perf_counter()
        img = mi.render(state["scene"], spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()
        return time.perf_counter() - t, img

    first, img = frame()
    times = sorted(frame()[0] for _ in range(runs))
    dr.kernel_history()                               # clear
    t = time.perf_counter()
    change(iso2)
    dr.eval()
    dr.sync_thread()
    rebuild = time.perf_counter() - t
    after, img2 = frame()
    jit = jit_summary(dr, dr.kernel_history())
    return {"load_s": load, "first_s": first, "frame_s": times[len(times) // 2],
            "frames_s": times, "rebuild_s": rebuild, "after_s": after,
            "change_compiled": jit["compiled"], "peak_rss": _status("VmHWM"),
            "rss_before": rss_before, "coverage": float(np.mean(np.array(img)[..., 0] > 0)),
            "coverage_after": float(np.mean(np.array(img2)[..., 0] > 0)),
            **extra}


def _sdf_layout(vol, iso: float, m: np.ndarray):
    """``(field, unit_to_world)``: ``iso - vol`` (float32) laid out for an axis-aligned
    sdfgrid and the 4 x 4 to_world of its unit cube. A diagonal placement (the gyroid)
    keeps the samples; the brain's signed permutation goes through
    :func:`.peers.sdf_samples` and the resampling scale is carried over."""
    lin = m[:3, :3]
    if np.count_nonzero(lin - np.diag(np.diag(lin))) == 0:
        nz, ny, nx = vol.shape
        field_ = np.subtract(np.float32(iso), vol, dtype=np.float32)
        return field_, m @ np.diag([nx - 1, ny - 1, nz - 1, 1.0])
    from .peers import sdf_samples
    # Mitsuba 3.9.1's sdfgrid renders next to nothing of a grid that is not a cube
    # (BrainSmall's 128 x 128 x 84: 0.02 % of the pixels against 38 % padded): pad with
    # air (0) on the high-z side to a cube, as bench_core does
    nz, ny, nx = vol.shape
    cube = np.zeros((max(vol.shape),) + vol.shape[1:], dtype=np.float32)
    cube[:nz] = vol
    a, unit = sdf_samples(cube, iso, padded=False)
    del cube
    # sdf_samples places BrainSmall's unit grid by BRAIN_TO_WORLD; this grid is m
    return a, m @ np.linalg.inv(BRAIN_TO_WORLD) @ unit


# ------------------------------------------------------------------ Report --------------

def _ms(x) -> str:
    return "" if x is None else f"{x * 1e3:.1f}"


def iso_change_s(t: dict) -> float:
    """The iso-value change as issue 12 counts it: the rebuild + the frame after it - a
    frame (a recompile or a slower frame shows), never below the rebuild."""
    return t["rebuild_s"] + max(0.0, t["after_s"] - t["frame_s"])


HEADER = ["volume (X x Y x Z)", "type", "peer", "load + build (s)", "MC (s)",
          "first frame (s)", "frame (ms)", "coverage", "iso change (ms)", "rebuild (ms)",
          "frame after (ms)", "compiled", "peak RSS (GiB)", "estimate (GiB)", "RSS before (GiB)",
          "frame / smallest N's"]


def row(r: Record, ref: Record | None = None) -> list:
    """A table row of ``r``; ``ref``: the same data set, type and peer at the smallest N
    measured (the last column: this frame over that one, at the same screen coverage)."""
    z, y, x = r.shape
    head = [f"{x}x{y}x{z}", r.dtype, r.peer]
    if r.status != "ok":
        return (head + [f"{r.status}: {r.reason}"] + [""] * 10
                + [f"{r.estimate / GIB:.2f}", "", ""])
    t = r.times
    ratio = f"{t['frame_s'] / ref.times['frame_s']:.2f}" if ref is not None else ""
    return head + [f"{t['load_s']:.2f}", f"{t['mc_s']:.2f}" if "mc_s" in t else "",
                   f"{t['first_s']:.2f}", _ms(t["frame_s"]), f"{t['coverage']:.2f}",
                   _ms(iso_change_s(t)), _ms(t["rebuild_s"]), _ms(t["after_s"]),
                   str(t.get("change_compiled", "")), f"{t['peak_rss'] / GIB:.2f}",
                   f"{r.estimate / GIB:.2f}", f"{t['rss_before'] / GIB:.2f}", ratio]


def _order(r: Record):
    return (DATASETS.index(r.data) if r.data in DATASETS else 99, r.n,
            DTYPES.index(r.dtype) if r.dtype in DTYPES else 99,
            PEERS.index(r.peer) if r.peer in PEERS else 99)


DATA_TEXT = {
    "gyroid": "a gyroid (period 2 pi / 12) clipped to a ball, N^3 nodes, samples 0 .. 200 "
              f"(integer types rounded), iso {GYROID_ISO[0]} then {GYROID_ISO[1]}",
    "brain4x": "BrainSmall resampled by a cubic B-spline to N x N x round(84 N / 128) nodes "
               "(N = 512: upsampled 4x, 512 x 512 x 336), uint8 rounded, uint16 x 257, "
               f"float32 as interpolated; iso {BRAIN_ISO[0]} then {BRAIN_ISO[1]} (uint16: "
               f"x {UINT16_SCALE})",
}


def _load_range(recs) -> str:
    loads = [r.load_start[0] for r in recs if r.load_start]
    if not loads:
        return "none recorded"
    dates = sorted(r.date for r in recs if r.date)
    return (f"{min(loads):.2f} .. {max(loads):.2f}, median {float(np.median(loads)):.2f}, "
            f"from {dates[0]} to {dates[-1]}" if dates else f"{min(loads):.2f} .. {max(loads):.2f}")


def _available_range(recs) -> str:
    avail = [r.available / GIB for r in recs if r.available]
    return f"{min(avail):.1f} .. {max(avail):.1f} GiB" if avail else "none recorded"


def report(records, *, command: str, info: dict, load_start, load_end, plot: str | None,
           fraction: float, notes=()) -> str:
    """The markdown of ``docs/results-scale.md`` from the case records; ``load_start``,
    ``load_end``: the load averages of the measuring run (None: a report from records)."""
    from .report import table
    recs = sorted(records, key=_order)
    out = ["# Scale benchmark (`scripts/bench_scale.py`)", "",
           "Written by the script; the command:", "", f"    {command}", "",
           "## Machine", "",
           f"- {info.get('date', '')}, host {info.get('host', '')}, {info.get('nproc', '')} "
           f"CPUs: {info.get('cpu', '')}, ISA {info.get('isa', '')}, Dr.Jit LLVM SIMD width "
           f"{info.get('simd_width', '')}, {info.get('drjit_threads', '')} Dr.Jit threads",
           f"- Python {info.get('python', '')}, Mitsuba {info.get('mitsuba', '')}, Dr.Jit "
           f"{info.get('drjit', '')}, {info.get('llvm', '')}",
           (f"- load average at start {', '.join(f'{x:.2f}' for x in load_start)}, at end "
            f"{', '.join(f'{x:.2f}' for x in load_end)}; " if load_start else "- ")
           + f"1-minute load average as the cases started: {_load_range(recs)} (each case's "
           f"own is in its record)",
           f"- memory available as the cases started: {_available_range(recs)}; a case runs "
           f"when its estimated peak is at most {fraction:g} x the memory available when it "
           f"starts",
           "", "## Method", "",
           "Each peer of each case runs in a fresh process (its peak RSS is its own: VmHWM; "
           "\"RSS before\" is the process with Mitsuba loaded): 1 spp `isodirect` Phong "
           "frames, one camera, the same screen coverage at every N. *load + build*: the "
           "scene load from the `.npy` file (`isosurface`: `filename=`, the shape reads, "
           "uploads and builds its acceleration; `sdfgrid`: the read, `iso - volume` as "
           "float32 (the brain permuted to sdfgrid's axes and padded with air to N^3: "
           "Mitsuba 3.9.1's sdfgrid renders next to nothing of a grid that is not a cube), "
           "the scene; mesh: the read, marching cubes (*MC*, also apart), "
           "`mi.Mesh` with face normals and Embree). *first frame*: the process's first, its kernels compiled or "
           "loaded from Dr.Jit's disk cache (warm after the first case of a peer). "
           "*frame*: median of the timed frames after the first. "
           "*iso change*: the rebuild (`set_iso`; `sdfgrid`: a new field and a parameter "
           "update; mesh: marching cubes, the new vertices and faces uploaded into the mesh, "
           "`params.update()`, as bench_core) + the frame after it - a frame "
           "(never below the rebuild); *compiled*: JIT kernels compiled during the change "
           "and that frame. *estimate*: the predicted peak (`study.scale.estimate`). *frame / "
           "smallest N's*: the frame over the frame of the same data set, type and peer at "
           "the smallest N measured (the same screen coverage).", ""]
    for name in DATASETS:
        if any(r.data == name for r in recs):
            out += [f"- `{name}`: {DATA_TEXT[name]}"]
    out += [""]
    for note in notes:
        out += [note, ""]
    if plot:
        out += ["## Plot", "", f"![frame, iso change, load + build and peak RSS against N]"
                f"({plot})", ""]
    for name in DATASETS:
        smallest = {}
        for r in recs:
            if r.data == name and r.status == "ok":
                smallest.setdefault((r.dtype, r.peer), r)      # recs are sorted by N
        rows = [row(r, smallest.get((r.dtype, r.peer))) for r in recs if r.data == name]
        if rows:
            out += [f"## `{name}`", "", table(HEADER, rows), ""]
    skipped = [r for r in recs if r.status != "ok"]
    if skipped:
        out += ["## Not measured", ""]
        for r in skipped:
            out += [f"- {r.data} {row(r)[0]} {r.dtype} {r.peer}: {r.status}, {r.reason}"]
        out += [""]
    return "\n".join(out)


def plot(records, path) -> None:
    """Frame time, iso change, load + build and peak RSS against N (log-log), a column
    per data set, a colour per peer, a line style per sample type; written to ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    ok = [r for r in records if r.status == "ok"]
    datas = [d for d in DATASETS if any(r.data == d for r in ok)] or ["gyroid"]
    metrics = [("frame (ms)", lambda t: t["frame_s"] * 1e3),
               ("iso change (ms)", lambda t: iso_change_s(t) * 1e3),
               ("load + build (s)", lambda t: t["load_s"]),
               ("peak RSS (GiB)", lambda t: t["peak_rss"] / GIB)]
    colours = {"isosurface": "tab:blue", "sdfgrid": "tab:red", "mesh": "tab:green"}
    styles = {"uint8": ":", "uint16": "--", "float32": "-"}
    fig, axes = plt.subplots(len(metrics), len(datas), figsize=(5.5 * len(datas), 13),
                             squeeze=False)
    for j, name in enumerate(datas):
        for i, (label, f) in enumerate(metrics):
            ax = axes[i][j]
            for peer in PEERS:
                for dtype in DTYPES:
                    pts = sorted((r.n, f(r.times)) for r in ok
                                 if (r.data, r.peer, r.dtype) == (name, peer, dtype))
                    pts = [(x, y) for x, y in pts if y > 0]
                    if pts:
                        ax.plot(*zip(*pts), styles[dtype], color=colours[peer], marker="o",
                                markersize=3, label=f"{peer} {dtype}")
            ax.set_xscale("log", base=2)
            ns = sorted({r.n for r in ok if r.data == name})
            if ns:
                ax.set_xticks(ns, [str(n) for n in ns])
                ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
            ax.set_yscale("log")
            ax.set_xlabel("N")
            ax.set_ylabel(label)
            ax.yaxis.set_major_locator(matplotlib.ticker.LogLocator(10, subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda y, _: f"{y:g}"))
            ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.grid(True, which="both", alpha=0.3)
            if i == 0:
                ax.set_title(name)
    handles = {}
    for ax in fig.axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="upper center", ncol=3,
                   fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=90)
    plt.close(fig)
