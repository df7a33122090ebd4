"""Samples stored as read (issue 12, item 1): uint8, int8, uint16, int16, float16 and
float32 volumes keep their type in the :class:`~isomitsuba.volume.Volume` and in the
grid store's device buffer (1, 1, 2, 2, 2, 4 bytes per sample) and are widened to
float32 in registers; the values are exact in float32, so hits, normals and images are
bit-identical to the float32 path."""

import numpy as np
import pytest

from isomitsuba.grid import SAMPLE_BYTES
from isomitsuba.study.fields import ml_volume
from isomitsuba.study.rays import parallel_rays, shape_hits
from isomitsuba.volume import Volume

pytestmark = pytest.mark.usefixtures("variant")

TYPES = ["uint8", "int8", "uint16", "int16", "float16"]


def quantized(dtype, n=20):
    """Marschner-Lobb (n^3) mapped onto most of ``dtype``'s range and rounded to it."""
    f = ml_volume(n).astype(np.float64)                   # in [0, 1]
    if dtype == "float16":
        lo, hi = -3000.0, 60000.0                        # float16 rounding: not integers
    else:
        info = np.iinfo(dtype)
        lo, hi = info.min + 1.0, info.max - 1.0
    return np.round(lo + (hi - lo) * f).astype(dtype) if dtype != "float16" else \
        (lo + (hi - lo) * f).astype(np.float16)


def rays(n, count=48):
    return parallel_rays(1.0, n - 2.0, count, [0.2, 0.1, 1.0], -4.0)


def trace(mi, volume, iso, o, d, **kw):
    from isomitsuba.shape import IsoSurface
    shape = IsoSurface(volume, iso=iso, **kw)
    return (shape, *shape_hits(mi, shape, o, d))


@pytest.mark.parametrize("dtype", TYPES)
def test01_volume_keeps_the_type(dtype):
    a = quantized(dtype, 6)
    v = Volume(a)
    assert v.data.dtype == np.dtype(dtype) and v.data.flags.c_contiguous
    assert np.shares_memory(v.data, a) or not a.flags.c_contiguous
    big = Volume(a.astype(np.dtype(dtype).newbyteorder(">")))   # kept, native order
    assert big.data.dtype == np.dtype(dtype) and big.data.dtype.isnative
    np.testing.assert_array_equal(big.data, a)
    # others are converted to float32, float64 rounded to nearest
    assert Volume(a.astype(np.int32)).data.dtype == np.float32
    x = np.full((2, 2, 2), 0.1, np.float64)
    assert Volume(x).data.dtype == np.float32 and Volume(x).data[0, 0, 0] == np.float32(0.1)


@pytest.mark.parametrize("normals", ["exact", "grid", "smooth"])
@pytest.mark.parametrize("dtype", TYPES)
def test02_hits_and_normals_identical_to_float32(mi, dtype, normals):
    """t, normal, point and hit_error bit-identical to the same samples as float32,
    for every normal estimator; and the device buffer holds the stored type."""
    a = quantized(dtype)
    lo, hi = float(a.min()), float(a.max())
    iso = lo + 0.55 * (hi - lo) + 0.25
    o, d = rays(a.shape[0])
    s0, t0, n0, p0, e0 = trace(mi, a.astype(np.float32), iso, o, d, normals=normals)
    s1, t1, n1, p1, e1 = trace(mi, a, iso, o, d, normals=normals)
    assert s1._grid.dtype == dtype and s0._grid.dtype == "float32"
    hit = np.isfinite(t0)
    assert hit.sum() > 300
    assert np.array_equal(t0, t1)
    assert np.array_equal(n0[hit], n1[hit])
    assert np.array_equal(p0[hit], p1[hit])
    assert np.array_equal(e0, e1)


@pytest.mark.parametrize("traversal", ["dda", "octree", "nested", "march"])
def test03_every_traversal_reads_the_stored_type(mi, traversal):
    a = quantized("int16")
    iso = 0.5 * (float(a.min()) + float(a.max())) + 0.5
    o, d = rays(a.shape[0], 24)
    t0 = trace(mi, a.astype(np.float32), iso, o, d, traversal=traversal)[1]
    t1 = trace(mi, a, iso, o, d, traversal=traversal)[1]
    assert np.isfinite(t0).sum() > 50 and np.array_equal(t0, t1)


def test04_brainsmall_image_uint8_equals_float32(mi, brain):
    """BrainSmall rendered from its .den (uint8 samples, one byte each on the device)
    and from the same samples as a float32 tensor: bit-identical images, shadows on."""
    from isomitsuba.study import scenes
    from isomitsuba.volume import read_volume
    from isomitsuba.data import brainsmall_path
    assert read_volume(brainsmall_path()).data.dtype == np.uint8
    images = []
    for source in ({"filename": brainsmall_path()},
                   {"data": mi.TensorXf(np.asarray(brain, np.float32))}):
        scene = scenes.scene_dict(mi, 96, shadows=True)
        shape = scenes.brain_shape(mi, iso=40.5)
        del shape["filename"]
        scene["brain"] = {**shape, **source}
        images.append(np.array(mi.render(mi.load_dict(scene))))
    assert images[0].max() > 0.05
    assert np.array_equal(images[0], images[1])


UPLOAD_SCRIPT = r"""
import gc, json, sys
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
import drjit as dr
from isomitsuba.grid import upload_samples

def rss():  # anonymous pages only: file-backed ones may be evicted by other processes
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith("RssAnon:"))

upload_samples(np.ones(64, sys.argv[1]))              # warm up
n = 1 << 25
gc.collect()
before = rss()
a = np.ones(n, dtype=sys.argv[1])                      # writes every page
a[::7] = 3
buffer, name = upload_samples(a)
dr.eval(buffer)
dr.sync_thread()
gc.collect()
print(json.dumps({"added": rss() - before, "name": name, "type": type(buffer).__name__,
                  "width": dr.width(buffer)}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float16", "float32"])
def test05_device_bytes_per_sample(dtype):
    """The device buffer of 2^25 samples (256 x 256 x 512) holds SAMPLE_BYTES bytes per
    sample: by its type and width, and by resident memory, in a fresh process (no
    freed memory to reuse): the samples as read plus their upload add 0.9 .. 1.1 x
    that + 8 MiB (a float32 widening would add 4 bytes per sample more; on the LLVM
    backend the buffer maps the array's memory)."""
    import json
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", UPLOAD_SCRIPT, dtype], capture_output=True,
                         text=True, timeout=240)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    n = 1 << 25
    item = {"Float16": 2, "UInt": 4, "UInt32": 4, "Float": 4, "Float32": 4}[r["type"]]
    assert r["name"] == dtype
    assert r["width"] * item == n * SAMPLE_BYTES[dtype]
    print(f"{dtype}: {r['added'] / n:.3f} bytes per sample resident")
    assert 0.9 * n * SAMPLE_BYTES[dtype] <= r["added"] <= 1.1 * n * SAMPLE_BYTES[dtype] + (8 << 20)


def test06_widened_in_registers(mi):
    """Every stored type reads back exactly, at every position within a packed word,
    extremes of the type included."""
    from isomitsuba.grid import GridStore, upload_samples
    for dtype in TYPES:
        if dtype == "float16":
            a = np.array([-65504, 65504, 0, -1.5, 6e-5, 3, 2.5, -7, 1], np.float16)
        else:
            info = np.iinfo(dtype)
            a = np.array([info.min, info.max, 0, -1 if info.min else 1, 7, info.max - 1,
                          info.min + 1, 3, 5], dtype)
        buffer, name = upload_samples(a)
        grid = GridStore(values=buffer, shape_xyz=(len(a), 1, 1), dtype=name)
        got = np.array(grid.value(mi.UInt32(np.arange(len(a))), True))
        np.testing.assert_array_equal(got, a.astype(np.float32), err_msg=dtype)


def test07_every_float16_reads_back_exactly(mi):
    """float16 samples are gathered as packed 32-bit words and decoded in registers
    (``grid.half_to_float``): every finite half, normal, subnormal and both zeros, at
    both positions in a word, reads back as numpy's float32 of it, bit for bit."""
    from isomitsuba.grid import GridStore, upload_samples
    bits = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    halves = bits.view(np.float16)
    halves = halves[np.isfinite(halves)]                    # 63490 of them
    for a in (halves, np.roll(halves, 1)):                  # each at both word halves
        buffer, name = upload_samples(a)
        assert name == "float16"
        grid = GridStore(values=buffer, shape_xyz=(len(a), 1, 1), dtype=name)
        got = np.array(grid.value(mi.UInt32(np.arange(len(a))), True), np.float32)
        np.testing.assert_array_equal(got.view(np.uint32), a.astype(np.float32).view(np.uint32))
