#!/usr/bin/env python
"""Methods report: speed and accuracy of every intersection method, normal estimator and
traversal of the ``isosurface`` shape, and the study's figures regenerated.

One command::

    .venv/bin/python scripts/report_methods.py [--res 512] [--rounds 5] [--stride 1]

For each data set

- BrainSmall (VolPack MRI head, 128 x 128 x 84 nodes) at iso 35 (skin) and iso 65 (a
  noisy inner surface), with ``scripts/bench_core.py``'s camera, light and placement;
- the Marschner-Lobb test signal sampled at 41^3 and 128^3 nodes, iso 0.5,

and for each configuration (methods x normals with the default macrocell traversal;
traversals with ``marmitt``, plus the stepping ray with ``midpoint`` / ``linear`` as in the
study and at two more step sizes; ``neubauer`` with 1, 2, 3 and 8 iterations;
``schwarze`` at eps = 1e-9 ... 1e-1) it measures

- ms/frame at ``res x res`` (``isodirect`` Phong, 1 spp, shadows off): the median of
  ``--rounds`` timed renders after two warm-ups, the configurations of a data set timed in
  interleaved rounds (a fresh random order per round) in one process;
- loop steps per ray (``IsoSurface.traversal_steps``) and the SIMD lane utilisation they
  predict for packets of consecutive pixels;
- hit/miss disagreements and depth errors (cells) against the float64 reference
  (:func:`isomitsuba.reference.first_hit_world`, no code shared with the renderer) on the
  pixel-centre camera rays (every ``--stride``-th pixel along x and y);
- normal angle errors against the analytic gradient: of the Marschner-Lobb signal itself,
  or on BrainSmall of the trilinear interpolant (:func:`isomitsuba.reference.gradient`),
  at the reference hit point;

and writes ``docs/results-methods.md`` with the tables and the figures in
``docs/figures/``: ``fig23_methods.png``, ``fig24_normals.png``,
``fig22_schwarze_eps.png``, ``fig_traversal_timing.png``, ``speed_vs_error.png``.

Conventions
-----------
- Volume tensors are (Z, Y, X); points (X, Y, Z). Grid space: node (i, j, k) at (i, j, k).
- Marschner-Lobb is node-centred on [-1, 1]^3: node i of N at x = -1 + 2 i / (N - 1);
  its world frame *is* that cube (grid -> world: scale 2 / (N - 1), translate -1).
- Depth errors are in cells: ``|t - t_ref| * |to_grid . d|``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from isomitsuba.cell import METHODS
from isomitsuba.normals import NORMALS
from isomitsuba.study import scenes as sc
from isomitsuba.traversal import TRAVERSALS
from isomitsuba.study.fields import ML_ALPHA, ML_FM, ml_gradient, ml_to_world, ml_volume
from isomitsuba.study.report import (lane_utilisation, machine_info, pareto, print_times,
                                     render_ms, run_timed_child, simd_width, table,
                                     to_srgb8)
from isomitsuba.study.scenes import pixel_rays

REPO = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------ Constants -----------

ML_ISO = 0.5
ML_CAMERA = dict(origin=[2.6, -3.4, 2.6], target=[0.0, 0.0, -0.1], up=[0.0, 0.0, 1.0],
                 fov=30.0)
ML_LIGHT = dict(position=[-2.5, -4.0, 5.0], intensity=60.0)
BRAIN_ISOS = (35.0, 65.0)
SCHWARZE_EPS = tuple(10.0 ** e for e in range(-9, 0))
NEUBAUER_ITERATIONS = (1, 2, 3, 8)
MARCH_STEPS = (0.25, 0.5, 1.0)      # cells; 0.5 is the shape's default
GRAZING_COS = 0.05                  # as scripts/bench_core.py counts grazing rays
# The study's traversal timings: 512^2 on a 1.5 GHz laptop (seconds per frame)
STUDY_SECONDS = {"march": 180.0, "octree": 14.0, "nested": 10.0}
DEFAULTS = dict(method="marmitt", normals="exact", traversal="macrocell")
FIGURES = ("fig23_methods.png", "fig24_normals.png", "fig22_schwarze_eps.png",
           "fig_traversal_timing.png", "speed_vs_error.png")


# ------------------------------------------------------------------ Data sets -----------

@dataclass
class Dataset:
    """One volume and iso-value, placed in world space, with its camera and light."""
    key: str                      # short name, for --datasets and file names
    title: str
    values: np.ndarray            # float32 (Z, Y, X), exactly what the renderer reads
    iso: float
    to_world: np.ndarray          # grid -> world, 4 x 4
    camera: dict
    light: dict
    gradient_world: object = None  # analytic gradient at world points, or None (trilinear)
    note: str = ""


def make_datasets(keys=None) -> list:
    """The report's data sets (those named in ``keys``, all when None)."""
    wanted = None if keys is None else set(keys)
    out = []
    if wanted is None or {"brain35", "brain65"} & wanted:
        from isomitsuba.data import brainsmall_path
        from isomitsuba.volume import read_volume
        brain = read_volume(brainsmall_path()).data.astype(np.float32)
        for iso in BRAIN_ISOS:
            key = f"brain{iso:g}"
            if wanted is None or key in wanted:
                out.append(Dataset(key, f"BrainSmall iso {iso:g}", brain, iso, sc.BRAIN_TO_WORLD,
                                   sc.CAMERA, sc.LIGHT, None,
                                   "normals against the gradient of the trilinear interpolant"))
    for n in (41, 128):
        key = f"ml{n}"
        if wanted is None or key in wanted:
            out.append(Dataset(key, f"Marschner-Lobb {n}^3", ml_volume(n), ML_ISO,
                               ml_to_world(n), ML_CAMERA, ML_LIGHT, ml_gradient,
                               "normals against the analytic gradient of the signal"))
    return out


# ------------------------------------------------------------------ Configurations ------

@dataclass
class Config:
    """One shape configuration; ``groups`` says which tables and figures use it."""
    params: dict
    groups: set = field(default_factory=set)

    @property
    def full(self) -> dict:
        return {**DEFAULTS, **self.params}

    @property
    def label(self) -> str:
        p = self.full
        m = p["method"]
        if m == "neubauer":
            m += f"(it={p.get('iterations', 3)})"
        elif m == "schwarze":
            m += f"(eps={p.get('eps', 1e-5):.0e})"
        t = p["traversal"]
        if t == "march":
            t += f"(step={p.get('step', 0.5):g})"
        return f"{m}/{p['normals']}/{t}"

    @property
    def family(self) -> str:
        p = self.full
        if p["traversal"] != "macrocell":
            return "march" if p["traversal"] == "march" else "traversal"
        return p["method"]


def make_configs(labels=None) -> list:
    """Every configuration of the report, each once (groups merged), in table order."""
    found = {}

    def add(group, **params):
        cfg = Config({k: v for k, v in params.items() if DEFAULTS.get(k) != v})
        key = cfg.label
        if key not in found:
            found[key] = cfg
        found[key].groups.add(group)

    for m in METHODS:
        for n in NORMALS:
            add("methods_normals", method=m, normals=n)
    for t in TRAVERSALS:
        if t != "march":                      # march: its step sizes, below
            add("traversal", traversal=t)
    for step in MARCH_STEPS:
        add("traversal", traversal="march", step=step) if step != 0.5 else \
            add("traversal", traversal="march")
    for m in ("midpoint", "linear"):
        add("traversal", traversal="march", method=m)
    for it in NEUBAUER_ITERATIONS:
        add("neubauer", method="neubauer", iterations=it) if it != 3 else \
            add("neubauer", method="neubauer")
    for eps in SCHWARZE_EPS:
        add("schwarze", method="schwarze", eps=eps) if abs(eps - 1e-5) > 1e-12 else \
            add("schwarze", method="schwarze")
    cfgs = list(found.values())
    if labels is not None:
        cfgs = [c for c in cfgs if c.label in set(labels)]
        missing = set(labels) - {c.label for c in cfgs}
        if missing:
            raise SystemExit(f"unknown configuration(s): {', '.join(sorted(missing))}; "
                             f"known: {', '.join(c.label for c in found.values())}")
    return cfgs


# ------------------------------------------------------------------ Scenes and rays -----

def scene_dict(mi, ds: Dataset, cfg: Config, res: int) -> dict:
    """bench_core's scene (isodirect Phong, shadows off, 1 spp) with this data set's
    camera and light and one iso-surface of configuration ``cfg``."""
    d = sc.scene_dict(mi, res)
    cam = ds.camera
    d["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(
        origin=cam["origin"], target=cam["target"], up=cam["up"])
    d["sensor"]["fov"] = cam["fov"]
    d["light"]["position"] = ds.light["position"]
    d["light"]["intensity"] = {"type": "rgb", "value": ds.light["intensity"]}
    d["shape"] = {"type": "isosurface", "data": mi.TensorXf(ds.values), "iso": ds.iso,
                  "to_world": sc.transform4f(mi, ds.to_world), "bsdf": sc.bsdf_dict(),
                  **cfg.params}
    return d




def subset_mask(res: int, stride: int) -> np.ndarray:
    """Pixels that get a reference: every stride-th along x and y (flat, row-major)."""
    y, x = np.divmod(np.arange(res * res), res)
    return (x % stride == 0) & (y % stride == 0)


@dataclass
class Reference:
    """Float64 reference on the subset of camera rays."""
    sel: np.ndarray               # flat indices of the pixels with a reference
    t: np.ndarray                 # world t (inf: no hit)
    cells_per_t: np.ndarray       # |to_grid . d|
    normal: np.ndarray            # reference world normal at the hit (nan where no hit)
    cos: np.ndarray               # |cos| between the ray and the gradient at the hit
    seconds: float
    floor_angles: object = None   # Marschner-Lobb: trilinear vs analytic gradient (deg)


def compute_reference(ds: Dataset, o: np.ndarray, d: np.ndarray, maxt: np.ndarray,
                      sel: np.ndarray) -> Reference:
    """First hits (float64, :mod:`isomitsuba.reference`) and reference normals."""
    from isomitsuba import reference
    to_grid = np.linalg.inv(ds.to_world)
    m = to_grid[:3, :3]
    o, d, maxt = o[sel], d[sel], maxt[sel]
    t0 = time.perf_counter()
    t = reference.first_hit_world(ds.values, ds.iso, o, d, to_grid, tmax=maxt)
    seconds = time.perf_counter() - t0
    o_g = o @ m.T + to_grid[:3, 3]
    d_g = d @ m.T
    hit = np.isfinite(t)
    p_g = o_g[hit] + t[hit, None] * d_g[hit]
    normal = np.full((len(t), 3), np.nan)
    cos = np.full(len(t), np.nan)
    floor = None
    if hit.any():
        g_grid = reference.gradient(ds.values, p_g)
        # Normals face the lower-value side: n = -grad; the gradient in world space is
        # M^T grad_grid (M = to_grid), or the signal's own analytic gradient
        g_tri = g_grid @ m
        g_tri /= np.linalg.norm(g_tri, axis=1, keepdims=True)
        if ds.gradient_world is None:
            g_w = g_tri
        else:
            g_w = ds.gradient_world(p_g @ ds.to_world[:3, :3].T + ds.to_world[:3, 3])
            g_w /= np.linalg.norm(g_w, axis=1, keepdims=True)
            floor = np.degrees(np.arccos(np.clip(np.sum(g_tri * g_w, axis=1), -1, 1)))
        normal[hit] = -g_w
        cos[hit] = np.abs(np.sum(g_grid * d_g[hit], axis=1)) / np.maximum(
            np.linalg.norm(g_grid, axis=1) * np.linalg.norm(d_g[hit], axis=1), 1e-300)
    return Reference(sel, t, np.linalg.norm(d_g, axis=1), normal, cos, seconds, floor)


# ------------------------------------------------------------------ Statistics ----------

def accuracy(ref: Reference, t: np.ndarray, n: np.ndarray) -> dict:
    """Hit/miss disagreements, depth errors (cells) and normal angle errors (degrees) of
    a renderer's ``t`` and world normals ``n`` on the reference's rays."""
    t, n = t[ref.sel], n[ref.sel]
    hr, hp = np.isfinite(ref.t), np.isfinite(t)
    both = hr & hp
    err = np.abs(t[both] - ref.t[both]) * ref.cells_per_t[both]
    nn = n[both] / np.maximum(np.linalg.norm(n[both], axis=1, keepdims=True), 1e-30)
    ang = np.degrees(np.arccos(np.clip(np.sum(nn * ref.normal[both], axis=1), -1, 1)))
    lost, extra = hr & ~hp, hp & ~hr
    out = dict(rays=len(t), ref_hits=int(hr.sum()), hits=int(hp.sum()),
               lost=int(lost.sum()), extra=int(extra.sum()),
               lost_grazing=int(np.sum(ref.cos[lost] < GRAZING_COS)),
               both=int(both.sum()), far=int(np.sum(err > 1.0)))
    out["dis"] = out["lost"] + out["extra"]
    out["dis_pct"] = 100.0 * out["dis"] / max(out["rays"], 1)
    near = err[err <= 1.0]
    if both.any():
        out.update(med=float(np.median(err)), rms=float(np.sqrt(np.mean(err ** 2))),
                   p99=float(np.percentile(err, 99)), max=float(err.max()),
                   ang_mean=float(np.mean(ang)), ang_max=float(np.max(ang)))
    else:
        out.update(med=None, rms=None, p99=None, max=None, ang_mean=None, ang_max=None)
    if len(near):       # the root placement alone: rays within a cell of the reference
        out.update(rms_near=float(np.sqrt(np.mean(near ** 2))),
                   p99_near=float(np.percentile(near, 99)))
    else:
        out.update(rms_near=None, p99_near=None)
    return out


def error_maps(ref: Reference, res: int, stride: int, t: np.ndarray, n: np.ndarray):
    """Per-pixel maps on the reference grid: depth error (cells; nan where not both hit),
    normal angle error (degrees), and disagreements (+1 lost, -1 extra)."""
    t = t[ref.sel]
    m = (res + stride - 1) // stride
    hr, hp = np.isfinite(ref.t), np.isfinite(t)
    both = hr & hp
    depth = np.full(len(t), np.nan)
    depth[both] = np.abs(t[both] - ref.t[both]) * ref.cells_per_t[both]
    nn = n[ref.sel] / np.maximum(np.linalg.norm(n[ref.sel], axis=1, keepdims=True), 1e-30)
    ang = np.full(len(t), np.nan)
    ang[both] = np.degrees(np.arccos(np.clip(np.sum(nn[both] * ref.normal[both], axis=1),
                                             -1, 1)))
    dis = np.zeros(len(t), np.int8)
    dis[hr & ~hp], dis[hp & ~hr] = 1, -1
    return (depth.reshape(m, m).astype(np.float32), ang.reshape(m, m).astype(np.float32),
            dis.reshape(m, m))




# ------------------------------------------------------------------ Measurement ---------



def run_dataset(mi, dr, ds: Dataset, configs: list, res: int, rounds: int, stride: int,
                width: int, log=print, seed: int = 1, alone=None, stat: str = "min") -> dict:
    """Build, time and check every configuration on one data set.

    Returns ``{"reference": Reference, "configs": {label: result}}``, each result with
    ``times`` (ms), ``first_ms``, ``steps_mean``, ``steps_max``, ``lanes``, ``acc``
    (see :func:`accuracy`), ``image`` (sRGB uint8) and the error maps. ``alone()``, if
    given, runs half-way through the timed rounds (its result is returned as
    ``alone_ms``), so that it sees the same machine load. ``ms`` is the statistic
    ``stat`` (``min`` or ``median``) of the timed renders, the one rankings use.
    """
    from isomitsuba.integrators import bridge

    # ---- Build every scene first: Dr.Jit dispatches BSDF / emitter calls over all live
    # instances, so a render kernel changes (and recompiles) when another scene is built.
    # Then render each once (JIT compile) and run one untimed interleaved round.
    scenes, out = {}, {}
    for cfg in configs:
        t0 = time.perf_counter()
        scenes[cfg.label] = mi.load_dict(scene_dict(mi, ds, cfg, res))
        out[cfg.label] = dict(cfg=cfg, build_ms=(time.perf_counter() - t0) * 1e3, times=[])
    for label, scene in scenes.items():
        first, img = render_ms(mi, dr, scene)
        out[label].update(first_ms=first, image=to_srgb8(img))
    for scene in scenes.values():
        render_ms(mi, dr, scene)
    log(f"  {ds.key}: {len(configs)} scenes built and warmed up")

    # ---- Timed renders: interleaved rounds, a fresh order each round
    rng = np.random.default_rng(seed)
    labels = list(scenes)
    load = [os.getloadavg()[0]]
    alone_ms = None
    for i in range(rounds):
        if alone is not None and i == rounds // 2:
            alone_ms = alone()
        for k in rng.permutation(len(labels)):
            out[labels[k]]["times"].append(render_ms(mi, dr, scenes[labels[k]])[0])
    load.append(os.getloadavg()[0])
    for r in out.values():
        r["median_ms"] = float(np.median(r["times"]))
        r["ms"] = float(np.min(r["times"])) if stat == "min" else r["median_ms"]

    # ---- Reference on the camera's pixel-centre rays
    rays = pixel_rays(mi, dr, scenes[labels[0]].sensors()[0], res)
    o = np.array(rays.o, dtype=np.float64).T
    d = np.array(rays.d, dtype=np.float64).T
    maxt = np.array(rays.maxt, dtype=np.float64)
    ref = compute_reference(ds, o, d, maxt, np.nonzero(subset_mask(res, stride))[0])
    log(f"  {ds.key}: reference {ref.seconds:.1f} s for {len(ref.t)} rays, "
        f"{int(np.isfinite(ref.t).sum())} hits")

    # ---- Hits, normals and loop steps of every configuration
    for label, scene in scenes.items():
        surf = bridge.isosurfaces(scene)[0]
        si = bridge.ray_intersect(scene, rays, [surf])
        steps = surf.traversal_steps(rays)
        dr.eval(si.t, si.n, steps)
        t = np.array(si.t, dtype=np.float64)
        n = np.array(si.n, dtype=np.float64).T
        st = np.array(steps, dtype=np.float64)
        r = out[label]
        entered = st > 0
        r["steps_mean"] = float(st[entered].mean()) if entered.any() else 0.0
        r["steps_max"] = int(st.max())
        r["lanes"] = lane_utilisation(st, width)
        r["acc"] = accuracy(ref, t, n)
        r["depth_map"], r["angle_map"], r["dis_map"] = error_maps(ref, res, stride, t, n)
    del scenes
    return {"dataset": ds, "reference": ref, "configs": out, "alone_ms": alone_ms,
            "load": load, "stat": f"{stat} of {rounds}"}


# ------------------------------------------------------------------ Formatting ----------

def fe(x, spec=".2e"):
    return "n/a" if x is None else format(x, spec)


def main_table(res_ds: dict) -> str:
    rows = []
    for label, r in res_ds["configs"].items():
        a = r["acc"]
        rows.append([label, f"{r['median_ms']:.1f}", f"{min(r['times']):.1f}",
                     f"{r['steps_mean']:.1f}",
                     f"{r['lanes']:.2f}",
                     f"{a['dis']} ({a['dis_pct']:.3f}%)", f"{a['lost']} / {a['extra']}",
                     str(a["far"]),
                     fe(a["med"]), fe(a["rms"]), fe(a["p99"]), fe(a["max"]),
                     fe(a["ang_mean"], ".3g"), fe(a["ang_max"], ".3g")])
    return table(["configuration (method/normals/traversal)", "ms/frame (median)", "min ms",
                     "steps/ray",
                     "lanes", "hit/miss disagree", "lost / extra", "off > 1 cell",
                     "depth med (cells)",
                     "RMS", "p99", "max", "normal mean (deg)", "normal max (deg)"], rows)


def find(res_ds: dict, **params):
    """The result of the configuration with exactly these non-default parameters."""
    label = Config({k: v for k, v in params.items() if DEFAULTS.get(k) != v}).label
    return res_ds["configs"].get(label)


# ------------------------------------------------------------------ Figures -------------

def _stat(results: dict) -> str:
    """Which statistic of the timed renders the figures show, e.g. 'min of 15'."""
    return next(iter(results.values()))["stat"] if results else ""


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _ms_ticks(axis):
    """Readable ticks on a log ms axis that may span less than a decade: 1, 2, 5 x 10^k."""
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter
    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_formatter(NullFormatter())


def _overlay(img: np.ndarray, dis: np.ndarray, stride: int) -> np.ndarray:
    """The render with disagreeing pixels marked: red = lost hit, cyan = extra hit."""
    out = img.copy()
    ys, xs = np.nonzero(dis)
    for y, x, v in zip(ys, xs, dis[ys, xs]):
        out[y * stride:(y + 1) * stride, x * stride:(x + 1) * stride] = \
            (255, 0, 0) if v > 0 else (0, 255, 255)
    return out


def _crop_box(res: int, frac=(0.30, 0.30, 0.25)):
    """A square crop (x0, y0, size) in pixels, given as fractions of the image."""
    return int(frac[0] * res), int(frac[1] * res), max(int(frac[2] * res), 4)


def fig_methods(results: dict, folder: Path, stride: int) -> str | None:
    """Fig. 23: the intersection methods side by side (renders, crops, error maps)."""
    methods = [("marmitt", {}), ("midpoint", {}), ("linear", {}),
               ("neubauer", {}), ("schwarze", {})]
    rows = [k for k in ("brain35", "brain65", "ml41") if k in results]
    cols = [(m, p) for m, p in methods if any(find(results[k], method=m, **p) for k in rows)]
    if not rows or not cols:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2 * len(rows), len(cols), figsize=(3.0 * len(cols) + 1,
                                                                3.2 * 2 * len(rows)),
                             squeeze=False, layout="constrained")
    im = None
    for i, key in enumerate(rows):
        for j, (m, p) in enumerate(cols):
            r = find(results[key], method=m, **p)
            ax_img, ax_err = axes[2 * i, j], axes[2 * i + 1, j]
            for ax in (ax_img, ax_err):
                ax.set_xticks([]), ax.set_yticks([])
            if r is None:
                continue
            a = r["acc"]
            ax_img.imshow(_overlay(r["image"], r["dis_map"], stride))
            ax_img.set_title(f"{results[key]['dataset'].title}\n{r['cfg'].label}\n"
                             f"{r['ms']:.1f} ms, {a['dis']} disagree", fontsize=8)
            err = np.log10(np.maximum(r["depth_map"], 1e-9))
            im = ax_err.imshow(err, vmin=-7, vmax=0, cmap="magma")
            ax_err.set_title(f"log10 depth error (cells)\nRMS {fe(a['rms'])}, "
                             f"max {fe(a['max'])}", fontsize=8)
        if im is not None:
            fig.colorbar(im, ax=axes[2 * i + 1, :].tolist(), shrink=0.9,
                         label="log10 |t - t_ref| (cells)")
    fig.suptitle("Fig. 23: intersection methods (normals exact, traversal macrocell); "
                 "red = reference hit lost, cyan = extra hit", fontsize=10)
    path = folder / "fig23_methods.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def fig_normals(results: dict, folder: Path, stride: int) -> str | None:
    """Fig. 24: the normal estimators (renders, zoomed crops, angle error maps)."""
    rows = [k for k in ("brain35", "ml41", "ml128") if k in results]
    normals = [n for n in ("exact", "grid", "smooth")
               if any(find(results[k], normals=n) for k in rows)]
    if not rows or not normals:
        return None
    plt = _plt()
    fig, axes = plt.subplots(3 * len(rows), len(normals),
                             figsize=(3.2 * len(normals) + 1, 3.3 * 3 * len(rows)),
                             squeeze=False, layout="constrained")
    crop = {"brain35": (0.40, 0.18, 0.22), "ml41": (0.36, 0.30, 0.28),
            "ml128": (0.36, 0.30, 0.28)}
    im = None
    for i, key in enumerate(rows):
        for j, nm in enumerate(normals):
            r = find(results[key], normals=nm)
            axs = axes[3 * i:3 * i + 3, j]
            for ax in axs:
                ax.set_xticks([]), ax.set_yticks([])
            if r is None:
                continue
            img = r["image"]
            res = img.shape[0]
            x0, y0, s = _crop_box(res, crop[key])
            axs[0].imshow(img)
            axs[0].add_patch(plt.Rectangle((x0, y0), s, s, fill=False, color="yellow"))
            a = r["acc"]
            axs[0].set_title(f"{results[key]['dataset'].title}: normals {nm}\n"
                             f"{r['ms']:.1f} ms; angle mean {fe(a['ang_mean'], '.3g')}, "
                             f"max {fe(a['ang_max'], '.3g')} deg", fontsize=8)
            axs[1].imshow(img[y0:y0 + s, x0:x0 + s], interpolation="nearest")
            axs[1].set_title("zoom", fontsize=8)
            from matplotlib.colors import LogNorm
            im = axs[2].imshow(np.maximum(r["angle_map"], 1e-3), cmap="viridis",
                               norm=LogNorm(vmin=1e-3, vmax=100))
            axs[2].set_title("normal angle error (deg, log scale)", fontsize=8)
        if im is not None:
            fig.colorbar(im, ax=axes[3 * i + 2, :].tolist(), shrink=0.9, label="degrees")
    fig.suptitle("Fig. 24: gradient / normal estimators (marmitt, macrocell); angle "
                 "error against the analytic gradient", fontsize=10)
    path = folder / "fig24_normals.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


def fig_schwarze(results: dict, folder: Path, stride: int) -> str | None:
    """Fig. 22: Schwarze's sensitivity to eps, and renders at a bad and a good eps."""
    curves = {}
    for key, rd in results.items():
        pts = [(eps, find(rd, method="schwarze", eps=eps)) for eps in SCHWARZE_EPS]
        pts = [(e, r) for e, r in pts if r is not None]
        if pts:
            curves[key] = pts
    if not curves:
        return None
    plt = _plt()
    show = "brain65" if "brain65" in curves else next(iter(curves))
    pts = curves[show]
    bad = max(pts, key=lambda p: (p[1]["acc"]["dis"], p[1]["acc"]["max"] or 0))
    good = min(pts, key=lambda p: (p[1]["acc"]["dis"], p[1]["acc"]["max"] or 0))
    fig = plt.figure(figsize=(16, 4.6))
    gs = fig.add_gridspec(1, 4)
    ax0, ax1 = fig.add_subplot(gs[0, 0]), fig.add_subplot(gs[0, 1])
    for key, p in curves.items():
        eps = [e for e, _ in p]
        title = results[key]["dataset"].title
        ax0.plot(eps, [max(r["acc"]["dis"], 0.5) for _, r in p], "o-", label=title)
        ax1.plot(eps, [r["acc"]["max"] or np.nan for _, r in p], "o-", label=f"{title} max")
        ax1.plot(eps, [r["acc"]["p99"] or np.nan for _, r in p], "x--", color=ax1.lines[-1].get_color(),
                 alpha=0.6)
    ax0.set(xscale="log", yscale="log", xlabel="eps", ylabel="hit/miss disagreements "
            "(rays; 0 drawn at 0.5)", title="mismatches vs eps")
    ax1.set(xscale="log", yscale="log", xlabel="eps", ylabel="depth error (cells)",
            title="depth error vs eps (o max, x p99)")
    ax0.legend(fontsize=7)
    ax1.legend(fontsize=7)
    for ax in (ax0, ax1):
        ax.grid(True, which="both", alpha=0.3)
    for col, (eps, r) in ((2, bad), (3, good)):
        ax = fig.add_subplot(gs[0, col])
        ax.imshow(_overlay(r["image"], r["dis_map"], stride))
        ax.set_xticks([]), ax.set_yticks([])
        a = r["acc"]
        ax.set_title(f"{results[show]['dataset'].title}, eps = {eps:.0e}\n"
                     f"{a['dis']} disagree (red lost, cyan extra), max err {fe(a['max'])}",
                     fontsize=8)
    fig.suptitle("Fig. 22: Schwarze's closed-form cubic solve, sensitivity to eps "
                 "(normals exact, macrocell)", fontsize=10)
    fig.tight_layout()
    path = folder / "fig22_schwarze_eps.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


# Every traversal of the registry at its defaults, then the study's march variants
TRAVERSAL_ROWS = [(t, dict(traversal=t)) for t in TRAVERSALS] + [
                  ("march midpoint", dict(traversal="march", method="midpoint")),
                  ("march linear", dict(traversal="march", method="linear")),
                  ("march step 0.25", dict(traversal="march", step=0.25)),
                  ("march step 1", dict(traversal="march", step=1.0))]


def fig_traversal(results: dict, folder: Path, res: int = 512) -> str | None:
    """The study's traversal timing comparison with our numbers beside theirs."""
    keys = [k for k in ("brain35", "brain65", "ml41", "ml128") if k in results]
    rows = [(n, p) for n, p in TRAVERSAL_ROWS if any(find(results[k], **p) for k in keys)]
    if not keys or not rows:
        return None
    plt = _plt()
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(17, 4.8),
                                        gridspec_kw=dict(width_ratios=[2.2, 1, 1.3]))
    w = 0.8 / len(keys)
    for i, key in enumerate(keys):
        ms = [find(results[key], **p)["ms"] if find(results[key], **p) else np.nan
              for _, p in rows]
        ax0.bar(np.arange(len(rows)) + (i - (len(keys) - 1) / 2) * w, ms, w,
                label=results[key]["dataset"].title)
    ax0.set_xticks(range(len(rows)), [n for n, _ in rows], rotation=30, ha="right", fontsize=8)
    lows = [find(results[k], **p)["ms"] for k in keys for _, p in rows
            if find(results[k], **p)]
    ax0.set_ylim(bottom=0.5 * min(lows))
    _ms_ticks(ax0.yaxis)
    ax0.set(yscale="log", ylabel=f"ms / frame ({res}^2 here, {_stat(results)})",
            title="ours: ms/frame per traversal (marmitt unless named; march step 0.5 "
                  "unless named)")
    ax0.legend(fontsize=7)
    ax0.grid(True, axis="y", which="both", alpha=0.3)
    names = list(STUDY_SECONDS)
    ax1.bar(range(3), [STUDY_SECONDS[n] for n in names], color="gray")
    ax1.set_xticks(range(3), ["stepping", "octree", "nested grid"])
    ax1.set(yscale="log", ylabel="seconds / frame", title="the study: 512^2, 1.5 GHz laptop")
    for x, n in enumerate(names):
        ax1.text(x, STUDY_SECONDS[n], f"{STUDY_SECONDS[n]:g} s", ha="center", va="bottom",
                 fontsize=8)
    # Normalised to the nested grid of the same source
    key = "brain35" if "brain35" in results else keys[0]
    ours = {n: find(results[key], traversal=n) for n in names}
    if ours["nested"] is not None:
        x = np.arange(3)
        ax2.bar(x - 0.2, [STUDY_SECONDS[n] / STUDY_SECONDS["nested"] for n in names], 0.4,
                color="gray", label="the study")
        ax2.bar(x + 0.2, [ours[n]["ms"] / ours["nested"]["ms"] if ours[n]
                          else np.nan for n in names], 0.4,
                label=f"ours ({results[key]['dataset'].title})")
        ax2.set_xticks(x, ["stepping", "octree", "nested grid"])
        ax2.set(yscale="log", ylabel="time / nested-grid time",
                title="normalised (different machines)")
        ax2.legend(fontsize=7)
        ax2.grid(True, axis="y", which="both", alpha=0.3)
    fig.suptitle("Traversal timing: ours (this machine, ms) vs the study's (seconds); the "
                 "machines, languages and scenes differ - compare ratios, not times",
                 fontsize=10)
    fig.tight_layout()
    path = folder / "fig_traversal_timing.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


FAMILY_STYLE = {"marmitt": ("tab:blue", "o"), "midpoint": ("tab:orange", "s"),
                "linear": ("tab:green", "^"), "neubauer": ("tab:red", "D"),
                "schwarze": ("tab:purple", "v"), "traversal": ("tab:brown", "P"),
                "march": ("tab:gray", "X")}


def fig_speed_vs_error(results: dict, folder: Path) -> str | None:
    """Log-log ms/frame vs error (RMS depth, hit/miss disagreements, normal angle), the
    Pareto front marked, one column per data set."""
    keys = [k for k in ("brain35", "brain65", "ml41", "ml128") if k in results]
    if not keys:
        return None
    plt = _plt()
    metrics = [("RMS depth error (cells)", lambda a: a["rms"], 1e-9),
               ("hit/miss disagreement (%)", lambda a: a["dis_pct"], None),
               ("normal angle error, mean (deg)", lambda a: a["ang_mean"], 1e-6)]
    fig, axes = plt.subplots(len(metrics), len(keys), figsize=(4.6 * len(keys), 11),
                             squeeze=False)
    for j, key in enumerate(keys):
        rd = results[key]
        items = list(rd["configs"].values())
        n_rays = max(items[0]["acc"]["rays"], 1)
        for i, (name, get, floor) in enumerate(metrics):
            ax = axes[i, j]
            lo = 50.0 / n_rays if floor is None else floor     # half a ray, in %
            xs = [r["ms"] for r in items]
            ys = [max(get(r["acc"]) if get(r["acc"]) is not None else np.nan, lo)
                  for r in items]
            for r, x, y in zip(items, xs, ys):
                c, mk = FAMILY_STYLE[r["cfg"].family]
                ax.scatter(x, y, color=c, marker=mk, s=28, alpha=0.8,
                           label=r["cfg"].family)
            ok = [k for k in range(len(items)) if np.isfinite(ys[k])]
            front = [ok[k] for k in pareto([xs[k] for k in ok], [ys[k] for k in ok])]
            fx, fy = [xs[k] for k in front], [ys[k] for k in front]
            ax.step(fx, fy, where="post", color="k", lw=1, alpha=0.7)
            ax.scatter(fx, fy, facecolors="none", edgecolors="k", s=90, lw=1.2)
            for k in front:
                ax.annotate(items[k]["cfg"].label, (xs[k], ys[k]), fontsize=6,
                            xytext=(4, 3), textcoords="offset points")
            ax.set(xscale="log", yscale="log",
                   xlabel=f"ms / frame ({_stat(results)} renders)")
            _ms_ticks(ax.xaxis)
            if floor is None:
                ax.axhline(lo, color="k", lw=1.0, ls=":")
            if j == 0:
                ax.set_ylabel(name + ("\n(0 drawn on the dotted line)" if floor is None
                                      else ""))
            if i == 0:
                ax.set_title(rd["dataset"].title)
            ax.grid(True, which="both", alpha=0.25)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    fig.legend(uniq.values(), uniq.keys(), loc="upper right", fontsize=8, ncol=len(uniq))
    fig.suptitle("Speed vs error; circled and joined: the Pareto front (nothing both "
                 "faster and more accurate)", fontsize=10, x=0.3)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    path = folder / "speed_vs_error.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path.name


# ------------------------------------------------------------------ Recommendations -----

EXACT_DIS = 1e-3      # % of rays: "no disagreements" allowing a grazing ray or two
EXACT_MAX = 1e-2      # cells: the worst depth error of an exact method
PREVIEW_DIS = 0.5     # %: a few wrong pixels in a preview
PREVIEW_P99 = 0.5     # cells


def across(results: dict) -> dict:
    """Per configuration present in every data set: its time relative to the default
    configuration of the same data set (geometric mean over the data sets) and its worst
    accuracy over them."""
    keys = list(results)
    labels = [l for l in results[keys[0]]["configs"]
              if all(l in results[k]["configs"] for k in keys)]
    default = Config({}).label
    out = {}
    for label in labels:
        rs = [results[k]["configs"][label] for k in keys]
        base = [results[k]["configs"].get(default, r) for k, r in zip(keys, rs)]
        rel = float(np.exp(np.mean([np.log(r["ms"] / b["ms"])
                                    for r, b in zip(rs, base)])))
        acc = [r["acc"] for r in rs]
        num = lambda v: math.inf if v is None else v        # noqa: E731
        out[label] = dict(cfg=rs[0]["cfg"], rel=rel, ms=[r["ms"] for r in rs],
                          dis=max(a["dis_pct"] for a in acc),
                          p99=max(num(a["p99"]) for a in acc),
                          max=max(num(a["max"]) for a in acc),
                          far=sum(a["far"] for a in acc))
    return out


def recommendations(results: dict) -> list:
    """Plain advice, derived from the measured numbers (each line gives them)."""
    if not results:
        return []
    keys = list(results)
    titles = ", ".join(results[k]["dataset"].title for k in keys)
    x = across(results)
    if not x:
        return []
    lines = []
    ms = lambda c: ", ".join(f"{m:.1f}" for m in c["ms"])          # noqa: E731
    by_speed = sorted(x.values(), key=lambda c: c["rel"])
    exact0 = [c for c in by_speed if c["dis"] <= EXACT_DIS and c["max"] <= EXACT_MAX]
    prev0 = [c for c in by_speed if c["dis"] <= PREVIEW_DIS and c["p99"] <= PREVIEW_P99]
    ml = [k for k in keys if results[k]["dataset"].gradient_world is not None]
    if exact0:
        short = (f"**In short**: use `{exact0[0]['cfg'].label}` (method/normals/traversal)"
                 f" for first hits")
        if prev0 and prev0[0] is exact0[0]:
            short += ("; no faster method or traversal stays accurate enough even for a "
                      "preview on these data")
        if ml:
            k = ml[-1]
            rs = {n: find(results[k], normals=n) for n in ("exact", "grid", "smooth")}
            rs = {n: r for n, r in rs.items() if r is not None and r["acc"]["ang_mean"] is not None}
            if len(rs) > 1:
                n = min(rs, key=lambda n: rs[n]["acc"]["ang_mean"])
                if n != "exact" and "exact" in rs:
                    short += (f"; for shading closest to the true surface take `normals={n}` "
                              f"({rs[n]['acc']['ang_mean']:.3g} instead of "
                              f"{rs['exact']['acc']['ang_mean']:.3g} deg on "
                              f"{results[k]['dataset'].title}, "
                              f"{rs[n]['ms'] / rs['exact']['ms']:.2f}x the time)")
        lines.append(short + ".")

    # ---- Exact first hits on every data set
    exact = [c for c in by_speed if c["dis"] <= EXACT_DIS and c["max"] <= EXACT_MAX]
    if exact:
        best = exact[0]
        ties = [c for c in exact[1:] if c["rel"] <= 1.1 * best["rel"]]
        slower = [c for c in exact[1:] if c["rel"] > 1.1 * best["rel"]]
        lines.append(
            f"**Exact first hits (the default need)**: `{best['cfg'].label}` ({ms(best)} ms "
            f"on {titles})"
            + (", or within 10 % of its time, which is within this machine's timing noise: "
               + ", ".join(f"`{c['cfg'].label}` {c['rel']:.2f}x" for c in ties) if ties else "")
            + f". On every data set they have <= {EXACT_DIS:g} % hit/miss disagreements and a "
            f"worst depth error <= {EXACT_MAX:g} cells (this one: {best['max']:.1e}). Exact "
            f"but slower (time relative to `{Config({}).label}`, geometric mean over the data "
            f"sets): " + (", ".join(f"`{c['cfg'].label}` {c['rel']:.2f}x" for c in slower)
                         or "none") + ".")
    else:
        lines.append("**Exact first hits**: no configuration met <= "
                     f"{EXACT_DIS:g} % disagreements and <= {EXACT_MAX:g} cells on every "
                     "data set.")

    # ---- Previews
    prev = [c for c in by_speed if c["dis"] <= PREVIEW_DIS and c["p99"] <= PREVIEW_P99]
    faster = [c for c in by_speed if exact and c["rel"] < exact[0]["rel"]]
    if prev and exact and prev[0] is exact[0]:
        near = ", ".join(f"`{c['cfg'].label}` {c['rel']:.2f}x (worst {c['dis']:.3f} % "
                         f"disagreements, p99 {c['p99']:.2g} cells)" for c in faster[:3])
        lines.append(
            f"**Fastest preview** (<= {PREVIEW_DIS:g} % disagreements and p99 depth error <= "
            f"{PREVIEW_P99:g} cells on every data set): nothing faster than the fastest exact "
            f"configuration meets it. The faster ones miss it on at least one data set: "
            f"{near or 'none'}; their p99 is set by the rays that skip a first crossing and hit a "
            f"later surface, more than a cell away. So accuracy buys no speed here.")
    elif prev:
        c = prev[0]
        lines.append(
            f"**Fastest preview that still looks right** (<= {PREVIEW_DIS:g} % "
            f"disagreements and p99 depth error <= {PREVIEW_P99:g} cells everywhere): "
            f"`{c['cfg'].label}`, {c['rel']:.2f}x the default's time ({ms(c)} ms), worst "
            f"{c['dis']:.3f} % disagreements, p99 {c['p99']:.2g} cells, {c['far']} rays off "
            f"by more than a cell in all. The gain over the exact default is "
            f"{100 * (1 - c['rel']):.0f} %, for errors the exact method does not make.")
    fast = by_speed[0]
    lines.append(f"**Fastest of all, whatever the error**: `{fast['cfg'].label}`, "
                 f"{fast['rel']:.2f}x the default's time ({ms(fast)} ms), worst "
                 f"{fast['dis']:.3f} % disagreements, worst p99 {fast['p99']:.2g} cells.")

    # ---- Normals
    parts, wins = [], {}
    for k in keys:
        rs = {n: find(results[k], normals=n) for n in ("exact", "grid", "smooth")}
        rs = {n: r for n, r in rs.items() if r is not None and r["acc"]["ang_mean"] is not None}
        if not rs:
            continue
        base = rs.get("exact", next(iter(rs.values())))["ms"]
        parts.append(f"{results[k]['dataset'].title}: " + ", ".join(
            f"{n} {r['acc']['ang_mean']:.3g} deg ({r['ms'] / base:.2f}x)"
            for n, r in rs.items()))
        if results[k]["dataset"].gradient_world is not None:
            wins[k] = min(rs, key=lambda n: rs[n]["acc"]["ang_mean"])
    if parts:
        line = ("**Normals** (marmitt + macrocell; mean angle error, time relative to "
                "exact): " + "; ".join(parts) + ".")
        if wins:
            w = set(wins.values())
            line += (" Against a known true gradient (Marschner-Lobb) the most accurate is "
                     + (f"`{w.pop()}` on every grid" if len(w) == 1 else
                        ", ".join(f"`{n}` on {results[k]['dataset'].title}"
                                  for k, n in wins.items()))
                     + "; on BrainSmall the angles measure only the distance from the "
                       "interpolant's own gradient (what `exact` returns), not an error.")
        lines.append(line)

    # ---- Traversals
    trav = [c for c in exact if c["cfg"].full["method"] == "marmitt"
            and c["cfg"].full["normals"] == "exact"]
    if len(trav) > 1:
        lines.append("**Traversal** (exact ones, marmitt, time relative to the default): "
                     + ", ".join(f"{c['cfg'].full['traversal']} {c['rel']:.2f}x" for c in trav)
                     + ". march is not exact (it steps over thin features), see the tables.")

    # ---- What to avoid
    avoid = []
    sch = {k: [(e, find(results[k], method="schwarze", eps=e)) for e in SCHWARZE_EPS]
           for k in keys}
    best_eps = {}
    for k, pts in sch.items():
        pts = [(e, r) for e, r in pts if r is not None]
        if pts:
            best_eps[k] = min(pts, key=lambda p: (p[1]["acc"]["dis"], p[1]["acc"]["max"] or 0))
    if best_eps:
        avoid.append("`schwarze`: its accuracy hinges on eps and the best eps differs per "
                     "data set (" + ", ".join(
                         f"{results[k]['dataset'].title}: {e:.0e}, {r['acc']['dis']} "
                         f"disagreement{'' if r['acc']['dis'] == 1 else 's'}"
                         for k, (e, r) in best_eps.items())
                     + "); at the default eps the worst data set has "
                     + (f"{x[Config({'method': 'schwarze'}).label]['dis']:.2f} % disagreements"
                        if Config({'method': 'schwarze'}).label in x else "n/a")
                     + ", and it is no faster than marmitt")
    sign = Config({"method": "linear"}).label
    if sign in x:
        avoid.append(f"`midpoint` / `linear` / `neubauer` where thin features matter: they "
                     f"lose up to {x[sign]['dis']:.3f} % of the first hits (double crossings "
                     f"inside one cell) by design")
    if avoid:
        lines.append("**Avoid**: " + "; ".join(avoid) + ".")
    return lines


def findings(results: dict) -> list:
    """A few facts read off the tables, for the text of the report."""
    lines = []
    for k, rd in results.items():
        m, n = find(rd, method="midpoint"), find(rd, method="neubauer")
        if m and n and m["acc"]["lost"] == n["acc"]["lost"]:
            lines.append(f"- {rd['dataset'].title}: midpoint, linear and neubauer share "
                         f"one detection (a sign change between a cell's entry and exit) "
                         f"and lose the same {m['acc']['lost']} first hits; "
                         f"{m['acc']['far']} more rays hit a later surface instead.")
    return lines


# ------------------------------------------------------------------ Main ----------------

def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--res", type=int, default=512, help="image width and height (default 512)")
    p.add_argument("--rounds", type=int, default=15,
                   help="timed renders per configuration, in interleaved rounds (default 15)")
    p.add_argument("--stride", type=int, default=1,
                   help="reference on every stride-th pixel along x and y (default 1: all)")
    p.add_argument("--datasets", default=None,
                   help="comma-separated subset of brain35, brain65, ml41, ml128 (default all)")
    p.add_argument("--configs", default=None,
                   help="comma-separated configuration labels (default all), e.g. "
                        "marmitt/exact/macrocell")
    p.add_argument("--out", default=str(REPO / "docs" / "results-methods.md"),
                   help="markdown report (default docs/results-methods.md)")
    p.add_argument("--figures", default=None,
                   help="folder for the PNG figures (default: figures/ beside --out)")
    p.add_argument("--rank-by", choices=("min", "median"), default="min",
                   help="statistic of the timed renders that rankings, the Pareto fronts and "
                        "the figures use (default min: other jobs on a shared machine only "
                        "ever add time); the tables show both")
    p.add_argument("--no-alone", action="store_true",
                   help="skip timing the default configuration alone in a fresh process")
    p.add_argument("--list-configs", action="store_true",
                   help="print the configuration labels, one a line, and exit")
    p.add_argument("--alone", default=None, help=argparse.SUPPRESS)   # child: KEY:LABEL
    args = p.parse_args(argv)
    if args.rounds < 1 or args.stride < 1 or args.res < 8:
        p.error("--rounds and --stride must be >= 1, --res >= 8")
    return args


def time_alone_child(mi, dr, args) -> int:
    """Child mode: one scene alone in this process, 2 warm-ups, ``--rounds`` timed."""
    key, label = args.alone.split(":", 1)
    ds, = make_datasets([key])
    cfg, = make_configs([label])
    scene = mi.load_dict(scene_dict(mi, ds, cfg, args.res))
    for _ in range(2):
        render_ms(mi, dr, scene)
    times = [render_ms(mi, dr, scene)[0] for _ in range(args.rounds)]
    print_times(times)
    return 0


def time_alone(key: str, label: str, args) -> list:
    """ms of ``label`` on data set ``key``, timed in a fresh process with nothing else."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--alone", f"{key}:{label}",
           "--res", str(args.res), "--rounds", str(args.rounds)]
    return run_timed_child(cmd, f"{key}:{label}")


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list_configs:
        print("\n".join(c.label for c in make_configs()))
        return 0
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    if args.alone:
        return time_alone_child(mi, dr, args)

    command = " ".join([".venv/bin/python scripts/report_methods.py"]
                       + list(sys.argv[1:] if argv is None else argv))
    info = machine_info(mi, dr)
    width, width_src = simd_width(dr)
    datasets = make_datasets(None if args.datasets is None else args.datasets.split(","))
    configs = make_configs(None if args.configs is None else args.configs.split(","))
    out_path = Path(args.out)
    folder = Path(args.figures) if args.figures else out_path.parent / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    print(f"{len(datasets)} data sets x {len(configs)} configurations at {args.res}^2", flush=True)

    results = {}
    for ds in datasets:
        t0 = time.perf_counter()
        default = Config({}).label
        alone = None
        if not args.no_alone and default in {c.label for c in configs}:
            # The default configuration alone in a fresh process: what the in-process
            # interleaved times (many live scenes) are worth in absolute terms
            alone = lambda key=ds.key: time_alone(key, default, args)   # noqa: E731
        results[ds.key] = run_dataset(mi, dr, ds, configs, args.res, args.rounds,
                                      args.stride, width,
                                      log=lambda s: print(s, flush=True), alone=alone,
                                      stat=args.rank_by)
        results[ds.key]["seconds"] = time.perf_counter() - t0
        print(f"  {ds.key}: done in {results[ds.key]['seconds']:.0f} s", flush=True)

    print("figures ...", flush=True)
    figs = {}
    for name, fn in (("fig23_methods.png", lambda: fig_methods(results, folder, args.stride)),
                     ("fig24_normals.png", lambda: fig_normals(results, folder, args.stride)),
                     ("fig22_schwarze_eps.png", lambda: fig_schwarze(results, folder, args.stride)),
                     ("fig_traversal_timing.png", lambda: fig_traversal(results, folder, args.res)),
                     ("speed_vs_error.png", lambda: fig_speed_vs_error(results, folder))):
        figs[name] = fn()
    total_s = time.perf_counter() - t_start
    write_report(out_path, folder, results, figs, args, command, info, width, width_src,
                 load_start, os.getloadavg(), total_s)
    print(f"wrote {out_path} ({total_s:.0f} s)", flush=True)
    return 0


def write_report(out_path: Path, folder: Path, results: dict, figs: dict, args, command,
                 info, width, width_src, load_start, load_end, total_s):
    lines = []
    say = lines.append
    rel = os.path.relpath(folder, out_path.parent)
    res, stride = args.res, args.stride
    n_ref = len(range(0, res, stride)) ** 2

    say(f"# Methods report: intersection methods, normals and traversals ({res}x{res})")
    say("")
    say(f"Command: `{command}` (total {total_s:.0f} s; written by `scripts/report_methods.py`)")
    say("")
    for k, v in info.items():
        say(f"- {k}: {v}")
    say(f"- load average (1, 5, 15 min) at start {', '.join(f'{x:.2f}' for x in load_start)}, "
        f"at end {', '.join(f'{x:.2f}' for x in load_end)} (other work on the machine "
        f"inflates and scatters the times)")
    say(f"- SIMD width {width} lanes ({width_src})")
    spread = [float(np.subtract(*np.percentile(r["times"], [75, 25])) / r["median_ms"])
              for rd in results.values() for r in rd["configs"].values() if len(r["times"]) > 1]
    if spread:
        say(f"- timing noise: the interquartile range of a configuration's {args.rounds} timed "
            f"renders is typically {100 * np.median(spread):.0f} % of its median (median over "
            f"all configurations): medians that differ by less than that are not told apart; the "
            f"minima are steadier (compare the raw times at the end)")
    say("")
    say("## Setup")
    say("")
    say(f"- **Scenes**: `isodirect` Phong (ambient {sc.PHONG['ambient']}, specular "
        f"{sc.PHONG['specular']}, exponent {sc.PHONG['exponent']:g}), shadows off, 1 spp "
        f"(independent sampler, seed 0: every configuration sees the same jitter), box "
        f"filter, {res}x{res}. BrainSmall: `scripts/bench_core.py`'s camera, light and "
        f"grid -> world placement. Marschner-Lobb: rho = (1 - sin(pi z / 2) + alpha (1 + "
        f"cos(2 pi f_M cos(pi r / 2)))) / (2 (1 + alpha)), alpha = {ML_ALPHA}, f_M = "
        f"{ML_FM:g}, sampled node-centred on [-1, 1]^3 (41^3 and 128^3, float32), world = "
        f"that cube; camera {ML_CAMERA['origin']} -> {ML_CAMERA['target']}, fov "
        f"{ML_CAMERA['fov']:g}; point light at {ML_LIGHT['position']}.")
    say(f"- **ms/frame**: `mi.render(scene)` + `dr.eval` + `dr.sync_thread()`. All "
        f"configurations of a data set are built first, in one process (Dr.Jit dispatches "
        f"the BSDF and emitter calls over every live instance, so building another scene "
        f"changes, and recompiles, the render kernels of the scenes built before it: timed "
        f"in build order, the first renders cost 5x more); then each is rendered once (JIT "
        f"compile), once more in an untimed interleaved round, and timed in {args.rounds} "
        f"interleaved rounds (a fresh random order per round). The tables give the median "
        f"and the minimum; rankings, recommendations, Pareto fronts and figures use the "
        f"{args.rank_by} (`--rank-by`): on a shared machine other jobs only ever add time, "
        f"so the minimum is the stabler estimate of a configuration's own cost.")
    say(f"- **steps/ray**: `IsoSurface.traversal_steps` on the pixel-centre rays, mean over "
        f"the rays that enter the occupied box (at least one step): loop iterations = "
        f"cells tested + empty-space leaps "
        f"(macrocell, octree, nested) or field samples (march). **lanes**: the SIMD lane "
        f"utilisation these steps predict, sum(steps) / ({width} x sum of the per-packet "
        f"maximum) over packets of {width} consecutive pixels in row-major order (the "
        f"order of `mi.render`'s wavefront); predicted, not measured with counters.")
    say("- **Accuracy**: the float64 reference `isomitsuba.reference.first_hit_world` "
        f"(independent of the renderer) on the pixel-centre camera rays, "
        + ("all pixels" if stride == 1 else f"every {stride}th pixel along x and y")
        + f" ({n_ref} rays per data set). Depth error = |t - t_ref| x |to_grid . d| in "
        f"cells, over the rays both hit. **hit/miss disagree**: rays where exactly one of "
        f"the two hits; **lost** = the reference hits, the configuration does not (e.g. "
        f"the sign-change methods midpoint / linear / neubauer step over a double crossing "
        f"inside one cell by design, march over pairs closer than a step); **extra** = a "
        f"hit where the reference has none. Disagreements are counted, never dropped: they "
        f"are not in the depth statistics. **off > 1 cell**: rays both hit, but more than "
        f"a cell apart (a first crossing skipped and a later surface hit); they are in the "
        f"depth statistics and dominate RMS and max. **Normal angle error**: the renderer's world "
        f"normal against -grad at the reference hit point: the signal's analytic gradient "
        f"for Marschner-Lobb (so it includes the trilinear interpolation's own error), the "
        f"trilinear interpolant's analytic gradient (`reference.gradient`) for BrainSmall.")
    say("- Configuration labels are method/normals/traversal; defaults elsewhere "
        "(macrocell brick 2, octree depth 4, nested factors \"4,4\", march step 0.5, "
        "neubauer 3 iterations, schwarze eps 1e-5). With `march`, methods other than "
        "midpoint and linear place the hit by Illinois regula falsi on field samples "
        "(`traversal/march.py`), so `marmitt/.../march` is not Marmitt's cell test.")
    say("")

    say("## Which method to pick")
    say("")
    say(f"Times here are the {_stat(results)} timed renders per configuration (see Setup).")
    say("")
    for line in recommendations(results):
        say(f"- {line}")
    say("")
    for line in findings(results):
        say(line)
    say("")

    for key, rd in results.items():
        ds, ref = rd["dataset"], rd["reference"]
        say(f"## {ds.title}")
        say("")
        say(f"{ds.values.shape[2]}x{ds.values.shape[1]}x{ds.values.shape[0]} nodes, iso "
            f"{ds.iso:g}; reference: {len(ref.t)} rays, {int(np.isfinite(ref.t).sum())} hits, "
            f"{ref.seconds:.1f} s; {ds.note}. Data set total {rd['seconds']:.0f} s; 1-min load "
            f"average {rd['load'][0]:.2f} before the timed rounds, {rd['load'][1]:.2f} after.")
        if rd.get("alone_ms"):
            d0 = find(rd)
            say("")
            say(f"Calibration: `{d0['cfg'].label}` timed alone in a fresh process (nothing "
                f"else built): median {np.median(rd['alone_ms']):.1f} ms (runs "
                + ", ".join(f"{t:.1f}" for t in rd["alone_ms"]) + f"), against "
                f"{d0['median_ms']:.1f} ms in the interleaved rounds below (minimum "
                f"{min(rd['alone_ms']):.1f} alone, {min(d0['times']):.1f} interleaved), where all "
                f"{len(rd['configs'])} scenes are alive (run half-way through those rounds).")
        if ds.gradient_world is not None:
            say("")
            say("Floor of the normal error: the float64 gradient of the trilinear "
                f"interpolant at the reference hits against the signal's analytic gradient: "
                + floor_text(ds, ref))
        say("")
        say(main_table(rd))
        say("")

    say("## Traversal timing beside the study's")
    say("")
    say("The study (512^2, a 1.5 GHz laptop): stepping 3 min, octree 14 s, nested grid "
        f"10 s per frame. Ours: ms/frame ({_stat(results)} renders) on this machine, marmitt "
        "and exact normals unless "
        "named, march step 0.5 unless named. Different machines, languages and data: compare "
        "the ratios, not the times.")
    say("")
    keys = list(results)
    rows = []
    for name, p in TRAVERSAL_ROWS:
        row = [name]
        for k in keys:
            r = find(results[k], **p)
            row.append("n/a" if r is None else f"{r['ms']:.1f} ({r['steps_mean']:.0f} "
                       f"steps, {r['acc']['dis_pct']:.2f} %)")
        study = {"march": "180 s (stepping)", "octree": "14 s", "nested": "10 s"}.get(name, "")
        rows.append(row + [study])
    say(table(["traversal"] + [f"{results[k]['dataset'].title}: ms (steps/ray, "
                                  f"disagree)" for k in keys] + ["the study"], rows))
    say("")
    b = results.get("brain35")
    if b and find(b, traversal="nested") and find(b, traversal="march") and \
            find(b, traversal="octree"):
        nst = find(b, traversal="nested")["ms"]
        say(f"Normalised to the nested grid (BrainSmall iso 35): ours stepping "
            f"{find(b, traversal='march')['ms'] / nst:.1f}x, octree "
            f"{find(b, traversal='octree')['ms'] / nst:.2f}x, macrocell "
            f"{find(b)['ms'] / nst:.2f}x; the study's stepping 18x, octree 1.4x.")
        say("")

    say("## Schwarze: sensitivity to eps")
    say("")
    say("The cell's cubic is a polynomial in the ray parameter, which is the world ray's t, "
        "so its coefficients scale with the cells per unit of t (camera rays have unit "
        "world directions): " + ", ".join(
            f"{results[k]['dataset'].title} {np.median(results[k]['reference'].cells_per_t):.1f}"
            for k in keys) + " cells per unit of t. eps is compared with those coefficients.")
    say("")
    rows = []
    for eps in SCHWARZE_EPS:
        row = [f"{eps:.0e}"]
        for k in keys:
            r = find(results[k], method="schwarze", eps=eps)
            row.append("n/a" if r is None else
                       f"{r['acc']['lost']} / {r['acc']['extra']}, p99 {fe(r['acc']['p99'])}, "
                       f"max {fe(r['acc']['max'])}")
        rows.append(row)
    say(table(["eps"] + [f"{results[k]['dataset'].title}: lost / extra, depth p99, max"
                            for k in keys], rows))
    say("")

    say("## Neubauer: iterations")
    say("")
    rows = []
    for it in NEUBAUER_ITERATIONS:
        row = [str(it)]
        for k in keys:
            r = find(results[k], method="neubauer", iterations=it)
            row.append("n/a" if r is None else
                       f"{r['ms']:.1f} ms, RMS {fe(r['acc']['rms_near'])}, "
                       f"p99 {fe(r['acc']['p99_near'])}")
        rows.append(row)
    say("Depth error of the root placement alone: RMS and p99 over the rays that hit within "
        "one cell of the reference (the others skipped a first crossing; their number is the "
        "same for every iteration count, see the 'off > 1 cell' column above).")
    say("")
    say(table(["iterations"] + [results[k]["dataset"].title for k in keys], rows))
    say("")

    say("## Figures")
    say("")
    captions = {
        "fig23_methods.png": "Fig. 23 (the study's): intersection methods side by side, "
                             "exact normals, macrocell. Rows: render (red = reference hit "
                             "lost, cyan = extra hit) and log10 depth error.",
        "fig24_normals.png": "Fig. 24: normal estimators exact / grid / smooth with marmitt: "
                             "render, zoom (yellow box), angle error against the analytic "
                             "gradient.",
        "fig22_schwarze_eps.png": "Fig. 22: Schwarze's sensitivity to eps: disagreements "
                                  "and depth error vs eps, renders at the worst and best eps.",
        "fig_traversal_timing.png": "Traversal timing, ours beside the study's (different "
                                    "machines: the right panel normalises to the nested grid).",
        "speed_vs_error.png": "Speed vs error (log-log), Pareto front circled: rows RMS depth "
                              "error, hit/miss disagreements, mean normal angle error.",
    }
    for name in FIGURES:
        if figs.get(name):
            say(f"![{name}]({rel}/{name})")
            say("")
            say(captions[name])
            say("")
    say("## Raw timed renders (ms, in round order)")
    say("")
    for key, rd in results.items():
        say(f"{rd['dataset'].title}:")
        say("")
        for label, r in rd["configs"].items():
            say(f"    {label:42s} first {r['first_ms']:6.0f} | " +
                " ".join(f"{t:6.1f}" for t in r["times"]))
        say("")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text("\n".join(lines) + "\n")


def floor_text(ds: Dataset, ref: Reference) -> str:
    ang = ref.floor_angles
    if ang is None or not len(ang):
        return "no hits."
    return (f"mean {np.mean(ang):.3g} deg, max {np.max(ang):.3g} deg (no estimator that "
            f"sees only the samples can be expected to beat this on average).")


if __name__ == "__main__":
    sys.exit(main())
