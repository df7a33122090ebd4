"""Tests of the viewer's camera, scene document and session (``isomitsuba/viewer/``),
in-process and without a browser (``test_viewer_browser.py`` drives the page).

The session renders the BrainSmall head at 512 x 512, as the viewer does; exports are
rendered back with ``isomitsuba render`` (``cli.main``, in this process).
"""

from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from isomitsuba import cli

ROOT = Path(__file__).resolve().parent.parent
BRAIN = ROOT / "data" / "brainsmall.den"
SCENE = ROOT / "scenes" / "brain.xml"

pytestmark = [pytest.mark.usefixtures("variant"),        # tests/conftest.py
              pytest.mark.skipif(not BRAIN.exists(), reason=f"{BRAIN} missing (make setup)")]


@pytest.fixture(scope="module")
def viewer_modules(variant):
    pytest.importorskip("aiohttp")
    from isomitsuba.viewer import document, server, session
    return document, session, server


def test01_camera_round_trip():
    """An orbit camera built from a look_at matrix gives that matrix back, and orbiting
    a full turn returns to it; the target stays put while orbiting and zooming."""
    from isomitsuba.viewer.camera import OrbitCamera, look_at

    m = look_at([-2.0, -2.8, 0.9], [0, 0.05, -0.1], [0, 0, 1])
    ref = np.array(mi.ScalarTransform4d().look_at(origin=[-2.0, -2.8, 0.9],
                                                  target=[0, 0.05, -0.1], up=[0, 0, 1]).matrix)
    assert np.allclose(m, ref, atol=1e-12)
    cam = OrbitCamera(m, center=[0, 0.05, -0.1])
    assert np.allclose(cam.to_world(), m, atol=1e-9)
    target = cam.target.copy()
    steps = 200
    for _ in range(steps):
        cam.orbit(2 * np.pi / 0.01 / steps, 0)
    assert np.allclose(cam.to_world(), m, atol=1e-9)
    cam.orbit(30, -20)
    cam.zoom(200)
    assert np.allclose(cam.target, target)
    assert np.linalg.norm(cam.origin() - target) == pytest.approx(
        np.linalg.norm(m[:3, 3] - target) * np.exp(0.0015 * 200))
    cam.pan(10, 0)
    assert not np.allclose(cam.target, target)


def test02_document_edits(viewer_modules, tmp_path):
    """Ids are given, relative file names made absolute, edits land in the XML, and the
    last surface cannot be removed."""
    document, _, _ = viewer_modules
    doc = document.SceneDocument.from_file(SCENE)
    xml = doc.to_xml(spp=5)
    assert 'id="view"' in xml and 'id="light_0"' in xml and 'id="surface_0"' in xml
    assert f'value="{BRAIN.resolve()}"' in xml
    assert '<integer name="sample_count" value="5"' in xml
    assert doc.add_surface(60.0) == 1
    doc.set_colour(1, (0.1, 0.2, 0.3))
    assert doc.colour(1) == pytest.approx((0.1, 0.2, 0.3), rel=1e-7)
    assert [doc.get(s, "iso") for s in doc.surfaces()] == ["35", "60.0"]  # $iso resolved
    doc.remove_surface(0)
    with pytest.raises(document.DocumentError, match="last surface"):
        doc.remove_surface(0)
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene version='3.0.0'><sensor type='perspective'/></scene>")
    with pytest.raises(document.DocumentError, match="no <shape type=\"isosurface\">"):
        document.SceneDocument.from_file(bad)


@pytest.fixture(scope="module")
def brain_session(viewer_modules):
    _, session, server = viewer_modules
    s = session.Session(server.load_source(str(BRAIN), iso=40.0), max_spp=4)
    s.warm_up()
    yield s
    s.close()


def _refine(s):
    frames = []
    while not s.idle:
        frames.append(s.render_pass())
    return frames


def test03_interaction_compiles_nothing(brain_session):
    """Orbit, pan, zoom, iso, colour and lights that follow the camera change opaque
    parameters only: no kernel is compiled while interacting (after the warm-up)."""
    s = brain_session
    _refine(s)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    try:
        s.apply({"type": "follow", "value": True})
        for i in range(4):
            s.apply({"type": "camera", "op": ["orbit", "pan", "zoom", "orbit"][i],
                     "dx": 7.0 + i, "dy": -3.0})
            s.render_pass()
        s.apply({"type": "still"})
        s.apply({"type": "iso", "surface": 0, "value": 55.5})
        s.apply({"type": "colour", "surface": 0, "rgb": [0.2, 0.4, 0.8]})
        frames = _refine(s)
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in history if k["type"] == dr.KernelType.JIT]
    assert jit, "no kernel ran at all"
    compiled = [k for k in jit if not k.get("cache_hit")]
    assert not compiled, f"{len(compiled)} of {len(jit)} kernels compiled while interacting"
    assert [f.spp for f in frames] == [1, 2, 3, 4]
    assert frames[-1].mime == "image/png"


def test04_bad_requests_change_nothing(brain_session, viewer_modules):
    """Out-of-range iso, unknown options and surfaces are refused with a message, and the
    session keeps its state."""
    _, session, _ = viewer_modules
    s = brain_session
    before = s.state()
    cases = [({"type": "iso", "surface": 0, "value": 500}, "strictly within"),
             ({"type": "iso", "surface": 0, "value": "abc"}, "must be a number"),
             ({"type": "iso", "surface": 3, "value": 40}, "no surface 3"),
             ({"type": "option", "name": "method", "value": "magic"}, "magic"),
             ({"type": "camera", "op": "spin", "dx": 1, "dy": 1}, "orbit, pan or zoom"),
             ({"type": "colour", "surface": 0, "rgb": [2, 0, 0]}, r"\[0, 1\]"),
             ({"type": "remove_surface", "surface": 0}, "last surface"),
             ({"type": "open", "path": "/nonexistent/volume.den"}, "not found"),
             ({"type": "nonsense"}, "unknown request")]
    for request, message in cases:
        with pytest.raises(session.ViewerError, match=message):
            s.apply(request)
    assert s.state() == before


@pytest.mark.slow
def test05_export_renders_bit_for_bit(brain_session, tmp_path):
    """After orbiting, an iso change, a second surface and a colour, "export scene" gives
    an XML that ``isomitsuba render --passes N`` renders to exactly the viewer's image,
    and "save image" writes that image."""
    s = brain_session
    s.apply({"type": "camera", "op": "orbit", "dx": 40, "dy": 12})
    s.apply({"type": "still"})
    s.apply({"type": "add_surface", "iso": 90.0})
    s.apply({"type": "colour", "surface": 1, "rgb": [0.3, 0.5, 0.9]})
    s.apply({"type": "iso", "surface": 0, "value": 33.0})
    _refine(s)
    xml, n = s.export_scene()
    assert n == 4
    scene = tmp_path / "view.xml"
    scene.write_text(xml)
    exr, png = s.save_image()
    (tmp_path / "viewer.exr").write_bytes(exr)
    assert cli.main(["render", str(scene), "-o", str(tmp_path / "cli.exr"),
                     "--passes", str(n)]) == 0
    ours = np.array(mi.Bitmap(str(tmp_path / "viewer.exr")))
    theirs = np.array(mi.Bitmap(str(tmp_path / "cli.exr")))
    assert ours.shape == (512, 512, 3)
    assert np.array_equal(ours, theirs)
    assert png == (tmp_path / "cli.png").read_bytes()
    # Both surfaces are in view, and the image is not empty
    assert (ours.sum(axis=2) > 0).mean() > 0.1
    s.apply({"type": "remove_surface", "surface": 1})
    assert len(s.state()["surfaces"]) == 1


@pytest.mark.slow
def test06_scene_file_with_two_surfaces(viewer_modules, tmp_path):
    """``isomitsuba view scenes/skin.xml``: both iso-surfaces (glass skin, opaque inside)
    under isopath; the inner one's iso moves, and the export renders the same image.

    Not bit for bit here: skin.xml's film has Mitsuba's default gaussian reconstruction
    filter, whose samples are splatted into neighbouring pixels with atomic adds in an
    order that varies between runs, so two ``isomitsuba render`` runs of it already
    differ in the last bits (~1e-6). Test05 checks the exact match with a box filter."""
    _, session, server = viewer_modules
    s = session.Session(server.load_source(str(ROOT / "scenes" / "skin.xml")), max_spp=2)
    try:
        state = s.state()
        assert [round(v["iso"]) for v in state["surfaces"]] == [30, 60]
        assert state["integrator"] == "isopath"
        assert state["surfaces"][0]["colour"] is None          # a dielectric, not diffuse
        s.apply({"type": "iso", "surface": 1, "value": 75.0})
        s.apply({"type": "camera", "op": "orbit", "dx": -30, "dy": 5})
        s.apply({"type": "still"})
        _refine(s)
        xml, n = s.export_scene()
        (tmp_path / "view.xml").write_text(xml)
        assert cli.main(["render", str(tmp_path / "view.xml"), "-o",
                         str(tmp_path / "cli.exr"), "--passes", str(n)]) == 0
        ours, theirs = s.mean(), np.array(mi.Bitmap(str(tmp_path / "cli.exr")))
        assert ours.shape == theirs.shape == (512, 512, 3)
        assert np.allclose(ours, theirs, rtol=1e-5, atol=1e-6)
        assert (ours.sum(axis=2) > 0.5).mean() > 0.05     # the head, not just the sky
    finally:
        s.close()


VIEWER_RSS = r"""
import json, sys
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
from isomitsuba.viewer import server, session
def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))
s = session.Session(server.load_source(sys.argv[1], iso=100.5), max_spp=1)
print(json.dumps({"file": status("RssFile"), "bins": len(s.stats["histogram"]),
                  "counts": int(sum(s.stats["histogram"])),
                  "suggestions": len(s.stats["suggestions"])}))
s.close()
"""


@pytest.mark.slow
def test07_session_does_not_read_the_file_again(tmp_path):
    """The viewer's histogram and suggestions read the samples the shape holds (the
    grid store's host view), not the memory-mapped file: after a session on a 16 MiB
    .npy the file's pages are not resident in the viewer's process (the shape's upload
    released them; reading volume.data again brought all of them back: +16 MiB)."""
    import json
    import subprocess
    import sys
    from isomitsuba.study.fields import gyroid_ball
    files = {}
    for n in (24, 256):                    # a tiny volume: the same session, no pages
        files[n] = tmp_path / f"g{n}.npy"
        np.save(files[n], gyroid_ball(n, "uint8"))
    got = {}
    for n, path in files.items():
        out = subprocess.run([sys.executable, "-c", VIEWER_RSS, str(path)],
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr
        got[n] = json.loads(out.stdout.strip().splitlines()[-1])
        assert got[n]["counts"] == n ** 3 and got[n]["suggestions"] >= 1
    extra = got[256]["file"] - got[24]["file"]
    assert extra < 4 << 20, extra / 2 ** 20
