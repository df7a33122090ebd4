"""``isopath``: a unidirectional path tracer for scenes with iso-surfaces.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - max_depth
     - integer
     - Longest path, in segments; -1: unbounded, 1: emitters seen directly only.
       (Default: -1)
   * - rr_depth
     - integer
     - Path depth at which Russian roulette starts. (Default: 5)
   * - hide_emitters
     - boolean
     - Hide directly visible emitters. (Default: false)
   * - freeze
     - boolean
     - Opt-in: replay each frame's recorded kernels instead of tracing them again
       (``dr.freeze``, :mod:`.frozen`), in scenes of iso-surfaces only: the same
       images, less Python per frame; read the image ``mi.render`` returns, not the
       film's ``bitmap()`` (:mod:`.frozen`). (Default: false)

The same estimator as Mitsuba's ``path`` integrator: emitter sampling and BSDF
sampling combined by multiple importance sampling (power heuristic), Russian roulette
after ``rr_depth`` bounces, any Mitsuba BSDF, area lights, environment maps, point and
directional lights. Every intersection and shadow query goes through
:mod:`.bridge`, so iso-surfaces and native shapes occlude and light each other. Like
``path``, it differentiates through naive AD (Mitsuba's default ``render_forward`` /
``render_backward``): gradients with respect to iso-surface parameters reach the hits
through :mod:`isomitsuba.attach`, silhouettes and shadow edges excluded. It needs an ``llvm_*`` or ``cuda_*`` variant
(``scalar_*`` variants are refused).

In XML: ``<integrator type="isopath"><integer name="max_depth" value="8"/></integrator>``.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..errors import ParameterError
from . import bridge, frozen


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (beta = 2); 0 where both densities are 0."""
    a2 = pdf_a * pdf_a
    w = a2 / (a2 + pdf_b * pdf_b)
    return dr.select(dr.isfinite(w), w, 0)


class IsoPathIntegrator(mi.SamplingIntegrator):
    """Path tracing with MIS over native shapes and iso-surfaces."""

    def __init__(self, props):
        super().__init__(props)
        if not dr.is_jit_v(mi.Float):
            raise ParameterError(f"isopath needs an llvm_* or cuda_* variant, not "
                                 f"{mi.variant()} (isodirect and isoaov run in scalar "
                                 f"variants)")
        self.max_depth = props.get("max_depth", -1)
        self.rr_depth = props.get("rr_depth", 5)
        self.hide_emitters = props.get("hide_emitters", False)
        self.freeze = props.get("freeze", False)

        if self.max_depth < -1 or self.max_depth == 0:
            raise ValueError(f"isopath: max_depth must be -1 (unbounded) or >= 1, got "
                             f"{self.max_depth}")
        if self.rr_depth < 1:
            raise ValueError(f"isopath: rr_depth must be >= 1, got {self.rr_depth}")

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return frozen.render(self, scene, sensor, seed, spp, develop, evaluate)

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        surfaces = bridge.isosurfaces(scene)
        # Configuration is resolved here, outside the traced loop
        max_depth = mi.UInt32(0xFFFFFFFF if self.max_depth < 0 else self.max_depth)
        rr_depth = mi.UInt32(self.rr_depth)
        show_first = mi.Bool(not self.hide_emitters)
        ctx = mi.BSDFContext()

        # ------------------------- Loop state -------------------------
        ray = mi.Ray3f(ray)
        L = mi.Spectrum(0)                      # radiance accumulated along the path
        beta = mi.Spectrum(1)                   # path throughput weight
        eta = mi.Float(1)                       # index of refraction ratio, for RR
        depth = mi.UInt32(0)                    # depth of the current vertex
        prev_si = dr.zeros(mi.Interaction3f)    # previous vertex, for MIS on emitters
        prev_bsdf_pdf = mi.Float(1)
        prev_bsdf_delta = mi.Bool(True)
        valid_ray = mi.Bool(False)
        active = mi.Bool(active)

        # The read-only configuration is not loop state: otherwise Dr.Jit traces the
        # whole body (two iso-surface traversals) twice per frame to drop it again
        while dr.hint(active, max_iterations=-1, label="isopath",
                      exclude=[max_depth, rr_depth, show_first]):
            si = bridge.ray_intersect(scene, ray, surfaces, active)

            # ---------------------- Direct emission ----------------------
            ds = mi.DirectionSample3f(scene, si, prev_si)
            em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta)
            mis_bsdf = dr.select(prev_bsdf_delta, 1, mis_weight(prev_bsdf_pdf, em_pdf))
            seen = active & ((depth > 0) | show_first)
            L = dr.fma(beta, ds.emitter.eval(si, seen & (prev_bsdf_pdf > 0)) * mis_bsdf, L)

            active_next = (depth + 1 < max_depth) & si.is_valid() & active
            valid_ray |= active & si.is_valid()
            bsdf = si.bsdf(ray)

            # ---------------------- Emitter sampling ----------------------
            active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False,
                                                           active_em)
            active_em &= ds.pdf != 0
            offset = bridge.spawn_offset(si, surfaces)       # once for both spawned rays
            blocked = bridge.ray_test(scene, bridge.spawn_ray_to(si, ds.p, surfaces, offset),
                                      surfaces, active_em)
            active_em &= ~blocked
            wo = si.to_local(ds.d)
            bsdf_val, bsdf_pdf = bsdf.eval_pdf(ctx, si, wo, active_em)
            mis_em = dr.select(ds.delta, 1, mis_weight(ds.pdf, bsdf_pdf))
            L = dr.fma(beta, dr.select(active_em, bsdf_val * em_weight * mis_em, 0), L)

            # ---------------------- BSDF sampling ----------------------
            bs, bsdf_weight = bsdf.sample(ctx, si, sampler.next_1d(), sampler.next_2d(),
                                          active_next)
            ray = bridge.spawn_ray(si, si.to_world(bs.wo), surfaces, offset)
            beta *= bsdf_weight
            eta *= bs.eta
            prev_si = mi.Interaction3f(si)
            prev_bsdf_pdf = bs.pdf
            prev_bsdf_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            depth[active] += 1

            # ---------------------- Russian roulette ----------------------
            beta_max = dr.max(mi.unpolarized_spectrum(beta))
            active_next &= beta_max != 0
            rr_prob = dr.minimum(beta_max * eta * eta, 0.95)
            rr_active = depth >= rr_depth
            beta[rr_active] *= dr.rcp(rr_prob)
            rr_continue = sampler.next_1d() < rr_prob
            active_next &= ~rr_active | rr_continue
            active = active_next

        return L, valid_ray, []

    def aov_names(self):
        return []

    def to_string(self):
        return (f"IsoPathIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}, "
                f"hide_emitters={self.hide_emitters}]")


mi.register_integrator("isopath", lambda props: IsoPathIntegrator(props))
