"""The orbit benchmark (``scripts/bench_views.py``): cameras around the head, and what the
per-view frame times say against the targets.

Views: view 0 is the core benchmark's camera (:data:`.scenes.CAMERA`, the README view);
views 1..N orbit the same target at the same distance and elevation, at azimuths
``az0 + 360 (i - 0.5) / N`` degrees about the world z axis (z up), so that no orbit view
repeats view 0. Each peer renders every view in a child process of its own
(:func:`time_views`, run by the script), and :func:`results` derives the per-view ratios,
their median and their worst view from the times alone.

Conventions: times in ms; ``sdf_speedup`` = sdfgrid frame / isosurface frame (higher is
better), ``mesh_ratio`` = isosurface frame / mesh frame (lower is better).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .scenes import CAMERA

# Issue 12, item 4: >= 3.5x sdfgrid and <= 1.0x the marching-cubes mesh, every view
TARGETS = dict(sdf_speedup=3.5, mesh_ratio=1.0)

# The peers: short name -> the core benchmark's peer name (study.bench.PEERS)
PEERS = {"isosurface": "isosurface macrocell (default: b2)",
         "sdfgrid": "sdfgrid analytic",
         "mesh": "mesh MC, face normals"}


def orbit(n: int, camera: dict = CAMERA) -> list[dict]:
    """``n + 1`` cameras: ``camera`` itself (view 0), then ``n`` around its target at its
    distance and elevation (see the module doc). Each a dict like :data:`CAMERA` with a
    ``name``."""
    o, t = np.array(camera["origin"], float), np.array(camera["target"], float)
    rel = o - t
    radius = math.hypot(rel[0], rel[1])
    az0 = math.degrees(math.atan2(rel[1], rel[0]))
    views = [dict(camera, name="README view (bench_core camera)")]
    for i in range(1, n + 1):
        az = az0 + 360.0 * (i - 0.5) / n
        a = math.radians(az)
        origin = [t[0] + radius * math.cos(a), t[1] + radius * math.sin(a), o[2]]
        views.append(dict(camera, origin=[round(v, 6) for v in origin],
                          name=f"orbit {i}: azimuth {az % 360:.1f} deg"))
    return views


def look_at(mi, view: dict):
    return mi.ScalarTransform4f().look_at(origin=view["origin"], target=view["target"],
                                          up=view["up"])


def time_views(mi, dr, scene, views, runs: int, warmup: int, steps_of=None) -> list[dict]:
    """Render ``scene`` from every view (its sensor moved through ``mi.traverse``):
    ``warmup`` untimed renders (the first compiles the view's kernel: the camera
    transform is a kernel literal in Mitsuba 3.9.1), then ``runs`` timed ones. Per view:
    ``times`` (ms), the render kernel's ``kernel_ms`` (``dr.kernel_history``'s
    execution time, median) and, with ``steps_of(rays)`` (the iso-surface's
    ``traversal_steps``), the loop steps of the pixel-centre rays."""
    from .report import jit_summary, lane_utilisation, render_ms
    from .scenes import pixel_rays
    params = mi.traverse(scene)
    out = []
    for view in views:
        params["sensor.to_world"] = look_at(mi, view)
        params.update()
        for _ in range(warmup):
            render_ms(mi, dr, scene)
        times, kernel, cpu = [], [], []
        for _ in range(runs):
            dr.kernel_history()
            c0 = cpu_ms()
            ms, _ = render_ms(mi, dr, scene)
            cpu.append(cpu_ms() - c0)
            times.append(ms)
            kernel.append(jit_summary(dr, dr.kernel_history())["execution_ms"])
        row = {"times": times, "cpu": cpu, "kernel_ms": float(np.median(kernel))}
        if steps_of is not None:
            rays = pixel_rays(mi, dr, scene.sensors()[0], scene.sensors()[0].film().size()[0])
            steps = np.array(steps_of(rays), dtype=np.float64)
            from ..isa import llvm_target
            width = llvm_target()["width"]
            row.update(steps_mean=float(steps.mean()),
                       steps_mean_walking=float(steps[steps > 0].mean()) if (steps > 0).any()
                       else 0.0,
                       steps_max=int(steps.max()), walking=float((steps > 0).mean()),
                       lane_util=lane_utilisation(steps, width))
        out.append(row)
    return out


def cpu_ms() -> float:
    """CPU time of this process so far (user + system, all threads), ms: on a machine
    shared with other jobs it carries their load far less than the wall clock."""
    import resource
    u = resource.getrusage(resource.RUSAGE_SELF)
    return (u.ru_utime + u.ru_stime) * 1e3


def results(times: dict, views: list) -> dict:
    """``times[isa][peer]`` -> list over views of lists of frame times (ms, all rounds);
    returns per ISA: per-view medians and ratios, the median and the worst view of each
    ratio, and the verdicts against :data:`TARGETS`."""
    out = {}
    for isa, peers in times.items():
        med = {p: [float(np.median(v)) for v in rows] for p, rows in peers.items()}
        r = {"median_ms": med, "views": [v["name"] for v in views]}
        iso = med.get("isosurface")
        if iso and "sdfgrid" in med:
            s = [a / b for a, b in zip(med["sdfgrid"], iso)]
            worst = int(np.argmin(s))
            r["sdf_speedup"] = dict(per_view=s, median=float(np.median(s)), worst=s[worst],
                                    worst_view=worst,
                                    ok=min(s) >= TARGETS["sdf_speedup"])
        if iso and "mesh" in med:
            m = [a / b for a, b in zip(iso, med["mesh"])]
            worst = int(np.argmax(m))
            r["mesh_ratio"] = dict(per_view=m, median=float(np.median(m)), worst=m[worst],
                                   worst_view=worst, ok=max(m) <= TARGETS["mesh_ratio"])
        out[isa] = r
    return out


def now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
