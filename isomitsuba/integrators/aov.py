"""``isoaov``: arbitrary output variables of the first hit, for analysis and comparisons.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - aovs
     - string
     - Comma-separated ``name:type`` pairs; types ``depth`` (distance along the ray, as
       Mitsuba's ``aov`` integrator defines it: ``si.t`` for the unit camera rays),
       ``position``, ``normal`` (geometric, world space), ``iso`` (which iso-surface
       was hit: 1, 2, ... in scene order; 0 for a native shape or a miss), ``cell``
       (the hit cell's node index, -1 where no iso-surface was hit) and ``steps``
       (traversal loop iterations, summed over the scene's iso-surfaces).
       (Default: ``"dd:depth,nn:normal"``)
   * - (integrator)
     - integrator
     - A nested integrator for the RGB channels. (Default: none, RGB is 0)
   * - freeze
     - boolean
     - Opt-in: replay each frame's recorded kernels instead of tracing them again
       (``dr.freeze``, :mod:`.frozen`), in scenes of iso-surfaces only: the same
       images, less Python per frame; read the image ``mi.render`` returns, not the
       film's ``bitmap()`` (:mod:`.frozen`). (Default: false)

Like Mitsuba's ``aov`` integrator, the film gets one channel per scalar (``dd.T``,
``nn.X``, ``nn.Y``, ``nn.Z``, ...) after R, G, B, A, so an ``hdrfilm`` writes them into
one multichannel EXR.

Differentiable in ``llvm_ad_*`` variants with respect to iso-surface parameters
(``mi.traverse``: ``ID.iso``, ``ID.data``, ``ID.to_world``) and the usual Mitsuba ones,
through Mitsuba's default naive-AD ``render_forward`` / ``render_backward``; iso-surface
hits are attached by :mod:`isomitsuba.attach`, silhouettes and shadow edges excluded
(``docs/differentiable.md``).
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

from ..errors import ParameterError, check_choice
from . import bridge, frozen

TYPES = {"depth": ("T",), "position": ("X", "Y", "Z"), "normal": ("X", "Y", "Z"),
         "iso": ("I",), "cell": ("C",), "steps": ("S",)}


class IsoAOVIntegrator(mi.SamplingIntegrator):
    """First-hit AOVs over native shapes and iso-surfaces."""

    def __init__(self, props):
        super().__init__(props)
        spec = props.get("aovs", "dd:depth,nn:normal")
        self.aovs = []
        for item in str(spec).split(","):
            name, _, kind = item.strip().partition(":")
            if not name or not kind:
                raise ParameterError(f'isoaov: aovs entries are "name:type", got "{item}"')
            self.aovs.append((name, check_choice("AOV type", kind, TYPES)))
        self.nested = None
        for key in props.keys():
            value = props[key]
            if isinstance(value, mi.SamplingIntegrator):
                self.nested = value
        self.freeze = props.get("freeze", False)

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return frozen.render(self, scene, sensor, seed, spp, develop, evaluate)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        surfaces = bridge.isosurfaces(scene)
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        si = bridge.ray_intersect(scene, ray, surfaces, active)
        valid = active & si.is_valid()

        # ---- Which iso-surface was hit (hits report its stand-in), and its cell
        which = mi.Float(0)
        for number, surface in enumerate(surfaces, start=1):
            which = dr.select(valid & (si.shape == surface.shape_ptr), number, which)
        cell = dr.select(which > 0, mi.Float(si.prim_index), -1)
        # Steps need a second trace: only when asked for
        steps = mi.Float(0)
        if any(kind == "steps" for _, kind in self.aovs):
            for surface in surfaces:
                steps += mi.Float(surface.traversal_steps(ray, active))

        # ---- Channels
        values = {"depth": [dr.select(valid, si.t, 0)],
                  "position": [dr.select(valid, si.p[i], 0) for i in range(3)],
                  "normal": [dr.select(valid, si.n[i], 0) for i in range(3)],
                  "iso": [which], "cell": [cell], "steps": [steps]}
        aovs = [v for _, kind in self.aovs for v in values[kind]]
        color = mi.Spectrum(0)
        if self.nested is not None:
            color, _, nested_aovs = self.nested.sample(scene, sampler, ray, medium, active)
            aovs += list(nested_aovs)
        return color, valid, aovs

    def aov_names(self):
        names = [f"{name}.{c}" for name, kind in self.aovs for c in TYPES[kind]]
        return names + (list(self.nested.aov_names()) if self.nested is not None else [])

    def to_string(self):
        return f"IsoAOVIntegrator[aovs={self.aovs}]"


mi.register_integrator("isoaov", lambda props: IsoAOVIntegrator(props))
