"""Real-file quirks (issue 14): suggested iso-values that fit the data, NaN as
background (``nan``), surfaces closed at the grid boundary (``cap``), size-1 axes,
``info``'s geometry and one spelling of every reader option."""

from pathlib import Path

import numpy as np
import pytest

from isomitsuba.errors import VolumeDataError
from isomitsuba.isovalues import between_samples, levels, suggest
from isomitsuba.volume import Volume, read_volume

ROOT = Path(__file__).resolve().parent.parent
BRAIN = ROOT / "data" / "brainsmall.den"


# ------------------------------------------------------------------ iso-values
def test01_mask_gets_the_midpoint():
    mask = np.zeros((10, 12, 14), np.uint8)
    mask[3:7, 4:8, 5:9] = 1
    s = suggest(mask.astype(np.float32))
    assert [x.value for x in s] == [0.5]
    assert "levels 0 and 1" in s[0].how


def test02_label_map_gets_every_midpoint():
    labels = np.random.default_rng(1).integers(0, 4, size=(8, 9, 10)) * 10
    s = suggest(labels.astype(np.float32))
    assert [x.value for x in s] == [5.0, 15.0, 25.0]
    assert levels(labels.astype(np.float32)).tolist() == [0, 10, 20, 30]


def test03_8bit_continuous_data_between_levels():
    """0..255 integers with many levels: thresholds midway between adjacent sample
    values (x.5), never next to the lower one (the 0.9961 of a bin edge)."""
    rng = np.random.default_rng(2)
    data = np.concatenate([np.zeros(50000), rng.integers(1, 256, 30000)]).astype(np.float32)
    s = suggest(data.reshape(50, 40, 40))
    for x in s:
        assert x.value % 1 == 0.5, x
    assert between_samples(np.array([0.0, 1.0, 3.0]), 0.9961) == 0.5
    assert between_samples(np.array([0.0, 1.0, 3.0]), 1.0) == 2.0


@pytest.mark.skipif(not BRAIN.exists(), reason="run `make setup` for brainsmall.den")
def test04_brainsmall_otsu_between_levels():
    v = read_volume(BRAIN)
    s = suggest(v.data)
    assert "Otsu" in s[0].how
    assert 20 < s[0].value < 50 and s[0].value % 1 == 0.5   # skin of the 8-bit head


def test05_ct_air_tissue_bone():
    """A synthetic CT in Hounsfield units (air -1000, soft tissue ~40, bone ~700,
    noise): Otsu separates air from the body, three-class Otsu finds bone."""
    rng = np.random.default_rng(3)
    z, y, x = np.mgrid[-1:1:40j, -1:1:40j, -1:1:40j]
    r = np.sqrt(x ** 2 + y ** 2 + z ** 2)
    ct = np.where(r < 0.8, 40.0, -1000.0)
    ct = np.where(r < 0.3, 700.0, ct) + rng.normal(0, 20, r.shape)
    s = {x.how.split(",")[0].split(":")[0]: x.value for x in suggest(ct.astype(np.float32))}
    assert -900 < s["Otsu"] < 0
    found = [x.value for x in suggest(ct.astype(np.float32))]
    assert any(100 < v < 600 for v in found), found


def test05b_label_map_with_many_labels():
    """40 labels in blocks (piecewise constant): midpoints between levels, background
    first; the same values with noise (an integer intensity image) get Otsu."""
    rng = np.random.default_rng(4)
    blocks = rng.permutation(np.arange(216) % 40 + 1).reshape(6, 6, 6)   # every label
    labels = np.pad(np.kron(blocks, np.ones((6, 6, 6))), ((0, 0), (0, 0), (0, 6)))
    s = suggest(labels.astype(np.float32))
    assert s[0].value == 0.5 and "label map: 41 distinct values" in s[0].how
    assert [x.value for x in s] == [k + 0.5 for k in range(40)]
    noisy = np.round(labels + rng.normal(0, 3, labels.shape)).astype(np.float32)
    assert "Otsu" in suggest(noisy)[0].how


TEMPLATES = Path("/usr/share/mricron/templates")


@pytest.mark.skipif(not (TEMPLATES / "aal.nii.gz").exists(),
                    reason="Debian's mricron-data is not installed")
def test05c_mricron_atlas_and_template():
    """Real files (Debian's mricron-data): the AAL atlas is a label map (first
    suggestion 0.5, between background and the first label); the ch2 MRI template is
    an intensity image (Otsu, between 8-bit levels)."""
    atlas = suggest(read_volume(TEMPLATES / "aal.nii.gz").data)
    assert atlas[0].value == 0.5 and "label map" in atlas[0].how
    ch2 = suggest(read_volume(TEMPLATES / "ch2.nii.gz").data)
    assert "Otsu" in ch2[0].how and ch2[0].value % 1 == 0.5


# ------------------------------------------------------------------ nan
def test06_nan_option_fills_and_counts(tmp_path):
    data = np.ones((4, 5, 6), np.float32)
    data[0] = np.nan
    data[1, 1, 1] = -np.inf
    path = tmp_path / "n.npy"
    np.save(path, data)
    with pytest.raises(VolumeDataError, match=r"31 NaN/inf samples .*give the option "
                                              r"nan=VALUE"):
        read_volume(path)
    v = read_volume(path, nan=0)
    assert v.nonfinite == 31 and v.value_range == (0.0, 1.0)
    assert np.count_nonzero(v.data == 0) == 31
    assert v.with_geometry(spacing=2).nonfinite == 31
    with pytest.raises(VolumeDataError, match=r"nan must be a finite"):
        Volume(data, nan=float("inf"))
    assert read_volume(path, nan="min").nan == 1.0          # the only finite value
    from isomitsuba.volume.volume import NonFiniteError
    with pytest.raises(NonFiniteError) as e:
        read_volume(path)
    assert e.value.count == 31 and str(e.value).startswith(str(path))
    assert np.isnan(data[0]).all()          # the caller's array is left alone


def test07_nan_through_the_cli_and_nifti(tmp_path, capsys):
    nib = pytest.importorskip("nibabel")
    from isomitsuba.cli import main
    data = np.zeros((64, 80, 48), np.float32)
    data[20:40, 20:50, 10:30] = 100
    data[:3] = np.nan
    affine = np.diag([-2.0, 2, 2, 1])
    affine[:3, 3] = (32, -40, -16)
    path = tmp_path / "anatomical.nii"
    nib.save(nib.Nifti1Image(data, affine), str(path))
    assert main(["info", str(path)]) == 0           # described, with the count
    assert ("11520 NaN/inf, counted below as the minimum finite sample 0: render with "
            "--nan VALUE (or --nan min)") in capsys.readouterr().out
    assert main(["render", str(path), "-o", "/nonexistent/x.exr"]) == 2
    assert "give the option --nan VALUE" in capsys.readouterr().err
    assert main(["info", str(path), "--nan", "min"]) == 0
    assert "11520 NaN/inf read as 0 (--nan)" in capsys.readouterr().out
    assert main(["info", str(path), "--nan", "0"]) == 0
    out = capsys.readouterr().out
    assert "11520 NaN/inf read as 0 (--nan)" in out
    # The geometry a user needs to place a camera: origin, axes, LAS, bounds
    assert "origin      32, -40, -16" in out
    assert "orientation LAS" in out
    assert "bounds      -94, -40, -16 .. 32, 118, 78" in out
    assert "RAS+ mm" in out
    assert "50         midway between the levels 0 and 100" in out


def test08_cli_errors_spell_cli_flags(tmp_path, capsys):
    nib = pytest.importorskip("nibabel")
    from isomitsuba.cli import main
    path = tmp_path / "four.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 20), np.float32), np.eye(4)), str(path))
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "pass --channel 0..19 to read one" in err and "channel=" not in err
    raw = tmp_path / "scan.raw"
    raw.write_bytes(bytes(120))
    assert main(["info", str(raw)]) == 2
    err = capsys.readouterr().err
    assert "give the options --dims W,H,D and --dtype NAME" in err
    assert main(["info", str(raw), "--dims", "6,5,4", "--dtype", "int8", "--spacing",
                 "1,1,2"]) == 0
    assert "spacing     1, 1, 2" in capsys.readouterr().out
    assert main(["info", str(raw), "--dims", "6,5,4", "--dtype", "int8", "--origin",
                 "1,-2,3"]) == 0
    assert "origin      1, -2, 3" in capsys.readouterr().out
    assert main(["info", str(raw), "--dims", "6,5,4", "--dtype", "int8", "--origin",
                 "5"]) == 2
    assert "--origin must be three numbers X,Y,Z" in capsys.readouterr().err
    assert main(["info", str(raw), "--dims", "6,5", "--dtype", "int8"]) == 2
    assert "isomitsuba: error: --dims must be integers X,Y,Z" in capsys.readouterr().err
    assert main(["info", str(raw), "--dims", "6,5,4", "--dtype", "int8", "--spacing",
                 "1,x"]) == 2
    assert "--spacing must be a number or three numbers X,Y,Z" in capsys.readouterr().err


def test09_scene_parameters_spelled_alike(tmp_path):
    """The shape takes the same names: dims, spacing as a string, nan, cap."""
    from isomitsuba.volume.params import load_volume
    path = tmp_path / "scan.raw"
    np.arange(120, dtype=np.int8).tofile(path)
    v = load_volume({"filename": str(path), "dims": "6x5x4", "dtype": "int8",
                     "spacing": "1,1,2"})
    assert v.shape_xyz == (6, 5, 4) and v.spacing == (1.0, 1.0, 2.0)
    assert load_volume({"data": np.zeros((2, 2, 2)), "origin": "1,2,3"}).origin == (1, 2, 3)
    capped = load_volume({"filename": str(path), "dims": "6,5,4", "dtype": "int8",
                          "cap": "true"})
    assert capped.shape_xyz == (8, 7, 6) and capped.origin == (-1.0, -1.0, -1.0)


# ------------------------------------------------------------------ size-1 axes
@pytest.mark.parametrize("shape", [(1, 4, 5, 6), (4, 5, 6, 1), (1, 1, 4, 5, 6)])
def test10_npy_size1_axes_dropped(tmp_path, shape):
    path = tmp_path / "a.npy"
    np.save(path, np.arange(120, dtype=np.float32).reshape(shape))
    v = read_volume(path)
    assert v.shape_xyz == (6, 5, 4)
    np.testing.assert_array_equal(v.data.ravel(), np.arange(120))


def test11_npy_real_extra_axis_refused(tmp_path):
    path = tmp_path / "a.npy"
    np.save(path, np.zeros((2, 4, 5, 6), np.float32))
    with pytest.raises(VolumeDataError, match=r"expected a 3-D array .*\(2, 4, 5, 6\) "
                                              r"\(size-1 axes beyond 3 are dropped\)"):
        read_volume(path)


# ------------------------------------------------------------------ cap
def test12_capped_geometry():
    v = Volume(np.arange(60, dtype=np.float32).reshape(3, 4, 5), spacing=(1, 2, 3),
               origin=(10, 20, 30))
    c = v.capped()
    assert c.shape_xyz == (7, 6, 5) and c.origin == (9.0, 18.0, 27.0)
    assert c.value_range == v.value_range
    np.testing.assert_array_equal(c.data[1:-1, 1:-1, 1:-1], v.data)
    # A general affine: node (i, j, k) of the old grid keeps its place
    m = np.array([[0, -2.0, 0, 5], [1.0, 0, 0, 6], [0, 0, 3.0, 7], [0, 0, 0, 1]])
    g = Volume(v.data, to_object=m).capped().grid_to_object()
    np.testing.assert_allclose(g @ [1, 1, 1, 1], m @ [0, 0, 0, 1])


@pytest.fixture(scope="module")
def shape_mod(variant):
    """isomitsuba.shape, with the test variant set (tests/conftest.py)."""
    from isomitsuba import shape
    return shape


def _cut_ball():
    """A ball of radius 0.9 (higher inside) on a grid that ends at x = 0.5: the
    surface is cut open by the face x = 0.5."""
    z, y, x = np.mgrid[-1:1:21j, -1:1:21j, -1:0.5:16j]
    return (1.0 - np.sqrt(x ** 2 + y ** 2 + z ** 2)).astype(np.float32), 0.1


@pytest.mark.parametrize("traversal", ["macrocell", "dda", "octree", "nested", "march"])
@pytest.mark.parametrize("method", ["marmitt", "schwarze", "neubauer", "linear",
                                    "midpoint"])
def test13_cap_closes_the_cut_for_every_method_and_traversal(shape_mod, method, traversal):
    """A ray into the cut face: without cap it passes through the opening and hits the
    far inside of the ball (grid x ~ -0.44 from the face's side: the back wall); with
    cap it stops at the new cap, within one cell beyond the old face."""
    import mitsuba as mi
    field, iso = _cut_ball()
    h = 0.1                                          # cell size of the grid
    to_world = mi.ScalarTransform4f().translate([-1, -1, -1]).scale(h)
    ts = {}
    for cap in (False, True):
        s = shape_mod.IsoSurface({"data": mi.TensorXf(field), "iso": iso, "method": method,
                                  "traversal": traversal, "cap": cap,
                                  "to_world": to_world})
        ray = mi.Ray3f(mi.Point3f(3.0, 0.013, -0.021), mi.Vector3f(-1, 0, 0))
        ts[cap] = float(np.array(s.ray_intersect_preliminary(ray).t)[0])
    # Uncapped: the ray enters the opening and meets the ball's far wall near x = -0.9
    # (within a cell: `midpoint` reports the middle of the crossing's segment)
    assert 3.0 + 0.9 - h <= ts[False] <= 3.0 + 0.9 + h, ts
    # Capped: the surface closes between the old face (x = 0.5) and one cell beyond it
    assert 3.0 - 0.5 - h <= ts[True] <= 3.0 - 0.5 + 1e-3, ts
