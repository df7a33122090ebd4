#!/usr/bin/env python
"""The study's multisampling experiment (its Tables 1 and 2, Figs. 19 and 25), measured
on this machine: single ray, supersampling, hit-reuse and hit-reuse with fallback, for
object scenes of N meshes and for BrainSmall, speed against error.

    .venv/bin/python scripts/bench_multisample.py [--res 512] [--spp 9] [--ref-spp 256]
        [--objects 1,7,13,19,25,31,61] [--runs 5] [--no-brain]

Per scene, all modes are timed in this one process, side by side: 2 warm-up renders,
then ``--runs`` renders (``mi.render``; ``dr.eval``; ``dr.sync_thread``), median; the
first render's time (JIT compilation or kernel-cache loads included) is reported
apart. Sub-pixel patterns come from the ``subpixel`` sampler: the timed modes use the
regular 3x3 pattern (the study's "super sampling"); the reference is ``--ref-spp``
jittered samples per pixel through the scene (in passes of 16). Errors are measured on
separate, untimed renders that also record which objects any ray hit:

* RMSE of linear RGB against the reference;
* % pixels differing: any channel's 8-bit sRGB value more than DIFF_LEVELS levels off;
* small objects lost: ``small`` / ``tiny`` objects that the reference sees and the mode
  never hits (the study's miss case); all objects lost, likewise.

Writes docs/results-multisample.md (between markers; the verdict around them is
written by hand) and docs/figures/ms_*.png.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

import isomitsuba
import isomitsuba.integrators.hitreuse  # noqa: F401  (registry ids)
from isomitsuba.study import report
from isomitsuba.study.report import jit_summary, machine_info, replace_section, table, to_srgb8
from isomitsuba.study.scenes import project

REPO = Path(__file__).resolve().parent.parent

DOC = REPO / "docs" / "results-multisample.md"
FIGURES = REPO / "docs" / "figures"
MODES = ("single", "supersample", "hitreuse", "fallback")
# Configurations timed and scored: the four modes, and the hit-reuse modes with the
# triangles across the hit triangles' edges as candidates too (meshes only)
CONFIGS = {m: {"mode": m} for m in MODES}
EDGE_CONFIGS = {"hitreuse+edges": {"mode": "hitreuse", "edges": True},
                "fallback+edges": {"mode": "fallback", "edges": True}}
DIFF_LEVELS = 4
# The study's Table 2 (seconds, its own engine without a BVH, 512^2, 9 samples) and
# Table 1 (BrainSmall): single / supersampling / hit-reuse
STUDY_N = (1, 7, 13, 19, 25, 31, 61)
STUDY_OBJECTS = {"single": (5, 5, 14, 24, 32, 37, 76),
                 "supersample": (39, 96, 152, 232, 283, 344, 700),
                 "hitreuse": (55, 91, 141, 183, 212, 258, 501)}
STUDY_BRAIN = {"single": 2, "supersample": 14, "hitreuse": 9}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--res", type=int, default=512)
    p.add_argument("--spp", type=int, default=9)
    p.add_argument("--ref-spp", type=int, default=256)
    p.add_argument("--objects", default=",".join(map(str, STUDY_N)))
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--no-brain", action="store_true")
    p.add_argument("--no-doc", action="store_true", help="print only, write no files")
    return p.parse_args(argv)


# ------------------------------------------------------------------ measuring
def render_ms(mi, dr, scene, integrator):
    """(ms, image as numpy) of one render."""
    ms, img = report.render_ms(mi, dr, scene, integrator)
    return ms, np.array(img)


def time_modes(mi, dr, scene, runs, configs) -> dict:
    """Per configuration: first render, median of ``runs`` after 2 warm-ups, JIT
    totals."""
    out = {}
    for mode, props in configs.items():
        integ = mi.load_dict({"type": "multisample", **props})
        dr.kernel_history()                          # clear
        first, _ = render_ms(mi, dr, scene, integ)
        jit = jit_summary(dr, dr.kernel_history())
        render_ms(mi, dr, scene, integ)
        times = [render_ms(mi, dr, scene, integ)[0] for _ in range(runs)]
        out[mode] = {"first_ms": first, "median_ms": statistics.median(times),
                     "times": times, "jit": jit}
    return out




def errors(mi, scene, ref, ref_seen, small_ids, all_ids, spp, configs) -> dict:
    """Per configuration: image, RMSE, % pixels differing, objects lost, rays and
    candidates."""
    out = {}
    ref8 = to_srgb8(ref).astype(np.int16)
    pixels = ref.shape[0] * ref.shape[1]
    for mode, props in configs.items():
        integ = mi.load_dict({"type": "multisample", "record_hits": True, **props})
        img = np.array(mi.render(scene, integrator=integ))
        st = integ.stats
        seen = st["seen"]
        sub_rays = pixels * (1 if mode == "single" else spp)
        out[mode] = {
            "image": img,
            "seen": seen,
            "rmse": float(np.sqrt(np.mean((img - ref) ** 2))),
            "differ_pct": float(100 * np.mean(np.abs(to_srgb8(img).astype(np.int16) - ref8).max(axis=2)
                                              > DIFF_LEVELS)),
            "small_lost": len((ref_seen & small_ids) - seen),
            "small_seen_ref": len(ref_seen & small_ids),
            "all_lost": len((ref_seen & all_ids) - seen),
            # Rays through Embree / the full traversal: hit-reuse's primary rays and
            # fallback rays, or every ray
            "scene_rays": (pixels + st["fallback_rays"] if props["mode"] in
                           ("hitreuse", "fallback") else sub_rays),
            "fallback_rays": st["fallback_rays"],
            "candidates_per_ray": st["candidates_tested"] / sub_rays if props["mode"] in
            ("hitreuse", "fallback") else 0.0,
        }
    return out


def reference(mi, scene, spp):
    """``spp`` jittered samples per pixel through ``scene`` (its sampler switched to the
    jittered pattern for this render), in passes of 16; image, objects seen, seconds."""
    sampler = scene.sensors()[0].sampler()
    integ = mi.load_dict({"type": "multisample", "mode": "supersample", "record_hits": True,
                          "pass_samples": 16})
    pattern, sampler.pattern = sampler.pattern, "jittered"
    try:
        t0 = time.perf_counter()
        img = np.array(mi.render(scene, integrator=integ, spp=spp))
    finally:
        sampler.pattern = pattern
    return img, integ.stats["seen"], time.perf_counter() - t0


# ------------------------------------------------------------------ scenes
def object_ids(mi, scene, n):
    """Registry ids of all objects and of the small / tiny ones (scene order)."""
    from isomitsuba.integrators.hitreuse import registry_id
    from isomitsuba.study.objectscene import object_kinds
    kinds = dict(zip((f"object_{i:02d}" for i in range(n)), object_kinds(n)))
    ids, small = set(), set()
    for s in scene.shapes():
        name = s.id()
        if name in kinds:
            rid = int(registry_id(s)[0])
            ids.add(rid)
            if kinds[name] in ("small", "tiny"):
                small.add(rid)
    return ids, small


def brain_scene(mi, res, spp, pattern="regular"):
    """scenes/brain.xml with the ``subpixel`` sampler in place of its own."""
    base = mi.load_file(str(REPO / "scenes" / "brain.xml"), resx=res, resy=res)
    sensor = base.sensors()[0]
    params = mi.traverse(sensor)
    scene = {"type": "scene",
             "sensor": {"type": "perspective", "fov": float(params["x_fov"][0]),
                        "to_world": mi.ScalarTransform4f(
                            np.array(params["to_world"].matrix)[..., 0]),
                        "film": {"type": "hdrfilm", "width": res, "height": res,
                                 "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                        "sampler": {"type": "subpixel", "pattern": pattern,
                                    "sample_count": spp}}}
    for i, e in enumerate(base.emitters()):
        scene[f"emitter_{i}"] = e
    for i, s in enumerate(base.shapes()):
        scene[f"shape_{i}"] = s
    return mi.load_dict(scene)


# ------------------------------------------------------------------ report
def crops(mi, results, path):
    """The study's Fig. 19, 24x24-pixel crops (x8) of the reference, supersampling,
    hit-reuse and the fallback: at a small object that hit-reuse loses (the study's miss
    case), at the largest hit-reuse error and at the largest fallback error."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = max(results)
    r = results[n]
    ref, err = r["ref"], r["errors"]
    picks = []
    if r["lost_centres"]:
        x, y = r["lost_centres"][0]
        picks.append(("small object lost", int(round(y)), int(round(x))))
    for mode, label in (("hitreuse", "largest hit-reuse error"),
                        ("fallback", "largest fallback error")):
        diff = np.abs(err[mode]["image"] - ref).max(axis=2)
        y, x = np.unravel_index(np.argmax(diff), diff.shape)
        picks.append((label, y, x))
    fig, axes = plt.subplots(len(picks), 4, figsize=(8, 2.2 * len(picks)), squeeze=False)
    half = 12
    for row, (label, y, x) in enumerate(picks):
        y0 = int(np.clip(y - half, 0, ref.shape[0] - 2 * half))
        x0 = int(np.clip(x - half, 0, ref.shape[1] - 2 * half))
        for col, (name, img) in enumerate((("reference", ref),
                                           ("supersample", err["supersample"]["image"]),
                                           ("hit-reuse", err["hitreuse"]["image"]),
                                           ("fallback", err["fallback"]["image"]))):
            ax = axes[row, col]
            ax.imshow(to_srgb8(img[y0:y0 + 2 * half, x0:x0 + 2 * half]) / 255,
                      interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if row == 0:
                ax.set_title(name, fontsize=9)
        axes[row, 0].set_ylabel(f"{label}\n({x0},{y0})", fontsize=7)
    fig.suptitle(f"Miss cases, {n} objects (24x24-pixel crops)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_time(results, path):
    """The study's Fig. 25: time against the number of objects, ours and the study's."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ns = sorted(results)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for mode in results[ns[0]]["times"]:
        a.plot(ns, [results[n]["times"][mode]["median_ms"] for n in ns], "o-", label=mode)
    a.set_xlabel("objects"), a.set_ylabel("ms / frame (median)")
    a.set_title("isomitsuba, Embree BVH (this machine)", fontsize=9)
    a.legend(fontsize=8)
    for mode, ts in STUDY_OBJECTS.items():
        b.plot(STUDY_N, ts, "s--", label=mode)
    b.set_xlabel("objects"), b.set_ylabel("s / frame")
    b.set_title("the study (its own engine, no BVH)", fontsize=9)
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def update_doc(text):
    replace_section(DOC, "multisample", text, title="Multisampling with hit reuse")


def mode_rows(times, errs, label):
    rows = []
    for mode in times:
        t, e = times[mode], errs[mode]
        rows.append([label, mode, format(t["median_ms"], ".1f"),
                     format(t["median_ms"] / times["supersample"]["median_ms"], ".2f"),
                     format(t["first_ms"], ".0f"), t["jit"]["compiled"],
                     format(e["rmse"], ".5f"), format(e["differ_pct"], ".2f"),
                     f"{e['small_lost']}/{e['small_seen_ref']}", e["all_lost"],
                     e["scene_rays"], format(e["candidates_per_ray"], ".2f")])
    return rows


HEADER = ["scene", "mode", "ms (median)", "/ supersample", "first ms", "kernels compiled",
          "RMSE", "% px differ", "small lost", "all lost", "rays through scene",
          "candidates / sub-ray"]


def main(argv=None) -> int:
    args = parse_args(argv)
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.study.objectscene import object_scene

    machine = machine_info(mi, dr)
    print(f"# {machine}")
    ns = [int(v) for v in args.objects.split(",")]
    results = {}
    rows = []
    for n in ns:
        scene = mi.load_dict(object_scene(n, args.res, args.res, args.spp, "regular"))
        configs = {**CONFIGS, **EDGE_CONFIGS}
        times = time_modes(mi, dr, scene, args.runs, configs)
        ref, ref_seen, ref_s = reference(mi, scene, args.ref_spp)
        all_ids, small_ids = object_ids(mi, scene, n)
        errs = errors(mi, scene, ref, ref_seen, small_ids, all_ids, args.spp, configs)
        # Where the small objects that hit-reuse loses are (for the crops)
        lost = {int(isomitsuba.integrators.hitreuse.registry_id(sh)[0]): sh for sh in scene.shapes()}
        lost_ids = (ref_seen & small_ids) - errs["hitreuse"]["seen"]
        centres = [project(mi, scene.sensors()[0], np.array(lost[i].bbox().center()))
                   for i in sorted(lost_ids)]
        results[n] = {"times": times, "errors": errs, "ref": ref, "ref_s": ref_s,
                      "lost_centres": centres}
        rows += mode_rows(times, errs, f"{n} objects")
        for r in mode_rows(times, errs, f"{n} objects"):
            print(" | ".join(map(str, r)), flush=True)

    brain_rows = []
    if not args.no_brain:
        scene = brain_scene(mi, args.res, args.spp, "regular")
        times = time_modes(mi, dr, scene, args.runs, CONFIGS)
        ref, _, ref_s = reference(mi, scene, args.ref_spp)
        errs = errors(mi, scene, ref, set(), set(), set(), args.spp, CONFIGS)
        brain_rows = mode_rows(times, errs, "BrainSmall")
        for r in brain_rows:
            print(" | ".join(map(str, r)), flush=True)
        results_brain = {"times": times, "errors": errs, "ref": ref}

    if args.no_doc:
        return 0
    FIGURES.mkdir(parents=True, exist_ok=True)
    plot_time(results, FIGURES / "ms_time_vs_objects.png")
    crops(mi, results, FIGURES / "ms_miss_crops.png")
    if not args.no_brain:
        mi.util.write_bitmap(str(FIGURES / "ms_brain_modes.png"), np.concatenate(
            [results_brain["ref"]] + [results_brain["errors"][m]["image"] for m in MODES],
            axis=1))

    cmd = ("`.venv/bin/python scripts/bench_multisample.py" +
           "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])) + "`")
    study2 = [[f"{n}", *(STUDY_OBJECTS[m][STUDY_N.index(n)] if n in STUDY_N else "n/a"
                         for m in ("single", "supersample", "hitreuse"))] for n in ns]
    text = "\n".join([
        f"Command: {cmd}", "",
        f"Machine: {machine['nproc']} cores ({machine['cpu']}), Dr.Jit {machine['drjit']} "
        f"({machine['drjit_threads']} threads), Mitsuba {machine['mitsuba']}, "
        f"{machine['llvm']}; {machine['date']}.", "",
        f"{args.res}^2, {args.spp} samples per pixel (regular 3x3 pattern of the `subpixel` "
        f"sampler), Phong local illumination (directional + point light, no shadows). "
        f"Reference: {args.ref_spp} jittered samples per pixel through the scene. "
        f"Timings: median of {args.runs} renders after 2 warm-ups, all modes of a scene "
        f"in one process; \"first ms\" is the first render (compilation or kernel-cache "
        f"loads included) and \"kernels compiled\" counts its JIT kernels not found in "
        f"a cache. \"% px differ\": an 8-bit sRGB channel more than {DIFF_LEVELS} levels "
        f"from the reference. \"small lost\": small/tiny objects the reference sees that "
        f"no ray of the mode hits (of those the reference sees). \"rays through scene\": "
        f"rays traced with Embree / the full iso-surface traversal (hit-reuse: the "
        f"primary rays, plus the fallback's). \"+edges\": mesh candidates also take the "
        f"triangles across the edges of each hit triangle (the integrator's `edges`).", "",
        "## Table 2: object scenes", "",
        table(HEADER, rows), "",
        "The study's Table 2 (seconds per frame, its engine, for comparison of trends only):",
        "",
        table(["objects", "single", "supersample", "hit-reuse"], study2), "",
        "![time vs objects](figures/ms_time_vs_objects.png)", "",
        "![miss cases](figures/ms_miss_crops.png)", "",
    ] + ([
        "## Table 1: BrainSmall", "",
        table(HEADER, brain_rows), "",
        f"The study: single {STUDY_BRAIN['single']} s, supersampling "
        f"{STUDY_BRAIN['supersample']} s, hit-reuse {STUDY_BRAIN['hitreuse']} s.", "",
        "Left to right: reference, " + ", ".join(MODES) + ":", "",
        "![brain modes](figures/ms_brain_modes.png)",
    ] if brain_rows else []))
    update_doc(text)
    print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
