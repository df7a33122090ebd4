#!/usr/bin/env python
"""Why a 512^3 frame costs more than a 128^3 one at the same screen coverage.

    .venv/bin/python scripts/frame_growth.py [--sizes 128,256,512] [--rounds 8]

For the gyroid clipped to a ball (:func:`isomitsuba.study.fields.gyroid_ball`, float32,
iso 100.5) at each N^3, 512^2 parallel rays over the same fraction of the grid (so the
same screen coverage), the default ``macrocell`` traversal (one and two levels):

- loop steps per ray (mean, p90, max: a SIMD packet runs as long as its longest walk);
- the time of ``ray_intersect_preliminary`` alone (no shading), median of ``--rounds``,
  with the samples in their normal (Z, Y, X) layout and, as an experiment, in bricks of
  8^3 nodes (x fastest inside a brick), the same hits bit for bit. If the growth were
  cache misses of the corner gathers, the bricked layout would recover it.

Prints the machine header (CPU, ISA, SIMD width) and the load average. The bricked store
is a test harness here, not a product feature (docs/results-levels.md says what it
measured).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass

import numpy as np

import isomitsuba

BRICK = 8


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="128,256,512")
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.grid import CORNERS, GridStore, gather
    from isomitsuba.shape import IsoSurface
    from isomitsuba.study.fields import gyroid_ball
    from isomitsuba.study.rays import parallel_rays
    from isomitsuba.study.report import machine_info
    from isomitsuba.traversal import make_traversal

    shift = BRICK.bit_length() - 1

    @dataclass
    class BrickedStore(GridStore):
        """float32 samples in bricks of BRICK^3 nodes (x fastest inside a brick)."""

        def address(self, x, y, z):
            bx = -(-self.shape_xyz[0] // BRICK)
            by = -(-self.shape_xyz[1] // BRICK)
            x, y, z = mi.UInt32(x), mi.UInt32(y), mi.UInt32(z)
            brick = (x >> shift) + bx * ((y >> shift) + by * (z >> shift))
            m = BRICK - 1
            return ((brick << (3 * shift)) + (x & m) + ((y & m) << shift)
                    + ((z & m) << (2 * shift)))

        def corners(self, idx, iso, active):
            return [gather(self.values, self.address(idx.x + i, idx.y + j, idx.z + k),
                           active) - iso for i, j, k in CORNERS]

    def bricked(v):
        p = np.zeros([-(-m // BRICK) * BRICK for m in v.shape], np.float32)
        p[:v.shape[0], :v.shape[1], :v.shape[2]] = v
        bz, by, bx = (m // BRICK for m in p.shape)
        p = p.reshape(bz, BRICK, by, BRICK, bx, BRICK).transpose(0, 2, 4, 1, 3, 5)
        return np.ascontiguousarray(p).ravel()

    info = machine_info(mi, dr)
    print(f"CPU {info['cpu']}, ISA {info['isa']}, Dr.Jit LLVM SIMD width "
          f"{info['simd_width']}, kernels {info['drjit_kernels']}, "
          f"{info['drjit_threads']} threads; Mitsuba {info['mitsuba']}, Dr.Jit {info['drjit']}")
    print("load average at start:", ", ".join(f"{x:.2f}" for x in os.getloadavg()))

    def frame(shape, ray):
        t = time.perf_counter()
        dr.eval(shape.ray_intersect_preliminary(ray).t)
        dr.sync_thread()
        return time.perf_counter() - t

    print("| N | levels | steps/ray mean | p90 | max | traversal ms, (Z,Y,X) layout | "
          "8^3-brick layout | same hits |")
    print("|---|---|---|---|---|---|---|---|")
    for n in (int(s) for s in args.sizes.split(",")):
        v = gyroid_ball(n, np.float32)
        o, d = parallel_rays(0.1 * n, 0.9 * n, 512, [0.3, 0.2, 1.0], -0.5 * n)
        ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
        for levels in ("1", "2"):
            plain = IsoSurface(v, iso=100.5,
                               traversal=make_traversal("macrocell", levels=levels))
            brick = IsoSurface(v, iso=100.5,
                               traversal=make_traversal("macrocell", levels=levels))
            g = brick._grid
            brick._grid = BrickedStore(values=dr.copy(mi.Float(bricked(v))),
                                       shape_xyz=g.shape_xyz, dtype="float32")
            steps = np.array(plain.traversal_steps(ray))
            for s in (plain, brick):                      # warm-up, compile
                frame(s, ray)
                frame(s, ray)
            ta, tb = [], []
            for _ in range(args.rounds):                  # interleaved A/B
                ta.append(frame(plain, ray))
                tb.append(frame(brick, ray))
            same = np.array_equal(np.array(plain.ray_intersect_preliminary(ray).t),
                                  np.array(brick.ray_intersect_preliminary(ray).t))
            print(f"| {n}^3 | {levels} | {steps.mean():.2f} | {np.percentile(steps, 90):.0f} "
                  f"| {steps.max()} | {np.median(ta) * 1e3:.1f} | {np.median(tb) * 1e3:.1f} "
                  f"| {same} |", flush=True)
    print("load average at end:", ", ".join(f"{x:.2f}" for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
