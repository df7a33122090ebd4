"""The frames of a sweep, without a cluster: ranges, lists, the output pattern, which
parameter is set live, and the CLI's refusals (sweep and render's Dask options)."""

import subprocess
import sys
from pathlib import Path

import pytest

from isomitsuba.distributed.sweep import iso_is_live, parse_defines, parse_range, plan
from isomitsuba.errors import ParameterError

ROOT = Path(__file__).resolve().parent.parent


def test01_ranges_include_stop():
    assert parse_range("30:60:5") == ["30", "35", "40", "45", "50", "55", "60"]
    assert parse_range("0.1:0.3:0.1") == ["0.1", "0.2", "0.3"]
    assert parse_range("60:30:-15") == ["60", "45", "30"]
    assert parse_range("30:62:5")[-1] == "60"      # stop off the grid: last step below it
    assert parse_range("marmitt") is None and parse_range("0, 0.5, 1") is None
    with pytest.raises(ParameterError, match="step that leads from start to stop"):
        parse_range("30:60:-5")
    with pytest.raises(ParameterError, match="step that leads"):
        parse_range("30:60:0")


def test02_defines_repeat_and_fix():
    d = parse_defines(["iso=30:40:10", "method=marmitt", "method=schwarze", "spp=4",
                       "factors=4,4"])
    assert d == {"iso": ["30", "40"], "method": ["marmitt", "schwarze"], "spp": ["4"],
                 "factors": ["4,4"]}
    with pytest.raises(ParameterError, match="given twice"):
        parse_defines(["iso=30", "iso=30"])
    with pytest.raises(ParameterError, match="key=value"):
        parse_defines(["3d=1"])


def test03_plan_order_and_fields(tmp_path):
    frames = plan(tmp_path / "{method}_{iso}_{sensor}_{angle:.0f}.exr",
                  {"iso": ["30", "40"], "method": ["a", "b"]}, sensors=(0, 1), orbit=2)
    assert len(frames) == 16 and [f.index for f in frames] == list(range(16))
    assert frames[0].path.name == "a_30_0_0.exr" and frames[1].path.name == "a_30_0_180.exr"
    assert frames[2].path.name == "a_30_1_0.exr" and frames[-1].path.name == "b_40_1_180.exr"


def test04_plan_refusals(tmp_path):
    with pytest.raises(ParameterError, match=r"names 1 file\(s\) for 2 frames.*iso"):
        plan(tmp_path / "same.exr", {"iso": ["30", "40"]})
    with pytest.raises(ParameterError, match=r"cannot format.*fields: \{i\}"):
        plan(tmp_path / "{nope}.exr", {"iso": ["30"]})
    with pytest.raises(ParameterError, match=r"\.exr file pattern"):
        plan(tmp_path / "{i}.png", {})
    with pytest.raises(ParameterError, match="--orbit must be in"):
        plan(tmp_path / "{i}.exr", {}, orbit=0)


def test05_iso_live_only_when_it_feeds_every_isosurface(tmp_path):
    assert iso_is_live(ROOT / "scenes" / "brain.xml")
    other = tmp_path / "two.xml"
    other.write_text('<scene version="3.0.0"><default name="iso" value="1"/>'
                     '<shape type="isosurface"><float name="iso" value="$iso"/></shape>'
                     '<shape type="sphere"><float name="radius" value="$iso"/></shape>'
                     '</scene>')
    assert not iso_is_live(other)       # $iso also sizes a sphere: reload per value


@pytest.mark.slow
def test06_cli_refusals(tmp_path):
    def run(*args):
        return subprocess.run([sys.executable, "-m", "isomitsuba.cli", "sweep", *args],
                              cwd=ROOT, capture_output=True, text=True, timeout=60)
    r = run("scenes/brain.xml", "-o", str(tmp_path / "f{i}.exr"), "--cluster", "nowhere")
    assert r.returncode == 2 and r.stderr.startswith("isomitsuba: error: invalid cluster")
    r = run("missing.xml", "-o", str(tmp_path / "f{i}.exr"))
    assert r.returncode == 2 and "scene file not found: missing.xml" in r.stderr
    r = run("scenes/brain.xml", "-o", str(tmp_path / "f{i}.exr"), "-s", "3")
    assert r.returncode == 2 and "sensor index 3 out of range" in r.stderr
    r = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", "scenes/brain.xml",
                        "-o", str(tmp_path / "r.exr"), "--level", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--level / --memory pick a Zarr level for --bricks" in r.stderr
    r = subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", "scenes/brain.xml",
                        "-o", str(tmp_path / "r.exr"), "--cluster", "local:1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--cluster renders with --bricks X,Y,Z" in r.stderr
    assert not list(tmp_path.iterdir())
