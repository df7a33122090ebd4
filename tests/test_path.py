"""The isopath integrator: Mitsuba's path estimator over native shapes and iso-surfaces.

1. On a scene of native shapes only, it must agree with Mitsuba's own ``path``
   integrator (same estimator; measured: identical means to 1e-7).
2. An iso-surface sphere (distance field on a grid) in a Cornell box renders like a
   native sphere of the same radius: the images agree up to the discretisation of the
   sphere (a grid of 48^3 nodes over the sphere's box) and Monte Carlo noise.
3. Parameter validation.
"""

import numpy as np
import pytest

import isomitsuba


@pytest.fixture(scope="module")
def mods():
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi
    return mi, dr


def box(mi, spp=64, res=48):
    sc = mi.cornell_box()
    sc["sensor"]["film"]["width"] = res
    sc["sensor"]["film"]["height"] = res
    sc["sensor"]["sampler"]["sample_count"] = spp
    return sc


def test01_native_scene_matches_mitsuba_path(mods):
    mi, dr = mods
    scene = mi.load_dict(box(mi))
    ref = np.array(mi.render(scene, integrator=mi.load_dict({"type": "path", "max_depth": 6})))
    got = np.array(mi.render(scene, integrator=mi.load_dict({"type": "isopath",
                                                             "max_depth": 6})))
    assert np.allclose(got.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=1e-4)
    assert np.abs(got - ref).mean() < 1e-3


def sphere_field(n, radius):
    """Signed distance radius - |p| on n^3 nodes spanning [-1, 1]^3 (positive inside,
    so normals, which face lower values, point outwards)."""
    g = np.linspace(-1, 1, n, dtype=np.float64)
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return (radius - np.sqrt(x * x + y * y + z * z)).astype(np.float32)


def test02_iso_sphere_renders_like_a_native_sphere(mods):
    mi, dr = mods
    centre, r, n = [0.3, -0.6, 0.2], 0.35, 48
    native = box(mi, spp=128)
    native["ball"] = {"type": "sphere", "center": centre, "radius": r,
                      "bsdf": {"type": "ref", "id": "white"}}
    iso = box(mi, spp=128)
    # Nodes (0..n-1)^3 -> [-1, 1]^3, then scaled by r / 0.8 and moved to the centre
    s = r / 0.8
    iso["ball"] = {"type": "isosurface", "data": mi.TensorXf(sphere_field(n, 0.8)),
                   "iso": 0.0,
                   "to_world": mi.ScalarTransform4f().translate(centre).scale(s)
                   .translate(-1).scale(2 / (n - 1)),
                   "bsdf": {"type": "ref", "id": "white"}}
    integ = mi.load_dict({"type": "isopath", "max_depth": 5})
    a = np.array(mi.render(mi.load_dict(native), integrator=integ))
    b = np.array(mi.render(mi.load_dict(iso), integrator=integ))
    # Mean radiance within 2 %, and per-pixel differences are noise-sized on average
    assert np.allclose(a.mean(axis=(0, 1)), b.mean(axis=(0, 1)), rtol=0.02)
    noise = np.abs(a - np.array(mi.render(mi.load_dict(native), integrator=integ,
                                          seed=7))).mean()
    assert np.abs(a - b).mean() < 1.5 * noise


def test03_iso_surface_occludes_and_is_lit(mods):
    """The iso sphere hides the back wall where it stands and is lit by the ceiling
    light: blue, unlike the wall behind it, and brighter on top than below."""
    mi, dr = mods
    sc = box(mi, spp=32)
    scene_empty = mi.load_dict(sc)
    sc["ball"] = {"type": "isosurface", "data": mi.TensorXf(sphere_field(32, 0.8)),
                  "iso": 0.0, "to_world": mi.ScalarTransform4f().scale(0.5).translate(-1)
                  .scale(2 / 31), "bsdf": {"type": "diffuse",
                                           "reflectance": {"type": "rgb",
                                                           "value": [0.1, 0.1, 0.9]}}}
    integ = mi.load_dict({"type": "isopath"})
    empty = np.array(mi.render(scene_empty, integrator=integ))
    ball = np.array(mi.render(mi.load_dict(sc), integrator=integ))
    centre = ball[20:28, 20:28]
    assert centre[..., 2].mean() > 2 * centre[..., 0].mean()        # blue sphere seen
    assert empty[20:28, 20:28, 2].mean() < empty[20:28, 20:28, 0].mean() * 2
    top, bottom = ball[15:19, 21:27].mean(), ball[29:33, 21:27].mean()
    assert top > 1.5 * bottom > 0


@pytest.mark.parametrize("kw,msg", [({"max_depth": 0}, "max_depth"),
                                    ({"rr_depth": 0}, "rr_depth")])
def test04_validation(mods, kw, msg):
    mi, dr = mods
    with pytest.raises(Exception, match=msg):
        mi.load_dict({"type": "isopath", **kw})
