"""``isodirect``: direct illumination of scenes with iso-surfaces and native shapes.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - shading
     - string
     - ``phong``: the study's local illumination model, from every emitter of the scene;
       ``bsdf``: the surface's Mitsuba BSDF evaluated under one sampled emitter per
       sample (emitter sampling only, no MIS). (Default: ``phong``)
   * - ambient
     - float
     - Phong ambient weight, times the surface's diffuse reflectance. (Default: 0.1)
   * - specular
     - float
     - Phong specular weight (white highlights). (Default: 0.3)
   * - exponent
     - float
     - Phong specular exponent. (Default: 32)
   * - shadows
     - boolean
     - Trace shadow rays to the emitters. (Default: true)
   * - hide_emitters
     - boolean
     - Hide directly visible emitters (environment, area lights). (Default: false)
   * - freeze
     - boolean
     - Opt-in: replay each frame's recorded kernels instead of tracing them again
       (``dr.freeze``, :mod:`.frozen`), in scenes of iso-surfaces only: the same
       images, less Python per frame; read the image ``mi.render`` returns, not the
       film's ``bitmap()`` (:mod:`.frozen`). (Default: false)

Phong shading is two-sided (the normal is flipped towards the viewer); its diffuse
colour is the BSDF's ``eval_diffuse_reflectance``. Light arrives from each emitter's
``sample_direction``: radiant intensity over squared distance for a point light,
irradiance for a directional one.

In XML: ``<integrator type="isodirect"><string name="shading" value="bsdf"/></integrator>``;
in Python: ``{"type": "isodirect", "shading": "phong", "exponent": 16}``.

Differentiable in ``llvm_ad_*`` variants with respect to iso-surface parameters
(``mi.traverse``: ``ID.iso``, ``ID.data``, ``ID.to_world``) and the usual Mitsuba ones,
through Mitsuba's default naive-AD ``render_forward`` / ``render_backward``; iso-surface
hits are attached by :mod:`isomitsuba.attach`, silhouettes and shadow edges excluded
(``docs/differentiable.md``).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..errors import check_choice
from . import bridge, frozen

SHADING = ("phong", "bsdf")


class IsoDirectIntegrator(mi.SamplingIntegrator):
    """Direct illumination, Phong or BSDF, over native shapes and iso-surfaces."""

    def __init__(self, props):
        super().__init__(props)
        self.shading = check_choice("shading", props.get("shading", "phong"), SHADING)
        self.ambient = props.get("ambient", 0.1)
        self.specular = props.get("specular", 0.3)
        self.exponent = props.get("exponent", 32.0)
        self.shadows = props.get("shadows", True)
        self.hide_emitters = props.get("hide_emitters", False)
        self.freeze = props.get("freeze", False)

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return frozen.render(self, scene, sensor, seed, spp, develop, evaluate)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        surfaces = bridge.isosurfaces(scene)
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)

        # ---------------------- Primary hit over all shapes ----------------------
        si = bridge.ray_intersect(scene, ray, surfaces, active)
        return (self.shade(scene, sampler, ray, si, surfaces, active), active & si.is_valid(),
                [])

    def shade(self, scene, sampler, ray, si, surfaces, active=True):
        """Radiance towards ``ray`` from its hit ``si`` (found by any means: the
        ``multisample`` integrator shades its candidate hits with this)."""
        valid = mi.Bool(active) & si.is_valid()

        # ---------------------- Directly visible emitters ------------------------
        result = mi.Spectrum(0)
        emitter = si.emitter(scene, active)
        if not self.hide_emitters and emitter is not None:   # None: scalar, no emitter
            result += emitter.eval(si, active)

        if not dr.is_jit_v(mi.Float) and not valid:   # scalar miss: si.bsdf() would crash
            return result
        bsdf = si.bsdf(ray)
        if self.shading == "phong":
            result += self._phong(scene, sampler, si, bsdf, ray, surfaces, valid)
        else:
            result += self._bsdf(scene, sampler, si, bsdf, surfaces, valid)
        return result

    def _visible(self, scene, si, ds, surfaces, active, offset):
        """Shadow test from ``si`` to the emitter sample ``ds``."""
        if not self.shadows:
            return active
        shadow = bridge.spawn_ray_to(si, ds.p, surfaces, offset)
        # mi.Bool: in scalar variants `~` of a Python bool is an int (-1 / -2)
        return mi.Bool(active & ~bridge.ray_test(scene, shadow, surfaces, active))

    def _phong(self, scene, sampler, si, bsdf, ray, surfaces, active):
        # ---------------------- Phong local illumination -------------------------
        base = bsdf.eval_diffuse_reflectance(si, active)
        view = -ray.d
        n = dr.select(dr.dot(si.n, view) < 0, -si.n, si.n)     # two-sided
        result = self.ambient * base
        offset = bridge.spawn_offset(si, surfaces) if self.shadows else None
        for emitter in scene.emitters():
            ds, light = emitter.sample_direction(si, sampler.next_2d(active), active)
            lit = self._visible(scene, si, ds, surfaces, active & (ds.pdf > 0), offset)
            cos_l = dr.dot(n, ds.d)
            lit &= cos_l > 0
            refl = 2 * cos_l * n - ds.d
            highlight = dr.power(dr.maximum(dr.dot(refl, view), 0), self.exponent)
            result += dr.select(lit, light * (base * cos_l + self.specular * highlight), 0)
        return result

    def _bsdf(self, scene, sampler, si, bsdf, surfaces, active):
        # ---------------------- BSDF under one sampled emitter -------------------
        ctx = mi.BSDFContext()
        ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(active), False,
                                                       active)
        lit = self._visible(scene, si, ds, surfaces, active & (ds.pdf > 0), None)
        value = bsdf.eval(ctx, si, si.to_local(ds.d), lit)
        return dr.select(lit, value * em_weight, 0)

    def aov_names(self):
        return []

    def to_string(self):
        return f"IsoDirectIntegrator[shading={self.shading}, shadows={self.shadows}]"


mi.register_integrator("isodirect", lambda props: IsoDirectIntegrator(props))
