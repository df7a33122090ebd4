#!/usr/bin/env python
"""Ground truth 1: the ``isosurface`` of a sampled sphere distance field vs Mitsuba's
native ``sphere``.

    .venv/bin/python scripts/groundtruth_sphere.py [--res 256] [--grids 16,32,64,128]

Field f(p) = R - |p| (positive inside: normals, which face the lower-value side, point
outwards), sampled on N^3 nodes over [-B, B]^3 (B = 1.2 R), iso = 0, vs ``sphere``
(radius R, centre 0). Both scenes share one camera; per pixel-centre ray the closest hit
comes from ``bridge.ray_intersect``. Writes docs/figures/gt_sphere_*.png and the sphere
section of docs/groundtruth.md.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from isomitsuba.study.groundtruth import compare_hits, error_maps_figure, first_hits, side_by_side
from isomitsuba.study.report import replace_section, table

REPO = Path(__file__).resolve().parent.parent

FIG = REPO / "docs" / "figures"
DOC = REPO / "docs" / "groundtruth.md"
R = 1.0
B = 1.2 * R
CAMERA = dict(origin=[0.0, -4.0, 1.5], target=[0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0], fov=35.0)


# ------------------------------------------------------------ shared helpers ------------

def update_section(name, text):
    """Replace (or append) the ``name`` section of docs/groundtruth.md between markers."""
    replace_section(DOC, name, text, title="Ground truth comparisons")


# ------------------------------------------------------------ sphere ------------------

def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--grids", default="16,32,64,128")
    p.add_argument("--pt-grid", type=int, default=32, help="grid of the path-traced pair")
    p.add_argument("--pt-res", type=int, default=256)
    p.add_argument("--spp", type=int, default=16)
    args = p.parse_args(argv)
    command = " ".join([".venv/bin/python scripts/groundtruth_sphere.py"] + list(sys.argv[1:] if argv is None else argv))

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    FIG.mkdir(parents=True, exist_ok=True)

    def base(res, spp, integrator):
        return {
            "type": "scene", "integrator": integrator,
            "sensor": {"type": "perspective", "fov": CAMERA["fov"],
                       "to_world": mi.ScalarTransform4f().look_at(origin=CAMERA["origin"], target=CAMERA["target"], up=CAMERA["up"]),
                       "sampler": {"type": "independent", "sample_count": spp},
                       "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"}}},
            "light": {"type": "point", "position": [2.0, -3.0, 4.0], "intensity": {"type": "rgb", "value": 30.0}},
            "env": {"type": "constant", "radiance": {"type": "rgb", "value": 0.05}},
        }

    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.4]}}

    def iso_shape(n):
        ax = np.linspace(-B, B, n)
        z, y, x = np.meshgrid(ax, ax, ax, indexing="ij")
        field = (R - np.sqrt(x * x + y * y + z * z)).astype(np.float32)
        h = 2 * B / (n - 1)
        return {"type": "isosurface", "data": mi.TensorXf(field), "iso": 0.0,
                "to_world": mi.ScalarTransform4f().translate([-B, -B, -B]).scale(h), "bsdf": bsdf}, h

    native = dict(base(args.res, 1, {"type": "isopath"}))
    native["shape"] = {"type": "sphere", "radius": R, "center": [0, 0, 0], "bsdf": bsdf}
    gt = first_hits(mi, dr, mi.load_dict(native), args.res)

    grids = [int(g) for g in args.grids.split(",")]
    rows, stats_all = [], []
    for n in grids:
        d = dict(base(args.res, 1, {"type": "isopath"}))
        d["shape"], h = iso_shape(n)
        t0 = time.perf_counter()
        hits = first_hits(mi, dr, mi.load_dict(d), args.res)
        dt, ang, mism, s = compare_hits(hits, gt, h)
        s["n"], s["h"], s["sec"] = n, h, time.perf_counter() - t0
        stats_all.append(s)
        error_maps_figure(FIG / f"gt_sphere_err_{n}.png", dt, ang, mism, h,
                          f"sphere R={R}: isosurface on {n}^3 nodes (h={h:.4g}) vs native sphere, {args.res}^2 pixel centres")
        rows.append([n, f"{h:.4g}", s["both"], s["only_iso"], s["only_native"],
                     f"{s['dt_med']:.3e}", f"{s['dt_p99']:.3e}", f"{s['dt_max']:.3e}",
                     f"{s['dt_med']/h:.3e}", f"{s['dt_p99']/h:.3e}", f"{s['dt_max']/h:.3e}",
                     f"{s['ang_mean']:.4f}", f"{s['ang_p99']:.4f}", f"{s['ang_max']:.4f}"])
        print(rows[-1], flush=True)

    # convergence orders (least squares slope of log err vs log h)
    hs = np.array([s["h"] for s in stats_all])
    def order(key):
        v = np.array([s[key] for s in stats_all])
        return float(np.polyfit(np.log(hs), np.log(np.maximum(v, 1e-30)), 1)[0])
    orders = {k: order(k) for k in ("dt_med", "dt_p99", "dt_max", "ang_mean")}

    fig, ax = plt.subplots(figsize=(7, 5))
    ns = np.array(grids, dtype=float)
    for key, lab in (("dt_med", "median depth err"), ("dt_p99", "p99 depth err"), ("dt_max", "max depth err")):
        ax.loglog(ns, [s[key] for s in stats_all], "o-", label=f"{lab} (world), slope vs h {orders[key]:.2f}")
    ax.loglog(ns, [s["ang_mean"] for s in stats_all], "s--", label=f"mean normal err (deg), slope vs h {orders['ang_mean']:.2f}")
    ref = stats_all[0]["dt_med"] * (ns / ns[0]) ** -2
    ax.loglog(ns, ref, "k:", label="O(h^2) reference")
    ax.set_xlabel("grid nodes per axis N"); ax.set_ylabel("error")
    ax.set_title("sphere: isosurface vs native sphere"); ax.legend(fontsize=8); ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout(); fig.savefig(FIG / "gt_sphere_convergence.png", dpi=90); plt.close(fig)

    # path-traced pair
    pt = {"type": "isopath", "max_depth": 4}
    d_iso = dict(base(args.pt_res, args.spp, pt)); d_iso["shape"], _ = iso_shape(args.pt_grid)
    d_nat = dict(base(args.pt_res, args.spp, pt)); d_nat["shape"] = native["shape"]
    img_i = np.array(mi.render(mi.load_dict(d_iso), seed=0))
    img_n = np.array(mi.render(mi.load_dict(d_nat), seed=0))
    mean_d, p99_d = side_by_side(FIG / "gt_sphere_pt.png", img_i, img_n,
                                 f"isosurface {args.pt_grid}^3 (isopath)", "native sphere (isopath)",
                                 f"isopath, {args.pt_res}^2, {args.spp} spp, max_depth 4, same seed")

    header = ["N", "h (world)", "px both hit", "iso only", "native only", "depth med (world)",
              "depth p99 (world)", "depth max (world)", "depth med (cells)", "depth p99 (cells)",
              "depth max (cells)", "normal mean (deg)", "normal p99 (deg)", "normal max (deg)"]
    text = f"""## Sphere distance field vs native `sphere`

Command: `{command}`

Field `R - |p|` (R = {R}, centre 0) on N^3 nodes over [-{B}, {B}]^3, iso 0, default
shape settings (marmitt, exact normals, macrocell), vs Mitsuba's `sphere` of radius {R}.
Camera: perspective fov {CAMERA['fov']}, origin {CAMERA['origin']}, target {CAMERA['target']};
{args.res}^2 pixel-centre rays, closest hit from `bridge.ray_intersect` in each scene.
Depth = hit distance t along the unit ray; cells = world error / h. Statistics over
pixels hit in both scenes.

{table(header, rows)}

Least-squares slopes of log(error) vs log(h): depth median {orders['dt_med']:.2f},
p99 {orders['dt_p99']:.2f}, max {orders['dt_max']:.2f}; mean normal error {orders['ang_mean']:.2f}.

Figures: `docs/figures/gt_sphere_convergence.png` (log-log errors vs N),
`docs/figures/gt_sphere_err_<N>.png` (depth error in cells, normal angle, mask mismatch).

Path-traced pair (`docs/figures/gt_sphere_pt.png`): isopath max_depth 4, {args.pt_res}^2,
{args.spp} spp, seed 0, grid {args.pt_grid}^3 vs native sphere; point light + constant
environment 0.05. Mean |difference| over RGB {mean_d:.4g}, p99 {p99_d:.4g} (linear radiance).
"""
    update_section("sphere", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
