#!/usr/bin/env python
"""Core benchmark: the ``isosurface`` shape against Mitsuba's own routes to the same surface.

One command::

    .venv/bin/python scripts/bench_core.py [--res 512] [--runs 7] [--iso 35]
        [--peer NAME ...] [--fresh-runs 3] [--no-shadows] [--images DIR] [--out FILE]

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
- Grid space: node (i, j, k) at (i, j, k). World = ``study.scenes.BRAIN_TO_WORLD`` @ grid, the placement of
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

The measuring, the results (ratios, verdicts against the targets) and the report are
:mod:`isomitsuba.study.bench` (``measure`` -> ``results`` -> ``report``); this script
parses the options, sets up the kernel cache, times each peer in a child process of its
own, prints the report on stdout (progress and Mitsuba's log on stderr) and writes it.
``--peer`` (repeated) limits the run to some peers, ``--fresh-runs 0`` leaves out the
fresh processes: a quick check of the whole chain (``tests/test_bench_core.py``).

By default the main process starts with an empty private Dr.Jit kernel cache (``HOME``
pointed at a temporary folder before Dr.Jit loads), so that "first render" includes the
real LLVM compile; ``--kernel-cache user`` uses the normal ``~/.drjit`` instead. The
fresh-process test is run both with the user's warm cache (the normal case) and cold.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path

from isomitsuba.study import bench
from isomitsuba.study.report import (log_to_stderr, machine_info, print_times,
                                     run_timed_child)

REPO = Path(__file__).resolve().parent.parent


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
                   help="fresh-process runs per cache state (default 3; 0: none)")
    p.add_argument("--peer", action="append", dest="peers", default=None, metavar="NAME",
                   help="measure only this peer (repeat for several; default all; "
                        f"{bench.ISO_DEFAULT!r} is always measured): "
                        + "; ".join(bench.PEERS))
    p.add_argument("--isa", choices=("native", "avx2"), default=None,
                   help="compile Dr.Jit's kernels for this ISA and cap Embree at it "
                        "(isomitsuba.isa.reexec; the children inherit both; default: as set)")
    p.add_argument("--time-peer", default=None, help=argparse.SUPPRESS)  # child mode
    p.add_argument("--shadow-runs", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.runs < 5 and args.time_peer is None:
        p.error("--runs must be >= 5")
    if args.fresh_runs < 0:
        p.error("--fresh-runs must be >= 0")
    if args.peers is not None:
        unknown = [n for n in args.peers if n not in bench.PEERS]
        if unknown:
            p.error(f"--peer: unknown {unknown}; the peers are: {'; '.join(bench.PEERS)}")
        args.peers = [bench.ISO_DEFAULT] + args.peers
    return args


def say(text=""):
    """A progress line, on stderr (the report goes to stdout and --out)."""
    print(text, file=sys.stderr, flush=True)


def time_peer_child(mi, dr, args) -> int:
    """Child mode: build the one peer, warm up, time ``args.runs`` renders (and
    ``args.shadow_runs`` with shadows), report them to the parent."""
    scenes = bench.Bench(mi, dr, args.res, args.iso, say)
    built = bench.build_peers(scenes, [args.time_peer], [])
    if not built:
        return 1
    # A fresh process needs a few renders before its times settle (seen: 31, 23, then
    # 19.5 ms for the same scene): warm up with 5
    got = bench.in_process_runner(scenes, warmup=5)(args.time_peer, args.runs, args.shadow_runs)
    print_times({"peer": args.time_peer, **got})
    return 0


def child_runner(args):
    """Frame-time runner: each call times one peer in a fresh process (this script in
    child mode, the user's kernel cache, which the first renders filled)."""
    def run(name, runs, shadow_runs):
        cmd = [sys.executable, str(Path(__file__).resolve()), "--time-peer", name,
               "--runs", str(runs), "--res", str(args.res), "--iso", str(args.iso),
               "--kernel-cache", "user", "--shadow-runs", str(shadow_runs)]
        return run_timed_child(cmd, repr(name))
    return run


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.isa:
        # Dr.Jit's kernels and Embree (isomitsuba.isa), before Dr.Jit's backend starts:
        # this process re-started under the proxy's environment (children inherit it)
        from isomitsuba.isa import reexec
        if argv is None:
            reexec(args.isa)
        else:                                   # called in-process: Dr.Jit's kernels only
            os.environ["ISOMITSUBA_LLVM_ISA"] = args.isa
    # The timing children inherit HOME, so they share this process's kernel cache; the
    # fresh-process runs name theirs (the user's, or an empty one)
    user_home = os.environ.get("HOME", str(Path.home()))
    private_cache = None
    if args.kernel_cache == "private" and args.time_peer is None:
        private_cache = tempfile.mkdtemp(prefix="bench_core_drjit_")
        os.environ["HOME"] = private_cache      # read by Dr.Jit when it loads (~/.drjit)

    import isomitsuba
    from isomitsuba.preflight import find_llvm
    llvm_before = find_llvm().describe()        # how Dr.Jit will find it, before loading
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    if args.time_peer is not None:
        return time_peer_child(mi, dr, args)

    log_to_stderr(mi)                           # stdout: the report only
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    info = machine_info(mi, dr)
    info["llvm"] = llvm_before
    command = " ".join([".venv/bin/python scripts/bench_core.py"]
                       + list(sys.argv[1:] if argv is None else argv))
    cache_note = (f"private, empty at start ({private_cache}/.drjit)" if private_cache
                  else "user ~/.drjit")
    temp_homes = [private_cache] if private_cache else []
    try:
        # ---------------- measure -> results -> report
        m = bench.measure(mi, dr, res=args.res, iso=args.iso, runs=args.runs,
                          runner=child_runner(args), shadows=not args.no_shadows,
                          fresh_runs=args.fresh_runs, user_home=user_home, info=info,
                          command=command, names=args.peers,
                          cache_note=cache_note, temp_homes=temp_homes, progress=say)
        r = bench.results(m)
        text = bench.report(m, r)
    finally:
        for folder in temp_homes:               # the private and cold kernel caches
            shutil.rmtree(folder, ignore_errors=True)

    if args.images:
        folder = Path(args.images)
        folder.mkdir(parents=True, exist_ok=True)
        for name, img in m.images.items():
            mi.util.write_bitmap(str(folder / (name.replace(" ", "_").replace(",", "") + ".png")),
                                 mi.TensorXf(img))
    sys.stdout.write(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    say(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
