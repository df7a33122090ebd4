"""Float64 reference for first-hit ray / iso-surface intersection (numpy only).

This module is the yardstick that tests and benchmarks hold the float32 Dr.Jit renderer
against. It shares no code with the renderer and makes no approximation beyond float64
round-off.

Conventions
-----------
- ``values`` is a 3-D array in *tensor order* ``(Z, Y, X)``: ``values[k, j, i]``, x fastest.
- Everything here works in *grid space*: node ``(i, j, k)`` sits at the point
  ``(x, y, z) = (i, j, k)``. Points, origins and directions are ``(N, 3)`` arrays in
  *point order* ``(X, Y, Z)``.
- Inside cell ``(i, j, k)`` (``0 <= i <= nx-2``, ...) the field is the trilinear interpolant
  of the cell's 8 corner nodes. The field is defined on the closed box
  ``[0, nx-1] x [0, ny-1] x [0, nz-1]``; outside it there is no surface.
- The iso-surface is ``{f = iso}``; a ray is ``o + t*d`` for ``t`` in the closed interval
  ``[tmin, tmax]``.

What counts as a hit
--------------------
The ray is clipped to the box and to ``[tmin, tmax]`` and cut into segments at its exact
(float64) crossings of the planes ``x = i``, ``y = j``, ``z = k``. A segment lies in one
cell; only cells whose corner values satisfy ``min <= iso <= max`` can hold a root (an exact
filter: the interpolant is a convex combination of the corners). On a segment the field is
a cubic in ``t``, expanded exactly in the cell's local coordinates. The segment is split at
the roots of the cubic's derivative into monotone pieces, and a piece holds a root when

- its end values have strictly opposite signs (the root is then bisected to float64
  precision: 60 halvings of the piece, i.e. until the bracket stops shrinking), or
- a value at one of its ends is exactly ``0.0`` (the root is that end).

Consequently a *tangent* contact (a double root without a sign change) counts as a hit only
if the value at the derivative root is exactly zero in float64; a surface that grazes the
ray to within round-off may be reported either way. Values at segment ends are computed
once per point, from the point alone, so two neighbouring segments agree on the value at
their shared end and no crossing is lost between cells.

``first_hit`` returns the smallest such root ``t`` in ``[max(tmin, box entry),
min(tmax, box exit)]``, or ``inf``. With integer data and an integer ``iso`` (uint8 volumes
at iso 35, say) nodes equal to ``iso`` are exact zeros: a ray through such a node hits there
even where the surface only touches it; prefer a non-integer ``iso`` when comparing
renderers that round differently.

Tolerances
----------
Crossing times, cubic coefficients and bisection carry float64 round-off only; there are
no epsilons. The bisection runs 60 halvings of a piece's [0, 1] parameter, i.e. until the
bracket stops shrinking. The returned ``t`` is then a root of the exact interpolant to
within a few ulps of the local cell coordinates, except where the root is ill-conditioned
(two roots, or a root and a tangency, closer than ~1e-4: error ~1e-16 / separation).
Checking ``|f(o + t d) - iso|`` at the float64 point ``o + t d`` measures mostly the
rounding of that point: expect ``|grad f| * ulp(|o| + |t d|)``, e.g. ~1e-11 for uint8 data
and origins 200 cells away, ~1e-15 for unit-range data near the grid.
"""

from __future__ import annotations

import numpy as np

from .errors import ParameterError, VolumeDataError

__all__ = ["first_hit", "first_hit_world", "trilinear", "gradient"]

# Segments (ray x cell pairs) held in memory at once; bounds the chunk of rays per pass.
_SEGMENTS_PER_CHUNK = 1 << 21
# Halvings per bisection: a [0, 1] bracket stops shrinking after ~53, so 60 is exhaustive.
_BISECTIONS = 60


# ------------------------------------------------------------------ Validation ----------

def _check_values(values) -> np.ndarray:
    """Return ``values`` as a float64 (Z, Y, X) array, refusing unusable grids."""
    arr = np.asarray(values)
    if arr.ndim != 3:
        raise VolumeDataError(f"values must be a 3-D (Z, Y, X) array, got shape {arr.shape}")
    if min(arr.shape) < 2:
        raise VolumeDataError(
            f"values needs at least 2 nodes per axis (one cell), got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        raise VolumeDataError("values contains NaN or inf")
    return arr


def _check_points(name: str, points) -> np.ndarray:
    """Return ``points`` as a float64 (N, 3) array; a single (3,) point becomes (1, 3)."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ParameterError(f"{name} must have shape (N, 3) in (X, Y, Z) order, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} contains NaN or inf")
    return arr


def _check_interval(tmin, tmax, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Broadcast ``tmin``/``tmax`` (scalars or per-ray) to float64 arrays of length n."""
    lo = np.broadcast_to(np.asarray(tmin, dtype=np.float64), (n,))
    hi = np.broadcast_to(np.asarray(tmax, dtype=np.float64), (n,))
    if not np.all(np.isfinite(lo)):
        raise ParameterError("tmin must be finite")
    if np.any(np.isnan(hi)):
        raise ParameterError("tmax must not be NaN (use inf for an unbounded ray)")
    return lo, hi


# ------------------------------------------------------------------ Cell helpers --------

def _cell_of(points: np.ndarray, shape) -> np.ndarray:
    """Integer (i, j, k) of the cell holding each point: floor, clamped to valid cells."""
    nz, ny, nx = shape
    hi = np.array([nx - 2, ny - 2, nz - 2])
    return np.clip(np.floor(points), 0, hi).astype(np.int64)


def _corners(vflat: np.ndarray, shape, cell: np.ndarray) -> np.ndarray:
    """Corner values of each cell as an (M, 2, 2, 2) array indexed ``[:, a, b, c]``,
    where (a, b, c) are the x, y, z offsets of the corner."""
    nz, ny, nx = shape
    base = (cell[:, 2] * ny + cell[:, 1]) * nx + cell[:, 0]
    a, b, c = np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")
    offsets = (a + b * nx + c * nx * ny).reshape(-1)
    return vflat[base[:, None] + offsets[None, :]].reshape(-1, 2, 2, 2)


def _lerp(v0, v1, w):
    """Linear interpolation written with both weights (symmetric in its two ends)."""
    return v0 * (1.0 - w) + v1 * w


def _interpolate(v: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Trilinear interpolant of corner values ``v`` (M, 2, 2, 2) at local coordinates."""
    lx, ly, lz = local.T
    g = _lerp(v[:, 0], v[:, 1], lx[:, None, None])  # (M, 2, 2): x done, index [b, c]
    h = _lerp(g[:, 0], g[:, 1], ly[:, None])        # (M, 2): y done, index [c]
    return _lerp(h[:, 0], h[:, 1], lz)


def _field_at(vflat: np.ndarray, shape, points: np.ndarray) -> np.ndarray:
    """Interpolant at grid-space points; a pure function of each point, so that two
    segments sharing an end point see the identical value there."""
    cell = _cell_of(points, shape)
    return _interpolate(_corners(vflat, shape, cell), points - cell)


def _cubic_coefficients(v: np.ndarray, start: np.ndarray, step: np.ndarray):
    """Coefficients ``(a, b, c, d)`` of ``u -> f(start + u * step) = ((a u + b) u + c) u +
    d`` for u in [0, 1]: highest degree first, as in :mod:`isomitsuba.cell.cubic`.

    ``v`` holds the corner values (M, 2, 2, 2), ``start`` the segment's entry point in the
    cell's local coordinates (close to [0, 1]^3) and ``step`` the segment's extent. The
    product of the three per-axis weights is expanded one axis at a time, so the
    coefficients are sums of a few well-scaled products.
    """
    def lerp_poly(p0, p1, w, e):
        # (1 - w - e u) * p0(u) + (w + e u) * p1(u): raises the degree by one.
        deg = len(p0)
        out = []
        for m in range(deg + 1):
            term = 0.0
            if m < deg:
                term = p0[m] * (1.0 - w) + p1[m] * w
            if m > 0:
                term = term + e * (p1[m - 1] - p0[m - 1])
            out.append(term)
        return out

    (wx, wy, wz), (ex, ey, ez) = start.T, step.T
    # Along x: one linear polynomial per (b, c) corner pair.
    g = {(b, c): lerp_poly([v[:, 0, b, c]], [v[:, 1, b, c]], wx, ex)
         for b in (0, 1) for c in (0, 1)}
    # Along y: one quadratic per c.
    h = {c: lerp_poly(g[0, c], g[1, c], wy, ey) for c in (0, 1)}
    # Along z: the cubic (lerp_poly works lowest degree first)
    return lerp_poly(h[0], h[1], wz, ez)[::-1]


def _horner(c, u):
    """Evaluate the cubic with coefficients ``c = (a, b, c, d)`` at ``u``."""
    return ((c[0] * u + c[1]) * u + c[2]) * u + c[3]


def _derivative_roots(c) -> tuple[np.ndarray, np.ndarray]:
    """Roots of the derivative ``3 a u^2 + 2 b u + c`` of the cubic ``c = (a, b, c, d)``
    inside the open interval (0, 1), sorted; a missing root is reported as 1.0 (a
    zero-length piece at the segment's end)."""
    a, b, k = 3.0 * c[0], 2.0 * c[1], c[2]
    r1 = np.full(a.shape, np.nan)
    r2 = np.full(a.shape, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Degenerate leading coefficient: the derivative is linear (or constant).
        lin = (a == 0.0) & (b != 0.0)
        r1[lin] = -k[lin] / b[lin]
        # Proper quadratic: the cancellation-free form q = -(b + sign(b) sqrt(disc)) / 2.
        quad = a != 0.0
        disc = b * b - 4.0 * a * k
        ok = quad & (disc >= 0.0)
        q = -0.5 * (b + np.copysign(np.sqrt(np.where(ok, disc, 0.0)), b))
        r1 = np.where(ok, q / a, r1)
        r2 = np.where(ok & (q != 0.0), k / q, r2)
    r1 = np.where((r1 > 0.0) & (r1 < 1.0), r1, 1.0)
    r2 = np.where((r2 > 0.0) & (r2 < 1.0), r2, 1.0)
    return np.minimum(r1, r2), np.maximum(r1, r2)


# ------------------------------------------------------------------ Segment solver ------

def _first_root_on_segments(vflat, shape, cells, o, d, ta, tb) -> np.ndarray:
    """First root ``t`` in ``[ta, tb]`` of the (shifted) field on each segment, else inf.

    ``cells`` (M, 3) is the cell each segment lies in; ``o``, ``d`` are the segments' rays.
    """
    # ------------- Cubic on the segment, in the cell's local coordinates -------------
    v = _corners(vflat, shape, cells)
    start = (o - cells) + ta[:, None] * d
    step = (tb - ta)[:, None] * d
    coef = _cubic_coefficients(v, start, step)

    # ------------- Monotone pieces, split at the derivative's roots -------------
    r_lo, r_hi = _derivative_roots(coef)
    f_a = _field_at(vflat, shape, o + ta[:, None] * d)     # shared with the previous segment
    f_b = _field_at(vflat, shape, o + tb[:, None] * d)     # shared with the next segment
    bounds = np.stack([np.zeros_like(ta), r_lo, r_hi, np.ones_like(ta)], axis=1)
    f = np.stack([f_a,
                  np.where(r_lo < 1.0, _horner(coef, r_lo), f_b),
                  np.where(r_hi < 1.0, _horner(coef, r_hi), f_b),
                  f_b], axis=1)

    # ------------- First piece holding a root -------------
    s = np.sign(f)
    has_root = (s[:, :-1] * s[:, 1:] <= 0.0)               # sign change or an exact zero
    found = has_root.any(axis=1)
    piece = np.argmax(has_root, axis=1)
    rows = np.arange(len(ta))
    lo, hi = bounds[rows, piece], bounds[rows, piece + 1]
    s_lo, s_hi = s[rows, piece], s[rows, piece + 1]

    # ------------- Bisect brackets with a strict sign change -------------
    bis = found & (s_lo * s_hi < 0.0)
    c_b = [c[bis] for c in coef]
    b_lo, b_hi, b_s = lo[bis], hi[bis], s_lo[bis]
    for _ in range(_BISECTIONS):
        mid = 0.5 * (b_lo + b_hi)
        same = np.sign(_horner(c_b, mid)) == b_s
        b_lo = np.where(same, mid, b_lo)
        b_hi = np.where(same, b_hi, mid)   # hi keeps the far sign (or an exact zero)

    u = np.where(s_lo == 0.0, lo, hi)      # exact zero at an end, else the far end ...
    u[bis] = b_hi                          # ... unless the root was bisected
    t = np.where(u == 1.0, tb, ta + u * (tb - ta))
    return np.where(found, t, np.inf)


# ------------------------------------------------------------------ Ray traversal -------

def _clip_to_box(o, d, tmin, tmax, shape):
    """Entry and exit ``t`` of each ray in the closed grid box, intersected with
    ``[tmin, tmax]``; ``t0 > t1`` marks a ray that misses."""
    nz, ny, nx = shape
    upper = np.array([nx - 1, ny - 1, nz - 1], dtype=np.float64)
    t0, t1 = tmin.copy(), tmax.copy()
    for axis in range(3):
        oa, da = o[:, axis], d[:, axis]
        moving = da != 0.0
        # An axis the ray does not move along: inside the slab for all t, or never.
        inside = (oa >= 0.0) & (oa <= upper[axis])
        t0 = np.where(~moving & ~inside, np.inf, t0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (0.0 - oa) / da
            tb = (upper[axis] - oa) / da
        t0 = np.where(moving, np.maximum(t0, np.minimum(ta, tb)), t0)
        t1 = np.where(moving, np.minimum(t1, np.maximum(ta, tb)), t1)
    # A ray with d = 0 is a single point: it can only hit at tmin.
    still = np.all(d == 0.0, axis=1)
    t1 = np.where(still & (t0 <= t1), t0, t1)
    # A slab the ray never enters leaves t0 = inf; make the miss explicit.
    t1 = np.where(np.isinf(t0), -np.inf, t1)
    return t0, t1


def _crossing_times(o, d, t0, t1, shape) -> np.ndarray:
    """Sorted (R, K) array of segment bounds: t0, every plane crossing clipped to
    [t0, t1], t1, then inf padding."""
    nz, ny, nx = shape
    n_nodes = (nx, ny, nz)
    columns = [t0[:, None], t1[:, None]]
    for axis in range(3):
        oa, da = o[:, axis], d[:, axis]
        moving = da != 0.0
        pa, pb = oa + t0 * da, oa + t1 * da
        first = np.clip(np.ceil(np.minimum(pa, pb)), 0, n_nodes[axis] - 1)
        last = np.clip(np.floor(np.maximum(pa, pb)), 0, n_nodes[axis] - 1)
        count = np.where(moving, last - first + 1, 0).astype(np.int64)
        count = np.maximum(count, 0)
        width = int(count.max(initial=0))
        if width == 0:
            continue
        planes = first[:, None] + np.arange(width)[None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (planes - oa[:, None]) / da[:, None]
        t = np.clip(t, t0[:, None], t1[:, None])
        t[np.arange(width)[None, :] >= count[:, None]] = np.inf
        columns.append(t)
    return np.sort(np.concatenate(columns, axis=1), axis=1)


def _first_hit_chunk(vflat, shape, cmin, cmax, o, d, t0, t1) -> np.ndarray:
    """first_hit for rays that all overlap the box (t0 <= t1)."""
    n = len(o)
    best = np.full(n, np.inf)

    # ------------- Segments between consecutive crossings -------------
    ts = _crossing_times(o, d, t0, t1, shape)
    ta, tb = ts[:, :-1], ts[:, 1:]
    valid = np.isfinite(tb) & (tb > ta)
    valid[:, 0] |= (t0 == t1)              # a ray that only touches the box at one point
    rows, cols = np.nonzero(valid)         # row-major: each ray's segments in t order
    seg_a, seg_b = ta[rows, cols], tb[rows, cols]
    del ts, ta, tb, valid, cols

    # ------------- Keep segments whose cell can hold the iso-value -------------
    mid = o[rows] + (0.5 * (seg_a + seg_b))[:, None] * d[rows]
    cells = _cell_of(mid, shape)
    i, j, k = cells.T
    keep = (cmin[k, j, i] <= 0.0) & (cmax[k, j, i] >= 0.0)
    rows, seg_a, seg_b, cells = rows[keep], seg_a[keep], seg_b[keep], cells[keep]
    if len(rows) == 0:
        return best

    # ------------- Solve in rounds of growing depth along each ray -------------
    # Rank of each candidate among its ray's candidates (0 = nearest the origin).
    first_of_row = np.searchsorted(rows, np.arange(n))
    rank = np.arange(len(rows)) - first_of_row[rows]
    done = np.zeros(n, dtype=bool)
    depth, width = 0, 1
    max_rank = int(rank.max())
    while depth <= max_rank:
        sel = np.nonzero((rank >= depth) & (rank < depth + width) & ~done[rows])[0]
        if len(sel) == 0:
            break
        r = rows[sel]
        t = _first_root_on_segments(vflat, shape, cells[sel], o[r], d[r],
                                    seg_a[sel], seg_b[sel])
        hit = np.isfinite(t)
        # Candidates are in t order within a ray, so its first hit is its nearest.
        hit_rows, first = np.unique(r[hit], return_index=True)
        best[hit_rows] = t[hit][first]
        done[hit_rows] = True
        depth += width
        width *= 2
    return best


# ------------------------------------------------------------------ Public API ----------

def first_hit(values, iso: float, origins, directions, tmin=0.0, tmax=np.inf) -> np.ndarray:
    """Smallest ``t`` in ``[tmin, tmax]`` where the ray ``o + t d`` meets ``{f = iso}``.

    Parameters
    ----------
    values : array_like, shape (nz, ny, nx)
        Node samples in tensor order (Z, Y, X); converted to float64.
    iso : float
        The iso-value.
    origins, directions : array_like, shape (N, 3)
        Rays in grid space, point order (X, Y, Z); converted to float64. Directions need
        not be normalised; components may be exactly 0. A zero direction is a single
        point, which hits (at ``tmin``) only if the field there equals ``iso`` exactly.
    tmin, tmax : float or array_like, shape (N,)
        The closed parameter interval searched. ``tmin`` must be finite.

    Returns
    -------
    numpy.ndarray, shape (N,)
        float64 ``t`` of the first hit per ray, ``np.inf`` where there is none. See the
        module docstring for what counts as a hit (tangent contacts only on an exact 0).
    """
    vals = _check_values(values)
    iso = float(iso)
    if not np.isfinite(iso):
        raise ParameterError(f"iso must be finite, got {iso!r}")
    o = _check_points("origins", origins)
    d = _check_points("directions", directions)
    o, d = np.broadcast_arrays(o, d)
    n = len(o)
    lo, hi = _check_interval(tmin, tmax, n)

    # ------------- Shifted field and the per-cell exact filter -------------
    shifted = vals - iso
    corner_views = [shifted[c:c + shifted.shape[0] - 1, b:b + shifted.shape[1] - 1,
                            a:a + shifted.shape[2] - 1]
                    for a in (0, 1) for b in (0, 1) for c in (0, 1)]
    cmin = np.minimum.reduce(corner_views)
    cmax = np.maximum.reduce(corner_views)
    vflat = shifted.ravel()

    # ------------- Clip to the box, then solve chunk by chunk -------------
    result = np.full(n, np.inf)
    t0, t1 = _clip_to_box(o, d, lo, hi, vals.shape)
    live = np.nonzero(t0 <= t1)[0]
    per_ray = sum(vals.shape) + 2
    chunk = max(1, _SEGMENTS_PER_CHUNK // per_ray)
    for start in range(0, len(live), chunk):
        idx = live[start:start + chunk]
        result[idx] = _first_hit_chunk(vflat, vals.shape, cmin, cmax,
                                       o[idx], d[idx], t0[idx], t1[idx])
    return result


def first_hit_world(values, iso: float, origins_world, directions_world, to_grid,
                    tmin=0.0, tmax=np.inf) -> np.ndarray:
    """:func:`first_hit` for rays given in world space.

    ``to_grid`` is a 4x4 affine matrix taking world points to grid space (last row
    ``[0, 0, 0, 1]``). Origins are mapped as points (w = 1) and directions linearly (w = 0),
    in float64. Because ``M (o + t d) = M o + t (M d)`` for an affine ``M``, the grid-space
    ray has the *same* parameter ``t``: the returned values (and ``tmin``/``tmax``) are
    world ray parameters, with no rescaling even if ``M`` scales.
    """
    m = np.asarray(to_grid, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ParameterError(f"to_grid must be a finite 4x4 matrix, got shape {m.shape}")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ParameterError(f"to_grid must be affine (last row 0 0 0 1), got {m[3].tolist()}")
    o = _check_points("origins_world", origins_world)
    d = _check_points("directions_world", directions_world)
    o_grid = o @ m[:3, :3].T + m[:3, 3]
    d_grid = d @ m[:3, :3].T
    return first_hit(values, iso, o_grid, d_grid, tmin=tmin, tmax=tmax)


def trilinear(values, points) -> np.ndarray:
    """The trilinear interpolant at grid-space points (N, 3), float64, shape (N,).

    The cell is chosen by ``floor`` and clamped to valid cells, so points outside the box
    are extrapolated from the nearest boundary cell.
    """
    vals = _check_values(values)
    p = _check_points("points", points)
    return _field_at(vals.ravel(), vals.shape, p)


def gradient(values, points) -> np.ndarray:
    """Analytic gradient ``(df/dx, df/dy, df/dz)`` of the trilinear interpolant, (N, 3).

    Grid-space units (per cell), point order (X, Y, Z), not normalised. The cell is chosen
    by ``floor`` and clamped to valid cells; on a cell face the gradient (discontinuous
    there) is that of the cell on the face's upper side, except at the box's upper faces.
    """
    vals = _check_values(values)
    p = _check_points("points", points)
    cell = _cell_of(p, vals.shape)
    v = _corners(vals.ravel(), vals.shape, cell)
    lx, ly, lz = (p - cell).T

    # Difference along the derivative's axis, interpolate along the other two.
    dx = v[:, 1] - v[:, 0]                                   # (M, 2, 2): [b, c]
    dx = _lerp(_lerp(dx[:, 0, 0], dx[:, 1, 0], ly), _lerp(dx[:, 0, 1], dx[:, 1, 1], ly), lz)
    dy = v[:, :, 1] - v[:, :, 0]                             # (M, 2, 2): [a, c]
    dy = _lerp(_lerp(dy[:, 0, 0], dy[:, 1, 0], lx), _lerp(dy[:, 0, 1], dy[:, 1, 1], lx), lz)
    dz = v[:, :, :, 1] - v[:, :, :, 0]                       # (M, 2, 2): [a, b]
    dz = _lerp(_lerp(dz[:, 0, 0], dz[:, 1, 0], lx), _lerp(dz[:, 0, 1], dz[:, 1, 1], lx), ly)
    return np.stack([dx, dy, dz], axis=1)
