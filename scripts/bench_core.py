#!/usr/bin/env python
"""Core benchmark: the ``isosurface`` shape against Mitsuba's own routes to the same surface.

One command::

    .venv/bin/python scripts/bench_core.py [--res 512] [--runs 7] [--iso 35]

renders the VolPack BrainSmall head (128 x 128 x 84 nodes, spacing 1) at ``res x res``,
1 spp, from one camera under one point light, with the same ``isodirect`` Phong
integrator (``shadows=false`` for the main rows), for these peers, each in its own scene
in this one process:

1. ``isosurface`` (this project): macrocell traversal with 4- and 8-cell bricks, and the
   plain ``dda`` traversal;
2. Mitsuba's native ``sdfgrid`` on ``iso - volume``, padded to a 128^3 cube;
3. the indirect route: scikit-image marching cubes -> ``mi.Mesh`` -> Embree.

It prints (and writes to ``docs/results-core.md``) frame times, first-render and JIT
times, iso-value change costs, accuracy against the float64 reference
(:func:`isomitsuba.reference.first_hit_world`) on the camera's pixel-centre rays, and
the first frame of a fresh process.

Conventions
-----------
- Volume tensors are (Z, Y, X); points and node indices (X, Y, Z).
- Grid space: node (i, j, k) at (i, j, k). World = ``TO_WORLD`` @ grid, the placement of
  ``scenes/brain.xml`` (centred, 2 units along x and y, z up, the face looking down -y),
  written as the exact signed permutation it is.
- ``sdfgrid`` is node-centred on the unit cube: its node i sits at i / (N - 1). Mitsuba
  3.9.1 builds its per-voxel boxes by transforming only the min and max corners, so a
  ``to_world`` with a rotation yields inverted boxes (an empty image). The rotation is a
  signed axis permutation, so it is applied to the samples instead (transpose and flip):
  the sdfgrid's ``to_world`` is then a scale and a translation, and every node lands
  where the iso-surface's node lands. A row with ``shapegroup`` + ``instance`` (the
  rotation in the instance) is measured as well.
- Depth errors are in cells: world ``t`` difference times ``|to_grid . d|``.

By default the main process starts with an empty private Dr.Jit kernel cache (``HOME``
pointed at a temporary folder before Dr.Jit loads), so that "first render" includes the
real LLVM compile; ``--kernel-cache user`` uses the normal ``~/.drjit`` instead. The
fresh-process test is run both with the user's warm cache (the normal case) and cold.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from isomitsuba.study.peers import PAD_N, make_mesh, marching_cubes_world, sdf_samples
from isomitsuba.study.report import (describe_cache, jit_summary, machine_info, print_times,
                                     render_ms, run_timed_child, table)
from isomitsuba.study.scenes import (BRAIN_TO_WORLD, CAMERA, FILL_DIRECTION, LIGHT, PHONG,
                                     bsdf_dict, scene_dict, transform4f)

REPO = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------ Scene constants -----

# The scene (placement, camera, light, BSDF) and the peers: isomitsuba.study.scenes, .peers
TO_WORLD = BRAIN_TO_WORLD
GRAZING_COS = 0.05
ISO_DEFAULT = "isosurface macrocell (default: b2)"

TARGETS = dict(sdf_speedup=3.5, mesh_ratio=1.5, p99_cells=2e-5, iso_change_ms=10.0,
               fresh_s=1.0)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--res", type=int, default=512, help="image width and height (default 512)")
    p.add_argument("--runs", type=int, default=7, help="timed renders per peer (default 7, >= 5)")
    p.add_argument("--iso", type=float, default=35.0, help="iso-value (default 35)")
    p.add_argument("--out", default=str(REPO / "docs" / "results-core.md"),
                   help="markdown report (default docs/results-core.md)")
    p.add_argument("--kernel-cache", choices=("private", "user"), default="private",
                   help="Dr.Jit kernel cache of the main process: a fresh empty one "
                        "(default) or the user's ~/.drjit")
    p.add_argument("--images", default=None, help="folder to write each peer's image (PNG)")
    p.add_argument("--no-shadows", action="store_true", help="skip the shadows=true rows")
    p.add_argument("--fresh-runs", type=int, default=3,
                   help="fresh-process runs per cache state (default 3)")
    p.add_argument("--time-peer", default=None, help=argparse.SUPPRESS)  # child mode
    p.add_argument("--shadow-runs", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.runs < 5 and args.time_peer is None:
        p.error("--runs must be >= 5")
    return args


# ------------------------------------------------------------------ Machine info --------





# ------------------------------------------------------------------ Scenes --------------













# ------------------------------------------------------------------ Timing helpers ------



def time_peer_child(mi, dr, peers, args) -> int:
    """Child mode: warm up, time ``args.runs`` renders of the one peer built, print JSON."""
    (name, p), = peers.items()
    # A fresh process needs a few renders before its times settle (seen: 31, 23, then
    # 19.5 ms for the same scene): warm up with 5
    for _ in range(5):
        render_ms(mi, dr, p["scene"])
    times = [render_ms(mi, dr, p["scene"])[0] for _ in range(args.runs)]
    shadow_times = []
    if args.shadow_runs:
        shadow_int = mi.load_dict({"type": "isodirect", "shading": "phong", "shadows": True,
                                   **PHONG})
        for _ in range(3):
            render_ms(mi, dr, p["scene"], shadow_int)
        shadow_times = [render_ms(mi, dr, p["scene"], shadow_int)[0]
                        for _ in range(args.shadow_runs)]
    print_times({"peer": name, "times": times, "shadow_times": shadow_times})
    return 0


def time_in_child(name, args, runs, shadows) -> dict:
    """Time one peer in a fresh process (same kernel cache as this one)."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--time-peer", name,
           "--runs", str(runs), "--res", str(args.res), "--iso", str(args.iso),
           "--kernel-cache", "user", "--shadow-runs", str(runs if shadows else 0)]
    return run_timed_child(cmd, repr(name))






# ------------------------------------------------------------------ Fresh process -------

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
    """Spawn ``python -c FRESH_CHILD`` with HOME=home; times from spawn to first image.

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
    code = FRESH_CHILD.format(repo=str(REPO), xml=str(xml),
                              params=params, res=res, iso=iso)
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


# ------------------------------------------------------------------ Formatting ----------



def fmt(x, spec=".1f"):
    if x is None:
        return "n/a"
    if isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return format(x, spec)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


# ------------------------------------------------------------------ Main ----------------

def main(argv=None) -> int:
    args = parse_args(argv)
    user_home = os.environ.get("HOME", str(Path.home()))
    private_cache = None
    if args.kernel_cache == "private":
        private_cache = tempfile.mkdtemp(prefix="bench_core_drjit_")
        os.environ["HOME"] = private_cache      # read by Dr.Jit when it loads (~/.drjit)

    import isomitsuba
    from isomitsuba.preflight import find_llvm
    llvm_before = find_llvm().describe()        # how Dr.Jit will find it, before loading
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    from isomitsuba import reference
    from isomitsuba.data import brainsmall_path
    from isomitsuba.integrators import bridge
    from isomitsuba.volume import read_volume

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    info = machine_info(mi, dr)
    info["llvm"] = llvm_before
    command = " ".join([".venv/bin/python scripts/bench_core.py"]
                       + list(sys.argv[1:] if argv is None else argv))
    res, iso0 = args.res, float(args.iso)
    iso1 = iso0 + 1.0                         # the value switched to in change tests
    out_lines = []

    def say(text=""):
        print(text, flush=True)
        out_lines.append(text)

    say(f"# bench_core: isosurface vs sdfgrid vs marching-cubes mesh ({res}x{res}, 1 spp, iso {iso0:g})")
    say()
    for k, v in info.items():
        say(f"- {k}: {v}")
    say(f"- main-process kernel cache: {'private, empty at start (' + private_cache + '/.drjit)' if private_cache else 'user ~/.drjit'}")
    say()

    volume_path = brainsmall_path()
    volume = read_volume(volume_path).data.astype(np.float32)      # (Z, Y, X)
    bsdf = mi.load_dict(bsdf_dict())
    to_world_f = transform4f(mi, TO_WORLD)
    notes = []

    # ------------------------------------------------------------------ Build peers
    peers = {}          # name -> dict(scene, kind, build_ms, ...)

    def add_peer(name, kind, build, primary=False, **extra):
        if args.time_peer is not None and name != args.time_peer:
            return
        dr.kernel_history()
        t0 = time.perf_counter()
        try:
            scene = build()
            dr.sync_thread()
        except Exception as exc:           # a peer that cannot be built is reported
            msg = f"{name}: could not be built: {type(exc).__name__}: {exc}"
            notes.append(msg)
            say("  " + msg)
            return
        ms = (time.perf_counter() - t0) * 1e3
        peers[name] = dict(scene=scene, kind=kind, build_ms=ms, primary=primary,
                           build_jit=jit_summary(dr, dr.kernel_history()), **extra)
        print(f"  built {name}: {ms:.0f} ms", flush=True)

    def iso_peer(traversal, brick):
        def build():
            d = scene_dict(mi, res)
            d["shape"] = {"type": "isosurface", "filename": volume_path, "iso": iso0,
                          "traversal": traversal, "to_world": to_world_f, "bsdf": bsdf_dict()}
            if brick is not None:
                d["shape"]["brick"] = brick
            return mi.load_dict(d)
        return build

    print("building scenes ...", flush=True)
    add_peer(ISO_DEFAULT, "iso", iso_peer("macrocell", None), primary=True)
    add_peer("isosurface macrocell b4", "iso", iso_peer("macrocell", 4))
    add_peer("isosurface macrocell b8", "iso", iso_peer("macrocell", 8))
    add_peer("isosurface dda", "iso", iso_peer("dda", None))

    def sdf_peer(normals, placement="permuted"):
        """placement: 'permuted' (samples permuted, axis-aligned to_world), 'instance'
        (padded cube in a shapegroup, the rotation in the instance), 'rotated' (padded cube,
        the rotation in the sdfgrid's own to_world) or 'unpadded' (permuted, 128x128x84)."""
        def build():
            d = scene_dict(mi, res)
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
                                     "to_world": to_world_f}
                else:
                    sdf["to_world"] = transform4f(mi, TO_WORLD @ unit)
                    d["sdf"] = sdf
            else:
                a, m = sdf_samples(volume, iso0, padded=placement != "unpadded")
                d["sdf"] = {"type": "sdfgrid", "grid": mi.TensorXf(a[..., None]),
                            "normals": normals, "to_world": transform4f(mi, m),
                            "bsdf": bsdf_dict()}
            return mi.load_dict(d)
        return build

    add_peer("sdfgrid analytic", "sdf", sdf_peer("analytic"), primary=True)
    add_peer("sdfgrid smooth", "sdf", sdf_peer("smooth"))
    add_peer("sdfgrid analytic, instance", "sdf-instance", sdf_peer("analytic", "instance"))

    t0 = time.perf_counter()
    mc_verts, mc_faces, mc_normals = marching_cubes_world(volume, iso0)
    mc_ms = (time.perf_counter() - t0) * 1e3
    print(f"  marching cubes: {mc_ms:.0f} ms, {len(mc_verts)} vertices, {len(mc_faces)} faces",
          flush=True)

    def mesh_peer(with_normals):
        def build():
            d = scene_dict(mi, res)
            d["mesh"] = make_mesh(mi, "mc", mc_verts, mc_faces,
                                  mc_normals if with_normals else None, bsdf)
            return mi.load_dict(d)
        return build

    add_peer("mesh MC, face normals", "mesh", mesh_peer(False), primary=True,
             extract_ms=mc_ms, normals=False)
    add_peer("mesh MC, skimage normals", "mesh", mesh_peer(True), extract_ms=mc_ms,
             normals=True)

    # Diagnostics only (accuracy): why the sdfgrid is padded and permuted
    add_peer("sdfgrid analytic, unpadded 128x128x84 (diagnostic)", "sdf-diag",
             sdf_peer("analytic", "unpadded"))
    add_peer("sdfgrid analytic, rotation in to_world (diagnostic)", "sdf-diag",
             sdf_peer("analytic", "rotated"))

    timed = [n for n, p in peers.items() if p["kind"] != "sdf-diag"]

    if args.time_peer is not None:
        return time_peer_child(mi, dr, peers, args)

    # ------------------------------------------------------------------ First renders
    print("first renders ...", flush=True)
    images = {}
    for name in list(peers):
        p = peers[name]
        dr.kernel_history()
        try:
            ms, img = render_ms(mi, dr, p["scene"])
        except Exception as exc:
            msg = f"{name}: render failed: {type(exc).__name__}: {exc}"
            notes.append(msg)
            say("  " + msg)
            peers.pop(name)
            continue
        p["first_ms"] = ms
        p["first_jit"] = jit_summary(dr, dr.kernel_history())
        images[name] = np.array(img)
        print(f"  {name}: first render {ms:.0f} ms ({describe_cache(p['first_jit'])})", flush=True)
    timed = [n for n in timed if n in peers]
    for name in timed:                              # a second warm-up render each
        render_ms(mi, dr, peers[name]["scene"])

    # ------------------------------------------------------------------ Timed renders
    # Every peer is timed in a fresh child process of its own: in one process, rendering
    # the sdfgrid scenes slowed later renders of the other scenes down (the mesh from 11
    # to 18 ms), so in-process numbers depended on the order. Two rounds of children
    # interleave the peers, so that machine noise spreads over all of them.
    print(f"timed renders (each peer in its own process, 2 rounds) ...", flush=True)
    half = -(-args.runs // 2)
    for name in timed:
        peers[name]["times"] = []
        peers[name]["shadow_times"] = []
    for _ in range(2):
        for name in timed:
            child = time_in_child(name, args, half, shadows=not args.no_shadows and (
                peers[name]["primary"] or name.startswith("isosurface")))
            peers[name]["times"] += child["times"]
            peers[name]["shadow_times"] += child["shadow_times"]
    for name in timed:
        p = peers[name]
        p["median_ms"] = float(np.median(p["times"]))
        p["min_ms"] = float(np.min(p["times"]))

    ref_name = ISO_DEFAULT
    prim_sdf, prim_mesh = "sdfgrid analytic", "mesh MC, face normals"
    t_iso = peers[ref_name]["median_ms"] if ref_name in peers else None

    # ------------------------------------------------------------------ Shadow rows
    shadow_rows = []
    if not args.no_shadows:
        snames = [n for n in timed if peers[n]["shadow_times"]]
        st = {n: peers[n]["shadow_times"] for n in snames}
        s_iso = float(np.median(st[ref_name])) if ref_name in st else None
        for n in snames:
            m = float(np.median(st[n]))
            shadow_rows.append([n, fmt(m), fmt(float(np.min(st[n]))),
                                fmt(m / s_iso, ".2f") if s_iso else "n/a"])

    # ------------------------------------------------------------------ Iso-value changes
    print("iso-value changes ...", flush=True)
    change_seq = [iso1, iso0, iso1, iso0, iso1, iso0]
    changes = {}

    def measure_change(name, apply):
        """apply(v) re-does what the peer needs for iso v; returns its own ms."""
        scene = peers[name]["scene"]
        apply(iso1)                                  # warm-up change and render
        render_ms(mi, dr, scene)
        apply(iso0)
        render_ms(mi, dr, scene)
        dr.kernel_history()
        rebuild, total, normal = [], [], []
        for v in change_seq:
            # A change and its render, then a plain render right after (paired, so that
            # drift in the machine's load cancels in the difference)
            t0 = time.perf_counter()
            apply(v)
            dr.sync_thread()
            t1 = time.perf_counter()
            ms, _ = render_ms(mi, dr, scene)
            rebuild.append((t1 - t0) * 1e3)
            total.append((t1 - t0) * 1e3 + ms)
            normal.append(render_ms(mi, dr, scene)[0])
        hist = jit_summary(dr, dr.kernel_history())
        changes[name] = dict(rebuild_ms=float(np.median(rebuild)),
                             total_ms=float(np.median(total)),
                             normal_ms=float(np.median(normal)),
                             extra_ms=float(np.median(np.subtract(total, normal))), jit=hist)

    for name in [n for n in timed if peers[n]["kind"] == "iso"]:
        surf = bridge.isosurfaces(peers[name]["scene"])[0]
        measure_change(name, surf.set_iso)

    if prim_sdf in peers:
        params = mi.traverse(peers[prim_sdf]["scene"])
        key = [k for k in params.keys() if k.endswith(".grid")][0]

        def sdf_apply(v):
            a, _ = sdf_samples(volume, v)
            params[key] = mi.TensorXf(a[..., None])
            params.update()
        measure_change(prim_sdf, sdf_apply)

    if prim_mesh in peers:
        mparams = mi.traverse(peers[prim_mesh]["scene"])
        vkey = [k for k in mparams.keys() if k.endswith("vertex_positions")][0]
        fkey = [k for k in mparams.keys() if k.endswith(".faces")][0]
        mesh_update_error = []

        def mesh_apply(v):
            verts, faces, _ = marching_cubes_world(volume, v)
            mparams[vkey] = mi.Float(verts.ravel())
            mparams[fkey] = mi.UInt32(faces.ravel())
            mparams.update()
        try:
            measure_change(prim_mesh, mesh_apply)
        except Exception as exc:
            mesh_update_error.append(f"{type(exc).__name__}: {exc}")
            notes.append(f"{prim_mesh}: in-place update failed ({mesh_update_error[0]})")

    # ------------------------------------------------------------------ Accuracy
    print("accuracy: camera rays and float64 reference ...", flush=True)
    ref_scene = peers[ref_name]["scene"]
    sensor = ref_scene.sensors()[0]
    idx = dr.arange(mi.UInt32, res * res)
    pos = mi.Point2f((mi.Float(idx % res) + 0.5) / res, (mi.Float(idx // res) + 0.5) / res)
    rays, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5))
    dr.eval(rays)
    o = np.array(rays.o, dtype=np.float64).T
    d = np.array(rays.d, dtype=np.float64).T
    maxt = np.array(rays.maxt, dtype=np.float64)
    surf0 = bridge.isosurfaces(ref_scene)[0]
    to_grid = np.array(surf0._grid_to_world_s.inverse().matrix, dtype=np.float64)
    t0 = time.perf_counter()
    t_ref = reference.first_hit_world(volume, iso0, o, d, to_grid, tmax=maxt)
    ref_s = time.perf_counter() - t0
    o_g = o @ to_grid[:3, :3].T + to_grid[:3, 3]
    d_g = d @ to_grid[:3, :3].T
    cells_per_t = np.linalg.norm(d_g, axis=1)
    hit_ref = np.isfinite(t_ref)
    print(f"  reference: {ref_s:.1f} s for {len(t_ref)} rays, {hit_ref.sum()} hits", flush=True)

    peer_t = {}
    for name, p in peers.items():
        si = bridge.ray_intersect(p["scene"], rays, bridge.isosurfaces(p["scene"]))
        peer_t[name] = np.array(si.t, dtype=np.float64)

    def compare(ta, tb):
        """Stats of tb against ta (ta the reference)."""
        ha, hb = np.isfinite(ta), np.isfinite(tb)
        dis = np.nonzero(ha != hb)[0]
        both = ha & hb
        err = np.abs(tb[both] - ta[both]) * cells_per_t[both]
        if len(dis):
            t_at = np.where(ha[dis], ta[dis], tb[dis])
            cos = grazing_cos_sel(dis, t_at)
        else:
            cos = np.zeros(0)
        st = dict(hits=int(hb.sum()), dis=len(dis), dis_idx=dis, cos=cos,
                  grazing=int(np.sum(cos < GRAZING_COS)), both=int(both.sum()))
        if both.any():
            st.update(med=float(np.median(err)), rms=float(np.sqrt(np.mean(err ** 2))),
                      p99=float(np.percentile(err, 99)), max=float(err.max()))
        else:
            st.update(med=None, rms=None, p99=None, max=None)
        return st

    def grazing_cos_sel(sel, t):
        p = o_g[sel] + t[:, None] * d_g[sel]
        g = reference.gradient(volume, p)
        dd = d_g[sel]
        return np.abs(np.sum(g * dd, axis=1)) / np.maximum(
            np.linalg.norm(g, axis=1) * np.linalg.norm(dd, axis=1), 1e-300)

    acc = {name: compare(t_ref, t) for name, t in peer_t.items()}
    direct = compare(peer_t[ref_name], peer_t[prim_sdf]) if prim_sdf in peer_t else None

    # ------------------------------------------------------------------ Fresh process
    fresh = {}
    print("fresh processes ...", flush=True)
    temp_homes = [private_cache] if private_cache else []

    def cold_home():
        temp_homes.append(tempfile.mkdtemp(prefix="bench_core_cold_"))
        return temp_homes[-1]
    for label, home_fn in (("warm (user ~/.drjit)", lambda: user_home),
                           ("cold (empty kernel cache)", cold_home)):
        runs = [fresh_process(sys.executable, home_fn(), res, iso0)
                for _ in range(args.fresh_runs)]
        fresh[label] = runs

    # ------------------------------------------------------------------ Images
    if args.images:
        folder = Path(args.images)
        folder.mkdir(parents=True, exist_ok=True)
        for name, img in images.items():
            mi.util.write_bitmap(str(folder / (name.replace(" ", "_").replace(",", "") + ".png")),
                                 mi.TensorXf(img))

    # ================================================================== Report
    say(f"Command: `{command}`")
    say()
    say(f"Scene: BrainSmall ({volume.shape[2]}x{volume.shape[1]}x{volume.shape[0]} nodes, spacing 1), "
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
    say()
    say(f"Marching cubes (skimage {__import__('skimage').__version__}, lewiner, level={iso0:g}): "
        f"{mc_ms:.0f} ms, {len(mc_verts)} vertices, {len(mc_faces)} triangles.")
    say()

    # ---- How the peers are set up
    def img_diff(a, b):
        if a in images and b in images:
            return f"{float(np.max(np.abs(images[a] - images[b]))):.3g}"
        return "n/a"
    say("## Peers")
    say()
    say(f"- **isosurface**: `{{'type': 'isosurface', 'filename': brainsmall.den, 'iso': {iso0:g}, "
        f"'traversal': ..., 'brick': ..., 'to_world': T}}` (method and normals at their defaults), "
        f"T = {TO_WORLD[:3].tolist()} (grid -> world, the placement of scenes/brain.xml).")
    say(f"- **sdfgrid**: `grid` = `iso - volume` (negative in tissue; sdfgrid's normal is its "
        f"gradient, so it faces the air, the lower-value side, like the iso-surface's), padded "
        f"along z from {volume.shape[0]} to {PAD_N} nodes with the air value `iso - 0` on the "
        f"z = {volume.shape[0] - 1} side, i.e. a {PAD_N}^3 cube. Its node i sits at i/{PAD_N - 1} "
        f"of the unit cube. Mitsuba 3.9.1's sdfgrid builds its voxel boxes from to_world(min) and "
        f"to_world(max) only and warns that to_world must not rotate; T rotates (a signed axis "
        f"permutation), so the samples are permuted instead (x' = {PAD_N - 1} - z, y' = x, "
        f"z' = {volume.shape[1] - 1} - y) and the sdfgrid's to_world is a scale by {PAD_N - 1} cells "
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
        f"{img_diff('mesh MC, face normals', 'mesh MC, skimage normals')}) and sdfgrid's "
        f"`normals` option changes only the work done, not the image (analytic vs smooth: "
        f"{img_diff('sdfgrid analytic', 'sdfgrid smooth')}). The ratios below use the cheaper "
        f"of each pair: sdfgrid analytic and the mesh with face normals.")
    say()

    # ---- Frame times
    say(f"## Frame time (shadows=false), median of {2 * half}")
    say()
    rows = []
    for name in timed:
        p = peers[name]
        fj = p["first_jit"]
        build = f"{p['build_ms']:.0f}"
        if "extract_ms" in p:
            build = f"{p['extract_ms']:.0f} MC + {p['build_ms']:.0f} scene"
        rows.append([name, fmt(p["median_ms"]), fmt(p["min_ms"]),
                     fmt(p["median_ms"] / t_iso, ".2f") if t_iso else "n/a",
                     fmt(p["first_ms"], ".0f"), fmt(fj["codegen_ms"], ".1f"),
                     fmt(fj["backend_ms"], ".1f"), describe_cache(fj), build])
    say(table(["peer", "frame ms (median)", "min ms", "x isosurface", "first render ms",
               "first: codegen ms", "first: LLVM backend ms", "first: kernels", "build ms"],
              rows))
    say()
    say(f"- first-render columns come from `dr.kernel_history()` over that render (JIT kernels "
        f"only; 'compiled' = not in any cache, 'disk' = loaded from the on-disk cache, 'memory' = "
        f"already compiled in this process). Scenes whose traced code is identical share a kernel: "
        f"the sdfgrid and mesh scenes all run one render kernel (Embree is called from it), so only "
        f"the first of them compiles it; the film kernel is shared by all. The timing "
        f"children load every kernel from the on-disk cache the first renders filled.")
    if t_iso and prim_sdf in peers and prim_mesh in peers:
        say(f"- ratio sdfgrid/isosurface = {peers[prim_sdf]['median_ms'] / t_iso:.2f} "
            f"({prim_sdf}); mesh/isosurface = {peers[prim_mesh]['median_ms'] / t_iso:.2f} "
            f"({prim_mesh}); with skimage normals: "
            f"{peers['mesh MC, skimage normals']['median_ms'] / t_iso:.2f}" if
            "mesh MC, skimage normals" in peers else "")
    say()

    if shadow_rows:
        say(f"## Frame time with shadows=true (same child processes, `mi.render(scene, integrator=...)`), median of {2 * half}")
        say()
        say(table(["peer", "frame ms (median)", "min ms", "x isosurface"], shadow_rows))
        say()

    # ---- Iso-value change
    say("## Iso-value change (" + f"{iso0:g} <-> {iso1:g}, median of {len(change_seq)} changes)")
    say()
    say("Each change is timed as redo + the next render, followed by a plain render of the same "
        "scene; the change cost is the median of the paired differences. 'kernels compiled' "
        "counts JIT kernels launched during the changes and their renders that were in no cache.")
    say()
    what = {"iso": "set_iso (opaque scalar)",
            "sdf": "rebuild grid tensor (iso - volume, pad, permute) + params.update()",
            "mesh": "marching cubes + vertex/face upload + params.update()"}
    rows = []
    for name, c in changes.items():
        rows.append([name, what[peers[name]["kind"]], fmt(c["rebuild_ms"], ".2f"),
                     fmt(c["total_ms"]), fmt(c["normal_ms"]), fmt(c["extra_ms"], ".2f"),
                     f"{c['jit']['compiled']} of {c['jit']['kernels']}"])
    say(table(["peer", "what is redone", "redo ms", "redo + render ms", "normal render ms",
               "change cost ms (median of paired redo+render - normal)", "kernels compiled"], rows))
    say()

    # ---- Accuracy
    say(f"## Accuracy against the float64 reference ({len(t_ref)} pixel-centre rays, all pixels; "
        f"reference took {ref_s:.1f} s; {int(hit_ref.sum())} reference hits)")
    say()
    rows = []
    for name, a in acc.items():
        rows.append([name, a["hits"], f"{a['dis']} ({100 * a['dis'] / len(t_ref):.3f}%)",
                     a["grazing"], fmt(a["med"], ".2e"), fmt(a["rms"], ".2e"),
                     fmt(a["p99"], ".2e"), fmt(a["max"], ".2e")])
    say(table(["peer", "hits", "hit/miss disagreements", f"of which grazing (|cos|<{GRAZING_COS})",
               "depth err median (cells)", "RMS", "p99", "max"], rows))
    say()
    if direct is not None:
        say(f"{ISO_DEFAULT} vs sdfgrid analytic directly: {direct['dis']} hit/miss disagreements "
            f"({100 * direct['dis'] / len(t_ref):.3f}%, {direct['grazing']} grazing), depth "
            f"difference median {fmt(direct['med'], '.2e')} / RMS {fmt(direct['rms'], '.2e')} / "
            f"p99 {fmt(direct['p99'], '.2e')} / max {fmt(direct['max'], '.2e')} cells over "
            f"{direct['both']} common hits.")
        say()
    a0 = acc.get(ref_name)
    if a0 and a0["dis"]:
        say(f"{ref_name} disagreements (first 10): pixel (x, y), reference t, peer t, |cos|:")
        for i, c in list(zip(a0["dis_idx"], a0["cos"]))[:10]:
            say(f"    ({i % res}, {i // res})  {t_ref[i]:.9g}  {peer_t[ref_name][i]:.9g}  {c:.4f}")
        say()

    if a0 and a0["both"]:
        both = np.isfinite(t_ref) & np.isfinite(peer_t[ref_name])
        err = np.where(both, np.abs(peer_t[ref_name] - t_ref) * cells_per_t, -1.0)
        worst = np.argsort(err)[::-1][:5]
        cos = grazing_cos_sel(worst, t_ref[worst])
        say(f"{ref_name}: largest depth errors: pixel (x, y), error (cells), |cos| ray/gradient "
            f"at the reference hit; rays over 1e-4 cells: {int(np.sum(err > 1e-4))}")
        for i, c in zip(worst, cos):
            say(f"    ({i % res}, {i // res})  {err[i]:.3e}  {c:.4f}")
        signed = ((peer_t[ref_name] - t_ref) * cells_per_t)[both]
        say(f"{ref_name}: signed depth error (peer - reference) mean {signed.mean():.2e} cells, "
            f"{100 * np.mean(signed > 0):.1f} % of hits late, {100 * np.mean(signed < 0):.1f} % early")
        say()

    # ---- Fresh process
    import re
    xml_text = (REPO / "scenes" / "brain.xml").read_text() if (REPO / "scenes" / "brain.xml").exists() else ""
    m = re.search(r'<default\s+name="brick"\s+value="([^"]*)"', xml_text)
    brain_brick = f', default brick "{m.group(1)}"' if m else ""
    say("## First frame of a fresh process (isosurface, `python -c`: import, load, render once)")
    say()
    rows = []
    fresh_best = {}
    for label, runs in fresh.items():
        for k, r in enumerate(runs):
            if "error" in r:
                rows.append([label, k + 1, "error: " + r["error"], "", "", "", "", ""])
                continue
            rows.append([label, k + 1, fmt(r["total_s"], ".3f"), fmt(r["interp_s"], ".3f"),
                         fmt(r["import_s"], ".3f"), fmt(r["load_s"], ".3f"),
                         fmt(r["render_s"], ".3f"), r["source"]])
        ok = [r["total_s"] for r in runs if "error" not in r]
        fresh_best[label] = float(np.median(ok)) if ok else None
    say(table(["kernel cache", "run", "start -> image s", "interpreter s", "import s", "load s",
               "render s", "scene"], rows))
    say()
    say("- start -> image: from just before the parent spawns the process to the child's "
        "`dr.sync_thread()` after the first render (interpreter start-up included, exit not). "
        "'cold' points HOME at an empty folder, so Dr.Jit's ~/.drjit kernel cache is empty; "
        "'warm' is the normal case. scenes/brain.xml was loaded with "
        + (", ".join(f"{k}={v}" for k, v in
           next((r["params"] for rs in fresh.values() for r in rs if "params" in r), {}).items())
           or "no parameters")
        + "; everything else is the file's own (its camera, its lights, which include a weak "
        "directional fill, and its brick setting" + brain_brick + "), so its render is not the "
        "main scenes' render.")
    say()

    # ---- Targets
    say("## Targets")
    say()
    tlines = []
    if t_iso and prim_sdf in peers:
        r = peers[prim_sdf]["median_ms"] / t_iso
        tlines.append(f"{verdict(r >= TARGETS['sdf_speedup'])}  isosurface >= {TARGETS['sdf_speedup']}x "
                      f"faster than sdfgrid: {r:.2f}x ({prim_sdf} {peers[prim_sdf]['median_ms']:.1f} ms "
                      f"vs {t_iso:.1f} ms)")
    if t_iso and prim_mesh in peers:
        r = t_iso / peers[prim_mesh]["median_ms"]
        tlines.append(f"{verdict(r <= TARGETS['mesh_ratio'])}  isosurface within {TARGETS['mesh_ratio']}x "
                      f"of the marching-cubes mesh: isosurface/mesh = {r:.2f} "
                      f"({t_iso:.1f} ms vs {peers[prim_mesh]['median_ms']:.1f} ms, {prim_mesh})")
    if a0:
        ng = a0["dis"] - a0["grazing"]
        tlines.append(f"{verdict(a0['p99'] is not None and a0['p99'] <= TARGETS['p99_cells'])}  "
                      f"p99 depth error <= {TARGETS['p99_cells']:g} cells: {fmt(a0['p99'], '.2e')}")
        tlines.append(f"{verdict(ng == 0)}  no hit/miss disagreement except grazing: "
                      f"{a0['dis']} disagreements, {a0['grazing']} grazing, {ng} not grazing")
    if ref_name in changes:
        c = changes[ref_name]
        tlines.append(f"{verdict(c['extra_ms'] < TARGETS['iso_change_ms'] and c['jit']['compiled'] == 0)}  "
                      f"iso-value change < {TARGETS['iso_change_ms']:g} ms: {c['extra_ms']:.2f} ms "
                      f"(set_iso {c['rebuild_ms']:.3f} ms), {c['jit']['compiled']} kernels compiled")
    for label, best in fresh_best.items():
        if best is not None:
            tlines.append(f"{verdict(best < TARGETS['fresh_s'])}  first frame of a fresh process "
                          f"< {TARGETS['fresh_s']:g} s, {label}: {best:.3f} s (median of "
                          f"{len(fresh[label])})")
    for line in tlines:
        say(line)
    say()

    say(f"## Raw timed renders, shadows=false (ms, in order; rounds interleaved over the peers, "
        f"each timed render right after an untimed one of the same peer)")
    say()
    for name in timed:
        say(f"    {name:28s} " + " ".join(f"{t:6.1f}" for t in peers[name]["times"]))
    say()

    if notes:
        say("## Notes from the run")
        say()
        for n in notes:
            say(f"- {n}")
        say()

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(out_lines) + "\n")
    print(f"wrote {args.out}")
    for folder in temp_homes:                   # the private and cold kernel caches
        shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
