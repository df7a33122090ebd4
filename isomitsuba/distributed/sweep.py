"""Sweeps: many independent renders of one scene, one Dask task per frame.

A sweep is the product of

- scene parameters (``-D key=value`` sets ``$key``): a value ``start:stop:step`` is the
  numeric range from ``start`` to ``stop`` *inclusive* (``iso=30:60:5`` is 30, 35, ...,
  60), a key given several times takes each of its values (``-D method=marmitt
  -D method=schwarze``, or the shell's ``-D method={marmitt,schwarze}``), any other value
  is fixed;
- sensors (indices into the scene's sensors);
- an orbit: ``N`` turntable angles ``360 k / N`` degrees (k = 0 .. N-1), each sensor
  rotated about an axis (world ``+z`` by default) through the centre of the scene's
  bounding box.

Frame ``i`` (in that order, the orbit varying fastest) is written to the output pattern
formatted with ``i``, ``sensor``, ``angle`` and every swept parameter's name
(``out/iso{iso}_{i:03d}.exr``), as an EXR and an sRGB PNG preview beside it, each
written under a temporary name and renamed when complete, so a file on disk is always
whole. Frames already on disk are skipped unless ``force``.

Workers load the scene once and keep it (:mod:`.worker`): each frame only moves the
sensor (its ``to_world``, through ``mi.traverse``) and, when the scene takes ``$iso``
in every iso-surface and nowhere else, sets the iso-value with
:meth:`IsoSurface.set_iso`; both are opaque kernel inputs, so a worker compiles its
kernels once (and one more the first time the sensor moves; docs/distributed.md). Other swept parameters are baked into the scene: a worker reloads it when
they change (it keeps the last two scenes). Dask schedules the frames, retries a
failed task ``retries`` times and re-runs tasks lost with a killed worker.
"""

from __future__ import annotations

import io
import itertools
import math
import os
import re
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..cli import _render_passes, _write, split_samples
from ..errors import ParameterError
from ..progress import Progress
from . import worker
from .cluster import ClusterError, connect, parse_cluster

LIVE_KEY = "iso"            # the one parameter set without reloading (see module doc)
SCENES_KEPT = 2             # scenes a worker keeps
RETRIES = 2
_RANGE = re.compile(r"^\s*([-+]?[\d.eE+-]+)\s*:\s*([-+]?[\d.eE+-]+)\s*:\s*([-+]?[\d.eE+-]+)\s*$")
MAX_FRAMES = 100_000


# ------------------------------------------------------------------ the frames
def parse_range(text: str) -> list[str] | None:
    """The values of ``start:stop:step`` (stop included), as strings; None if ``text``
    is not a range."""
    m = _RANGE.match(text)
    if not m:
        return None
    try:
        start, stop, step = (float(v) for v in m.groups())
    except ValueError:
        return None
    if not all(map(math.isfinite, (start, stop, step))) or step == 0 \
            or (stop - start) / step < 0:
        raise ParameterError(f"range {text!r}: expected start:stop:step with a step "
                             f"that leads from start to stop, e.g. 30:60:5")
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    if count > MAX_FRAMES:
        raise ParameterError(f"range {text!r} has {count} values, more than {MAX_FRAMES}")
    decimals = max(len(v.partition(".")[2]) if "e" not in v.lower() else 6
                   for v in m.groups())
    return [f"{start + k * step:.{decimals}f}" for k in range(count)]


def parse_defines(defines) -> dict[str, list[str]]:
    """``-D key=value`` items as ``key -> values`` (see the module docstring)."""
    values: dict[str, list[str]] = {}
    for item in defines or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_]\w*", key):
            raise ParameterError(f"-D expects key=value with a name for key, got {item!r}")
        swept = parse_range(value)
        values.setdefault(key, []).extend(swept if swept is not None else [value])
    for key, vals in values.items():
        if len(set(vals)) != len(vals):
            raise ParameterError(f"-D {key}: value(s) given twice: {', '.join(vals)}")
    return values


@dataclass(frozen=True)
class Frame:
    """One render of a sweep: its index, scene parameters, sensor, orbit angle (degrees)
    and output EXR."""

    index: int
    params: dict = field(hash=False)
    sensor: int
    angle: float
    path: Path


def plan(output, defines: dict[str, list[str]], sensors=(0,), orbit: int | None = None
         ) -> list[Frame]:
    """The frames of a sweep, in order (see the module docstring); refuses an output
    pattern that would give two frames one file."""
    output = str(output)
    if not output.lower().endswith(".exr"):
        raise ParameterError(f"output must be an .exr file pattern, got {output}")
    if orbit is not None and not 1 <= orbit <= MAX_FRAMES:
        raise ParameterError(f"--orbit must be in 1..{MAX_FRAMES}, got {orbit}")
    angles = [0.0] if orbit is None else [360.0 * k / orbit for k in range(orbit)]
    keys = list(defines)
    swept = [k for k in keys if len(defines[k]) > 1]
    combos = list(itertools.product(*(defines[k] for k in keys)))
    if len(combos) * len(sensors) * len(angles) > MAX_FRAMES:
        raise ParameterError(f"the sweep has more than {MAX_FRAMES} frames")
    frames = []
    for values, sensor, angle in itertools.product(combos, sensors, angles):
        params = dict(zip(keys, values))
        i = len(frames)
        fields = {"i": i, "sensor": sensor, "angle": angle, **params}
        try:
            path = Path(output.format(**fields))
        except (KeyError, IndexError, ValueError) as e:
            raise ParameterError(
                f"output pattern {output!r}: cannot format it ({type(e).__name__}: {e}); "
                f"fields: {', '.join('{' + k + '}' for k in fields)}") from None
        frames.append(Frame(i, params, sensor, angle, path))
    paths = [f.path for f in frames]
    if len(set(paths)) != len(paths):
        varying = ["i"] + swept + (["sensor"] if len(sensors) > 1 else []) + \
            (["angle"] if orbit else [])
        raise ParameterError(
            f"output pattern {output!r} names {len(set(paths))} file(s) for {len(paths)} "
            f"frames: put a field in it, e.g. {{i}} (fields that vary: "
            f"{', '.join(varying)})")
    return frames


def iso_is_live(scene_path) -> bool:
    """Whether ``$iso`` feeds every iso-surface's ``iso`` of the XML scene and nothing
    else, so that a sweep over ``iso`` may set it with ``set_iso`` instead of reloading."""
    try:
        root = ET.parse(scene_path).getroot()
    except (ET.ParseError, OSError):
        return False
    uses = [el for el in root.iter() if el.get("value", "").strip() == "$" + LIVE_KEY]
    shapes = [el for el in root.iter("shape") if el.get("type") == "isosurface"]
    feeding = [el for shape in shapes for el in shape
               if el.tag == "float" and el.get("name") == "iso"
               and el.get("value", "").strip() == "$" + LIVE_KEY]
    text = Path(scene_path).read_text(errors="replace")
    return bool(shapes) and len(feeding) == len(shapes) == len(uses) \
        and text.count("$" + LIVE_KEY) == len(uses)


# ------------------------------------------------------------------ on a worker
def _rotation(axis, degrees, centre) -> np.ndarray:
    """4x4 rotation by ``degrees`` about ``axis`` through ``centre`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = math.radians(degrees)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    r = np.eye(3) + math.sin(th) * k + (1 - math.cos(th)) * (k @ k)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = np.asarray(centre) - r @ np.asarray(centre)
    return m


def _load(job):
    """The scene of ``job`` and the sensors' original ``to_world`` (worker side)."""
    import mitsuba as mi

    params = dict(job["params"])
    if job["live_iso"] is not None:
        params[LIVE_KEY] = job["live_iso"]
    scene = mi.load_file(job["scene"], **params)
    bases = [np.array(mi.traverse(s)["to_world"].matrix, dtype=np.float64).reshape(4, 4)
             for s in scene.sensors()]
    centre = np.array(scene.bbox().center(), dtype=np.float64).reshape(-1)[:3]
    return scene, bases, centre


def render_frame(job: dict) -> dict:
    """Render one frame (a Dask task): the image (H, W, C) float32 and its channels."""
    import mitsuba as mi

    from ..integrators import bridge
    worker.ensure_variant(job["variant"], job.get("jit_threads"))
    key = (job["scene"], job["variant"], tuple(sorted(job["params"].items())))
    scene, bases, centre = worker.cached("scene", key, lambda: _load(job), SCENES_KEPT)
    if job["live_iso"] is not None:
        for iso in bridge.isosurfaces(scene):
            iso.set_iso(float(job["live_iso"]))
    sensors = scene.sensors()
    if not 0 <= job["sensor"] < len(sensors):
        raise ParameterError(f"{job['scene']}: sensor index {job['sensor']} out of range: "
                             f"the scene has {len(sensors)} sensor(s)")
    sensor = sensors[job["sensor"]]
    params = mi.traverse(sensor)
    m = _rotation(job["axis"], job["angle"], centre) @ bases[job["sensor"]]
    params["to_world"] = mi.AffineTransform4f(mi.ScalarTransform4f(m.astype(np.float32)))
    params.update()

    t0 = time.perf_counter()
    spp = sensor.sampler().sample_count()
    bitmap, _ = _render_passes(scene, sensor, split_samples(spp, 1),
                               Progress(1, stream=io.StringIO()), "")
    return {**as_record(bitmap), "seconds": time.perf_counter() - t0,
            "worker": worker.report()}


def as_record(bitmap) -> dict:
    """A film's ``mi.Bitmap`` as plain data (sent back from workers; see _write_whole):
    the (H, W, C) float32 image, its channel names and pixel format."""
    names = [bitmap.struct_()[c].name for c in range(bitmap.channel_count())]
    return {"image": np.array(bitmap, dtype=np.float32), "names": names,
            "format": bitmap.pixel_format().name}


# ------------------------------------------------------------------ the client
def _frame_error(e, frame):
    """What a failed frame raises: bad input as its own type with the frame named; a
    worker that kept dying on it (Dask's KilledWorker) as a ClusterError."""
    from distributed import KilledWorker
    where = f"frame {frame.index} ({frame.path})"
    if isinstance(e, KilledWorker):
        return ClusterError(f"{where}: the workers rendering it died (out of memory? give "
                            f"the workers more memory or render fewer pixels)")
    if isinstance(e, ValueError):
        return type(e)(f"{where}: {e}")
    return e


@dataclass
class SweepResult:
    """What a sweep did: frames written and skipped (paths), seconds per written frame
    (on its worker), the workers' reports (pid, scenes built) and the wall time."""

    written: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    workers: dict = field(default_factory=dict)
    wall: float = 0.0


def _write_whole(result: dict, exr: Path):
    """Write the EXR and PNG under temporary names, then rename: never half a file."""
    import mitsuba as mi

    bitmap = mi.Bitmap(result["image"], getattr(mi.Bitmap.PixelFormat, result["format"]),
                       result["names"])
    png = exr.with_suffix(".png")
    tmp_exr = exr.with_name(f".{exr.stem}.part{os.getpid()}.exr")
    tmp_png = tmp_exr.with_suffix(".png")
    try:
        _write(bitmap, tmp_exr, tmp_png)
        os.replace(tmp_png, png)
        os.replace(tmp_exr, exr)        # the EXR last: its presence means "done"
    finally:
        for tmp in (tmp_exr, tmp_png):
            tmp.unlink(missing_ok=True)


def sweep(scene, output, defines=None, *, sensors=(0,), orbit=None, axis=(0, 0, 1),
          cluster=None, variant="llvm_ad_rgb", force=False, retries=RETRIES,
          jit_threads=None, on_frame=None, log=print, progress_stream=None) -> SweepResult:
    """Render the frames of a sweep on a Dask cluster (see the module docstring).

    ``defines``: ``-D`` items (``["iso=30:60:5", "spp=4"]``) or a dict key -> value(s).
    ``cluster``: a specification or a Client (:func:`.cluster.connect`). ``on_frame``
    is called with each :class:`Frame` once its files are on disk; ``log`` prints the
    summary lines (None: silent). Raises the first frame error after cancelling the
    frames not yet rendered; frames already written stay (each file whole).
    """
    import isomitsuba
    if isinstance(cluster, (str, type(None))):
        parse_cluster(cluster)          # a bad specification fails before anything else
    scene_path = Path(scene)
    if not scene_path.is_file():
        raise ParameterError(f"scene file not found: {scene_path}")
    if isinstance(defines, dict):
        defines = {k: [str(x) for x in (v if isinstance(v, (list, tuple)) else [v])]
                   for k, v in defines.items()}
    else:
        defines = parse_defines(defines)
    frames = plan(output, defines, sensors, orbit)
    live = LIVE_KEY in defines and iso_is_live(scene_path)
    todo = [f for f in frames if force or not f.path.exists()]
    result = SweepResult(skipped=[f.path for f in frames if f not in todo])
    log = log or (lambda *a, **k: None)
    if result.skipped:
        log(f"isomitsuba: {len(result.skipped)} of {len(frames)} frames already on disk, "
            f"skipped (--force renders them again)")
    if not todo:
        return result
    isomitsuba.set_variant(variant)     # the client builds the bitmaps it writes

    def job(frame):
        params = dict(frame.params)
        iso = params.pop(LIVE_KEY) if live else None
        return {"scene": str(scene_path.resolve()), "variant": variant, "params": params,
                "live_iso": iso, "sensor": frame.sensor, "angle": frame.angle,
                "axis": tuple(axis), "jit_threads": jit_threads}

    from distributed import as_completed
    t0 = time.perf_counter()
    with connect(cluster) as client:
        futures = {client.submit(render_frame, job(f), retries=retries, pure=False,
                                 key=f"isomitsuba-frame-{f.index}-{os.urandom(4).hex()}"): f
                   for f in todo}
        bar = Progress(len(todo), prefix="isomitsuba: ", stream=progress_stream)
        bar.start(f"frames 0/{len(todo)}")
        try:
            for future in as_completed(futures):
                frame = futures[future]
                try:
                    out = future.result()
                except Exception as e:
                    raise _frame_error(e, frame) from e
                _write_whole(out, frame.path)
                bar.finish()
                bar.clear()
                result.written.append(frame.path)
                result.seconds[frame.path] = out["seconds"]
                result.workers[out["worker"]["pid"]] = out["worker"]
                log(f"isomitsuba: frame {frame.index}: wrote {frame.path} "
                    f"({out['seconds']:.2f} s on worker {out['worker']['pid']})")
                if on_frame is not None:
                    on_frame(frame)
                bar.start(f"frames {len(result.written)}/{len(todo)}")
        finally:
            bar.clear()
            for future in futures:
                future.cancel()
    result.wall = time.perf_counter() - t0
    log(f"isomitsuba: {len(result.written)} frames in {result.wall:.1f} s on "
        f"{len(result.workers)} worker process(es)")
    return result


__all__ = ["sweep", "plan", "parse_defines", "parse_range", "Frame", "SweepResult",
           "iso_is_live", "ClusterError"]
