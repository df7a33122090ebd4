"""Volumes at users' sizes (issue 12, item 3): the refusal of volumes that cannot fit
(the bytes needed and available, before anything is allocated, instead of a fixed
sample cap), the O(samples) min-max build and the per-brick iso-value rebuild (exact
against brute force), and no kernel recompiled on an iso-value change at 512^3."""

import time
import tracemalloc

import numpy as np
import pytest

from isomitsuba.errors import VolumeDataError
from isomitsuba.study.fields import gyroid_ball
from isomitsuba.study.rays import parallel_rays
from isomitsuba.traversal.macrocell import (COARSEN, EXACT_DISTANCE, brick_minmax,
                                            chebyshev_distance, empty_distance)
from isomitsuba.volume import memory_available, read_volume


# ------------------------------------------------------------------ refusal ------------

def test01_refusal_names_bytes_needed_and_available(tmp_path, monkeypatch):
    """A 2048^3 uint16 raw file (16 GiB of samples; the header alone claims it) with
    8 GiB available: refused before reading, the message names the bytes needed
    (2^33 samples x (2 + 2.02) bytes) and available; < 1 MiB allocated."""
    monkeypatch.setenv("ISOMITSUBA_MEMORY", str(8 << 30))
    path = tmp_path / "ct_2048x2048x2048_uint16.raw"
    path.write_bytes(bytes(64))
    tracemalloc.start()
    try:
        with pytest.raises(VolumeDataError) as err:
            read_volume(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(err.value)
    print(msg)
    assert "give 8589934592 samples, more than fit in memory" in msg
    assert f"they need {int(2 ** 33 * 4.02)} bytes (32.2 GiB" in msg
    assert "8589934592 bytes (8 GiB) are available ($ISOMITSUBA_MEMORY)" in msg
    assert "\n" not in msg and peak < 1 << 20


def test02_the_memory_available_decides(tmp_path, monkeypatch):
    """Not a fixed sample cap: with 1 MiB available a 64^3 uint8 raw (262144 samples,
    791674 bytes with its acceleration structures) is read and a 128^3 one refused; float64 samples
    count their float32 copy too; without the override, MemAvailable decides."""
    for n in (64, 128):
        (tmp_path / f"v_{n}x{n}x{n}_uint8.raw").write_bytes(bytes(n ** 3))
    (tmp_path / "w_40x40x40_float64.raw").write_bytes(bytes(8 * 40 ** 3))
    monkeypatch.setenv("ISOMITSUBA_MEMORY", str(1 << 20))
    assert read_volume(tmp_path / "v_64x64x64_uint8.raw").data.dtype == np.uint8
    with pytest.raises(VolumeDataError, match=r"need 6333399 bytes .* 1048576 bytes"):
        read_volume(tmp_path / "v_128x128x128_uint8.raw")
    # 64000 samples x (8 + 4 + 2.02) = 897280 bytes: fits; at 800000 it does not
    read_volume(tmp_path / "w_40x40x40_float64.raw")
    monkeypatch.setenv("ISOMITSUBA_MEMORY", "800000")
    with pytest.raises(VolumeDataError, match=r"need 897280 bytes"):
        read_volume(tmp_path / "w_40x40x40_float64.raw")
    monkeypatch.delenv("ISOMITSUBA_MEMORY")
    assert memory_available() > 64 << 20


# ------------------------------------------------------------------ build, rebuild -----

def brute_minmax(v, b):
    m = [-(-(n - 1) // b) for n in v.shape]
    lo, hi = np.empty(m, np.float32), np.empty(m, np.float32)
    for k in range(m[0]):
        for j in range(m[1]):
            for i in range(m[2]):
                block = v[k * b:(k + 1) * b + 1, j * b:(j + 1) * b + 1, i * b:(i + 1) * b + 1]
                lo[k, j, i], hi[k, j, i] = block.min(), block.max()
    return lo, hi


@pytest.mark.parametrize("dtype", ["uint8", "int16", "float16", "float32"])
def test03_brick_minmax_exact(dtype):
    """The vectorized build equals the brute-force min / max over each brick's nodes
    (boundary nodes shared, a shorter last brick), in every stored type."""
    rng = np.random.default_rng(1)
    for shape in [(2, 2, 2), (9, 6, 13), (17, 16, 5)]:
        v = (rng.random(shape) * 200 - (100 if dtype[0] in "if" else 0)).astype(dtype)
        for b in (1, 2, 4, 8):
            lo, hi = brick_minmax(v, b)
            rlo, rhi = brute_minmax(v, b)
            assert lo.dtype == (v.dtype if dtype in ("uint8", "int16") else np.float32)
            assert np.array_equal(lo, rlo) and np.array_equal(hi, rhi), (shape, b)


def brute_chebyshev(reach, cap):
    occ = np.argwhere(reach)
    idx = np.indices(reach.shape).reshape(3, -1).T
    d = np.abs(idx[:, None, :] - occ[None, :, :]).max(axis=2).min(axis=1)
    return np.minimum(d, cap).reshape(reach.shape)


def test04_rebuild_distance_is_a_safe_lower_bound():
    """The per-iso distance: exact up to EXACT_DISTANCE, never above the true
    Chebyshev distance (a larger one would leap over the surface), and at least the
    coarse bound beyond: within 2 (COARSEN - 1) bricks of the truth."""
    rng = np.random.default_rng(2)
    for shape, p in [((30, 41, 37), 0.001), ((64, 20, 48), 0.0003), ((16, 16, 16), 0.02)]:
        reach = rng.random(shape) < p
        reach[0, 0, 0] = True
        d = chebyshev_distance(reach.copy(), 32).astype(int)
        ref = brute_chebyshev(reach, 32)
        assert np.all(d <= ref)
        assert np.array_equal(np.minimum(d, EXACT_DISTANCE), np.minimum(ref, EXACT_DISTANCE))
        assert np.all(ref - d <= 2 * (COARSEN - 1)), (ref - d).max()
    mins = np.zeros((4, 4, 4), np.float32)
    assert np.all(empty_distance(mins, mins + 1, 2.0) == 32)      # no surface


# ------------------------------------------------------------------ 512^3 --------------

def jit_kernels(dr):
    return [(k["hash"], bool(k["cache_hit"]))
            for k in dr.kernel_history()
            if k["backend"] == dr.JitBackend.LLVM and k["type"] == dr.KernelType.JIT]


@pytest.mark.slow
def test05_no_recompiles_on_iso_change_512(mi, dr):
    """512^3 uint8 (128 MiB, one byte per sample on the device): three iso-value changes,
    each followed by a trace of 128^2 rays, launch only kernels the first trace
    compiled (0 recompiles); the hits change with the iso-value."""
    from isomitsuba.shape import IsoSurface
    n = 512
    t = time.perf_counter()
    v = gyroid_ball(n, np.uint8)
    t_field = time.perf_counter() - t
    t = time.perf_counter()
    shape = IsoSurface(v, iso=100.5)
    t_build = time.perf_counter() - t
    # one byte per sample: 4 samples per UInt32 word
    assert shape._grid.dtype == "uint8" and dr.width(shape._grid.values) == n ** 3 // 4
    assert type(shape._grid.values).__name__ in ("UInt", "UInt32")
    # the default traversal uses its two-level structure at this size: only the coarse
    # distances and two codes change with the iso-value
    assert shape.grid_traversal.two_level and shape.grid_traversal.skip.coarse == 8
    o, d = parallel_rays(60, 450, 128, [0.05, 0.03, 1.0], -20.0)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    flag = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        # The first launch in a process compiles a kernel that differs from all later
        # ones (identical IR; some state initialised lazily on first use), whatever the
        # iso-value: a second trace at the same iso-value gives the process's kernel
        shape.ray_intersect_preliminary(ray).t.numpy()
        dr.kernel_history()
        t0 = np.array(shape.ray_intersect_preliminary(ray).t)
        first = {h for h, _ in jit_kernels(dr)}
        times, ts = [], [t0]
        for iso in (60.5, 130.5, 100.25):
            t = time.perf_counter()
            shape.set_iso(iso)
            times.append(time.perf_counter() - t)
            ts.append(np.array(shape.ray_intersect_preliminary(ray).t))
        later = jit_kernels(dr)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, flag)
    print(f"512^3 uint8: field {t_field:.2f} s, build {t_build:.2f} s, set_iso "
          + ", ".join(f"{s * 1e3:.0f}" for s in times) + " ms (machine under load)")
    assert first and later
    assert [h for h, _ in later if h not in first] == []
    assert np.isfinite(ts[0]).sum() > 5000
    assert not np.array_equal(ts[0], ts[1]) and not np.array_equal(ts[1], ts[2])


# ------------------------------------------------------------------ one copy -----------

RSS_SCRIPT = r"""
import gc, json, sys
import numpy as np
import drjit as dr
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
from isomitsuba.shape import IsoSurface
import nrrd, nibabel                     # the readers' libraries, imported beforehand

def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))

# Warm up (Dr.Jit's first kernels, the thread pool)
IsoSurface((np.random.default_rng(0).random((8, 8, 8)) * 200).astype(sys.argv[1]),
           iso=100.5)
for kind, path in zip(sys.argv[2::2], sys.argv[3::2]):
    # A data= tensor exists before the load (it is the user's); a file is only a path
    source = {"filename": path} if kind == "file" else {
        "data": getattr(dr.llvm.ad, kind)(np.load(path))}
    dr.eval(source.get("data"))
    gc.collect()
    dr.flush_malloc_cache()              # the last load's buffers, back to the system
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")                     # reset the peak (VmHWM) to the current RSS
    base, file = status("VmRSS"), status("RssFile")
    shape = IsoSurface({**source, "iso": 100.5})
    print(json.dumps({"what": kind + " " + path.rsplit("/", 1)[-1],
                      "peak": status("VmHWM") - base, "now": status("VmRSS") - base,
                      "file": status("RssFile") - file}), flush=True)
    del shape, source
"""

# The formats and data= tensors each sample type is loaded from (the memory-mapped ones,
# and the Dr.Jit tensor of the type where there is one: no 16-bit integer tensors)
RSS_SOURCES = {"uint8": ["npy", "raw", "den", "nrrd", "nii", "TensorXu8"],
               "uint16": ["npy", "npy-fortran", "raw", "nrrd", "nii"],
               "float32": ["npy", "raw", "vol", "nrrd", "nii", "TensorXf"]}


def write_as(path, fmt, v):
    """``v`` ((Z, Y, X)) as a file of ``fmt`` in its own sample type; the path."""
    import nibabel
    import nrrd
    from isomitsuba.volume.den import write_den
    from isomitsuba.volume.vol import write_vol
    from isomitsuba.volume import Volume
    if fmt == "raw":
        n = v.shape[0]
        path = path.with_name(f"v_{n}x{n}x{n}_{v.dtype.name}.raw")
        v.tofile(path)
    elif fmt == "npy":
        np.save(path, v)
    elif fmt == "npy-fortran":              # the same (Z, Y, X) array, X slowest on disk
        path = path.with_suffix(".npy")
        np.save(path, np.asfortranarray(v))
    elif fmt == "den":
        write_den(path, v)
    elif fmt == "vol":
        write_vol(path, Volume(v))
    elif fmt == "nrrd":
        nrrd.write(str(path), v, {"encoding": "raw"}, index_order="C")
    elif fmt == "nii":
        nibabel.save(nibabel.Nifti1Image(v.transpose(2, 1, 0), np.eye(4)), str(path))
    return path


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["uint8", "uint16", "float32"])
def test06_peak_rss_of_a_256_load(tmp_path, dtype):
    """A 256^3 volume through the shape (file or data= tensor -> samples in their own
    type -> device buffer, min-max bricks, distances), from every memory-mapped format
    (.npy, also in Fortran order, raw, .den for uint8, .vol for float32, raw NRRD,
    NIfTI) and from a Dr.Jit
    tensor of the type: the peak RSS each load adds (file-backed pages included) is at
    most 1.25 x the sample bytes + ACCELERATION_PEAK_BYTES_PER_SAMPLE per sample; a
    tensor's load adds at most 0.25 x the sample bytes + the acceleration structures
    (no host copy of the samples), and the mapped file's pages are released (file-backed
    memory after the load < 0.1 x the samples + 2 MiB). At 1ce2364^ (e839f77) the float32
    tensor load peaked at 96 MiB (1.5 x the samples: np.array copied it)."""
    import json
    import subprocess
    import sys
    from isomitsuba.volume.volume import ACCELERATION_PEAK_BYTES_PER_SAMPLE
    n = 256
    g = np.linspace(-1, 1, n, dtype=np.float32)
    v = np.empty((n, n, n), dtype)
    for k in range(n):
        v[k] = ((g[None, :] ** 2 + g[:, None] ** 2 + g[k] ** 2) * 60).astype(dtype)
    args = []
    for fmt in RSS_SOURCES[dtype]:
        if fmt.startswith("Tensor"):
            args += [fmt, str(write_as(tmp_path / "t.npy", "npy", v))]
        else:
            args += ["file", str(write_as(tmp_path / f"v.{fmt}", fmt, v))]
    del v
    out = subprocess.run([sys.executable, "-c", RSS_SCRIPT, dtype, *args],
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out.stdout.strip().splitlines()]
    assert len(rows) == len(RSS_SOURCES[dtype])
    samples = n ** 3 * np.dtype(dtype).itemsize
    accel = ACCELERATION_PEAK_BYTES_PER_SAMPLE * n ** 3
    for rss in rows:
        tensor = rss["what"].startswith("Tensor")
        bound = (0.25 if tensor else 1.25) * samples + accel
        print(f"{dtype} {rss['what']}: peak {rss['peak'] / 2**20:.1f} MiB "
              f"({rss['peak'] / samples:.2f} x the samples), after {rss['now'] / 2**20:.1f}"
              f" MiB, file-backed after {rss['file'] / 2**20:.1f} MiB; bound "
              f"{bound / 2**20:.1f} MiB")
        if not tensor:
            assert rss["now"] >= samples          # the samples are resident once, at least
        assert rss["file"] < 0.1 * samples + (2 << 20), rss
        assert rss["peak"] <= bound, rss


def test07_shapes_of_one_file_share_one_grid_store(mi, dr, tmp_path):
    """Two iso-surfaces of one file (same reader options) read it once and share the
    Volume, the device buffer and the min-max bricks; each has its own iso-value and
    traversal state. Another normal estimator, other reader options or a rewritten
    file get their own."""
    from isomitsuba.shape import IsoSurface
    path = tmp_path / "ball.npy"
    np.save(path, gyroid_ball(24, np.uint8))
    a = IsoSurface({"filename": str(path), "iso": 80.5})
    b = IsoSurface({"filename": str(path), "iso": 120.5, "traversal": "octree"})
    assert a.volume is b.volume and a._grid is b._grid and a._bricks is b._bricks
    assert (a.iso, b.iso) == (80.5, 120.5)
    o, d = parallel_rays(2, 21, 16, [0.1, 0.05, 1.0], -3.0)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    ta = np.array(a.ray_intersect_preliminary(ray).t)
    tb = np.array(b.ray_intersect_preliminary(ray).t)
    alone = IsoSurface(np.load(path), iso=120.5, traversal="octree")
    assert np.array_equal(tb, np.array(alone.ray_intersect_preliminary(ray).t))
    assert not np.array_equal(ta, tb)
    c = IsoSurface({"filename": str(path), "iso": 80.5, "normals": "grid"})
    assert c.volume is a.volume and c._grid is not a._grid
    d2 = IsoSurface({"filename": str(path), "iso": 80.5, "spacing": 2})
    assert d2.volume is not a.volume
    np.save(path, gyroid_ball(24, np.uint8) // 2)                   # a new file: read again
    e = IsoSurface({"filename": str(path), "iso": 40.5})
    assert e.volume is not a.volume
