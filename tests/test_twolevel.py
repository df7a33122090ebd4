"""The two-level skip structure of ``macrocell`` (``levels=2``, issue 12 item 3): the
iso-independent fine codes and the per-iso coarse distances are safe bounds, the
traversal is bit-identical to ``dda``, the clip box found coarse level first is the
flat scan's, and the parameters are checked.

Forced with ``levels=2`` on small volumes (the automatic choice takes it only above
``TWO_LEVEL_BRICKS`` fine bricks); ``tests/test_scale.py`` test05 checks it is in use,
and compiles nothing on an iso-value change, at 512^3."""

import numpy as np
import pytest

from isomitsuba.errors import ParameterError
from isomitsuba.study.fields import gyroid_ball
from isomitsuba.traversal.macrocell import (CODE_MAX, NEAR_RADII, TWO_LEVEL_BRICKS,
                                            Macrocell, MinMaxBricks, bound_codes,
                                            brick_minmax, coarse_size, coarsen_minmax,
                                            dilate_minmax, empty_distance,
                                            occupied_box, occupied_box_coarse_first,
                                            two_level_words)

DTYPES = ["uint8", "int8", "uint16", "int16", "float16", "float32"]


def field(n, dtype, seed=0):
    """A gyroid ball on ``n``^3 nodes in ``dtype``, shifted to the type's range, and
    an iso-value in it: (volume, iso)."""
    v = gyroid_ball(n, np.float32)            # 0 .. 200, zero level 100
    if dtype in ("int8", "int16"):
        v = v - 100
    if dtype == "int8":
        v = np.clip(v, -127, 100)
    v = v + np.random.default_rng(seed).normal(0, 3, v.shape).astype(np.float32)
    info = np.iinfo(dtype) if np.dtype(dtype).kind in "iu" else None
    if info is not None:
        v = np.clip(np.round(v), info.min, info.max)
    return v.astype(dtype), (0.5 if dtype in ("int8", "int16") else 100.5)


def brute_occupied(mins, maxs, iso):
    return (mins <= np.float32(iso)) & (maxs >= np.float32(iso))


# ------------------------------------------------------------------ codes ---------------

@pytest.mark.parametrize("dtype", DTYPES)
def test01_codes_are_safe_and_exact_for_integers(dtype):
    """Every fine brick whose [min, max] holds the iso-value passes the kernel's code
    test (own codes), and so does every brick within NEAR_RADIUS of one (the
    surrounding cube's codes): the codes never skip a brick holding the surface. For
    integer samples the own-code test is exact (no extra bricks)."""
    v, iso0 = field(23, dtype)
    mins, maxs = brick_minmax(v, 2)
    codes = bound_codes(float(mins.min()), float(maxs.max()), np.dtype(dtype).kind in "iu")
    words = two_level_words(mins, maxs, codes).reshape(mins.shape)
    own = words & np.uint64(0xFFFFFFFF)
    cubes = [(words >> np.uint64(32 + 16 * c)) & np.uint64(0xFFFF) for c in (0, 1)]
    leapt = 0
    for iso in (iso0, iso0 + 7.25, iso0 - 11.5, float(mins.min()) + 0.25):
        q_lo, q_hi = codes.iso_codes(iso)
        passes = ((own & CODE_MAX) <= q_lo) & ((own >> np.uint64(16)) >= q_hi)
        truth = brute_occupied(mins, maxs, iso)
        assert truth.any()
        assert np.all(passes[truth])
        if np.dtype(dtype).kind in "iu":
            assert np.array_equal(passes, truth), (dtype, iso)
        # a cube around a brick (8-bit codes) may hold iso where a brick within its
        # radius does: only then may the kernel not leap it
        b = codes.byte_shift
        for r, w in zip(NEAR_RADII, cubes):
            near = np.zeros_like(truth)
            for k, j, i in np.argwhere(truth):
                near[max(k - r, 0):k + r + 1, max(j - r, 0):j + r + 1,
                     max(i - r, 0):i + r + 1] = True
            cube = (((w & np.uint64(0xFF)) <= (q_lo >> b))
                    & ((w >> np.uint64(8)) >= (q_hi >> b)))
            assert np.all(cube[near]), (dtype, iso, r)
            leapt += int((~cube).sum())
    assert leapt > 0                                 # the cubes do leap somewhere


def test02_dilate_and_coarsen_brute_force():
    rng = np.random.default_rng(3)
    for shape in [(7, 9, 5), (16, 3, 11), (1, 4, 4)]:
        mins = rng.random(shape).astype(np.float32)
        maxs = mins + rng.random(shape).astype(np.float32)
        for r in (1, 2):
            dmin, dmax = dilate_minmax(mins, maxs, r)
            for k, j, i in np.ndindex(shape):
                sl = (slice(max(k - r, 0), k + r + 1), slice(max(j - r, 0), j + r + 1),
                      slice(max(i - r, 0), i + r + 1))
                assert dmin[k, j, i] == mins[sl].min() and dmax[k, j, i] == maxs[sl].max()
    # coarser bricks from finer ones equal the bricks built from the samples
    for shape in [(9, 6, 13), (17, 16, 5), (33, 20, 40)]:
        v = rng.normal(size=shape).astype(np.float32)
        for fine, coarse in ((1, 4), (2, 8), (2, 4), (4, 16)):
            cm = coarsen_minmax(*brick_minmax(v, fine), coarse // fine)
            ref = brick_minmax(v, coarse)
            assert np.array_equal(cm[0], ref[0]) and np.array_equal(cm[1], ref[1])
        cache = MinMaxBricks(v)
        cache(2)
        assert np.array_equal(cache(8)[1], brick_minmax(v, 8)[1])


def test03_coarse_distance_is_a_safe_lower_bound():
    """The per-iso coarse distance of every coarse brick is at most its Chebyshev
    distance (in coarse bricks) to the nearest coarse brick that holds a fine brick
    holding the iso-value: a leap never crosses the surface."""
    v, iso0 = field(61, "float32", seed=4)
    fine = brick_minmax(v, 2)
    for c in (8, 16):
        cmins, cmaxs = coarsen_minmax(*fine, c // 2)
        for iso in (iso0, iso0 + 30.0, 199.0):
            dist = empty_distance(cmins, cmaxs, iso).astype(int)
            f = c // 2
            holds = np.zeros(cmins.shape, bool)
            for k, j, i in np.argwhere(brute_occupied(*fine, iso)):
                holds[k // f, j // f, i // f] = True
            pts = np.argwhere(holds)
            for idx in np.ndindex(dist.shape):
                true = np.abs(pts - np.array(idx)).max(axis=1).min() if len(pts) else 99
                assert dist[idx] <= true, (c, iso, idx)


# ------------------------------------------------------------------ clip box ------------

@pytest.mark.parametrize("shape", [(64, 64, 64), (41, 75, 58), (130, 17, 9)])
def test04_clip_box_coarse_first_equals_flat(shape):
    """The clip box from the coarse bricks first is the flat scan's, for iso-values
    across the range (surface everywhere, at one brick only, nowhere)."""
    rng = np.random.default_rng(5)
    v = np.zeros(shape, np.float32)
    z, y, x = (np.indices(shape).astype(np.float32) / np.array(shape)[:, None, None, None])
    v[:] = 100 * (x + 0.5 * y * y + 0.3 * z) + rng.normal(0, 2, shape)
    v[shape[0] // 2, 3, shape[2] - 2] = 1000.0          # one far brick only: iso 900
    mins, maxs = brick_minmax(v, 2)
    for coarse in (8, 16):
        cm = coarsen_minmax(mins, maxs, coarse // 2)
        for iso in list(np.linspace(v.min() + 0.1, v.max() - 0.1, 17)) + [900.0, 5000.0]:
            flat = occupied_box(mins, maxs, iso, 2, shape[::-1])
            assert occupied_box_coarse_first(mins, maxs, *cm, coarse // 2, iso, 2,
                                             shape[::-1]) == flat, (coarse, iso)


# ------------------------------------------------------------------ parameters ----------

def test05_parameters():
    t = Macrocell()
    assert (t.brick, t.levels, t.coarse) == (2, "auto", "auto")
    assert Macrocell(levels="2", coarse="16").levels == 2
    for key, bad in [("levels", "3"), ("levels", "two"), ("coarse", "12"),
                     ("coarse", "1"), ("brick", "3")]:
        with pytest.raises(ParameterError, match=key):
            Macrocell(**{key: bad})
    with pytest.raises(ParameterError, match="coarse"):
        Macrocell(levels=2, brick=8, coarse=8).build(np.zeros((9, 9, 9), np.float32),
                                                     MinMaxBricks(np.zeros((9, 9, 9))))
    # automatic: one level up to TWO_LEVEL_BRICKS fine bricks, two above
    small = np.zeros((65, 65, 65), np.float32)
    t.build(small, MinMaxBricks(small))
    assert not t.two_level and 32 ** 3 <= TWO_LEVEL_BRICKS
    assert coarse_size((512, 512, 512), 2) == 8 and coarse_size((1024,) * 3, 2) == 16
    assert coarse_size((128, 128, 84), 4) == 16


# ------------------------------------------------------------------ images --------------

@pytest.mark.parametrize("dtype", DTYPES)
def test06_bit_identical_to_dda(mi, dr, dtype):
    """Forced two levels (coarse 8 and 16) find the same hits as dda, bit for bit, for
    random rays through a gyroid ball of every stored type at three iso-values."""
    from isomitsuba.shape import IsoSurface
    from isomitsuba.traversal import make_traversal
    v, iso0 = field(45, dtype, seed=6)
    rng = np.random.default_rng(7)
    o = rng.uniform(-20, 65, (40000, 3)).astype(np.float32)
    d = (rng.uniform(0, 44, (40000, 3)) - o).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    shapes = {"dda": IsoSurface(v, iso=iso0, traversal="dda")}
    for c in (8, 16):
        shapes[c] = IsoSurface(v, iso=iso0, traversal=make_traversal(
            "macrocell", levels=2, coarse=c))
        assert shapes[c].grid_traversal.two_level
    for iso in (iso0, iso0 + 9.0, iso0 - 13.0):
        ts = {}
        for key, s in shapes.items():
            s.set_iso(iso)
            pi = s.ray_intersect_preliminary(ray)
            ts[key] = (np.array(pi.t), np.array(pi.prim_index))
        assert np.isfinite(ts["dda"][0]).sum() > 4000
        for c in (8, 16):
            assert ts[c][0].tobytes() == ts["dda"][0].tobytes(), (dtype, iso, c)
            assert ts[c][1].tobytes() == ts["dda"][1].tobytes(), (dtype, iso, c)


@pytest.mark.slow
def test07_brain_images_bit_identical(mi, dr, brain):
    """BrainSmall rendered with two levels forced, every cell method: the same image
    as dda, bit for bit (the render matrix's check, for levels=2)."""
    from isomitsuba.cell import METHODS
    from isomitsuba.study import scenes
    for method in METHODS:
        imgs = []
        for props in ({"traversal": "dda"}, {"traversal": "macrocell", "levels": "2"}):
            sc = scenes.scene_dict(mi, 24, shadows=True)
            sc["iso"] = scenes.brain_shape(mi, iso=40.0, method=method, **props)
            imgs.append(np.array(mi.render(mi.load_dict(sc), seed=0), np.float32))
        assert imgs[0].max() > 0
        assert imgs[0].tobytes() == imgs[1].tobytes(), method


SCALAR_CHILD = r"""
import sys
import numpy as np
import isomitsuba
isomitsuba.set_variant("scalar_rgb")
import mitsuba as mi
from isomitsuba.shape import IsoSurface
from isomitsuba.study.fields import gyroid_ball
from isomitsuba.traversal import make_traversal
rng = np.random.default_rng(8)
for dt in (np.uint16, np.float32):
    v = gyroid_ball(24, dt)
    a = IsoSurface(v, iso=100.5, traversal="dda")
    b = IsoSurface(v, iso=100.5, traversal=make_traversal("macrocell", levels=2))
    assert b.grid_traversal.two_level
    hits = 0
    for i in range(200):
        o = rng.uniform(-5, 28, 3)
        d = rng.uniform(0, 23, 3) - o
        ray = mi.Ray3f(mi.Point3f(*o), mi.Vector3f(*d))
        ta = a.ray_intersect_preliminary(ray).t
        tb = b.ray_intersect_preliminary(ray).t
        assert ta == tb or (np.isinf(ta) and np.isinf(tb)), (dt, i, ta, tb)
        hits += bool(np.isfinite(ta))
    assert hits > 100, hits
print("OK")
"""


@pytest.mark.slow
def test08_scalar_variant():
    """Two levels in a scalar variant (one ray at a time, numpy words): the same hits
    as dda (a fresh interpreter: switching variants would disturb the llvm tests)."""
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", SCALAR_CHILD], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]


@pytest.mark.parametrize("shape,brick,coarse", [((2, 40, 37), 2, 8), ((3, 3, 3), 2, 4),
                                                 ((33, 9, 70), 4, 16), ((17, 65, 5), 2, 32)])
def test09_odd_shapes_bit_identical_to_dda(mi, dr, shape, brick, coarse):
    """Thin, tiny and uneven grids (one brick along an axis, partial last bricks,
    coarse bricks larger than the grid), other brick and coarse sizes: the same hits
    as dda."""
    from isomitsuba.shape import IsoSurface
    from isomitsuba.traversal import make_traversal
    rng = np.random.default_rng(9)
    z, y, x = (np.indices(shape).astype(np.float32) / np.array(shape)[:, None, None, None])
    v = (np.sin(7 * x) + np.cos(5 * y) * np.sin(3 * z) + rng.normal(0, 0.2, shape)
         ).astype(np.float32)
    n = np.array(shape[::-1], np.float32)
    o = rng.uniform(-0.3, 1.3, (20000, 3)).astype(np.float32) * n
    d = (rng.uniform(0, 1, (20000, 3)).astype(np.float32) * n - o)
    ray = mi.Ray3f(mi.Point3f(o.T), mi.Vector3f(d.T))
    a = IsoSurface(v, iso=0.1, traversal="dda")
    b = IsoSurface(v, iso=0.1, traversal=make_traversal("macrocell", brick=brick,
                                                        levels=2, coarse=coarse))
    assert b.grid_traversal.two_level
    for iso in (0.1, -0.6, 0.9):
        a.set_iso(iso)
        b.set_iso(iso)
        ta = np.array(a.ray_intersect_preliminary(ray).t)
        tb = np.array(b.ray_intersect_preliminary(ray).t)
        assert np.isfinite(ta).sum() > 100
        assert ta.tobytes() == tb.tobytes(), (shape, iso)
