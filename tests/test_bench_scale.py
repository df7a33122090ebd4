"""The scale benchmark's chain (scripts/bench_scale.py over isomitsuba.study.scale):
data sets and their placement, the cached volumes, the memory estimates and the skip
decision, the watchdog, the report and the plot on made-up records, and the whole chain
at a tiny size (every peer in its own process, the plot written, a resumed run that
keeps what was measured and skips for memory what would not fit)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study import scale
from isomitsuba.study.scale import GIB, Record
from isomitsuba.study.scenes import BRAIN_TO_WORLD

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench_scale.py"


def world(m, xyz):
    return (np.asarray(m) @ np.append(np.asarray(xyz, dtype=float), 1.0))[:3]


def measured(peer, n, dtype="uint16", data="gyroid", peak=None, before=0.1 * GIB, **times):
    """A record of an ``ok`` case with made-up times."""
    ds = scale.dataset(data, n, dtype, "/nonexistent")
    t = dict(load_s=0.5, first_s=0.3, frame_s=0.05, frames_s=[0.05], rebuild_s=0.01,
             after_s=0.06, change_compiled=0, peak_rss=int(peak), rss_before=int(before),
             coverage=0.5)
    t.update(times)
    return Record(data, n, dtype, peer, ds.shape, ds.count, ds.itemsize, times=t,
                  estimate=int(peak))


# ------------------------------------------------------------------ Data sets ----------

def test01_placement():
    """The gyroid's ball spans [-1, 1]^3 at every N; the resampled brain's corner nodes
    land where BrainSmall's corner nodes land (its placement for every N)."""
    for n in (16, 128, 512):
        g = scale.dataset("gyroid", n, "uint8", "/c")
        assert np.allclose(world(g.to_world, [0, 0, 0]), [-1, -1, -1])
        assert np.allclose(world(g.to_world, [n - 1] * 3), [1, 1, 1])
        b = scale.dataset("brain4x", n, "float32", "/c")
        nz, ny, nx = b.shape
        assert (nx, ny) == (n, n) and nz == round(84 * n / 128)
        assert np.allclose(world(b.to_world, [nx - 1, ny - 1, nz - 1]),
                           world(BRAIN_TO_WORLD, [127, 127, 83]))
        assert np.allclose(world(b.to_world, [0, 0, 0]), world(BRAIN_TO_WORLD, [0, 0, 0]))
    assert scale.dataset("brain4x", 512, "uint8", "/c").shape == (336, 512, 512)
    b16 = scale.dataset("brain4x", 64, "uint16", "/c")
    assert (b16.iso, b16.iso2) == (40.5 * 257, 60.5 * 257)
    with pytest.raises(ValueError, match="unknown data set"):
        scale.dataset("noise", 64, "uint8", "/c")
    with pytest.raises(ValueError, match="unknown sample type"):
        scale.dataset("gyroid", 64, "float64", "/c")


def test02_brain_volumes(tmp_path, brain):
    """At N = 128 the cubic B-spline interpolates BrainSmall at its own nodes: the uint8
    volume is BrainSmall itself; uint16 is the float32 volume x 257, rounded; the three
    types are written by one materialise, a second one finds the cached files and writes
    nothing; no partial file is left."""
    vols = {}
    first = scale.dataset("brain4x", 128, "uint16", tmp_path)
    assert scale.pending_bytes(first) == 128 * 128 * 84 * (1 + 2 + 4)
    assert scale.materialise(first) > 0                 # one resampling, three types
    for dtype in scale.DTYPES:
        ds = scale.dataset("brain4x", 128, dtype, tmp_path)
        assert scale.pending_bytes(ds) == 0
        vols[dtype] = np.load(ds.path)
        assert vols[dtype].dtype == np.dtype(dtype) and vols[dtype].shape == ds.shape
        mtime = Path(ds.path).stat().st_mtime_ns
        assert scale.materialise(ds) == 0.0 and Path(ds.path).stat().st_mtime_ns == mtime
    original = np.asarray(brain)
    assert np.array_equal(vols["uint8"], original)
    assert np.max(np.abs(vols["float32"] - original)) < 1e-3
    assert np.array_equal(vols["uint16"], np.round(vols["float32"] * 257).astype(np.uint16))
    assert not list((tmp_path / "data").glob("*.part"))


def test03_brain_upsampled_keeps_the_nodes(tmp_path, brain):
    """N = 255 puts BrainSmall's 127 x 127 x 83 cells on 254 x 254 x 166: every second
    node is an original node (the interpolating spline gives its value back), the
    others are interpolated within 0 .. 255."""
    ds = scale.dataset("brain4x", 255, "float32", tmp_path)
    scale.materialise(ds)
    v = np.load(ds.path)
    assert v.shape == (167, 255, 255)
    assert 0.0 <= v.min() and v.max() <= 255.0
    assert np.max(np.abs(v[::2, ::2, ::2] - np.asarray(brain, dtype=np.float32))) < 1e-3
    # in between: not a copy of a neighbour
    assert np.mean(v[1::2, 1::2, 1::2] != v[:-1:2, :-1:2, :-1:2]) > 0.3


def test04_gyroid_into_memmap(tmp_path):
    """gyroid_ball(out=...) fills a memory-mapped array with the same samples."""
    from isomitsuba.study.fields import gyroid_ball
    out = np.lib.format.open_memmap(tmp_path / "g.npy", mode="w+", dtype="uint16",
                                    shape=(40, 40, 40))
    gyroid_ball(40, "uint16", out=out)
    out.flush()
    assert np.array_equal(np.load(tmp_path / "g.npy"), gyroid_ball(40, "uint16"))
    with pytest.raises(ValueError, match="expected"):
        gyroid_ball(41, "uint16", out=out)


# ------------------------------------------------------------------ Memory -------------

def test05_estimates():
    """isosurface: the model (1.25 x samples + acceleration) or the measured line,
    whichever is larger; sdfgrid: the line through 128^3 and 256^3 in samples of the
    padded cube; mesh: samples, their float32 copy and the line in faces."""
    ds512 = scale.dataset("gyroid", 512, "uint16", "/c")
    per_sample = 1.25 * 2 + scale.ACCELERATION_PEAK_BYTES_PER_SAMPLE
    est, how = scale.estimate("isosurface", ds512, [])
    assert est == int(scale.DEFAULT_BASE + scale.ISO_OVERHEAD + ds512.count * per_sample)
    assert "B/sample" in how
    # measured: 0.05 GiB fixed + 3 B/sample beyond 0.1 GiB: the model (5 B/sample) wins
    c256 = 256 ** 3
    iso = [measured("isosurface", n, peak=0.15 * GIB + 3 * n ** 3) for n in (128, 256)]
    est, how = scale.estimate("isosurface", ds512, iso)
    assert est == int(0.1 * GIB + scale.ISO_OVERHEAD + per_sample * ds512.count)
    assert "B/sample" in how
    # ... 10 B/sample measured: the line wins
    iso = [measured("isosurface", n, peak=0.15 * GIB + 10 * n ** 3) for n in (128, 256)]
    est, how = scale.estimate("isosurface", ds512, iso)
    assert est == pytest.approx(0.15 * GIB + 10 * ds512.count, rel=1e-9)
    assert "extrapolated from 2" in how

    # sdfgrid measured at 128^3 and 256^3: 0.1 GiB + 40 B/sample, 0.2 GiB before the load
    c128 = 128 ** 3
    recs = [measured("sdfgrid", n, peak=0.3 * GIB + 40 * n ** 3, before=0.2 * GIB)
            for n in (128, 256)]
    est, how = scale.estimate("sdfgrid", ds512, recs)
    assert est == pytest.approx(0.3 * GIB + 40 * ds512.count, rel=1e-9)
    assert "extrapolated from 2" in how
    # under the floor, the floor extends the line beyond the largest
    flat = [measured("sdfgrid", n, peak=0.3 * GIB + 1 * n ** 3, before=0.2 * GIB)
            for n in (128, 256)]
    est, _ = scale.estimate("sdfgrid", ds512, flat)
    assert est == pytest.approx(0.3 * GIB + c256 + (scale.SDF_MIN_SLOPE + 2) * (ds512.count - c256),
                                rel=1e-9)
    # the brain's grid is padded to a cube: 512 x 512 x 336 counts 512^3
    brain = scale.dataset("brain4x", 512, "uint16", "/c")
    est_b, _ = scale.estimate("sdfgrid", brain, recs)
    assert est_b == pytest.approx(0.3 * GIB + 40 * 512 ** 3, rel=1e-9)
    # another sample type's records do not count (but their RSS before the load does)
    est_u8, how_u8 = scale.estimate("sdfgrid", scale.dataset("gyroid", 512, "uint8", "/c"), recs)
    assert "none measured" in how_u8
    assert est_u8 == int(0.2 * GIB + (scale.SDF_BYTES_PER_SAMPLE + 1) * ds512.count)

    # mesh: 1e6 and 4e6 faces took 0.2 and 0.8 GiB beyond the volume and its copy
    mesh = [measured("mesh", 128, peak=0.1 * GIB + c128 * 6 + 0.2 * GIB, faces=1_000_000),
            measured("mesh", 256, peak=0.1 * GIB + c256 * 6 + 0.8 * GIB, faces=4_000_000)]
    est, how = scale.estimate("mesh", ds512, mesh, faces=16_000_000)
    assert est == pytest.approx(0.1 * GIB + ds512.count * 6 + 3.2 * GIB, rel=1e-6)
    assert "16000000 faces" in how and "extrapolated from 2" in how
    est, how = scale.estimate("mesh", ds512, [], faces=1000)
    assert est == int(scale.DEFAULT_BASE + ds512.count * 6 + scale.MESH_BYTES_PER_FACE * 1000)
    with pytest.raises(ValueError, match="unknown peer"):
        scale.estimate("octree", ds512, [])


def test05b_extrapolate():
    """Within the measured sizes, the next larger measured value (never below a smaller
    one); beyond them, the line through the two largest, at least the floor's slope."""
    pts = [(1.0, 10.0), (2.0, 30.0), (3.0, 35.0)]
    f = scale._extrapolate
    assert f([], 5.0, 1.0) is None
    assert f(pts, 0.5, 1.0) == 10.0 and f(pts, 1.5, 1.0) == 30.0 and f(pts, 3.0, 1.0) == 35.0
    assert f(pts, 5.0, 1.0) == 35.0 + 5.0 * 2          # slope of the last two: 5
    assert f(pts, 5.0, 8.0) == 35.0 + 8.0 * 2          # the floor
    assert f([(2.0, 4.0)], 4.0, 3.0) == 10.0
    assert f([(2.0, 4.0)], 4.0, 3.0, 5.0) == 14.0      # one point: its own slope
    assert f(pts, 5.0, 1.0, 50.0) == 35.0 + 5.0 * 2    # ... not with two
    assert f([(1.0, 50.0), (2.0, 20.0)], 1.5, 0.0) == 50.0   # noise: never below the smaller


def test06_allowance_and_skip(monkeypatch):
    """The allowance is a fraction of --memory, else of $ISOMITSUBA_MEMORY."""
    assert scale.allowance(0.5, 8 * GIB) == (8 * GIB, 4 * GIB)
    monkeypatch.setenv("ISOMITSUBA_MEMORY", str(2 * GIB))
    assert scale.allowance(0.6) == (2 * GIB, int(0.6 * 2 * GIB))


@pytest.mark.slow
def test07_watchdog_kills_a_growing_child():
    """A child whose RSS passes the allowance is killed, and says so; one that reports
    comes back with its times; one that fails, with its last line."""
    grow = ("import time\nx = []\nfor i in range(400):\n    x.append(bytearray(2**20))\n"
            "    time.sleep(0.005)\nprint('TIMES {}')\n")
    status, why, info = scale.run_watched([sys.executable, "-c", grow], 100 * 2**20, 60)
    assert status == "killed" and "passed the allowance" in why, (status, why)
    assert info["peak_rss_seen"] > 100 * 2**20
    status, why, info = scale.run_watched(
        [sys.executable, "-c", "print('TIMES ' + '{\"x\": 1}')"], GIB, 60)
    assert (status, info) == ("ok", {"x": 1})
    status, why, _ = scale.run_watched([sys.executable, "-c", "raise SystemExit('bad case')"],
                                       GIB, 60)
    assert status == "failed" and "bad case" in why
    status, why, _ = scale.run_watched([sys.executable, "-c", "import time; time.sleep(30)"],
                                       GIB, 0.5)
    assert status == "killed" and "timeout" in why


# ------------------------------------------------------------------ Report -------------

def test08_report_and_plot(tmp_path):
    """The report holds the command, the machine, a table per data set with every case
    (the skipped one with its reason) and the plot; the plot is a PNG."""
    recs = [measured("isosurface", 128, peak=0.2 * GIB),
            measured("isosurface", 256, peak=0.3 * GIB, frame_s=0.1),
            measured("sdfgrid", 128, peak=0.4 * GIB, mc_s=0.0),
            measured("mesh", 128, peak=0.3 * GIB, mc_s=0.2, faces=10),
            measured("isosurface", 128, data="brain4x", dtype="float32", peak=0.2 * GIB)]
    skip = Record("gyroid", 1024, "uint16", "sdfgrid", (1024,) * 3, 1024 ** 3, 2,
                  available=20 * GIB, load_start=[3.0, 2.0, 1.0], status="skipped", reason="estimated peak 70 GiB > 0.6 x 20 GiB available",
                  estimate=70 * GIB)
    info = dict(date="today", host="h", nproc="2", cpu="CPU X", isa="AVX2",
                simd_width="8 lanes (jit_llvm_vector_width())", drjit_threads=2)
    text = scale.report(recs + [skip], command="bench --sizes 128", info=info,
                        load_start=(1.0, 1.0, 1.0), load_end=(2.0, 2.0, 2.0),
                        plot="results-scale.png", fraction=0.6)
    for part in ("    bench --sizes 128", "CPU X, ISA AVX2", "8 lanes", "load average at start 1.00",
                 "at end 2.00", "as the cases started: 3.00 .. 3.00",
                 "20.0 .. 20.0 GiB", "## `gyroid`", "## `brain4x`", "## Not measured",
                 "![frame, iso change", "(results-scale.png)", "estimated peak 70 GiB"):
        assert part in text, part
    gyroid_rows = [line for line in text.split("## `brain4x`")[0].splitlines()
                   if line.startswith("| 128x128x128") or line.startswith("| 1024x")]
    assert len(gyroid_rows) == 4 and "skipped" in gyroid_rows[-1]
    # iso change = rebuild + (frame after - frame) = 10 + 10 ms
    assert "| 20.0 " in gyroid_rows[0]
    big = [line for line in text.splitlines() if line.startswith("| 256x")]
    assert len(big) == 1 and big[0].rstrip().rstrip("|").rstrip().endswith("| 2.00")
    path = tmp_path / "p.png"
    scale.plot(recs + [skip], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test09_records_round_trip(tmp_path):
    r = measured("mesh", 128, peak=GIB, faces=7)
    scale.save_record(tmp_path, r)
    (tmp_path / "run.json").write_text(json.dumps({"other": 1}))
    back = scale.load_records(tmp_path)
    assert list(back) == [r.key] and back[r.key] == r


# ------------------------------------------------------------------ End to end ---------

def rows_of(text):
    return [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.startswith("| ") and "x" in line[:14]
            and not line.startswith("| volume")]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test10_bench_scale_tiny(tmp_path):
    """Both data sets at 16 nodes, two sample types, every peer in its own process: rows
    with finite times, the three peers covering the same pixels (their placements
    agree), the plot written, one record per case; then a resumed run that keeps those
    cases and skips the 24-node ones for memory (--memory small), saying why."""
    out, cache = tmp_path / "docs" / "scale.md", tmp_path / "cache"
    common = [sys.executable, str(SCRIPT), "--data", "gyroid,brain4x", "--dtypes",
              "uint8,float32", "--res", "32", "--runs", "1", "--cache", str(cache), "--out",
              str(out)]
    proc = subprocess.run(common + ["--sizes", "16"], capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stderr.startswith("CPU ") and " ISA " in proc.stderr and "SIMD width" in proc.stderr
    text = out.read_text()
    assert "![frame, iso change" in text and "(scale.png)" in text
    assert (tmp_path / "docs" / "scale.png").read_bytes()[:4] == b"\x89PNG"
    rows = rows_of(text)
    assert len(rows) == 2 * 2 * 3, text
    for r in rows:
        assert not r[3].startswith(("failed", "killed", "skipped")), r
        assert float(r[6]) > 0 and float(r[12]) > 0                     # frame, peak RSS
    for data_rows in (rows[:6], rows[6:]):
        cover = [float(r[7]) for r in data_rows]
        assert min(cover) > 0.1 and max(cover) - min(cover) < 0.05, data_rows
    for data in ("gyroid", "brain4x"):                  # after the iso change, too
        after = [json.loads(p.read_text())["times"]["coverage_after"]
                 for p in (cache / "results").glob(f"{data}_16_*.json")]
        assert len(after) == 6 and min(after) > 0.05 and max(after) - min(after) < 0.05, after
    cases = [p for p in (cache / "results").glob("*.json") if p.name != "run.json"]
    assert len(cases) == 12 and cache / "results" / "brain4x_16_uint8_mesh.json" in cases
    assert "isa" in json.loads((cache / "results" / "run.json").read_text())["info"]
    mtimes = {p: p.stat().st_mtime_ns for p in cases}

    proc = subprocess.run(common + ["--sizes", "16,24", "--resume", "--memory", str(0.1 * GIB)],
                          capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())      # kept, not rerun
    assert proc.stderr.count(": kept from ") == 12
    text = out.read_text()
    rows = rows_of(text)
    assert len(rows) == 24
    skipped = [r for r in rows if r[0].startswith("24x")]
    assert len(skipped) == 12
    for r in skipped:
        assert r[3].startswith("skipped: estimated peak") and "GiB available" in r[3], r
    assert "## Not measured" in text
    rec = json.loads((cache / "results" / "gyroid_24_float32_sdfgrid.json").read_text())
    assert rec["status"] == "skipped" and rec["estimate"] > rec["allowance"]
    assert not (cache / "data" / "gyroid_24_float32_v1.npy").exists()    # nothing written

    # --plan: what a run would do, from the records; runs and writes nothing
    proc = subprocess.run(common + ["--sizes", "16,24,32", "--resume", "--plan"],
                          capture_output=True, text=True, timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert sum(line.split()[1] == "kept" for line in lines[:-1]) == 12
    runs = [line for line in lines if line.split()[1:2] == ["runs"]]
    assert len(runs) == 24 and all("time ~" in line for line in runs), proc.stdout
    assert lines[-1].startswith("predicted: ~") and "GiB of new volumes" in lines[-1]
    assert not (cache / "data" / "gyroid_32_uint8_v1.npy").exists()
