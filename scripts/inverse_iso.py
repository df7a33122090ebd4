"""Inverse rendering of an iso-surface with Mitsuba's own tools: ``mi.ad.Adam`` over
``mi.traverse`` parameters, gradients through ``mi.render(scene, params)``.

    .venv/bin/python scripts/inverse_iso.py [--iterations 100] [--out docs/inverse.md]

Two problems on a blob (a ball with two bumps, 32^3 samples), three views (front, side,
top, 64 x 64, one pixel-centre ray per pixel), ``isodirect`` Phong under a point light:

(a) the iso-value: targets rendered at iso 0.30, the optimisation starts at 0.15;
(b) a smooth perturbation of the samples: ``data = base + sum_k c_k B_k`` with four
    smooth basis fields ``B_k`` (low cosines), targets at ``c* = (0.06, -0.05, 0.04,
    0.03)``, the optimisation starts at ``c = 0`` (Adam over ``c``; the samples are
    set through ``params['blob.data']`` each step).

The loss is the mean squared difference over the views; gradients miss the
silhouette terms (see docs/differentiable.md), so what drives the fit is the shading
and position of the visible surface. Writes the loss curves and before / after /
target images (``docs/inverse/``) to ``docs/inverse.md``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import isomitsuba

REPO = Path(__file__).resolve().parent.parent
N = 32
VIEWS = {"front": [0.2, -3.2, 0.6], "side": [3.2, 0.3, 0.5], "top": [0.3, 0.4, 3.2]}
ISO_TARGET, ISO_START = 0.30, 0.15
ISO_LR, FIELD_LR = 0.005, 0.005
C_TARGET = np.array([0.06, -0.05, 0.04, 0.03])


def fields():
    """(blob, basis): the base samples and the four smooth basis fields, (Z, Y, X)."""
    g = np.linspace(-1, 1, N)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    r = np.sqrt(x ** 2 + y ** 2 + z ** 2)
    blob = (1 - r + 0.25 * np.exp(-((x - 0.5) ** 2 + y ** 2 + (z - 0.3) ** 2) / 0.08)
            + 0.2 * np.exp(-((x + 0.3) ** 2 + (y + 0.4) ** 2 + (z + 0.4) ** 2) / 0.06))
    basis = [np.cos(np.pi * x / 2) * np.cos(np.pi * z / 2), np.sin(np.pi * x / 2),
             np.sin(np.pi * z / 2), np.cos(np.pi * y)]
    return blob.astype(np.float32), [b.astype(np.float32) for b in basis]


def scene(mi, blob):
    sensors = {f"view_{name}": {
        "type": "perspective", "fov": 45,
        "to_world": mi.ScalarTransform4f().look_at(
            origin=o, target=[0, 0, 0], up=[0, 1, 0] if name == "top" else [0, 0, 1]),
        "film": {"type": "hdrfilm", "width": 64, "height": 64, "rfilter": {"type": "box"}},
        "sampler": {"type": "stratified", "sample_count": 1, "jitter": False}}
        for name, o in VIEWS.items()}
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "isodirect", "shadows": False},
        "light": {"type": "point", "position": [1.5, -2.5, 3], "intensity": 20},
        **sensors,
        "blob": {"type": "isosurface", "data": mi.TensorXf(blob), "iso": ISO_TARGET,
                 "normals": "grid",
                 "to_world": mi.ScalarTransform4f().translate(-1).scale(2 / (N - 1)),
                 "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                             "value": [0.7, 0.6, 0.5]}}}})


def renders(mi, s, params=None, seed=0):
    return [mi.render(s, params, sensor=i, seed=seed, spp=1) for i in range(len(VIEWS))]


def optimise(mi, dr, s, params, targets, variable, start, apply, iterations, lr):
    """Adam on ``variable`` (initial value ``start``); ``apply(opt)`` writes it into
    ``params``. Returns (loss per iteration, value per iteration, seconds)."""
    opt = mi.ad.Adam(lr=lr)
    opt[variable] = start
    losses, values = [], []
    t0 = time.perf_counter()
    for it in range(iterations):
        apply(opt)
        params.update()
        images = renders(mi, s, params, seed=it)
        loss = sum(dr.mean(dr.square(img - ref), axis=None)
                   for img, ref in zip(images, targets)) / len(targets)
        dr.backward(loss)
        opt.step()
        losses.append(float(np.array(loss).ravel()[0]))
        values.append(np.array(opt[variable]).ravel().copy())
    apply(opt)
    params.update()
    return losses, values, time.perf_counter() - t0


def save_row(mi, images, path):
    row = np.concatenate([np.clip(np.array(i)[..., :3], 0, None) for i in images], axis=1)
    mi.util.write_bitmap(str(path), row)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=100)
    parser.add_argument("--out", default=str(REPO / "docs" / "inverse.md"))
    args = parser.parse_args()
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    out = Path(args.out)
    img_dir = out.parent / "inverse"
    img_dir.mkdir(parents=True, exist_ok=True)
    blob, basis = fields()
    s = scene(mi, blob)
    params = mi.traverse(s)
    lines = ["# Inverse rendering of iso-surfaces", "",
             f"Written by `scripts/inverse_iso.py --iterations {args.iterations}` "
             f"({time.strftime('%Y-%m-%d')}; 2 shared cores). `mi.ad.Adam` over "
             "`mi.traverse` parameters, gradients through `mi.render(scene, params)` and "
             "`dr.backward` (isodirect, grid normals, three 64 x 64 views; silhouettes "
             "are not differentiated, docs/differentiable.md).", ""]

    # ---------------- (a) the iso-value
    targets = renders(mi, s)
    save_row(mi, targets, img_dir / "iso_target.png")
    params["blob.iso"] = ISO_START
    params.update()
    save_row(mi, renders(mi, s), img_dir / "iso_before.png")

    def apply_iso(opt):
        opt["iso"] = dr.clip(opt["iso"], 0.05, 0.6)
        params["blob.iso"] = opt["iso"]

    losses, values, seconds = optimise(mi, dr, s, params, targets, "iso",
                                       mi.Float(ISO_START), apply_iso, args.iterations,
                                       lr=ISO_LR)
    save_row(mi, renders(mi, s), img_dir / "iso_after.png")
    iso_found = float(values[-1][0])
    lines += ["## (a) The iso-value", "",
              f"Target {ISO_TARGET}, start {ISO_START}: after {args.iterations} Adam "
              f"steps (lr {ISO_LR}) iso = **{iso_found:.4f}** (error "
              f"{abs(iso_found - ISO_TARGET):.2g}), loss {losses[0]:.3g} -> "
              f"{losses[-1]:.3g}, {seconds:.1f} s.", "",
              "| | front, side, top |", "|---|---|",
              "| before | ![](inverse/iso_before.png) |",
              "| after | ![](inverse/iso_after.png) |",
              "| target | ![](inverse/iso_target.png) |", "",
              "| iteration | loss | iso |", "|---|---|---|"]
    lines += [f"| {i} | {losses[i]:.4g} | {values[i][0]:.4f} |"
              for i in range(0, args.iterations, max(1, args.iterations // 12))]
    lines += [f"| {args.iterations - 1} | {losses[-1]:.4g} | {values[-1][0]:.4f} |", ""]

    # ---------------- (b) a smooth perturbation of the samples
    params["blob.iso"] = ISO_TARGET
    base = mi.TensorXf(blob)
    basis_dr = [mi.TensorXf(b) for b in basis]

    def data_of(c):
        data = mi.TensorXf(base)
        for k, b in enumerate(basis_dr):
            data = data + dr.gather(mi.Float, c, k) * b
        return data

    params["blob.data"] = data_of(mi.Float(C_TARGET))
    params.update()
    targets = renders(mi, s)
    save_row(mi, targets, img_dir / "field_target.png")
    params["blob.data"] = base
    params.update()
    save_row(mi, renders(mi, s), img_dir / "field_before.png")

    def apply_field(opt):
        params["blob.data"] = data_of(opt["c"])

    losses, values, seconds = optimise(mi, dr, s, params, targets, "c",
                                       mi.Float(np.zeros(len(basis))), apply_field,
                                       args.iterations, lr=FIELD_LR)
    save_row(mi, renders(mi, s), img_dir / "field_after.png")
    c_found = values[-1]
    lines += ["## (b) A smooth perturbation of the samples", "",
              "`data = base + sum_k c_k B_k`, four smooth basis fields (cos(pi x/2) "
              "cos(pi z/2), sin(pi x/2), sin(pi z/2), cos(pi y)); Adam over `c` "
              f"(lr {FIELD_LR}), the samples written through `params['blob.data']` each step.",
              "",
              f"Target c* = {np.round(C_TARGET, 4).tolist()}, start 0: found "
              f"c = **{np.round(c_found, 4).tolist()}** (max error "
              f"{np.abs(c_found - C_TARGET).max():.2g}), loss {losses[0]:.3g} -> "
              f"{losses[-1]:.3g}, {seconds:.1f} s.", "",
              "| | front, side, top |", "|---|---|",
              "| before | ![](inverse/field_before.png) |",
              "| after | ![](inverse/field_after.png) |",
              "| target | ![](inverse/field_target.png) |", "",
              "| iteration | loss | c |", "|---|---|---|"]
    lines += [f"| {i} | {losses[i]:.4g} | {np.round(values[i], 4).tolist()} |"
              for i in range(0, args.iterations, max(1, args.iterations // 12))]
    lines += [f"| {args.iterations - 1} | {losses[-1]:.4g} | "
              f"{np.round(values[-1], 4).tolist()} |", ""]
    out.write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
