"""The ``inside`` parameter (which side of the iso-value is the object) orients normals,
so the README's numpy ball (|p|, lower inside) renders lit under every project
integrator with one-sided BSDFs; a second BSDF is refused as Mitsuba refuses it."""

import numpy as np
import pytest

from isomitsuba.errors import ParameterError

pytestmark = pytest.mark.usefixtures("variant")


def readme_ball(mi, integrator, inside="below", bsdf=None, n=32):
    """The README's example: sqrt(x^2 + y^2 + z^2) on [-1, 1]^3, iso 0.8."""
    z, y, x = np.mgrid[-1:1:n * 1j, -1:1:n * 1j, -1:1:n * 1j]
    return mi.load_dict({
        "type": "scene",
        "integrator": integrator,
        "light": {"type": "point", "position": [2, -4, 3], "intensity": 30},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(
                       origin=[0, -4, 1], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 4}},
        "iso": {"type": "isosurface",
                "data": mi.TensorXf(np.sqrt(x**2 + y**2 + z**2).astype(np.float32)),
                "iso": 0.8, "inside": inside,
                "to_world": mi.ScalarTransform4f().translate(-1).scale(2 / (n - 1)),
                "bsdf": bsdf or {"type": "diffuse"}}})


INTEGRATORS = [{"type": "isodirect"}, {"type": "isodirect", "shading": "bsdf"},
               {"type": "isopath", "max_depth": 3},
               {"type": "multisample", "mode": "supersample"}]


@pytest.mark.parametrize("integrator", INTEGRATORS, ids=lambda d: "-".join(
    str(v) for v in d.values()))
def test01_readme_ball_is_lit(mi, integrator):
    img = np.array(mi.render(readme_ball(mi, integrator)))[..., :3]
    centre = img[12:20, 12:20].mean()
    assert centre > 0.05, f"the ball's front is dark ({centre})"


def test02_wrong_side_is_dark_for_one_sided_bsdfs(mi):
    """The test above can fail: with the wrong side inside, a one-sided diffuse is seen
    from behind (black) under the BSDF-shaded integrators."""
    for integrator in INTEGRATORS[1:3]:
        img = np.array(mi.render(readme_ball(mi, integrator, inside="above")))[..., :3]
        assert img[12:20, 12:20].max() == 0


def test03_normals_face_out(mi, dr):
    """isoaov normals: out of the ball (towards the camera on its front) for "below";
    opposite for "above"."""
    for inside, sign in (("below", 1), ("above", -1)):
        scene = readme_ball(mi, {"type": "isoaov", "aovs": "nn:normal,pp:position"},
                            inside=inside)
        img = np.array(mi.render(scene, spp=1))
        n, p = img[..., 3:6], img[..., 6:9]           # after R, G, B
        hit = np.linalg.norm(p, axis=-1) > 0.5
        assert hit.sum() > 100
        radial = (n[hit] * p[hit]).sum(-1) / np.linalg.norm(p[hit], axis=-1)
        assert (sign * radial > 0.99).all()


def test04_dielectric_glass_inside(mi):
    """A glass ball (BK7 in air, eta 1.504): a ray from outside enters the glass (eta > 1,
    bent towards the centre) only with the right side inside; with the wrong one the
    dielectric takes the ray as leaving the glass (eta < 1)."""
    from isomitsuba.integrators import bridge
    for inside, entering in (("below", True), ("above", False)):
        scene = readme_ball(mi, {"type": "isopath"}, inside=inside,
                            bsdf={"type": "dielectric"})
        iso = bridge.isosurfaces(scene)[0]
        ray = mi.Ray3f(mi.Point3f(0.3, -4, 0), mi.Vector3f(0, 1, 0))
        si = bridge.ray_intersect(scene, ray, [iso])
        bs, _ = si.bsdf().sample(mi.BSDFContext(), si, 0.99, mi.Point2f(0.5, 0.5))
        eta = float(np.array(bs.eta).ravel()[0])
        wo = np.array(si.to_world(bs.wo)).ravel()
        if entering:
            assert eta == pytest.approx(1.504, abs=1e-3)
            assert wo[1] > 0 and wo[0] < 0          # onwards, bent towards the centre
        else:
            assert eta == pytest.approx(1 / 1.504, abs=1e-3)


def test05_bad_inside_and_second_bsdf(mi):
    with pytest.raises(Exception, match='Invalid inside "inwards", must be one of: above, '
                                        'below'):
        readme_ball(mi, {"type": "isodirect"}, inside="inwards")
    z = np.zeros((4, 4, 4), np.float32)
    z[2:] = 1
    with pytest.raises(Exception, match="only a single BSDF child object can be specified "
                                        "per shape, got 2"):
        mi.load_dict({"type": "isosurface", "data": mi.TensorXf(z), "iso": 0.5,
                      "a": {"type": "diffuse"}, "b": {"type": "conductor"}})
