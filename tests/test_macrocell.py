"""Min-max bricks and the empty-space distance field (numpy only).

Both are checked against brute force: the brick bounds against explicit min/max over
each brick's nodes, the distance field against the Chebyshev distance to every occupied
brick. An underestimated distance would only cost speed, an overestimated one would
skip surface, so the test demands equality (below the cap)."""

import numpy as np
import pytest

from isomitsuba.traversal.macrocell import (MAX_DISTANCE, brick_minmax,
                                            cell_straddle_bits, empty_distance,
                                            occupied_box)


@pytest.mark.parametrize("shape,brick", [((5, 7, 9), 2), ((9, 9, 8), 4), ((3, 17, 6), 8)])
def test01_brick_minmax_brute_force(shape, brick):
    rng = np.random.default_rng(0)
    v = rng.normal(size=shape).astype(np.float32)
    lo, hi = brick_minmax(v, brick)
    cells = np.array(shape) - 1
    assert lo.shape == tuple(-(-cells // brick))
    for k, j, i in np.ndindex(lo.shape):
        # Nodes [m*b, (m+1)*b] inclusive, clipped to the grid
        block = v[k * brick:(k + 1) * brick + 1, j * brick:(j + 1) * brick + 1,
                  i * brick:(i + 1) * brick + 1]
        assert lo[k, j, i] == block.min() and hi[k, j, i] == block.max()


def chebyshev_brute(occupied, cap):
    pts = np.argwhere(occupied)
    out = np.full(occupied.shape, cap, dtype=np.int64)
    if len(pts):
        for idx in np.ndindex(occupied.shape):
            out[idx] = min(cap, np.abs(pts - np.array(idx)).max(axis=1).min())
    return out


@pytest.mark.parametrize("density", [0.0, 0.002, 0.05, 0.5, 1.0])
def test02_empty_distance_is_exact(density):
    rng = np.random.default_rng(1)
    shape = (6, 11, 13)
    mins = rng.uniform(0, 1, shape).astype(np.float32)
    maxs = mins + 0.01
    occupied = rng.uniform(0, 1, shape) < density
    iso = 2.0                                     # only the bricks raised below hold it
    mins[occupied], maxs[occupied] = 1.5, 2.5
    dist = empty_distance(mins, maxs, iso)
    assert dist.dtype == np.uint8
    assert np.array_equal(dist, chebyshev_brute(occupied, MAX_DISTANCE))


def test03_iso_at_brick_bounds_counts_as_occupied():
    mins = np.zeros((1, 1, 3), np.float32)
    maxs = np.array([[[1.0, 2.0, 3.0]]], np.float32)
    assert empty_distance(mins, maxs, 2.0).tolist() == [[[1, 0, 0]]]
    assert empty_distance(mins, maxs, 0.0).tolist() == [[[0, 0, 0]]]


def test04_distance_capped():
    occupied = np.zeros((1, 1, 80), bool)
    occupied[0, 0, 0] = True
    mins = np.where(occupied, 0.0, 5.0).astype(np.float32)
    dist = empty_distance(mins, mins + 1, 0.5, cap=10)
    # exact up to EXACT_DISTANCE (8), a lower bound from the coarse grid beyond it
    # (true distance x: at least 4 * floor(x / 4) - 3), capped
    from isomitsuba.traversal.macrocell import EXACT_DISTANCE
    assert dist[0, 0, :EXACT_DISTANCE + 1].tolist() == list(range(EXACT_DISTANCE + 1))
    x = np.arange(80)
    assert np.all(dist[0, 0] <= np.minimum(x, 10))
    assert np.all(dist[0, 0] >= np.minimum(np.maximum(4 * (x // 4) - 3, 0), 10))
    assert dist.max() == 10


@pytest.mark.parametrize("brick", [2, 4])
def test05_occupied_box_brute_force(brick):
    """The box of the bricks that may hold the iso-value contains every cell whose
    corners straddle it, and is the tightest such box of whole bricks."""
    rng = np.random.default_rng(5)
    shape = (12, 15, 10)                                  # (Z, Y, X) nodes
    v = rng.uniform(0, 1, shape).astype(np.float32)
    v[3:7, 2:9, 4:8] += 5                                 # the only part above 5
    mins, maxs = brick_minmax(v, brick)
    lo, hi = occupied_box(mins, maxs, 5.2, brick, shape[::-1])
    # Cells with a corner above and a corner below 5.2 (x, y, z)
    cells = np.argwhere([[[(v[k:k + 2, j:j + 2, i:i + 2].min() <= 5.2 <=
                            v[k:k + 2, j:j + 2, i:i + 2].max())
                           for i in range(shape[2] - 1)] for j in range(shape[1] - 1)]
                         for k in range(shape[0] - 1)])[:, ::-1]
    assert (cells.min(0) >= lo).all() and (cells.max(0) + 1 <= hi).all()
    occ = np.argwhere((mins <= 5.2) & (maxs >= 5.2))[:, ::-1]
    assert lo == (occ.min(0) * brick).tolist()
    assert hi == np.minimum((occ.max(0) + 1) * brick, np.array(shape[::-1]) - 1).tolist()
    # An iso-value nothing reaches: an empty box
    assert occupied_box(mins, maxs, 99.0, brick, shape[::-1])[1] == [-1.0] * 3


@pytest.mark.parametrize("shape", [(5, 7, 9), (2, 2, 2), (4, 3, 6), (8, 8, 8)])
@pytest.mark.parametrize("dtype", ["uint8", "int16", "float32"])
def test06_cell_straddle_bits_brute_force(shape, dtype):
    """Per 2^3 brick, bit dx + 2 dy + 4 dz is set exactly where that cell's 8 corners
    have min <= iso <= max (iso at a sample value: touching corners count), clear for
    cells beyond the grid (odd node counts: partial bricks)."""
    rng = np.random.default_rng(6)
    v = rng.integers(0, 12, size=shape).astype(dtype)
    for iso in (5.0, 5.5, 0.0, 11.0, -1.0):
        bits = cell_straddle_bits(v, iso)
        cz, cy, cx = (n - 1 for n in shape)
        assert bits.shape == (-(-cz // 2), -(-cy // 2), -(-cx // 2))
        for k, j, i in np.ndindex(bits.shape):
            want = 0
            for dz in (0, 1):
                for dy in (0, 1):
                    for dx in (0, 1):
                        z, y, x = 2 * k + dz, 2 * j + dy, 2 * i + dx
                        if z < cz and y < cy and x < cx:
                            c = v[z:z + 2, y:y + 2, x:x + 2]
                            if c.min() <= iso <= c.max():
                                want |= 1 << (dx + 2 * dy + 4 * dz)
            assert bits[k, j, i] == want, (iso, k, j, i)


@pytest.mark.usefixtures("variant")
@pytest.mark.parametrize("shape", [(5, 7, 9), (2, 2, 2), (6, 4, 3), (9, 8, 8)])
@pytest.mark.parametrize("dtype", ["uint8", "int16", "uint16", "float16", "float32"])
def test07_cell_bits_kernel_equals_numpy(mi, dr, shape, dtype):
    """The entries the loop reads (distance | cell bits << 8, two to a word), built by
    the Dr.Jit kernel on the grid store (every stored type, odd shapes: partial words
    and bricks), equal those of the numpy functions, for iso-values at and between the
    samples' values."""
    from isomitsuba.shape import IsoSurface
    from isomitsuba.traversal.macrocell import pack_halves
    rng = np.random.default_rng(7)
    v = rng.integers(0, 12, size=shape).astype(dtype)
    v.flat[0], v.flat[-1] = 0, 11                   # the data range: 0 .. 11
    surface = IsoSurface(v, iso=5.0)
    trav = surface.grid_traversal
    assert trav.skip.cell_bits and trav._grid is not None
    for iso in (5.0, 5.5, 1.0, 10.0, 3.25):       # strictly inside the data range
        surface.set_iso(iso)
        d = empty_distance(trav._mins, trav._maxs, iso).ravel().astype(np.uint16)
        want = pack_halves(d | (cell_straddle_bits(v, iso).ravel().astype(np.uint16) << 8),
                           True)
        assert np.array_equal(np.array(trav.skip.distance), np.array(want)), iso
