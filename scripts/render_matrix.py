"""Render every method x normals x traversal of the iso-surface, and compare two such runs.

The refactoring check of issue 11: the images of one git revision must be bit-identical
to those of another. ``--rev`` exports that revision of the repository (``git archive``)
to a temporary folder and renders there in a child process, so the code under test is
exactly the committed one::

    .venv/bin/python scripts/render_matrix.py --rev HEAD~3 --out /tmp/matrix_before
    .venv/bin/python scripts/render_matrix.py --out /tmp/matrix_after      # this tree
    .venv/bin/python scripts/render_matrix.py --compare /tmp/matrix_before /tmp/matrix_after

Scenes: BrainSmall at iso 40 (the benchmark placement of ``scripts/bench_core.py``) and a
41^3 Marschner-Lobb grid at iso 0.5, ``isodirect`` Phong shading with shadow rays (so
``hit_error`` and the spawned rays count too), ``RES`` x ``RES`` pixels, 1 sample per
pixel. Each image is one ``.npy`` file (float32, H x W x 3), named
``{scene}-{method}-{normals}-{traversal}.npy``. The script defines its scenes itself, so
that it runs unchanged on revisions from before the study package existed (the parent
process exports the revision with :func:`isomitsuba.study.report.export_revision`).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
METHODS = ("marmitt", "schwarze", "neubauer", "linear", "midpoint")
NORMALS = ("exact", "grid", "smooth")
TRAVERSALS = ("macrocell", "dda", "octree", "nested", "march")
RES = 96

# BrainSmall grid (X, Y, Z) -> world, and the benchmark camera (scripts/bench_core.py)
SCALE = 0.015748
BRAIN_TO_WORLD = [[0.0, 0.0, -SCALE, 41.5 * SCALE], [SCALE, 0.0, 0.0, -63.5 * SCALE],
                  [0.0, -SCALE, 0.0, 63.5 * SCALE], [0.0, 0.0, 0.0, 1.0]]
BRAIN_CAMERA = dict(origin=[1.6, -4.0, 1.2], target=[0.1, -0.1, 0.1], fov=24.0)
ML_CAMERA = dict(origin=[1.5, -3.5, 2.0], target=[0.0, 0.0, 0.0], fov=35.0)


def ml_volume(n: int, alpha: float = 0.25, f_m: float = 6.0) -> np.ndarray:
    """Marschner-Lobb at n^3 nodes on [-1, 1]^3, float32 (Z, Y, X)."""
    c = np.linspace(-1.0, 1.0, n)
    z, y, x = np.meshgrid(c, c, c, indexing="ij")
    r = np.sqrt(x * x + y * y)
    rho = np.cos(2 * np.pi * f_m * np.cos(np.pi * r / 2))
    return ((1 - np.sin(np.pi * z / 2) + alpha * (1 + rho)) / (2 * (1 + alpha))).astype(
        np.float32)


def scenes(mi):
    """(name, shape dict without the options, camera) of the two test scenes."""
    from isomitsuba.data import brainsmall_path
    n = 41
    s = 2.0 / (n - 1)
    ml_to_world = [[s, 0, 0, -1.0], [0, s, 0, -1.0], [0, 0, s, -1.0], [0, 0, 0, 1.0]]
    return [
        ("brain", {"type": "isosurface", "filename": brainsmall_path(), "iso": 40.0,
                   "to_world": mi.ScalarTransform4f(np.array(BRAIN_TO_WORLD, np.float32))},
         BRAIN_CAMERA),
        ("ml", {"type": "isosurface", "data": mi.TensorXf(ml_volume(n)), "iso": 0.5,
                "to_world": mi.ScalarTransform4f(np.array(ml_to_world, np.float32))},
         ML_CAMERA),
    ]


def render_all(out: Path, only: str | None = None) -> int:
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    print(f"isomitsuba from {Path(isomitsuba.__file__).parent}", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    count = 0
    for name, shape, cam in scenes(mi):
        for method in METHODS:
            for normals in NORMALS:
                for traversal in TRAVERSALS:
                    key = f"{name}-{method}-{normals}-{traversal}"
                    if only and only not in key:
                        continue
                    scene = mi.load_dict({
                        "type": "scene",
                        "integrator": {"type": "isodirect", "shading": "phong",
                                       "shadows": True},
                        "sensor": {"type": "perspective", "fov": cam["fov"],
                                   "to_world": mi.ScalarTransform4f().look_at(
                                       origin=cam["origin"], target=cam["target"],
                                       up=[0, 0, 1]),
                                   "sampler": {"type": "independent", "sample_count": 1},
                                   "film": {"type": "hdrfilm", "width": RES, "height": RES,
                                            "rfilter": {"type": "box"}}},
                        "light": {"type": "point", "position": [-2.0, -3.0, 3.0],
                                  "intensity": {"type": "rgb", "value": 30.0}},
                        "iso": {**shape, "method": method, "normals": normals,
                                "traversal": traversal,
                                "bsdf": {"type": "diffuse", "reflectance": {
                                    "type": "rgb", "value": [0.8, 0.6, 0.5]}}},
                    })
                    img = np.array(mi.render(scene, seed=0), dtype=np.float32)
                    np.save(out / f"{key}.npy", img)
                    count += 1
    print(f"{count} images in {out}", flush=True)
    return 0


def render_revision(rev: str, out: Path, only: str | None) -> int:
    """Export ``rev`` with git archive and render it in a child process."""
    from isomitsuba.study.report import export_revision
    with tempfile.TemporaryDirectory(prefix="isomitsuba-rev-") as tree:
        export_revision(REPO, rev, tree)
        env = dict(os.environ, PYTHONPATH=tree)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--out", str(out),
               "--tree", tree] + (["--only", only] if only else [])
        return subprocess.run(cmd, env=env, cwd=tree).returncode


def compare(a: Path, b: Path) -> int:
    names = sorted(p.name for p in a.glob("*.npy"))
    missing = sorted(set(names) ^ {p.name for p in b.glob("*.npy")})
    differ = []
    for name in names:
        if not (b / name).exists():
            continue
        x, y = np.load(a / name), np.load(b / name)
        if x.shape != y.shape or x.tobytes() != y.tobytes():
            diff = np.abs(x - y) if x.shape == y.shape else np.inf
            differ.append((name, int(np.count_nonzero(diff)), float(np.max(diff))))
    for name, n, m in differ:
        print(f"DIFFERS {name}: {n} values, max |diff| {m:.3g}")
    for name in missing:
        print(f"MISSING in one run: {name}")
    same = len(names) - len(differ) - len([m for m in missing if m in names])
    print(f"{same} of {len(names)} images bit-identical; {len(differ)} differ, "
          f"{len(missing)} missing")
    return 1 if differ or missing or not names else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, help="folder for the .npy images")
    ap.add_argument("--rev", help="git revision to render (default: this tree)")
    ap.add_argument("--only", help="render only images whose name contains this")
    ap.add_argument("--tree", help=argparse.SUPPRESS)      # the child's exported tree
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("A", "B"))
    args = ap.parse_args(argv)
    if args.compare:
        return compare(*args.compare)
    if args.out is None:
        ap.error("--out is required (or --compare A B)")
    if args.rev:
        return render_revision(args.rev, args.out, args.only)
    if args.tree:
        import isomitsuba
        if not Path(isomitsuba.__file__).resolve().is_relative_to(Path(args.tree).resolve()):
            raise SystemExit(f"render_matrix: imported isomitsuba from {isomitsuba.__file__}, "
                             f"not from the exported tree {args.tree}")
    return render_all(args.out, args.only)


if __name__ == "__main__":
    sys.exit(main())
