"""Differentiable iso-surface hits: a detached intersection, re-attached to the AD graph
of the shape's parameters by the implicit function theorem.

The traversal and root finding stay detached (loops, brackets and the choice of cell
are not differentiable and need not be). Where gradients are enabled on any of the
shape's ``mi.traverse`` parameters (``ID.iso``, ``ID.data``, ``ID.to_world``;
:mod:`isomitsuba.parameters`), :func:`attach` moves the detached hit of each camera or
bounce ray to first order with them:

- **Hit point.** On a fixed ray ``o + t d`` the hit is the root of
  ``F(t) = f(M^-1 (o + t d)) - iso``, ``f`` the trilinear interpolant of the samples
  and ``M`` the grid -> world placement. Differentiating ``F(t(theta), theta) = 0``
  gives ``dt = -dF / (grad f . d_grid)``: ``F`` is evaluated at the detached hit point
  with *attached* gathers of the samples, the attached iso-value and the attached
  inverse placement; the slope ``grad f . d_grid`` (the interpolant's exact gradient,
  whatever the normals mode) is detached. ``si.t`` and ``si.p`` move by ``dt``, i.e.
  along the ray: that is what a render of fixed camera rays measures (central
  differences of the same renders, ``tests/test_gradients.py``). The motion normal to
  the surface, ``-(f - iso) grad f / |grad f|^2`` (upstream Mitsuba's
  ``attach_motion``), differs from it by a tangential slide, which a fixed-ray
  derivative does not see in ``t`` but would see in position-dependent shading.
- **Normal.** The normals mode's own formula evaluated at the attached point with
  attached data: ``exact``, the gradient of the cell's interpolant; ``grid``, the
  trilinearly interpolated central-difference vertex gradients (recomputed from the
  attached samples by gathers, :func:`vertex_gradients`); ``smooth``, the virtual voxel
  of attached trilinear samples. Oriented by ``inside`` and placed by the attached
  ``M`` (normals transform by ``M^-T``).

The samples are gathered from the ``ID.data`` tensor (float32) only where gradients
are enabled on it; otherwise from the grid store in its own type, widened exactly (no
float copy of the volume for iso-value or placement gradients; the iso-value then in
the store's units, scaled by the same power of two as the samples).

Primal values are untouched: every attached quantity enters as ``x - detach(x)``, zero
in value, so renders with gradients enabled are bit-identical to renders without.

**Out of scope: visibility discontinuities.** Silhouettes of the iso-surface, shadow
boundaries and the appearance / disappearance of surface parts (an iso-value crossing
a sample value) change *which* surface a ray hits; their derivative is a Dirac delta
that this attachment does not sample (no edge sampling, no reparameterisation). Pixels
on silhouettes and shadow edges get a biased (usually too small) gradient; elsewhere
the gradient is exact to first order. ``docs/differentiable.md`` measures the effect.
"""

from __future__ import annotations

from dataclasses import replace

import drjit as dr
import mitsuba as mi
import numpy as np

from .grid import trilinear
from .normals.exact import exact_gradient


def enabled(iso) -> bool:
    """Whether gradients are enabled on any of ``iso``'s traversable parameters (False
    inside ``dr.suspend_grad``, i.e. in every primal render)."""
    parameters = getattr(iso, "parameters", None)
    return bool(parameters) and dr.is_diff_v(mi.Float) and any(
        dr.grad_enabled(v) for v in (parameters["iso"], parameters["to_world"],
                                     parameters["data"].tensor) if v is not None)


def vertex_gradients(values, shape_xyz):
    """Central-difference gradients at every node (one-sided at the border), flat
    ``3 * node + axis`` in grid units: the ``grid`` normals' gradient grid, computed by
    gathers so that it stays attached to ``values`` (cf. ``normals.grid.vertex_gradients``,
    its numpy twin for the detached store)."""
    nx, ny, nz = shape_xyz
    index = dr.arange(mi.UInt32, 3 * nx * ny * nz)
    node, axis = index // 3, index % 3
    ijk = [node % nx, (node // nx) % ny, node // (nx * ny)]
    stride = [1, nx, nx * ny]
    n_axis = [nx, ny, nz]
    lo, hi, step = mi.UInt32(0), mi.UInt32(0), mi.UInt32(0)
    for a in range(3):
        on = axis == a
        i = ijk[a]
        up = dr.minimum(i + 1, n_axis[a] - 1)
        down = dr.select(i > 0, i - 1, i)
        hi = dr.select(on, node + (up - i) * stride[a], hi)
        lo = dr.select(on, node - (i - down) * stride[a], lo)
        step = dr.select(on, up - down, step)
    return (dr.gather(mi.Float, values, hi) - dr.gather(mi.Float, values, lo)) / \
        mi.Float(step)


def attach(iso, ray, si, active):
    """``si`` (a detached hit of ``iso`` along ``ray``) with ``t``, ``p``, ``n`` and the
    shading frame attached to the shape's parameters (see the module docstring)."""
    parameters = iso.parameters
    active = mi.Bool(active)
    # ---- The attached placement: world -> grid through the attached to_world
    grid_to_object = mi.Transform4f(np.array(iso.volume.grid_to_object(), dtype=np.float32))
    to_world = parameters["to_world"] @ grid_to_object
    to_grid = to_world.inverse()
    data = parameters["data"].tensor
    iso_value = parameters["iso"]
    if data is not None and dr.grad_enabled(data):
        # Attached samples: the float32 parameter tensor, whatever type the store keeps
        data = data.array
        grid = replace(iso._grid, values=data, dtype="float32",
                       gradients=(vertex_gradients(data, iso.volume.shape_xyz)
                                  if iso.normals == "grid" else iso._grid.gradients))
    else:
        # Detached samples: the store itself, in its own type (no float copy), and the
        # iso-value in its units (scaled by a power of two like the samples: exact)
        grid = iso._grid
        if iso._value_scale != 1.0:
            iso_value = iso_value * iso._value_scale
    cell = grid.cell_of(si.prim_index)

    # ---- Hit point: the root's motion along the fixed ray (implicit function theorem)
    p0 = mi.Point3f(dr.detach(si.p))
    x0 = to_grid @ p0
    u0 = mi.Vector3f(x0) - mi.Vector3f(cell)
    corners = grid.corners(cell, iso_value, active)
    f = trilinear(corners, u0)
    slope = dr.dot(dr.detach(mi.Vector3f(exact_gradient(corners, u0))),
                   dr.detach(to_grid) @ mi.Vector3f(ray.d))
    dt = dr.select(active & (slope != 0), -(f - dr.detach(f)) / slope, 0)
    si.t = si.t + dt
    si.p = si.p + mi.Vector3f(ray.d) * dt

    # ---- Normal: the normals mode's formula at the attached point, attached data
    x = to_grid @ mi.Point3f(si.p)
    u = mi.Vector3f(x) - mi.Vector3f(cell)
    grad = mi.Vector3f(iso.normal_estimator.gradient(grid, cell, u, mi.Vector3f(x),
                                                     iso_value, active))
    if iso.inside == "below":
        grad = -grad
    n = dr.normalize(to_world @ mi.Normal3f(-grad[0], -grad[1], -grad[2]))
    n = dr.select(active & dr.all(dr.isfinite(n)), n, dr.detach(n))
    si.n = mi.Normal3f(si.n + (n - dr.detach(n)))
    si.sh_frame = mi.Frame3f(si.n)
    si.dp_du, si.dp_dv = si.sh_frame.s, si.sh_frame.t
    si.wi = dr.select(active, si.to_local(-ray.d), si.wi)
    return si
