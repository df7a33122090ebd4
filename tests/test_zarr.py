"""Zarr and OME-Zarr stores through the reader registry: geometry from the multiscales
metadata, pyramid levels by index or memory budget, lazy opening, and refusals."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

zarr = pytest.importorskip("zarr")
ome_writer = pytest.importorskip("ome_zarr.writer")

from isomitsuba.errors import VolumeDataError, VolumeFormatError  # noqa: E402
from isomitsuba.volume import format_of, read_volume  # noqa: E402
from isomitsuba.volume.omezarr import open_zarr  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _field(shape=(20, 24, 28)):
    """A (Z, Y, X) ramp whose value tells its indices: 10000 z + 100 y + x."""
    z, y, x = np.indices(shape)
    return (10000 * z + 100 * y + x).astype(np.float32)


@pytest.fixture
def ome(tmp_path):
    """An OME-Zarr image written by ome-zarr itself: 3 levels, anisotropic voxels."""
    path = tmp_path / "ramp.ome.zarr"
    group = zarr.open_group(str(path), mode="w")
    ome_writer.write_image(_field(), group=group, axes="zyx", scale_factors=(2, 4),
                           scale={"z": 2.5, "y": 0.5, "x": 0.25})
    return path


def test01_plain_array(tmp_path):
    path = tmp_path / "a.zarr"
    zarr.create_array(str(path), shape=(20, 24, 28), chunks=(8, 8, 8), dtype="u2")[:] = \
        (_field() % 60000).astype(np.uint16)
    assert format_of(path).name == "Zarr"
    v = read_volume(path)
    assert v.shape_xyz == (28, 24, 20) and v.spacing == (1.0, 1.0, 1.0)
    assert np.array_equal(v.data, _field() % 60000)
    v = read_volume(path, spacing=(1, 2, 3))
    assert v.spacing == (1.0, 2.0, 3.0)


def test02_store_without_extension_is_recognised(tmp_path):
    path = tmp_path / "noext"
    zarr.create_array(str(path), shape=(4, 4, 4), dtype="f4")[:] = 1
    assert format_of(path).name == "Zarr"
    empty = tmp_path / "dicoms"
    empty.mkdir()
    assert format_of(empty).name == "DICOM"


def test03_ome_geometry_and_levels(ome):
    v = read_volume(ome)
    assert v.shape_xyz == (28, 24, 20)
    assert v.spacing == (0.25, 0.5, 2.5)                # OME scale z, y, x -> X, Y, Z
    assert np.array_equal(v.data, _field())
    src = open_zarr(ome)
    assert len(src.levels) == 3
    one = read_volume(ome, level=1)
    assert one.shape_xyz == (14, 12, 20)                 # ome-zarr keeps z
    assert one.spacing == pytest.approx((0.5, 1.0, 2.5))
    assert one.origin == pytest.approx(src.levels[1].origin)
    assert np.array_equal(one.data, zarr.open_group(str(ome), mode="r")[src.levels[1].path][:])


def test04_memory_budget_picks_the_finest_level_that_fits(ome):
    full = 20 * 24 * 28 * 4
    assert open_zarr(ome, memory=full).level == 0
    assert open_zarr(ome, memory=full - 1).level == 1
    assert open_zarr(ome, memory=20 * 6 * 7 * 4).level == 2
    with pytest.raises(VolumeFormatError, match=r"no level fits in 100 bytes.*0: 28x24x20"):
        open_zarr(ome, memory=100)
    with pytest.raises(VolumeFormatError, match=r"level 3 out of range: the store has "
                                                r"levels 0\.\.2"):
        read_volume(ome, level=3)


def test05_lazy(ome):
    import dask.array as da
    src = open_zarr(ome)
    assert isinstance(src.array, da.Array) and src.array.shape == (20, 24, 28)
    assert len(src.array.__dask_graph__()) >= 1          # a graph, nothing read yet


def test06_wrong_dimensions_refused(tmp_path):
    flat = tmp_path / "flat.zarr"
    zarr.create_array(str(flat), shape=(4, 5, 6, 7), dtype="f4")
    with pytest.raises(VolumeDataError, match=r"expected a 3-D array in \(Z, Y, X\) order, "
                                              r"found 4-D with shape \(4, 5, 6, 7\)"):
        read_volume(flat)
    # OME-Zarr with two channels: which one is not ours to guess
    two = tmp_path / "two.ome.zarr"
    group = zarr.open_group(str(two), mode="w")
    ome_writer.write_image(np.zeros((2, 8, 8, 8), np.float32), group=group, axes="czyx",
                           scale_factors=())
    with pytest.raises(VolumeDataError, match=r"axis 'c' has 2 entries"):
        read_volume(two)
    # One channel is left out
    one = tmp_path / "one.ome.zarr"
    group = zarr.open_group(str(one), mode="w")
    ome_writer.write_image(_field((8, 8, 8))[None], group=group, axes="czyx",
                           scale_factors=())
    assert read_volume(one).shape_xyz == (8, 8, 8)


def test07_group_without_multiscales(tmp_path):
    path = tmp_path / "g.zarr"
    group = zarr.open_group(str(path), mode="w")
    group.create_array("vol", shape=(4, 4, 4), dtype="f4")
    with pytest.raises(VolumeFormatError, match=r"without OME-Zarr multiscales.*g\.zarr/vol"):
        read_volume(path)
    with pytest.raises(VolumeFormatError, match=r"do not apply to Zarr"):
        read_volume(path, channel=1)


@pytest.mark.slow
def test08_info_cli(ome):
    r = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "info", str(ome)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "28 x 24 x 20 nodes" in r.stdout and "spacing     0.25, 0.5, 2.5" in r.stdout


@pytest.mark.slow
def test09_info_level_and_memory(ome):
    def info(*args):
        return subprocess.run([sys.executable, "-m", "isomitsuba.cli", "info", str(ome),
                               *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    r = info("--level", "1")
    assert r.returncode == 0, r.stderr
    assert "14 x 12 x 20 nodes" in r.stdout and "spacing     0.5, 1, 2.5" in r.stdout
    r = info("--memory", f"{20 * 24 * 28 * 4 - 1}")
    assert r.returncode == 0 and "14 x 12 x 20 nodes" in r.stdout
    r = info("--level", "7")
    assert r.returncode == 2 and r.stderr.startswith("isomitsuba: error: ") \
        and "level 7 out of range: the store has levels 0..2" in r.stderr
    r = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "info", "brainsmall.den",
                        "--level", "1"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "level do not apply to VolPack .den files" in r.stderr
