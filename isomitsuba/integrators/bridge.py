"""Scene queries that see both native shapes and iso-surfaces (the Mitsuba 3.9.1 bridge).

Mitsuba 3.9.1's ray tracer cannot call Python shapes, so a scene holds an
``IsoSurfaceStandIn`` (a native mesh that is never hit) for each iso-surface. These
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


def ray_intersect(scene, ray, isos, active=True, ray_flags=mi.RayFlags.All):
    """Closest surface interaction over the native shapes and the iso-surfaces ``isos``.

    Scenes of iso-surfaces only skip the native query (their stand-ins are never hit).
    """
    active = mi.Bool(active)
    if has_native_shapes(scene):
        si = scene.ray_intersect(ray, ray_flags, mi.Bool(True), active)
    else:
        si = _no_hit(ray)
    for iso in isos:
        # Only hits in front of the best one so far count
        clipped = mi.Ray3f(ray)
        clipped.maxt = dr.minimum(ray.maxt, si.t)
        pi = iso.ray_intersect_preliminary(clipped, active=active)
        closer = active & pi.is_valid()
        si = dr.select(closer, iso.compute_surface_interaction(ray, pi, ray_flags,
                                                               active=closer), si)
    return si


def ray_test(scene, ray, isos, active=True):
    """Whether anything, native or iso-surface, blocks ``ray`` within ``[0, ray.maxt]``."""
    active = mi.Bool(active)
    hit = scene.ray_test(ray, active) if has_native_shapes(scene) else mi.Bool(False)
    for iso in isos:
        hit |= iso.ray_test(ray, active & ~hit)
    return hit


def _offset_origin(si, d, isos):
    """``si.p`` moved off the surface towards ``d``: by Mitsuba's offset on native
    shapes, by the hit's own error bound (:meth:`IsoSurface.hit_error`) on iso-surfaces
    (Mitsuba's ``(1 + max|p|) * 8.9e-5`` is 0.09 cells for a grid at world scale 1e-3,
    so shadow rays would skip thinner occluders)."""
    side = dr.select(dr.dot(si.n, d) >= 0, 1.0, -1.0)
    mag = (1 + dr.max(dr.abs(si.p))) * RAY_EPSILON
    reg = dr.reinterpret_array(mi.UInt32, si.shape) if dr.is_jit_v(mi.Float) else None
    for iso in isos:
        mine = si.is_valid() & (reg == dr.reinterpret_array(mi.UInt32, iso._shape_ptr))
        # Twice the bound: it is first order (midpoint hits, 0.6 cells off, exceed it
        # by up to 12 %); and at least the method's floor
        mag = dr.select(mine, dr.maximum(2 * iso.hit_error(si, mine), iso.spawn_floor), mag)
    return dr.fma(side * mag, mi.Vector3f(si.n), si.p)


def spawn_ray(si, d, isos):
    """``si.spawn_ray(d)``, with the origin offset by the hit's error bound on
    iso-surfaces (see :func:`_offset_origin`)."""
    if not isos or not dr.is_jit_v(mi.Float):
        return si.spawn_ray(d)
    return mi.Ray3f(_offset_origin(si, d, isos), d, si.time, si.wavelengths)


def spawn_ray_to(si, p, isos):
    """``si.spawn_ray_to(p)`` (a segment ending short of ``p``), with the origin offset
    by the hit's error bound on iso-surfaces."""
    if not isos or not dr.is_jit_v(mi.Float):
        return si.spawn_ray_to(p)
    o = _offset_origin(si, p - si.p, isos)
    return mi.Ray3f(o, p - o, 1 - SHADOW_EPSILON, si.time, si.wavelengths)
