"""Traversal loops are bounded by construction: an explicit step budget ends a lane that
is still walking with "no hit" and counts it (``IsoSurface.traversal_exhausted``).

The budget (``traversal.dda.step_budget``, ``traversal.march.step_budget``) is twice the
most iterations a correct walk can take (one per grid plane crossed, or one per march
sample) plus 8, so it is never reached on a correct step: test01 measures the largest
walk against it. test02 shows that a lane which reaches it ends with no hit and is
counted; test03 and test04 break the step on purpose (the DDA exit tie-break made
strict, which used to hang the suite; a march step of 0) and show that the loop ends
anyway, in a child process with a timeout.

Grid space: node (i, j, k) = data[k, j, i] at the point (i, j, k); BrainSmall is
128 x 128 x 84 nodes.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.data import brainsmall_path
from isomitsuba.study.rays import brain_rays

REPO = Path(__file__).resolve().parent.parent

TRAVERSALS = [dict(traversal="dda"), dict(traversal="macrocell"),
              dict(traversal="macrocell", brick=8), dict(traversal="octree"),
              dict(traversal="nested"), dict(traversal="march"),
              dict(traversal="march", step=0.1)]


def rays_with_ties(n=8000, ties=1000, seed=7):
    """Rays at BrainSmall from 150 cells away, plus axis-parallel and diagonal rays
    along node lines (exit ties on every step): (o, d) float32, (n + ties, 3)."""
    rng = np.random.default_rng(seed)
    o, d = brain_rays(rng, n, spread=60)
    o_tie = np.stack([np.full(ties, -5.0), rng.integers(0, 127, ties),
                      rng.integers(0, 83, ties)], 1)
    d_tie = np.stack([np.ones(ties), rng.choice([0, 1, -1], ties),
                      rng.choice([0, 1, -1], ties)], 1)
    return (np.concatenate([o, o_tie]).astype(np.float32),
            np.concatenate([d, d_tie]).astype(np.float32))


@pytest.fixture(scope="module")
def surfaces(mi):
    from isomitsuba.shape import IsoSurface
    o, d = rays_with_ties()
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    return lambda **kw: IsoSurface({"filename": brainsmall_path(), **kw}), ray


@pytest.mark.parametrize("kw", TRAVERSALS, ids=lambda kw: "-".join(map(str, kw.values())))
def test01_budget_is_never_reached_on_correct_steps(surfaces, kw):
    """Measured (9000 rays, 3 iso-values): the longest walk takes <= 0.31 of the budget
    for every traversal (dda 0.29, march 0.31, leaping ones <= 0.19); asserted: no lane
    exhausted and every walk under half the budget."""
    make, ray = surfaces
    for iso in (30.5, 65.5, 120.5):
        surf = make(iso=iso, **kw)
        steps = np.array(surf.traversal_steps(ray))
        assert not np.array(surf.traversal_exhausted(ray)).any()
        assert steps.max() < surf.step_budget / 2, (iso, steps.max(), surf.step_budget)
        assert steps.max() > 20          # the rays do walk through the grid


@pytest.mark.parametrize("kw", [dict(traversal="dda"), dict(traversal="macrocell"),
                                dict(traversal="march")], ids=lambda kw: kw["traversal"])
def test02_budget_ends_the_walk_with_no_hit_and_counts_it(surfaces, mi, dr, kw):
    """With the budget cut to 12 iterations, exactly the lanes that needed more end
    with no hit (t = inf), 12 steps and ``traversal_exhausted`` set; the others keep
    their hit bit for bit."""
    make, ray = surfaces
    surf = make(iso=65.5, **kw)
    t_full = np.array(surf.ray_intersect_preliminary(ray).t)
    steps_full = np.array(surf.traversal_steps(ray))
    surf._budget = dr.opaque(mi.UInt32, 12)
    t = np.array(surf.ray_intersect_preliminary(ray).t)
    steps = np.array(surf.traversal_steps(ray))
    exhausted = np.array(surf.traversal_exhausted(ray))
    # A lane whose walk ends on its 12th step (hit or exit) is not exhausted
    cut = steps_full > 12
    assert 100 < cut.sum() < len(cut) - 100
    assert np.array_equal(exhausted, cut)
    assert np.isinf(t[cut]).all() and (steps[cut] == 12).all()
    assert np.array_equal(t[~cut], t_full[~cut])
    assert np.array_equal(steps[~cut], steps_full[~cut])


# A child process: the DDA with its exit tie-break made strict (a tie of x with another
# axis then advances no axis: the step stalls), on rays along node diagonals (ties on
# every step). Prints the exhausted count, the budget and the steps / t of exhausted lanes.
STALLED_DDA = textwrap.dedent("""
    import json, sys, tempfile, types
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import shape
    from isomitsuba.traversal import dda
    src = open(dda.__file__).read()
    good = "exit_x = (tx <= ty) & (tx <= tz)"
    assert src.count(good) == 1, "the DDA exit test moved: update test_bounds.py"
    # dr.syntax reads the function's source from its file: the mutant needs its own
    path = tempfile.mkdtemp() + "/dda_strict_tie.py"
    open(path, "w").write(src.replace(good, good.replace("<=", "<")))
    mod = types.ModuleType(dda.__name__)
    mod.__file__, mod.__package__ = path, dda.__package__
    exec(compile(open(path).read(), path, "exec"), mod.__dict__)
    dda.first_cell = mod.first_cell        # what every cell traversal calls
    data = np.fromfunction(lambda z, y, x: x + y + z, (8, 8, 8)).astype(np.float32)
    surf = shape.IsoSurface({"data": data, "iso": 10.5, "traversal": "dda"})
    o = np.array([[-1, -1, -1], [-1, -1, 0.5], [-1, 0.5, -1]], np.float32)   # one per row
    d = np.array([[1, 1, 1], [1, 1, 0], [1, 0, 1]], np.float32)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    ex = np.array(surf.traversal_exhausted(ray))
    print(json.dumps({"exhausted": int(ex.sum()), "budget": surf.step_budget,
                      "steps": np.array(surf.traversal_steps(ray))[ex].tolist(),
                      "t": [str(v) for v in np.array(
                          surf.ray_intersect_preliminary(ray).t)[ex]]}))
""")

STALLED_MARCH = textwrap.dedent("""
    import json
    import numpy as np
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import mitsuba as mi
    from isomitsuba import shape
    data = np.fromfunction(lambda z, y, x: x, (8, 8, 8)).astype(np.float32)
    surf = shape.IsoSurface({"data": data, "iso": 5.5, "traversal": "march"})
    surf.grid_traversal.step = 0.0        # samples never advance
    ray = mi.Ray3f(mi.Point3f([-1.0] * 4, [1.5, 2.5, 3.5, 4.5], [3.5] * 4),
                   mi.Vector3f(1, 0, 0))
    ex = np.array(surf.traversal_exhausted(ray))
    print(json.dumps({"exhausted": int(ex.sum()), "budget": surf.step_budget,
                      "steps": np.array(surf.traversal_steps(ray))[ex].tolist(),
                      "t": [str(v) for v in np.array(
                          surf.ray_intersect_preliminary(ray).t)[ex]]}))
""")


def _run_child(script, timeout=60):
    try:
        done = subprocess.run([sys.executable, "-c", script], capture_output=True,
                              text=True, timeout=timeout, cwd=REPO)
    except subprocess.TimeoutExpired:
        pytest.fail(f"a stalled step looped for {timeout} s: the step budget does not "
                    f"bound the traversal loop")
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test03_a_stalled_dda_step_ends_at_the_budget():
    """Field x + y + z on 8^3 nodes, iso 10.5; rays along node diagonals d = (1, 1, 1),
    (1, 1, 0), (1, 0, 1) (e.g. o = (-1, 0.5, -1)) exit every cell through an edge or a
    vertex, an x tie. With the tie-break made strict no axis advances: without the budget the call never
    returns (the suite hung on this mutation); with it, every lane ends after exactly
    ``step_budget`` iterations, with no hit, counted."""
    out = _run_child(STALLED_DDA)
    assert out["exhausted"] == 3, out
    assert out["steps"] == [out["budget"]] * 3
    assert out["t"] == ["inf"] * 3


def test04_a_zero_march_step_ends_at_the_budget():
    """Field x on 8^3 nodes, iso 5.5, four rays along +x; the march step set to 0 after
    construction (the parameter refuses it), so samples never advance: every lane ends
    after ``step_budget`` samples with no hit, counted."""
    out = _run_child(STALLED_MARCH)
    assert out["exhausted"] == 4, out
    assert out["steps"] == [out["budget"]] * 4
    assert out["t"] == ["inf"] * 4
