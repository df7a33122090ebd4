#!/usr/bin/env python
"""``macrocell`` with one level or two (or any traversal settings), A/B in one process.

    .venv/bin/python scripts/ab_levels.py VOLUME.npy [--res 512] [--rounds 12] \
        [--config "levels=1" --config "levels=2" ...]

Every ``--config`` (comma-separated scene keys of the shape; ``file=PATH`` renders
another volume instead) is one ``isosurface`` scene of the ``.npy`` volume, the camera,
light and placement of ``scripts/bench_scale.py`` (the grid scaled to [-1, 1]^3, so a
gyroid ball of any N covers the same pixels). Scenes of one file share its grid store.
Printed per config: load + build, the first frame (compile included), whether the
image equals the first config's, the traversal loop's steps per camera ray (256^2 pixel
centres; mean over rays that enter the clip box, p90, max), then, rounds interleaved
over the configs: frame (wall median and min; process CPU time, all Dr.Jit threads,
median), ``set_iso`` and the iso change as ``set_iso + frame - frame`` (median of the
paired differences, iso-values cycling 80.5, 100.5, 115.5, 100.5) and the JIT kernels
compiled during the changes (not in any cache). Write the volume with e.g.
``np.save(path, isomitsuba.study.fields.gyroid_ball(512, np.uint16))``.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

ISO = 100.5


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("volume", help="a .npy volume (Z, Y, X)")
    ap.add_argument("--res", type=int, default=512, help="frame edge (default 512)")
    ap.add_argument("--rounds", type=int, default=12, help="timed rounds (default 12)")
    ap.add_argument("--config", action="append", default=None,
                    help='scene keys, e.g. "levels=2,coarse=16" (default: levels=1, 2)')
    args = ap.parse_args(argv)
    configs = args.config or ["levels=1", "levels=2"]

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    from isomitsuba.study.report import log_to_stderr
    log_to_stderr(mi)

    look = mi.ScalarTransform4f().look_at(origin=[2.2, -3.0, 1.6], target=[0, 0, 0],
                                          up=[0, 0, 1])

    def scene_of(props):
        path = props.pop("file", args.volume)
        n = np.load(path, mmap_mode="r").shape[0]
        return mi.load_dict({
            "type": "scene",
            "integrator": {"type": "isodirect", "shading": "phong"},
            "sensor": {"type": "perspective", "fov": 30, "to_world": look,
                       "sampler": {"type": "independent", "sample_count": 1},
                       "film": {"type": "hdrfilm", "width": args.res, "height": args.res,
                                "rfilter": {"type": "box"}}},
            "light": {"type": "point", "position": [-2.0, -3.0, 3.0],
                      "intensity": {"type": "rgb", "value": 30.0}},
            "shape": {"type": "isosurface", "filename": path, "iso": ISO,
                      "bsdf": {"type": "diffuse"},
                      "to_world": mi.ScalarTransform4f().translate([-1, -1, -1])
                      .scale(2.0 / (n - 1)), **props}})

    # ---- Camera rays for the step counts: 256^2 pixel centres
    sensor = mi.load_dict({"type": "perspective", "fov": 30, "to_world": look,
                           "film": {"type": "hdrfilm", "width": 256, "height": 256}})
    idx = dr.arange(mi.UInt32, 256 * 256)
    pos = mi.Point2f(mi.Float(idx % 256) + 0.5, mi.Float(idx // 256) + 0.5) / 256
    rays, _ = sensor.sample_ray(0, 0.5, pos, mi.Point2f(0.5))

    def frame(sc):
        t, c = time.perf_counter(), time.process_time()
        img = mi.render(sc, spp=1, seed=0)
        dr.eval(img)
        dr.sync_thread()
        return time.perf_counter() - t, time.process_time() - c, img

    scenes, first = {}, None
    for c in configs:
        props = dict(kv.split("=", 1) for kv in c.split(",") if kv)
        t = time.perf_counter()
        sc = scene_of(props)
        dr.eval()
        dr.sync_thread()
        build = time.perf_counter() - t
        shape = [s for s in sc.shapes() if hasattr(s, "isosurface")][0].isosurface
        t_first, _, img = frame(sc)
        img = np.array(img)
        first = img if first is None else first
        steps = np.array(shape.traversal_steps(rays))
        steps = steps[steps > 0]
        print(f"{c}: {shape.grid_traversal.describe()}: load + build {build:.3f} s, first "
              f"frame {t_first * 1e3:.0f} ms, image equal to the first config's: "
              f"{img.tobytes() == first.tobytes()}, steps per ray mean {steps.mean():.1f}"
              f" p90 {np.percentile(steps, 90):.0f} max {steps.max()}", flush=True)
        for _ in range(2):
            frame(sc)
        scenes[c] = (sc, shape)

    wall = {c: [] for c in scenes}
    cpu = {c: [] for c in scenes}
    set_iso = {c: [] for c in scenes}
    change = {c: [] for c in scenes}
    isos = [ISO - 20.0, ISO, ISO + 15.0, ISO]
    print(f"load average at start {os.getloadavg()}", flush=True)
    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        for r in range(args.rounds):
            for c, (sc, shape) in scenes.items():
                w, p, _ = frame(sc)
                wall[c].append(w)
                cpu[c].append(p)
                t = time.perf_counter()
                shape.set_iso(isos[r % 4])
                s = time.perf_counter() - t
                after = frame(sc)[0]
                plain = frame(sc)[0]
                set_iso[c].append(s)
                change[c].append(s + after - plain)
        hist = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    print(f"load average at end {os.getloadavg()}")

    def med(a):
        return float(np.median(a)) * 1e3

    for c in scenes:
        print(f"{c}: frame {med(wall[c]):.1f} ms (min {min(wall[c]) * 1e3:.1f}), CPU "
              f"{med(cpu[c]):.1f} ms, set_iso {med(set_iso[c]):.2f} ms, iso change "
              f"(set_iso + frame - frame) {med(change[c]):.1f} ms")
    compiled = sum(1 for k in hist if not k.get("cache_hit", True))
    print(f"JIT kernels during the timed rounds: {len(hist)}, compiled: {compiled}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
