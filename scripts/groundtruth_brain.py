#!/usr/bin/env python
"""Ground truth 2: BrainSmall as an ``isosurface`` vs Mitsuba's native ``sdfgrid`` on
``iso - volume``, path traced (``isopath``) with a diffuse floor and a point light.

    .venv/bin/python scripts/groundtruth_brain.py [--res 512] [--spp 16] [--runs 3] [--iso 35]

Placement, camera and the sdfgrid layout (padded to a 128^3 cube, samples permuted so its
to_world is axis-aligned) come from :mod:`isomitsuba.study.scenes` and
:mod:`isomitsuba.study.peers`, shared with ``scripts/bench_core.py``. Geometry (depth, normal,
hit mask) is compared on the pixel-centre rays of the head-only scenes via
``bridge.ray_intersect``; images and frame times use the full scenes (head + floor).
Each scene is timed in its own child process: one warm-up render, then ``--runs`` timed
renders (``mi.render``; ``dr.eval``; ``dr.sync_thread``), median reported.
Writes docs/figures/gt_brain_*.png and the brain section of docs/groundtruth.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from isomitsuba.study import scenes as sc
from isomitsuba.study.groundtruth import compare_hits, error_maps_figure, first_hits, side_by_side
from isomitsuba.study.peers import sdf_samples
from isomitsuba.study.report import (cpu_isa, cpu_model, print_times, render_ms, replace_section,
                                     run_timed_child, table)

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "groundtruth.md"
FIG = REPO / "docs" / "figures"

MAX_DEPTH = 6
FLOOR_Z = -1.02          # the head spans world z in [-1, 1]
TARGET = 3.0


def parse_args(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--runs", type=int, default=3, help="timed renders per child")
    p.add_argument("--rounds", type=int, default=2, help="rounds of children (iso, sdf), interleaved")
    p.add_argument("--iso", type=float, default=35.0)
    p.add_argument("--geo-res", type=int, default=512, help="pixel grid of the geometry maps")
    p.add_argument("--isa", choices=("native", "avx2"), default=None,
                   help="compile Dr.Jit's kernels for this ISA and cap Embree at it "
                        "(isomitsuba.isa.reexec; the children inherit both)")
    p.add_argument("--time-child", choices=("iso", "sdf"), default=None)
    return p.parse_args(argv)


def build(mi, kind, res, spp, iso, floor=True):
    from isomitsuba.data import brainsmall_path
    from isomitsuba.volume import read_volume
    d = sc.scene_dict(mi, res)
    d["integrator"] = {"type": "isopath", "max_depth": MAX_DEPTH}
    d["sensor"]["sampler"] = {"type": "independent", "sample_count": spp}
    if floor:
        d["floor"] = {"type": "rectangle",
                      "to_world": mi.ScalarTransform4f().translate([0, 0, FLOOR_Z]).scale(4.0),
                      "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.5}}}
    path = brainsmall_path()
    if kind == "iso":
        d["head"] = {"type": "isosurface", "filename": path, "iso": iso,
                     "to_world": sc.transform4f(mi, sc.BRAIN_TO_WORLD), "bsdf": sc.bsdf_dict()}
    else:
        volume = read_volume(path).data.astype(np.float32)
        a, m = sdf_samples(volume, iso)
        d["head"] = {"type": "sdfgrid", "grid": mi.TensorXf(a[..., None]), "normals": "analytic",
                     "to_world": sc.transform4f(mi, m), "bsdf": sc.bsdf_dict()}
    return mi.load_dict(d)


def child(args):
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    t0 = time.perf_counter()
    scene = build(mi, args.time_child, args.res, args.spp, args.iso)
    build_s = time.perf_counter() - t0
    first_ms, _ = render_ms(mi, dr, scene)          # warm-up (includes JIT)
    times = [render_ms(mi, dr, scene)[0] for _ in range(args.runs)]
    print_times({"kind": args.time_child, "build_s": build_s, "first_ms": first_ms,
                 "times": times})
    return 0


def time_in_child(kind, args):
    cmd = [sys.executable, str(Path(__file__).resolve()), "--time-child", kind,
           "--res", str(args.res), "--spp", str(args.spp), "--runs", str(args.runs),
           "--iso", str(args.iso)]
    return run_timed_child(cmd, kind)


def main(argv=None):
    args = parse_args(argv)
    if args.isa:
        # Dr.Jit's kernels and Embree (isomitsuba.isa): this process re-started under
        # the proxy's environment, which the children inherit
        from isomitsuba.isa import reexec
        if argv is None:
            reexec(args.isa)
        else:                                   # called in-process: Dr.Jit's kernels only
            os.environ["ISOMITSUBA_LLVM_ISA"] = args.isa
    if args.time_child:
        return child(args)
    command = " ".join([".venv/bin/python scripts/groundtruth_brain.py"]
                       + list(sys.argv[1:] if argv is None else argv))

    # ---- timings first, in fresh child processes, rounds interleaved (iso, sdf, iso, ...)
    res_t = {"iso": [], "sdf": []}
    loads = []
    for _ in range(args.rounds):
        for kind in ("iso", "sdf"):
            r = time_in_child(kind, args)
            r["load"] = os.getloadavg()[0]
            loads.append(r["load"])
            res_t[kind].append(r)
            print(kind, r, flush=True)

    def pool(kind):
        rs = res_t[kind]
        return {"build_s": float(np.median([r["build_s"] for r in rs])),
                "first_ms": float(np.median([r["first_ms"] for r in rs])),
                "times": [t for r in rs for t in r["times"]],
                "round_medians": [float(np.median(r["times"])) for r in rs]}
    t_iso, t_sdf = pool("iso"), pool("sdf")

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    FIG.mkdir(parents=True, exist_ok=True)

    # ---- geometry on pixel-centre rays, head-only scenes
    g_iso = first_hits(mi, dr, build(mi, "iso", args.geo_res, 1, args.iso, floor=False), args.geo_res)
    g_sdf = first_hits(mi, dr, build(mi, "sdf", args.geo_res, 1, args.iso, floor=False), args.geo_res)
    dt, ang, mism, s = compare_hits(g_iso, g_sdf, sc.SCALE)
    error_maps_figure(FIG / "gt_brain_err.png", dt, ang, mism, sc.SCALE,
                         f"BrainSmall iso {args.iso:g}: isosurface vs sdfgrid (analytic), {args.geo_res}^2 pixel centres")
    print(s, flush=True)

    # ---- images: full scenes, same spp and seed
    img_i = np.array(mi.render(build(mi, "iso", args.res, args.spp, args.iso), seed=0))
    img_s = np.array(mi.render(build(mi, "sdf", args.res, args.spp, args.iso), seed=0))
    mean_d, p99_d = side_by_side(FIG / "gt_brain_pt.png", img_i, img_s,
                                    "isosurface (isopath)", "sdfgrid analytic (isopath)",
                                    f"BrainSmall + floor, isopath max_depth {MAX_DEPTH}, {args.res}^2, {args.spp} spp, seed 0")

    mi_ = float(np.median(t_iso["times"]))
    ms_ = float(np.median(t_sdf["times"]))
    ratio = ms_ / mi_
    round_ratios = [b / a for a, b in zip(t_iso["round_medians"], t_sdf["round_medians"])]
    n_timed = len(t_iso["times"])
    verdict = "PASS" if ratio >= TARGET else "FAIL"
    line = (f"{verdict}  path-traced brain + floor, {args.res}^2 {args.spp} spp: isosurface "
            f">= {TARGET:g}x faster than sdfgrid: {ratio:.2f}x (sdfgrid {ms_:.0f} ms vs "
            f"isosurface {mi_:.0f} ms, median of {n_timed} renders each)")
    print(line, flush=True)

    c = s["cell"]
    geo = table(["px both hit", "iso only", "sdfgrid only", "depth med (cells)", "depth p99 (cells)",
                    "depth max (cells)", "depth mean (cells)", "normal mean (deg)", "normal p99 (deg)",
                    "normal max (deg)"],
                   [[s["both"], s["only_iso"], s["only_native"], f"{s['dt_med']/c:.3e}",
                     f"{s['dt_p99']/c:.3e}", f"{s['dt_max']/c:.3e}", f"{s['dt_mean']/c:.3e}",
                     f"{s['ang_mean']:.3f}", f"{s['ang_p99']:.3f}", f"{s['ang_max']:.3f}"]])
    tim = table(["scene", "build s (median)", "warm-up render ms (median)", "timed renders ms (by round)",
                    "per-round medians ms", "median ms"],
                   [["isosurface (macrocell)", f"{t_iso['build_s']:.2f}", f"{t_iso['first_ms']:.0f}",
                     " / ".join(", ".join(f"{t:.0f}" for t in r["times"]) for r in res_t["iso"]),
                     ", ".join(f"{t:.0f}" for t in t_iso["round_medians"]), f"{mi_:.0f}"],
                    ["sdfgrid analytic (128^3, permuted)", f"{t_sdf['build_s']:.2f}", f"{t_sdf['first_ms']:.0f}",
                     " / ".join(", ".join(f"{t:.0f}" for t in r["times"]) for r in res_t["sdf"]),
                     ", ".join(f"{t:.0f}" for t in t_sdf["round_medians"]), f"{ms_:.0f}"]])
    from isomitsuba.isa import describe, describe_embree
    kernels = describe()
    embree = describe_embree()
    title = "" if (args.isa or "native") == "native" else f" (`--isa {args.isa}`)"
    text = f"""## BrainSmall: `isosurface` vs native `sdfgrid`, path traced{title}

Command: `{command}`

Machine: {cpu_model()}, {os.cpu_count()} CPUs, Dr.Jit threads {dr.thread_count()},
Mitsuba {mi.__version__}, Dr.Jit {dr.__version__}, variant llvm_ad_rgb; Dr.Jit kernels
compiled for {kernels}; the CPU's widest SIMD {cpu_isa()}; sdfgrid's BVH: {embree}.

Scene: the study placement and camera (`isomitsuba.study.scenes`: `BRAIN_TO_WORLD`, fov {sc.CAMERA['fov']}, origin
{sc.CAMERA['origin']}), iso {args.iso:g}, point light {sc.LIGHT['position']} intensity
{sc.LIGHT['intensity']}, a diffuse (0.5) `rectangle` floor 8x8 at z = {FLOOR_Z}, both heads
diffuse {sc.REFLECTANCE}; integrator `isopath` max_depth {MAX_DEPTH} for both; sampler
`independent`, box filter. The sdfgrid is `iso - volume` padded to 128^3 and permuted as in
`sdf_samples`, normals `analytic`.

### Geometry (head only, {args.geo_res}^2 pixel-centre rays, `bridge.ray_intersect`)

Cell = {sc.SCALE} world units. Statistics over pixels hit in both scenes.

{geo}

Figure: `docs/figures/gt_brain_err.png` (depth difference in cells, normal angle, mask mismatch).

### Images ({args.res}^2, {args.spp} spp, seed 0, head + floor)

`docs/figures/gt_brain_pt.png`: mean |difference| over RGB {mean_d:.4g}, p99 {p99_d:.4g}
(linear radiance).

### Frame time ({args.res}^2, {args.spp} spp, head + floor)

Each scene in its own child process, {args.rounds} rounds of children interleaved (iso,
sdf, iso, sdf, ...): scene build, one warm-up render, then {args.runs} timed renders of
`mi.render(scene); dr.eval; dr.sync_thread`. Median over all timed renders of a scene.
1-minute load average after each child: {", ".join(f"{l:.2f}" for l in loads)} on
{os.cpu_count()} CPUs (the renders themselves keep both busy, so about 2 is this run alone;
more means other jobs shared the machine and the times carry that noise).

{tim}

Ratio sdfgrid / isosurface (pooled medians): {ratio:.2f}x; per round:
{", ".join(f"{r:.2f}x" for r in round_ratios)}.

```
{line}
```
"""
    section = "brain" if (args.isa or "native") == "native" else f"brain-{args.isa}"
    replace_section(DOC, section, text, title="Ground truth comparisons")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
