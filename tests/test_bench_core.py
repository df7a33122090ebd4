"""The core benchmark's chain, measure -> results -> report (:mod:`isomitsuba.study.bench`),
and the command lines of ``scripts/bench_core.py`` and ``scripts/ab_frame_time.py``.

The full bench (11 peers at 512^2, a child process per peer and round, fresh processes)
takes minutes; here the results and the report are checked on hand-made measurements
(no Mitsuba), and the whole chain runs in this process at 16^2 on three peers, one
round of renders, no fresh processes.
"""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study import bench
from isomitsuba.study.bench import (ISO_DEFAULT, MESH_NORMALS, PRIMARY_MESH, PRIMARY_SDF,
                                    TARGETS, Accuracy, Change, Measurements, Peer)

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
JIT = dict(kernels=2, compiled=0, from_disk=1, from_memory=1, codegen_ms=0.5,
           backend_ms=1.5, execution_ms=3.0, all_launches=2)
SECTIONS = ["## Peers", "## Frame time (shadows=false)", "## Iso-value change",
            "## Accuracy against the float64 reference", "## Targets",
            "## Raw timed renders"]


def made_up(iso_times, sdf_times, mesh_times, p99=1e-6, dis=3, grazing=3, extra_ms=2.0):
    """Measurements of three peers with the given frame times (ms)."""
    m = Measurements(res=4, iso0=35.0, iso1=36.0, command="bench", info={"nproc": "2"},
                     cache_note="user ~/.drjit", volume_shape=(84, 128, 128), n_rays=16,
                     ref_hits=9, change_count=6)
    for name, kind, times in ((ISO_DEFAULT, "iso", iso_times), (PRIMARY_SDF, "sdf", sdf_times),
                              (PRIMARY_MESH, "mesh", mesh_times)):
        m.peers[name] = Peer(name, kind, True, build_ms=10.0, build_jit=JIT, first_ms=100.0,
                             first_jit=JIT, times=list(times),
                             shadow_times=[2 * t for t in times],
                             extract_ms=50.0 if kind == "mesh" else None)
        m.acc[name] = Accuracy(hits=9, dis=dis, dis_idx=np.arange(dis), cos=np.zeros(dis),
                               grazing=grazing, both=9, med=p99 / 2, rms=p99 / 2, p99=p99,
                               max=2 * p99)
        m.changes[name] = Change(rebuild_ms=0.1, total_ms=10.0, normal_ms=8.0,
                                 extra_ms=extra_ms, jit=JIT)
    return m


def verdicts(r):
    return {t.key: t.ok for t in r.targets}


def test01_results_are_computed_from_the_measurements():
    m = made_up([10.0, 12.0, 30.0], [50.0, 40.0, 45.0], [9.0, 8.0, 7.0])
    r = bench.results(m)
    assert r.median_ms[ISO_DEFAULT] == 12.0 and r.min_ms[ISO_DEFAULT] == 10.0
    assert r.ratio[PRIMARY_SDF] == pytest.approx(45.0 / 12.0)
    assert r.sdf_speedup == pytest.approx(45.0 / 12.0)
    assert r.mesh_ratio == pytest.approx(12.0 / 8.0)
    assert r.shadow_ratio[PRIMARY_MESH] == pytest.approx(16.0 / 24.0)
    v = verdicts(r)
    assert v["sdf_speedup"] is (45.0 / 12.0 >= TARGETS["sdf_speedup"])
    assert v["mesh_ratio"] is (12.0 / 8.0 <= TARGETS["mesh_ratio"])
    assert v["p99_cells"] and v["grazing"] and v["iso_change_ms"]


def test02_verdicts_follow_the_numbers():
    # A slow iso-surface, large errors, a non-grazing disagreement, a slow change
    m = made_up([30.0] * 3, [40.0] * 3, [10.0] * 3, p99=1e-3, dis=3, grazing=1,
                extra_ms=2 * TARGETS["iso_change_ms"])
    v = verdicts(bench.results(m))
    assert not any(v.values()), v
    # A kernel compiled during the changes fails the change target on its own
    m = made_up([10.0] * 3, [40.0] * 3, [10.0] * 3)
    m.changes[ISO_DEFAULT].jit = dict(JIT, compiled=1)
    v = verdicts(bench.results(m))
    assert not v["iso_change_ms"] and v["sdf_speedup"] and v["mesh_ratio"]


def test03_report_structure():
    m = made_up([10.0, 12.0, 30.0], [50.0, 40.0, 45.0], [9.0, 8.0, 7.0])
    m.fresh = {"warm (user ~/.drjit)": [dict(total_s=0.5, interp_s=0.01, import_s=0.2,
                                             load_s=0.1, render_s=0.19, source="dict",
                                             params={"iso": "35"})]}
    r = bench.results(m)
    text = bench.report(m, r)
    at = [text.index(s) for s in SECTIONS]
    assert at == sorted(at), "sections out of order"
    assert "## First frame of a fresh process" in text and "iso=35" in text
    # The frame-time row of the sdfgrid: its median, its ratio, the quotient of the two
    row = next(line for line in text.splitlines() if line.startswith(f"| {PRIMARY_SDF} "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "45.0" and cells[3] == f"{45.0 / 12.0:.2f}"
    # One verdict line per target, in the Targets section
    targets = text.split("## Targets")[1].split("##")[0].strip().splitlines()
    assert len(targets) == len(r.targets) == 6
    assert all(re.match(r"(PASS|FAIL)  ", line) for line in targets)


@pytest.mark.slow
def test04_chain_in_process_at_16px(mi, dr):
    from isomitsuba.data import brainsmall_path
    if not Path(brainsmall_path()).exists():
        pytest.skip("BrainSmall not installed (make setup)")
    lines = []
    names = [ISO_DEFAULT, PRIMARY_SDF, PRIMARY_MESH]
    m = bench.measure(mi, dr, res=16, iso=35.0, runs=2, fresh_runs=0, names=names,
                      progress=lines.append)
    # Measurements: plain data for every peer asked for
    assert list(m.peers) == names and m.n_rays == 256 and 0 < m.ref_hits < 256
    for p in m.peers.values():
        assert len(p.times) == 2 and all(t > 0 for t in p.times)
        assert len(p.shadow_times) == 2 and p.first_ms > 0
        assert isinstance(p.times[0], float)
    assert m.peers[PRIMARY_MESH].extract_ms > 0 and m.mc["faces"] > 0
    assert set(m.changes) == set(names) and m.changes[ISO_DEFAULT].jit["compiled"] == 0
    assert m.acc[ISO_DEFAULT].p99 < 1e-3            # cells, against the float64 reference
    a = m.acc[ISO_DEFAULT]
    assert a.both <= a.hits and a.hits - a.both <= a.dis    # a peer-only hit disagrees
    assert any(line.startswith("first renders") for line in lines)

    # Results from those measurements
    r = bench.results(m)
    med = {n: float(np.median(m.peers[n].times)) for n in names}
    assert r.sdf_speedup == pytest.approx(med[PRIMARY_SDF] / med[ISO_DEFAULT], rel=1e-12)
    assert r.mesh_ratio == pytest.approx(med[ISO_DEFAULT] / med[PRIMARY_MESH], rel=1e-12)
    assert {t.key for t in r.targets} == {"sdf_speedup", "mesh_ratio", "p99_cells", "grazing",
                                         "iso_change_ms"}

    # The report: every section, a row per peer, no progress lines
    text = bench.report(m, r)
    for s in SECTIONS:
        assert s in text
    assert "First frame of a fresh process" not in text          # fresh_runs=0
    for n in names:
        assert f"| {n} " in text
    assert not any(line in text.splitlines() for line in lines if line.strip())
    assert f"({m.res}x{m.res}, 1 spp, iso 35)" in text.splitlines()[0]


def test05_a_peer_set_without_the_iso_surface_is_refused():
    with pytest.raises(ValueError, match="must include"):      # before any Mitsuba call
        bench.measure(None, None, res=4, iso=35.0, runs=1, fresh_runs=0, names=[PRIMARY_SDF])


def run_script(name, *args):
    """``scripts/name args`` in a child process (its CompletedProcess, text)."""
    return subprocess.run([sys.executable, str(SCRIPTS / name), *args], capture_output=True,
                          text=True, timeout=120)


@pytest.mark.slow
def test06_bench_core_command_line():
    proc = run_script("bench_core.py", "--help")
    assert proc.returncode == 0, proc.stderr
    for option in ("--res", "--runs", "--iso", "--out", "--kernel-cache", "--images",
                   "--no-shadows", "--fresh-runs", "--peer"):
        assert option in proc.stdout
    proc = run_script("bench_core.py", "--runs", "3")
    assert proc.returncode == 2 and "--runs must be >= 5" in proc.stderr


@pytest.mark.slow
def test06b_bench_core_end_to_end(tmp_path):
    """The script at 8^2 on three peers: children time the peers, the report goes to stdout
    and --out alike, progress to stderr; the ratio it states is the quotient of the
    medians of the raw times it lists."""
    out = tmp_path / "core.md"
    proc = subprocess.run([sys.executable, str(SCRIPTS / "bench_core.py"), "--res", "8",
                           "--runs", "5", "--fresh-runs", "0", "--no-shadows",
                           "--peer", PRIMARY_SDF, "--peer", PRIMARY_MESH, "--out", str(out)],
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert proc.stdout == text
    assert "building scenes ..." in proc.stderr and "building scenes" not in text
    for s in SECTIONS:
        assert s in text
    raw = {}
    for line in text.split("## Raw timed renders")[1].splitlines():
        for name in (ISO_DEFAULT, PRIMARY_SDF):
            if line.startswith("    " + name):
                raw[name] = [float(x) for x in line[4 + len(name):].split()]
    assert len(raw[ISO_DEFAULT]) == len(raw[PRIMARY_SDF]) == 6      # 2 rounds of ceil(5/2)
    a, b = np.median(raw[PRIMARY_SDF]), np.median(raw[ISO_DEFAULT])
    stated = float(re.search(r"faster than sdfgrid: ([0-9.]+)x", text).group(1))
    rounding = (a / b) * (0.05 / a + 0.05 / b) + 0.005     # raw times have one decimal
    assert abs(stated - a / b) <= rounding, (stated, a / b)


@pytest.mark.slow
def test07_ab_frame_time_command_line():
    proc = run_script("ab_frame_time.py", "--help")
    assert proc.returncode == 0, proc.stderr
    assert "--rev" in proc.stdout and "--rounds" in proc.stdout
    proc = run_script("ab_frame_time.py", "--rev", "HEAD")
    assert proc.returncode == 2 and "give --rev twice" in proc.stderr
    proc = run_script("ab_frame_time.py", "--rev", "HEAD", "--rev", "no-such-rev-x")
    assert proc.returncode != 0 and "no-such-rev-x" in proc.stderr
