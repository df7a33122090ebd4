"""The isoaov integrator: first-hit AOVs over native shapes and several iso-surfaces,
written by the CLI as one multichannel EXR with named channels."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study.fields import ball

REPO = Path(__file__).resolve().parent.parent


def scene_dict(mi, n=24):
    place = lambda c: (mi.ScalarTransform4f().translate(c).scale(0.5).translate(-1)
                       .scale(2 / (n - 1)))
    return {"type": "scene",
            "integrator": {"type": "isoaov", "aovs": "dd:depth,nn:normal,id:iso,cc:cell,"
                                                     "st:steps"},
            "sensor": {"type": "perspective", "fov": 40,
                       "to_world": mi.ScalarTransform4f().look_at(
                           origin=[0, -5, 0], target=[0, 0, 0], up=[0, 0, 1]),
                       "film": {"type": "hdrfilm", "width": 96, "height": 48,
                                "rfilter": {"type": "box"}},
                       "sampler": {"type": "stratified", "sample_count": 1,
                                   "jitter": False}},
            "a": {"type": "isosurface", "data": mi.TensorXf(ball(n)), "iso": 0.2,
                  "to_world": place([-1.1, 0, 0])},
            "b": {"type": "isosurface", "data": mi.TensorXf(ball(n)), "iso": 0.2,
                  "to_world": place([1.1, 0, 0])},
            "c": {"type": "sphere", "center": [0, 0, 0], "radius": 0.3}}


def test01_channels(mi):
    scene = mi.load_dict(scene_dict(mi))
    assert scene.integrator().aov_names() == ["dd.T", "nn.X", "nn.Y", "nn.Z", "id.I",
                                              "cc.C", "st.S"]
    img = np.array(mi.render(scene))
    depth, n, which, cell, steps = img[..., 3], img[..., 4:7], img[..., 7], img[..., 8], \
        img[..., 9]
    # Pixel-centre samples: ids are exact; one ball on each side, the native sphere (0)
    # in the middle
    assert set(np.unique(which)) == {0.0, 1.0, 2.0}
    left, right, mid = which[24, :30], which[24, 66:], which[24, 44:52]
    assert {left.max(), right.max()} == {1.0, 2.0} and (mid == 0).all()
    # The native sphere is hit in the middle (depth ~ 5 - 0.3), the balls at ~ 5 - 0.4
    assert depth[24, 48] == pytest.approx(4.7, abs=0.02)
    hit = which > 0
    assert (depth[hit] > 4.4).all() and (depth[hit] < 5.1).all()
    # Unit normals where something is hit, cells only on iso-surface hits
    lit = depth > 0
    assert np.allclose(np.linalg.norm(n[lit], axis=1), 1, atol=1e-3)
    assert (cell[hit] >= 0).all() and (cell[~hit] == -1).all()
    assert steps.max() > 0


@pytest.mark.slow
def test02_cli_writes_named_channels(mi, tmp_path):
    xml = tmp_path / "aov.xml"
    np.save(tmp_path / "ball.npy", ball(24))
    xml.write_text(f"""<scene version="3.0.0">
        <integrator type="isoaov"><string name="aovs" value="dd:depth,id:iso"/></integrator>
        <sensor type="perspective"><float name="fov" value="40"/>
            <transform name="to_world"><lookat origin="0, -60, 0" target="11.5, 11.5, 11.5"
                up="0, 0, 1"/></transform>
            <film type="hdrfilm"><integer name="width" value="32"/>
                <integer name="height" value="32"/></film></sensor>
        <shape type="isosurface"><string name="filename" value="ball.npy"/>
            <float name="iso" value="0.2"/></shape>
    </scene>""")
    out = tmp_path / "aov.exr"
    proc = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", str(xml),
                           "-o", str(out)], capture_output=True, text=True, cwd=REPO,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    names = [name for name, _ in mi.Bitmap(str(out)).split()]
    assert "dd" in names and "id" in names
    assert (tmp_path / "aov.png").exists()


def test03_validation(mi):
    with pytest.raises(Exception, match=r'Invalid AOV type "colour"'):
        mi.load_dict({"type": "isoaov", "aovs": "c:colour"})
    with pytest.raises(Exception, match=r'"name:type"'):
        mi.load_dict({"type": "isoaov", "aovs": "depth"})
