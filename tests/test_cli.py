"""Tests of the command line (``python -m isomitsuba.cli``), run as a subprocess from the
repository root, as ``make demo`` runs it.

Renders are 64 x 64 (``-D resx=64 -D resy=64``) to keep the file at a few seconds.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.cell import METHODS
from isomitsuba.preflight import check_llvm

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "brain.xml"
BRAIN = ROOT / "data" / "brainsmall.den"
SMALL = ["-D", "resx=64", "-D", "resy=64"]


def cli(*args, timeout=120):
    """Run ``isomitsuba.cli`` with ``args``; return the completed process."""
    return subprocess.run([sys.executable, "-m", "isomitsuba.cli", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def llvm_ok():
    try:
        check_llvm()
        return True
    except RuntimeError:
        return False


needs_brain = pytest.mark.skipif(not BRAIN.exists(),
                                 reason=f"{BRAIN} missing (run `make setup`)")
needs_llvm = pytest.mark.skipif(not llvm_ok(), reason="no libLLVM >= 17 for llvm_ad_rgb")


@needs_brain
@needs_llvm
def test01_render_writes_exr_and_png(tmp_path):
    out = tmp_path / "sub" / "brain.exr"          # the output folder does not exist yet
    proc = cli("render", SCENE, "-o", out, *SMALL)
    assert proc.returncode == 0, proc.stderr
    png = out.with_suffix(".png")
    assert out.is_file() and png.is_file()
    assert str(out) in proc.stdout and str(png) in proc.stdout
    assert "loaded" in proc.stdout and "rendered 64x64" in proc.stdout

    import matplotlib.image
    image = matplotlib.image.imread(png)
    assert image.shape[:2] == (64, 64)
    lit = image[..., :3].max(axis=-1) > 0.1
    # The head covers a good part of the frame, and the corners are background
    assert 0.1 < lit.mean() < 0.9, lit.mean()
    assert not lit[0, 0] and not lit[-1, -1]


@needs_brain
@needs_llvm
def test02_render_unknown_method(tmp_path):
    proc = cli("render", SCENE, "-o", tmp_path / "x.exr", *SMALL, "-D", "method=bogus")
    assert proc.returncode == 2
    assert proc.stderr.startswith("isomitsuba: error:")
    assert '"bogus"' in proc.stderr
    for name in METHODS:
        assert name in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "x.exr").exists()


def test03_render_missing_scene(tmp_path):
    missing = tmp_path / "nothere.xml"
    proc = cli("render", missing, "-o", tmp_path / "x.exr")
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"isomitsuba: error: scene file not found: {missing}"


@needs_brain
@needs_llvm
def test04_render_unused_parameter(tmp_path):
    proc = cli("render", SCENE, "-o", tmp_path / "x.exr", *SMALL, "-D", "isovalue=40")
    assert proc.returncode == 2
    assert "isovalue" in proc.stderr and "Traceback" not in proc.stderr


def test05_render_bad_define(tmp_path):
    proc = cli("render", SCENE, "-o", tmp_path / "x.exr", "-D", "iso")
    assert proc.returncode == 2
    assert "-D expects key=value" in proc.stderr


@needs_brain
def test06_info_brainsmall():
    proc = cli("info", BRAIN)
    assert proc.returncode == 0, proc.stderr
    assert "128 x 128 x 84" in proc.stdout
    assert "min 0, max 202" in proc.stdout
    assert "Otsu" in proc.stdout


def test07_info_missing_file(tmp_path):
    proc = cli("info", tmp_path / "nothere.den")
    assert proc.returncode == 2
    assert proc.stderr.startswith("isomitsuba: error:") and "nothere.den" in proc.stderr


def test08_otsu_two_peaks():
    """Otsu's threshold splits two well-separated peaks between them."""
    from isomitsuba.cli import otsu, otsu3, valleys
    centres = np.arange(100, dtype=np.float64)
    counts = (np.exp(-0.5 * ((centres - 20) / 3) ** 2) * 1000
              + np.exp(-0.5 * ((centres - 70) / 3) ** 2) * 500).astype(np.int64)
    assert 30 <= otsu(counts, centres) <= 60
    counts3 = counts + (np.exp(-0.5 * ((centres - 45) / 3) ** 2) * 800).astype(np.int64)
    k1, k2 = otsu3(counts3, centres)
    assert 25 <= k1 <= 40 and 50 <= k2 <= 65
    assert any(25 <= v <= 40 for v in valleys(counts3))


def test09_sensor_index_out_of_range(tmp_path):
    """-s picks the sensor; an index the scene does not have is a one-line error."""
    proc = cli("render", SCENE, "-o", tmp_path / "b.exr", *SMALL, "-s", "3")
    assert proc.returncode == 2
    assert "sensor index 3 out of range: the scene has 1 sensor(s), 0..0" in proc.stderr
