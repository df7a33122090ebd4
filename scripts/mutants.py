"""Mutation check: does the suite fail when the code is wrong?

Each entry of :data:`MUTANTS` is one small, plausible bug: a piece of text in one package
module and its replacement. For every mutant the script copies the working tree (tracked
and untracked, not ignored files; ``data/`` linked), applies the change there, runs the
tests chosen for it with a timeout, and reports

- ``killed``: a selected test failed (or errored: pytest status 1);
- ``survived``: every selected test passed (an ``equivalent`` mutant says why that is
  right: the change cannot alter any output);
- ``timed out``: the tests ran past ``--timeout`` (a hang the suite did not stop);
- ``STALE``: the text to replace is not in the module exactly once (the code moved:
  update the entry); reported loudly and counted as a failure of this script;
- ``error``: pytest could not run (status 2-5: a usage error, no tests collected).

Usage::

    .venv/bin/python scripts/mutants.py                 # every mutant, table on stdout
    .venv/bin/python scripts/mutants.py --check         # patterns only: STALE or ok
    .venv/bin/python scripts/mutants.py --only aov-normal-negated,dda-tie-strict
    .venv/bin/python scripts/mutants.py --baseline      # the selected tests unmutated
    .venv/bin/python scripts/mutants.py --markdown      # the table for docs/testing.md

Exit status 0 when every mutant is killed, timed out or a survivor marked equivalent,
1 otherwise. The tests run with ``-x`` and ``-p no:cacheprovider``; the child sees the
copy first on ``sys.path`` (``PYTHONPATH`` and its working directory), so the editable
install of the original tree is not used. Update the list when code moves.
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


@dataclass
class Mutant:
    name: str            # short id
    path: str            # module, relative to the repository root
    old: str             # text to replace: must occur exactly once
    new: str
    tests: tuple         # pytest arguments (files, ::nodes, -k expressions)
    what: str            # the bug, in words
    equivalent: str = ""  # why surviving is correct (no output can change), if it is
    also: tuple = ()     # further (old, new) edits of the same module, applied together

    @property
    def edits(self):
        return ((self.old, self.new),) + tuple(self.also)

    def apply(self, text: str) -> str:
        for old, new in self.edits:
            text = text.replace(old, new)
        return text


def m(name, path, old, new, tests, what, equivalent="", also=()):
    return Mutant(name, path, old, new, tuple(shlex.split(tests)), what, equivalent,
                  tuple(also))


CELL = "isomitsuba/cell/"
TRAV = "isomitsuba/traversal/"
NORM = "isomitsuba/normals/"
INTEG = "isomitsuba/integrators/"
VOL = "isomitsuba/volume/"

MUTANTS = [
    # ------------------------------------------------------------ cell methods
    m("brackets-open", CELL + "roots.py",
      "return ((f_lo <= 0) & (f_hi >= 0)) | ((f_lo >= 0) & (f_hi <= 0))",
      "return ((f_lo < 0) & (f_hi > 0)) | ((f_lo > 0) & (f_hi < 0))",
      "tests/test_cell.py", "a value exactly at the iso-value no longer counts as a crossing"),
    m("marmitt-refine-8", CELL + "marmitt.py",
      "def refine(k, lo, hi, margin=0.0, iterations: int = 12):",
      "def refine(k, lo, hi, margin=0.0, iterations: int = 8):",
      "tests/test_stability.py -k test05", "fix #1 undone: 8 refine steps instead of 12"),
    m("marmitt-deriv-unscaled", CELL + "marmitt.py",
      "qa, qb, c = 3 * a * scale, 2 * b * scale, c * scale",
      "qa, qb, c = 3 * a, 2 * b, c",
      "tests/test_regressions.py -k test11",
      "fix #3 undone: the derivative's coefficients are not scaled"),
    m("marmitt-middle-piece", CELL + "marmitt.py",
      "return hit_a | hit_b | hit_c, lo, hi", "return hit_a | hit_c, lo, hi",
      "tests/test_cell.py", "the piece between the derivative roots is never tested"),
    m("marmitt-hull-end", CELL + "marmitt.py",
      "((f0 > 0) & (b1 > 0) & (b2 > 0) & (f1 > 0))", "((f0 > 0) & (b1 > 0) & (f1 > 0))",
      "tests/test_cell.py tests/test_stability.py",
      "the one-sign shortcut ignores the Bernstein coefficient next to the end: a close "
      "root pair there is skipped"),
    m("marmitt-monotone-middle", CELL + "marmitt.py",
      "((d0 > 0) & (d1 > 0) & (d2 > 0))", "((d0 > 0) & (d2 > 0))",
      "tests/test_cell.py tests/test_stability.py",
      "the monotone shortcut tests the derivative at the ends only: a derivative with two "
      "roots inside passes"),
    m("ray-test-past-maxt", "isomitsuba/shape.py",
      "self._grid, self.cell_method, o_e64, d64, o_e, d, s_end, self._iso,\n                active, self._budget)",
      "self._grid, self.cell_method, o_e64, d64, o_e, d, s_end + 1, self._iso,\n                active, self._budget)",
      "tests/test_shape_api.py tests/test_scene.py -k ray_test",
      "shadow rays count hits up to one cell beyond maxt"),
    m("marmitt-newton-loose", CELL + "marmitt.py",
      "CONVERGED = 2.0 ** -23", "CONVERGED = 2.0 ** -8",
      "tests/test_error_bounds.py -k test01", "Newton stops at 4e-3 cells"),
    m("cubic-lerp-sign", CELL + "cubic.py",
      "e.append((c[2 * m] + q * ox, dr.fma(q, dx, 0)))",
      "e.append((c[2 * m] + q * ox, dr.fma(q, -dx, 0)))",
      "tests/test_cell.py", "the cubic's coefficients interpolate against the direction"),
    m("cubic-deriv-2a", CELL + "cubic.py",
      "return dr.fma(dr.fma(3 * a, s, 2 * b), s, c)", "return dr.fma(dr.fma(2 * a, s, 2 * b), s, c)",
      "tests/test_cell.py", "the cubic's derivative is wrong (splits at the wrong extrema)"),
    m("linear-is-midpoint", CELL + "interpolation.py",
      "return secant(lo, hi, eval_cubic(k, lo), eval_cubic(k, hi))",
      "return 0.5 * (lo + hi)",
      "tests/test_cell.py", "`linear` returns the middle of the interval"),
    m("neubauer-one-step", CELL + "interpolation.py",
      "for _ in range(self.iterations - 1):", "for _ in range(0):",
      "tests/test_cell.py", "`neubauer` stops after its first interpolation"),
    m("neubauer-wrong-side", CELL + "interpolation.py",
      "keep_lo = (fx <= 0) == (f_lo <= 0)", "keep_lo = (fx <= 0) != (f_lo <= 0)",
      "tests/test_cell.py", "`neubauer` keeps the wrong half of its bracket"),
    m("secant-unclamped", CELL + "roots.py",
      "return dr.select(dr.isfinite(x), dr.clip(x, lo, hi), 0.5 * (lo + hi))",
      "return dr.select(dr.isfinite(x), x, 0.5 * (lo + hi))",
      "tests/test_regressions.py -k test05", "the secant point is not clamped to its bracket"),
    m("linear-chord-weight", CELL + "roots.py",
      "x = dr.fma(-f_lo, (hi - lo) * dr.rcp(f_hi - f_lo), lo)",
      "x = dr.fma(-f_lo, (hi - lo) * dr.rcp(f_hi - 2 * f_lo), lo)",
      "tests/test_error_bounds.py -k test03", "the chord's root computed with a wrong slope"),
    m("sign-test-one-sided", CELL + "roots.py",
      "return ((f_lo <= 0) & (f_hi >= 0)) | ((f_lo >= 0) & (f_hi <= 0))",
      "return ((f_lo <= 0) & (f_hi >= 0))",
      "tests/test_error_bounds.py -k test02", "only rising crossings detected"),
    m("midpoint-is-entry", CELL + "interpolation.py",
      "    def refine(self, k, lo, hi, margin=0.0):\n        return 0.5 * (lo + hi)",
      "    def refine(self, k, lo, hi, margin=0.0):\n        return lo",
      "tests/test_cell.py", "`midpoint` returns the cell entry"),
    m("midpoint-segment-entry", CELL + "interpolation.py",
      "        return 0.5 * (lo + hi)\n\n\nclass Linear", "        return lo\n\n\nclass Linear",
      "tests/test_error_bounds.py -k test06", "march with `midpoint` returns the segment's start"),
    m("schwarze-unmapped", CELL + "schwarze.py",
      "length = dr.maximum(s1 - s0, 1e-30)", "length = dr.maximum(s1 - s0, 1e-30) * 0 + 1",
      "tests/test_regressions.py -k schwarze",
      "fix #8 undone: the cubic is solved in the ray parameter, not on [0, 1]"),
    m("schwarze-three-sign", CELL + "schwarze.py",
      "three = ~zero_d & (D < 0)", "three = ~zero_d & (D > 0)",
      "tests/test_cell.py", "Cardano and the trigonometric case swapped"),
    m("schwarze-t3", CELL + "schwarze.py",
      "t3 = -t * dr.cos(phi - dr.pi / 3) - shift", "t3 = -t * dr.cos(phi + dr.pi / 3) - shift",
      "tests/test_cell.py", "the third trigonometric root repeats the second"),
    m("schwarze-degenerate-loose", CELL + "schwarze.py",
      "degenerate = dr.abs(a) <= eps * scale",
      "degenerate = dr.abs(a) <= 1e-2 * scale",
      "tests/test_error_bounds.py -k test05",
      "cubics with a leading coefficient up to 1 % of the largest solved as quadratics"),
    m("schwarze-f0-zero", CELL + "schwarze.py",
      "        first = dr.select(f0 == 0, s0, first)\n", "",
      "tests/test_regressions.py -k test04",
      "an exact zero at the cell entry is not the first root"),
    # ------------------------------------------------------------ normals
    m("exact-normal-yz", NORM + "exact.py",
      "gx = bilerp(c[1] - c[0], c[3] - c[2], c[5] - c[4], c[7] - c[6], y, z)",
      "gx = bilerp(c[1] - c[0], c[3] - c[2], c[5] - c[4], c[7] - c[6], z, y)",
      "tests/test_normals.py", "the x derivative interpolated with y and z swapped"),
    m("grid-gradient-axes", NORM + "grid.py",
      "gz, gy, gx = np.gradient(values.astype(np.float64))",
      "gx, gy, gz = np.gradient(values.astype(np.float64))",
      "tests/test_normals.py tests/test_shape.py -k test13",
      "vertex gradients in tensor order instead of point order"),
    m("smooth-gz-sign", NORM + "smooth.py",
      "gz = 0.25 * sum(v[i, j, 1] - v[i, j, 0] for i in (0, 1) for j in (0, 1))",
      "gz = 0.25 * sum(v[i, j, 0] - v[i, j, 1] for i in (0, 1) for j in (0, 1))",
      "tests/test_normals.py", "the smooth normal's z component negated"),
    m("smooth-scale", NORM + "smooth.py",
      "gx = 0.25 * sum(v[1, j, k]", "gx = 0.5 * sum(v[1, j, k]",
      "tests/test_normals.py", "the smooth normal's x component doubled"),
    m("grid-weight", NORM + "grid.py",
      "w = [(1 - u[0]) * (1 - u[1]) * (1 - u[2]), u[0] * (1 - u[1]) * (1 - u[2]),",
      "w = [(1 - u[0]) * (1 - u[1]) * (1 - u[2]), u[0] * u[1] * (1 - u[2]),",
      "tests/test_regressions.py -k test06", "a wrong trilinear weight for the grid normals"),
    # ------------------------------------------------------------ traversals
    m("dda-tie-strict", TRAV + "dda.py",
      "exit_x = (tx <= ty) & (tx <= tz)",
      "exit_x = (tx < ty) & (tx < tz)",
      "tests/test_bounds.py::test01_budget_is_never_reached_on_correct_steps",
      "the DDA exit tie-break made strict: a tie advances no axis (used to hang)"),
    m("dda-no-budget", TRAV + "dda.py",
      "        active &= steps < budget\n\n    # Ended by", "\n\n    # Ended by",
      "tests/test_bounds.py -k 'test02 or test03'",
      "the step budget does not end the DDA loop"),
    m("dda-no-carried-entry", TRAV + "dda.py",
      "f0 = dr.select(carried, f_in, eval_cubic(k, mi.Float(0)))",
      "f0 = eval_cubic(k, mi.Float(0))",
      "tests/test_stability.py -k test08",
      "the entry value is not carried over from the previous cell (cracks at faces)"),
    m("dda-entry-cell", TRAV + "dda.py",
      "i = dr.select((d[a] < 0) & (o[a] == f), i - 1, i)", "i = dr.select(d[a] < 0, i, i)",
      "tests/test_pinned_outputs.py -k test01b",
      "an entry point on a cell face going down starts in the cell behind it"),
    m("macrocell-distance-double", TRAV + "macrocell.py",
      "        dist += ~reach\n", "        dist += np.uint8(2) * ~reach\n",
      "tests/test_macrocell.py", "empty-space distances overestimated (leaps over surface)"),
    m("macrocell-brick-boundary", TRAV + "macrocell.py",
      "for o in range(2, brick + 1):", "for o in range(2, brick):",
      "tests/test_macrocell.py", "a brick's min and max leave out its upper boundary nodes"),
    m("occupied-box-short", TRAV + "macrocell.py",
      "hi.append(float(min((hit[-1] + 1) * brick, n - 1)))",
      "hi.append(float(min(hit[-1] * brick, n - 1)))",
      "tests/test_macrocell.py", "the clip box ends one brick short"),
    m("pyramid-leap-too-far", TRAV + "pyramid.py",
      "box_size = dr.select(full, box_size, mi.Vector3i(level.size))",
      "box_size = dr.select(full, box_size, mi.Vector3i(2 * level.size))",
      "tests/test_traversal.py -k test01", "octree / nested leap over twice their node"),
    m("march-accumulates", TRAV + "march.py",
      "s_next = dr.minimum(mi.Float(steps + 1) * step, s_end)",
      "s_next = dr.minimum(s + step, s_end)",
      "tests/test_stability.py -k test15",
      "fix #5 undone: march accumulates s + step (stalls on long grids)"),
    m("march-no-budget", TRAV + "march.py",
      "        active &= steps < budget\n\n    return found", "\n\n    return found",
      "tests/test_bounds.py -k test04", "the step budget does not end the march loop"),
    m("march-refine-1", CELL + "base.py",
      "segment_iterations = 16", "segment_iterations = 1",
      "tests/test_error_bounds.py -k test04",
      "march's root refinement cut from 16 steps to 1"),
    m("march-step-double", TRAV + "march.py",
      "step = dr.opaque(mi.Float, self.step)", "step = dr.opaque(mi.Float, 2 * self.step)",
      "tests/test_bounds.py -k march tests/test_traversal.py",
      "march samples twice as far apart as asked"),
    m("grid-trilinear-order", "isomitsuba/grid.py",
      "y = [dr.lerp(x[2 * m], x[2 * m + 1], u.y) for m in range(2)]",
      "y = [dr.lerp(x[2 * m], x[2 * m + 1], u.z) for m in range(2)]",
      "tests/test_normals.py tests/test_traversal.py -k 'test02'",
      "the grid store's trilinear sample interpolates y with z's weight"),
    m("grid-cell-of", "isomitsuba/grid.py",
      "return mi.Vector3i(index % nx, (index // nx) % ny, index // (nx * ny))",
      "return mi.Vector3i(index % nx, (index // ny) % ny, index // (nx * ny))",
      "tests/test_support.py -k test03",
      "a hit's cell recovered from its node index with the wrong stride"),
    m("grid-half-subnormal-sign", "isomitsuba/grid.py",
      "small = dr.select(sign != 0, -small, small)", "small = small",
      "tests/test_sample_types.py",
      "float16 samples: negative subnormals (and -0) read back positive"),
    m("grid-half-word", "isomitsuba/grid.py",
      "return half_to_float(top >> 16)", "return half_to_float(word & 0xFFFF)",
      "tests/test_sample_types.py",
      "float16 samples: the low half of the word read for both samples in it"),
    m("cell-bits-axes", TRAV + "macrocell.py",
      "bit = mi.UInt32((idx[0] & 1) | ((idx[1] & 1) << 1) | ((idx[2] & 1) << 2))",
      "bit = mi.UInt32((idx[0] & 1) | ((idx[2] & 1) << 1) | ((idx[1] & 1) << 2))",
      "tests/test_traversal.py tests/test_stability.py",
      "the loop reads the straddle bit of the wrong cell of its brick (y and z swapped)"),
    m("cell-bits-touch", TRAV + "macrocell.py",
      "side = (v <= le).view(np.uint8) | ((v >= ge).view(np.uint8) << 1)",
      "side = (v < le).view(np.uint8) | ((v > ge).view(np.uint8) << 1)",
      "tests/test_macrocell.py tests/test_traversal.py",
      "cells whose corners only touch the iso-value are stepped over untested"),
    m("cell-bits-kernel-touch", TRAV + "macrocell.py",
      "le[i, j, k], ge[i, j, k] = v <= iso, v >= iso",
      "le[i, j, k], ge[i, j, k] = v < iso, v > iso",
      "tests/test_macrocell.py tests/test_traversal.py",
      "the cell bits' kernel: corners exactly at the iso-value do not count"),
    m("cell-bits-kernel-corners", TRAV + "macrocell.py",
      "key = (dx + c[0], dy + c[1], dz + c[2])", "key = (dx + c[0], dy + c[1], dz)",
      "tests/test_macrocell.py tests/test_traversal.py",
      "the cell bits' kernel reads only the lower face of each cell"),
    m("octree-sizes", TRAV + "octree.py",
      "return tuple(2 ** level for level in range(self.depth, 0, -1))",
      "return tuple(2 ** level for level in range(self.depth, 1, -1))",
      "tests/test_support.py -k test04", "the octree drops its finest level"),
    m("nested-sizes", TRAV + "nested.py",
      "return tuple(int(np.prod(f[i:])) for i in range(len(f)))",
      "return tuple(int(np.prod(f[i + 1:])) for i in range(len(f)))",
      "tests/test_support.py -k test04", "nested grids one level too fine (a brick size of 1)"),
    # ------------------------------------------------------------ shape
    m("hit-error-no-eval-term", "isomitsuba/shape.py",
      "(dr.abs(f) + 4e-6 * scale)", "(dr.abs(f) + 0 * scale)",
      "tests/test_regressions.py -k test02",
      "hit_error without the float32 evaluation term"),
    m("hit-error-no-world-term", "isomitsuba/shape.py",
      "world = dr.max(dr.abs(si.p)) * 2.0 ** -23", "world = dr.max(dr.abs(si.p)) * 0",
      "tests/test_regressions.py -k test07",
      "hit_error without the float32 rounding of the world point"),
    m("si-p-float32", "isomitsuba/shape.py",
      "si.p = mi.Point3f(self._grid_to_world64 @ mi.Point3d(p_grid64))",
      "si.p = ray(pi.t)",
      "tests/test_regressions.py -k test03", "fix #7 undone: si.p = ray(t) in float32"),
    m("t-residual-dropped", "isomitsuba/shape.py",
      "pi.prim_uv = mi.Point2f(mi.Float(t64 - mi.Float64(t)), 0)",
      "pi.prim_uv = mi.Point2f(0, 0)",
      "tests/test_regressions.py -k test03", "the float32 rounding residual of t is dropped"),
    m("zero-direction-hit", "isomitsuba/shape.py",
      "active &= (d_len > 0) & dr.isfinite(d_len)", "active &= dr.isfinite(d_len)",
      "tests/test_stability.py -k 'test13 or test14'",
      "fix #4 undone: a zero direction is not a miss",
      equivalent="a zero direction normalises to NaN, and every comparison downstream "
                 "(clip, loop, bracket) is false for NaN: still a miss (test13/test14 "
                 "pass); the explicit check makes that independent of NaN semantics"),
    m("refine-fixed-slack", CELL + "base.py",
      "slack = 8 * max(grid.shape_xyz) * 2.0 ** -24", "slack = 1e-4",
      "tests/test_stability.py -k test09",
      "fix #2 undone: the refine bracket widened by a fixed 1e-4 cells"),
    m("direction-unnormalised", "isomitsuba/shape.py",
      "d64 = mi.Vector3d(*(d64[a] * inv_len for a in range(3)))", "d64 = d64",
      "tests/test_stability.py -k test17",
      "fix #6 undone: the loop runs on the unnormalised grid-space direction",
      also=[("t64 = s64 * dr.rcp(d_len)", "t64 = s64"),
            ("mi.Float64(ray.maxt) * d_len\n", "mi.Float64(ray.maxt)\n")]),
    m("normal-faces-higher", "isomitsuba/shape.py",
      "mi.Normal3f(-grad[0], -grad[1], -grad[2])", "mi.Normal3f(grad[0], grad[1], grad[2])",
      "tests/test_shape.py", "normals face the higher-value side"),
    m("iso-not-opaque", "isomitsuba/shape.py",
      "self._iso = dr.opaque(mi.Float, iso_grid)", "self._iso = mi.Float(iso_grid)",
      "tests/test_shape.py -k test16", "the iso-value is baked into the kernel"),
    m("hits-beyond-maxt", "isomitsuba/shape.py",
      "        found &= t <= ray.maxt\n", "",
      "tests/test_regressions.py -k test08", "hits beyond ray.maxt are reported"),
    # ------------------------------------------------------------ bridge
    m("bridge-no-clip", INTEG + "bridge.py",
      "clipped.maxt = dr.minimum(ray.maxt, t)", "clipped.maxt = ray.maxt",
      "tests/test_scene.py -k test01", "an iso-surface behind a native shape wins"),
    m("bridge-offset-floor-only", INTEG + "bridge.py",
      "dr.maximum(2 * surface.hit_error(si, mine),\n                                         surface.spawn_floor)",
      "surface.spawn_floor + 0 * si.t",
      "tests/test_stability.py -k test21", "spawned rays leave iso-surfaces without an offset"),
    m("bridge-offset-side", INTEG + "bridge.py",
      "side = dr.select(dr.dot(si.n, d) >= 0, 1.0, -1.0)", "side = 1.0",
      "tests/test_path.py -k 'test07 or test08'",
      "spawned rays always start on the normal's side (refraction re-enters)"),
    m("bridge-ray-test-overwrite", INTEG + "bridge.py",
      "hit |= surface.ray_test(ray, active & ~hit)", "hit = surface.ray_test(ray, active)",
      "tests/test_scene.py -k test03", "an iso-surface's shadow test forgets native occluders"),
    # ------------------------------------------------------------ integrators
    m("direct-no-cosine", INTEG + "direct.py",
      "light * (base * cos_l + self.specular * highlight)",
      "light * (base + self.specular * highlight)",
      "tests/test_pinned_outputs.py", "Lambert's cosine dropped from Phong"),
    m("direct-reflect-sign", INTEG + "direct.py",
      "refl = 2 * cos_l * n - ds.d", "refl = 2 * cos_l * n + ds.d",
      "tests/test_pinned_outputs.py", "the specular lobe around the wrong direction"),
    m("direct-one-sided", INTEG + "direct.py",
      "n = dr.select(dr.dot(si.n, view) < 0, -si.n, si.n)", "n = si.n",
      "tests/test_pinned_outputs.py", "Phong no longer two-sided"),
    m("direct-ambient-white", INTEG + "direct.py",
      "result = self.ambient * base", "result = self.ambient + 0 * base",
      "tests/test_pinned_outputs.py", "ambient not tinted by the reflectance"),
    m("direct-no-shadows", INTEG + "direct.py",
      "return mi.Bool(active & ~bridge.ray_test(scene, shadow, surfaces, active))",
      "return mi.Bool(active)",
      "tests/test_pinned_outputs.py", "shadow rays never blocked"),
    m("direct-bsdf-no-weight", INTEG + "direct.py",
      "return dr.select(lit, value * em_weight, 0)", "return dr.select(lit, value, 0)",
      "tests/test_pinned_outputs.py", "bsdf shading ignores the emitter's weight"),
    m("frozen-sizes-ignored", INTEG + "frozen.py",
      "items = [_sizes(sensor, spp), len(scene.shapes())", "items = [len(scene.shapes())",
      "tests/test_frozen.py", "a frozen frame replayed after the film or sample count changed"),
    m("frozen-python-settings-ignored", INTEG + "frozen.py",
      "key = repr([x for x in items if not dr.is_jit_v(type(x))])", "key = ''",
      "tests/test_frozen.py", "a frozen frame replayed after to_world or a setting changed"),
    m("aov-normal-negated", INTEG + "aov.py",
      '"normal": [dr.select(valid, si.n[i], 0)', '"normal": [dr.select(valid, -si.n[i], 0)',
      "tests/test_pinned_outputs.py", "the normal channel negated"),
    m("aov-position-is-normal", INTEG + "aov.py",
      '"position": [dr.select(valid, si.p[i], 0)', '"position": [dr.select(valid, si.n[i], 0)',
      "tests/test_pinned_outputs.py", "the position channel filled with the normal"),
    m("aov-depth-from-origin", INTEG + "aov.py",
      '"depth": [dr.select(valid, si.t, 0)]', '"depth": [dr.select(valid, dr.norm(si.p), 0)]',
      "tests/test_pinned_outputs.py", "depth measured from the world origin"),
    m("aov-cell-miss-0", INTEG + "aov.py",
      "cell = dr.select(which > 0, mi.Float(si.prim_index), -1)",
      "cell = dr.select(valid, mi.Float(si.prim_index), -1)",
      "tests/test_pinned_outputs.py", "native-shape hits report a cell"),
    m("aov-steps-once", INTEG + "aov.py",
      "steps += mi.Float(surface.traversal_steps(ray, active))",
      "steps = mi.Float(surface.traversal_steps(ray, active))",
      "tests/test_pinned_outputs.py", "steps of only the last iso-surface"),
    m("path-no-mis", INTEG + "path.py",
      "mis_em = dr.select(ds.delta, 1, mis_weight(ds.pdf, bsdf_pdf))", "mis_em = mi.Float(1)",
      "tests/test_path.py -k 'test01 or test02'", "emitter samples not MIS-weighted"),
    m("path-rr-unweighted", INTEG + "path.py",
      "beta[rr_active] *= dr.rcp(rr_prob)", "beta[rr_active] *= 1",
      "tests/test_regressions.py -k test09", "Russian roulette survivors not reweighted"),
    m("multisample-radius-0", INTEG + "multisample.py",
      "around = hitreuse.neighbourhood(width, height, pixel, self.radius) if surfaces else []",
      "around = hitreuse.neighbourhood(width, height, pixel, 0) if surfaces else []",
      "tests/test_multisample.py -k test09", "iso-surface hit reuse looks at the own pixel only"),
    m("hitreuse-barycentric", INTEG + "hitreuse.py",
      "(b1 + b2 <= 1 + e)", "(b1 + b2 <= 2 + e)",
      "tests/test_regressions.py -k test10", "the triangle test accepts the mirrored triangle"),
    # ------------------------------------------------------------ samplers
    m("subpixel-row", "isomitsuba/samplers/subpixel.py",
      "return mi.Point2f((ix + du) / n, (iy + dv) / n)",
      "return mi.Point2f((ix + du) / n, (ix + dv) / n)",
      "tests/test_multisample.py -k 'test01 or test02'", "sub-pixel rows follow the column"),
    # ------------------------------------------------------------ readers
    m("den-trailing-accepted", VOL + "den.py",
      "        if size > expected_size:\n", "        if size > expected_size + 10 ** 9:\n",
      "tests/test_volume.py -k den", ".den files with trailing bytes accepted"),
    m("den-axes", VOL + "den.py",
      "np.uint8, map_length, HEADER_SIZE, (nz, ny, nx))",
      "np.uint8, map_length, HEADER_SIZE, (nz, nx, ny))",
      "tests/test_volume.py -k den", ".den samples reshaped with X and Y swapped"),
    m("vol-spacing", VOL + "vol.py",
      "spacing.append((b - a) / (n - 1) if b > a and n > 1 else 1.0)",
      "spacing.append((b - a) / n if b > a and n > 1 else 1.0)",
      "tests/test_volume.py -k vol", ".vol bbox mapped cell-centred"),
    m("nrrd-cell-centring", VOL + "nrrd.py",
      "lo + (0.5 * step if cell and not np.isnan(mins[c]) else 0.0)", "lo",
      "tests/test_volume_formats.py -k nrrd", "NRRD cell centring ignored"),
    m("nifti-axes", VOL + "nifti.py",
      "return make_volume(path, array.transpose(2, 1, 0), to_object=affine, frame=",
      "return make_volume(path, array.transpose(2, 0, 1), to_object=affine, frame=",
      "tests/test_volume_formats.py -k nifti", "NIfTI axes permuted"),
    m("dicom-pixel-spacing", VOL + "dicom.py",
      "r * dx, c * dy, step", "r * dy, c * dx, step",
      "tests/test_volume_formats.py -k dicom", "DICOM row and column spacing swapped"),
    m("dicom-no-intercept", VOL + "dicom.py",
      "pixels.astype(np.float64) * s.slope + s.intercept", "pixels.astype(np.float64) * s.slope",
      "tests/test_volume_formats.py -k dicom", "DICOM RescaleIntercept ignored"),
    m("iso-range-inclusive", VOL + "volume.py",
      "not (lo < iso < hi)", "not (lo <= iso <= hi)",
      "tests/test_volume.py -k iso tests/test_shape.py -k test19",
      "an iso-value equal to the data's minimum or maximum accepted"),
    m("raw-axes", VOL + "raw.py",
      "data = map_samples(path, dt, count, 0, (nz, ny, nx))",
      "data = map_samples(path, dt, count, 0, (nz, nx, ny))",
      "tests/test_volume_formats.py -k raw", "raw samples reshaped with X and Y swapped"),
    # ------------------------------------------------------------ CLI
    m("cli-split-order", "isomitsuba/cli.py",
      "return [q + 1] * r + [q] * (passes - r)", "return [q] * r + [q + 1] * (passes - r)",
      "tests/test_cli.py -k test10", "passes' sample counts do not add up"),
    m("cli-passes-unweighted", "isomitsuba/cli.py",
      "image = np.array(bitmap, dtype=np.float64) * n", "image = np.array(bitmap, dtype=np.float64)",
      "tests/test_cli.py -k 'test11 or test12 or test13'",
      "the passes' mean not weighted by samples"),
    m("isovalues-otsu", "isomitsuba/isovalues.py",
      "w1 = total - w0", "w1 = total + w0", "tests/test_cli.py -k 'test08 or test06'",
      "Otsu's second class weight wrong"),
    m("isovalues-valleys-order", "isomitsuba/isovalues.py",
      "return [k for _, k in sorted(found, reverse=True)[:keep]]",
      "return [k for _, k in sorted(found)[:keep]]",
      "tests/test_cli.py -k 'test06 or test08'", "the shallowest valleys suggested"),
    m("progress-eta-total", "isomitsuba/progress.py",
      "return per_unit * (self.total - self.done)", "return per_unit * self.total",
      "tests/test_cli.py -k test15", "the ETA counts the finished passes again"),
    m("data-search-order", "isomitsuba/data.py",
      "return extra + [REPO_DATA, DEBIAN_EXAMPLES]", "return [REPO_DATA, DEBIAN_EXAMPLES] + extra",
      "tests/test_support.py", "$ISOMITSUBA_DATA searched after the repository's data/"),
    m("autoscene-distance", "isomitsuba/autoscene.py",
      "distance = float(np.max(MARGIN * np.maximum(across_x / tan_x, across_y / tan_y)",
      "distance = float(np.max(MARGIN * np.minimum(across_x / tan_x, across_y / tan_y)",
      "tests/test_autoscene.py -k test02", "the camera frames only the narrower side"),
    m("sweep-range-stop", "isomitsuba/distributed/sweep.py",
      "count = int(math.floor((stop - start) / step + 1e-9)) + 1",
      "count = int(math.floor((stop - start) / step + 1e-9))",
      "tests/test_sweep_plan.py -k test01", "sweep ranges leave out their stop value"),
    m("viewer-zoom-sign", "isomitsuba/viewer/camera.py",
      "self.distance *= float(np.exp(ZOOM_RATE * np.clip(amount, -1000, 1000)))",
      "self.distance *= float(np.exp(-ZOOM_RATE * np.clip(amount, -1000, 1000)))",
      "tests/test_viewer.py -k test01", "the viewer's wheel zooms the wrong way"),
    m("uv-sphere-pole", "isomitsuba/study/objectscene.py",
      "return radius * np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),",
      "return radius * np.stack([np.cos(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),",
      "tests/test_support.py", "the object scenes' sphere mesh is not a sphere"),
    # ------------------------------------------------------------ support modules
    m("preflight-llvm15", "isomitsuba/preflight.py",
      "MIN_LLVM_MAJOR = 17", "MIN_LLVM_MAJOR = 15",
      "tests/test_preflight.py", "libLLVM 15 accepted"),
    m("reference-gradient-x", "isomitsuba/reference.py",
      "dx = v[:, 1] - v[:, 0]", "dx = v[:, 0] - v[:, 1]",
      "tests/test_reference.py", "the float64 reference's x derivative negated"),
]


def _copy_tree(dst: Path):
    """The working tree (tracked and untracked, not ignored) into ``dst``; data linked."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = REPO / rel
        if not src.is_file():
            continue                         # deleted in the working tree
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst / rel)
    if (REPO / "data").exists():
        (dst / "data").symlink_to(REPO / "data")


def check(mutant) -> str:
    """'' if the mutant applies cleanly, else why not."""
    path = REPO / mutant.path
    if not path.exists():
        return f"{mutant.path} does not exist"
    text = path.read_text()
    for old, _ in mutant.edits:
        n = text.count(old)
        if n != 1:
            return f"pattern {old[:60]!r} found {n} times in {mutant.path} (expected once)"
    try:
        compile(mutant.apply(text), mutant.path, "exec")
    except SyntaxError as e:
        return f"the mutated module does not compile: {e}"
    return ""


def run_tests(tree: Path, tests, timeout: float):
    """(outcome, seconds, tail of the output) of pytest on ``tests`` in ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
           "-o", "addopts=", *tests]
    start = time.monotonic()
    try:
        done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True,
                              timeout=timeout, start_new_session=True)
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"")
        out = out.decode() if isinstance(out, bytes) else out
        return "timed out", time.monotonic() - start, out[-600:]
    seconds = time.monotonic() - start
    tail = (done.stdout + done.stderr)[-600:]
    if done.returncode == 0:
        return "survived", seconds, tail
    if done.returncode == 1:
        return "killed", seconds, tail
    return f"error (pytest status {done.returncode})", seconds, tail


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated mutant names")
    ap.add_argument("--check", action="store_true", help="check the patterns only")
    ap.add_argument("--baseline", action="store_true",
                    help="run each selected mutant's tests on the unmutated copy")
    ap.add_argument("--timeout", type=float, default=420, help="seconds per mutant")
    ap.add_argument("--markdown", action="store_true", help="print a markdown table")
    ap.add_argument("--list", action="store_true", help="list the mutants")
    ap.add_argument("-v", "--verbose", action="store_true", help="show every run's output tail")
    args = ap.parse_args(argv)

    chosen = MUTANTS
    if args.only:
        names = args.only.split(",")
        unknown = set(names) - {mu.name for mu in MUTANTS}
        if unknown:
            ap.error(f"unknown mutants: {', '.join(sorted(unknown))}")
        chosen = [mu for mu in MUTANTS if mu.name in names]
    if args.list:
        for mu in chosen:
            print(f"{mu.name:28} {mu.path:36} {mu.what}")
        return 0

    stale = [(mu, why) for mu in chosen if (why := check(mu))]
    for mu, why in stale:
        print(f"STALE {mu.name}: {why}", file=sys.stderr, flush=True)
    if args.check:
        print(f"{len(chosen) - len(stale)} of {len(chosen)} mutants apply; {len(stale)} STALE")
        return 1 if stale else 0

    results = []
    with tempfile.TemporaryDirectory(prefix="isomitsuba-mutants-") as tmp:
        tree = Path(tmp) / "tree"
        tree.mkdir()
        _copy_tree(tree)
        for mu in chosen:
            if any(mu is s for s, _ in stale):
                results.append((mu, "STALE", 0.0, ""))
                continue
            target = tree / mu.path
            original = target.read_text()
            if not args.baseline:
                target.write_text(mu.apply(original))
            try:
                outcome, seconds, tail = run_tests(tree, mu.tests, args.timeout)
            finally:
                target.write_text(original)
            if args.baseline:
                outcome = "passes" if outcome == "survived" else f"BASELINE {outcome}"
            results.append((mu, outcome, seconds, tail))
            note = f" (equivalent: {mu.equivalent})" if outcome == "survived" and mu.equivalent else ""
            print(f"{outcome:10} {seconds:6.1f} s  {mu.name}: {mu.what}{note}", flush=True)
            if args.verbose or outcome.startswith(("error", "BASELINE")):
                print("    " + tail.replace("\n", "\n    "), flush=True)

    counts = {}
    for _, outcome, _, _ in results:
        counts[outcome] = counts.get(outcome, 0) + 1
    print("\n" + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) +
          f" of {len(results)} mutants")
    if args.markdown:
        print("\n| mutant | module | bug | tests | result |\n|---|---|---|---|---|")
        for mu, outcome, seconds, _ in results:
            result = outcome + (f" (equivalent: {mu.equivalent})"
                                if outcome == "survived" and mu.equivalent else "")
            print(f"| `{mu.name}` | `{mu.path.removeprefix('isomitsuba/')}` | {mu.what} | "
                  f"`{' '.join(mu.tests)}` | {result} |")
    bad = [r for r in results if r[1] == "STALE" or r[1].startswith(("error", "BASELINE"))
           or (r[1] == "survived" and not r[0].equivalent)]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
