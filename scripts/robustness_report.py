#!/usr/bin/env python
"""Robustness report: failure rates of every intersection method on hard cases.

One command::

    .venv/bin/python scripts/robustness_report.py [--cases 20000] [--views 100] [--res 48]

measures, for every method in :data:`isomitsuba.cell.METHODS` (and every traversal in
:data:`isomitsuba.traversal.TRAVERSALS`), how often the float32 renderer disagrees with the
float64 reference (:mod:`isomitsuba.reference`) on families of hard cases, and writes the
tables into ``docs/robustness.md`` between the markers ``<!-- robustness-report:begin -->``
and ``<!-- robustness-report:end -->`` (the prose around them is kept). ``--print``
prints the tables instead of writing them.

The case generators and the scoring live in :mod:`isomitsuba.study.cases` (its docstring
defines the conventions and the terms of the tables: exact, within rounding, pinhole,
skipped, off surface, clear crossing); ``tests/test_stability.py`` imports them too (with fewer cases),
so that the suite and the report measure the same thing.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from pathlib import Path

import numpy as np

from isomitsuba.reference import first_hit
from isomitsuba.study.report import replace_section
from isomitsuba.traversal import TRAVERSALS
from isomitsuba.study.cases import (
    CELL_FAMILIES, brick_seam_rays, direction_scale_cases, f32, face_crack_cases,
    family_seed, far_origin_cases, far_origin_errors, inside_origin_cases, make_iso,
    reference_set, run_cells, score_cells, score_rays, self_intersection, sphere_field,
    torus_field, trace, watertight)

REPO = Path(__file__).resolve().parent.parent

DOC = REPO / "docs" / "robustness.md"
BEGIN, END = "<!-- robustness-report:begin -->", "<!-- robustness-report:end -->"

# ------------------------------------------------------------------ The report ------------

def _pct(k, n):
    return f"{100.0 * k / n:.2f} %" if n else "-"


def _g(x):
    return f"{x:.2g}"


def cell_tables(n_cases, methods, log):
    """Markdown tables of the per-cell families."""
    rows = {m: [] for m in methods}
    for key, (title, gen) in CELL_FAMILIES.items():
        cases = gen(np.random.default_rng(family_seed(key)), n_cases)
        refs = reference_set(cases)
        for m in methods:
            s = score_cells(cases, run_cells(cases, m), refs)
            rows[m].append((key, title, s))
            log(f"cells {key:18s} {m:10s} fail {s['fail']}/{s['n']}")
    out = []
    for m in methods:
        out += [f"#### `{m}`", "",
                "| family | cases | reference hits | exact | within rounding | failures "
                "| missed | wrong root | inaccurate | NaN | depth p99 / max (cells) |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, title, s in rows[m]:
            out.append(
                f"| `{key}`: {title} | {s['n']} | {s['ref_hits']} | {_pct(s['exact'], s['n'])} "
                f"| {_pct(s['rounding'], s['n'])} | **{_pct(s['fail'], s['n'])}** "
                f"| {s['missed']} | {s['wrong_root']} | {s['inaccurate']} | {s['nan']} "
                f"| {_g(s['p99'])} / {_g(s['max'])} |")
        out.append("")
    return out


RAY_HEADER = ["| family | method | rays | reference hits | clear | **pinholes** | skipped "
              "| off surface | early (rounding) | NaN | depth p99 / max (cells) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]


def ray_row(name, method, s):
    return (f"| {name} | `{method}` | {s['n']} | {s['ref_hits']} | {s['clear']} "
            f"| **{s['pinholes']}** | {s['skipped']} | {s['off_surface']} | {s['early']} "
            f"| {s['nan']} | {_g(s['p99'])} / {_g(s['max'])} |")


def grid_tables(args, methods, traversals, log):
    """Markdown tables of the whole-ray families."""
    rng = np.random.default_rng
    out = ["#### Watertightness, cracks at cell faces, origins inside (`macrocell`)", "",
           *RAY_HEADER]

    def row(name, m, s):
        out.append(ray_row(name, m, s))
        log(f"rays {name:36s} {m:10s} pinholes {s['pinholes']} skipped {s['skipped']} "
            f"off {s['off_surface']}")

    for m in methods:
        for label, field in (("sphere", sphere_field), ("torus", torus_field)):
            s = watertight(field(), m, n_views=args.views, res=args.res)[0]
            row(f"{label}, {args.views} views x {args.res}^2", m, s)
        for kind in ("faces", "edges", "vertices"):
            values, iso, o, d = face_crack_cases(rng(7), kind, args.rays)
            t = trace(make_iso(values, iso, m), o, d)
            row(f"aimed at roots on cell {kind}", m,
                score_rays(values, iso, o, d, t, first_hit(values, iso, o, d)))
        values, o, d = inside_origin_cases(rng(8), torus_field(), args.rays)
        t = trace(make_iso(values, 0.0, m), o, d)
        row("origins inside the grid (torus)", m,
            score_rays(values, 0.0, o, d, t, first_hit(values, 0.0, o, d)))
    out.append("")

    # ---- Far origins
    out += ["#### Far origins (sphere, `macrocell`)", "",
            "| method | distance (cells) | rays | hit/miss disagreements | pinholes "
            "| depth max (cells) | max excess over 1/2 ulp(t) (cells) |",
            "|---|---|---|---|---|---|---|"]
    for m in methods:
        for dist in (1e4, 1e5, 1e6):
            values, o, d = far_origin_cases(rng(9), sphere_field(), dist, args.rays)
            t, t_ref = trace(make_iso(values, 0.0, m), o, d), first_hit(values, 0.0, o, d)
            err, excess = far_origin_errors(t, t_ref, d)
            s = score_rays(values, 0.0, o, d, t, t_ref)
            out.append(f"| `{m}` | {dist:.0e} | {len(o)} | {s['disagree']} "
                       f"| **{s['pinholes']}** | {_g(err.max())} | {_g(excess.max())} |")
            log(f"far {m} {dist:.0e}: excess {excess.max():.3g}")
    out.append("")

    # ---- Direction magnitude (world scale)
    exps = DIRECTION_EXPONENTS
    out += ["#### Grid-space direction length (`macrocell`)", "",
            "Unit world rays in a grid whose cells are 10^-k world units long have "
            "grid-space directions of length 10^k. Entries: rays with a pinhole, a skipped "
            f"root or an off-surface hit, out of {args.rays // 4} rays "
            f"(~{args.rays // 16} hit).", "",
            "| method | " + " | ".join(f"1e{e}" for e in exps) + " |",
            "|---|" + "---|" * len(exps)]
    for m in methods:
        cells = []
        for e in exps:
            values, iso, o, d = direction_scale_cases(rng(10), e, args.rays // 4)
            t = trace(make_iso(values, iso, m), o, d)
            s = score_rays(values, iso, o, d, t, first_hit(values, iso, o, d))
            bad = len(s["failed"])
            cells.append(f"**{bad}**" if bad else "0")
            log(f"|d| 1e{e} {m}: {bad}/{s['n']}")
        out.append(f"| `{m}` | " + " | ".join(cells) + " |")
    out.append("")

    # ---- Traversals
    out += ["#### Traversals (`marmitt`): seams against `dda`, watertightness", "",
            "| traversal | rays through brick boundaries | differ from `dda` (bitwise) "
            "| sphere pinholes | torus pinholes |", "|---|---|---|---|---|"]
    values = f32(torus_field())
    o, d = brick_seam_rays(rng(11), args.rays, np.array(values.shape[::-1]) - 1.0)
    base = trace(make_iso(values, 0.0, traversal="dda"), o, d)
    for tr, extra in traversal_configs(traversals):
        t = trace(make_iso(values, 0.0, traversal=tr, **extra), o, d)
        differ = int((~((t == base) | (np.isnan(t) & np.isnan(base)))).sum())
        holes = [watertight(f(), "marmitt", tr, n_views=max(args.views // 4, 1),
                            res=args.res, **extra)[0]["pinholes"]
                 for f in (sphere_field, torus_field)]
        label = tr + "".join(f", {k} {v}" for k, v in extra.items())
        out.append(f"| `{label}` | {len(o)} | **{differ}** | {holes[0]} | {holes[1]} |")
        log(f"traversal {label}: differ {differ}, pinholes {holes}")
    out.append("")

    # ---- Self-intersection
    out += ["#### Self-intersection (sphere, 1000 cases each)", "",
            "Spawn `bound`: `bridge.spawn_ray` (the integrators'), origin offset by twice the "
            "hit's error bound (`IsoSurface.hit_error`, at least the method's "
            "`spawn_floor`); `mitsuba`: `si.spawn_ray`, `(1 + max|p|) * 8.9e-5` world units. "
            "\"error / bound\": the hit's distance from the exact surface along the normal "
            "over its bound (above 1: the first-order bound fails).", "",
            "| method | world scale | camera (cells) | spawn | spawned origin on the wrong "
            "side | **self-hits** | max hit error along n (cells) | min offset (cells) "
            "| min offset / error | bound exceeded | max error / bound |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        for scale in (1e-3, 1.0, 1e3):
            for cam in (60.0, 1e4, 1e5, 1e6):
                if m != "marmitt" and cam not in (60.0, 1e5):
                    continue
                for spawn in ("bound", "mitsuba"):
                    s = self_intersection(sphere_field(), scale, cam, method=m, spawn=spawn)
                    out.append(
                        f"| `{m}` | {scale:g} | {cam:g} | {spawn} "
                        f"| {_pct(s['wrong_side'], s['n'])} "
                        f"| **{_pct(s['self_hits'], s['n'])}** | {_g(s['max_error_cells'])} "
                        f"| {_g(s['min_offset_cells'])} | {_g(s['min_ratio'])} "
                        f"| {_pct(s['bound_violations'], s['n'])} "
                        f"| {_g(s['max_error_over_bound'])} |")
                    log(f"self {m} scale {scale:g} camera {cam:g} {spawn}: "
                        f"{s['self_hits']}/{s['n']}")
    out.append("")
    return out


DIRECTION_EXPONENTS = (-20, -19, -18, -15, -13, -12, -11, -10, 0, 10, 12, 13, 14, 15, 20)


def traversal_configs(traversals):
    """(traversal, extra props) pairs: every traversal but dda, macrocell per brick."""
    for tr in traversals:
        if tr == "dda":
            continue
        if tr == "macrocell":
            for b in (2, 4, 8):
                yield tr, {"brick": b}
        else:
            yield tr, {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=20000, help="cases per cell family")
    ap.add_argument("--rays", type=int, default=20000, help="rays per whole-ray family")
    ap.add_argument("--views", type=int, default=100, help="views per watertightness test")
    ap.add_argument("--res", type=int, default=48, help="rays per view edge")
    ap.add_argument("--print", action="store_true", help="print, do not write the doc")
    args = ap.parse_args(argv)

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    from isomitsuba.cell import METHODS

    start = time.time()
    log = lambda s: print(f"[{time.time() - start:6.1f} s] {s}", flush=True)
    methods = list(METHODS)
    lines = [BEGIN, "",
             f"Measured {datetime.date.today()} on {platform.machine()} "
             f"({platform.system()}), variant `llvm_ad_rgb`, with `{Path(sys.argv[0]).name} "
             f"--cases {args.cases} --rays {args.rays} --views {args.views} --res {args.res}`.",
             "", "### Single cells (`intersect_cells`, float32, vs the float64 reference)",
             "", *cell_tables(args.cases, methods, log),
             "### Whole rays (`IsoSurface`, float32, vs the float64 reference)", "",
             *grid_tables(args, methods, list(TRAVERSALS), log), END]
    text = "\n".join(lines)
    if args.print:
        print(text)
        return
    replace_section(DOC, "robustness-report", "\n".join(lines[1:-1]), title="Robustness")
    log(f"wrote {DOC.relative_to(REPO)}")


if __name__ == "__main__":
    main()
