"""Hard cases of the robustness study: generators and scoring, shared by the suite
(``tests/test_stability.py``, few cases) and ``scripts/robustness_report.py`` (many cases,
the tables of ``docs/robustness.md``), so that both measure the same thing.

Families of single-cell cases (:data:`CELL_FAMILIES`, ``(rng, n) -> CellCases``), whole
grids and their rays, and the scoring of hits against the float64 reference
(:mod:`isomitsuba.reference`). Only :func:`run_cells`, :func:`make_iso`, :func:`trace`
and :func:`self_intersection` need a Mitsuba variant (they import it when called).

Conventions
-----------
- Corner values are ordered ``c[i + 2j + 4k]`` (x fastest), the cell spans ``[0, 1]^3``;
  grids are (Z, Y, X) tensors, points and directions (X, Y, Z), grid space: node
  (i, j, k) at (i, j, k). Everything handed to the renderer is float32-representable,
  and the reference sees exactly the same float32 numbers (in float64).
- Depth errors are in cells: ``|t - t_ref| * |d|`` with ``d`` in grid space.

Scoring of one cell case (``score_cells``)
------------------------------------------
``S`` = the largest ``|corner - iso|`` of the cell, ``eta = ETA * S`` (``ETA`` = 4e-6,
about 64 float32 ulps of ``S``: the rounding of the cell's cubic in float32).

- *exact*: the same hit/miss as the reference and ``|dt| <= TOL`` (1e-5 cells);
- *rounding*: not exact, but exact for a field perturbed by at most ``eta``: a miss
  where the reference at ``iso - eta`` or ``iso + eta`` misses too; a hit whose point
  satisfies ``|f - iso| <= eta`` (float64) and that skips no root which the reference
  finds at ``iso - eta``, ``iso`` and ``iso + eta`` alike (near-double roots, roots on
  a face within rounding of the ray's start point);
- *failure*: anything else, split into *missed* (no hit where every perturbed
  reference hits), *wrong root* (a later root: an earlier one survives every
  perturbation), *inaccurate* (a hit whose point is off the surface by more than
  ``eta``), and *NaN*.

Scoring of whole rays (``score_rays``)
--------------------------------------
A reference hit is *clear* when the ray crosses the surface transversally there (the
one-sided directional derivatives at ``t -+ 1e-5`` cells have the same sign and a
cosine of at least ``CLEAR_COS`` = 0.05 with the gradient), the root is isolated (no
other root within ``GRID_TOL`` after it) and it lies at least 1e-5 cells inside the
grid box. Grazing rays, touches at the kinks of cell faces, near-double roots and
roots within rounding of the box boundary are decided by rounding.

- *pinhole*: a clear reference hit that the renderer misses;
- *skipped*: the renderer hits more than ``GRID_TOL`` (1e-4 cells) after a clear
  reference hit (it stepped over a crossing);
- *off surface*: a renderer hit whose point is more than ``GRID_TOL`` cells from the
  surface (``|f - iso| / |grad f|``, float64), whether or not the reference hits;
- *early*: a hit on the surface more than ``GRID_TOL`` before the reference's (a touch
  that rounding turned into a hit): not a failure, counted for information.

Depth statistics are over the clear reference hits that the renderer does not hit early.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from ..reference import first_hit, first_hit_world, gradient, trilinear

ETA = 4e-6            # backward-error allowance, relative to the cell's value scale S
TOL = 1e-5            # depth tolerance of a single-cell hit, cells
GRID_TOL = 1e-4       # depth tolerance of a whole-ray hit, cells
CLEAR_COS = 0.05      # a transversal crossing: |cos(ray, gradient)| at least this
OFFSET = 8.940696716308594e-05   # mi.math.RayEpsilon (float32): Mitsuba's spawn offset

CORNER_OFFSETS = np.array([(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)],
                          dtype=np.float64)


def f32(a):
    """Round to float32 and back: what the renderer really gets."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


# ------------------------------------------------------------------ Single cells ----------

@dataclass
class CellCases:
    """A batch of single-cell cases: corners (N, 8), iso (N,), rays (N, 3) in local cell
    coordinates and the ray interval [t0, t1] inside the cell (all float32 values)."""
    c: np.ndarray
    iso: np.ndarray
    o: np.ndarray
    d: np.ndarray
    t0: np.ndarray
    t1: np.ndarray

    def __len__(self):
        return len(self.c)


def chord(o, d):
    """Entry and exit parameter of rays o + t d in the unit cell (float64)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = -o / d, (1 - o) / d
    lo = np.where(d != 0, np.minimum(ta, tb), -np.inf).max(axis=1)
    hi = np.where(d != 0, np.maximum(ta, tb), np.inf).min(axis=1)
    return lo, hi


def make_cases(c, iso, o, d, t0=None, t1=None) -> CellCases:
    """Float32 cases; the interval defaults to the ray's chord through the cell."""
    o, d = f32(o), f32(d)
    if t0 is None:
        t0, t1 = chord(o, d)
    n = len(o)
    return CellCases(f32(c), f32(np.broadcast_to(iso, (n,))), o, d,
                     f32(np.broadcast_to(t0, (n,))), f32(np.broadcast_to(t1, (n,))))


def corners_of(fn, n):
    """(n, 8) corner values of fn(x, y, z) (vectorised over n cells) on the unit cell."""
    return np.stack([fn(*(np.full(n, v) for v in p)) for p in CORNER_OFFSETS], axis=1)


def field64(c, iso, p):
    """Float64 trilinear interpolant of per-row corners c at local points p, minus iso."""
    w = np.prod(np.where(CORNER_OFFSETS[None], p[:, None], 1 - p[:, None]), axis=2)
    return (w * c).sum(axis=1) - iso


def cubic64(c, o, d):
    """Float64 coefficients (a, b, c, d) of f(o + s d) = ((a s + b) s + c) s + d per row,
    (N, 4), highest degree first as in :mod:`isomitsuba.cell.cubic`."""
    out = np.zeros((len(c), 4))
    for q, bits in enumerate(CORNER_OFFSETS):
        p = np.zeros((len(c), 4))
        p[:, 0] = 1
        for axis, bit in enumerate(bits):
            a0 = o[:, axis] if bit else 1 - o[:, axis]
            a1 = d[:, axis] if bit else -d[:, axis]
            p = np.stack([p[:, 0] * a0, p[:, 1] * a0 + p[:, 0] * a1,
                          p[:, 2] * a0 + p[:, 1] * a1, p[:, 3] * a0 + p[:, 2] * a1], axis=1)
        out += c[:, q:q + 1] * p          # p is lowest degree first
    return out[:, ::-1]


def horner(k, s):
    """Value at ``s`` of the cubics ``k`` (N, 4), highest degree first."""
    return ((k[:, 0] * s + k[:, 1]) * s + k[:, 2]) * s + k[:, 3]


def cell_reference(cases: CellCases, shift=0.0) -> np.ndarray:
    """reference.first_hit for every case at ``iso + shift`` (float64), in one call.

    The cells are packed along x into one (2, 2, 4N) grid: case m owns nodes
    ``4m .. 4m+3``, the cell ``[4m+1, 4m+2]`` carries its corners and the cells either
    side repeat its faces (constant extensions), so a ray that pokes a rounding error
    past a face sees that face's values rather than the next case's.
    """
    n = len(cases)
    c = (cases.c - (cases.iso + shift)[:, None]).reshape(n, 2, 2, 2)      # [k, j, i]
    grid = np.empty((2, 2, 4 * n))
    for m, face in enumerate((0, 0, 1, 1)):
        grid[:, :, m::4] = np.moveaxis(c[:, :, :, face], 0, -1)
    o = cases.o + np.stack([4.0 * np.arange(n) + 1, np.zeros(n), np.zeros(n)], axis=1)
    return first_hit(grid, 0.0, o, cases.d, tmin=cases.t0, tmax=cases.t1)


def run_cells(cases: CellCases, method: str) -> np.ndarray:
    """The method's hits via the batch per-cell API (needs a Mitsuba variant)."""
    from isomitsuba.cell import intersect_cells
    return intersect_cells(cases.c, cases.iso, cases.o, cases.d, cases.t0, cases.t1,
                           method=method)


def reference_set(cases: CellCases):
    """Reference hits at iso, iso - eta, iso + eta: (N, 3)."""
    eta = ETA * np.abs(cases.c - cases.iso[:, None]).max(axis=1)
    return np.stack([cell_reference(cases, s * eta) for s in (0.0, -1.0, 1.0)], axis=1)


@np.errstate(invalid="ignore")          # inf - inf where both miss
def score_cells(cases: CellCases, t: np.ndarray, refs=None) -> dict:
    """Classify each case (see the module doc); returns counts and per-case masks."""
    refs = reference_set(cases) if refs is None else refs
    tr = refs[:, 0]
    eta = ETA * np.abs(cases.c - cases.iso[:, None]).max(axis=1)
    dn = np.linalg.norm(cases.d, axis=1)
    hit, hit_ref = np.isfinite(t), np.isfinite(tr)
    th = np.where(hit, t, 0.0)
    residual = np.abs(field64(cases.c, cases.iso, cases.o + th[:, None] * cases.d))
    inside = (th >= cases.t0 - 1e-6 / dn) & (th <= cases.t1 + 1e-6 / dn)
    all_hit = np.all(np.isfinite(refs), axis=1)

    exact = (hit == hit_ref) & (~hit | (np.abs(t - tr) * dn <= TOL))
    wrong_root = hit & all_hit & (refs.max(axis=1) < t - TOL / dn)
    ok = exact | (~hit & ~all_hit) | (hit & (residual <= eta) & inside & ~wrong_root)
    nan = np.isnan(t)
    fail = ~ok
    both = hit & hit_ref
    err = np.abs(t - tr)[both] * dn[both]
    return dict(
        n=len(t), ref_hits=int(hit_ref.sum()), exact=int(exact.sum()),
        rounding=int((ok & ~exact).sum()), fail=int(fail.sum()),
        missed=int((fail & ~hit & ~nan).sum()), wrong_root=int((fail & wrong_root).sum()),
        inaccurate=int((fail & hit & ~wrong_root).sum()), nan=int(nan.sum()),
        outside=int((hit & ~inside).sum()),
        p99=float(np.percentile(err, 99)) if len(err) else 0.0,
        max=float(err.max()) if len(err) else 0.0,
        fail_mask=fail)


# ---- Families of single-cell cases: (rng, n) -> CellCases

def _rays(rng, n):
    """Rays through random points of the cell, random directions."""
    return f32(rng.uniform(0, 1, (n, 3))), f32(rng.normal(size=(n, 3)))


def cells_random(rng, n):
    o, d = _rays(rng, n)
    return make_cases(rng.normal(size=(n, 8)), 0.0, o, d)


def _product_cells(rng, roots):
    """f = (x - a)(y - b)(z - c) along a jittered diagonal, in a randomly reflected
    cell: the roots lie near t = a, b, c (rows of ``roots``, any order)."""
    n = len(roots)
    for r in range(n):
        roots[r] = roots[r][rng.permutation(3)]
    c = corners_of(lambda x, y, z: (x - roots[:, 0]) * (y - roots[:, 1]) * (z - roots[:, 2]), n)
    o = rng.uniform(-0.005, 0.005, (n, 3))
    d = 1 + rng.uniform(-0.005, 0.005, (n, 3))
    flip = rng.random((n, 3)) < 0.5
    flipped = np.empty_like(c)
    for q, p in enumerate(CORNER_OFFSETS):
        pq = np.where(flip, 1 - p, p)
        flipped[np.arange(n), (pq[:, 0] + 2 * pq[:, 1] + 4 * pq[:, 2]).astype(int)] = c[:, q]
    sign = rng.choice([-1.0, 1.0], (n, 1))
    return make_cases(sign * flipped, 0.0, np.where(flip, 1 - o, o), np.where(flip, -d, d))


def cells_three_roots(rng, n):
    """Three crossings inside one cell, at least 0.1 apart: the first must be returned."""
    a = rng.uniform(0.05, 0.25, n)
    b = a + rng.uniform(0.1, 0.3, n)
    c = np.minimum(b + rng.uniform(0.1, 0.4, n), 0.95)
    return _product_cells(rng, np.stack([a, b, c], axis=1))


def cells_close_pair(rng, n):
    """Three crossings, the first two 1e-3 .. 3e-2 apart (a pair that nearly touches,
    still well resolved in float32), the ray not grazing (cos ~ 0.58)."""
    a = rng.uniform(0.1, 0.6, n)
    b = a + 10.0 ** rng.uniform(-3, -1.5, n)
    c = np.minimum(b + rng.uniform(0.1, 0.3, n), 0.97)
    return _product_cells(rng, np.stack([a, b, c], axis=1))


def cells_tangent(rng, n):
    """Grazing rays: iso within 10^-8 .. 10^-1 (relative to the corner scale) of an
    interior extremum of the cubic along the ray (double roots, tangent touches)."""
    c, (o, d) = f32(rng.normal(size=(4 * n, 8))), _rays(rng, 4 * n)
    t0, t1 = chord(o, d)
    k = cubic64(c, o, d)
    qa, qb, qc = 3 * k[:, 0], 2 * k[:, 1], k[:, 2]
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.maximum(disc, 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(rng.random(4 * n) < 0.5, (-qb + sq) / (2 * qa), (-qb - sq) / (2 * qa))
    ok = (disc > 0) & (r > t0 + 0.05 * (t1 - t0)) & (r < t1 - 0.05 * (t1 - t0))
    idx = np.nonzero(ok)[0][:n]
    scale = np.abs(c[idx]).max(axis=1)
    delta = 10.0 ** rng.uniform(-8, -1, len(idx)) * scale * rng.choice([-1, 1], len(idx))
    return make_cases(c[idx], horner(k[idx], r[idx]) + delta, o[idx], d[idx])


def cells_leading_zero(rng, n):
    """Leading coefficient exactly 0: one direction component is 0 (a quadratic)."""
    o, d = _rays(rng, n)
    d[np.arange(n), rng.integers(0, 3, n)] = 0.0
    return make_cases(rng.normal(size=(n, 8)), 0.0, o, d)


def cells_two_leading_zero(rng, n):
    """The two leading coefficients 0: rays along an axis (the cubic is linear)."""
    o, _ = _rays(rng, n)
    d = np.zeros((n, 3))
    d[np.arange(n), rng.integers(0, 3, n)] = rng.choice([-1.0, 1.0], n)
    return make_cases(rng.normal(size=(n, 8)), 0.0, o, d)


def cells_constant(rng, n):
    """Constant along the ray: flat cells (all 8 corners equal) and cells constant along
    the ray's axis, with iso equal to that constant (exactly, dyadic values: a hit at
    the entry) or not (a miss)."""
    flat = rng.random(n) < 0.5
    axis = rng.integers(0, 3, n)
    c = np.round(rng.normal(size=(n, 8)) * 8) / 8
    for q, p in enumerate(CORNER_OFFSETS):                # no dependence on `axis`
        pq = p[None].repeat(n, 0)
        pq[np.arange(n), axis] = 0
        c[:, q] = c[np.arange(n), (pq[:, 0] + 2 * pq[:, 1] + 4 * pq[:, 2]).astype(int)]
    c = np.where(flat[:, None], c[:, :1], c)
    o = np.round(rng.uniform(0, 1, (n, 3)) * 4) / 4
    d = np.zeros((n, 3))
    d[np.arange(n), axis] = rng.choice([-1.0, 1.0], n)
    value = field64(c, 0.0, o)                            # exact: dyadic
    iso = np.where(rng.random(n) < 0.5, value, value + rng.choice([-0.25, 0.25], n))
    return make_cases(c, iso, o, d)


def cells_near_degenerate(rng, n):
    """Nearly degenerate cubics: one direction component 1e-8 .. 1e-3 (leading
    coefficient tiny but not 0; where a closed-form solve divides by it)."""
    o, d = _rays(rng, n)
    d[np.arange(n), rng.integers(0, 3, n)] = 10.0 ** rng.uniform(-8, -3, n) * rng.choice(
        [-1, 1], n)
    return make_cases(rng.normal(size=(n, 8)), 0.0, o, d)


def cells_tiny_components(rng, n):
    """Direction components exactly 0, -0, denormal (1e-45, 1e-40) or tiny (1e-30 ..
    1e-10); at least one component of order 1."""
    o, d = _rays(rng, n)
    small = rng.random((n, 3)) < 0.5
    small[np.all(small, axis=1), 0] = False
    tiny = rng.choice([0.0, -0.0, 1e-45, 1e-40, 1e-30, 1e-20, 1e-10], (n, 3))
    return make_cases(rng.normal(size=(n, 8)), 0.0, o,
                      np.where(small, tiny * rng.choice([-1, 1], (n, 3)), d))


def cells_edges_vertices(rng, n):
    """Rays along cell edges (two coordinates 0 or 1), from a vertex into the cell, and
    from a vertex whose value is the iso-value (the surface passes through it)."""
    _, d = _rays(rng, n)
    kind = rng.integers(0, 3, n)
    vertex = rng.integers(0, 2, (n, 3)).astype(float)
    o = vertex.copy()
    free = rng.integers(0, 3, n)
    on_edge = kind == 0
    o[on_edge, free[on_edge]] = f32(rng.uniform(0, 1, on_edge.sum()))
    d = np.where(((o == 0) & (d < 0)) | ((o == 1) & (d > 0)), -d, d)   # into the cell
    d[on_edge] = 0.0
    d[on_edge, free[on_edge]] = rng.choice([-1.0, 1.0], on_edge.sum())
    c = f32(rng.normal(size=(n, 8)))
    corner = (vertex[:, 0] + 2 * vertex[:, 1] + 4 * vertex[:, 2]).astype(int)
    iso = np.where(kind == 2, c[np.arange(n), corner], 0.0)
    return make_cases(c, iso, o, d)


def cells_near_iso_noise(rng, n):
    """All eight corners within 1e-6 of the iso-value (about 8 float32 ulps at 1)."""
    o, d = _rays(rng, n)
    iso = f32(rng.uniform(0.5, 2.0, n))
    return make_cases(iso[:, None] + rng.uniform(-1e-6, 1e-6, (n, 8)), iso, o, d)


def cells_scaled(scale):
    """Random cells with values of order ``scale`` (iso 0)."""
    def family(rng, n):
        o, d = _rays(rng, n)
        return make_cases(rng.normal(size=(n, 8)) * scale, 0.0, o, d)
    return family


def cells_negative(rng, n):
    """Negative values: corners around -1000 (spread of order 1), iso -1000."""
    o, d = _rays(rng, n)
    return make_cases(rng.normal(size=(n, 8)) - 1000.0, -1000.0, o, d)


def cells_root_near_face(rng, n):
    """Iso-value chosen so that a root lies within 1e-9 .. 1e-6 cells of the entry or the
    exit face (either side of it)."""
    c, (o, d) = f32(rng.normal(size=(n, 8))), _rays(rng, n)
    t0, t1 = chord(o, d)
    eps = 10.0 ** rng.uniform(-9, -6, n) * rng.choice([-1, 1], n) / np.linalg.norm(d, axis=1)
    s = np.where(rng.random(n) < 0.5, t1, t0) + eps
    return make_cases(c, horner(cubic64(c, o, d), s), o, d)


def family_seed(key: str) -> int:
    """A fixed seed per family (str hashes change between processes)."""
    return zlib.crc32(key.encode())


# key -> (title, generator)
CELL_FAMILIES = {
    "random": ("random cells (baseline)", cells_random),
    "three_roots": ("three crossings in one cell, >= 0.1 apart", cells_three_roots),
    "close_pair": ("crossing pair 1e-3 .. 3e-2 apart, not grazing", cells_close_pair),
    "tangent": ("grazing: iso within 1e-8 .. 1e-1 of an extremum", cells_tangent),
    "leading_zero": ("leading coefficient 0 (a direction component 0)", cells_leading_zero),
    "two_leading_zero": ("two leading coefficients 0 (axis-parallel)", cells_two_leading_zero),
    "constant": ("constant along the ray (= iso or not), flat cells", cells_constant),
    "near_degenerate": ("leading coefficient tiny (component 1e-8 .. 1e-3)",
                        cells_near_degenerate),
    "tiny_components": ("direction components 0, -0, denormal, 1e-30 .. 1e-10",
                        cells_tiny_components),
    "edges_vertices": ("along edges, from vertices, iso = a corner value",
                       cells_edges_vertices),
    "near_iso_noise": ("corners within 1e-6 of iso", cells_near_iso_noise),
    "values_1e-20": ("values ~1e-20", cells_scaled(1e-20)),
    "values_1e20": ("values ~1e20", cells_scaled(1e20)),
    "negative": ("negative values (~ -1000)", cells_negative),
    "root_near_face": ("root within 1e-9 .. 1e-6 of a face", cells_root_near_face),
}


# ------------------------------------------------------------------ Whole grids -----------

def sample(fn, nx, ny=None, nz=None):
    """fn(x, y, z) at the nodes of an (nz, ny, nx) grid, float64, (Z, Y, X)."""
    ny, nz = ny or nx, nz or nx
    z, y, x = np.meshgrid(np.arange(nz, dtype=np.float64), np.arange(ny, dtype=np.float64),
                          np.arange(nx, dtype=np.float64), indexing="ij")
    return fn(x, y, z)


FIELD_N = 32
_C = (FIELD_N - 1) / 2 + 0.173            # off the node lattice


def sphere_field():
    """Signed distance to a sphere (radius 11.3 cells) on 32^3 nodes; surface at 0."""
    return sample(lambda x, y, z: np.sqrt((x - _C) ** 2 + (y - _C + 0.31) ** 2
                                          + (z - _C - 0.2) ** 2) - 11.3, FIELD_N)


def torus_field():
    """A torus (radii 9 and 3.7 cells) on 32^3 nodes; surface at 0."""
    return sample(lambda x, y, z: np.sqrt((np.sqrt((x - _C) ** 2 + (y - _C) ** 2) - 9.0) ** 2
                                          + (z - _C) ** 2) - 3.7, FIELD_N)


def smooth_random_field(seed=0, n=17):
    """Random normal samples smoothed by a [1 2 1] / 4 filter per axis (periodic)."""
    v = np.random.default_rng(seed).normal(size=(n, n, n))
    for axis in range(3):
        v = (np.roll(v, 1, axis) + 2 * v + np.roll(v, -1, axis)) / 4
    return v


def integer_field(seed=1, n=17):
    """Integer-valued smooth field (many nodes exactly at an integer iso-value)."""
    return np.round(smooth_random_field(seed, n) * 8)


def make_iso(data, iso, method="marmitt", traversal="macrocell", brick=None, **extra):
    """An IsoSurface (needs a variant set)."""
    from isomitsuba import shape
    props = {"data": np.asarray(data, np.float32), "iso": float(iso), "method": method,
             "traversal": traversal, **extra}
    if brick is not None:
        props["brick"] = brick
    return shape.IsoSurface(props)


def trace(iso, o, d, maxt=None):
    """t of the renderer's first hit per ray (float64; inf where none)."""
    import mitsuba as mi
    ray = mi.Ray3f(mi.Point3f(np.asarray(o, np.float32).T),
                   mi.Vector3f(np.asarray(d, np.float32).T))
    if maxt is not None:
        ray.maxt = mi.Float(np.asarray(maxt, np.float32))
    return np.array(iso.ray_intersect_preliminary(ray).t, dtype=np.float64)


def clear_crossing(values, iso, o, d, t, gap=1e-5):
    """Whether o + t d is a transversal crossing (see the module doc) inside the box."""
    tt = np.where(np.isfinite(t), t, 0.0)
    dn = np.linalg.norm(d, axis=1)
    cos = []
    for side in (-gap, gap):
        g = gradient(values, o + (tt + side / dn)[:, None] * d)
        cos.append(np.sum(g * d, axis=1) / (np.linalg.norm(g, axis=1) * dn + 1e-300))
    transversal = (np.sign(cos[0]) == np.sign(cos[1])) & (
        np.minimum(np.abs(cos[0]), np.abs(cos[1])) >= CLEAR_COS)
    q = o + tt[:, None] * d
    hi = np.array(values.shape[::-1], dtype=np.float64) - 1
    clear = np.isfinite(t) & transversal & (np.minimum(q, hi - q).min(axis=1) > 1e-5)
    # ... and isolated: no second root within GRID_TOL (a near-double root at a vertex)
    idx = np.nonzero(clear)[0]
    nxt = first_hit(values, iso, o[idx], d[idx], tmin=tt[idx] + 1e-8 / dn[idx],
                    tmax=tt[idx] + GRID_TOL / dn[idx])
    clear[idx[np.isfinite(nxt)]] = False
    return clear


@np.errstate(invalid="ignore")          # inf - inf where both miss
def score_rays(values, iso, o, d, t, t_ref) -> dict:
    """Pinholes, skipped roots and off-surface hits of renderer hits ``t`` against the
    reference ``t_ref`` (see the module doc)."""
    hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
    dn = np.linalg.norm(d, axis=1)
    clear = clear_crossing(values, iso, o, d, t_ref)
    p = o + np.where(hit, t, 0.0)[:, None] * d
    g = np.linalg.norm(gradient(values, p), axis=1)
    distance = np.abs(trilinear(values, p) - iso) / np.maximum(g, 1e-300)   # cells
    off_surface = hit & (distance > GRID_TOL)
    both = hit & hit_ref
    err = np.abs(t - t_ref) * dn
    late = both & clear & ((t - t_ref) * dn > GRID_TOL)
    # An earlier hit on the surface (a touch at a kink, a near-double root that the
    # reference resolves the other way) is decided by rounding, not a failure
    early = both & ~off_surface & ((t_ref - t) * dn > GRID_TOL)
    depth = both & clear & ~early        # depth statistics: clear crossings
    return dict(
        n=len(t), ref_hits=int(hit_ref.sum()), clear=int(clear.sum()),
        disagree=int((hit != hit_ref).sum()),
        pinholes=int((clear & ~hit).sum()),
        skipped=int(late.sum()),
        off_surface=int(off_surface.sum()),
        early=int(early.sum()),
        nan=int(np.isnan(t).sum()),
        p99=float(np.percentile(err[depth], 99)) if depth.any() else 0.0,
        max=float(err[depth].max()) if depth.any() else 0.0,
        failed=np.nonzero((clear & ~hit) | late | off_surface)[0])


def camera_views(rng, n_views, res, box_hi, distance, fov=40.0):
    """Pinhole-camera rays of ``n_views`` random views (eye on a sphere of ``distance``
    around the box centre, looking near it): (n_views * res^2, 3) origins, directions."""
    centre = 0.5 * np.asarray(box_hi, dtype=np.float64)
    origins, dirs = [], []
    for _ in range(n_views):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        eye = centre + distance * u
        fwd = centre + rng.uniform(-2, 2, 3) - eye
        fwd /= np.linalg.norm(fwd)
        up = np.cross(fwd, rng.normal(size=3))
        up /= np.linalg.norm(up)
        right = np.cross(fwd, up)
        a = ((np.arange(res) + rng.random()) / res * 2 - 1) * np.tan(np.radians(fov / 2))
        x, y = np.meshgrid(a, a)
        d = fwd + x.ravel()[:, None] * right + y.ravel()[:, None] * up
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origins.append(np.broadcast_to(eye, d.shape))
        dirs.append(d)
    return f32(np.concatenate(origins)), f32(np.concatenate(dirs))


def watertight(field, method="marmitt", traversal="macrocell", n_views=100, res=32, seed=1,
               **extra):
    """Camera rays of random views at a closed surface (iso 0) vs the reference."""
    values = f32(field)
    o, d = camera_views(np.random.default_rng(seed), n_views, res,
                        np.array(values.shape[::-1]) - 1.0, 2.0 * values.shape[0])
    t = trace(make_iso(values, 0.0, method, traversal, **extra), o, d)
    return score_rays(values, 0.0, o, d, t, first_hit(values, 0.0, o, d)), (o, d, t)


def face_points(rng, values, iso, n, integer_coords=1):
    """Points on the surface f = iso that lie on cell faces (``integer_coords`` = 1) or
    edges (2): along the remaining axis the field is linear, so the root is exact."""
    dims = np.array(values.shape[::-1])
    found = []
    while sum(len(f) for f in found) < n:
        m = 4 * n
        rows = np.arange(m)
        line = rng.integers(0, 3, m)                 # the free axis, f linear along it
        p = rng.uniform(0, 1, (m, 3)) * (dims - 1)
        for j in range(1, integer_coords + 1):
            p[rows, (line + j) % 3] = np.round(p[rows, (line + j) % 3])
        k = np.minimum(np.floor(p[rows, line]), dims[line] - 2)
        a, b = p.copy(), p.copy()
        a[rows, line], b[rows, line] = k, k + 1
        fa, fb = trilinear(values, a) - iso, trilinear(values, b) - iso
        ok = fa * fb < 0
        q = a.copy()
        with np.errstate(divide="ignore", invalid="ignore"):
            q[rows, line] = k + fa / (fa - fb)
        found.append(q[ok])
    return np.concatenate(found)[:n]


def rays_at_points(rng, points, near=0.5, far=30.0):
    """Rays aimed at ``points`` from log-uniform distances in [near, far] cells."""
    u = rng.normal(size=points.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    dist = 10.0 ** rng.uniform(np.log10(near), np.log10(far), len(points))
    return f32(points - dist[:, None] * u), f32(u)


def face_crack_cases(rng, kind, n):
    """(values, iso, o, d): rays aimed at surface points on faces, on edges, or at
    nodes whose value is the iso-value (``kind`` = 'faces', 'edges', 'vertices')."""
    if kind == "vertices":
        values = integer_field()
        iso = 1.0
        nodes = np.argwhere(values == iso)[:, ::-1].astype(np.float64)   # (x, y, z)
        pts = nodes[rng.integers(0, len(nodes), n)]
    else:
        values = f32(smooth_random_field())
        iso = float(np.float32(0.05))
        pts = face_points(rng, values, iso, n, 1 if kind == "faces" else 2)
    o, d = rays_at_points(rng, pts)
    return values, iso, o, d


def brick_seam_rays(rng, n, box_hi):
    """Rays through points on brick boundary planes (multiples of 2, 4, 8, 16 cells),
    30 % of them lying in such a plane (a direction component exactly 0)."""
    p = rng.uniform(0, 1, (n, 3)) * box_hi
    axis = rng.integers(0, 3, n)
    brick = rng.choice([2, 4, 8, 16], n)
    rows = np.arange(n)
    p[rows, axis] = np.minimum(np.round(p[rows, axis] / brick) * brick, box_hi[axis])
    u = rng.normal(size=(n, 3))
    in_plane = rng.random(n) < 0.3
    u[in_plane, axis[in_plane]] = 0.0
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return f32(p - rng.uniform(1, 50, (n, 1)) * u), f32(u)


def far_origin_cases(rng, field, distance, n):
    """Rays from ``distance`` cells away at random points near the surface's centre."""
    values = f32(field)
    centre = 0.5 * (np.array(values.shape[::-1]) - 1.0)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    target = centre + rng.uniform(-12, 12, (n, 3))
    return values, f32(target - distance * u), f32(u)


def far_origin_errors(t, t_ref, d):
    """Depth error in cells and its excess over half a float32 ulp of t."""
    both = np.isfinite(t) & np.isfinite(t_ref)
    dn = np.linalg.norm(d[both], axis=1)
    err = np.abs(t[both] - t_ref[both]) * dn
    half_ulp = 0.5 * np.spacing(np.abs(t_ref[both]).astype(np.float32)).astype(np.float64) * dn
    return err, err - half_ulp


def inside_origin_cases(rng, field, n):
    """Origins uniform inside the grid box (a part inside the surface, f < 0)."""
    values = f32(field)
    hi = np.array(values.shape[::-1]) - 1.0
    o = f32(rng.uniform(0, 1, (n, 3)) * hi)
    d = rng.normal(size=(n, 3))
    return values, o, f32(d / np.linalg.norm(d, axis=1, keepdims=True))


def direction_scale_cases(rng, exponent, n):
    """Rays with grid-space directions of length 10^exponent (a world grid whose cells
    are 10^-exponent world units, seen by unit world rays)."""
    values = f32(sample(lambda x, y, z: np.sqrt((x - 7.3) ** 2 + (y - 7.6) ** 2
                                                + (z - 7.1) ** 2), 16))
    o = f32(rng.uniform(0, 15, (n, 3)))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return values, 5.0, o, f32(u * 10.0 ** exponent)


def self_intersection(field, scale=1.0, camera=60.0, n=1000, seed=0, method="marmitt",
                      spawn="bound"):
    """pbrt-style reintersection test: hits of camera rays from ``camera`` cells away,
    shadow/bounce rays spawned into the hemisphere on the incoming side (30 % of them
    grazing, 1e-3 .. 3e-2 off the tangent plane), the grid placed at world scale
    ``scale`` (cell size in world units). ``spawn``: ``"bound"`` offsets by the hit's
    error bound (``bridge.spawn_ray``, what the integrators use), ``"mitsuba"`` by
    Mitsuba's ``si.spawn_ray``.

    Returns counts: ``wrong_side`` (the spawned origin lies on the far side of the
    surface, float64 field), ``self_hits`` (the spawned ray hits within 0.05 cells
    where the exact hit point's ray has no root there), the largest hit-point error
    along the normal, the smallest offset / error ratio, ``bound_violations`` (hits
    farther from the exact point along the normal than ``IsoSurface.hit_error``),
    the largest error / bound ratio and the median bound (cells); and ``failed``.
    """
    from isomitsuba.integrators import bridge
    import drjit as dr
    import mitsuba as mi
    values = f32(field)
    rng = np.random.default_rng(seed)
    to_world = mi.ScalarTransform4f().scale(scale)
    iso = make_iso(values, 0.0, method, to_world=to_world)
    m = np.array(to_world.matrix, dtype=np.float64)
    to_grid = np.linalg.inv(m)

    # ---- Camera rays (world) at points near the surface; keep n hits
    centre = 0.5 * (np.array(values.shape[::-1]) - 1.0)
    u = rng.normal(size=(4 * n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    target = centre + rng.uniform(-12, 12, (4 * n, 3))
    ow = f32((target - camera * u) * scale)
    dw = f32(u)
    ray = mi.Ray3f(mi.Point3f(np.float32(ow).T), mi.Vector3f(np.float32(dw).T))
    pi = iso.ray_intersect_preliminary(ray)
    si = iso.compute_surface_interaction(ray, pi)
    t_cam = first_hit_world(values, 0.0, ow, dw, to_grid)
    hits = np.isfinite(np.array(pi.t, dtype=np.float64)) & np.isfinite(t_cam)
    idx = np.nonzero(hits)[0][:n]
    normal = np.array(si.n, dtype=np.float64).T[idx]
    p = np.array(si.p, dtype=np.float64).T[idx]
    facing = np.where((np.sum(normal * dw[idx], axis=1) < 0)[:, None], normal, -normal)

    # ---- Outgoing directions on the incoming side; 30 % grazing
    w = rng.normal(size=(len(idx), 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    w = np.where((np.sum(w * facing, axis=1) < 0)[:, None], -w, w)
    graze = rng.random(len(idx)) < 0.3
    lift = rng.uniform(1e-3, 3e-2, len(idx))
    w = np.where(graze[:, None], w - (np.sum(w * facing, axis=1) - lift)[:, None] * facing, w)
    w = f32(w / np.linalg.norm(w, axis=1, keepdims=True))
    hit_si = dr.gather(type(si), si, mi.UInt32(idx))
    wv = mi.Vector3f(np.float32(w).T)
    spawned = (bridge.spawn_ray(hit_si, wv, [iso]) if spawn == "bound" else
               hit_si.spawn_ray(wv))
    bound = np.array(iso.hit_error(hit_si), dtype=np.float64)
    so = np.array(spawned.o, dtype=np.float64).T
    sd = np.array(spawned.d, dtype=np.float64).T
    ts = np.array(iso.ray_intersect_preliminary(spawned).t, dtype=np.float64)

    # ---- Reference: the exact hit, the side of the spawned origin, legit early hits
    exact_p = ow[idx] + t_cam[idx, None] * dw[idx]
    grid = lambda q: q @ to_grid[:3, :3].T + to_grid[:3, 3]
    before = grid(exact_p - 1e-3 * scale * dw[idx])
    wrong_side = np.sign(trilinear(values, grid(so))) != np.sign(trilinear(values, before))
    wg = w @ to_grid[:3, :3].T
    wn = np.linalg.norm(wg, axis=1)
    legit = first_hit(values, 0.0, grid(exact_p), wg, tmin=1e-4 / wn, tmax=0.05 / wn)
    near = np.isfinite(ts) & (ts * np.linalg.norm(sd @ to_grid[:3, :3].T, axis=1) < 0.05)
    self_hit = near & ~np.isfinite(legit)
    err_n = np.abs(np.sum((p - exact_p) * facing, axis=1))
    offset = np.abs(np.sum((so - p) * facing, axis=1))
    return dict(n=len(idx), wrong_side=int(wrong_side.sum()), self_hits=int(self_hit.sum()),
                max_error_cells=float(err_n.max() / scale),
                min_offset_cells=float(offset.min() / scale),
                min_ratio=float((offset / np.maximum(err_n, 1e-300)).min()),
                bound_violations=int((err_n > bound).sum()),
                max_error_over_bound=float((err_n / bound).max()),
                median_bound_cells=float(np.median(bound) / scale),
                failed=np.nonzero(self_hit)[0])
