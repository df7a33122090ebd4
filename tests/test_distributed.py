"""Distributed rendering on a real Dask ``LocalCluster`` (2 worker processes, one thread
each), shared by the tests of this module and always closed.

Sweeps: every frame written once and equal to the same render done in this process;
workers load the scene once; a re-run skips what is on disk; a worker killed mid-sweep
loses no frame (dask re-runs its task). Renders are small (48 x 48) to keep the module
at well under a minute.
"""

import os
import signal
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

import mitsuba as mi  # noqa: E402

import isomitsuba  # noqa: E402
from isomitsuba.distributed import ClusterError, connect, sweep  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCENE = ROOT / "scenes" / "brain.xml"
BRAIN = ROOT / "data" / "brainsmall.den"
RES = ["resx=48", "resy=48"]

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not BRAIN.exists(), reason=f"{BRAIN} missing (make setup)")]


@pytest.fixture(scope="module")
def client():
    """A LocalCluster of 2 worker processes for the whole module, closed at its end."""
    with connect("local:2") as c:
        yield c


def _reference(iso, sensor=0):
    """The frame rendered in this process, as `isomitsuba render` would."""
    isomitsuba.set_variant("llvm_ad_rgb")
    scene = mi.load_file(str(SCENE), iso=iso, resx=48, resy=48)
    return np.array(mi.render(scene, sensor=sensor), dtype=np.float32)


def _exr(path):
    return np.array(mi.Bitmap(str(path)), dtype=np.float32)


def test01_sweep_frames_match_single_process(client, tmp_path):
    out = tmp_path / "f{i}_iso{iso}.exr"
    result = sweep(SCENE, out, ["iso=30:40:5"] + RES, orbit=2, cluster=client, log=None)
    names = sorted(p.name for p in tmp_path.glob("*.exr"))
    assert names == sorted(f"f{i}_iso{v}.exr" for i, v in
                           enumerate(["30", "30", "35", "35", "40", "40"]))
    assert len(result.written) == 6 and not result.skipped
    assert all((tmp_path / n).with_suffix(".png").is_file() for n in names)
    # Angle 0 is the scene's own sensor: bit-identical to an in-process render
    for i, iso in ((0, 30), (2, 35), (4, 40)):
        assert np.array_equal(_exr(tmp_path / f"f{i}_iso{iso}.exr"), _reference(iso))
    # Angle 180 sees the back of the head: another image
    assert not np.allclose(_exr(tmp_path / "f1_iso30.exr"), _exr(tmp_path / "f0_iso30.exr"))
    # Each worker loaded the scene once and set the iso-value for the other frames
    builds = [w["builds"].get("scene", 0) for w in client.run(
        lambda: __import__("isomitsuba.distributed.worker", fromlist=["x"]).report()
    ).values()]
    assert sum(builds) <= 2 and max(builds) == 1


def test02_rerun_skips_existing_unless_forced(client, tmp_path):
    out = tmp_path / "g{i}.exr"
    sweep(SCENE, out, ["iso=30:35:5"] + RES, cluster=client, log=None)
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.exr")}
    again = sweep(SCENE, out, ["iso=30:35:5"] + RES, cluster=client, log=None)
    assert again.written == [] and sorted(again.skipped) == sorted(stamps)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.exr")} == stamps
    forced = sweep(SCENE, out, ["iso=30:35:5"] + RES, cluster=client, force=True, log=None)
    assert sorted(forced.written) == sorted(stamps)


def test03_worker_killed_mid_sweep_loses_no_frame(client, tmp_path):
    out = tmp_path / "k{i:02d}.exr"
    killed = {}

    def kill_one(frame):
        if killed:
            return
        busy = {addr: keys for addr, keys in client.processing().items() if keys}
        pids = client.run(os.getpid)
        addr = next(iter(busy), None)
        if addr is not None:
            killed["pid"], killed["keys"] = pids[addr], list(busy[addr])
            os.kill(pids[addr], signal.SIGKILL)

    isos = [f"iso={v}" for v in range(30, 46)]           # 16 frames
    result = sweep(SCENE, out, isos + RES + ["spp=4"], cluster=client, on_frame=kill_one,
                   log=None)
    assert killed, "no worker was busy after the first frame: the test proved nothing"
    assert len(result.written) == 16
    assert sorted(p.name for p in tmp_path.glob("*.exr")) == [f"k{i:02d}.exr"
                                                              for i in range(16)]
    assert not list(tmp_path.glob(".*part*")), "temporary files left behind"
    client.wait_for_workers(2, timeout=60)              # the nanny restarted it


def test04_unreachable_scheduler_is_a_clear_error():
    with pytest.raises(ClusterError, match=r"cannot reach the Dask scheduler at "
                                           r"tcp://127\.0\.0\.1:9 within 2 s"):
        with connect("tcp://127.0.0.1:9", timeout=2):
            pass


def test05_bad_cluster_specification():
    with pytest.raises(ClusterError, match=r"invalid cluster 'lokal:2': expected 'local'"):
        sweep(SCENE, "x{i}.exr", ["iso=30"], cluster="lokal:2")
