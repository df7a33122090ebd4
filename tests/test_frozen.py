"""Frozen frames (``isomitsuba.integrators.frozen``): replays render what tracing renders.

Each scene is rendered by its integrator frozen (``freeze`` true, an opt-in) and
traced (``freeze`` false) and the images compared bit for bit, after every kind of change a user makes:
seeds, samples, the iso-value, the data, ``to_world``, a BSDF, a light, the camera,
the film size, an integrator setting. Recording counts show that iso-value and seed
changes replay once warmed up. Frames with AD enabled, scenes with native shapes,
scenes Dr.Jit refuses to record, the default and ``ISOMITSUBA_FREEZE=0`` are traced.
"""

import numpy as np
import pytest

from isomitsuba.study.fields import ball

pytestmark = pytest.mark.usefixtures("variant")


def scene_dict(mi, integrator, res=24, extra=None):
    look = mi.ScalarTransform4f().look_at
    d = {"type": "scene", "integrator": integrator,
         "sensor": {"type": "perspective", "fov": 40,
                    "to_world": look([0.4, -3.5, 1.5], [0, 0, 0], [0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": res, "height": res,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent", "sample_count": 1}},
         "light": {"type": "point", "position": [2, -3, 4],
                   "intensity": {"type": "rgb", "value": 30.0}},
         "shape": {"type": "isosurface", "data": mi.TensorXf(ball(20, 0.7)), "iso": 0.0,
                   "to_world": mi.ScalarTransform4f().translate([-1, -1, -1]).scale(2 / 19),
                   "bsdf": {"type": "diffuse",
                            "reflectance": {"type": "rgb", "value": [0.7, 0.5, 0.3]}}}}
    d.update(extra or {})
    return d


def traced(mi, scene, **kw):
    integrator = scene.integrator()
    integrator.freeze = False
    try:
        return np.array(mi.render(scene, **kw))
    finally:
        integrator.freeze = True


def recordings(scene):
    fn = scene.integrator().__dict__.get("_frozen_fn")
    return None if fn is None else fn.n_recordings


def check(mi, scene, **kw):
    frozen = np.array(mi.render(scene, **kw))
    assert np.array_equal(frozen, traced(mi, scene, **kw))
    assert scene.integrator().__dict__.get("_frozen_refused") == {}
    return frozen


INTEGRATORS = {
    "isodirect": {"type": "isodirect", "shadows": True, "freeze": True},
    "isopath": {"type": "isopath", "max_depth": 3, "freeze": True},
    "isoaov": {"type": "isoaov", "aovs": "dd:depth,nn:normal,cc:cell",
               "rgb": {"type": "isodirect"}, "freeze": True},
}


@pytest.mark.parametrize("name", list(INTEGRATORS))
def test01_replays_match_traced_frames(mi, dr, name):
    """A sequence of frames (seeds, samples, iso-values) rendered frozen, then the same
    sequence traced: the same images; iso-value and seed changes replay once the
    first change has been recorded (tracing in between frozen frames is avoided here:
    it may make Dr.Jit record once more)."""
    # a second iso-surface under the ball: they occlude and shadow each other
    slab = {"slab": {"type": "isosurface", "data": mi.TensorXf(ball(12, 0.9)), "iso": 0.0,
                     "to_world": mi.ScalarTransform4f().translate([0, 0, -1.6]).scale(
                         [2, 2, 0.3]).translate([-1, -1, -1]).scale(2 / 11)}}
    frames = [(0.0, {}), (0.0, {"seed": 1}), (0.0, {"seed": 2}), (0.0, {"seed": 3}),
              (0.0, {"spp": 2}), (0.1, {"seed": 3}), (0.15, {"seed": 3}),
              (-0.05, {"seed": 3}), (0.2, {"seed": 3}), (0.2, {"seed": 4}),
              (0.05, {"seed": 5})]
    steady = len(frames)          # from here on: iso-values and seeds only
    frames += [(0.12, {"seed": 6}), (-0.1, {"seed": 6}), (0.25, {"seed": 7}),
               (0.0, {"seed": 8})]
    images = {}
    for freeze in (True, False):
        scene = mi.load_dict(scene_dict(mi, dict(INTEGRATORS[name], freeze=freeze),
                                        extra=slab))
        params = mi.traverse(scene)
        counts = []
        for iso, kw in frames:
            params["shape.iso"] = iso
            params.update()
            images.setdefault(freeze, []).append(np.array(mi.render(scene, **kw)))
            counts.append(recordings(scene))
        if freeze:
            assert scene.integrator()._frozen_refused == {}
            # Dr.Jit records again while values it took for constants change (the
            # first two seeds, iso-values: auto_opaque), then replays: no recording
            # in the steady part
            assert len(set(counts[steady - 1:])) == 1, counts
        else:
            assert counts == [None] * len(frames)
    for i, (a, b) in enumerate(zip(images[True], images[False])):
        assert np.array_equal(a, b), f"frame {i}: {frames[i]}"
    assert all(np.abs(a - b).max() > 0 for a, b in zip(images[True], images[True][1:]))


def test02_every_kind_of_change(mi, dr):
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "shadows": True,
                                         "freeze": True}))
    params = mi.traverse(scene)
    last = check(mi, scene)

    def changed():
        nonlocal last
        img = check(mi, scene)
        assert img.shape != last.shape or np.abs(img - last).max() > 0
        last = img

    params["shape.data"] = params["shape.data"] * 0.5 + 0.1
    params.update()
    changed()
    params["shape.to_world"] = mi.Transform4f().translate([0.2, 0, 0]) @ \
        params["shape.to_world"]
    params.update()
    changed()
    params["shape.bsdf.reflectance.value"] = mi.Color3f(0.2, 0.8, 0.4)
    params.update()
    changed()
    params["light.intensity.value"] = mi.Color3f(10.0)
    params.update()
    changed()
    params["sensor.to_world"] = mi.ScalarTransform4f().look_at([1.5, -3, 1], [0, 0, 0],
                                                              [0, 0, 1])
    params.update()
    changed()
    params["sensor.film.size"] = mi.ScalarVector2u(30, 20)
    params["sensor.film.crop_size"] = mi.ScalarVector2u(30, 20)
    params.update()
    changed()
    assert last.shape[:2] == (20, 30)
    scene.integrator().ambient = 0.5              # an integrator setting, in Python
    changed()
    scene.shapes()[0].isosurface.set_iso(0.3)     # the Python API, not mi.traverse
    changed()


def test03_not_frozen_with_gradients(mi, dr):
    """mi.render's primal pass is frozen (AD suspended); the differentiation, through
    Mitsuba's render_forward / render_backward, is traced, and gives the gradients of a
    scene rendered traced throughout."""
    grads = []
    for freeze in (True, False):
        scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "shadows": False,
                                             "freeze": freeze}))
        params = mi.traverse(scene)
        dr.enable_grad(params["shape.iso"])
        img = mi.render(scene, params, seed=1)
        dr.backward(dr.mean(img, axis=None))
        grads.append((np.array(img), float(dr.grad(params["shape.iso"])[0])))
        if freeze:
            assert recordings(scene) == 1           # the primal pass only
        else:
            assert recordings(scene) is None
    assert np.array_equal(grads[0][0], grads[1][0])
    assert grads[0][1] == grads[1][1] != 0


def test04_refused_scene_renders_traced(mi, dr):
    """Another scene's BSDF alive: Dr.Jit cannot collect every callee of the frame's
    BSDF call from this scene, refuses to record, and the frame is traced instead."""
    other = mi.load_dict({"type": "diffuse"})       # noqa: F841 (kept alive)
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "freeze": True}))
    refused = scene.integrator().__dict__.setdefault("_frozen_refused", {})
    img = np.array(mi.render(scene))
    assert list(refused) == [id(scene)] and "virtual function call" in refused[id(scene)]
    assert np.array_equal(img, traced(mi, scene))
    assert np.array_equal(np.array(mi.render(scene, seed=2)), traced(mi, scene, seed=2))


def test05_native_shapes_traced(mi, dr):
    """Scenes with native shapes are not frozen (integrators/frozen.py's module doc):
    here an sdfgrid whose grid is replaced."""
    grid = ball(8, 0.6)
    sdf = {"sdf": {"type": "sdfgrid", "grid": mi.TensorXf(-grid[..., None]),
                   "to_world": mi.ScalarTransform4f().translate([0.5, 0, 0])}}
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "freeze": True}, extra=sdf))
    params = mi.traverse(scene)
    first = np.array(mi.render(scene))
    params["sdf.grid"] = mi.TensorXf(-(grid[..., None] - 0.2))
    params.update()
    second = np.array(mi.render(scene))
    assert recordings(scene) is None
    assert np.abs(second - first).max() > 0
    assert np.array_equal(second, traced(mi, scene))


def test06_opt_in(mi, dr, monkeypatch):
    """Frames are traced unless the integrator's ``freeze`` is true;
    ``ISOMITSUBA_FREEZE=0`` overrides it."""
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect"}))
    assert scene.integrator().freeze is False
    mi.render(scene)
    assert recordings(scene) is None
    monkeypatch.setenv("ISOMITSUBA_FREEZE", "0")
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "freeze": True}))
    img = np.array(mi.render(scene))
    assert recordings(scene) is None
    monkeypatch.delenv("ISOMITSUBA_FREEZE")
    assert np.array_equal(np.array(mi.render(scene)), img) and recordings(scene) == 1
