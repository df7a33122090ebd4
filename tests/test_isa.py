"""The opt-in that re-targets Dr.Jit's kernels (``ISOMITSUBA_LLVM_ISA``, :mod:`isomitsuba.isa`).

Each case runs in a fresh process (the target is process-wide): the environment
variable re-targets the kernels to AVX2 / 8 lanes, the getters report it, a kernel's IR
says ``<8 x float>`` and ``"target-cpu"="znver3"``, its hash (the kernel-cache key)
differs from the native kernel's, and an iso-surface renders the same image as on the
native target. A bad name is refused with the names allowed.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.errors import ParameterError

pytestmark = pytest.mark.slow

AVX2 = "avx2" in open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else False

CHILD = textwrap.dedent(r"""
    import json, re, sys
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr, mitsuba as mi
    from isomitsuba import isa
    from isomitsuba.study import fields
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    x = dr.arange(mi.Float, 1000) * 0.5 + 1.25     # a kernel of its own
    dr.eval(x)
    k = [h for h in dr.kernel_history() if h["type"] == dr.KernelType.JIT][-1]
    ir = k["ir"].getvalue() if k.get("ir") is not None else ""
    vol = fields.ml_volume(17)
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "isodirect", "shadows": False},
        "sensor": {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at(
            origin=[40, -30, 30], target=[8, 8, 8], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1}},
        "light": {"type": "point", "position": [30, -30, 40], "intensity": {"type": "rgb", "value": 4000.0}},
        "shape": {"type": "isosurface", "data": mi.TensorXf(vol), "iso": 0.5}})
    img = np.array(mi.render(scene))
    # BrainSmall camera hits (the core benchmark's scene at 48^2), for the reference
    from isomitsuba.study import bench
    from isomitsuba.study.scenes import pixel_rays
    from isomitsuba.integrators import bridge
    b = bench.Bench(mi, dr, 48, 35.0, lambda line: None)
    bench.build_peers(b, [bench.ISO_DEFAULT], [])
    brain = b.scenes[bench.ISO_DEFAULT]
    surf = bridge.isosurfaces(brain)[0]
    rays = pixel_rays(mi, dr, brain.sensors()[0], 48)
    t = np.array(surf.ray_intersect_preliminary(rays).t, dtype=np.float64)
    hits = {"t": [float(v) if np.isfinite(v) else None for v in t],
            "o": np.array(rays.o, dtype=np.float64).T.tolist(),
            "d": np.array(rays.d, dtype=np.float64).T.tolist(),
            "to_grid": np.array(surf._grid_to_world_s.inverse().matrix).tolist()}
    print("RESULT " + json.dumps({"hits": hits, "target": isa.llvm_target(), "current": isa.current(),
        "describe": isa.describe(), "hash": k["hash"], "widths": sorted(set(re.findall(r"<(\d+) x float>", ir))),
        "cpu_attr": re.findall(r'"target-cpu"="([^"]*)"', ir)[:1], "img": img.ravel().tolist()}))
""")


def run_child(tmp_path, isa=None):
    env = dict(os.environ, HOME=str(tmp_path))       # an empty kernel cache: IR is kept
    env.pop("ISOMITSUBA_LLVM_ISA", None)
    if isa:
        env["ISOMITSUBA_LLVM_ISA"] = isa
    proc = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                          env=env, timeout=600)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise AssertionError(f"child failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")


@pytest.mark.skipif(not AVX2, reason="the CPU has no AVX2")
def test01_avx2_opt_in_retargets_kernels(tmp_path):
    native = run_child(tmp_path / "native")
    avx2 = run_child(tmp_path / "avx2", "avx2")
    assert native["current"] == "native"
    assert avx2["current"] == "avx2"
    assert avx2["target"]["width"] == 8
    assert avx2["target"]["cpu"] == "znver3"
    assert "+avx2" in avx2["target"]["features"].split(",")
    assert "-avx512f" in avx2["target"]["features"].split(",")
    assert avx2["describe"].startswith("AVX2, 8 lanes")
    # The kernel itself: 8-wide vectors, the target CPU in its attributes
    assert avx2["widths"] == ["8"]
    assert avx2["cpu_attr"] == ["znver3"]
    assert native["widths"] == [str(native["target"]["width"])]
    # Another target, another kernel hash: the caches cannot mix them
    if native["target"]["width"] != 8 or native["target"]["cpu"] != "znver3":
        assert avx2["hash"] != native["hash"]
    # The same image on both targets up to float32 rounding: the ISAs differ in their
    # reciprocal / power approximations (vrcp14ps vs vrcpps + Newton), not in the hits
    a, b = np.array(avx2["img"]), np.array(native["img"])
    assert b.max() > 0 and np.count_nonzero(b) > 100
    assert np.array_equal(a > 0, b > 0)                    # the same pixels hit
    assert np.allclose(a, b, rtol=1e-4, atol=1e-7)        # measured: 2.6e-5 at most


@pytest.mark.skipif(not AVX2, reason="the CPU has no AVX2")
def test02_avx2_hits_as_accurate_as_native(tmp_path):
    """On AVX2 kernels the camera rays round differently (Mitsuba's sensor code), so
    the hits are compared with the float64 reference on each target's own rays: the
    same bound as the core benchmark's (p99 <= 2e-5 cells), no hit/miss disagreement."""
    from isomitsuba import reference
    from isomitsuba.data import brainsmall_path
    from isomitsuba.volume import read_volume
    vol = read_volume(brainsmall_path()).data.astype(np.float32)
    for isa in (None, "avx2"):
        h = run_child(tmp_path / (isa or "native"), isa)["hits"]
        o, d, m = np.array(h["o"]), np.array(h["d"]), np.array(h["to_grid"])
        t = np.array([np.inf if v is None else v for v in h["t"]])
        ref = reference.first_hit_world(vol, 35.0, o, d, m)
        assert np.array_equal(np.isfinite(t), np.isfinite(ref)), isa
        both = np.isfinite(ref)
        assert both.sum() > 300
        err = np.abs(t[both] - ref[both]) * np.linalg.norm(d[both] @ m[:3, :3].T, axis=1)
        assert np.percentile(err, 99) <= 2e-5 and err.max() <= 1e-4, (isa, err.max())


def test03_bad_name_refused(variant):
    from isomitsuba import isa
    with pytest.raises(ParameterError, match='Invalid llvm ISA "avx3".*native, avx2'):
        isa.set_llvm_isa("avx3")
    assert isa.current() == "native"


EMBREE_CHILD = textwrap.dedent(r"""
    import json
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import isa
    before = isa.embree_config()
    # A mesh (Embree's triangles) and a sphere (Embree user geometry), 32^2
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "isodirect", "shadows": True},
        "sensor": {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at(
            origin=[0, -6, 2], target=[0, 0, 0], up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
            "sampler": {"type": "independent", "sample_count": 1}},
        "light": {"type": "point", "position": [3, -4, 5], "intensity": {"type": "rgb", "value": 60.0}},
        "cube": {"type": "cube", "to_world": mi.ScalarTransform4f().rotate([1, 1, 0], 30)},
        "ball": {"type": "sphere", "center": [1.6, 0, 0.8], "radius": 0.6}})
    img = np.array(mi.render(scene))
    print("RESULT " + json.dumps({"before": before, "after": isa.embree_config(),
        "describe": isa.describe_embree(), "kernels": isa.describe(), "img": img.ravel().tolist()}))
""")


def run_embree_child(isa_name):
    from isomitsuba import isa
    env = isa.child_env(isa_name)
    proc = subprocess.run([sys.executable, "-c", EMBREE_CHILD], capture_output=True,
                          text=True, env=env, timeout=600)
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:]), env
    raise AssertionError(f"child failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}")


@pytest.mark.skipif(not AVX2, reason="the CPU has no AVX2")
def test04_child_env_caps_embree(tmp_path, monkeypatch):
    """``child_env("avx2")`` preloads the shim built from ``embree_isa.c``: Embree's
    device gets ``max_isa=avx2`` after Mitsuba's own settings, the process says so, and
    the mesh and the sphere render as without the cap (the same pixels hit)."""
    from isomitsuba import isa
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))   # built afresh here
    capped, env = run_embree_child("avx2")
    assert env[isa.ENV] == "avx2" and env[isa.EMBREE_ENV] == "max_isa=avx2"
    assert Path(env["LD_PRELOAD"].split(":")[0]).parent == tmp_path / "cache" / "isomitsuba"
    assert capped["before"] == ""                      # shim loaded, no device yet
    assert capped["after"].startswith("threads=") and capped["after"].endswith(",max_isa=avx2")
    assert capped["describe"].startswith("Embree: capped at AVX2")
    assert capped["kernels"].startswith("AVX2, 8 lanes")
    native, env = run_embree_child("native")
    assert "LD_PRELOAD" not in env or "embree_isa-" not in env["LD_PRELOAD"]
    assert isa.ENV not in env and isa.EMBREE_ENV not in env
    assert native["before"] is None and native["after"] is None
    assert native["describe"].startswith("Embree: the CPU's widest ISA")
    a, b = np.array(capped["img"]), np.array(native["img"])
    assert np.count_nonzero(b) > 200
    assert np.array_equal(a > 0, b > 0)
    assert np.allclose(a, b, rtol=1e-4, atol=1e-6)


def test05_embree_shim_needs_a_compiler(tmp_path, monkeypatch):
    from isomitsuba import isa
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))      # nothing built there yet
    monkeypatch.setattr(isa.shutil, "which", lambda name: None)
    with pytest.raises(ParameterError, match="needs a C compiler.*apt-get install gcc"):
        isa.child_env("avx2")
    with pytest.raises(ParameterError, match='Invalid llvm ISA "avx3"'):
        isa.child_env("avx3")
    assert isa.embree_config() is None              # not preloaded into the test process
