"""The shape in a scalar variant (one ray at a time), in a subprocess.

Switching the variant reloads isomitsuba's plugin modules, which would disturb the
llvm tests sharing this interpreter, so the checks run in a fresh interpreter. They hold
the scalar results to the float64 reference and to the llvm results for the same rays.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.data import brainsmall_path
from isomitsuba.reference import first_hit

REPO = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, sys
import numpy as np
import isomitsuba
isomitsuba.set_variant(sys.argv[1])
import mitsuba as mi
from isomitsuba.shape import IsoSurface
from isomitsuba.integrators import bridge
rays = json.loads(sys.argv[2])
iso = IsoSurface({"filename": "brainsmall.den", "iso": 35.5})
out = {"t": [], "n": []}
for o, d in rays:
    ray = mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    out["t"].append(float(np.array(pi.t).ravel()[0]))
    out["n"].append(np.array(si.n, dtype=float).ravel().tolist())
# A native sphere in front of the iso-surface, through the bridge
scene = mi.load_dict({"type": "scene",
                      "iso": {"type": "isosurface", "filename": "brainsmall.den", "iso": 35.5},
                      "ball": {"type": "sphere", "center": [63.5, 10, 41.5], "radius": 3}})
ray = mi.Ray3f(mi.Point3f(63.5, -100, 41.5), mi.Vector3f(0, 1, 0))
si = bridge.ray_intersect(scene, ray, bridge.isosurfaces(scene))
out["sphere_t"] = float(np.array(si.t).ravel()[0])
print("RESULT " + json.dumps(out))
'''


def run(variant, rays):
    proc = subprocess.run([sys.executable, "-c", CHILD, variant, json.dumps(rays)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][0]
    return json.loads(line[7:])


@pytest.mark.slow
def test01_scalar_matches_reference_and_llvm():
    brainsmall_path()                        # skips nothing: fails clearly if data missing
    rng = np.random.default_rng(3)
    centre = np.array([63.5, 63.5, 41.5])
    u = rng.normal(size=(24, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = (centre + 120 * u).astype(np.float32)
    d = (centre + rng.uniform(-30, 30, (24, 3)) - o).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = [(oi.tolist(), di.tolist()) for oi, di in zip(o, d)]
    scalar, llvm = run("scalar_rgb", rays), run("llvm_ad_rgb", rays)

    t_ref = first_hit(np.fromfile(brainsmall_path(), np.uint8, offset=62)
                      .reshape(84, 128, 128).astype(np.float32), 35.5,
                      o.astype(np.float64), d.astype(np.float64))
    t_s, t_l = np.array(scalar["t"]), np.array(llvm["t"])
    assert np.array_equal(np.isfinite(t_s), np.isfinite(t_ref))
    assert np.isfinite(t_ref).sum() >= 12               # the rays do hit the head
    hit = np.isfinite(t_ref)
    # Same float32 arithmetic in both variants; the reference bound as in test_shape
    assert np.abs(t_s[hit] - t_ref[hit]).max() < 1e-4
    assert np.abs(t_s[hit] - t_l[hit]).max() < 1e-4
    n_s, n_l = np.array(scalar["n"])[hit], np.array(llvm["n"])[hit]
    assert np.abs(n_s - n_l).max() < 1e-4
    # The native sphere (front at y = 7) occludes the head in both variants
    assert scalar["sphere_t"] == pytest.approx(107.0, abs=1e-4)
    assert llvm["sphere_t"] == pytest.approx(107.0, abs=1e-4)


@pytest.mark.slow
def test02_multisample_and_subpixel_refuse_scalar_variants():
    """The wavefront-only plugins say so in scalar variants instead of failing later."""
    code = (
        "import isomitsuba; isomitsuba.set_variant('scalar_rgb')\n"
        "import mitsuba as mi\n"
        "for t in ('multisample', 'subpixel'):\n"
        "    try:\n"
        "        mi.load_dict({'type': t}); print(t, 'loaded')\n"
        "    except Exception as e:\n"
        "        print(t, 'refused:', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO).stdout
    for t in ("multisample", "subpixel"):
        assert f"{t} refused:" in out and "needs an llvm_* or cuda_* variant" in out, out
