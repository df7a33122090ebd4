"""mi.traverse parameters of iso-surfaces (isomitsuba/parameters.py): each change through
params.update() gives the image of a scene loaded with that value; iso and same-shape
data compile no kernel."""

import numpy as np
import pytest

from isomitsuba.study.fields import ball

pytestmark = pytest.mark.usefixtures("variant")

N = 20


def field(n=N, bump=0.0):
    """ball(n) (0.8 - |p| on [-1, 1]^3) plus a smooth bump along x."""
    f = ball(n)
    x = np.linspace(-1, 1, n, dtype=np.float32)
    return (f + bump * np.cos(2 * x)[None, None, :]).astype(np.float32)


def place(mi, shift=(0, 0, 0), n=N):
    return mi.ScalarTransform4f().translate(shift).translate(-1).scale(2 / (n - 1))


def scene(mi, a=None, b=None, integrator="isodirect"):
    """Two iso-surfaces ``a`` and ``b`` (overrides of their dicts) side by side."""
    # Different BSDFs: Mitsuba's loader makes one object of identical ones
    shape = lambda shift, grey: {
        "type": "isosurface", "data": mi.TensorXf(field()), "iso": 0.2,
        "to_world": place(mi, shift),
        "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": grey}}}
    d = {"type": "scene", "integrator": {"type": integrator},
         "sensor": {"type": "perspective", "fov": 45,
                    "to_world": mi.ScalarTransform4f().look_at(
                        origin=[0, -6, 1], target=[0, 0, 0], up=[0, 0, 1]),
                    "film": {"type": "hdrfilm", "width": 48, "height": 32,
                             "rfilter": {"type": "box"}},
                    "sampler": {"type": "independent", "sample_count": 1}},
         "light": {"type": "point", "position": [1, -4, 3], "intensity": 40},
         "a": {**shape([-1.1, 0, 0], 0.5), **(a or {})},
         "b": {**shape([1.1, 0, 0], 0.6), **(b or {})}}
    return mi.load_dict(d)


def render(mi, s):
    return np.array(mi.render(s, seed=0, spp=1))


def test01_keys(mi):
    params = mi.traverse(scene(mi))
    for sid in ("a", "b"):
        for key in ("iso", "data", "to_world", "bsdf.reflectance.value"):
            assert f"{sid}.{key}" in params
        assert f"{sid}.vertex_positions" not in params and f"{sid}.faces" not in params
    assert params["a.iso"][0] == pytest.approx(0.2)
    assert params["a.data"].shape == (N, N, N)


def test02_iso_through_params_equals_loaded(mi, dr):
    s = scene(mi)
    params = mi.traverse(s)
    before = render(mi, s)
    params["b.iso"] = 0.35
    params.update()
    got = render(mi, s)
    ref = render(mi, scene(mi, b={"iso": 0.35}))
    assert np.abs(got - before).max() > 0.1               # b shrank
    assert np.array_equal(got, ref)
    # a kept its own value
    assert params["a.iso"][0] == pytest.approx(0.2)


def jit_kernels(dr):
    return [(k["hash"], bool(k["cache_hit"])) for k in dr.kernel_history()
            if k["backend"] == dr.JitBackend.LLVM and k["type"] == dr.KernelType.JIT]


@pytest.mark.parametrize("key, value", [("iso", 0.3), ("data", "bumped")])
def test03_no_recompile(mi, dr, key, value):
    s = scene(mi)
    params = mi.traverse(s)
    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        render(mi, s)
        dr.kernel_history()                                    # clear
        # An update that changes nothing first: the kernels an update runs of its own
        # (the macrocell's cell bits) are then known too
        params["a.iso"] = float(params["a.iso"][0])
        params.update()
        img0 = render(mi, s)
        first = {h for h, _ in jit_kernels(dr)}
        params[f"a.{key}"] = mi.TensorXf(field(bump=0.1)) if value == "bumped" else value
        params.update()
        img1 = render(mi, s)
        after = jit_kernels(dr)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    assert np.abs(img1 - img0).max() > 0.05
    assert {h for h, _ in after} <= first, "a parameter update compiled a new kernel"
    assert all(hit for _, hit in after)


def test04_data_through_params_equals_loaded(mi):
    s = scene(mi)
    params = mi.traverse(s)
    params["a.data"] = mi.TensorXf(field(bump=0.15))
    params.update()
    ref = render(mi, scene(mi, a={"data": mi.TensorXf(field(bump=0.15))}))
    assert np.array_equal(render(mi, s), ref)


def test05_data_of_another_shape_refused(mi):
    s = scene(mi)
    params = mi.traverse(s)
    params["a.data"] = mi.TensorXf(field(n=N + 2))
    with pytest.raises(ValueError, match=r"new data must have the shape \(20, 20, 20\)"):
        params.update()


def test06_to_world_through_params_equals_loaded(mi):
    s = scene(mi)
    params = mi.traverse(s)
    moved = place(mi, [1.1, 0.3, 0.4])
    params["b.to_world"] = mi.Transform4f(moved)
    params.update()
    ref_scene = scene(mi, b={"to_world": moved})
    assert np.array_equal(render(mi, s), render(mi, ref_scene))
    # The stand-in (the scene's bounds) moved too
    assert np.allclose(np.array(s.bbox().max), np.array(ref_scene.bbox().max), atol=1e-5)


def test07_bsdf_through_params(mi):
    s = scene(mi)
    params = mi.traverse(s)
    params["a.bsdf.reflectance.value"] = mi.Color3f(0.9, 0.1, 0.1)
    params.update()
    ref = scene(mi, a={"bsdf": {"type": "diffuse", "reflectance": {
        "type": "rgb", "value": [0.9, 0.1, 0.1]}}})
    assert np.allclose(render(mi, s), render(mi, ref), atol=1e-6)


# ---------------------------------------------------------------- ID.data: no copy until used
TYPES = ["uint8", "int8", "uint16", "int16", "float16", "float32"]


def typed_field(dtype, n=N):
    """ball(n) scaled into ``dtype``'s range, its extremes included (8 and 16-bit
    integers: the type's min and max)."""
    f = ball(n)
    f = (f - f.min()) / (f.max() - f.min())
    if np.dtype(dtype).kind in "iu":
        info = np.iinfo(dtype)
        return np.round(info.min + f * (float(info.max) - info.min)).astype(dtype)
    return (f * 1000 - 250).astype(dtype)


def file_scene(mi, path, iso):
    """One iso-surface ``a`` of the samples in ``path`` (memory-mapped: stored in their
    own type), seen by a small camera."""
    n = np.load(path, mmap_mode="r").shape[0]
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "isodirect"},
        "sensor": {"type": "perspective", "fov": 45,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[0, -6, 1], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 24,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 1}},
        "light": {"type": "point", "position": [1, -4, 3], "intensity": 40},
        "a": {"type": "isosurface", "filename": str(path), "iso": iso,
              "to_world": place(mi, n=n)}})


def isosurface(s):
    from isomitsuba.integrators import bridge
    return bridge.isosurfaces(s)[0]


def rss_mib():
    import os
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.parametrize("dtype", ["uint8", "uint16"])
def test08_traverse_makes_no_float_copy(mi, dr, tmp_path, dtype):
    """mi.traverse, an iso-value update and printing the parameters of a 256^3 volume
    (its float32 copy: 64 MiB) hold no float copy: ``a.data`` is made on first use.
    Measured: +80 MiB (uint8) / +96 MiB (uint16) RSS before, +0 now."""
    import gc
    n = 256
    path = tmp_path / "v.npy"
    np.save(path, typed_field(dtype, n))
    s = file_scene(mi, path, iso=float(np.iinfo(dtype).max // 3))
    iso = isosurface(s)
    assert iso._grid.dtype == dtype
    dr.eval()
    dr.sync_thread()
    gc.collect()
    before = rss_mib()
    params = mi.traverse(s)
    params["a.iso"] = float(np.iinfo(dtype).max // 2)
    params.update()
    listing = repr(params)
    dr.sync_thread()
    gc.collect()
    grown = rss_mib() - before
    assert grown < 16, f"+{grown:.0f} MiB: a float copy is 64 MiB"
    assert iso.iso == np.iinfo(dtype).max // 2
    assert "a.data" in listing and "TensorXf" in listing
    assert iso.parameters["data"].tensor is None               # nothing made


@pytest.mark.parametrize("dtype", TYPES)
def test09_data_reads_exact_float32(mi, dr, tmp_path, dtype):
    """params["a.data"] is a float32 TensorXf (Z, Y, X) of the samples, exact for every
    stored type: a view of the grid store (float32: its very buffer; the others: an
    unevaluated widening), which params.update() does not evaluate."""
    data = typed_field(dtype)
    np.save(tmp_path / "v.npy", data)
    s = file_scene(mi, tmp_path / "v.npy", iso=float(np.median(data)))
    iso = isosurface(s)
    assert iso._grid.dtype == dtype
    params = mi.traverse(s)
    t = params["a.data"]
    assert type(t) is mi.TensorXf and t.shape == data.shape
    if dtype == "float32":
        assert t.array.index == iso._grid.values.index          # zero-copy
    else:
        assert t.array.state != dr.VarState.Evaluated           # no memory yet
    params["a.iso"] = float(np.quantile(data, 0.6))
    params.update()
    assert params["a.data"] is t
    assert dtype == "float32" or t.array.state != dr.VarState.Evaluated
    got = np.array(t)
    assert got.dtype == np.float32 and np.array_equal(got, data.astype(np.float32))
    # Evaluated by that read; the next update releases the copy (same object, values)
    params.update()
    assert params["a.data"] is t
    assert dtype == "float32" or t.array.state != dr.VarState.Evaluated
    assert np.array_equal(np.array(t), data.astype(np.float32))


def test10_data_write_applies_and_is_not_kept(mi, dr, tmp_path):
    """A write to a.data of a uint16 file rebuilds the store (float32 then) and renders
    as a scene loaded with the written samples; the parameter then views the new store
    rather than holding the written tensor."""
    data = typed_field("uint16")
    np.save(tmp_path / "v.npy", data)
    s = file_scene(mi, tmp_path / "v.npy", iso=30000.0)
    params = mi.traverse(s)
    new = data.astype(np.float32) * 0.8 + 2000
    written = mi.TensorXf(new)
    params["a.data"] = written
    params.update()
    iso = isosurface(s)
    assert iso._grid.dtype == "float32"
    assert np.array_equal(np.array(iso.volume.data), new)
    np.save(tmp_path / "w.npy", new)
    assert np.array_equal(render(mi, s), render(mi, file_scene(mi, tmp_path / "w.npy",
                                                                iso=30000.0)))
    t = params["a.data"]
    assert t.array.index == iso._grid.values.index != written.array.index
    assert np.array_equal(np.array(t), new)
