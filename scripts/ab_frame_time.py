"""Frame time of two git revisions, interleaved: did a change make rendering slower?

    .venv/bin/python scripts/ab_frame_time.py --rev A --rev B [--rounds 6] [--isa avx2]

Each revision is exported (``git archive``) and rendered in fresh child processes:
BrainSmall at iso 35, 512^2, 1 spp, ``isodirect`` Phong without shadows, the camera and
placement of ``scripts/bench_core.py``, for the ``macrocell`` and ``dda`` traversals;
per child 5 warm-up renders, then 9 timed ones. Rounds alternate which revision goes
first. Printed per revision and traversal: wall-clock ms per frame (min, median) and
the process CPU time per frame (user + system, all Dr.Jit threads): on a machine shared
with other jobs the wall clock carries their load, the CPU time much less of it. The
scene is defined here, not imported, so that it renders alike on any revision.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from isomitsuba.isa import ISAS, child_env
from isomitsuba.study.report import export_revision

REPO = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, resource, sys, time
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
import drjit as dr
import mitsuba as mi
from isomitsuba.data import brainsmall_path
if sys.argv[2] != "native":     # the target set here, not by the revision's code
    import ctypes, os
    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    dr.has_backend(dr.JitBackend.LLVM)
    f = lib._Z19jit_llvm_set_targetPKcS0_j
    f.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    f(*[x.encode() if isinstance(x, str) else x for x in json.loads(sys.argv[3])])
S = 0.015748
M = np.array([[0, 0, -S, 41.5 * S], [S, 0, 0, -63.5 * S], [0, -S, 0, 63.5 * S],
              [0, 0, 0, 1.0]], np.float32)
scene = mi.load_dict({"type": "scene",
    "integrator": {"type": "isodirect", "shading": "phong", "shadows": False,
                   "ambient": 0.1, "specular": 0.3, "exponent": 32.0},
    "sensor": {"type": "perspective", "fov": 24.0, "to_world": mi.ScalarTransform4f().look_at(
                   origin=[1.6, -4.0, 1.2], target=[0.1, -0.1, 0.1], up=[0, 0, 1]),
               "sampler": {"type": "independent", "sample_count": 1},
               "film": {"type": "hdrfilm", "width": 512, "height": 512,
                        "rfilter": {"type": "box"}}},
    "light": {"type": "point", "position": [-2.0, -3.0, 3.0],
              "intensity": {"type": "rgb", "value": 30.0}},
    "shape": {"type": "isosurface", "filename": brainsmall_path(), "iso": 35.0,
              "traversal": sys.argv[1], "to_world": mi.ScalarTransform4f(M),
              "bsdf": {"type": "diffuse"}}})
def cpu():
    u = resource.getrusage(resource.RUSAGE_SELF)
    return (u.ru_utime + u.ru_stime) * 1e3
def render():
    t0 = time.perf_counter(); img = mi.render(scene); dr.eval(img); dr.sync_thread()
    return (time.perf_counter() - t0) * 1e3
for _ in range(5):
    render()
c0 = cpu()
wall = [render() for _ in range(9)]
print(json.dumps({"wall": wall, "cpu": (cpu() - c0) / 9}))
'''


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", action="append", required=True, help="a git revision (twice)")
    ap.add_argument("--rounds", type=int, default=6, help="rounds (default 6)")
    ap.add_argument("--isa", choices=("native", "avx2"), default="native",
                    help="Dr.Jit's kernel target in both revisions' children, set by this "
                         "script (isomitsuba.isa.ISAS), not by the revision (default native)")
    args = ap.parse_args(argv)
    if len(args.rev) != 2:
        ap.error("give --rev twice: the two revisions to compare")
    with tempfile.TemporaryDirectory(prefix="isomitsuba-ab-") as tmp:
        trees = {}
        for i, rev in enumerate(args.rev):
            trees[rev] = Path(tmp) / f"rev{i}"
            trees[rev].mkdir()
            export_revision(REPO, rev, trees[rev])
        target = json.dumps(list(ISAS[args.isa])) if args.isa != "native" else "[]"
        out = {(rev, tr): {"wall": [], "cpu": []} for rev in args.rev
               for tr in ("macrocell", "dda")}
        for rnd in range(args.rounds):
            order = args.rev if rnd % 2 == 0 else args.rev[::-1]
            for tr in ("macrocell", "dda"):
                for rev in order:
                    p = subprocess.run([sys.executable, "-c", CHILD, tr, args.isa, target],
                                       capture_output=True,
                                       text=True, cwd=trees[rev],
                                       env=child_env(args.isa, dict(
                                           os.environ, PYTHONPATH=str(trees[rev]))))
                    if p.returncode:
                        raise SystemExit(f"{rev} {tr}: the child failed:\n{p.stderr[-2000:]}")
                    r = json.loads(p.stdout.strip().splitlines()[-1])
                    out[rev, tr]["wall"] += r["wall"]
                    out[rev, tr]["cpu"].append(r["cpu"])
    print("load average at the end: %.2f %.2f %.2f" % os.getloadavg(),
          f"on {os.cpu_count()} CPUs; Dr.Jit kernels: {args.isa}")
    for (rev, tr), v in out.items():
        print(f"{tr:9s} {rev:12s} wall ms: min {min(v['wall']):7.1f} median "
              f"{statistics.median(v['wall']):7.1f} | CPU ms per frame: median "
              f"{statistics.median(v['cpu']):7.1f} (min {min(v['cpu']):.1f}, max "
              f"{max(v['cpu']):.1f}, {len(v['cpu'])} children)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
