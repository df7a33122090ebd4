"""The core benchmark (``scripts/bench_core.py``) as three phases: measure -> results -> report.

- :func:`measure` builds every peer's scene and times it: first renders, frame times
  (through a ``runner``: the script times each peer in a child process), iso-value
  changes, depth errors against the float64 reference, the first frame of a fresh
  process. It returns a :class:`Measurements` of plain data (numbers, lists, numpy
  arrays; no Mitsuba objects).
- :func:`results` derives from a :class:`Measurements` alone what the report states:
  medians, ratios to the iso-surface, the verdicts against :data:`TARGETS`.
- :func:`report` writes both as the markdown of ``docs/results-core.md``.

Progress goes to ``progress`` (a callable taking one line; the script passes one that
prints to stderr), never into the report.

Conventions: times in milliseconds (``*_ms``) or seconds (``*_s``); depth errors in
cells (world ``t`` difference times ``|to_grid . d|``); pixel indices row-major,
``i = x + res * y``; volume tensors (Z, Y, X), points (X, Y, Z); world =
:data:`.scenes.BRAIN_TO_WORLD` @ grid. The peers' setup is :mod:`.peers`.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .peers import PAD_N, make_mesh, marching_cubes_world, sdf_samples
from .report import describe_cache, jit_summary, render_ms, table
from .scenes import (BRAIN_TO_WORLD, CAMERA, FILL_DIRECTION, LIGHT, PHONG, bsdf_dict,
                     pixel_rays, scene_dict, transform4f)

REPO = Path(__file__).resolve().parent.parent.parent

GRAZING_COS = 0.05          # |cos(ray, gradient)| below this: a grazing ray
ISO_DEFAULT = "isosurface macrocell (default: b2)"
PRIMARY_SDF = "sdfgrid analytic"
PRIMARY_MESH = "mesh MC, face normals"
MESH_NORMALS = "mesh MC, skimage normals"

# sdfgrid / isosurface frame time >= sdf_speedup; isosurface / mesh <= mesh_ratio;
# p99 depth error <= p99_cells (cells); iso change < iso_change_ms (ms, no compile);
# fresh first frame < fresh_s (s). mesh_ratio: issue 12 asks for <= 1.0 on every view and
# CPU (issue 2's target was 1.5); study.views uses the same two targets over an orbit
TARGETS = dict(sdf_speedup=3.5, mesh_ratio=1.0, p99_cells=2e-5, iso_change_ms=10.0,
               fresh_s=1.0)

# The peers, in build order: name -> (kind, primary). Kinds: "iso", "sdf", "sdf-instance",
# "mesh", "sdf-diag" (diagnostics: accuracy only, never timed)
PEERS = {
    ISO_DEFAULT: ("iso", True),
    "isosurface macrocell b4": ("iso", False),
    "isosurface macrocell b8": ("iso", False),
    "isosurface dda": ("iso", False),
    PRIMARY_SDF: ("sdf", True),
    "sdfgrid smooth": ("sdf", False),
    "sdfgrid analytic, instance": ("sdf-instance", False),
    PRIMARY_MESH: ("mesh", True),
    MESH_NORMALS: ("mesh", False),
    "sdfgrid analytic, unpadded 128x128x84 (diagnostic)": ("sdf-diag", False),
    "sdfgrid analytic, rotation in to_world (diagnostic)": ("sdf-diag", False),
}


# ================================================================== Plain data ==========

@dataclass
class Peer:
    """What was measured of one peer (times in ms)."""
    name: str
    kind: str
    primary: bool
    build_ms: float
    build_jit: dict
    extract_ms: float | None = None        # marching cubes, for the mesh peers
    first_ms: float | None = None          # the first render in the main process
    first_jit: dict | None = None          # jit_summary of that render
    times: list = field(default_factory=list)          # timed renders, shadows=false
    shadow_times: list = field(default_factory=list)   # timed renders, shadows=true

    @property
    def timed(self) -> bool:
        return self.kind != "sdf-diag"


@dataclass
class Change:
    """Iso-value change of one peer: medians over the changes, ms; ``jit`` the
    jit_summary over all of them."""
    rebuild_ms: float
    total_ms: float
    normal_ms: float
    extra_ms: float                        # median of paired (redo + render) - render
    jit: dict


@dataclass
class Accuracy:
    """Hits of one peer against a reference ``t`` on the same rays (errors in cells)."""
    hits: int
    dis: int                               # hit/miss disagreements
    dis_idx: np.ndarray                    # their pixel indices
    cos: np.ndarray                        # their |cos(ray, gradient)|
    grazing: int                           # of which |cos| < GRAZING_COS
    both: int                              # rays both hit
    med: float | None = None
    rms: float | None = None
    p99: float | None = None
    max: float | None = None


@dataclass
class Measurements:
    """Everything :func:`measure` measured; :func:`results` and :func:`report` read only this."""
    res: int
    iso0: float
    iso1: float
    command: str
    info: dict                             # machine_info
    cache_note: str                        # the main process's kernel cache
    volume_shape: tuple                    # (Z, Y, X)
    peers: dict = field(default_factory=dict)         # name -> Peer
    images: dict = field(default_factory=dict)        # name -> first render, numpy
    mc: dict = field(default_factory=dict)            # ms, vertices, faces, skimage
    rounds: int = 2
    changes: dict = field(default_factory=dict)       # name -> Change
    change_count: int = 0
    n_rays: int = 0
    ref_s: float = 0.0
    ref_hits: int = 0
    acc: dict = field(default_factory=dict)           # name -> Accuracy vs the reference
    direct: Accuracy | None = None                    # sdfgrid against the iso-surface
    dis_examples: list = field(default_factory=list)  # (i, t_ref, t_peer, cos), first 10
    worst: list = field(default_factory=list)         # (i, err cells, cos), largest 5
    over_1e4: int = 0                                 # rays with error > 1e-4 cells
    signed: dict | None = None                        # mean, late_pct, early_pct
    fresh: dict = field(default_factory=dict)         # cache label -> [run dicts]
    brain_brick: str = ""                             # brain.xml's default brick
    notes: list = field(default_factory=list)


# ================================================================== Measure =============

class Bench:
    """The main process's state while measuring: Mitsuba, the volume, the scenes."""

    def __init__(self, mi, dr, res, iso0, progress):
        from ..data import brainsmall_path
        from ..volume import read_volume
        self.mi, self.dr, self.res, self.iso0 = mi, dr, res, float(iso0)
        self.progress = progress
        self.volume_path = brainsmall_path()
        self.volume = read_volume(self.volume_path).data.astype(np.float32)   # (Z, Y, X)
        self.to_world = transform4f(mi, BRAIN_TO_WORLD)
        self.scenes = {}
        self.mc = None

    # ---------------------------------------------------------------- scene builders
    def iso_scene(self, traversal, brick):
        d = scene_dict(self.mi, self.res)
        d["shape"] = {"type": "isosurface", "filename": self.volume_path, "iso": self.iso0,
                      "traversal": traversal, "to_world": self.to_world, "bsdf": bsdf_dict()}
        if brick is not None:
            d["shape"]["brick"] = brick
        return self.mi.load_dict(d)

    def sdf_scene(self, normals, placement="permuted"):
        """placement: 'permuted' (samples permuted, axis-aligned to_world), 'instance'
        (padded cube in a shapegroup, the rotation in the instance), 'rotated' (padded cube,
        the rotation in the sdfgrid's own to_world) or 'unpadded' (permuted, 128x128x84)."""
        mi, iso0, volume = self.mi, self.iso0, self.volume
        d = scene_dict(mi, self.res)
        if placement in ("instance", "rotated"):
            # The unpermuted padded cube; its node (i, j, k) at (i, j, k) / (N - 1)
            nz, ny, nx = volume.shape
            grid = np.full((max(PAD_N, nz), ny, nx), iso0, dtype=np.float32)
            grid[:nz] = iso0 - volume
            unit = np.diag([nx - 1, ny - 1, grid.shape[0] - 1, 1.0])
            sdf = {"type": "sdfgrid", "grid": mi.TensorXf(grid[..., None]),
                   "normals": normals, "bsdf": bsdf_dict()}
            if placement == "instance":
                sdf["to_world"] = transform4f(mi, unit)
                d["group"] = {"type": "shapegroup", "sdf": sdf}
                d["instance"] = {"type": "instance",
                                 "shapegroup": {"type": "ref", "id": "group"},
                                 "to_world": self.to_world}
            else:
                sdf["to_world"] = transform4f(mi, BRAIN_TO_WORLD @ unit)
                d["sdf"] = sdf
        else:
            a, m = sdf_samples(volume, iso0, padded=placement != "unpadded")
            d["sdf"] = {"type": "sdfgrid", "grid": mi.TensorXf(a[..., None]),
                        "normals": normals, "to_world": transform4f(mi, m), "bsdf": bsdf_dict()}
        return mi.load_dict(d)

    def marching_cubes(self):
        """The mesh of the iso-value (once): ``self.mc`` with its time ``ms``."""
        if self.mc is None:
            t0 = time.perf_counter()
            verts, faces, normals = marching_cubes_world(self.volume, self.iso0)
            self.mc = dict(ms=(time.perf_counter() - t0) * 1e3, verts=verts, faces=faces,
                           normals=normals)
            self.progress(f"  marching cubes: {self.mc['ms']:.0f} ms, {len(verts)} vertices, "
                          f"{len(faces)} faces")
        return self.mc

    def mesh_scene(self, with_normals):
        self.marching_cubes()
        d = scene_dict(self.mi, self.res)
        d["mesh"] = make_mesh(self.mi, "mc", self.mc["verts"], self.mc["faces"],
                              self.mc["normals"] if with_normals else None,
                              self.mi.load_dict(bsdf_dict()))
        return self.mi.load_dict(d)

    def builder(self, name):
        """The scene builder of the peer ``name`` (a key of :data:`PEERS`)."""
        return {
            ISO_DEFAULT: lambda: self.iso_scene("macrocell", None),
            "isosurface macrocell b4": lambda: self.iso_scene("macrocell", 4),
            "isosurface macrocell b8": lambda: self.iso_scene("macrocell", 8),
            "isosurface dda": lambda: self.iso_scene("dda", None),
            PRIMARY_SDF: lambda: self.sdf_scene("analytic"),
            "sdfgrid smooth": lambda: self.sdf_scene("smooth"),
            "sdfgrid analytic, instance": lambda: self.sdf_scene("analytic", "instance"),
            PRIMARY_MESH: lambda: self.mesh_scene(False),
            MESH_NORMALS: lambda: self.mesh_scene(True),
            "sdfgrid analytic, unpadded 128x128x84 (diagnostic)":
                lambda: self.sdf_scene("analytic", "unpadded"),
            "sdfgrid analytic, rotation in to_world (diagnostic)":
                lambda: self.sdf_scene("analytic", "rotated"),
        }[name]


def build_peers(bench: Bench, names, notes: list) -> dict:
    """Build the scenes of ``names`` (into ``bench.scenes``); name -> :class:`Peer` with
    its build time. A peer that cannot be built is left out and noted."""
    dr = bench.dr
    peers = {}
    for name in names:
        kind, primary = PEERS[name]
        if kind == "mesh":
            bench.marching_cubes()             # timed apart: extract_ms, not build_ms
        dr.kernel_history()
        t0 = time.perf_counter()
        try:
            scene = bench.builder(name)()
            dr.sync_thread()
        except Exception as exc:           # a peer that cannot be built is reported
            msg = f"{name}: could not be built: {type(exc).__name__}: {exc}"
            notes.append(msg)
            bench.progress("  " + msg)
            continue
        ms = (time.perf_counter() - t0) * 1e3
        bench.scenes[name] = scene
        peers[name] = Peer(name, kind, primary, ms, jit_summary(dr, dr.kernel_history()),
                           extract_ms=bench.mc["ms"] if kind == "mesh" else None)
        bench.progress(f"  built {name}: {ms:.0f} ms")
    return peers


def measure_first_renders(bench: Bench, peers: dict, notes: list) -> dict:
    """First render of every peer (time and kernels into its :class:`Peer`), then a
    second, untimed one of each timed peer; returns name -> image (numpy). A peer whose
    render fails is removed from ``peers`` and noted."""
    mi, dr = bench.mi, bench.dr
    images = {}
    for name in list(peers):
        p = peers[name]
        dr.kernel_history()
        try:
            ms, img = render_ms(mi, dr, bench.scenes[name])
        except Exception as exc:
            msg = f"{name}: render failed: {type(exc).__name__}: {exc}"
            notes.append(msg)
            bench.progress("  " + msg)
            peers.pop(name)
            continue
        p.first_ms = ms
        p.first_jit = jit_summary(dr, dr.kernel_history())
        images[name] = np.array(img)
        bench.progress(f"  {name}: first render {ms:.0f} ms ({describe_cache(p.first_jit)})")
    for name, p in peers.items():                  # a second warm-up render each
        if p.timed:
            render_ms(mi, dr, bench.scenes[name])
    return images


def shadows_timed(p: Peer) -> bool:
    """Whether the shadows=true frame time of ``p`` is measured (primaries, isosurfaces)."""
    return p.primary or p.name.startswith("isosurface")


def measure_frame_times(peers: dict, runs: int, runner: Callable, *, shadows: bool = True,
                        rounds: int = 2) -> None:
    """Frame times of the timed peers into their :class:`Peer`: ``rounds`` rounds over all
    peers, each ``runner(name, n, shadow_runs)`` -> ``{"times": [ms]*n, "shadow_times":
    [ms]*shadow_runs}`` with ``n = ceil(runs / rounds)``. The script's runner is a fresh
    child process per call (in one process, rendering the sdfgrid scenes slowed later
    renders of the other scenes, so times depended on the order: docs/results-core.md);
    interleaving the rounds spreads machine noise over all peers."""
    n = -(-runs // rounds)
    timed = [p for p in peers.values() if p.timed]
    for p in timed:
        p.times, p.shadow_times = [], []
    for _ in range(rounds):
        for p in timed:
            got = runner(p.name, n, n if shadows and shadows_timed(p) else 0)
            p.times += got["times"]
            p.shadow_times += got["shadow_times"]


def in_process_runner(bench: Bench, warmup: int = 5) -> Callable:
    """A frame-time runner for :func:`measure_frame_times` that renders the scenes of
    this process (``warmup`` untimed renders first), as the timing child does."""
    mi, dr = bench.mi, bench.dr

    def run(name, n, shadow_runs):
        scene = bench.scenes[name]
        for _ in range(warmup):
            render_ms(mi, dr, scene)
        times = [render_ms(mi, dr, scene)[0] for _ in range(n)]
        shadow_times = []
        if shadow_runs:
            shadow_int = mi.load_dict({"type": "isodirect", "shading": "phong",
                                       "shadows": True, **PHONG})
            for _ in range(min(3, warmup)):
                render_ms(mi, dr, scene, shadow_int)
            shadow_times = [render_ms(mi, dr, scene, shadow_int)[0] for _ in range(shadow_runs)]
        return {"times": times, "shadow_times": shadow_times}
    return run


def time_change(bench: Bench, scene, apply, sequence) -> Change:
    """Cost of iso-value changes of ``scene``: ``apply(v)`` re-does what the peer needs
    for the value v. Each change is timed as redo + the next render, then a plain render
    right after (paired, so that drift in the machine's load cancels in the difference)."""
    mi, dr = bench.mi, bench.dr
    iso0, iso1 = sequence[-1], sequence[0]
    apply(iso1)                                  # warm-up change and render
    render_ms(mi, dr, scene)
    apply(iso0)
    render_ms(mi, dr, scene)
    dr.kernel_history()
    rebuild, total, normal = [], [], []
    for v in sequence:
        t0 = time.perf_counter()
        apply(v)
        dr.sync_thread()
        t1 = time.perf_counter()
        ms, _ = render_ms(mi, dr, scene)
        rebuild.append((t1 - t0) * 1e3)
        total.append((t1 - t0) * 1e3 + ms)
        normal.append(render_ms(mi, dr, scene)[0])
    return Change(rebuild_ms=float(np.median(rebuild)), total_ms=float(np.median(total)),
                  normal_ms=float(np.median(normal)),
                  extra_ms=float(np.median(np.subtract(total, normal))),
                  jit=jit_summary(dr, dr.kernel_history()))


def measure_iso_changes(bench: Bench, peers: dict, sequence, notes: list) -> dict:
    """name -> :class:`Change` for the timed iso-surfaces (``set_iso``), the primary
    sdfgrid (grid rebuilt, ``params.update()``) and the primary mesh (marching cubes,
    vertices and faces uploaded)."""
    from ..integrators import bridge
    mi, volume = bench.mi, bench.volume
    changes = {}
    for name, p in peers.items():
        if p.timed and p.kind == "iso":
            surface = bridge.isosurfaces(bench.scenes[name])[0]
            changes[name] = time_change(bench, bench.scenes[name], surface.set_iso, sequence)

    if PRIMARY_SDF in peers:
        params = mi.traverse(bench.scenes[PRIMARY_SDF])
        key = [k for k in params.keys() if k.endswith(".grid")][0]

        def sdf_apply(v):
            a, _ = sdf_samples(volume, v)
            params[key] = mi.TensorXf(a[..., None])
            params.update()
        changes[PRIMARY_SDF] = time_change(bench, bench.scenes[PRIMARY_SDF], sdf_apply, sequence)

    if PRIMARY_MESH in peers:
        mparams = mi.traverse(bench.scenes[PRIMARY_MESH])
        vkey = [k for k in mparams.keys() if k.endswith("vertex_positions")][0]
        fkey = [k for k in mparams.keys() if k.endswith(".faces")][0]

        def mesh_apply(v):
            verts, faces, _ = marching_cubes_world(volume, v)
            mparams[vkey] = mi.Float(verts.ravel())
            mparams[fkey] = mi.UInt32(faces.ravel())
            mparams.update()
        try:
            changes[PRIMARY_MESH] = time_change(bench, bench.scenes[PRIMARY_MESH], mesh_apply,
                                                sequence)
        except Exception as exc:
            notes.append(f"{PRIMARY_MESH}: in-place update failed ({type(exc).__name__}: {exc})")
    return changes


def compare_depths(ta, tb, cells_per_t, grazing_cos) -> Accuracy:
    """``tb`` against the reference ``ta`` (world ``t``, inf for a miss) on the same rays;
    ``grazing_cos(sel, t)`` gives |cos(ray, gradient)| of rays ``sel`` at ``t``."""
    ha, hb = np.isfinite(ta), np.isfinite(tb)
    dis = np.nonzero(ha != hb)[0]
    both = ha & hb
    err = np.abs(tb[both] - ta[both]) * cells_per_t[both]
    cos = grazing_cos(dis, np.where(ha[dis], ta[dis], tb[dis])) if len(dis) else np.zeros(0)
    a = Accuracy(hits=int(hb.sum()), dis=len(dis), dis_idx=dis, cos=cos,
                 grazing=int(np.sum(cos < GRAZING_COS)), both=int(both.sum()))
    if both.any():
        a.med, a.rms = float(np.median(err)), float(np.sqrt(np.mean(err ** 2)))
        a.p99, a.max = float(np.percentile(err, 99)), float(err.max())
    return a


def measure_accuracy(bench: Bench, m: Measurements) -> None:
    """Depth errors of every peer against the float64 reference
    (:func:`isomitsuba.reference.first_hit_world`) on the camera's pixel-centre rays,
    into ``m`` (``acc``, ``direct``, and the iso-surface's worst rays)."""
    from .. import reference
    from ..integrators import bridge
    mi, dr, volume, res = bench.mi, bench.dr, bench.volume, bench.res
    ref_scene = bench.scenes[ISO_DEFAULT]
    rays = pixel_rays(mi, dr, ref_scene.sensors()[0], res)
    o = np.array(rays.o, dtype=np.float64).T
    d = np.array(rays.d, dtype=np.float64).T
    maxt = np.array(rays.maxt, dtype=np.float64)
    surface = bridge.isosurfaces(ref_scene)[0]
    to_grid = np.array(surface._grid_to_world_s.inverse().matrix, dtype=np.float64)
    t0 = time.perf_counter()
    t_ref = reference.first_hit_world(volume, bench.iso0, o, d, to_grid, tmax=maxt)
    m.ref_s = time.perf_counter() - t0
    m.n_rays, m.ref_hits = len(t_ref), int(np.isfinite(t_ref).sum())
    bench.progress(f"  reference: {m.ref_s:.1f} s for {m.n_rays} rays, {m.ref_hits} hits")
    o_g = o @ to_grid[:3, :3].T + to_grid[:3, 3]
    d_g = d @ to_grid[:3, :3].T
    cells_per_t = np.linalg.norm(d_g, axis=1)

    def grazing_cos(sel, t):
        g = reference.gradient(volume, o_g[sel] + t[:, None] * d_g[sel])
        dd = d_g[sel]
        return np.abs(np.sum(g * dd, axis=1)) / np.maximum(
            np.linalg.norm(g, axis=1) * np.linalg.norm(dd, axis=1), 1e-300)

    peer_t = {}
    for name in m.peers:
        scene = bench.scenes[name]
        si = bridge.ray_intersect(scene, rays, bridge.isosurfaces(scene))
        peer_t[name] = np.array(si.t, dtype=np.float64)
    m.acc = {name: compare_depths(t_ref, t, cells_per_t, grazing_cos)
             for name, t in peer_t.items()}
    if PRIMARY_SDF in peer_t:
        m.direct = compare_depths(peer_t[ISO_DEFAULT], peer_t[PRIMARY_SDF], cells_per_t,
                                  grazing_cos)

    # The iso-surface's disagreements and worst rays, for the report
    a0, t0_peer = m.acc[ISO_DEFAULT], peer_t[ISO_DEFAULT]
    m.dis_examples = [(int(i), float(t_ref[i]), float(t0_peer[i]), float(c))
                      for i, c in list(zip(a0.dis_idx, a0.cos))[:10]]
    if a0.both:
        both = np.isfinite(t_ref) & np.isfinite(t0_peer)
        with np.errstate(invalid="ignore"):          # inf - inf on common misses
            err = np.where(both, np.abs(t0_peer - t_ref) * cells_per_t, -1.0)
        worst = np.argsort(err)[::-1][:5]
        m.worst = [(int(i), float(err[i]), float(c))
                   for i, c in zip(worst, grazing_cos(worst, t_ref[worst]))]
        m.over_1e4 = int(np.sum(err > 1e-4))
        signed = (t0_peer[both] - t_ref[both]) * cells_per_t[both]
        m.signed = dict(mean=float(signed.mean()), late_pct=float(100 * np.mean(signed > 0)),
                        early_pct=float(100 * np.mean(signed < 0)))


FRESH_CHILD = r"""
import json, os, sys, time
t0 = time.time()
sys.path.insert(0, {repo!r})
import isomitsuba
isomitsuba.set_variant('llvm_ad_rgb')
import mitsuba as mi, drjit as dr
t_import = time.time()
xml = {xml!r}
params = {params!r}
source = 'dict'
if xml and os.path.exists(xml):
    try:
        scene = mi.load_file(xml, **params)
        source = 'scenes/brain.xml'
    except Exception as exc:
        source = 'dict (brain.xml failed: %s)' % str(exc).splitlines()[0][:120]
if not source.startswith('scenes'):
    from isomitsuba.study import scenes as sc
    d = sc.scene_dict(mi, {res})
    d['shape'] = {{'type': 'isosurface', 'filename': 'brainsmall.den', 'iso': {iso},
                  'to_world': sc.transform4f(mi, sc.BRAIN_TO_WORLD),
                  'bsdf': sc.bsdf_dict()}}
    scene = mi.load_dict(d)
t_load = time.time()
img = mi.render(scene)
dr.eval(img)
dr.sync_thread()
t_done = time.time()
print(json.dumps(dict(t_start=t0, t_import=t_import, t_load=t_load, t_done=t_done,
                      source=source)))
"""


def fresh_process(python, home, res, iso) -> dict:
    """Spawn ``python -c FRESH_CHILD`` with HOME=home; times (s) from spawn to first image.

    scenes/brain.xml is loaded with those of our settings that it declares as
    ``$parameters`` (iso, spp, resolution, shadows=false; the camera and lights too if
    it takes them as parameters); everything else keeps the file's own values.
    """
    wanted = dict(iso=iso, spp=1, resx=res, resy=res, shadows="false",
                  fov=CAMERA["fov"], ox=CAMERA["origin"][0], oy=CAMERA["origin"][1],
                  oz=CAMERA["origin"][2], lx=LIGHT["position"][0], ly=LIGHT["position"][1],
                  lz=LIGHT["position"][2], fx=FILL_DIRECTION[0], fy=FILL_DIRECTION[1],
                  fz=FILL_DIRECTION[2])
    xml = REPO / "scenes" / "brain.xml"
    text = xml.read_text() if xml.exists() else ""
    params = {k: str(v) for k, v in wanted.items() if f"${k}" in text}
    code = FRESH_CHILD.format(repo=str(REPO), xml=str(xml), params=params, res=res, iso=iso)
    env = dict(os.environ, HOME=home, PYTHONPATH=str(REPO))
    t_spawn = time.time()
    proc = subprocess.run([python, "-c", code], capture_output=True, text=True, env=env,
                          cwd=str(REPO), timeout=600)
    t_exit = time.time()
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["?"])[-1]}
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"total_s": r["t_done"] - t_spawn, "interp_s": r["t_start"] - t_spawn,
            "import_s": r["t_import"] - r["t_start"], "load_s": r["t_load"] - r["t_import"],
            "render_s": r["t_done"] - r["t_load"], "exit_s": t_exit - r["t_done"],
            "source": r["source"], "params": params}


def measure_fresh(python, user_home, res, iso, runs, temp_homes: list) -> dict:
    """``runs`` first frames of a fresh process per kernel-cache state: label -> [runs]
    (:func:`fresh_process`); the cold caches' folders are appended to ``temp_homes``."""
    def cold_home():
        temp_homes.append(tempfile.mkdtemp(prefix="bench_core_cold_"))
        return temp_homes[-1]
    fresh = {}
    for label, home_fn in (("warm (user ~/.drjit)", lambda: user_home),
                           ("cold (empty kernel cache)", cold_home)):
        fresh[label] = [fresh_process(python, home_fn(), res, iso) for _ in range(runs)]
    return fresh


def measure(mi, dr, *, res: int, iso: float, runs: int, runner: Callable | None = None,
            shadows: bool = True, fresh_runs: int = 3, user_home=None, names=None, info=None, command="",
            cache_note="", temp_homes=None, progress: Callable = lambda line: None
            ) -> Measurements:
    """Measure every peer of ``names`` (default all of :data:`PEERS`) at ``res`` x ``res``,
    1 spp, iso-value ``iso``; frame times from ``runner`` (see :func:`measure_frame_times`;
    default :func:`in_process_runner`), ``runs`` per peer over 2 rounds; ``fresh_runs``
    fresh processes per cache state (0: none; "warm" is ``user_home``, default ``$HOME``).
    Needs the variant set and BrainSmall."""
    import sys
    names = list(PEERS) if names is None else [n for n in PEERS if n in names]
    if ISO_DEFAULT not in names:
        raise ValueError(f"the peers must include {ISO_DEFAULT!r} (the reference of the "
                         f"ratios and the accuracy rays); got {names}")
    bench = Bench(mi, dr, res, iso, progress)
    iso0 = float(iso)
    m = Measurements(res=res, iso0=iso0, iso1=iso0 + 1.0, command=command, info=info or {},
                     cache_note=cache_note, volume_shape=tuple(bench.volume.shape))

    progress("building scenes ...")
    m.peers = build_peers(bench, names, m.notes)
    if bench.mc is not None:
        import skimage
        m.mc = dict(ms=bench.mc["ms"], vertices=len(bench.mc["verts"]),
                    faces=len(bench.mc["faces"]), skimage=skimage.__version__)

    progress("first renders ...")
    m.images = measure_first_renders(bench, m.peers, m.notes)

    progress(f"timed renders ({m.rounds} rounds) ...")
    measure_frame_times(m.peers, runs, runner or in_process_runner(bench), shadows=shadows,
                        rounds=m.rounds)

    progress("iso-value changes ...")
    sequence = [m.iso1, iso0] * 3
    m.change_count = len(sequence)
    m.changes = measure_iso_changes(bench, m.peers, sequence, m.notes)

    progress("accuracy: camera rays and float64 reference ...")
    measure_accuracy(bench, m)

    if fresh_runs:
        progress("fresh processes ...")
        m.fresh = measure_fresh(sys.executable,
                                user_home or os.environ.get("HOME", str(Path.home())),
                                res, iso0, fresh_runs,
                                temp_homes if temp_homes is not None else [])
    xml = REPO / "scenes" / "brain.xml"
    hit = re.search(r'<default\s+name="brick"\s+value="([^"]*)"',
                    xml.read_text() if xml.exists() else "")
    m.brain_brick = f', default brick "{hit.group(1)}"' if hit else ""
    return m


# ================================================================== Results =============

@dataclass
class Target:
    """One verdict against :data:`TARGETS`."""
    key: str
    ok: bool
    text: str

    @property
    def line(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'}  {self.text}"


@dataclass
class Results:
    """What :func:`results` derives from a :class:`Measurements` (times in ms)."""
    median_ms: dict                 # name -> median of the shadows=false frame times
    min_ms: dict
    ratio: dict                     # name -> median_ms / the iso-surface's median_ms
    shadow_median_ms: dict          # name -> median of the shadows=true frame times
    shadow_min_ms: dict
    shadow_ratio: dict
    sdf_speedup: float | None       # sdfgrid / isosurface
    mesh_ratio: float | None        # isosurface / mesh
    image_diff: dict                # (a, b) -> max |a - b| of the first renders
    fresh_median_s: dict            # cache label -> median start -> image
    targets: list                   # [Target]


def _median(xs):
    return float(np.median(xs)) if len(xs) else None


def results(m: Measurements) -> Results:
    """Medians, ratios and the verdicts against :data:`TARGETS`, from ``m`` alone."""
    timed = [p for p in m.peers.values() if p.timed and p.times]
    med = {p.name: _median(p.times) for p in timed}
    mins = {p.name: float(np.min(p.times)) for p in timed}
    t_iso = med.get(ISO_DEFAULT)
    ratio = {n: (v / t_iso if t_iso else None) for n, v in med.items()}
    shadowed = [p for p in timed if p.shadow_times]
    s_med = {p.name: _median(p.shadow_times) for p in shadowed}
    s_min = {p.name: float(np.min(p.shadow_times)) for p in shadowed}
    s_iso = s_med.get(ISO_DEFAULT)
    s_ratio = {n: (v / s_iso if s_iso else None) for n, v in s_med.items()}
    sdf_speedup = med[PRIMARY_SDF] / t_iso if t_iso and PRIMARY_SDF in med else None
    mesh_ratio = t_iso / med[PRIMARY_MESH] if t_iso and PRIMARY_MESH in med else None

    diffs = {}
    for a, b in ((PRIMARY_MESH, MESH_NORMALS), (PRIMARY_SDF, "sdfgrid smooth")):
        if a in m.images and b in m.images:
            diffs[(a, b)] = float(np.max(np.abs(m.images[a] - m.images[b])))

    fresh_median = {label: _median([r["total_s"] for r in runs if "error" not in r])
                    for label, runs in m.fresh.items()}

    T = TARGETS
    targets = []
    if sdf_speedup is not None:
        targets.append(Target("sdf_speedup", sdf_speedup >= T["sdf_speedup"],
                              f"isosurface >= {T['sdf_speedup']}x faster than sdfgrid: "
                              f"{sdf_speedup:.2f}x ({PRIMARY_SDF} {med[PRIMARY_SDF]:.1f} ms vs "
                              f"{t_iso:.1f} ms)"))
    if mesh_ratio is not None:
        targets.append(Target("mesh_ratio", mesh_ratio <= T["mesh_ratio"],
                              f"isosurface within {T['mesh_ratio']}x of the marching-cubes "
                              f"mesh: isosurface/mesh = {mesh_ratio:.2f} ({t_iso:.1f} ms vs "
                              f"{med[PRIMARY_MESH]:.1f} ms, {PRIMARY_MESH})"))
    a0 = m.acc.get(ISO_DEFAULT)
    if a0:
        ng = a0.dis - a0.grazing
        targets.append(Target("p99_cells", a0.p99 is not None and a0.p99 <= T["p99_cells"],
                              f"p99 depth error <= {T['p99_cells']:g} cells: {fmt(a0.p99, '.2e')}"))
        targets.append(Target("grazing", ng == 0,
                              f"no hit/miss disagreement except grazing: {a0.dis} "
                              f"disagreements, {a0.grazing} grazing, {ng} not grazing"))
    c = m.changes.get(ISO_DEFAULT)
    if c:
        targets.append(Target("iso_change_ms",
                              c.extra_ms < T["iso_change_ms"] and c.jit["compiled"] == 0,
                              f"iso-value change < {T['iso_change_ms']:g} ms: {c.extra_ms:.2f} ms "
                              f"(set_iso {c.rebuild_ms:.3f} ms), {c.jit['compiled']} kernels "
                              f"compiled"))
    for label, best in fresh_median.items():
        if best is not None:
            targets.append(Target("fresh_s", best < T["fresh_s"],
                                  f"first frame of a fresh process < {T['fresh_s']:g} s, "
                                  f"{label}: {best:.3f} s (median of {len(m.fresh[label])})"))
    return Results(med, mins, ratio, s_med, s_min, s_ratio, sdf_speedup, mesh_ratio, diffs,
                   fresh_median, targets)


# ================================================================== Report ==============

def fmt(x, spec=".1f"):
    """``x`` formatted with ``spec``; ``None`` as ``n/a``."""
    if x is None:
        return "n/a"
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return format(x, spec)


def report(m: Measurements, r: Results) -> str:
    """The markdown of ``docs/results-core.md`` from the measurements and their results."""
    out = []
    say = out.append
    res, iso0 = m.res, m.iso0
    nz, ny, nx = m.volume_shape

    say(f"# bench_core: isosurface vs sdfgrid vs marching-cubes mesh ({res}x{res}, 1 spp, iso {iso0:g})")
    say("")
    for k, v in m.info.items():
        say(f"- {k}: {v}")
    say(f"- main-process kernel cache: {m.cache_note}")
    say("")
    say(f"Command: `{m.command}`")
    say("")
    say(f"Scene: BrainSmall ({nx}x{ny}x{nz} nodes, spacing 1), "
        f"{res}x{res}, 1 spp (box filter), one perspective camera (fov {CAMERA['fov']:g}, "
        f"origin {CAMERA['origin']}, target {CAMERA['target']}), one point light "
        f"(position {LIGHT['position']}, intensity {LIGHT['intensity']:g}), `isodirect` Phong "
        f"(ambient {PHONG['ambient']}, specular {PHONG['specular']}, exponent {PHONG['exponent']:g}), "
        f"shadows=false unless stated. First renders, iso-value changes and accuracy use one "
        f"scene per peer in this process. Frame times come from a fresh child process per "
        f"peer (5 warm-up renders, then `img = mi.render(scene); dr.eval(img); "
        f"dr.sync_thread()` timed), two rounds of children over all peers: in one process, "
        f"rendering the sdfgrid scenes slowed later renders of the other scenes (the mesh "
        f"from ~11 to ~18 ms), so in-process times depended on the order of the peers.")
    say("")
    if m.mc:
        say(f"Marching cubes (skimage {m.mc['skimage']}, lewiner, level={iso0:g}): "
            f"{m.mc['ms']:.0f} ms, {m.mc['vertices']} vertices, {m.mc['faces']} triangles.")
        say("")

    # ---------------- How the peers are set up
    def img_diff(a, b):
        return f"{r.image_diff[(a, b)]:.3g}" if (a, b) in r.image_diff else "n/a"
    say("## Peers")
    say("")
    say(f"- **isosurface**: `{{'type': 'isosurface', 'filename': brainsmall.den, 'iso': {iso0:g}, "
        f"'traversal': ..., 'brick': ..., 'to_world': T}}` (method and normals at their defaults), "
        f"T = {BRAIN_TO_WORLD[:3].tolist()} (grid -> world, the placement of scenes/brain.xml).")
    say(f"- **sdfgrid**: `grid` = `iso - volume` (negative in tissue; sdfgrid's normal is its "
        f"gradient, so it faces the air, the lower-value side, like the iso-surface's), padded "
        f"along z from {nz} to {PAD_N} nodes with the air value `iso - 0` on the "
        f"z = {nz - 1} side, i.e. a {PAD_N}^3 cube. Its node i sits at i/{PAD_N - 1} "
        f"of the unit cube. Mitsuba 3.9.1's sdfgrid builds its voxel boxes from to_world(min) and "
        f"to_world(max) only and warns that to_world must not rotate; T rotates (a signed axis "
        f"permutation), so the samples are permuted instead (x' = {PAD_N - 1} - z, y' = x, "
        f"z' = {ny - 1} - y) and the sdfgrid's to_world is a scale by {PAD_N - 1} cells "
        f"and a translation: every node lands where the iso-surface's node lands. The 'instance' "
        f"row keeps the samples unpermuted in a `shapegroup` and puts T in the `instance`. Two "
        f"diagnostic rows (accuracy table) show what happens without the padding and with the "
        f"rotation in the sdfgrid's own to_world.")
    say(f"- **mesh**: `skimage.measure.marching_cubes(volume_zyx, level={iso0:g})`, vertices "
        f"(z, y, x) -> (x, y, z) -> T (float64) -> float32 `mi.Mesh` (vertex_positions, faces via "
        f"`mi.traverse`); one row without vertex normals (face normals), one with skimage's "
        f"normals, (z, y, x) -> (x, y, z), rotated by T.")
    say(f"- `isodirect` shades with `si.n`, the geometric normal. So the mesh is shaded flat even "
        f"with vertex normals (max |image difference| between the two mesh rows, first renders: "
        f"{img_diff(PRIMARY_MESH, MESH_NORMALS)}) and sdfgrid's "
        f"`normals` option changes only the work done, not the image (analytic vs smooth: "
        f"{img_diff(PRIMARY_SDF, 'sdfgrid smooth')}). The ratios below use the cheaper "
        f"of each pair: sdfgrid analytic and the mesh with face normals.")
    say("")

    # ---------------- Frame times
    timed = [p for p in m.peers.values() if p.name in r.median_ms]
    n_times = len(timed[0].times) if timed else 0
    say(f"## Frame time (shadows=false), median of {n_times}")
    say("")
    rows = []
    for p in timed:
        fj = p.first_jit
        build = f"{p.build_ms:.0f}"
        if p.extract_ms is not None:
            build = f"{p.extract_ms:.0f} MC + {p.build_ms:.0f} scene"
        rows.append([p.name, fmt(r.median_ms[p.name]), fmt(r.min_ms[p.name]),
                     fmt(r.ratio[p.name], ".2f"), fmt(p.first_ms, ".0f"),
                     fmt(fj["codegen_ms"], ".1f"), fmt(fj["backend_ms"], ".1f"),
                     describe_cache(fj), build])
    say(table(["peer", "frame ms (median)", "min ms", "x isosurface", "first render ms",
               "first: codegen ms", "first: LLVM backend ms", "first: kernels", "build ms"],
              rows))
    say("")
    say("- first-render columns come from `dr.kernel_history()` over that render (JIT kernels "
        "only; 'compiled' = not in any cache, 'disk' = loaded from the on-disk cache, 'memory' = "
        "already compiled in this process). Scenes whose traced code is identical share a kernel: "
        "the sdfgrid and mesh scenes all run one render kernel (Embree is called from it), so only "
        "the first of them compiles it; the film kernel is shared by all. The timing "
        "children load every kernel from the on-disk cache the first renders filled.")
    if r.sdf_speedup is not None and r.mesh_ratio is not None:
        say(f"- ratio sdfgrid/isosurface = {r.ratio[PRIMARY_SDF]:.2f} "
            f"({PRIMARY_SDF}); mesh/isosurface = {r.ratio[PRIMARY_MESH]:.2f} "
            f"({PRIMARY_MESH}); with skimage normals: "
            f"{r.ratio[MESH_NORMALS]:.2f}" if MESH_NORMALS in r.ratio else "")
    say("")

    if r.shadow_median_ms:
        say(f"## Frame time with shadows=true (same child processes, `mi.render(scene, "
            f"integrator=...)`), median of {n_times}")
        say("")
        say(table(["peer", "frame ms (median)", "min ms", "x isosurface"],
                  [[n, fmt(v), fmt(r.shadow_min_ms[n]), fmt(r.shadow_ratio[n], ".2f")]
                   for n, v in r.shadow_median_ms.items()]))
        say("")

    # ---------------- Iso-value change
    say(f"## Iso-value change ({iso0:g} <-> {m.iso1:g}, median of {m.change_count} changes)")
    say("")
    say("Each change is timed as redo + the next render, followed by a plain render of the same "
        "scene; the change cost is the median of the paired differences. 'kernels compiled' "
        "counts JIT kernels launched during the changes and their renders that were in no cache.")
    say("")
    what = {"iso": "set_iso (opaque scalar)",
            "sdf": "rebuild grid tensor (iso - volume, pad, permute) + params.update()",
            "mesh": "marching cubes + vertex/face upload + params.update()"}
    rows = [[name, what[m.peers[name].kind], fmt(c.rebuild_ms, ".2f"), fmt(c.total_ms),
             fmt(c.normal_ms), fmt(c.extra_ms, ".2f"),
             f"{c.jit['compiled']} of {c.jit['kernels']}"] for name, c in m.changes.items()]
    say(table(["peer", "what is redone", "redo ms", "redo + render ms", "normal render ms",
               "change cost ms (median of paired redo+render - normal)", "kernels compiled"], rows))
    say("")

    # ---------------- Accuracy
    n = m.n_rays
    say(f"## Accuracy against the float64 reference ({n} pixel-centre rays, all pixels; "
        f"reference took {m.ref_s:.1f} s; {m.ref_hits} reference hits)")
    say("")
    rows = [[name, a.hits, f"{a.dis} ({100 * a.dis / n:.3f}%)", a.grazing, fmt(a.med, ".2e"),
             fmt(a.rms, ".2e"), fmt(a.p99, ".2e"), fmt(a.max, ".2e")]
            for name, a in m.acc.items()]
    say(table(["peer", "hits", "hit/miss disagreements", f"of which grazing (|cos|<{GRAZING_COS})",
               "depth err median (cells)", "RMS", "p99", "max"], rows))
    say("")
    dd = m.direct
    if dd is not None:
        say(f"{ISO_DEFAULT} vs sdfgrid analytic directly: {dd.dis} hit/miss disagreements "
            f"({100 * dd.dis / n:.3f}%, {dd.grazing} grazing), depth "
            f"difference median {fmt(dd.med, '.2e')} / RMS {fmt(dd.rms, '.2e')} / "
            f"p99 {fmt(dd.p99, '.2e')} / max {fmt(dd.max, '.2e')} cells over "
            f"{dd.both} common hits.")
        say("")
    if m.dis_examples:
        say(f"{ISO_DEFAULT} disagreements (first 10): pixel (x, y), reference t, peer t, |cos|:")
        for i, t_ref, t_peer, c in m.dis_examples:
            say(f"    ({i % res}, {i // res})  {t_ref:.9g}  {t_peer:.9g}  {c:.4f}")
        say("")
    if m.worst:
        say(f"{ISO_DEFAULT}: largest depth errors: pixel (x, y), error (cells), |cos| ray/gradient "
            f"at the reference hit; rays over 1e-4 cells: {m.over_1e4}")
        for i, err, c in m.worst:
            say(f"    ({i % res}, {i // res})  {err:.3e}  {c:.4f}")
        s = m.signed
        say(f"{ISO_DEFAULT}: signed depth error (peer - reference) mean {s['mean']:.2e} cells, "
            f"{s['late_pct']:.1f} % of hits late, {s['early_pct']:.1f} % early")
        say("")

    # ---------------- Fresh process
    if m.fresh:
        say("## First frame of a fresh process (isosurface, `python -c`: import, load, render once)")
        say("")
        rows = []
        for label, runs in m.fresh.items():
            for k, run in enumerate(runs):
                if "error" in run:
                    rows.append([label, k + 1, "error: " + run["error"], "", "", "", "", ""])
                    continue
                rows.append([label, k + 1, fmt(run["total_s"], ".3f"), fmt(run["interp_s"], ".3f"),
                             fmt(run["import_s"], ".3f"), fmt(run["load_s"], ".3f"),
                             fmt(run["render_s"], ".3f"), run["source"]])
        say(table(["kernel cache", "run", "start -> image s", "interpreter s", "import s",
                   "load s", "render s", "scene"], rows))
        say("")
        params = next((run["params"] for rs in m.fresh.values() for run in rs
                       if "params" in run), {})
        say("- start -> image: from just before the parent spawns the process to the child's "
            "`dr.sync_thread()` after the first render (interpreter start-up included, exit not). "
            "'cold' points HOME at an empty folder, so Dr.Jit's ~/.drjit kernel cache is empty; "
            "'warm' is the normal case. scenes/brain.xml was loaded with "
            + (", ".join(f"{k}={v}" for k, v in params.items()) or "no parameters")
            + "; everything else is the file's own (its camera, its lights, which include a weak "
            "directional fill, and its brick setting" + m.brain_brick + "), so its render is not "
            "the main scenes' render.")
        say("")

    # ---------------- Targets
    say("## Targets")
    say("")
    for t in r.targets:
        say(t.line)
    say("")

    say("## Raw timed renders, shadows=false (ms, in order; rounds interleaved over the peers, "
        "each timed render right after an untimed one of the same peer)")
    say("")
    for p in timed:
        say(f"    {p.name:28s} " + " ".join(f"{t:6.1f}" for t in p.times))
    say("")

    if m.notes:
        say("## Notes from the run")
        say("")
        for note in m.notes:
            say(f"- {note}")
        say("")
    return "\n".join(out) + "\n"
