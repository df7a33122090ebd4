"""Differentiable iso-surfaces: agreement with central finite differences, what the
missing silhouette term costs, and the gradient's price; writes docs/differentiable.md.

    .venv/bin/python scripts/gradient_report.py [--out docs/differentiable.md]

Scenes: the ball of isomitsuba/study/gradcheck.py (40 x 40 pixels, one pixel-centre
ray per pixel) and scenes/brain.xml (BrainSmall, 256 x 256, 1 spp) for the timings.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

import isomitsuba

REPO = Path(__file__).resolve().parent.parent


def perturbations(G, n=24):
    g = np.linspace(-1, 1, n)
    z, _, x = np.meshgrid(g, g, g, indexing="ij")
    one = np.zeros((n, n, n))
    one[12, 3, 12] = 1
    return [G.iso_shift(h=1e-4), G.data_tangent(one, "one sample", h=1e-3),
            G.data_tangent(0.05 * np.cos(2 * x) * np.cos(3 * z), "smooth field", h=1e-2),
            G.translation(h=1e-4)]


def validation(mi, dr, G):
    rows = []
    for integrator, normals in [("isodirect", "exact"), ("isodirect", "grid"),
                                ("isodirect", "smooth"), ("isoaov", "exact"),
                                ("isoaov", "grid"), ("isopath", "exact")]:
        scene = G.ball_scene(mi, integrator, normals=normals, second=False)
        params = mi.traverse(scene)
        for p in perturbations(G):
            fd, minus, zero, plus = G.central_difference(mi, dr, scene, params, p)
            ad = G.forward_gradient(mi, dr, scene, params, p)
            mask = G.interior_mask(minus, zero, plus)
            frac, _ = G.agreement(fd, ad, mask)
            rows.append((integrator, normals, p.name, p.h, int(mask.sum()), frac))
    return rows


def silhouettes(mi, dr, G):
    """d(image sum)/d theta with and without the pixels whose hit set changes, for a
    translation of the front ball and a shift of its iso-value, two balls overlapping
    on screen (occlusion boundaries) and shadows on."""
    scene = G.ball_scene(mi, "isodirect", normals="grid", second=True, shadows=True)
    params = mi.traverse(scene)
    out = []
    for p in (G.translation(h=1e-2), G.iso_shift(h=1e-2)):
        fd, minus, zero, plus = G.central_difference(mi, dr, scene, params, p)
        ad = G.forward_gradient(mi, dr, scene, params, p)
        inner = G.interior_mask(minus, zero, plus)
        hit = zero[..., G.ALPHA] > 0.5
        edge = ~inner & (hit | (plus[..., G.ALPHA] > 0.5) | (minus[..., G.ALPHA] > 0.5))
        rgb = slice(0, 3)
        total_fd, total_ad = fd[..., rgb].sum(), ad[..., rgb].sum()
        out.append((p.name, p.h, int(edge.sum()), int(inner.sum()), float(total_fd),
                    float(total_ad), float(fd[inner][..., rgb].sum()),
                    float(ad[inner][..., rgb].sum()), float(fd[edge][..., rgb].sum()),
                    float(ad[edge][..., rgb].sum())))
    return out


def timings(mi, dr, repeats=5):
    """Median seconds of the primal render, the forward and the reverse pass, on
    BrainSmall with gradients on the iso-value and on all 1.4 M samples."""
    scene = mi.load_file(str(REPO / "scenes" / "brain.xml"), resx=256, resy=256)
    params = mi.traverse(scene)
    prefix = [k for k in params.keys() if k.endswith(".iso")][0][:-4]

    def primal():
        dr.eval(mi.render(scene, seed=0, spp=1))

    def reverse(keys):
        def run():
            for k in keys:
                dr.enable_grad(params[k])
            params.update()
            image = mi.render(scene, params, seed=0, spp=1)
            dr.backward(dr.sum(image, axis=None))
            dr.eval([dr.grad(params[k]) for k in keys])
            for k in keys:
                dr.disable_grad(params[k])
            params.update()
        return run

    def forward():
        theta = mi.Float(0.0)
        dr.enable_grad(theta)
        base = mi.Float(dr.detach(params[prefix + ".iso"]))
        params[prefix + ".iso"] = base + theta
        params.update()
        image = mi.render(scene, params, seed=0, spp=1)
        dr.forward(theta)
        dr.eval(dr.grad(image))
        params[prefix + ".iso"] = base
        params.update()

    def median(fn):
        fn()                                         # compile
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    return {"primal": median(primal), "forward (iso)": median(forward),
            "reverse (iso)": median(reverse([prefix + ".iso"])),
            "reverse (iso + samples)": median(reverse([prefix + ".iso", prefix + ".data"]))}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(REPO / "docs" / "differentiable.md"))
    args = parser.parse_args()
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    from isomitsuba.study import gradcheck as G

    rows, edges, times = validation(mi, dr, G), silhouettes(mi, dr, G), timings(mi, dr)
    lines = [
        "# Differentiable iso-surfaces",
        "",
        "Written by `scripts/gradient_report.py` "
        f"({time.strftime('%Y-%m-%d')}, {platform.machine()}, "
        "2 cores shared with other developers' jobs: timings are indicative). "
        "How the hit is attached: `isomitsuba/attach.py` (module docstring).",
        "",
        "## Use",
        "",
        "```python",
        "params = mi.traverse(scene)",
        "dr.enable_grad(params['ball.iso'])          # or ball.data, ball.to_world",
        "params.update()",
        "image = mi.render(scene, params)",
        "dr.backward(loss(image))                    # or dr.forward(...)",
        "dr.grad(params['ball.iso'])",
        "```",
        "",
        "`isodirect`, `isopath` and `isoaov` (depth, position, normal AOVs) differentiate",
        "through Mitsuba's default `render_forward` / `render_backward` (naive AD of the",
        "render): the traversal runs with AD suspended, and each iso-surface hit is",
        "re-attached by the implicit function theorem (`isomitsuba.attach`). Renders with",
        "gradients enabled are bit-identical to renders without (`tests/test_gradients.py`).",
        "`ball.data` is a float32 view of the samples, whatever their stored type: it becomes a",
        "float copy (4 bytes a sample) only when gradients are enabled on it and a render",
        "gathers it; iso-value and `to_world` gradients read the stored samples",
        "(`isomitsuba/parameters.py`).",
        "",
        "## Agreement with central finite differences, away from silhouettes",
        "",
        "Pixels whose centre ray hits the ball at -h, 0 and +h and whose 8 neighbours do",
        "too; a pixel channel agrees when |ad - fd| <= 2 % |fd| + 2 % max|ad|.",
        "",
        "| integrator | normals | perturbation | h | pixels | channels agreeing |",
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {i} | {n} | {p} | {h:g} | {m} | {100 * f:.2f} % |"
              for i, n, p, h, m, f in rows]
    lines += [
        "",
        "`exact` normals are the gradient of each cell's interpolant, which jumps across",
        "cell faces (the trilinear interpolant is only C0): a hit that crosses a face",
        "between -h and +h gives a finite difference of a jump, which the derivative",
        "rightly does not have. `grid` and `smooth` normals are continuous.",
        "",
        "## What the silhouettes cost (out of scope)",
        "",
        "Visibility changes (silhouettes, occlusion of one ball by the other, shadow",
        "edges) contribute a Dirac term to the derivative that the attachment does not",
        "sample. Two balls overlapping on screen, shadows on, `grid` normals; the",
        "derivative of the image sum (RGB), finite differences with h = 1e-2 (which",
        "integrate the jumps) against the attached gradient:",
        "",
        "| perturbation | h | edge pixels | interior pixels | d(sum)/dθ fd | ad | "
        "interior fd | interior ad | edge fd | edge ad |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {e[0]} | {e[1]:g} | {e[2]} | {e[3]} | " +
              " | ".join(f"{v:.4g}" for v in e[4:]) + " |" for e in edges]
    lines += [
        "",
        "On interior pixels the two agree; the edge pixels carry the difference: that",
        "share of the total derivative is what an optimisation of silhouettes would miss",
        "(an edge-sampling or reparameterisation term, not implemented).",
        "",
        "## Price",
        "",
        "BrainSmall (`scenes/brain.xml`, 256 x 256, 1 spp, `isodirect` Phong with",
        "shadows), median of 5 after a compiling run:",
        "",
        "| pass | seconds | / primal |",
        "|---|---|---|",
    ]
    lines += [f"| {k} | {v:.3f} | {v / times['primal']:.1f} |" for k, v in times.items()]
    lines += ["", "The forward and reverse passes include their own primal render (Mitsuba's",
              "naive AD records the whole render).", ""]
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
