"""The orbit benchmark (``scripts/bench_views.py`` over :mod:`isomitsuba.study.views`):
the cameras, the per-view ratios and verdicts on made-up times, and the script end to
end at 16^2 (two views, two peers, both ISAs where the CPU has AVX2)."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study import views
from isomitsuba.study.scenes import CAMERA

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench_views.py"


def test01_orbit_keeps_distance_elevation_and_target():
    vs = views.orbit(8)
    assert len(vs) == 9
    assert vs[0]["origin"] == CAMERA["origin"]
    t = np.array(CAMERA["target"])
    r0 = np.hypot(*(np.array(CAMERA["origin"]) - t)[:2])
    az = []
    for v in vs[1:]:
        rel = np.array(v["origin"]) - t
        assert math.isclose(np.hypot(rel[0], rel[1]), r0, rel_tol=1e-6)
        assert v["origin"][2] == CAMERA["origin"][2]
        assert v["target"] == CAMERA["target"]
        az.append(math.degrees(math.atan2(rel[1], rel[0])) % 360)
    # Evenly spaced, 45 degrees apart, none on the README view's azimuth
    steps = np.diff(np.unwrap(np.radians(az)))
    assert np.allclose(np.degrees(steps), 45.0, atol=1e-3)
    rel0 = np.array(CAMERA["origin"]) - t
    az0 = math.degrees(math.atan2(rel0[1], rel0[0])) % 360
    assert min(min(abs(a - az0), 360 - abs(a - az0)) for a in az) > 20


def test02_results_median_and_worst_view():
    vs = views.orbit(2)
    times = {"native": {"isosurface": [[10, 10], [10, 12], [20, 20]],
                        "sdfgrid": [[40, 40], [50, 50], [60, 60]],
                        "mesh": [[12, 12], [10, 10], [10, 10]]}}
    r = views.results(times, vs)["native"]
    s, m = r["sdf_speedup"], r["mesh_ratio"]
    assert s["per_view"] == pytest.approx([4.0, 50 / 11, 3.0])
    assert s["worst"] == pytest.approx(3.0) and s["worst_view"] == 2 and not s["ok"]
    assert s["median"] == pytest.approx(4.0)
    assert m["per_view"] == pytest.approx([10 / 12, 1.1, 2.0])
    assert m["worst_view"] == 2 and not m["ok"]
    good = {"native": {"isosurface": [[10]], "sdfgrid": [[35]], "mesh": [[10]]}}
    g = views.results(good, vs[:1])["native"]
    assert g["sdf_speedup"]["ok"] and g["mesh_ratio"]["ok"]      # the bounds are inclusive


@pytest.mark.slow
def test03_script_end_to_end(tmp_path):
    out = tmp_path / "views.md"
    isas = ["--isa", "native"] + (["--isa", "avx2"] if "avx2" in open("/proc/cpuinfo").read()
                                  else [])
    proc = subprocess.run([sys.executable, str(SCRIPT), "--views", "1", "--runs", "1",
                           "--warmup", "1", "--rounds", "1", "--res", "16",
                           "--peer", "isosurface", "--peer", "mesh", "--out", str(out),
                           *isas], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert "README view (bench_core camera)" in text and "orbit 1" in text
    assert "isosurface / mesh <= 1.0 on every view" in text
    assert "`--isa native`: Embree: the CPU's widest ISA" in text
    if len(isas) > 2:
        assert "AVX2, 8 lanes" in text
        assert "`--isa avx2`: Embree: capped at AVX2" in text     # the whole proxy
