"""Interpolation: exact extrapolation under one record, reproduction of a
linear field, continuity across region boundaries, zero weight outside."""

import numpy as np
import pytest

from volcache.core.cache_index import CacheIndex, brute_force_query, ellipsoid_d2, ellipsoid_matrices
from volcache.core.interpolation import (RadianceCache, extrapolate, interpolate, smooth_weight,
                                         ward_weight)
from volcache.core.records import Records


def make(pos, L, grad, axes=None, radii=None):
    n = len(pos)
    return Records(position=pos, L=L, grad=grad, hess=np.zeros((n, 3, 3, 3)),
                   axes=np.broadcast_to(np.eye(3), (n, 3, 3)) if axes is None else axes,
                   radii=radii)


def cache_of(rec, **kw):
    idx = CacheIndex(**kw)
    idx.add(rec)
    return idx


def random_rotations(n, rng):
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def test_single_record_gives_its_extrapolation_exactly():
    rec = make(np.array([[0.2, -0.1, 0.5]]), np.array([[1.0, 2.0, 0.05]]),
               np.array([[[0.5, -1.0, 2.0], [0.0, 3.0, 0.0], [-1.0, 0.0, 0.0]]]),
               axes=random_rotations(1, np.random.default_rng(0)), radii=np.array([[0.1, 0.3, 0.6]]))
    rng = np.random.default_rng(1)
    pts = rec.position + rng.uniform(-0.6, 0.6, (5000, 3))
    L, w, cov = interpolate(rec, cache_of(rec), pts)
    d = pts - rec.position
    lin = d @ rec.grad[0].T
    want = rec.L + np.clip(lin, -rec.L, rec.L)   # first-order term clamped to [-L, L]
    y = np.einsum("ji,nj->ni", rec.axes[0], d) / rec.radii[0]
    inside = (y ** 2).sum(1) < 1 - 1e-9
    assert inside.sum() > 200 and (~inside).sum() > 200
    np.testing.assert_allclose(L[inside], want[inside], rtol=1e-14, atol=1e-15)
    assert np.all(cov[inside])
    # both clamps are exercised, per channel, and unclamped pairs are the plain
    # first-order extrapolation
    assert (lin[inside, 2] < -rec.L[0, 2]).any() and (lin[inside, 2] > rec.L[0, 2]).any()
    free = inside[:, None] & (np.abs(lin) <= rec.L)
    assert free[:, 0].sum() > 200 and free[:, 2].sum() > 20
    np.testing.assert_allclose(L[free], (rec.L + lin)[free], rtol=1e-14, atol=1e-15)
    assert L[inside].min() >= 0 and (L[inside] <= 2 * rec.L + 1e-15).all()
    # outside the ellipsoid: zero weight, zero radiance, not covered
    outside = (y ** 2).sum(1) > 1 + 1e-9
    assert np.all(w[outside] == 0) and not cov[outside].any() and np.all(L[outside] == 0)
    np.testing.assert_allclose(w[inside], (1 - (y[inside] ** 2).sum(1)) ** 2, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("kind", ["smooth", "ward"])
def test_linear_field_is_reproduced_by_overlapping_records(kind):
    rng = np.random.default_rng(2)
    a = np.array([5.0, 4.0, 6.0])
    B = rng.uniform(-1, 1, (3, 3))    # L(x) = a + B x stays positive on and near the unit cube
    n = 400
    pos = rng.random((n, 3))
    rec = make(pos, a + pos @ B.T, np.broadcast_to(B, (n, 3, 3)).copy(), axes=random_rotations(n, rng),
               radii=rng.uniform(0.05, 0.3, (n, 3)))
    pts = rng.random((20000, 3))
    L, w, cov = interpolate(rec, cache_of(rec), pts, kind)
    assert cov.mean() > 0.9 and (a - 1.5 * np.abs(B).sum(1) > 0).all()  # no clamping involved
    np.testing.assert_allclose(L[cov], a + pts[cov] @ B.T, rtol=1e-12)


def line_profile(rec, idx, steps):
    t = np.linspace(0.0, 1.0, steps)
    pts = np.array([-0.3, 0.0, 0.0]) + t[:, None] * np.array([0.6, 0.02, 0.0])
    return interpolate(rec, idx, pts)[0]


def test_continuous_across_a_region_boundary():
    # record 0 covers the whole line; record 1 (different field) ends half-way
    rec = make(np.array([[0.0, 0.0, 0.0], [-0.2, 0.0, 0.0]]),
               np.array([[1.0, 1.0, 1.0], [3.0, 0.5, 2.0]]),
               np.array([[[0.2, 0, 0]] * 3, [[-1.0, 0.3, 0]] * 3]),
               radii=np.array([[0.5, 0.5, 0.5], [0.25, 0.1, 0.2]]))
    idx = cache_of(rec)
    jumps = [np.abs(np.diff(line_profile(rec, idx, n), axis=0)).max() for n in (2001, 4001, 8001)]
    # a continuous profile: the largest step halves with the spacing (a jump would not)
    assert jumps[1] < 0.6 * jumps[0] and jumps[2] < 0.6 * jumps[1]
    assert jumps[2] < 3e-3
    # the same records with a weight that does not vanish at the boundary do jump
    import volcache.core.interpolation as interp
    flat = lambda d2: (np.asarray(d2) <= 1.0).astype(float)
    orig = interp.smooth_weight
    try:
        interp.smooth_weight = flat
        jump_flat = np.abs(np.diff(line_profile(rec, idx, 8001), axis=0)).max()
    finally:
        interp.smooth_weight = orig
    assert jump_flat > 0.1


def test_weights():
    d2 = np.array([0.0, 0.25, 0.999999, 1.0, 1.5])
    np.testing.assert_allclose(smooth_weight(d2), [1.0, 0.5625, 1e-12, 0.0, 0.0], atol=1e-15)
    # zero slope at d = 1: w(1 - h) = O(h^2)
    h = 1e-4
    assert smooth_weight((1 - h) ** 2) < 5 * h * h
    w = ward_weight(d2)
    assert w[0] == pytest.approx(1e6) and w[1] == pytest.approx(1.0) and w[3] == 0 and w[4] == 0


def test_radiance_cache_incremental_and_coverage():
    rng = np.random.default_rng(5)
    n = 300
    pos = rng.random((n, 3))
    rec = make(pos, rng.random((n, 3)) + 0.5, rng.normal(size=(n, 3, 3)) * 0.1,
               axes=random_rotations(n, rng), radii=rng.uniform(0.05, 0.2, (n, 3)))
    cache = RadianceCache()
    for part in np.array_split(np.arange(n), 4):
        ids = cache.add(rec.subset(part))
        assert list(ids) == list(part)
    pts = rng.random((3000, 3))
    L1, w1, c1 = cache.lookup(pts)
    L2, w2, c2 = interpolate(rec, cache_of(rec), pts)
    np.testing.assert_allclose(L1, L2, rtol=1e-12)
    np.testing.assert_allclose(w1, w2, rtol=1e-12)
    # coverage weights = sum of (1 - d^2)^2 over the brute-force pairs
    pi, ri = brute_force_query(pts, rec.position, rec.axes, rec.radii)
    d2 = ellipsoid_d2(pts[pi] - rec.position[ri], ellipsoid_matrices(rec.axes, rec.radii)[ri])
    want = np.bincount(pi, weights=smooth_weight(d2), minlength=len(pts))
    np.testing.assert_allclose(cache.coverage(pts), want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(cache.index.coverage(pts, weighted=True), want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(w1, want, rtol=1e-4, atol=1e-6)
    # extrapolate() itself, pair by pair
    ext = extrapolate(rec, pi, ri, pts)
    np.testing.assert_allclose(ext, np.maximum(rec.L[ri] + np.einsum("kcj,kj->kc", rec.grad[ri],
                                                                      pts[pi] - rec.position[ri]), 0))


def test_a_thread_pool_splits_lookups_without_changing_them(monkeypatch):
    from concurrent.futures import ThreadPoolExecutor
    from volcache.core import interpolation
    monkeypatch.setattr(interpolation, "SPLIT", 100)
    rng = np.random.default_rng(6)
    n = 200
    rec = make(rng.random((n, 3)), rng.random((n, 3)) + 0.5, rng.normal(size=(n, 3, 3)) * 0.1,
               axes=random_rotations(n, rng), radii=rng.uniform(0.05, 0.2, (n, 3)))
    pts = rng.random((1000, 3))
    alone = RadianceCache(rec)
    with ThreadPoolExecutor(3) as pool:
        shared = RadianceCache(rec, pool=pool)
        for a, b in zip(alone.lookup(pts), shared.lookup(pts)):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(alone.coverage(pts), shared.coverage(pts))
        assert shared.index.stats["queries"] == 2 * len(pts)   # every part counted once



def test_lookup_chunks_do_not_change_the_result():
    """The renderer's larger chunks (`lookup_chunk` and the index's `chunk`,
    cached.RENDER_LOOKUP_CHUNK) give the default's answer bit for bit: a
    point's pairs, and the order they are summed in, do not depend on
    which chunk the point falls in."""
    rng = np.random.default_rng(8)
    n = 300
    rec = make(rng.random((n, 3)), rng.random((n, 3)) + 0.5, rng.normal(size=(n, 3, 3)) * 0.3,
               axes=random_rotations(n, rng), radii=rng.uniform(0.05, 0.3, (n, 3)))
    pts = rng.random((20000, 3))
    ref = RadianceCache(rec).lookup(pts)
    assert ref[2].mean() > 0.9
    for lookup_chunk, chunk in ((16384, 16384), (777, 8192), (5000, 1000)):
        got = RadianceCache(rec, lookup_chunk=lookup_chunk, chunk=chunk).lookup(pts)
        for a, b in zip(ref, got):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="lookup_chunk"):
        RadianceCache(rec, lookup_chunk=0)

def test_mismatched_index_and_bad_weight():
    rec = make(np.zeros((2, 3)), np.ones((2, 3)), np.zeros((2, 3, 3)), radii=np.ones((2, 3)))
    idx = CacheIndex()
    idx.add(rec.subset([0]))
    with pytest.raises(ValueError, match="add every batch to both"):
        interpolate(rec, idx, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="smooth, ward"):
        interpolate(rec, cache_of(rec), np.zeros((1, 3)), "gauss")
