"""Differentiable iso-surfaces (isomitsuba/attach.py): gradients of renders through
mi.render(scene, params) + dr.forward / dr.backward against central finite differences
of the same renders (isomitsuba/study/gradcheck.py), away from silhouettes.

Tolerance: a pixel channel agrees when |ad - fd| <= 2 % of |fd| + 2 % of max|ad|; at
least 98 % of the channels of pixels away from silhouettes must agree (measured: 98.97 %
worst, for exact normals, whose shading jumps where the hit crosses a cell face: the
trilinear interpolant is only C0; 100 % for grid and smooth normals)."""

import numpy as np
import pytest

from isomitsuba.study import gradcheck as G

pytestmark = pytest.mark.usefixtures("variant")

N = 24
_g = np.linspace(-1, 1, N)
_Z, _Y, _X = np.meshgrid(_g, _g, _g, indexing="ij")
ONE_SAMPLE = np.zeros((N, N, N))
ONE_SAMPLE[12, 3, 12] = 1                   # a node just inside the front of the ball
SMOOTH = 0.05 * np.cos(2 * _X) * np.cos(3 * _Z)

PERTURBATIONS = {
    "iso": G.iso_shift(h=1e-4),
    "sample": G.data_tangent(ONE_SAMPLE, "one sample", h=1e-3),
    "smooth": G.data_tangent(SMOOTH, "smooth field", h=1e-2),
    "translation": G.translation(h=1e-4),
}
CASES = [("isodirect", "exact"), ("isodirect", "grid"), ("isodirect", "smooth"),
         ("isoaov", "exact"), ("isoaov", "grid"), ("isopath", "exact")]

_scenes = {}


def scene(mi, integrator, normals):
    key = (integrator, normals)
    if key not in _scenes:
        s = G.ball_scene(mi, integrator, normals=normals, n=N, second=False)
        _scenes[key] = (s, mi.traverse(s))
    return _scenes[key]


def ball_scene(mi, integrator, shape, **extra):
    """The 24^2 view of the N^3 ball used by test05-07: ``shape`` the isosurface's keys
    (without ``to_world``), ``extra`` more scene entries (a light)."""
    return mi.load_dict({
        "type": "scene", "integrator": integrator,
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[0, -4, 0.5], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 24, "height": 24,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "stratified", "sample_count": 1, "jitter": False}},
        "a": {"type": "isosurface", **shape,
              "to_world": mi.ScalarTransform4f().translate(-1).scale(2 / (N - 1))},
        **extra})


@pytest.mark.parametrize("integrator, normals", CASES, ids=lambda v: v)
@pytest.mark.parametrize("what", list(PERTURBATIONS))
def test01_forward_matches_central_differences(mi, dr, integrator, normals, what):
    s, params = scene(mi, integrator, normals)
    perturbation = PERTURBATIONS[what]
    fd, minus, zero, plus = G.central_difference(mi, dr, s, params, perturbation)
    ad = G.forward_gradient(mi, dr, s, params, perturbation)
    mask = G.interior_mask(minus, zero, plus)
    assert mask.sum() > 200
    fraction, _ = G.agreement(fd, ad, mask)
    assert fraction >= 0.98, f"{fraction:.4f} of pixel channels agree"
    # Not trivially: where the image changes, the gradient is there
    channels = slice(0, 3) if integrator != "isoaov" else slice(4, None)
    changes = np.abs(fd[mask][..., channels]).max(-1) > 1e-3
    assert changes.sum() >= (5 if what == "sample" else 100)
    assert (np.abs(ad[mask][..., channels]).max(-1)[changes] > 0).mean() > 0.95


def test02_reverse_equals_forward(mi, dr):
    s, params = scene(mi, "isodirect", "grid")
    weights = np.random.default_rng(1).random((40, 40, 4))
    for perturbation in PERTURBATIONS.values():
        ad = G.forward_gradient(mi, dr, s, params, perturbation)
        back = G.reverse_gradient(mi, dr, s, params, perturbation, weights)
        assert back == pytest.approx(float((ad * weights).sum()), rel=1e-3)


def test03_reverse_into_the_parameters(mi, dr):
    """dr.backward reaches the traversed parameters themselves: the iso-value and the
    sample tensor, whose gradient is the forward gradient along each tangent."""
    s, params = scene(mi, "isodirect", "exact")
    weights = np.random.default_rng(2).random((40, 40, 4))
    expected = {k: float((G.forward_gradient(mi, dr, s, params, PERTURBATIONS[k]) *
                          weights).sum()) for k in ("iso", "smooth")}
    dr.enable_grad(params["a.iso"], params["a.data"])
    params.update()
    image = mi.render(s, params, seed=0, spp=1)
    dr.backward(dr.sum(image * mi.TensorXf(weights.astype(np.float32)), axis=None))
    g_iso = float(np.array(dr.grad(params["a.iso"])).ravel()[0])
    g_data = np.array(dr.grad(params["a.data"]))
    dr.disable_grad(params["a.iso"], params["a.data"])
    params.update()
    assert g_iso == pytest.approx(expected["iso"], rel=1e-3)
    assert float((g_data * SMOOTH).sum()) == pytest.approx(expected["smooth"], rel=1e-3)


def test03b_integrator_render_forward_and_backward(mi, dr):
    """The entry points Mitsuba's ADIntegrators have, called on the project's integrators:
    ``render_forward`` (the image's derivative along the parameters' gradients) and
    ``render_backward`` (the image gradient into the parameters) give the same gradients as
    mi.render + dr.forward / dr.backward."""
    for name in ("isodirect", "isoaov"):
        s, params = scene(mi, name, "exact")
        integrator = s.integrator()
        forward = G.forward_gradient(mi, dr, s, params, PERTURBATIONS["iso"])
        weights = np.random.default_rng(3).random(forward.shape)
        expected = float((forward * weights).sum())
        assert abs(expected) > 1e-3
        dr.enable_grad(params["a.iso"])
        params.update()
        dr.set_grad(params["a.iso"], 1.0)
        along = np.array(integrator.render_forward(s, params=params, seed=0, spp=1))
        assert np.allclose(along, forward, rtol=1e-3, atol=1e-5 * np.abs(forward).max())
        integrator.render_backward(s, params=params, seed=0, spp=1,
                                   grad_in=mi.TensorXf(weights.astype(np.float32)))
        back = float(np.array(dr.grad(params["a.iso"])).ravel()[0])
        dr.disable_grad(params["a.iso"])
        params.update()
        assert back == pytest.approx(expected, rel=1e-3), name


def test04_primal_unchanged_by_gradients(mi, dr):
    """Attached quantities enter as x - detach(x): the image with gradients enabled is
    the image without, bit for bit."""
    s, params = scene(mi, "isodirect", "smooth")
    plain = np.array(mi.render(s, seed=0, spp=1))
    dr.enable_grad(params["a.iso"])
    params.update()
    attached = np.array(mi.render(s, params, seed=0, spp=1))
    dr.disable_grad(params["a.iso"])
    params.update()
    assert np.array_equal(plain, attached)


def test05_stored_sample_type_does_not_matter(mi, dr, tmp_path):
    """A uint16 file keeps its samples as uint16 in the grid store (packed two to a
    word); the iso-value's attached gradient reads that store (widened exactly, no
    float copy: isomitsuba.attach), so it equals the gradient of the same values given
    as a float32 tensor."""
    from isomitsuba.integrators import bridge
    from isomitsuba.study.fields import ball
    values = np.round((ball(N) + 1) * 100).astype(np.uint16)
    np.save(tmp_path / "ball8.npy", values)
    grads = []
    for data in ({"filename": str(tmp_path / "ball8.npy")},
                 {"data": mi.TensorXf(values.astype(np.float32))}):
        s = ball_scene(mi, {"type": "isoaov", "aovs": "dd:depth"}, {"iso": 120.0, **data})
        stored = bridge.isosurfaces(s)[0]._grid.dtype
        assert stored == ("uint16" if "filename" in data else "float32")
        params = mi.traverse(s)
        # The iso-value: a data perturbation would replace the store by float32
        grads.append(G.forward_gradient(mi, dr, s, params, G.iso_shift(h=1e-2)))
        # mi.render(s, params) read a.data: a view that nothing evaluated
        view = bridge.isosurfaces(s)[0].parameters["data"].tensor
        assert stored == "float32" or view.array.state != dr.VarState.Evaluated
    assert np.abs(grads[0]).max() > 0
    assert np.allclose(grads[0], grads[1], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("normals", ["exact", "grid"])
def test06_sample_gradients_of_a_stored_type(mi, dr, tmp_path, normals):
    """Sample gradients of a uint8 file: ``a.data`` (a widening view of the uint8 store,
    evaluated only when the gradient render gathers it) takes dr.backward's gradient,
    equal to that of the same values given as a float32 tensor. Disabling the gradients
    and updating keeps the uint8 store and releases the float copy."""
    from isomitsuba.integrators import bridge
    from isomitsuba.study.fields import ball
    values = np.round((ball(N) + 1) * 100).astype(np.uint8)
    np.save(tmp_path / "ball8.npy", values)
    weights = mi.TensorXf(np.random.default_rng(4).random((24, 24, 3)).astype(np.float32))
    grads = []
    for data in ({"filename": str(tmp_path / "ball8.npy")},
                 {"data": mi.TensorXf(values.astype(np.float32))}):
        s = ball_scene(mi, {"type": "isodirect"}, {"iso": 120.0, "normals": normals, **data},
                       light={"type": "point", "position": [1.5, -3, 2.5], "intensity": 25})
        iso = bridge.isosurfaces(s)[0]
        params = mi.traverse(s)
        t = params["a.data"]
        dr.enable_grad(t)
        image = mi.render(s, params, seed=0, spp=1)
        dr.backward(dr.sum(image * weights, axis=None))
        grads.append(np.array(dr.grad(t)))
        dr.disable_grad(t)
        params.update()
        stored = "uint8" if "filename" in data else "float32"
        assert iso._grid.dtype == stored
        assert stored == "float32" or t.array.state != dr.VarState.Evaluated
    assert np.abs(grads[0]).max() > 0
    assert np.allclose(grads[0], grads[1], rtol=1e-5, atol=1e-7)


def test07_iso_gradient_of_scaled_samples(mi, dr):
    """Samples beyond float32's comfortable range are stored scaled by a power of two
    (IsoSurface._upload_grid); the iso-value's attached gradient reads that store with
    the iso-value scaled alike, so d image / d iso of ``2^40 ball`` is that of ``ball``
    divided by 2^40."""
    from isomitsuba.integrators import bridge
    from isomitsuba.study.fields import ball
    grads = []
    for scale in (1.0, 2.0 ** 40):
        s = ball_scene(mi, {"type": "isoaov", "aovs": "dd:depth"},
                       {"iso": 0.2 * scale,
                        "data": mi.TensorXf((ball(N) * scale).astype(np.float32))})
        assert (bridge.isosurfaces(s)[0]._value_scale == 1.0) == (scale == 1.0)
        params = mi.traverse(s)
        grads.append(G.forward_gradient(mi, dr, s, params, G.iso_shift()) * scale)
    assert np.abs(grads[0]).max() > 0
    assert np.allclose(grads[0], grads[1], rtol=1e-5, atol=1e-7)
