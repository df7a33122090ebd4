"""One copy from file to device (issue 12, items 1-2): the readers memory-map the
samples of the formats that store them plainly, the Volume validates them chunk by
chunk, the grid store copies a mapped file once into a buffer of its own (and maps
in-memory samples without a copy), ``data=`` tensors are used without a host copy and
shared by the iso-surfaces made of them. The peak RSS bound around 256^3 loads of every
such format is tests/test_scale.py test06."""

import numpy as np
import pytest

from isomitsuba.errors import VolumeDataError
from isomitsuba.study.fields import gyroid_ball
from isomitsuba.volume import Volume, read_volume
from isomitsuba.volume import volume as volume_module
from isomitsuba.volume.den import write_den
from isomitsuba.volume.volume import NonFiniteError, scan_samples


def write(path, fmt, data, byteorder="<"):
    """``data`` ((Z, Y, X)) as a file of ``fmt``, in its own sample type."""
    if fmt == "npy":
        np.save(path, data.astype(data.dtype.newbyteorder(byteorder)))
    elif fmt == "raw":
        path.write_bytes(data.astype(data.dtype.newbyteorder(byteorder)).tobytes())
    elif fmt == "den":
        write_den(path, data)
    elif fmt == "vol":
        from isomitsuba.volume.vol import write_vol
        write_vol(path, Volume(data))
    elif fmt == "nrrd":
        import nrrd
        nrrd.write(str(path), data.astype(data.dtype.newbyteorder(byteorder)),
                   {"encoding": "raw"}, index_order="C")
    elif fmt == "nii":
        import nibabel as nib
        nib.save(nib.Nifti1Image(data.transpose(2, 1, 0), np.eye(4)), str(path))
    return path


FILES = [("npy", ".npy", "uint16"), ("raw", "_11x10x9_uint16.raw", "uint16"),
         ("den", ".den", "uint8"), ("vol", ".vol", "float32"),
         ("nrrd", ".nrrd", "int16"), ("nii", ".nii", "float32")]


@pytest.mark.parametrize("fmt, suffix, dtype", FILES)
def test01_readers_map_the_file(tmp_path, fmt, suffix, dtype):
    """Each of these formats comes back as a read-only memory map of the file (no copy)
    in the file's own sample type, equal to the samples written."""
    data = (np.random.default_rng(3).random((9, 10, 11)) * 120).astype(dtype)
    v = read_volume(write(tmp_path / f"v{suffix}", fmt, data))
    assert isinstance(v.data, np.memmap) and v.data.mode == "r", type(v.data)
    assert not v.data.flags.writeable and v.data.flags.c_contiguous
    assert v.data.dtype == data.dtype and np.array_equal(v.data, data)
    assert v.value_range == (float(data.min()), float(data.max()))


@pytest.mark.parametrize("fmt", ["npy", "raw", "nrrd"])
def test02_big_endian_files_load_right(tmp_path, fmt):
    """A big-endian file of 16-bit samples is converted once to the host's order (the
    Volume's one copy, chunk by chunk): the same values, native type, not a map."""
    data = (np.arange(9 * 10 * 11).reshape(9, 10, 11) * 37 % 65521).astype(np.uint16)
    name = "v_11x10x9_uint16.raw" if fmt == "raw" else f"v.{fmt}"
    path = write(tmp_path / name, fmt, data, byteorder=">")
    if fmt == "nrrd":
        assert b"endian: big" in path.read_bytes()[:400]
    v = read_volume(path, byteorder="big") if fmt == "raw" else read_volume(path)
    assert v.data.dtype == np.dtype("=u2") and v.data.dtype.isnative
    assert not isinstance(v.data, np.memmap)
    assert np.array_equal(v.data, data) and v.source_dtype == ">u2"


def test03_chunked_scan_equals_the_whole_array(monkeypatch):
    """scan_samples (NaN/inf count, first bad index, finite range) over chunks of 64
    bytes equals numpy on the whole array, wherever the bad samples fall (first chunk,
    a chunk boundary, last sample; all bad)."""
    monkeypatch.setattr(volume_module, "SCAN_BYTES", 64)
    rng = np.random.default_rng(4)
    for bad_at in ([], [0], [15, 16, 17], [999], list(range(1000))):
        a = (rng.random((10, 10, 10)) * 50 - 20).astype(np.float32)
        a.reshape(-1)[bad_at] = [np.nan, np.inf, -np.inf][len(bad_at) % 3]
        bad, first, lo, hi = scan_samples(a)
        finite = np.isfinite(a)
        assert bad == (~finite).sum() and first == (bad_at[0] if bad_at else -1)
        if finite.any():
            assert (lo, hi) == (a[finite].min(), a[finite].max())
        else:
            assert (lo, hi) == (np.inf, -np.inf)
    ints = rng.integers(-300, 300, (7, 8, 9)).astype(np.int16)
    assert scan_samples(ints) == (0, -1, ints.min(), ints.max())


def test04_nonfinite_samples_of_a_mapped_file(tmp_path):
    """NaN samples in a mapped float32 file: refused with their count and the first's
    position, or replaced by ``nan`` in a copy (the file untouched)."""
    data = np.ones((9, 10, 11), np.float32)
    data[3, 4, 5] = np.nan
    data[8, 9, 10] = -np.inf
    path = write(tmp_path / "v.npy", "npy", data)
    with pytest.raises(NonFiniteError, match=r"2 NaN/inf samples \(first at x=5, y=4, z=3"):
        read_volume(path)
    v = read_volume(path, nan=-3)
    assert v.nonfinite == 2 and v.value_range == (-3.0, 1.0)
    assert v.data[3, 4, 5] == -3 and not isinstance(v.data, np.memmap)
    assert np.isnan(np.load(path)[3, 4, 5])
    with pytest.raises(VolumeDataError, match="no finite sample"):
        Volume(np.full((2, 2, 2), np.nan, np.float32), nan="min")


FORTRAN_RSS = r"""
import json, sys
import numpy as np
from isomitsuba.volume import read_volume, volume
volume.SCAN_BYTES = 2 << 20
def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")                         # reset the peak (VmHWM) to the current RSS
base = status("VmRSS")
v = read_volume(sys.argv[1])
print(json.dumps({"peak": status("VmHWM") - base, "c": bool(v.data.flags.c_contiguous),
                  "ok": bool(np.array_equal(v.data, np.load(sys.argv[1])))}))
"""


def test04b_fortran_order_npy_is_transposed_once(tmp_path):
    """A Fortran-order .npy (X slowest on disk) is mapped and transposed into one
    C-contiguous array slab by slab, the file's pages released behind each: the load
    adds the samples plus a few slabs to the process's peak RSS, not the file's pages
    on top of the copy (2x, as np.ascontiguousarray of the map did)."""
    import json
    import subprocess
    import sys
    n = 192
    data = (np.random.default_rng(5).random((n, n, n)) * 4000).astype(np.uint16)
    path = tmp_path / "f.npy"
    np.save(path, np.asfortranarray(data))
    del data
    out = subprocess.run([sys.executable, "-c", FORTRAN_RSS, str(path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    samples = n ** 3 * 2
    assert got["ok"] and got["c"]
    # the samples once, 2 slabs of 2 MiB in flight and 2 MiB of slack
    assert got["peak"] <= samples + (6 << 20), (got["peak"] / samples, got)


@pytest.mark.usefixtures("variant")
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float16", "float32"])
def test05_a_mapped_file_is_copied_once(mi, dr, tmp_path, dtype):
    """The grid store of a mapped file owns its buffer (not the file's pages: rewriting
    the file cannot reach it) and holds the samples exactly; the min-max bricks read
    that buffer (host_samples), so they equal those of the in-memory samples; samples
    already in host memory (a Volume of a numpy array) are mapped, not copied."""
    from isomitsuba.grid import host_samples, upload_samples
    from isomitsuba.shape import IsoSurface
    from isomitsuba.traversal.macrocell import brick_minmax
    data = gyroid_ball(21, dtype)                      # 9261 samples: a partial word
    v = read_volume(write(tmp_path / "v.npy", "npy", data))
    buffer, name = upload_samples(v.data)
    host = host_samples(buffer, name, v.data.shape)
    assert name == dtype and np.array_equal(host, data)
    assert not np.shares_memory(host, v.data)
    shape = IsoSurface(v, iso=100.5)
    assert np.shares_memory(shape._bricks.values, shape._grid.values.numpy())
    # what the CPU reads later (the viewer's histogram) is that buffer too, not the file
    assert np.shares_memory(shape.host_samples(), shape._grid.values.numpy())
    assert np.array_equal(shape.host_samples(), data)
    for got, want in zip(shape._bricks(2), brick_minmax(data, 2)):
        assert np.array_equal(got, want)
    even = Volume(gyroid_ball(20, dtype))               # 8000 samples: whole words
    buffer, _ = upload_samples(even.data)
    assert np.shares_memory(buffer.numpy(), even.data)


@pytest.mark.usefixtures("variant")
def test06_data_tensors_without_a_host_copy(mi, dr):
    """``data`` tensors of the LLVM backend: the Volume's samples and the grid store's
    buffer are the tensor's memory (no copy), in the tensor's type; two iso-surfaces of
    one tensor share the Volume and the grid store; another tensor, or other options,
    get their own; writing into the tensor afterwards does not reach the shape."""
    from isomitsuba.shape import IsoSurface
    for kind, dtype in ((mi.TensorXf, np.float32), (dr.llvm.ad.TensorXu8, np.uint8),
                        (dr.llvm.ad.TensorXf16, np.float16)):
        t = kind(gyroid_ball(20, dtype))
        a = IsoSurface({"data": t, "iso": 80.5})
        b = IsoSurface({"data": t, "iso": 120.5, "traversal": "octree"})
        memory = t.array.numpy()
        assert a.volume is b.volume and a._grid is b._grid
        assert a.volume.data.dtype == dtype and np.shares_memory(a.volume.data, memory)
        assert np.shares_memory(a._grid.values.numpy(), memory)
        c = IsoSurface({"data": kind(gyroid_ball(20, dtype)), "iso": 80.5})
        d = IsoSurface({"data": t, "iso": 80.5, "spacing": 2})
        assert c.volume is not a.volume and d.volume is not a.volume
        o = mi.Ray3f(mi.Point3f(9.3, 9.6, -5), mi.Vector3f(0, 0, 1))
        t_hit = a.ray_intersect_preliminary(o).t
        assert dr.all(t_hit == IsoSurface(gyroid_ball(20, dtype), iso=80.5)
                      .ray_intersect_preliminary(o).t)
        # An in-place write to the caller's tensor is copied on write: the shape's
        # samples (and its hits) stay as they were built
        for k in range(20):
            t[k, 9, 9] = 0
        dr.eval(t)
        assert t.numpy()[5, 9, 9] == 0 and a.volume.data[5, 9, 9] != 0
        assert dr.all(a.ray_intersect_preliminary(o).t == t_hit)


@pytest.mark.usefixtures("variant")
def test07_volume_scene_keeps_the_stored_type(mi, dr):
    """autoscene.volume_scene of a Volume hands the shape a tensor of the samples' own
    type where Dr.Jit has one (uint8, int8, float16, float32: the Volume's memory, no
    copy); uint16 / int16 (no Dr.Jit tensor type) are widened to float32."""
    from isomitsuba.autoscene import data_tensor, volume_scene
    for dtype, kind in (("uint8", "TensorXu8"), ("int8", "TensorXi8"),
                        ("float16", "TensorXf16"), ("float32", "TensorXf"),
                        ("uint16", "TensorXf")):
        v = Volume(gyroid_ball(16, dtype))
        t = data_tensor(v)
        assert type(t).__name__ == kind and t.shape == v.data.shape
        assert np.shares_memory(t.numpy(), v.data) == (dtype != "uint16")
    scene = volume_scene(Volume(gyroid_ball(24, np.uint8)), size=(8, 8), spp=1)
    assert type(scene["volume"]["data"]).__name__ == "TensorXu8"
    mi.load_dict(scene)


@pytest.mark.slow
def test08_bench_load_runs(tmp_path):
    """scripts/bench_load.py end to end at 16^3 (one child per file, a table row each),
    its in-process --upload-ab mode and its --routes mode (a row per route)."""
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_load.py"
    out = subprocess.run([sys.executable, str(script), "--n", "16", "--rounds", "1",
                          "--dir", str(tmp_path), "--format", "npy", "raw", "tensor",
                          "--dtype", "float32"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [r for r in out.stdout.splitlines() if r.startswith("| ") and "16" in r]
    assert len(rows) == 3 and all(r.split("|")[2].strip() == "float32" for r in rows)
    out = subprocess.run([sys.executable, str(script), "--upload-ab", "--n", "16",
                          "--rounds", "2", "--dir", str(tmp_path), "--dtype", "uint16"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "gyroid_16x16x16_uint16.npy: old" in out.stdout and "now" in out.stdout
    out = subprocess.run([sys.executable, str(script), "--routes", "--n", "16",
                          "--rounds", "1", "--dir", str(tmp_path), "--dtype", "float32"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert [r.split("|")[2].strip() for r in out.stdout.splitlines()
            if r.startswith("| gyroid")] == ["copy", "alias", "readinto", "fromfile"]
