#!/usr/bin/env python
"""Where the isosurface's render kernel spends its time, and what the ray order costs.

    .venv/bin/python scripts/kernel_stages.py [--rounds 10] [--isa native|avx2]

The core benchmark's scene (BrainSmall, iso 35, README view, 512^2 pixel-centre camera
rays), one Dr.Jit thread, kernel execution times from ``dr.kernel_history`` (minimum and
median over ``--rounds``, variants interleaved), in one process:

- **stages**: the kernel cut after each stage of the isosurface (camera rays; + the
  float64 ray setup, the traversal replaced by no walk; + the traversal loop, the hit at
  the bracket's midpoint; + the placement (full preliminary intersection); + the surface
  interaction; the whole ``isodirect`` sample), and the mesh's whole sample beside it;
- **ray order** (``--order``): the whole sample of both peers with the pixels in
  Mitsuba's row order and in tiles (4x4, 2x8, 8x2, 8x8, 16x16), images compared.

Differences between consecutive stages are what each stage costs, within the noise of
the minima. ``--isa avx2`` re-starts under the AVX2 proxy (Dr.Jit's kernels and Embree,
``isomitsuba.isa``). Results: ``docs/perf.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--isa", default="native", choices=("native", "avx2"))
    p.add_argument("--order", action="store_true", help="time the ray orders instead")
    args = p.parse_args(argv)
    if argv is None:
        from isomitsuba.isa import reexec
        reexec(args.isa)
    import numpy as np

    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba import isa
    from isomitsuba.integrators import bridge
    from isomitsuba.study.bench import ISO_DEFAULT, PRIMARY_MESH, Bench
    from isomitsuba.study.report import cpu_isa, cpu_model
    from isomitsuba.traversal.dda import first_cell

    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.set_thread_count(1)
    res = 512
    b = Bench(mi, dr, res, 35.0, lambda line: None)
    iso_scene, mesh_scene = b.builder(ISO_DEFAULT)(), b.builder(PRIMARY_MESH)()
    surf = bridge.isosurfaces(iso_scene)[0]
    row_major = np.arange(res * res)

    def rays(scene, pix):
        x, y = mi.Float(pix % res) + 0.5, mi.Float(pix // res) + 0.5
        ray, _ = scene.sensors()[0].sample_ray(0.0, 0.5, mi.Point2f(x / res, y / res),
                                               mi.Point2f(0.5))
        return ray

    def sample(scene, pix):
        sampler = scene.sensors()[0].sampler().clone()
        sampler.seed(0, res * res)
        L, _, _ = scene.integrator().sample(scene, sampler, rays(scene, pix))
        # One scatter (three into one array would be three kernels, each recomputing
        # the frame): the channels' sum per pixel, in row-major pixel order
        out = dr.zeros(mi.Float, res * res)
        dr.scatter(out, L[0] + L[1] + L[2], pix)
        return out

    # Traversal replacements for the cut stages (the class's find, swapped in)
    kind = type(surf.grid_traversal)
    full_find = kind.find

    def no_walk(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        never = active & (s_end < 0) & (o.x + d.y > 1e30)      # keeps the setup alive
        return never, mi.Vector3i(0), mi.Float64(s_end), mi.UInt32(0), mi.Bool(False)

    def midpoint(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        hit = first_cell(grid, self.skip, o, d, s_end, iso, method.bracket, active, budget)
        return (hit.found, hit.cell, mi.Float64(hit.s_cell) + mi.Float64(0.5 * (hit.lo + hit.hi)),
                hit.steps, hit.exhausted)

    def si(scene, pix):
        s = bridge.ray_intersect(scene, rays(scene, pix), [surf])
        return s.n.x + s.t

    if args.order:
        def tiles(tw, th):
            i = np.arange(res * res)
            t, q = i // (tw * th), i % (tw * th)
            return (t % (res // tw)) * tw + q % tw + res * ((t // (res // tw)) * th + q // tw)
        orders = {"rows": row_major, **{f"{w}x{h}": tiles(w, h) for w, h in
                                        ((4, 4), (2, 8), (8, 2), (8, 8), (16, 16))}}
        variants = [(f"{peer} {name}", sc, sample, None, pix)
                    for peer, sc in (("isosurface", iso_scene), ("mesh", mesh_scene))
                    for name, pix in orders.items()]
    else:
        variants = [
            ("camera rays", iso_scene, lambda s, p: rays(s, p).o.x + rays(s, p).d.y, None,
             row_major),
            ("+ float64 ray setup", iso_scene,
             lambda s, p: surf.ray_intersect_preliminary(rays(s, p)).t, no_walk, row_major),
            ("+ traversal loop", iso_scene,
             lambda s, p: surf.ray_intersect_preliminary(rays(s, p)).t, midpoint, row_major),
            ("+ placement", iso_scene,
             lambda s, p: surf.ray_intersect_preliminary(rays(s, p)).t, None, row_major),
            ("+ surface interaction", iso_scene, si, None, row_major),
            ("whole sample (shading, film)", iso_scene, sample, None, row_major),
            ("mesh: whole sample", mesh_scene, sample, None, row_major)]
    times, images = {}, {}
    for rnd in range(args.rounds):
        for name, scene, fn, find, pix in variants:
            kind.find = find or full_find
            try:
                dr.kernel_history()
                out = fn(scene, mi.UInt32(pix))
                dr.eval(out)
                dr.sync_thread()
            finally:
                kind.find = full_find
            ks = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            times.setdefault(name, []).append(sum(k["execution_time"] for k in ks))
            if rnd == 0 and args.order:
                images[name] = np.array(out)
    print(f"cpu: {cpu_model()}, {cpu_isa()}; Dr.Jit kernels: {isa.describe()}; "
          f"{isa.describe_embree()}; 1 thread, {args.rounds} rounds, kernel ms")
    for name, *_ in variants:
        t = times[name]
        same = ""
        if args.order:
            peer = name.split()[0]
            same = f"  image as rows: {np.array_equal(images[name], images[peer + ' rows'])}"
        print(f"  {name:30s} min {min(t):6.2f}  median {np.median(t):6.2f}{same}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
