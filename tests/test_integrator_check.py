"""No silent black images: integrators that cannot see iso-surfaces are refused with a
message naming the iso-aware equivalent, through mi.render, integrator.render and the
command line (isomitsuba/integrators/check.py)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.errors import ParameterError
from isomitsuba.study.fields import ball

REPO = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.usefixtures("variant")


def small_scene(mi, integrator, iso=True):
    scene = {"type": "scene", "integrator": integrator,
             "sensor": {"type": "perspective", "fov": 40,
                        "to_world": mi.ScalarTransform4f().look_at(
                            origin=[0, -4, 0], target=[0, 0, 0], up=[0, 0, 1]),
                        "film": {"type": "hdrfilm", "width": 8, "height": 8},
                        "sampler": {"type": "independent", "sample_count": 1}},
             "light": {"type": "point", "position": [0, -4, 2], "intensity": 10}}
    if iso:
        scene["ball"] = {"type": "isosurface", "data": mi.TensorXf(ball(12)), "iso": 0.2,
                         "to_world": mi.ScalarTransform4f().translate(-1).scale(2 / 11)}
    else:
        scene["ball"] = {"type": "sphere"}
    return mi.load_dict(scene)


@pytest.mark.parametrize("plugin, equivalent", [
    ("path", "isopath"), ("direct", "isodirect"), ("volpath", "isopath"),
    ("prb", "isopath"), ("prb_basic", "isopath"), ("direct_projective", "isodirect")])
def test01_refused_by_mi_render_and_integrator_render(mi, plugin, equivalent):
    scene = small_scene(mi, {"type": plugin})
    message = f'integrator "{plugin}" cannot see iso-surfaces .* use "{equivalent}"'
    with pytest.raises(ParameterError, match=message):
        mi.render(scene)
    with pytest.raises(ParameterError, match=message):
        scene.integrator().render(scene, scene.sensors()[0])
    # An integrator passed to mi.render overrides the scene's, and is checked
    with pytest.raises(ParameterError, match=message):
        mi.render(small_scene(mi, {"type": "isodirect"}),
                  integrator=mi.load_dict({"type": plugin}))


def test02_aov_names_isoaov(mi):
    scene = small_scene(mi, {"type": "aov", "aovs": "dd:depth"})
    with pytest.raises(ParameterError, match='"aov" cannot see .* use "isoaov"'):
        mi.render(scene)


def test03_allowed(mi):
    """Project integrators render iso-surfaces; Mitsuba's render scenes without them."""
    img = np.array(mi.render(small_scene(mi, {"type": "isodirect"})))
    assert img.max() > 0
    img = np.array(mi.render(small_scene(mi, {"type": "path"}, iso=False)))
    assert img.max() > 0


def test04_isoaov_nested_blind_integrator(mi):
    scene = small_scene(mi, {"type": "isoaov", "aovs": "dd:depth",
                             "rgb": {"type": "path"}})
    with pytest.raises(ParameterError, match="nested integrator cannot see iso-surfaces"):
        mi.render(scene)
    scene = small_scene(mi, {"type": "isoaov", "aovs": "dd:depth",
                             "rgb": {"type": "isopath"}})
    assert np.array(mi.render(scene))[..., :3].max() > 0


@pytest.mark.slow
def test05_cli_exits_2_with_one_line(tmp_path):
    np.save(tmp_path / "ball.npy", ball(12))
    xml = tmp_path / "scene.xml"
    xml.write_text("""<scene version="3.0.0">
    <integrator type="path"/>
    <sensor type="perspective">
        <film type="hdrfilm"><integer name="width" value="8"/>
            <integer name="height" value="8"/></film>
    </sensor>
    <shape type="isosurface"><string name="filename" value="ball.npy"/>
        <float name="iso" value="0.2"/></shape>
</scene>""")
    proc = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", str(xml),
                           "-o", str(tmp_path / "out.exr")], capture_output=True, text=True,
                          cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'integrator "path" cannot see iso-surfaces' in lines[0] \
        and '"isopath"' in lines[0], proc.stderr
    assert not (tmp_path / "out.exr").exists()


def test06_shared_bsdf_not_merged(mi, tmp_path):
    """Mitsuba's loader merges meshes that share a BSDF into one plain mesh: stand-ins
    must not be merged (their iso-surfaces would vanish silently)."""
    shape = lambda x: {"type": "isosurface", "data": mi.TensorXf(ball(12)), "iso": 0.2,
                       "to_world": mi.ScalarTransform4f().translate([x, 0, 0]),
                       "bsdf": {"type": "diffuse"}}
    scene = mi.load_dict({"type": "scene", "a": shape(0), "b": shape(3)})
    assert [type(s).__name__ for s in scene.shapes()] == ["IsoSurfaceStandIn"] * 2
    np.save(tmp_path / "ball.npy", ball(12))
    shapes = "".join(f"""<shape type="isosurface" id="{i}">
        <string name="filename" value="{tmp_path / 'ball.npy'}"/><ref id="m"/>
        <transform name="to_world"><translate x="{3 * k}"/></transform></shape>"""
                     for k, i in enumerate("ab"))
    scene = mi.load_string(f'<scene version="3.0.0"><bsdf type="diffuse" id="m"/>'
                           f'{shapes}</scene>')
    assert sorted(s.id() for s in scene.shapes() if hasattr(s, "isosurface")) == ["a", "b"]


def test07_shapegroup_refused_for_every_integrator(mi):
    group = {"type": "scene",
             "g": {"type": "shapegroup", "head": {"type": "isosurface",
                                                  "data": mi.TensorXf(ball(12)),
                                                  "iso": 0.2}},
             "i": {"type": "instance", "shapegroup": {"type": "ref", "id": "g"}},
             "sensor": {"type": "perspective",
                        "film": {"type": "hdrfilm", "width": 4, "height": 4}}}
    for integrator in ("isodirect", "isopath", "path"):
        scene = mi.load_dict({**group, "integrator": {"type": integrator}})
        with pytest.raises(ParameterError, match="isosurface head is inside a shapegroup "
                                                 "/ instance"):
            mi.render(scene)
    # An iso-surface beside instanced native shapes is fine
    mixed = mi.load_dict({"type": "scene", "integrator": {"type": "isodirect"},
                          "g": {"type": "shapegroup", "s": {"type": "sphere",
                                                            "radius": 0.2}},
                          "i": {"type": "instance", "shapegroup": {"type": "ref", "id": "g"},
                                "to_world": mi.ScalarTransform4f().translate([0, -2, 0])},
                          "ball": {"type": "isosurface", "data": mi.TensorXf(ball(12)),
                                   "iso": 0.2},
                          "sensor": {"type": "perspective",
                                     "film": {"type": "hdrfilm", "width": 4, "height": 4}}})
    assert np.array(mi.render(mixed)).shape == (4, 4, 3)
