"""Scene queries that see both native shapes and iso-surfaces (the Mitsuba 3.9.1 bridge).

Mitsuba 3.9.1's ray tracer cannot call Python shapes, so a scene holds an
:class:`~.standin.IsoSurfaceStandIn` (a native mesh that is never hit) for each
iso-surface. These
helpers combine Mitsuba's native ``scene.ray_intersect`` / ``scene.ray_test`` with the
iso-surfaces' own intersection routines, giving the closest hit over all shapes. Once
:class:`~isomitsuba.shape.IsoSurface` derives from ``mi.Shape`` (Mitsuba after 3.9.1),
they reduce to the plain scene calls.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi

# Mitsuba's math::RayEpsilon and ShadowEpsilon for float32 (mitsuba/core/math.h)
RAY_EPSILON = 1500 * 2.0 ** -24
SHADOW_EPSILON = 10 * RAY_EPSILON


def isosurfaces(scene) -> list:
    """The :class:`~isomitsuba.shape.IsoSurface` objects of ``scene``, in shape order."""
    return [s.isosurface for s in scene.shapes() if hasattr(s, "isosurface")]


def has_native_shapes(scene) -> bool:
    """Whether ``scene`` holds shapes other than iso-surface stand-ins."""
    return any(not hasattr(s, "isosurface") for s in scene.shapes())


def _no_hit(ray):
    """The interaction of a ray that escapes: t = inf and, as Mitsuba sets it for
    escaped rays (environment emitters read it), wi = -d in world space."""
    si = dr.zeros(mi.SurfaceInteraction3f)
    si.t = mi.Float(dr.inf)
    si.wi = -ray.d
    si.time = ray.time
    si.wavelengths = ray.wavelengths
    return si


def clip_ray(ray, t):
    """A copy of ``ray`` that ends at ``t`` where that is nearer than its ``maxt``."""
    clipped = mi.Ray3f(ray)
    clipped.maxt = dr.minimum(ray.maxt, t)
    return clipped


def ray_intersect(scene, ray, surfaces, active=True, ray_flags=mi.RayFlags.All):
    """Closest surface interaction over the native shapes and the iso-surfaces ``surfaces``.

    Scenes of iso-surfaces only skip the native query (their stand-ins are never hit).
    """
    active = mi.Bool(active)
    si = (scene.ray_intersect(ray, ray_flags, mi.Bool(True), active)
          if has_native_shapes(scene) else None)
    for surface in surfaces:
        if si is None and getattr(surface, "escaped_misses", False) and \
                dr.is_jit_v(mi.Float):
            # Nothing in front yet, and the surface's misses are escaped rays already
            # (IsoSurface.compute_surface_interaction): no select against _no_hit,
            # which costs ~45 field selects of tracing a frame
            pi = surface.ray_intersect_preliminary(ray, active=active)
            si = surface.compute_surface_interaction(ray, pi, ray_flags,
                                                     active=active & pi.is_valid())
            continue
        si = _no_hit(ray) if si is None else si
        # Only hits in front of the best one so far count
        pi = surface.ray_intersect_preliminary(clip_ray(ray, si.t), active=active)
        closer = active & pi.is_valid()
        si = dr.select(closer, surface.compute_surface_interaction(ray, pi, ray_flags,
                                                               active=closer), si)
    return _no_hit(ray) if si is None else si


def ray_intersect_preliminary(scene, ray, surfaces):
    """Preliminary hits of ``ray`` over the whole scene: ``(native, [per iso-surface])``,
    each iso-surface's valid only where it is closer than everything before it. With
    :func:`surface_interaction`, :func:`ray_intersect` split in two, for integrators
    that merge or defer preliminary hits (``multisample``)."""
    if has_native_shapes(scene):
        mesh_pi = scene.ray_intersect_preliminary(ray, False, mi.Bool(True))
    else:
        mesh_pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(ray.o))
        mesh_pi.t = mi.Float(dr.inf)
    iso_pis, best_t = [], mesh_pi.t
    for surface in surfaces:
        ipi = surface.ray_intersect_preliminary(clip_ray(ray, best_t))
        best_t = dr.select(ipi.is_valid(), ipi.t, best_t)
        iso_pis.append(ipi)
    return mesh_pi, iso_pis


def surface_interaction(ray, mesh_pi, iso_pis, surfaces):
    """The surface interaction of the closest of the preliminary hits ``mesh_pi``
    (native) and ``iso_pis`` (one per iso-surface of ``surfaces``, each valid only where it
    is the closest so far, as :func:`ray_intersect_preliminary` returns them)."""
    si = mesh_pi.compute_surface_interaction(ray, mi.RayFlags.All, mesh_pi.is_valid())
    si.t = dr.select(mesh_pi.is_valid(), si.t, dr.inf)
    for surface, ipi in zip(surfaces, iso_pis):
        closer = ipi.is_valid()
        si = dr.select(closer, surface.compute_surface_interaction(ray, ipi, active=closer),
                       si)
    # Escaped rays carry the world -d, as Mitsuba's own interactions do
    si.wi = dr.select(si.is_valid(), si.wi, -ray.d)
    return si


def ray_test(scene, ray, surfaces, active=True):
    """Whether anything, native or iso-surface, blocks ``ray`` within ``[0, ray.maxt]``."""
    active = mi.Bool(active)
    hit = scene.ray_test(ray, active) if has_native_shapes(scene) else mi.Bool(False)
    for surface in surfaces:
        hit |= surface.ray_test(ray, active & ~hit)
    return hit


def spawn_offset(si, surfaces):
    """How far rays spawned from ``si`` start off the surface (world units, along the
    normal): Mitsuba's ``(1 + max|p|) * RayEpsilon`` on native shapes; on iso-surfaces
    twice the hit's error bound (:meth:`IsoSurface.hit_error`; it is first order, so
    the factor 2 covers hits that exceed it: ``docs/robustness.md`` measures by how
    much), at least the method's ``spawn_floor``. Mitsuba's offset scales with the
    world coordinates, not with the cells (``docs/robustness.md``: shadow rays would
    skip thin occluders of small grids). Compute it once per vertex and pass it to
    :func:`spawn_ray` / :func:`spawn_ray_to` (it costs the cell's 8 corner gathers)."""
    mag = (1 + dr.max(dr.abs(si.p))) * RAY_EPSILON
    if not dr.is_jit_v(mi.Float):
        return mag
    reg = dr.reinterpret_array(mi.UInt32, si.shape)
    for surface in surfaces:
        mine = si.is_valid() & (reg == dr.reinterpret_array(mi.UInt32, surface.shape_ptr))
        mag = dr.select(mine, dr.maximum(2 * surface.hit_error(si, mine),
                                         surface.spawn_floor), mag)
    return mag


def _origin(si, d, mag):
    side = dr.select(dr.dot(si.n, d) >= 0, 1.0, -1.0)
    return dr.fma(side * mag, mi.Vector3f(si.n), si.p)


def spawn_ray(si, d, surfaces, offset=None):
    """``si.spawn_ray(d)``, with the origin moved off iso-surfaces by
    :func:`spawn_offset` (or the precomputed ``offset``)."""
    if not surfaces or not dr.is_jit_v(mi.Float):
        return si.spawn_ray(d)
    mag = spawn_offset(si, surfaces) if offset is None else offset
    return mi.Ray3f(_origin(si, d, mag), d, si.time, si.wavelengths)


def spawn_ray_to(si, p, surfaces, offset=None):
    """``si.spawn_ray_to(p)`` (a segment ending short of ``p``), with the origin moved
    off iso-surfaces by :func:`spawn_offset` (or the precomputed ``offset``)."""
    if not surfaces or not dr.is_jit_v(mi.Float):
        return si.spawn_ray_to(p)
    mag = spawn_offset(si, surfaces) if offset is None else offset
    o = _origin(si, p - si.p, mag)
    return mi.Ray3f(o, p - o, 1 - SHADOW_EPSILON, si.time, si.wavelengths)
