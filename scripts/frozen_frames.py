#!/usr/bin/env python
"""Frame times traced and frozen, for the iso-surface and for the marching-cubes mesh.

    .venv/bin/python scripts/frozen_frames.py [--rounds 3] [--runs 15] [--res 512] [--isa native]

The core benchmark's scene (BrainSmall, iso 35, README view, 1 spp, ``isodirect``
Phong, shadows off) with the default ``isosurface`` and with the mesh (``mesh MC, face
normals``), each in a child process of its own per round and mode:

- ``traced``: every frame re-traced, as both render by default;
- ``frozen``: the iso-surface with ``isodirect``'s opt-in ``freeze`` true (its frames
  replayed, :mod:`isomitsuba.integrators.frozen`), the mesh through
  ``dr.freeze(mi.render)`` written by hand (``isodirect`` never freezes a scene with a
  native shape), as a Mitsuba user may do.

Each child renders ``--runs`` frames after 5 warm-up ones (the first frames record),
changing the seed every frame, and reports the median wall-clock frame, the median
kernel execution time (``dr.kernel_history``) and how often Dr.Jit recorded. The
benchmarks (``bench_core.py``, ``bench_views.py``) time the defaults, both traced.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="children per peer and mode")
    p.add_argument("--runs", type=int, default=15, help="timed frames per child")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--isa", default="native", choices=("native", "avx2"))
    p.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.rounds < 1 or args.runs < 1:
        p.error("--rounds and --runs must be >= 1")
    return args


def child(args) -> int:
    """One peer, one mode: print a JSON line of the frame times."""
    import time

    import numpy as np

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.study import bench
    from isomitsuba.study.report import log_to_stderr
    log_to_stderr(mi)
    peer, mode = args.child
    b = bench.Bench(mi, dr, args.res, 35.0, lambda line: None)
    name = bench.ISO_DEFAULT if peer == "isosurface" else bench.PRIMARY_MESH
    bench.build_peers(b, [name], [])
    scene = b.scenes[name]
    if peer == "isosurface":
        scene.integrator().freeze = mode == "frozen"
    render = dr.freeze(lambda s, seed: mi.render(s, seed=seed)) \
        if peer == "mesh" and mode == "frozen" else \
        (lambda s, seed: mi.render(s, seed=seed))
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    frames, kernels = [], []
    for i in range(5 + args.runs):
        dr.kernel_history()
        t0 = time.perf_counter()
        img = render(scene, mi.UInt32(i))     # a Dr.Jit seed: no re-recording per seed
        dr.eval(img)
        dr.sync_thread()
        ms = (time.perf_counter() - t0) * 1e3
        ks = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
        if i >= 5:
            frames.append(ms)
            kernels.append(sum(k["execution_time"] for k in ks))
    integrator_fn = scene.integrator().__dict__.get("_frozen_fn")
    recorded = (render.n_recordings if hasattr(render, "n_recordings") else
                integrator_fn.n_recordings if integrator_fn is not None else 0)
    print(json.dumps({"frame_ms": float(np.median(frames)),
                      "kernel_ms": float(np.median(kernels)), "recordings": recorded,
                      "refused": list(scene.integrator().__dict__.get(
                          "_frozen_refused", {}).values())}))
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.child:
        return child(args)
    import numpy as np

    from isomitsuba import isa
    from isomitsuba.study.report import cpu_isa, cpu_model
    rows = {}
    for rnd in range(args.rounds):
        for peer in ("isosurface", "mesh"):
            for mode in (("traced", "frozen") if rnd % 2 == 0 else ("frozen", "traced")):
                env = isa.child_env(args.isa)
                env.pop("ISOMITSUBA_FREEZE", None)
                cmd = [sys.executable, str(Path(__file__).resolve()), "--child", peer, mode,
                       "--runs", str(args.runs), "--res", str(args.res)]
                p = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if p.returncode:
                    raise SystemExit(f"{peer} {mode}: the child failed:\n{p.stderr[-3000:]}")
                got = json.loads(p.stdout.strip().splitlines()[-1])
                rows.setdefault((peer, mode), []).append(got)
                print(f"  round {rnd + 1} {peer:10s} {mode:6s}: frame {got['frame_ms']:.2f} ms, "
                      f"kernels {got['kernel_ms']:.2f} ms, recordings {got['recordings']}",
                      file=sys.stderr, flush=True)
    print(f"cpu: {cpu_model()}, {cpu_isa()}, {os.cpu_count()} CPUs; --isa {args.isa}; "
          f"load average {os.getloadavg()[0]:.2f}; {args.res}^2, {args.rounds} round(s) of "
          f"{args.runs} frames")
    print("| peer | mode | frame ms (median of round medians) | kernels ms | recordings |")
    print("|---|---|---|---|---|")
    med = {}
    for (peer, mode), got in rows.items():
        med[peer, mode] = float(np.median([g["frame_ms"] for g in got]))
        refused = sorted({r for g in got for r in g["refused"]})
        per_round = ", ".join("%.2f" % g["frame_ms"] for g in got)
        counts = ", ".join(str(g["recordings"]) for g in got)
        note = f" (refused: {'; '.join(refused)})" if refused else ""
        kernel = np.median([g["kernel_ms"] for g in got])
        print(f"| {peer} | {mode} | {med[peer, mode]:.2f} ({per_round}) | {kernel:.2f} | "
              f"{counts}{note} |")
    print(f"\niso / mesh: both traced (the defaults) "
          f"{med['isosurface', 'traced'] / med['mesh', 'traced']:.2f}; iso frozen, mesh "
          f"traced {med['isosurface', 'frozen'] / med['mesh', 'traced']:.2f}; both frozen "
          f"{med['isosurface', 'frozen'] / med['mesh', 'frozen']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
