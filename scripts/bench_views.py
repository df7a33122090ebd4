#!/usr/bin/env python
"""Orbit benchmark: isosurface vs sdfgrid vs the marching-cubes mesh over many views.

    .venv/bin/python scripts/bench_views.py [--views 8] [--runs 5] [--warmup 3]
        [--rounds 2] [--isa native] [--isa avx2] [--res 512] [--out docs/results-views.md]

The core benchmark's scene (BrainSmall, iso 35, 512^2, 1 spp, ``isodirect`` Phong,
shadows off, :mod:`isomitsuba.study.bench`'s peers ``isosurface macrocell (default:
b2)``, ``sdfgrid analytic``, ``mesh MC, face normals``), rendered from the README view
(the core benchmark's camera) and ``--views`` cameras on an orbit around the head
(:func:`isomitsuba.study.views.orbit`). Every peer runs in a child process of its own
per ISA and round (this script with ``--time-child``): per view ``--warmup`` untimed
renders, then ``--runs`` timed ones; rounds alternate over peers and ISAs, so that
machine noise spreads over all of them. Printed per ISA: each view's median frame time
per peer, the ratios sdfgrid / isosurface and isosurface / mesh, their median and worst
view against the targets (>= 3.5x, <= 1.0), the isosurface's loop steps per ray and
predicted lane utilisation per view, and the render kernel's execution time.

``--isa avx2`` re-targets Dr.Jit's kernels in the child to AVX2 with 8 lanes and caps
Embree (the mesh, sdfgrid's BVH) at AVX2 too (:func:`isomitsuba.isa.child_env`); the
header says what each child reported.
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
    p.add_argument("--views", type=int, default=8, help="orbit views besides the README "
                   "view (default 8, >= 8 for the targets)")
    p.add_argument("--runs", type=int, default=5, help="timed renders per view and child")
    p.add_argument("--warmup", type=int, default=3, help="untimed renders per view first")
    p.add_argument("--rounds", type=int, default=2, help="children per peer and ISA")
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--iso", type=float, default=35.0)
    p.add_argument("--isa", action="append", default=None, choices=("native", "avx2"),
                   help="Dr.Jit's kernel target (repeat for both; default native)")
    p.add_argument("--peer", action="append", default=None,
                   choices=("isosurface", "sdfgrid", "mesh"),
                   help="peers to time (default all three)")
    p.add_argument("--out", default=str(REPO / "docs" / "results-views.md"))
    p.add_argument("--time-child", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.isa = args.isa or ["native"]
    args.peer = args.peer or ["isosurface", "sdfgrid", "mesh"]
    if args.views < 1 or args.runs < 1 or args.rounds < 1:
        p.error("--views, --runs and --rounds must be >= 1")
    return args


def child(args) -> int:
    """One peer, one ISA (``ISOMITSUBA_LLVM_ISA``, set by the parent): every view."""
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba import isa
    from isomitsuba.integrators import bridge
    from isomitsuba.study import bench, views
    from isomitsuba.study.report import log_to_stderr, print_times
    log_to_stderr(mi)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    b = bench.Bench(mi, dr, args.res, args.iso, lambda line: None)
    name = views.PEERS[args.time_child]
    bench.build_peers(b, [name], [])
    scene = b.scenes[name]
    surfaces = bridge.isosurfaces(scene)
    steps_of = surfaces[0].traversal_steps if surfaces else None
    rows = views.time_views(mi, dr, scene, views.orbit(args.views), args.runs, args.warmup,
                            steps_of)
    print_times({"peer": args.time_child, "target": isa.llvm_target(),
                 "describe": isa.describe(), "embree": isa.describe_embree(),
                 "rows": rows})
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.time_child:
        return child(args)
    import numpy as np

    from isomitsuba import isa
    from isomitsuba.study import views
    from isomitsuba.study.report import replace_section, run_timed_child, table

    def say(text):
        print(text, file=sys.stderr, flush=True)

    vs = views.orbit(args.views)
    times = {i: {p: [[] for _ in vs] for p in args.peer} for i in args.isa}
    cpu = {i: {p: [[] for _ in vs] for p in args.peer} for i in args.isa}
    extra = {i: {} for i in args.isa}      # per ISA: target, iso rows (steps), kernel ms
    loads = []
    for rnd in range(args.rounds):
        for isa_name in (args.isa if rnd % 2 == 0 else args.isa[::-1]):
            for peer in (args.peer if rnd % 2 == 0 else args.peer[::-1]):
                env = isa.child_env(isa_name)      # Dr.Jit's kernels and Embree
                cmd = [sys.executable, str(Path(__file__).resolve()), "--time-child", peer,
                       "--views", str(args.views), "--runs", str(args.runs),
                       "--warmup", str(args.warmup), "--res", str(args.res),
                       "--iso", str(args.iso)]
                loads.append(os.getloadavg()[0])
                got = run_timed_child(cmd, f"{peer} ({isa_name})", env=env)
                for v, row in enumerate(got["rows"]):
                    times[isa_name][peer][v] += row["times"]
                    cpu[isa_name][peer][v] += row["cpu"]
                extra[isa_name].setdefault("describe", got["describe"])
                extra[isa_name].setdefault("embree", {})[peer] = got["embree"]
                extra[isa_name].setdefault("kernel", {}).setdefault(peer, []).append(
                    [row["kernel_ms"] for row in got["rows"]])
                if peer == "isosurface":
                    extra[isa_name]["steps"] = got["rows"]
                say(f"  round {rnd + 1} {isa_name:6s} {peer:10s}: median over views "
                    f"{np.median([np.median(r['times']) for r in got['rows']]):.1f} ms")

    r = views.results(times, vs)
    r_cpu = views.results(cpu, vs)
    text = report(args, vs, r, r_cpu, extra, loads, table)
    sys.stdout.write(text)
    replace_section(args.out, "bench_views", text,
                    title="Frame time over views: isosurface vs sdfgrid vs mesh")
    say(f"wrote {args.out}")
    return 0


def report(args, vs, r, r_cpu, extra, loads, table) -> str:
    import numpy as np

    from isomitsuba.study.report import cpu_isa, cpu_model, simd_width
    import drjit as dr
    command = " ".join([".venv/bin/python scripts/bench_views.py"] + sys.argv[1:])
    lines = ["## Orbit benchmark (`scripts/bench_views.py`)", "",
             f"- date: {__import__('isomitsuba.study.views', fromlist=['now']).now()}",
             f"- cpu: {cpu_model()}, {cpu_isa()} (the CPU's widest SIMD), "
             f"{os.cpu_count()} CPUs; load average (1 min) at the children's start: "
             f"{min(loads):.2f}-{max(loads):.2f}",
             f"- command: `{command}` at revision {revision()}",
             f"- scene: BrainSmall, iso {args.iso}, {args.res}x{args.res}, 1 spp, "
             f"`isodirect` Phong, shadows off; {len(vs)} views (README view + "
             f"{args.views} orbit views at its distance and elevation); per child and view "
             f"{args.warmup} warm-up + {args.runs} timed renders, {args.rounds} round(s): "
             f"each median is over {args.rounds * args.runs} frames",
             "- Dr.Jit kernels compiled for: " + "; ".join(
                 f"`--isa {i}`: {extra[i].get('describe', '?')}" for i in args.isa),
             "- Embree (the mesh; sdfgrid's BVH), as each child reported it: " + "; ".join(
                 f"`--isa {i}`: " + ", ".join(sorted(set(extra[i].get("embree", {}).values())))
                 for i in args.isa),
             "- an `avx2` row runs AVX2 code (Dr.Jit's kernels, and Embree where it says "
             "capped) on this CPU: a proxy for an AVX2 machine, not one "
             "(`isomitsuba/isa.py`).", ""]
    for isa_name in args.isa:
        res = r[isa_name]
        med = res["median_ms"]
        lines += [f"### `--isa {isa_name}`", ""]
        header = ["view"] + [f"{p} ms" for p in args.peer]
        if "sdf_speedup" in res:
            header.append("sdfgrid / iso")
        if "mesh_ratio" in res:
            header.append("iso / mesh")
        steps = extra[isa_name].get("steps")
        if steps:
            header += ["iso steps/ray (walking rays)", "walking rays", "lane util"]
        rows = []
        for v, view in enumerate(vs):
            row = [view["name"]] + [f"{med[p][v]:.1f}" for p in args.peer]
            if "sdf_speedup" in res:
                row.append(f"{res['sdf_speedup']['per_view'][v]:.2f}")
            if "mesh_ratio" in res:
                row.append(f"{res['mesh_ratio']['per_view'][v]:.2f}")
            if steps:
                s = steps[v]
                row += [f"{s['steps_mean_walking']:.1f} (max {s['steps_max']})",
                        f"{100 * s['walking']:.0f} %", f"{s['lane_util']:.2f}"]
            rows.append(row)
        lines += [table(header, rows), ""]
        kern = extra[isa_name].get("kernel", {})
        if kern:
            lines.append("Kernel execution time per frame (dr.kernel_history, median over "
                         "views of each view's median), ms: " + ", ".join(
                             f"{p} {np.median(np.median(np.array(k), axis=0)):.1f}"
                             for p, k in kern.items()))
            lines.append("")
        # ---- The same from the process CPU time per frame (less sensitive to load)
        rc = r_cpu[isa_name]
        cmed = rc["median_ms"]
        header = ["view"] + [f"{p} CPU ms" for p in args.peer]
        header += [h for k, h in (("sdf_speedup", "sdfgrid / iso (CPU)"),
                                  ("mesh_ratio", "iso / mesh (CPU)")) if k in rc]
        rows = []
        for v, view in enumerate(vs):
            row = [view["name"]] + [f"{cmed[p][v]:.1f}" for p in args.peer]
            row += [f"{rc[k]['per_view'][v]:.2f}" for k in ("sdf_speedup", "mesh_ratio")
                    if k in rc]
            rows.append(row)
        lines += ["Process CPU time per frame (user + system, both Dr.Jit threads; "
                  "medians as above):", "", table(header, rows), ""]
        for what, rr in (("wall clock", res), ("CPU time", rc)):
            for key, label, cmp in (("sdf_speedup", "sdfgrid / isosurface", ">= "),
                                    ("mesh_ratio", "isosurface / mesh", "<= ")):
                if key in rr:
                    x = rr[key]
                    lines.append(f"- {'PASS' if x['ok'] else 'FAIL'}  ({what}) {label} {cmp}"
                                 f"{views_target(key)} on every view: median "
                                 f"{x['median']:.2f}, worst {x['worst']:.2f} "
                                 f"({vs[x['worst_view']]['name']})")
        lines.append("")
    return "\n".join(lines) + "\n"


def revision() -> str:
    """The git revision measured (``+ local changes`` where the tree is not clean)."""
    try:
        rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True,
                               text=True).stdout.strip()
        return f"`{rev}`" + (" + local changes" if dirty else "") if rev else "unknown"
    except OSError:
        return "unknown"


def views_target(key):
    from isomitsuba.study.views import TARGETS
    return TARGETS[key]


if __name__ == "__main__":
    sys.exit(main())
