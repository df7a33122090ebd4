"""Variants other than llvm_ad_rgb, in subprocesses (a variant switch reloads the
plugin modules): scalar_rgb renders isodirect (Phong and BSDF shading) and isoaov like
llvm_ad_rgb; isopath and multisample refuse scalar variants in one line (status 2 from
the command line); cuda_* without a GPU says so in one line."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, sys
import isomitsuba
isomitsuba.set_variant(sys.argv[1])
import mitsuba as mi, numpy as np
from isomitsuba.study.fields import ball
out = {}
for name, integrator in json.loads(sys.argv[2]).items():
    scene = mi.load_dict({"type": "scene", "integrator": integrator,
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, -4, 0],
                                                              target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 12, "height": 12,
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "stratified", "sample_count": 1, "jitter": False}},
        "light": {"type": "point", "position": [0, -4, 2], "intensity": 10},
        "b": {"type": "isosurface", "data": mi.TensorXf(ball(12)), "iso": 0.2,
              "to_world": mi.ScalarTransform4f().translate(-1).scale(2 / 11)}})
    out[name] = np.array(mi.render(scene)).tolist()
print("RESULT " + json.dumps(out))
'''

INTEGRATORS = {"phong": {"type": "isodirect", "shadows": False},
               "bsdf": {"type": "isodirect", "shading": "bsdf", "shadows": False},
               "aov": {"type": "isoaov", "aovs": "dd:depth,nn:normal"}}


def run(variant):
    proc = subprocess.run([sys.executable, "-c", CHILD, variant, json.dumps(INTEGRATORS)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    # Mitsuba's log (the scalar Python-integrator warning) may share the line
    line = [l for l in proc.stdout.splitlines() if "RESULT " in l][0]
    return {k: np.array(v) for k, v in json.loads(line.split("RESULT ", 1)[1]).items()}


@pytest.mark.slow
def test01_scalar_renders_like_llvm():
    scalar, llvm = run("scalar_rgb"), run("llvm_ad_rgb")
    for name in INTEGRATORS:
        assert scalar[name].max() > 0, name
        assert np.abs(scalar[name] - llvm[name]).max() < 1e-3, name


def cli(*args):
    return subprocess.run([sys.executable, "-m", "isomitsuba.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)


def scene_file(tmp_path, integrator):
    from isomitsuba.study.fields import ball
    np.save(tmp_path / "ball.npy", ball(12))
    xml = tmp_path / f"{integrator}.xml"
    xml.write_text(f"""<scene version="3.0.0">
    <integrator type="{integrator}"/>
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/>
        <integer name="height" value="8"/></film></sensor>
    <shape type="isosurface"><string name="filename" value="ball.npy"/>
        <float name="iso" value="0.2"/></shape>
</scene>""")
    return xml


@pytest.mark.slow
@pytest.mark.parametrize("integrator, message", [
    ("isopath", "isopath needs an llvm_* or cuda_* variant, not scalar_rgb"),
    ("multisample", "multisample renders whole wavefronts: it needs an llvm_* or cuda_* "
                    "variant, not scalar_rgb")])
def test02_scalar_refusals_are_one_line(tmp_path, integrator, message):
    proc = cli("render", scene_file(tmp_path, integrator), "-o", tmp_path / "o.exr",
               "-m", "scalar_rgb")
    assert proc.returncode == 2
    errors = [l for l in proc.stderr.splitlines() if "error" in l]
    assert len(errors) == 1 and message in errors[0], proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test03_cuda_without_gpu_is_one_line(tmp_path):
    import drjit as dr
    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("this machine has a CUDA device")
    proc = cli("render", scene_file(tmp_path, "isodirect"), "-o", tmp_path / "o.exr",
               "-m", "cuda_ad_rgb")
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("isomitsuba: error: variant cuda_ad_rgb needs an NVIDIA "
                                   "GPU with its CUDA driver, and Dr.Jit found none; use an "
                                   "llvm_* variant (e.g. llvm_ad_rgb) on this machine")
