"""Frozen frames (``isomitsuba.integrators.frozen``): replays render what tracing renders.

Each scene is rendered by its integrator frozen (the default) and traced (``freeze``
false) and the images compared bit for bit, after every kind of change a user makes:
seeds, samples, the iso-value, the data, ``to_world``, a BSDF, a light, the camera,
the film size, an integrator setting. Recording counts show that iso-value and seed
changes replay once warmed up. Frames with AD enabled, scenes Dr.Jit refuses to record
and ``ISOMITSUBA_FREEZE=0`` are rendered traced.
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
    "isodirect": {"type": "isodirect", "shadows": True},
    "isopath": {"type": "isopath", "max_depth": 3},
    "isoaov": {"type": "isoaov", "aovs": "dd:depth,nn:normal,cc:cell",
               "rgb": {"type": "isodirect"}},
}


@pytest.mark.parametrize("name", list(INTEGRATORS))
def test01_replays_match_traced_frames(mi, dr, name):
    # a native cube under the ball: both kinds of shape, occluding each other
    cube = {"cube": {"type": "cube", "to_world": mi.ScalarTransform4f().translate(
        [0, 0, -1.6]).scale([2, 2, 0.3])}}
    scene = mi.load_dict(scene_dict(mi, INTEGRATORS[name], extra=cube))
    params = mi.traverse(scene)
    images = [check(mi, scene)]
    for seed in (1, 2, 3):
        images.append(check(mi, scene, seed=seed))
    check(mi, scene, spp=2)
    # Iso-value changes replay (no new recording) once the first has been recorded
    params["shape.iso"] = 0.1
    params.update()
    check(mi, scene, seed=3)
    n = recordings(scene)
    for iso in (0.15, -0.05, 0.2):
        params["shape.iso"] = iso
        params.update()
        images.append(check(mi, scene, seed=3))
    assert recordings(scene) == n
    for seed in (4, 5):
        check(mi, scene, seed=seed)
    assert recordings(scene) == n
    # ... and the frames did change
    assert all(np.abs(a - b).max() > 0 for a, b in zip(images, images[1:]))


def test02_every_kind_of_change(mi, dr):
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "shadows": True}))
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
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect"}))
    refused = scene.integrator().__dict__.setdefault("_frozen_refused", {})
    img = np.array(mi.render(scene))
    assert list(refused) == [id(scene)] and "virtual function call" in refused[id(scene)]
    assert np.array_equal(img, traced(mi, scene))
    assert np.array_equal(np.array(mi.render(scene, seed=2)), traced(mi, scene, seed=2))


def test05_opt_outs(mi, dr, monkeypatch):
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect", "freeze": False}))
    mi.render(scene)
    assert recordings(scene) is None
    monkeypatch.setenv("ISOMITSUBA_FREEZE", "0")
    scene = mi.load_dict(scene_dict(mi, {"type": "isodirect"}))
    img = np.array(mi.render(scene))
    assert recordings(scene) is None
    monkeypatch.delenv("ISOMITSUBA_FREEZE")
    assert np.array_equal(np.array(mi.render(scene)), img) and recordings(scene) == 1
