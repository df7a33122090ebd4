"""``multisample``: the study's multisampling modes, with its hit-reuse scheme.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - mode
     - string
     - ``single``: one ray through each pixel centre; ``supersample``: every sub-pixel
       ray through the scene (Embree's BVH and the iso-surface traversal);
       ``hitreuse``: the study's scheme, sub-pixel rays intersected only with the
       candidates stored by the primary rays (``integrators/hitreuse.py``): a sub-ray
       that misses them all sees the background; ``fallback``: ``hitreuse``, and a
       sub-ray that misses every candidate traverses the scene. (Default: ``hitreuse``)
   * - radius
     - integer
     - Candidate neighbourhood: primary hits of the (2r+1)^2 pixels around the pixel
       (meshes), the (2r+1)^3 cells around the hit cell (iso-surfaces). (Default: 1)
   * - edges
     - boolean
     - Mesh candidates also take the triangles across the edges of each hit triangle
       (sub-pixel rays landing in a neighbouring triangle no primary ray hit).
       (Default: false, the study's scheme)
   * - pass_samples
     - integer
     - Sub-pixel samples per pixel traced in one wavefront; larger counts run in
       passes (memory). (Default: 16)
   * - record_hits
     - boolean
     - Record which shapes any ray hit (:attr:`MultisampleIntegrator.stats`), to count
       small objects that a mode loses. Off for timings. (Default: false)
   * - shading, ambient, specular, exponent, shadows, hide_emitters
     - -
     - Shading of each hit, as ``isodirect`` (shadows default to false: the study's
       local illumination).

Sub-pixel positions come from the sensor's sampler, normally ``subpixel`` (``regular``
or ``jittered``, n x n); samples go into the film through its reconstruction filter,
as with Mitsuba's own integrators (with a ``box`` filter the pixel is the mean of its
samples, the study's average). Each primary ray of ``hitreuse`` / ``fallback`` goes
through the scene once per pixel and is not itself shaded.

In XML::

    <integrator type="multisample"><string name="mode" value="fallback"/></integrator>
    <sensor type="perspective"> ...
        <sampler type="subpixel"><string name="pattern" value="regular"/></sampler>
    </sensor>
"""

from __future__ import annotations

import time

import drjit as dr
import mitsuba as mi

from . import hitreuse
from ..errors import ParameterError, check_choice
from ..samplers.subpixel import SubpixelSampler
from . import bridge
from .direct import IsoDirectIntegrator

MODES = ("single", "supersample", "hitreuse", "fallback")
SHADING_PARAMETERS = ("shading", "ambient", "specular", "exponent", "shadows",
                      "hide_emitters")


class MultisampleIntegrator(mi.SamplingIntegrator):
    """Single-ray, supersampled and hit-reuse rendering (see module doc)."""

    def __init__(self, props):
        if not dr.is_jit_v(mi.Float):
            raise ParameterError(f"multisample renders whole wavefronts: it needs an "
                                 f"llvm_* or cuda_* variant, not {mi.variant()}")
        super().__init__(props)
        self.mode = check_choice("mode", str(props.get("mode", "hitreuse")), MODES)
        self.radius = int(props.get("radius", 1))
        self.pass_samples = int(props.get("pass_samples", 16))
        if not 0 <= self.radius <= 3:
            raise ParameterError(f"multisample: radius must be in 0..3, got {self.radius}")
        if self.pass_samples < 1:
            raise ParameterError(f"multisample: pass_samples must be >= 1, got "
                                 f"{self.pass_samples}")
        self.record_hits = bool(props.get("record_hits", False))
        self.edges = bool(props.get("edges", False))
        shading = mi.Properties()
        shading["shadows"] = False
        for key in SHADING_PARAMETERS:
            if key in props:
                shading[key] = props[key]
        self.shader = IsoDirectIntegrator(shading)
        self._table = None                 # (scene, TriangleTable), built on first use
        self.stats = {}

    # ------------------------------------------------------------------ render
    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        if isinstance(sensor, int):
            sensor = scene.sensors()[sensor]
        film = sensor.film()
        width, height = (int(v) for v in film.crop_size())
        sampler = sensor.sampler().clone()
        if spp:
            sampler.set_sample_count(spp)
        spp = 1 if self.mode == "single" else sampler.sample_count()
        surfaces = bridge.isosurfaces(scene)
        self.stats = {"mode": self.mode, "spp": spp, "fallback_rays": 0,
                      "candidates_tested": 0.0, "table_s": 0.0}
        seen = None
        if self.record_hits:
            ids = [int(hitreuse.registry_id(s)[0]) for s in scene.shapes()]
            seen = dr.zeros(mi.Bool, max(ids, default=0) + 1)

        reuse = self.mode in ("hitreuse", "fallback")
        if reuse:
            table = self._triangles(scene)
            primary = self._primary(scene, sensor, film, surfaces, table)

        # Samples go into the film through its reconstruction filter, as in Mitsuba's
        # SamplingIntegrator (a box filter gives the study's plain average)
        film.prepare(self.aov_names())
        block = film.create_block()
        block.set_offset(film.crop_offset())
        for first in range(0, spp, self.pass_samples):
            count = min(self.pass_samples, spp - first)
            if isinstance(sampler, SubpixelSampler):
                sampler.first_sample, sampler.pass_samples = first, count
            sampler.seed(seed + first, width * height * count)
            pixel = dr.arange(mi.UInt32, width * height * count) // count
            offset = (mi.Point2f(0.5) if self.mode == "single"
                      else mi.Point2f(sampler.next_2d()))
            ray, position = self._camera_ray(sensor, film, pixel, offset)
            if reuse:
                si = self._reuse(scene, ray, pixel, width, height, surfaces, table, primary)
            else:
                si = bridge.ray_intersect(scene, ray, surfaces)
            color = mi.Color3f(self.shader.shade(scene, sampler, ray, si, surfaces))
            if seen is not None:
                dr.scatter(seen, True, hitreuse.registry_id(si.shape), si.is_valid())
            block.put(position, ray.wavelengths, color, dr.select(si.is_valid(), 1.0, 0.0))
            dr.eval(block.tensor())
        film.put_block(block)
        if seen is not None:
            import numpy as np
            self.stats["seen"] = set(np.flatnonzero(np.array(seen)).tolist())
        return film.develop() if develop else mi.TensorXf()

    def _camera_ray(self, sensor, film, pixel, offset):
        """World rays through ``pixel`` (flat index into the crop) + ``offset`` (pixel
        units), as Mitsuba's ``SamplingIntegrator`` samples the film; and the film
        positions (pixels)."""
        width = film.crop_size()[0]
        xy = mi.Point2f(mi.Float(pixel % width), mi.Float(pixel // width)) + offset
        xy += mi.Point2f(film.crop_offset())
        ray, _ = sensor.sample_ray(mi.Float(sensor.shutter_open()), mi.Float(0.5),
                                   xy / mi.Point2f(film.size()), mi.Point2f(0.5))
        return mi.Ray3f(ray), xy

    # ------------------------------------------------------------ candidates
    def _triangles(self, scene):
        """The scene's triangle table, built once per scene (its time in stats)."""
        if self._table is None or self._table[0] is not scene:
            t0 = time.perf_counter()
            self._table = (scene, hitreuse.TriangleTable.of_scene(scene, self.edges))
            self.stats["table_s"] = time.perf_counter() - t0
        return self._table[1]

    def _primary(self, scene, sensor, film, surfaces, table):
        """Per pixel, through its centre: the triangle hit (global index), gathered into
        the neighbourhood's candidate lists, and, for each iso-surface, the cell hit
        (node index), ``MISS`` where none."""
        width, height = (int(v) for v in film.crop_size())
        pixel = dr.arange(mi.UInt32, width * height)
        ray, _ = self._camera_ray(sensor, film, pixel, mi.Point2f(0.5))
        si = bridge.ray_intersect(scene, ray, surfaces)
        triangles = table.index_of(si)
        reg = hitreuse.registry_id(si.shape)
        cells = [dr.select(si.is_valid() & (reg == hitreuse.registry_id(surface.shape_ptr)),
                           si.prim_index, hitreuse.MISS) for surface in surfaces]
        dr.eval(triangles, cells)
        return hitreuse.candidate_lists(triangles, width, height, self.radius,
                                        table.edges if self.edges else None), cells

    def _reuse(self, scene, ray, pixel, width, height, surfaces, table, primary):
        """The closest hit of each sub-pixel ray over its pixel's candidates; with
        ``fallback``, rays that miss them all traverse the scene."""
        (lists, count, slots), cells = primary
        mesh_pi = hitreuse.nearest_triangle(table, ray, lists, count, slots, pixel,
                                            mi.Bool(True))
        tested = dr.gather(mi.UInt32, count, pixel)
        around = hitreuse.neighbourhood(width, height, pixel, self.radius) if surfaces else []
        iso_pis, best_t = [], mesh_pi.t
        for surface, cell_of in zip(surfaces, cells):
            cell = mi.UInt32(hitreuse.MISS)
            for q in around:
                cell = dr.select(cell == hitreuse.MISS, dr.gather(mi.UInt32, cell_of, q), cell)
            has = cell != hitreuse.MISS
            ipi = surface.ray_intersect_block(bridge.clip_ray(ray, best_t), cell, self.radius,
                                          has)
            best_t = dr.select(ipi.is_valid(), ipi.t, best_t)
            iso_pis.append(ipi)
            tested += dr.select(has, 1, 0)
        if self.record_hits:      # a sync point: not in timed renders
            self.stats["candidates_tested"] += float(dr.sum(mi.Float(tested))[0])
        if self.mode == "fallback":
            mesh_pi, iso_pis = self._fallback(scene, ray, mesh_pi, iso_pis, surfaces)
        return bridge.surface_interaction(ray, mesh_pi, iso_pis, surfaces)

    def _fallback(self, scene, ray, mesh_pi, iso_pis, surfaces):
        """Trace the rays that missed every candidate through the whole scene: only
        those (compacted), so that the fallback costs what it traces. Works on
        preliminary hits (a few values per ray), evaluated once."""
        missed = ~mesh_pi.is_valid()
        for ipi in iso_pis:
            missed &= ~ipi.is_valid()
        # One kernel: the rays are stored with the hits, not recomputed per field
        dr.eval(missed, mesh_pi, iso_pis, ray)
        index = dr.compress(missed)
        n = dr.width(index)
        self.stats["fallback_rays"] += n
        if n == 0:
            return mesh_pi, iso_pis
        found = bridge.ray_intersect_preliminary(scene, dr.gather(mi.Ray3f, ray, index),
                                                 surfaces)
        dr.eval(found)
        rank = dr.prefix_sum(mi.UInt32(missed))          # exclusive
        merge = lambda pi, f: dr.select(missed, dr.gather(  # noqa: E731
            mi.PreliminaryIntersection3f, f, rank, missed), pi)
        return merge(mesh_pi, found[0]), [merge(a, b) for a, b in zip(iso_pis, found[1])]

    def sample(self, scene, sampler, ray, medium=None, active=True):
        raise RuntimeError("multisample renders whole images (its hit-reuse needs the "
                           "neighbouring pixels): call mi.render, not sample()")

    def aov_names(self):
        return []

    def to_string(self):
        return (f"MultisampleIntegrator[mode={self.mode}, radius={self.radius}, "
                f"edges={self.edges}]")


mi.register_integrator("multisample", lambda props: MultisampleIntegrator(props))
