"""The cache index returns exactly the records whose ellipsoids contain each
point (checked against brute force), with incremental insertion."""

import numpy as np
import pytest

from volcache.core.cache_index import (CacheIndex, brute_force_query, ellipsoid_d2,
                                       ellipsoid_matrices)


def random_records(n, rng, r_lo=0.01, r_hi=0.2, ratio=10.0, origin=0.0):
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q[np.linalg.det(q) < 0, :, 0] *= -1
    g = np.exp(rng.uniform(np.log(r_lo), np.log(r_hi), (n, 1)))
    rho = np.exp(rng.uniform(0, np.log(ratio), (n, 1)))
    radii = g * rho ** np.array([[-0.5, 0.0, 0.5]]) * rng.uniform(0.8, 1.0, (n, 3))
    return origin + rng.random((n, 3)), q, radii


def near_boundary(pos, axes, radii, rng, m, rel):
    """Points at normalised distance 1 + rel (signed) from random records."""
    i = rng.integers(0, len(pos), m)
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    s = 1.0 + rel * rng.choice([-1.0, 1.0], m)
    return pos[i] + np.einsum("nij,nj->ni", axes[i], radii[i] * u * s[:, None])


def pairs(pi, ri):
    s = set(zip(pi.tolist(), ri.tolist()))
    assert len(s) == len(pi), "duplicate pairs"
    return s


@pytest.mark.parametrize("kw", [dict(), dict(entries_per_record=8), dict(mode="levels"),
                                dict(mode="levels", cells_per_radius=2.5), dict(cell_exponent=-3),
                                dict(min_entries=1 << 16), dict(chunk=333)])
def test_matches_brute_force_with_incremental_insertion(kw):
    rng = np.random.default_rng(7)
    # batches whose sizes drift (small records first, then large) force grid rebuilds
    batches = [random_records(n, rng, lo, hi) for n, lo, hi in
               [(300, 0.005, 0.02), (200, 0.01, 0.05), (400, 0.02, 0.2), (50, 0.1, 0.3), (1, 0.05, 0.05)]]
    idx = CacheIndex(**kw)
    pos, axes, radii = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
    for b, (p, a, r) in enumerate(batches):
        ids = idx.add(p, a, r)
        assert list(ids) == list(range(len(pos), len(pos) + len(p)))
        pos, axes, radii = np.concatenate([pos, p]), np.concatenate([axes, a]), np.concatenate([radii, r])
        pts = np.concatenate([rng.uniform(-0.2, 1.2, (1500, 3)),
                              near_boundary(pos, axes, radii, rng, 500, 1e-3),
                              near_boundary(pos, axes, radii, rng, 500, 1e-6),   # float64 band
                              near_boundary(pos, axes, radii, rng, 100, 1e-12)])
        got = pairs(*idx.query(pts))
        want = pairs(*brute_force_query(pts, pos, axes, radii))
        assert got == want, f"after batch {b}: {len(got - want)} extra, {len(want - got)} missing"
        assert len(want) > 500
    if kw.get("mode", "grid") == "grid" and "cell_exponent" not in kw:
        assert idx.stats["rebuilds"] >= 1  # the drift above did exercise a rebuild
    assert idx.stats["rechecked"] > 0


@pytest.mark.parametrize("kw", [dict(), dict(mode="levels")])
def test_shrink_matches_brute_force_with_the_new_radii(kw):
    """The neighbour check shrinks records in place: queries after `shrink`
    (and after later insertions) return the brute-force pairs of the new
    radii, including points near the new boundaries; growing is refused."""
    rng = np.random.default_rng(11)
    pos, axes, radii = random_records(400, rng, 0.02, 0.2)
    idx = CacheIndex(**kw)
    idx.add(pos, axes, radii)
    ids = rng.choice(len(pos), 150, replace=False)
    radii = radii.copy()
    radii[ids] *= rng.uniform(0.2, 0.9, (len(ids), 1))
    idx.shrink(ids, radii[ids])
    pts = np.concatenate([rng.uniform(-0.2, 1.2, (3000, 3)),
                          near_boundary(pos[ids], axes[ids], radii[ids], rng, 1000, 1e-6)])
    assert pairs(*idx.query(pts)) == pairs(*brute_force_query(pts, pos, axes, radii))
    p2, a2, r2 = random_records(100, rng, 0.02, 0.2)
    idx.add(p2, a2, r2)
    pos, axes, radii = np.concatenate([pos, p2]), np.concatenate([axes, a2]), np.concatenate([radii, r2])
    pts = np.concatenate([rng.uniform(-0.2, 1.2, (3000, 3)),
                          near_boundary(pos[ids], axes[ids], radii[ids], rng, 1000, 1e-6)])
    got = pairs(*idx.query(pts))
    want = pairs(*brute_force_query(pts, pos, axes, radii))
    assert got == want, f"{len(got - want)} extra, {len(want - got)} missing"
    _, _, d2 = idx.query(pts, return_d2=True)
    pi, ri = brute_force_query(pts, pos, axes, radii)
    assert len(d2) == len(pi)
    with pytest.raises(ValueError, match="no larger than before"):
        idx.shrink(ids[:1], radii[ids[:1]] * 1.5)


def test_far_from_origin_and_aliased_cells():
    rng = np.random.default_rng(3)
    pos, axes, radii = random_records(200, rng, origin=1e4)  # float32 offsets stay precise
    idx = CacheIndex()
    idx.add(pos, axes, radii)
    pts = np.concatenate([1e4 + rng.random((3000, 3)), near_boundary(pos, axes, radii, rng, 2000, 1e-6)])
    assert pairs(*idx.query(pts)) == pairs(*brute_force_query(pts, pos, axes, radii))
    # cell coordinates wrap at 19 bits in a key: a point 2^19 cells away shares the
    # key of a record's cell and must still be rejected by the exact test
    shifted = pos + [2.0 ** 19 * idx.cell_sizes[0], 0.0, 0.0]
    assert idx.query(pos)[0].size >= len(pos)
    assert idx.query(shifted)[0].size == 0


def test_d2_and_coverage():
    rng = np.random.default_rng(4)
    pos, axes, radii = random_records(500, rng)
    idx = CacheIndex()
    idx.add(pos[:250], axes[:250], radii[:250])
    idx.add(pos[250:], axes[250:], radii[250:])
    pts = rng.random((4000, 3))
    pi, ri, d2 = idx.query(pts, return_d2=True)
    # d^2 = |R^-1 A^T (x - x_i)|^2, the definition
    y = np.einsum("nji,nj->ni", axes[ri], pts[pi] - pos[ri]) / radii[ri]
    np.testing.assert_allclose(d2, (y ** 2).sum(1), rtol=2e-5, atol=1e-6)
    assert d2.dtype == np.float64 and np.all(d2 <= 1.0)
    bp, _ = brute_force_query(pts, pos, axes, radii)
    np.testing.assert_array_equal(idx.coverage(pts), np.bincount(bp, minlength=len(pts)))
    assert idx.coverage(pts).sum() > len(pts)


def test_ellipsoid_d2_definition():
    rng = np.random.default_rng(5)
    _, axes, radii = random_records(100, rng)
    delta = rng.normal(size=(100, 3)) * 0.1
    y = np.einsum("nji,nj->ni", axes, delta) / radii
    np.testing.assert_allclose(ellipsoid_d2(delta, ellipsoid_matrices(axes, radii)), (y ** 2).sum(1),
                               rtol=1e-12)


def test_empty_and_bad_input():
    idx = CacheIndex()
    pi, ri = idx.query(np.zeros((5, 3)))
    assert pi.size == ri.size == 0
    assert list(idx.coverage(np.zeros((3, 3)))) == [0, 0, 0]
    assert idx.add(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3))).size == 0
    idx.add(np.zeros((1, 3)), np.eye(3)[None], np.full((1, 3), 0.5))
    pi, ri, d2 = idx.query(np.zeros((0, 3)), return_d2=True)
    assert pi.size == 0 and d2.size == 0
    assert list(idx.coverage([[0.0, 0, 0.4], [0.0, 0, 0.6], [np.nan, 0, 0]])) == [1, 0, 0]
    with pytest.raises(ValueError, match="radii > 0"):
        idx.add(np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="differ in length"):
        idx.add(np.zeros((2, 3)), np.eye(3)[None], np.ones((1, 3)))


def test_failed_add_leaves_index_unchanged():
    rng = np.random.default_rng(6)
    pos, axes, radii = random_records(50, rng, 0.001, 0.002, ratio=2.0)
    idx = CacheIndex(cell_exponent=-10)
    idx.add(pos, axes, radii)
    pts = near_boundary(pos, axes, radii, rng, 2000, 0.3)
    before = pairs(*idx.query(pts))
    assert len(before) > 500
    far = pos[:1] + [2000.0, 0, 0]   # 2^21 cells of 2^-10 away: beyond the 19-bit key range
    with pytest.raises(ValueError, match="span more than"):
        idx.add(far, axes[:1], radii[:1])
    assert len(idx) == 50 and pairs(*idx.query(pts)) == before
    assert idx.add(pos[:1], axes[:1], radii[:1]).tolist() == [50]
