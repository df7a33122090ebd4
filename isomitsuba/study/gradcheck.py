"""Gradients of iso-surface renders against central finite differences of the same
renders (``tests/test_gradients.py``, ``scripts/gradient_report.py``).

A *perturbation* is a one-parameter family ``value(theta)`` of one ``mi.traverse`` key,
``theta = 0`` being the scene as loaded: ``theta`` added to the iso-value, ``theta``
times a tangent tensor added to the samples (one sample, or a smooth field), or a
translation by ``theta`` along a direction composed with ``to_world``. The forward-mode
gradient is what a Mitsuba user computes: ``mi.render(scene, params)`` with ``theta``
attached, then ``dr.forward``. The reference is ``(render(+h) - render(-h)) / 2h`` with
the same seed and samples. Renders use a deterministic sampler (one pixel-centre ray
per pixel, box filter), so the difference has no Monte Carlo noise.

*Away from silhouettes* means pixels whose centre ray hits an iso-surface at ``-h``,
``0`` and ``+h`` and whose 8 neighbours do too (the gradient of visibility changes is
out of scope, see :mod:`isomitsuba.attach`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


def ball_scene(mi, integrator, *, normals="exact", n=24, size=40, shadows=False,
               second=True):
    """One ball iso-surface ``a`` (``ball(n)``, iso 0.2, radius ~0.8 in world units)
    plus, if ``second``, a smaller ball ``b`` beside it; a point light and a camera at
    distance 4; ``integrator`` a plugin name (``isodirect``: Phong, ``shadows`` as
    given; ``isoaov``: depth and normal AOVs)."""
    from .fields import ball
    place = lambda shift, scale: (mi.ScalarTransform4f().translate(shift).scale(scale)
                                  .translate(-1).scale(2 / (n - 1)))
    integ = {"type": integrator}
    if integrator == "isodirect":
        integ["shadows"] = shadows
    elif integrator == "isoaov":
        integ["aovs"] = "dd:depth,nn:normal"
    elif integrator == "isopath":
        integ["max_depth"] = 2
    scene = {"type": "scene", "integrator": integ,
             "sensor": {"type": "perspective", "fov": 40,
                        "to_world": mi.ScalarTransform4f().look_at(
                            origin=[0.3, -4, 0.8], target=[0, 0, 0], up=[0, 0, 1]),
                        "film": {"type": "hdrfilm", "width": size, "height": size,
                                 "pixel_format": "rgba", "rfilter": {"type": "box"}},
                        "sampler": {"type": "stratified", "sample_count": 1,
                                    "jitter": False}},
             "light": {"type": "point", "position": [1.5, -3, 2.5], "intensity": 25},
             "a": {"type": "isosurface", "data": mi.TensorXf(ball(n)), "iso": 0.2,
                   "normals": normals, "to_world": place([0, 0, 0], 1.0),
                   "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb",
                                                               "value": 0.6}}}}
    if second:
        scene["b"] = {"type": "isosurface", "data": mi.TensorXf(ball(n)), "iso": 0.2,
                      "normals": normals, "to_world": place([0.9, -0.9, -0.3], 0.35)}
    if integrator == "isopath":
        scene["floor"] = {"type": "rectangle", "to_world": mi.ScalarTransform4f()
                          .translate([0, 0, -0.9]).scale(3)}
    return mi.load_dict(scene)


@dataclass
class Perturbation:
    """``value(mi, base, theta)``: the parameter ``key`` at ``theta`` (``base`` its
    loaded value)."""
    name: str
    key: str
    value: Callable
    h: float


def iso_shift(key="a.iso", h=1e-3):
    return Perturbation("iso-value", key, lambda mi, base, t: base + t, h)


def data_tangent(tangent: np.ndarray, name: str, key="a.data", h=1e-2):
    """Samples plus ``theta * tangent`` (tensor order Z, Y, X)."""
    def value(mi, base, t):
        return base + t * mi.TensorXf(tangent.astype(np.float32))
    return Perturbation(name, key, value, h)


def translation(direction=(1.0, 0.0, 0.0), key="a.to_world", h=1e-3):
    def value(mi, base, t):
        d = [float(c) for c in direction]
        return mi.Transform4f().translate(mi.Vector3f(d[0] * t, d[1] * t, d[2] * t)) @ base
    return Perturbation("translation", key, value, h)


def _render(mi, scene, spp=1):
    return mi.render(scene, seed=0, spp=spp)


def _set(mi, dr, params, perturbation, base, theta):
    params[perturbation.key] = perturbation.value(mi, base, theta)
    params.update()


def _base(mi, dr, params, key):
    value = params[key]
    return type(value)(dr.detach(value))


def central_difference(mi, dr, scene, params, perturbation):
    """(fd image, image at -h, image at 0, image at +h) as numpy (H, W, C)."""
    base = _base(mi, dr, params, perturbation.key)
    images = []
    for theta in (-perturbation.h, 0.0, perturbation.h):
        _set(mi, dr, params, perturbation, base, theta)
        images.append(np.array(_render(mi, scene)))
    _set(mi, dr, params, perturbation, base, 0.0)
    minus, zero, plus = images
    return (plus - minus) / (2 * perturbation.h), minus, zero, plus


def forward_gradient(mi, dr, scene, params, perturbation):
    """d image / d theta at 0 by forward-mode AD through ``mi.render(scene, params)``."""
    base = _base(mi, dr, params, perturbation.key)
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    _set(mi, dr, params, perturbation, base, theta)
    image = mi.render(scene, params, seed=0, spp=1)
    dr.forward(theta)
    grad = np.array(dr.grad(image))
    _set(mi, dr, params, perturbation, base, 0.0)
    return grad


def reverse_gradient(mi, dr, scene, params, perturbation, weights: np.ndarray):
    """d (sum of ``weights`` * image) / d theta by reverse-mode AD (``dr.backward``)."""
    base = _base(mi, dr, params, perturbation.key)
    theta = mi.Float(0.0)
    dr.enable_grad(theta)
    _set(mi, dr, params, perturbation, base, theta)
    image = mi.render(scene, params, seed=0, spp=1)
    loss = dr.sum(image * mi.TensorXf(weights.astype(np.float32)), axis=None)
    dr.backward(loss)
    grad = float(np.array(dr.grad(theta)).ravel()[0])
    _set(mi, dr, params, perturbation, base, 0.0)
    return grad


ALPHA = 3      # channel of the rgba film's alpha (AOVs follow it)


def interior_mask(minus, zero, plus):
    """Pixels hit at -h, 0 and +h (alpha) whose 8 neighbours are too."""
    hit = (minus[..., ALPHA] > 0.5) & (zero[..., ALPHA] > 0.5) & (plus[..., ALPHA] > 0.5)
    inner = hit.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= np.roll(np.roll(hit, dy, 0), dx, 1)
    inner[[0, -1], :] = False
    inner[:, [0, -1]] = False
    return inner


def agreement(fd, ad, mask, rtol=0.02):
    """(fraction of masked pixel channels where |ad - fd| <= rtol * |fd| + atol, atol)
    with ``atol = rtol * max|ad|`` over the mask (every channel but alpha; the
    gradient's scale, not the difference's, which a jump inflates)."""
    keep = [c for c in range(fd.shape[-1]) if c != ALPHA]
    f, a = fd[mask][..., keep], ad[mask][..., keep]
    atol = rtol * np.abs(a).max()
    return float((np.abs(a - f) <= rtol * np.abs(f) + atol).mean()), float(atol)
