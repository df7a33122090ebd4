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
    from isomitsuba.distributed import worker
    builds = [w["builds"].get("scene", 0) for w in client.run(worker.report).values()]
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


# ------------------------------------------------------------------ bricks
def _camera_rays(scene, res=64):
    """One ray through each pixel centre of sensor 0."""
    s = scene.sensors()[0]
    y, x = np.mgrid[0:res, 0:res]
    u = mi.Point2f(((x.ravel() + 0.5) / res).astype(np.float32),
                   ((y.ravel() + 0.5) / res).astype(np.float32))
    ray, _ = s.sample_ray(0.0, 0.5, u, mi.Point2f(0.5, 0.5))
    return mi.Ray3f(ray)


def _hits_and_images(scene):
    """(t, n, p) of the first hits of the pixel-centre rays, and the rendered images
    with and without shadow rays."""
    from isomitsuba.integrators import bridge
    ray = _camera_rays(scene)
    si = bridge.ray_intersect(scene, ray, bridge.isosurfaces(scene))
    hits = tuple(np.array(v, dtype=np.float64) for v in (si.t, si.n, si.p))
    images = {}
    for shadows in (True, False):
        scene.integrator().shadows = shadows
        images[shadows] = np.array(mi.render(scene), dtype=np.float64)
    return hits, images


@pytest.fixture(scope="module")
def reference():
    """Hits and images of the single-process render (64 x 64)."""
    isomitsuba.set_variant("llvm_ad_rgb")
    return _hits_and_images(mi.load_file(str(SCENE), resx=64, resy=64))


@pytest.mark.parametrize("layout", [(2, 2, 2), (3, 2, 2)])
def test06_bricks_composite_exactly(client, reference, layout):
    from isomitsuba.distributed.composite import bricked_scene
    with bricked_scene(SCENE, layout, cluster=client, resx=64, resy=64) as (scene, _):
        (t, n, p), images = _hits_and_images(scene)
    (t0, n0, p0), images0 = reference
    hit = np.isfinite(t0)
    assert hit.sum() > 1000                              # the head fills the frame
    assert np.array_equal(np.isfinite(t), hit), "hit masks differ"
    assert np.max(np.abs(t[hit] - t0[hit]) / t0[hit]) <= 1e-6
    assert np.max(np.abs(n[:, hit] - n0[:, hit])) <= 1e-4
    assert np.max(np.abs(p[:, hit] - p0[:, hit])) <= 1e-5
    for shadows in (True, False):
        assert np.max(np.abs(images[shadows] - images0[shadows])) <= 5e-5, shadows
    # The shadows change the image, so the distributed shadow pass was tested
    assert np.max(np.abs(images0[True] - images0[False])) > 0.1


def test07_bricks_from_zarr_read_lazily(client, reference, tmp_path):
    """BrainSmall as a chunked Zarr store, named by the scene: workers read the chunks."""
    import zarr
    from isomitsuba.distributed.composite import bricked_scene
    from isomitsuba.volume import read_volume
    data = read_volume(BRAIN).data
    store = tmp_path / "brain.zarr"
    z = zarr.create_array(str(store), shape=data.shape, chunks=(42, 64, 64), dtype="f4")
    z[:] = data
    scene_xml = tmp_path / "brain.xml"
    scene_xml.write_text(SCENE.read_text().replace('value="brainsmall.den"',
                                                   f'value="{store}"'))
    with bricked_scene(scene_xml, (2, 2, 2), cluster=client, resx=64, resy=64) as (scene, _):
        scene.integrator().shadows = True
        image = np.array(mi.render(scene), dtype=np.float64)
    assert np.max(np.abs(image - reference[1][True])) <= 5e-5


def test08_bad_brick_layout_is_a_clear_error(client):
    from isomitsuba.distributed.bricks import BrickLayoutError, layout
    from isomitsuba.distributed.composite import render_bricks
    with pytest.raises(BrickLayoutError, match=r"127 cells along X cannot make 200 bricks"):
        render_bricks(SCENE, (200, 1, 1), cluster=client, resx=8, resy=8)
    with pytest.raises(BrickLayoutError, match=r"three counts X,Y,Z >= 1"):
        layout((10, 10, 10), (2, 0, 2))
    # 127 cells in 3: bricks of 42, 43, 42 cells (the last chunk holds the last node too)
    assert layout((128, 128, 84), (3, 2, 1)) == ((84,), (64, 64), (42, 43, 43))


def test09_isopath_is_refused(client, tmp_path):
    from isomitsuba.distributed.composite import render_bricks
    xml = tmp_path / "path.xml"
    xml.write_text(SCENE.read_text().replace('<integrator type="isodirect">',
                                             '<integrator type="isopath">')
                   .replace('<string name="shading" value="$shading"/>', '')
                   .replace('<boolean name="shadows" value="$shadows"/>', '')
                   .replace('value="brainsmall.den"', f'value="{BRAIN}"'))
    with pytest.raises(ValueError, match=r"runs the isodirect and isoaov integrators.*"
                                         r"IsoPathIntegrator"):
        render_bricks(xml, (2, 1, 1), cluster=client, resx=8, resy=8)


def test10_worker_out_of_memory_is_a_clear_error():
    """A brick far beyond a worker's memory_limit: the nanny kills the worker, the
    client gets a ClusterError saying what to do (no retries: allowed-failures 0).
    230 MiB: since the build no longer copies the brick (issue 12, one copy), a 300 MiB
    worker could survive the build of this 64 MiB brick and die in the trace (once, in
    a full run under load, the pass pinned to the dead worker then waited past the 300 s
    test timeout; docs/distributed.md "Faults"); here it dies while building, as the
    test means."""
    import dask
    import dask.array as da
    from isomitsuba.distributed.composite import render_bricks
    big = da.random.default_rng(0).random((256, 256, 256), dtype=np.float32,
                                          chunks=(128, 256, 256))
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with connect("local:1", memory_limit="230MiB") as small:
            with pytest.raises(ClusterError, match=r"a worker died while building or tracing "
                                                   r"a brick \(out of memory\?.*more bricks"):
                render_bricks(SCENE, (1, 1, 1), cluster=small, volume=big, iso=0.5,
                              resx=16, resy=16)


def test11_cli_render_bricks(tmp_path):
    """`isomitsuba render --bricks` end to end (its own LocalCluster of 1 worker); a bad
    layout exits 2 with one line and writes nothing."""
    import subprocess
    import sys

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "isomitsuba.cli", "render", str(SCENE),
                               *args, "-D", "resx=32", "-D", "resy=32"],
                              cwd=ROOT, capture_output=True, text=True, timeout=240)
    out = tmp_path / "b.exr"
    r = cli("-o", str(out), "--bricks", "2,1,1", "--cluster", "local:1")
    assert r.returncode == 0, r.stderr
    assert out.is_file() and out.with_suffix(".png").is_file()
    isomitsuba.set_variant("llvm_ad_rgb")
    ref = np.array(mi.render(mi.load_file(str(SCENE), resx=32, resy=32)), dtype=np.float32)
    assert np.max(np.abs(_exr(out) - ref)) <= 5e-5
    bad = tmp_path / "bad.exr"
    r = cli("-o", str(bad), "--bricks", "2,200,1", "--cluster", "local:1")
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "isomitsuba: error: bricks 2,200,1 do not divide the volume: 127 cells along Y "
        "cannot make 200 bricks of at least one cell (at most 127)"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.exr", "b.png"]


def test12_bricks_isoaov(client, tmp_path):
    """isoaov's depth, normal and cell channels from bricks equal the single process's."""
    from isomitsuba.distributed.composite import bricked_scene
    xml = tmp_path / "aov.xml"
    xml.write_text(SCENE.read_text()
                   .replace('<integrator type="isodirect">',
                            '<integrator type="isoaov"><string name="aovs" '
                            'value="dd:depth,nn:normal,cc:cell"/>'
                            '<integrator type="isodirect">')
                   .replace('</integrator>', '</integrator></integrator>', 1)
                   .replace('value="brainsmall.den"', f'value="{BRAIN}"'))
    isomitsuba.set_variant("llvm_ad_rgb")
    ref = np.array(mi.render(mi.load_file(str(xml), resx=32, resy=32)), dtype=np.float64)
    with bricked_scene(xml, (2, 2, 1), cluster=client, resx=32, resy=32) as (scene, _):
        img = np.array(mi.render(scene), dtype=np.float64)
    assert img.shape == ref.shape == (32, 32, 3 + 1 + 3 + 1)
    depth, normal, cell = slice(3, 4), slice(4, 7), slice(7, 8)
    hit = ref[..., depth] > 0
    assert hit.sum() > 100 and np.array_equal(img[..., depth] > 0, hit)
    assert np.max(np.abs(img[..., depth] - ref[..., depth])[hit] / ref[..., depth][hit]) <= 1e-6
    assert np.max(np.abs(img[..., normal] - ref[..., normal])) <= 1e-4
    assert np.array_equal(img[..., cell], ref[..., cell])   # the whole grid's node index
    assert np.max(np.abs(img[..., :3] - ref[..., :3])) <= 5e-5


def test13_sweep_sensors_through_a_scheduler_address(client, tmp_path):
    """Two sensors, the cluster named by its scheduler's address (as `--cluster
    tcp://host:port` does): each frame equals the in-process render of its sensor."""
    xml = tmp_path / "two.xml"
    text = SCENE.read_text().replace('value="brainsmall.den"', f'value="{BRAIN}"')
    start = text.index("<sensor")
    end = text.index("</sensor>") + len("</sensor>")
    text = text[:end] + text[start:end].replace('value="31"', 'value="45"') + text[end:]
    xml.write_text(text)
    result = sweep(xml, tmp_path / "s{sensor}.exr", ["iso=35"] + RES, sensors=(0, 1),
                   cluster=client.scheduler.address, log=None)
    assert len(result.written) == 2
    isomitsuba.set_variant("llvm_ad_rgb")
    scene = mi.load_file(str(xml), resx=48, resy=48)
    for sensor in (0, 1):
        ref = np.array(mi.render(scene, sensor=sensor), dtype=np.float32)
        assert np.array_equal(_exr(tmp_path / f"s{sensor}.exr"), ref)
    assert not np.allclose(_exr(tmp_path / "s0.exr"), _exr(tmp_path / "s1.exr"))
