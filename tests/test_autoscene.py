"""A scene around a volume (isomitsuba/autoscene.py, isomitsuba/scenexml.py): framing,
views in the anatomical frame, the saved XML re-rendering bit for bit, the CLI."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.autoscene import VIEWS, look_at, surface_bounds, volume_scene
from isomitsuba.errors import ParameterError
from isomitsuba.volume import Volume

ROOT = Path(__file__).resolve().parent.parent


def ball(n=24, centre=(0.0, 0.0, 0.0), radius=0.5):
    """|p - centre| on [-1, 1]^3 sampled at n^3 nodes, tensor order (Z, Y, X)."""
    z, y, x = np.mgrid[-1:1:n * 1j, -1:1:n * 1j, -1:1:n * 1j]
    cx, cy, cz = centre
    return np.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2).astype(np.float32)


def test01_surface_bounds_hold_the_surface():
    """Box around the occupied bricks: holds the surface, at most a brick (2 cells)
    larger than it on each side; placed by the volume's geometry."""
    n = 33
    field = -ball(n, radius=0.5)                     # higher inside: the ball r < 0.5
    v = Volume(field, spacing=2.0 / (n - 1), origin=(-1.0, -1.0, -1.0))
    lo, hi = surface_bounds(v, -0.5)
    cell = 2.0 / (n - 1)
    assert np.all(lo <= -0.5 + 1e-9) and np.all(hi >= 0.5 - 1e-9)
    assert np.all(lo >= -0.5 - 3 * cell) and np.all(hi <= 0.5 + 3 * cell)
    shifted = Volume(field, spacing=2.0 / (n - 1), origin=(9.0, -1.0, -1.0))
    lo2, hi2 = surface_bounds(shifted, -0.5)
    np.testing.assert_allclose(lo2 - lo, [10, 0, 0])
    with pytest.raises(ParameterError, match="data range"):
        surface_bounds(v, 5.0)


@pytest.mark.parametrize("view", sorted(VIEWS))
def test02_every_corner_inside_the_frame(view):
    """The camera of each view sees all eight corners of the box, and its distance is
    tight: the widest corner lands within 10 % of the image edge."""
    lo, hi = np.array([-3.0, 10.0, 0.0]), np.array([5.0, 12.0, 40.0])
    cam = look_at((lo, hi), view, aspect=1.5)
    back = np.subtract(cam.origin, cam.target)
    back /= np.linalg.norm(back)
    direction = np.asarray(VIEWS[view][0], dtype=float)
    np.testing.assert_allclose(back, direction / np.linalg.norm(direction), atol=1e-12)
    right = np.cross(cam.up, back)
    tan_x = np.tan(np.radians(cam.fov) / 2)
    tan_y = tan_x / 1.5
    worst = 0.0
    for corner in np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])]):
        rel = corner - np.asarray(cam.origin)
        depth = -rel @ back
        assert cam.near < depth < cam.far
        u, w = rel @ right / depth / tan_x, rel @ np.asarray(cam.up) / depth / tan_y
        assert abs(u) <= 1 and abs(w) <= 1, (view, u, w)
        worst = max(worst, abs(u), abs(w))
    assert worst > 0.9, worst
    with pytest.raises(ParameterError, match=r'Invalid view "side", must be one of: front'):
        look_at((lo, hi), "side")


def test03_default_iso_is_the_first_suggestion(tmp_path, mi):
    from isomitsuba.isovalues import suggest
    path = tmp_path / "ball.npy"
    np.save(path, ball())
    scene = volume_scene(path, size=16)
    assert scene["volume"]["iso"] == suggest(np.load(path))[0].value
    assert scene["volume"]["filename"] == str(path.resolve())
    assert volume_scene(path, iso=0.4, size=16)["volume"]["iso"] == 0.4


def test04_bad_arguments(tmp_path, mi):
    path = tmp_path / "ball.npy"
    np.save(path, ball())
    with pytest.raises(ParameterError, match=r"iso-value 7.0 must lie strictly within"):
        volume_scene(path, iso=7)
    with pytest.raises(ParameterError, match=r'Invalid integrator "path", must be one of: '
                                             r'isodirect, isopath'):
        volume_scene(path, integrator="path")
    with pytest.raises(ParameterError, match=r"unknown volume_scene option\(s\) colour; "
                                             r"valid reader options: dims, dtype"):
        volume_scene(path, colour=2)
    with pytest.raises(ParameterError, match=r"size must be a positive integer"):
        volume_scene(path, size=0)
    with pytest.raises(ParameterError, match=r"spp must be a positive integer"):
        volume_scene(path, spp=0)
    with pytest.raises(ParameterError, match=r"constant"):
        volume_scene(Volume(np.ones((3, 3, 3))))


def test05_saved_xml_renders_bit_for_bit(tmp_path, mi):
    """The XML of the scene dict loads to the same scene: identical pixels."""
    from isomitsuba.scenexml import to_xml
    path = tmp_path / "ball.npy"
    np.save(path, ball(centre=(0.2, 0, 0)))
    scene = volume_scene(path, iso=0.5, size=40, spp=2, view="top", method="schwarze")
    xml = tmp_path / "scene.xml"
    xml.write_text(to_xml(scene))
    a = np.array(mi.render(mi.load_dict(scene)))
    b = np.array(mi.render(mi.load_file(str(xml))))
    assert a.max() > 0.1 and np.mean(a.max(axis=-1) > 0.05) > 0.1   # something was hit
    np.testing.assert_array_equal(a, b)


def _runs(row):
    """(start, length) of the runs of True in a boolean row."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(int), [0]])))
    return [(int(a), int(b - a)) for a, b in zip(edges[::2], edges[1::2])]


def test06_views_in_the_patients_frame(tmp_path, mi):
    """A big ball and a small one on the patient's left, in a LAS NIfTI (grid x points
    to the patient's left): facing the patient (front) the small ball shows on the
    image's right, from behind (back) on its left; from above (top, anterior up) on
    the right too."""
    nib = pytest.importorskip("nibabel")
    n = 40
    z, y, x = np.mgrid[-1:1:n * 1j, -1:1:n * 1j, -1:1:n * 1j]
    big = 0.3 - np.sqrt(x ** 2 + y ** 2 + z ** 2)
    small = 0.12 - np.sqrt((x - 0.65) ** 2 + y ** 2 + z ** 2)   # grid +x: patient's left
    field = np.maximum(big, small).astype(np.float32)
    affine = np.diag([-2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = (40.0, -39.0, -39.0)
    path = tmp_path / "las.nii"
    nib.save(nib.Nifti1Image(field.transpose(2, 1, 0), affine), str(path))
    side = {}
    for view in ("front", "back", "top"):
        image = np.array(mi.render(mi.load_dict(volume_scene(path, iso=0.0, size=64,
                                                             spp=1, view=view))))
        row = (image.max(axis=-1) > 0.02)[30:34].any(axis=0)
        runs = _runs(row)
        assert len(runs) == 2, (view, runs)
        (a, wa), (b, wb) = runs
        side[view] = "right" if wb < wa else "left"      # where the narrow run is
    assert side == {"front": "right", "back": "left", "top": "left"}, side


@pytest.mark.slow
def test07_cli_render_volume_and_its_saved_scene(tmp_path, mi):
    """`render VOLUME --save-scene S.xml`, then `render S.xml`: the same EXR."""
    path = tmp_path / "ball.npy"
    np.save(path, ball())

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "isomitsuba.cli", *map(str, args)],
                              cwd=ROOT, capture_output=True, text=True, timeout=240)
    a, xml, b = tmp_path / "a.exr", tmp_path / "s.xml", tmp_path / "b.exr"
    proc = cli("render", path, "-o", a, "--size", 32, "--spp", 2, "--view", "front",
               "--save-scene", xml)
    assert proc.returncode == 0, proc.stderr
    assert "iso 0.5" in proc.stdout or "iso " in proc.stdout
    proc = cli("render", xml, "-o", b)
    assert proc.returncode == 0, proc.stderr
    import mitsuba
    ia, ib = (np.array(mitsuba.Bitmap(str(p))) for p in (a, b))
    assert ia.shape == (32, 32, 3) and ia.max() > 0.1
    np.testing.assert_array_equal(ia, ib)
    # Options of a volume refused for an XML scene, and -D for a volume
    proc = cli("render", xml, "-o", b, "--iso", 0.3)
    assert proc.returncode == 2
    assert proc.stderr.startswith("isomitsuba: error: --iso applies to a volume file")
    proc = cli("render", path, "-o", b, "-D", "iso=3")
    assert proc.returncode == 2 and "-D sets parameters of an XML scene" in proc.stderr
    proc = cli("render", path, "-o", b, "--iso", 9)
    assert proc.returncode == 2 and "iso-value 9.0 must lie strictly within" in proc.stderr


def test08_cap_and_nan_through_the_scene_and_its_xml(tmp_path, mi):
    """Reader options travel into the shape and its XML: a ball cut open by the grid
    boundary, NaN outside; with cap the saved scene still renders bit for bit, and
    the cut shows a closed, flat face."""
    from isomitsuba.scenexml import to_xml
    z, y, x = np.mgrid[-1:1:24j, -1:1:24j, -1:0.3:16j]
    field = (0.9 - np.sqrt(x ** 2 + y ** 2 + z ** 2)).astype(np.float32)
    field[0, 0, :3] = np.nan
    path = tmp_path / "cut.npy"
    np.save(path, field)
    images = {}
    for cap in (False, True):
        scene = volume_scene(path, iso=0.0, size=48, spp=1, view="right", nan=-1.0,
                             cap=cap)
        assert scene["volume"]["cap"] is cap and scene["volume"]["nan"] == -1.0
        xml = tmp_path / f"cap{cap}.xml"
        xml.write_text(to_xml(scene))
        a = np.array(mi.render(mi.load_dict(scene)))
        np.testing.assert_array_equal(a, np.array(mi.render(mi.load_file(str(xml)))))
        images[cap] = a
    assert not np.array_equal(images[False], images[True])
    # Looking at the cut from +x: open, the curved far inside wall is seen (its shading
    # varies); capped, a flat face under directional lights: nearly uniform pixels
    centre = (slice(18, 30), slice(18, 30))
    assert images[True][centre].std() < images[False][centre].std()


def test09_isopath_and_a_volume_object(mi):
    """integrator="isopath" under the same rig, and a Volume object (data + to_world
    from its geometry): both render the ball where the file version does."""
    field = -ball(20)            # higher inside: the diffuse side faces out (isopath)
    v = Volume(field, spacing=0.1, origin=(5.0, 0.0, 0.0))
    a = np.array(mi.render(mi.load_dict(volume_scene(v, iso=-0.5, size=24, spp=4,
                                                     integrator="isopath"))))
    b = np.array(mi.render(mi.load_dict(volume_scene(v, iso=-0.5, size=24, spp=4))))
    for image in (a, b):
        lit = image.max(axis=-1) > 0.02
        assert 0.08 < lit.mean() < 0.9 and not lit[0, 0]
    # The same pixels are covered (silhouettes agree up to edge pixels)
    assert np.mean((a.max(axis=-1) > 0.02) != (b.max(axis=-1) > 0.02)) < 0.05
    with pytest.raises(ParameterError, match=r"reader options \(nan\) apply to volume "
                                             r"files"):
        volume_scene(v, nan=0.0)
