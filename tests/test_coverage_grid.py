"""The coverage grid (cells wholly inside some region) never calls a point
covered that the exact test does not, holds most of a large region's volume,
and follows the neighbour check's shrinking; `CacheIndex.covered` with it
gives the same answers as the weight sum without it."""

import numpy as np

from volcache.core.cache_index import CacheIndex, brute_force_query, ellipsoid_d2, ellipsoid_matrices
from volcache.core.coverage_grid import FULL_D, CoverageGrid
from volcache.tests.test_cache_index import near_boundary, random_records

BOX = (np.zeros(3), np.ones(3))


def test_marked_cells_lie_inside_a_region_everywhere():
    rng = np.random.default_rng(3)
    pos, axes, radii = random_records(60, rng, 0.05, 0.3, ratio=6.0)
    grid = CoverageGrid(*BOX, cells=1 << 15)
    grid.add(pos, axes, radii)
    full = np.flatnonzero(grid.count > 0)
    assert len(full) > 1000
    ijk = np.stack(np.unravel_index(full, tuple(grid.shape)), axis=1)
    # a cell's corners and random points of it: each point is inside one of
    # the regions that hold the cell; d^2 is convex, so its maximum over a
    # cell is at a corner and the corners decide
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    pts = grid.lo + (ijk[:, None, :] + corners[None]) * grid.h            # (cells, 8, 3)
    m6 = ellipsoid_matrices(axes, radii)
    worst = np.full(len(full), np.inf)
    for r in range(len(pos)):
        d2 = ellipsoid_d2((pts - pos[r]).reshape(-1, 3), np.repeat(m6[r:r + 1], pts.size // 3, 0))
        worst = np.minimum(worst, d2.reshape(len(full), 8).max(axis=1))
    assert worst.max() < 0.99, "a marked cell reaches outside every region"
    # and the grid is not merely cautious: cells the bound drops are few
    assert np.mean(worst < 0.9) > 0.5


def test_a_large_sphere_holds_most_of_its_volume_in_marked_cells():
    grid = CoverageGrid(*BOX, cells=1 << 18)             # h = 1/64
    r = 0.3
    grid.add(np.full((1, 3), 0.5), np.eye(3)[None], np.full((1, 3), r))
    held = (grid.count > 0).sum() * grid.h ** 3
    # the bound d + delta / r <= 0.99 keeps the cells within r (0.99 - delta / r)
    # of the centre: (0.99 - 0.045)^3 = 0.84 of the sphere
    assert 0.80 < held / (4 / 3 * np.pi * r ** 3) < 0.90


def test_counts_are_the_regions_holding_each_cell():
    """Marking counts each region once per cell it holds, whether a chunk's
    cells are counted over their span or sorted (regions far apart)."""
    rng = np.random.default_rng(11)
    for spread in (0.05, 1.0):       # clustered (the span) and scattered (sorted)
        pos, axes, radii = random_records(30, rng, 0.05, 0.2)
        pos = 0.5 + spread * (pos - 0.5)
        grid = CoverageGrid(*BOX, cells=1 << 18)
        grid.add(pos, axes, radii)
        want = np.zeros(len(grid.count), np.int64)
        for i in range(len(pos)):      # one region at a time: no repeats within one
            rho = FULL_D - grid.delta / radii[i].min()
            if rho > 0.5:
                cells = grid._cells(pos[i:i + 1], axes[i:i + 1], radii[i:i + 1], np.array([rho]))
                assert len(np.unique(cells)) == len(cells)
                want[cells] += 1
        assert want.any()
        assert np.array_equal(grid.count, want)


def test_remove_takes_out_exactly_what_add_put_in():
    rng = np.random.default_rng(5)
    pos, axes, radii = random_records(40, rng, 0.05, 0.3)
    grid = CoverageGrid(*BOX, cells=1 << 15)
    grid.add(pos, axes, radii)
    before = grid.count.copy()
    grid.add(pos[:10], axes[:10], radii[:10] * 0.7)
    grid.remove(pos[:10], axes[:10], radii[:10] * 0.7)
    assert np.array_equal(grid.count, before)
    grid.remove(pos, axes, radii)
    assert not grid.count.any()


def test_points_outside_the_box_or_not_finite_are_left_to_the_index():
    grid = CoverageGrid(*BOX, cells=1 << 12)
    grid.add(np.full((1, 3), 0.5), np.eye(3)[None], np.full((1, 3), 2.0))   # covers the box
    assert grid.full(np.array([[0.5, 0.5, 0.5]])).all()
    # past the grid's last cell (which may reach a little past the box: the
    # cell size is a cube root, 16 or 17 cells per axis here by the platform)
    top = float(grid.lo[1] + grid.shape[1] * grid.h)
    out = np.array([[-0.01, 0.5, 0.5], [0.5, top + 0.01, 0.5], [np.nan, 0.5, 0.5],
                    [np.inf, 0, 0]])
    assert not grid.full(out).any()


def test_covered_matches_the_weight_sum_through_insertion_and_shrinking():
    rng = np.random.default_rng(11)
    fast = CacheIndex(grid_bounds=BOX)
    plain = CacheIndex()
    pos, axes, radii = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    for n, lo, hi in [(30, 0.1, 0.4), (200, 0.01, 0.08), (40, 0.05, 0.3)]:
        p, a, r = random_records(n, rng, lo, hi, origin=-0.1)
        fast.add(p, a, r)
        plain.add(p, a, r)
        pos, axes, radii = np.concatenate([pos, p]), np.concatenate([axes, a]), np.concatenate([radii, r])
        ids = rng.choice(len(pos), 25, replace=False)
        radii[ids] *= rng.uniform(0.3, 1.0, (25, 3))
        fast.shrink(ids, radii[ids])
        plain.shrink(ids, radii[ids])
        pts = np.concatenate([rng.uniform(-0.3, 1.3, (20000, 3)),
                              near_boundary(pos, axes, radii, rng, 2000, 1e-6)])
        got = fast.covered(pts)
        assert np.array_equal(got, plain.coverage(pts, weighted=True) > 0)
        pi, _ = brute_force_query(pts, pos, axes, radii)
        inside = np.zeros(len(pts), bool)
        inside[pi] = True
        assert not (got & ~inside).any()
        assert fast._grid.full(pts).sum() > 0.2 * got.sum()   # the grid answered a share of them
