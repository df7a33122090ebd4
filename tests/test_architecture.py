"""The recipes of docs/architecture.md, each carried out here and rendered.

Every test adds one component the way the recipe says (one class and one registry line,
through ``monkeypatch`` so that the registry is restored afterwards), loads a scene that
names it, renders, and checks the result against a built-in component:

- test01: a cell method (``bisection``: sign test, then bisection on the cell's cubic),
  with a parameter of its own accepted as a scene key, under a cell traversal and the
  stepping one;
- test02: a traversal (``onelevel``: one min-max level of ``size``^3-cell bricks), which
  as an exact traversal renders bit-identical to ``dda``;
- test03: a normal estimator (``central``: central differences of the interpolant),
  with something precomputed, against ``exact`` normals;
- test04: a volume reader (``.toy``), read through the shape's ``filename``;
- test05: an integrator (``isodepth``: the first hit's distance), through the bridge;
- test06, test07: the registries import without a Mitsuba variant; the two spellings of
  the BrainSmall placement agree;
- test08: ``scripts/render_matrix.py --compare`` (the refactoring check) fails on one
  changed ulp and on a missing image.
"""

import subprocess
import sys

import numpy as np
import pytest

from isomitsuba.study.fields import ball

pytestmark = pytest.mark.usefixtures("variant")

N = 24                                           # ball() nodes per axis


def ball_scene(mi, res=24, integrator=None, **shape):
    """A unit ball (``ball(N)`` placed on [-1, 1]^3) seen from 4 units along -y."""
    place = mi.ScalarTransform4f().translate(-1).scale(2 / (N - 1))
    return mi.load_dict({
        "type": "scene",
        "integrator": integrator or {"type": "isodirect", "shading": "phong"},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, -4, 0],
                                                              target=[0, 0, 0], up=[0, 0, 1]),
                   "sampler": {"type": "independent", "sample_count": 1},
                   "film": {"type": "hdrfilm", "width": res, "height": res,
                            "rfilter": {"type": "box"}}},
        "light": {"type": "point", "position": [2, -4, 3], "intensity": 30},
        "iso": {"type": "isosurface", "iso": 0.0, "to_world": place,
                "bsdf": {"type": "diffuse"}, **({"data": mi.TensorXf(ball(N))}
                                                 if "filename" not in shape else {}),
                **shape},
    })


def render(mi, **kw):
    return np.array(mi.render(ball_scene(mi, **kw), seed=0), dtype=np.float32)


def hits(mi, **shape):
    """t and normals of rays through the image plane at the ball (the shape directly)."""
    scene = ball_scene(mi, **shape)
    iso = scene.shapes()[0].isosurface
    g = np.linspace(-0.6, 0.6, 9)
    x, z = np.meshgrid(g, g)
    o = np.stack([x.ravel(), np.full(x.size, -4.0), z.ravel()]).astype(np.float32)
    ray = mi.Ray3f(mi.Point3f(o), mi.Vector3f(0, 1, 0))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    return np.array(pi.t, np.float64), np.array(si.n, np.float64).T


# ------------------------------------------------------------------ a cell method -------

def test01_a_cell_method(mi, monkeypatch):
    import drjit as dr

    from isomitsuba import cell
    from isomitsuba.cell.base import Method
    from isomitsuba.cell.cubic import eval_cubic
    from isomitsuba.cell.roots import brackets

    class Bisection(Method):
        """Sign change between the cell's entry and exit, then ``halvings`` bisections."""
        name = "bisection"
        parameters = {"halvings": 20}

        def bracket(self, k, s0, s1, f0, f1):
            return brackets(f0, f1), s0, s1

        def refine(self, k, lo, hi, margin=0.0):
            f_lo = eval_cubic(k, lo)
            for _ in range(self.halvings):       # a small fixed count, unrolled
                mid = 0.5 * (lo + hi)
                f_mid = eval_cubic(k, mid)
                left = brackets(f_lo, f_mid)
                lo, f_lo = dr.select(left, lo, mid), dr.select(left, f_lo, f_mid)
                hi = dr.select(left, mid, hi)
            return 0.5 * (lo + hi)

    monkeypatch.setitem(cell.METHODS, "bisection", Bisection)
    t_ref, _ = hits(mi, method="marmitt")
    for traversal in ("macrocell", "march"):
        t, _ = hits(mi, method="bisection", halvings=20, traversal=traversal)
        assert np.array_equal(np.isfinite(t), np.isfinite(t_ref)), traversal
        assert np.isfinite(t_ref).sum() > 40
        ok = np.isfinite(t)
        assert np.abs(t[ok] - t_ref[ok]).max() < 1e-4, traversal
    # Its parameter is a scene key now, checked by make_method like the built-ins'
    assert render(mi, method="bisection", halvings=8).max() > 0
    with pytest.raises(RuntimeError, match=r'unknown parameter "halving"'):
        render(mi, method="bisection", halving=8)


# ------------------------------------------------------------------ a traversal ---------

def test02_a_traversal(mi, monkeypatch):
    from isomitsuba import traversal
    from isomitsuba.errors import ParameterError
    from isomitsuba.traversal.pyramid import PyramidTraversal

    class OneLevel(PyramidTraversal):
        """Leaps over empty bricks of ``size``^3 cells: a pyramid of one level."""
        name = "onelevel"
        parameters = {"size": 4}

        @classmethod
        def parse(cls, name, value):
            size = int(value)
            if size < 2 or size & (size - 1):
                raise ParameterError(f"isosurface: size must be a power of two >= 2, "
                                     f"got {value}")
            return size

        def sizes(self):
            return (self.size,)

    monkeypatch.setitem(traversal.TRAVERSALS, "onelevel", OneLevel)
    dda = render(mi, traversal="dda", normals="smooth")
    for size in (2, 8):
        img = render(mi, traversal="onelevel", size=size, normals="smooth")
        assert img.max() > 0 and img.tobytes() == dda.tobytes(), size
    with pytest.raises(RuntimeError, match=r"size must be a power of two >= 2, got 3"):
        render(mi, traversal="onelevel", size=3)
    # Fewer loop steps than the plain DDA: it does skip
    scene = ball_scene(mi, traversal="onelevel", size=4)
    iso = scene.shapes()[0].isosurface
    ray = mi.Ray3f(mi.Point3f(0.9, -4, 0.9), mi.Vector3f(0, 1, 0))
    steps = int(np.array(iso.traversal_steps(ray))[0])
    plain = ball_scene(mi, traversal="dda").shapes()[0].isosurface
    assert steps < int(np.array(plain.traversal_steps(ray))[0])


# ------------------------------------------------------------------ a normal estimator --

def test03_a_normal_estimator(mi, monkeypatch):
    from isomitsuba import normals
    from isomitsuba.normals.base import NormalEstimator

    class Central(NormalEstimator):
        """Central differences of the trilinear interpolant, step ``h`` cells."""
        name = "central"

        def precompute(self, values):
            # Nothing it needs, but it asks for the grid store's gradient slot to prove
            # precompute's path: stored and uploaded once per volume
            return {"gradients": np.zeros(values.shape + (3,), np.float32)}

        def gradient(self, grid, cell, u, p_grid, iso, active):
            h = 0.25
            f = lambda dx, dy, dz: grid.sample(p_grid + type(p_grid)(dx, dy, dz), active)
            return ((f(h, 0, 0) - f(-h, 0, 0)) / (2 * h),
                    (f(0, h, 0) - f(0, -h, 0)) / (2 * h),
                    (f(0, 0, h) - f(0, 0, -h)) / (2 * h))

    monkeypatch.setitem(normals.NORMALS, "central", Central)
    t_ref, n_ref = hits(mi, normals="exact")
    t, n = hits(mi, normals="central")
    ok = np.isfinite(t)
    assert np.array_equal(t[ok], t_ref[ok])           # normals do not move hits
    cos = np.sum(n[ok] * n_ref[ok], axis=1)
    assert cos.min() > np.cos(np.radians(5))
    # Outward (the ball is higher inside): the normal faces the camera at -y
    assert np.all(n[ok][:, 1] < 0)
    iso = ball_scene(mi, normals="central").shapes()[0].isosurface
    assert iso._grid.gradients is not None
    assert render(mi, normals="central").max() > 0


# ------------------------------------------------------------------ a reader ------------

def test04_a_reader(mi, monkeypatch, tmp_path):
    from isomitsuba.volume import Volume, readers

    def read_toy(path, nan=None):
        """``.toy``: a text line ``X Y Z``, then float32 samples in (Z, Y, X) order."""
        raw = open(path, "rb").read()
        head, _, body = raw.partition(b"\n")
        nx, ny, nz = (int(v) for v in head.split())
        return Volume(np.frombuffer(body, np.float32).reshape(nz, ny, nx), nan=nan)

    monkeypatch.setattr(readers, "FORMATS", readers.FORMATS + (
        readers.Format("toy", read_toy, (".toy",), None),))
    path = tmp_path / "ball.toy"
    path.write_bytes(f"{N} {N} {N}\n".encode() + ball(N).tobytes())
    assert render(mi, filename=str(path)).tobytes() == render(mi).tobytes()


# ------------------------------------------------------------------ an integrator -------

def test05_an_integrator(mi):
    import drjit as dr

    from isomitsuba.integrators import bridge

    class IsoDepth(mi.SamplingIntegrator):
        """The distance to the first hit over native shapes and iso-surfaces."""

        def __init__(self, props):
            super().__init__(props)

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = bridge.ray_intersect(scene, mi.Ray3f(ray), bridge.isosurfaces(scene),
                                      mi.Bool(active))
            return mi.Spectrum(dr.select(si.is_valid(), si.t, 0)), si.is_valid(), []

    mi.register_integrator("isodepth", lambda props: IsoDepth(props))
    img = render(mi, res=25, integrator={"type": "isodepth"})
    # The centre pixel looks along +y at the ball of radius 1: depth 3, to within the
    # trilinear interpolant's error of a 24^3 sampling (~1e-2)
    assert img[12, 12, 0] == pytest.approx(3.0, abs=2e-2)
    assert img[0, 0, 0] == 0


# ------------------------------------------------------------------ seams ---------------

@pytest.mark.slow
def test06_registries_import_without_a_variant():
    import json

    from isomitsuba.cell import METHODS
    from isomitsuba.normals import NORMALS
    from isomitsuba.shape_props import parameters
    from isomitsuba.traversal import TRAVERSALS
    code = ("import json, mitsuba as mi; assert mi.variant() is None\n"
            "from isomitsuba.cell import METHODS\n"
            "from isomitsuba.normals import NORMALS\n"
            "from isomitsuba.traversal import TRAVERSALS\n"
            "from isomitsuba.shape_props import parameters\n"
            "print(json.dumps([list(METHODS), list(NORMALS), list(TRAVERSALS), "
            "list(parameters())]))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    methods, normals, traversals, params = json.loads(done.stdout.strip().splitlines()[-1])
    # The same registries as with a variant set, and every traversal and method
    # parameter among the scene keys
    assert (methods, normals, traversals) == (list(METHODS), list(NORMALS), list(TRAVERSALS))
    assert params == list(parameters())
    assert {"brick", "depth", "factors", "step", "eps", "iterations"} <= set(params)


def test07_one_brain_placement(mi):
    """scenes/brain.xml and study.scenes.BRAIN_TO_WORLD place BrainSmall alike."""
    from pathlib import Path

    from isomitsuba.study.scenes import BRAIN_TO_WORLD
    xml = Path(__file__).resolve().parent.parent / "scenes" / "brain.xml"
    iso = next(s.isosurface for s in mi.load_file(str(xml)).shapes()
               if hasattr(s, "isosurface"))
    m = np.array(iso._grid_to_world_s.matrix, dtype=np.float64)
    assert np.allclose(m, BRAIN_TO_WORLD, atol=1e-6)


@pytest.mark.slow
def test08_render_matrix_compare(tmp_path):
    """scripts/render_matrix.py --compare: exit 0 only when every image of both runs is
    bit-identical; a changed value (even by one ulp) or a missing image fails."""
    from pathlib import Path
    script = Path(__file__).resolve().parent.parent / "scripts" / "render_matrix.py"
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    img = np.random.default_rng(0).random((4, 4, 3)).astype(np.float32)
    for d in (a, b):
        np.save(d / "x.npy", img)
        np.save(d / "y.npy", img * 2)
    run = lambda: subprocess.run([sys.executable, str(script), "--compare", str(a), str(b)],
                                 capture_output=True, text=True, timeout=120)
    done = run()
    assert done.returncode == 0 and "2 of 2 images bit-identical" in done.stdout
    img[1, 2, 0] = np.nextafter(img[1, 2, 0], np.float32(2))
    np.save(b / "x.npy", img)
    done = run()
    assert done.returncode == 1 and "DIFFERS x.npy: 1 values" in done.stdout
    np.save(b / "x.npy", img * 0 + np.load(a / "x.npy"))
    (b / "y.npy").unlink()
    done = run()
    assert done.returncode == 1 and "MISSING in one run: y.npy" in done.stdout
