#!/usr/bin/env python
"""Scale benchmark: the ``isosurface`` shape at users' volume sizes and sample types,
against Mitsuba's ``sdfgrid`` and marching cubes + mesh.

One command::

    .venv/bin/python scripts/bench_scale.py [--sizes 128,256,384,512] \
        [--dtypes uint8,uint16,float32] [--res 512] [--runs 5] [--out docs/results-scale.md]

For every N^3 and sample type, a gyroid clipped to a ball (structured, not noise: a
surface through the whole ball) is written to a ``.npy`` file; each peer then runs in
its own fresh process (so that its peak RSS is its own), 512^2 frames, 1 spp, the
``isodirect`` Phong integrator, one camera looking at the ball:

- ``isosurface``: the shape loads the file (``filename=``); "load + build" is the shape
  construction (read, device buffer, min-max bricks, distances).
- ``sdfgrid``: ``iso - volume`` as float32 (node-centred on the unit cube, scaled to the
  grid); "load + build" is the read, the field and the scene load.
- ``mesh``: scikit-image marching cubes (its time apart), then ``mi.Mesh`` + Embree.

Columns: load + build, first frame (compile included), frame (median of ``--runs``
after the first), iso change: the rebuild (``set_iso``; sdfgrid: a new field and a
parameter update; mesh: marching cubes and a new scene) and the frame after it (a
recompile shows there), peak RSS of the process (VmHWM) and RSS before the load. The header prints the CPU
model, its ISA (AVX-512 / AVX2 / other, from the CPU flags) and the SIMD width Dr.Jit's
LLVM backend compiles for. On a machine that other work loads, the times scatter: the
header prints the load average at start and end.

Conventions: volume tensors (Z, Y, X), points (X, Y, Z); grid space puts node (i, j, k)
at (i, j, k); the world is the grid scaled by 2 / (N - 1) and centred, so every N frames
the same ball.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from isomitsuba.study.fields import gyroid_ball

REPO = Path(__file__).resolve().parent.parent
ISO = 100.5                     # the gyroid's zero level (samples quantised to 0 .. 200)
PEERS = ("isosurface", "sdfgrid", "mesh")


CHILD = r"""
import json, sys, time
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
import mitsuba as mi, drjit as dr

def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))

peer, path, iso, res, runs = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
rss_before = status("VmRSS")
t = time.perf_counter()
n = None
look = mi.ScalarTransform4f().look_at(origin=[2.2, -3.0, 1.6], target=[0, 0, 0], up=[0, 0, 1])
scene = {"type": "scene",
         "integrator": {"type": "isodirect", "shading": "phong"},
         "sensor": {"type": "perspective", "fov": 30, "to_world": look,
                    "sampler": {"type": "independent", "sample_count": 1},
                    "film": {"type": "hdrfilm", "width": res, "height": res,
                             "rfilter": {"type": "box"}}},
         "light": {"type": "point", "position": [-2.0, -3.0, 3.0],
                   "intensity": {"type": "rgb", "value": 30.0}}}
bsdf = {"type": "diffuse"}
extra = {}
if peer == "isosurface":
    shape = {"type": "isosurface", "filename": path, "iso": iso, "bsdf": bsdf}
    head = np.load(path, mmap_mode="r")
    n = head.shape[0]
    del head
    s = 2.0 / (n - 1)
    shape["to_world"] = mi.ScalarTransform4f().translate([-1, -1, -1]).scale(s)
    scene["shape"] = shape
    sc = mi.load_dict(scene)
    iso_shape = [x for x in sc.shapes() if hasattr(x, "isosurface")][0].isosurface
    def change(v):
        iso_shape.set_iso(v)
else:
    vol = np.load(path)
    n = vol.shape[0]
    if peer == "sdfgrid":
        field = (iso - vol.astype(np.float32)).astype(np.float32)
        del vol
        # sdfgrid: node-centred on the unit cube, tensor (Z, Y, X) as here
        shape = {"type": "sdfgrid", "grid": mi.TensorXf(field[..., None]), "bsdf": bsdf,
                 "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2.0)}
        scene["shape"] = shape
        sc = mi.load_dict(scene)
        params = mi.traverse(sc)
        key = "shape.grid"
        def change(v):
            vol2 = np.load(path)
            params[key] = mi.TensorXf((v - vol2.astype(np.float32))[..., None])
            params.update()
    else:
        from skimage.measure import marching_cubes
        t_mc = time.perf_counter()
        verts, faces, normals, _ = marching_cubes(vol, level=iso)
        extra["mc_s"] = time.perf_counter() - t_mc
        s = 2.0 / (n - 1)
        def mesh_of(verts, faces, normals):
            from isomitsuba.study.peers import make_mesh
            w = (verts[:, ::-1] * s - 1).astype(np.float32)
            return make_mesh(mi, "mc", w, faces.astype(np.uint32),
                             normals[:, ::-1].astype(np.float32), mi.load_dict(bsdf))
        scene["shape"] = mesh_of(verts, faces, normals)
        sc = mi.load_dict(scene)
        del vol
        def change(v):
            vol2 = np.load(path)
            out = marching_cubes(vol2, level=v)
            # a new scene: Mitsuba 3.9.1 cannot swap a mesh's topology in place
            scene["shape"] = mesh_of(out[0], out[1], out[2])
            globals()["sc"] = mi.load_dict(scene)
dr.eval(); dr.sync_thread()
load = time.perf_counter() - t

def frame():
    t = time.perf_counter()
    img = mi.render(sc, spp=1, seed=0)
    dr.eval(img); dr.sync_thread()
    return time.perf_counter() - t, img

first, img = frame()
times = sorted(frame()[0] for _ in range(runs))
med = times[len(times) // 2]
t = time.perf_counter()
change(iso - 20.0)
rebuild = time.perf_counter() - t
after = frame()[0]
cover = float(np.mean(np.array(img)[..., 0] > 0))
print("TIMES " + json.dumps({"load_s": load, "first_s": first, "frame_s": med,
                             "rebuild_s": rebuild, "after_s": after, "peak_rss": status("VmHWM"),
                             "rss_before": rss_before, "coverage": cover, **extra}))
"""


def machine(dr) -> dict:
    """CPU model, ISA and SIMD width of this machine and Dr.Jit's LLVM backend."""
    from isomitsuba.study.report import cpu_isa, cpu_model, simd_width
    width, source = simd_width(dr)
    return {"cpu": cpu_model(), "isa": cpu_isa(), "simd_width": width, "simd_source": source,
            "threads": dr.thread_count(), "load": os.getloadavg()}


def run_child(peer, path, args) -> dict:
    cmd = [sys.executable, "-c", CHILD, peer, str(path), str(ISO), str(args.res),
           str(args.runs)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
    for line in proc.stdout.splitlines():
        if line.startswith("TIMES "):
            return json.loads(line[6:])
    return {"error": (proc.stderr.strip().splitlines() or ["no output"])[-1][:160]}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="128,256,384,512",
                   help="N of the N^3 volumes, comma-separated (default: %(default)s)")
    p.add_argument("--dtypes", default="uint8,uint16,float32",
                   help="sample types, comma-separated (default: %(default)s)")
    p.add_argument("--peers", default=",".join(PEERS),
                   help="peers, comma-separated (default: %(default)s)")
    p.add_argument("--res", type=int, default=512, help="frame edge (default: 512)")
    p.add_argument("--runs", type=int, default=5, help="timed frames (default: 5)")
    p.add_argument("--timeout", type=int, default=900, help="seconds per child")
    p.add_argument("--out", default=None, help="write the table to this markdown file")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    from isomitsuba.study.report import table
    info = machine(dr)
    lines = [f"CPU {info['cpu']}, ISA {info['isa']}, Dr.Jit LLVM SIMD width "
             f"{info['simd_width']} lanes ({info['simd_source']}), {info['threads']} threads; "
             f"load average at start {', '.join(f'{x:.2f}' for x in info['load'])}"]
    print(lines[0], flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(s) for s in args.sizes.split(",")):
            for dtype in args.dtypes.split(","):
                path = Path(tmp) / f"gyroid_{n}_{dtype}.npy"
                np.save(path, gyroid_ball(n, dtype))
                for peer in args.peers.split(","):
                    r = run_child(peer, path, args)
                    if "error" in r:
                        row = [f"{n}^3", dtype, peer, "failed: " + r["error"]] + [""] * 7
                    else:
                        row = [f"{n}^3", dtype, peer, f"{r['load_s']:.2f}",
                               f"{r.get('mc_s', float('nan')):.2f}" if "mc_s" in r else "",
                               f"{r['first_s']:.2f}", f"{r['frame_s'] * 1e3:.1f}",
                               f"{r['rebuild_s'] * 1e3:.0f}",
                               f"{r['after_s'] * 1e3:.0f}",
                               f"{r['peak_rss'] / 2**30:.2f}",
                               f"{r['rss_before'] / 2**30:.2f}"]
                    rows.append(row)
                    print(" | ".join(row), flush=True)
                path.unlink()
    lines.append(f"load average at end {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    text = "\n".join(lines) + "\n\n" + table(
        ["volume", "type", "peer", "load + build (s)", "MC (s)", "first frame (s)",
         "frame (ms)", "iso change: rebuild (ms)", "frame after it (ms)", "peak RSS (GiB)",
         "RSS before (GiB)"], rows)
    print(lines[-1])
    if args.out:
        Path(args.out).write_text("# Scale benchmark (`scripts/bench_scale.py`)\n\n"
                                  + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
