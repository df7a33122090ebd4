"""Tests of the command line (``python -m isomitsuba.cli``), run as a subprocess from the
repository root, as ``make demo`` runs it.

Renders are 64 x 64 (``-D resx=64 -D resy=64``) to keep the file at a few seconds; the
tests of ``--passes`` and ``-s`` render a 24 x 24 path-traced scene written inline.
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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test03_render_missing_scene(tmp_path):
    missing = tmp_path / "nothere.xml"
    proc = cli("render", missing, "-o", tmp_path / "x.exr")
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"isomitsuba: error: scene file not found: {missing}"


@pytest.mark.slow
@needs_brain
@needs_llvm
def test04_render_unused_parameter(tmp_path):
    proc = cli("render", SCENE, "-o", tmp_path / "x.exr", *SMALL, "-D", "isovalue=40")
    assert proc.returncode == 2
    assert "isovalue" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.slow
def test05_render_bad_define(tmp_path):
    proc = cli("render", SCENE, "-o", tmp_path / "x.exr", "-D", "iso")
    assert proc.returncode == 2
    assert "-D expects key=value" in proc.stderr


@pytest.mark.slow
@needs_brain
def test06_info_brainsmall():
    proc = cli("info", BRAIN)
    assert proc.returncode == 0, proc.stderr
    assert "128 x 128 x 84" in proc.stdout
    assert "min 0, max 202" in proc.stdout
    assert "Otsu" in proc.stdout


@pytest.mark.slow
def test07_info_missing_file(tmp_path):
    proc = cli("info", tmp_path / "nothere.den")
    assert proc.returncode == 2
    assert proc.stderr.startswith("isomitsuba: error:") and "nothere.den" in proc.stderr


def test08_otsu_two_peaks():
    """Otsu's threshold splits two well-separated peaks between them."""
    from isomitsuba.isovalues import otsu, otsu3, valleys
    centres = np.arange(100, dtype=np.float64)
    counts = (np.exp(-0.5 * ((centres - 20) / 3) ** 2) * 1000
              + np.exp(-0.5 * ((centres - 70) / 3) ** 2) * 500).astype(np.int64)
    assert 30 <= otsu(counts, centres) <= 60
    counts3 = counts + (np.exp(-0.5 * ((centres - 45) / 3) ** 2) * 800).astype(np.int64)
    k1, k2 = otsu3(counts3, centres)
    assert 25 <= k1 <= 40 and 50 <= k2 <= 65
    assert any(25 <= v <= 40 for v in valleys(counts3))


@pytest.mark.slow
def test09_sensor_index_out_of_range(tmp_path):
    """-s picks the sensor; an index the scene does not have is a one-line error."""
    proc = cli("render", SCENE, "-o", tmp_path / "b.exr", *SMALL, "-s", "3")
    assert proc.returncode == 2
    assert "sensor index 3 out of range: the scene has 1 sensor(s), 0..0" in proc.stderr


# ------------------------------------------------------------------ passes and sensors
# A small noisy scene for --passes and -s: a diffuse sphere on a floor under a constant
# sky, path traced, with two sensors of different film sizes (no data files needed)
TWO_SENSORS = """<scene version="3.0.0">
    <default name="spp" value="16"/>
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="0, -4, 1" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="24"/>
            <integer name="height" value="24"/><rfilter type="box"/></film>
    </sensor>
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="4, 0, 1" target="0, 0, 0" up="0, 0, 1"/>
        </transform>
        <sampler type="independent"><integer name="sample_count" value="$spp"/></sampler>
        <film type="hdrfilm"><integer name="width" value="16"/>
            <integer name="height" value="12"/><rfilter type="box"/></film>
    </sensor>
    <emitter type="constant"/>
    <shape type="sphere"><bsdf type="diffuse"/></shape>
    <shape type="rectangle"><transform name="to_world"><scale value="3"/><translate z="-1"/>
        </transform><bsdf type="diffuse"/></shape>
</scene>
"""


@pytest.fixture(scope="module")
def two_sensors(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "two.xml"
    path.write_text(TWO_SENSORS)
    return path


@pytest.fixture(scope="module")
def mods(variant):
    import mitsuba as mi
    return mi


def read_exr(mi, path):
    return np.array(mi.Bitmap(str(path)))


def cli_on_tty(*args, timeout=120):
    """Run the CLI with stderr on a pseudo-terminal; return (returncode, stderr text)."""
    import os
    import pty
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "isomitsuba.cli", *map(str, args)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    chunks = []
    while True:                     # until the child closes the terminal (EIO on Linux)
        try:
            data = os.read(master, 4096)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    return proc.wait(timeout=timeout), b"".join(chunks).decode()


def test10_split_samples():
    from isomitsuba.cli import split_samples
    assert split_samples(10, 4) == [3, 3, 2, 2]
    assert split_samples(16, 4) == [4] * 4
    assert split_samples(5, 1) == [5] and split_samples(3, 3) == [1, 1, 1]


@pytest.mark.slow
@needs_llvm
def test11_one_pass_is_the_plain_render(mods, two_sensors, tmp_path):
    """--passes 1 (the default) writes exactly what one mi.render call gives."""
    mi = mods
    proc = cli("render", two_sensors, "-o", tmp_path / "a.exr")
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "rendered 24x24 at 16 spp in" in proc.stdout and "passes" not in proc.stdout
    scene = mi.load_file(str(two_sensors))
    mi.render(scene)
    expected = np.array(scene.sensors()[0].film().bitmap())
    assert np.array_equal(read_exr(mi, tmp_path / "a.exr"), expected)


@pytest.mark.slow
@needs_llvm
def test12_passes_average_within_noise(mods, two_sensors, tmp_path):
    """16 spp in 4 passes of 4 (other seeds) is another 16-spp estimate: as far from a
    2048-spp reference as the single pass is (measured over 8 seed sets: ratio of mean
    absolute errors 0.90..1.10), and no copy of one pass (that would be ~2x as far)."""
    mi = mods
    one = cli("render", two_sensors, "-o", tmp_path / "one.exr", "-s", "all")
    four = cli("render", two_sensors, "-o", tmp_path / "four.exr", "-s", "all",
               "--passes", "4")
    assert one.returncode == 0 and four.returncode == 0, four.stderr
    assert four.stderr == ""                              # not a terminal: quiet
    assert "sensor 1: rendered 16x12 at 16 spp in 4 passes" in four.stdout
    scene = mi.load_file(str(two_sensors))
    for i, shape in ((0, (24, 24, 3)), (1, (12, 16, 3))):
        ref = np.array(mi.render(scene, sensor=i, seed=1000, spp=2048))
        a, b = (read_exr(mi, tmp_path / f"{stem}_{i}.exr") for stem in ("one", "four"))
        assert a.shape == b.shape == shape
        assert not np.array_equal(a, b)
        ratio = np.abs(b - ref).mean() / np.abs(a - ref).mean()
        assert 0.75 < ratio < 1.33, (i, ratio)
        assert np.allclose(b.mean(), ref.mean(), rtol=0.02)


@pytest.mark.slow
@needs_llvm
def test13_uneven_passes_and_progress_on_a_terminal(two_sensors, tmp_path):
    """10 spp in 4 passes takes all 10 samples; on a terminal stderr shows each pass,
    rewritten in place, and the line is blanked at the end."""
    rc, err = cli_on_tty("render", two_sensors, "-o", tmp_path / "t.exr", "--spp", "10",
                         "--passes", "4")
    assert rc == 0, err
    for k in range(1, 5):
        assert f"pass {k}/4  elapsed" in err
    assert "ETA ?" in err and "\r" in err and "\n" not in err.strip()
    assert (tmp_path / "t.exr").is_file()
    proc = cli("render", two_sensors, "-o", tmp_path / "p.exr", "--spp", "10",
               "--passes", "4")
    assert "rendered 24x24 at 10 spp in 4 passes" in proc.stdout and proc.stderr == ""


@pytest.mark.slow
@pytest.mark.parametrize("extra,msg", [
    (["--passes", "0"], "--passes must be at least 1, got 0"),
    (["--passes", "17"], "--passes 17 is more than the 16 samples per pixel of sensor 0"),
    (["--spp", "2", "--passes", "3", "-s", "1"], "the 2 samples per pixel of sensor 1"),
    (["-s", "0,x"], "-s expects a sensor index"),
    (["-s", "1,1"], "-s lists sensor 1 twice"),
    (["-s", "0,2"], "sensor index 2 out of range: the scene has 2 sensor(s), 0..1")])
def test14_bad_passes_and_sensors(two_sensors, tmp_path, extra, msg):
    if extra[:2] != ["--passes", "0"] and not llvm_ok():
        pytest.skip("no libLLVM >= 17 for llvm_ad_rgb")
    proc = cli("render", two_sensors, "-o", tmp_path / "x.exr", *extra)
    assert proc.returncode == 2
    assert proc.stderr.startswith("isomitsuba: error:") and msg in proc.stderr, proc.stderr
    assert proc.stdout == "" and not list(tmp_path.glob("x*"))


def test15_progress_line():
    """The progress line is drawn only on a TTY, rewritten in place, and blanked."""
    import io

    from isomitsuba.progress import Progress, duration

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    for stream, drawn in ((Terminal(), True), (io.StringIO(), False)):
        progress = Progress(2, prefix="x: ", stream=stream)
        progress.start("pass 1/2")
        progress.finish()
        progress.start("pass 2/2")
        progress.finish()
        progress.clear()
        text = stream.getvalue()
        assert progress.eta() == 0
        if not drawn:
            assert text == ""
            continue
        assert text.startswith("\rx: pass 1/2  elapsed 0.0 s  ETA ?")
        assert "\rx: pass 2/2  elapsed" in text and text.endswith("\r")
        assert "\n" not in text
    assert (duration(4.24), duration(75), duration(3725)) == ("4.2 s", "1:15", "1:02:05")
