"""Valid regions: the radii formula against a numeric integral of the METHOD.md
error, scaling laws, clamps, axis conventions, and the first-order baseline."""

import numpy as np
import pytest

from volcache.core.errors import SceneError
from volcache.core.valid_region import (LUMA, default_radius_limits, first_order_regions,
                                        peak_cap, second_order_regions)

BIG = dict(r_min=1e-9, r_max=1e9)


def rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def grey(L, H):
    """Same L and Hessian in every channel, so luminance = that channel."""
    return np.full((1, 3), L), np.broadcast_to(H, (1, 3, 3, 3)).copy()


def ball_integral(f, R, n=120):
    """Midpoint rule of f over the ball |x| <= R (f takes (K,3) points)."""
    t = (np.arange(n) + 0.5) / n * 2 * R - R
    x = np.stack(np.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    x = x[np.einsum("ij,ij->i", x, x) <= R * R]
    return f(x).sum() * (2 * R / n) ** 3


def test_radius_integrates_to_half_eps_along_each_eigen_axis():
    rng = np.random.default_rng(1)
    Q = rotation(rng)
    lam = np.array([-3.0, 0.7, 12.0])
    H = Q @ np.diag(lam) @ Q.T
    Lv, eps = 0.8, 0.01
    axes, radii = second_order_regions(*grey(Lv, H), eps, **BIG, max_ratio=1e9)
    A, R = axes[0], radii[0]
    for i in range(3):
        j = np.argmax(np.abs(Q.T @ A[:, i]))  # the true eigen-axis this column is
        assert abs(Q[:, j] @ A[:, i]) == pytest.approx(1, abs=1e-12)
        e = lambda x: np.abs(lam[j]) * (x @ Q[:, j]) ** 2 / (2 * Lv)  # one eigen-term of e(x*)
        # the published constant 15/(4 pi) integrates to eps/2 (see module docstring)
        assert ball_integral(e, R[i]) == pytest.approx(eps / 2, rel=3e-3)
        assert R[i] == pytest.approx((15 * Lv * eps / (4 * np.pi * abs(lam[j]))) ** 0.2, rel=1e-12)
    assert np.all(np.diff(R) >= 0)  # shortest first: the largest |lambda|
    np.testing.assert_allclose(abs(A[:, 0] @ Q[:, 2]), 1, atol=1e-12)


def test_scaling_laws():
    rng = np.random.default_rng(2)
    H = rng.normal(size=(3, 3))
    H = H + H.T
    L, Hs = grey(0.5, H)
    _, R = second_order_regions(L, Hs, 0.01, **BIG, max_ratio=1e9)
    _, R_eps = second_order_regions(L, Hs, 0.01 * 32, **BIG, max_ratio=1e9)
    _, R_lam = second_order_regions(L, Hs * 32, 0.01, **BIG, max_ratio=1e9)
    _, R_L = second_order_regions(L * 32, Hs, 0.01, **BIG, max_ratio=1e9)
    np.testing.assert_allclose(R_eps, 2 * R, rtol=1e-12)    # R ~ eps^(1/5)
    np.testing.assert_allclose(R_lam, R / 2, rtol=1e-12)    # R ~ |lambda|^(-1/5)
    np.testing.assert_allclose(R_L, 2 * R, rtol=1e-12)      # R ~ L^(1/5)
    _, R_neg = second_order_regions(L, -Hs, 0.01, **BIG, max_ratio=1e9)
    np.testing.assert_allclose(R_neg, R, rtol=1e-12)        # only |lambda| matters


def test_luminance_scalar_weights_channels():
    # only the blue channel curves: the luminance Hessian is 0.0722 of it
    H = np.zeros((1, 3, 3, 3))
    H[0, 2] = np.diag([4.0, 1.0, 0.25])
    L = np.array([[1.0, 1.0, 1.0]])
    _, R = second_order_regions(L, H, 0.02, **BIG, max_ratio=1e9)
    expect = (15 * 1.0 * 0.02 / (4 * np.pi * LUMA[2] * np.array([4, 1, 0.25]))) ** 0.2
    np.testing.assert_allclose(R[0], expect, rtol=1e-12)
    _, Rw = second_order_regions(L, H, 0.02, **BIG, max_ratio=1e9, scalar="worst")
    np.testing.assert_allclose(Rw[0], expect * LUMA[2] ** 0.2, rtol=1e-12)


def test_worst_channel_picks_smallest_region_and_skips_dark_channels():
    rng = np.random.default_rng(3)
    H = np.zeros((2, 3, 3, 3))
    Qs = [rotation(rng) for _ in range(3)]
    for c, s in enumerate([1.0, 50.0, 5.0]):
        H[:, c] = Qs[c] @ np.diag([s, 2 * s, 3 * s]) @ Qs[c].T
    L = np.array([[1.0, 1.0, 1.0], [1.0, 0.0, 1.0]])  # record 1: green is dark
    axes, R = second_order_regions(L, H, 0.01, **BIG, max_ratio=1e9, scalar="worst")
    for n, c in [(0, 1), (1, 2)]:
        expect = (15 * 0.01 / (4 * np.pi * H[n, c].trace() / 6 * np.array([3, 2, 1]))) ** 0.2
        np.testing.assert_allclose(R[n], expect, rtol=1e-10)
        np.testing.assert_allclose(np.abs(axes[n, :, 0] @ Qs[c][:, 2]), 1, atol=1e-10)


def test_clamps_and_ratio_cap():
    r_min, r_max = 0.01, 2.0
    H = np.zeros((4, 3, 3, 3))
    H[1] = np.diag([1.0, 0.0, 0.0])       # lambda = 0 on two axes
    H[2] = np.diag([1e12, 1.0, 1.0])      # huge curvature on x
    H[3] = np.diag([1.0, 1.0, 1.0])
    L = np.array([[0.0] * 3, [1.0] * 3, [1.0] * 3, [0.0] * 3])  # L = 0 beats lambda = 0
    axes, R = second_order_regions(L, H, 0.01, r_min, r_max, max_ratio=1e9)
    np.testing.assert_array_equal(R[0], [r_min] * 3)
    np.testing.assert_array_equal(R[3], [r_min] * 3)
    assert R[1, 1] == R[1, 2] == r_max and r_min < R[1, 0] < r_max
    assert R[2, 0] == r_min and r_min < R[2, 1] < r_max
    _, Rc = second_order_regions(L, H, 0.01, r_min, r_max, max_ratio=4.0)
    np.testing.assert_allclose(Rc[1], [R[1, 0], 4 * R[1, 0], 4 * R[1, 0]])
    np.testing.assert_allclose(Rc[2], [r_min, 4 * r_min, 4 * r_min])
    assert np.all(Rc <= r_max) and np.all(Rc >= r_min)


def test_gradient_bound_limits_the_first_order_term_per_axis():
    # one isotropic Hessian (all radii equal), a gradient along x only: the
    # bound shrinks the x axis to kappa L / |g_x| and leaves y, z alone, so
    # the first-order change at the region's edge is kappa L along every axis
    rng = np.random.default_rng(7)
    n = 50
    L = rng.uniform(0.5, 2.0, (n, 3))
    H = np.zeros((n, 3, 3, 3))
    H[:] = np.eye(3) * 1e-3
    G = np.zeros((n, 3, 3))
    gx = rng.uniform(1.0, 10.0, n)
    G[:, :, 0] = gx[:, None]                       # same gradient in every channel
    kappa = 0.5
    axes0, R0 = second_order_regions(L, H, 0.05, 1e-4, 10.0, max_ratio=1e9)
    axes, R = second_order_regions(L, H, 0.05, 1e-4, 10.0, max_ratio=1e9, grad=G, kappa=kappa)
    Ls = L @ LUMA
    want = np.minimum(kappa * Ls / gx, R0[:, 0])
    np.testing.assert_allclose(R[:, 0], want, rtol=1e-12)
    np.testing.assert_allclose(np.abs(axes[:, 0, 0]), 1.0, atol=1e-9)   # the short axis is x
    np.testing.assert_allclose(R[:, 1:], R0[:, 1:], rtol=1e-12)
    assert (gx * R[:, 0] <= kappa * Ls * (1 + 1e-12)).all()
    # the axis-ratio cap applies after the bound
    _, Rc = second_order_regions(L, H, 0.05, 1e-4, 10.0, max_ratio=2.0, grad=G, kappa=kappa)
    assert (Rc[:, 2] <= 2.0 * Rc[:, 0] * (1 + 1e-12)).all()
    # no gradient or no kappa: unchanged
    np.testing.assert_array_equal(second_order_regions(L, H, 0.05, 1e-4, 10.0, max_ratio=1e9,
                                                       grad=G)[1], R0)


def ellipsoid_surface(axes, radii, m=4000, seed=3):
    """m points on each record's region boundary, (N, m, 3) offsets."""
    v = np.random.default_rng(seed).normal(size=(m, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return np.einsum("nij,nj,mj->nmi", axes, radii, v)


def test_peak_cap_keeps_the_first_order_rise_below_the_quadratics_peak():
    """Brute force: over each region (points on its boundary, where a linear
    term peaks) the capped gradient's first-order change never exceeds the
    largest rise of the record's own quadratic L + g.d + d^T H d / 2 along
    the gradient (a fine grid of s), and reaches it where the cap acts;
    gradients along which the quadratic is not concave are left alone."""
    rng = np.random.default_rng(11)
    n = 200
    axes = np.array([rotation(rng) for _ in range(n)])
    radii = np.sort(rng.uniform(0.2, 3.0, (n, 3)), axis=1)
    g = rng.normal(size=(n, 3)) * rng.uniform(0.01, 1.0, (n, 1))
    A = rng.normal(size=(n, 3, 3))
    H = 0.5 * (A + np.swapaxes(A, 1, 2)) * rng.uniform(0.01, 1.0, (n, 1, 1))
    s = peak_cap(axes, radii, g, H)
    gc = g * s[:, None]
    first = np.einsum("nmi,ni->nm", ellipsoid_surface(axes, radii), gc).max(axis=1)
    u = g / np.linalg.norm(g, axis=1)[:, None]
    t = np.concatenate([[0.0], np.geomspace(1e-4, 1e4, 20001)])
    quad = (np.linalg.norm(g, axis=1)[:, None] * t
            + 0.5 * np.einsum("ni,nij,nj->n", u, H, u)[:, None] * t * t)
    rise = quad.max(axis=1)                       # huge (the grid's end) where not concave
    concave = np.einsum("ni,nij,nj->n", u, H, u) < 0
    assert concave.any() and (~concave).any() and (s < 1).any()
    assert (first <= rise * (1 + 1e-6)).all()
    np.testing.assert_allclose(first[s < 1], rise[s < 1], rtol=1e-2)   # tight (boundary sampled)
    np.testing.assert_array_equal(s[~concave], 1.0)
    assert (s > 0).all() and (s <= 1).all()


def test_isotropic_is_min_radius_sphere():
    rng = np.random.default_rng(4)
    h = rng.normal(size=(20, 3, 3, 3))
    h = h + np.swapaxes(h, -1, -2)
    L = rng.random((20, 3)) + 0.1
    _, Ra = second_order_regions(L, h, 0.05, 1e-3, 10.0, max_ratio=1e9)
    axes, Ri = second_order_regions(L, h, 0.05, 1e-3, 10.0, anisotropic=False)
    np.testing.assert_array_equal(Ri, np.repeat(Ra[:, :1], 3, 1))
    np.testing.assert_array_equal(axes, np.broadcast_to(np.eye(3), (20, 3, 3)))


def test_axes_are_rotations_aligned_with_eigenvectors():
    rng = np.random.default_rng(5)
    n = 500
    h = rng.normal(size=(n, 3, 3, 3))
    h = h + np.swapaxes(h, -1, -2)
    L = rng.random((n, 3)) + 0.1
    axes, R = second_order_regions(L, h, 0.05, **BIG, max_ratio=1e9)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", axes, axes), np.broadcast_to(np.eye(3), (n, 3, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(axes), 1, atol=1e-12)
    Hl = np.einsum("c,ncij->nij", LUMA, h)
    D = np.einsum("nji,njk,nkl->nil", axes, Hl, axes)  # diagonal in the ellipsoid frame
    off = D - np.einsum("nii->ni", D)[..., None] * np.eye(3)
    assert np.abs(off).max() < 1e-10 * np.abs(D).max()
    lam = np.abs(np.einsum("nii->ni", D))
    np.testing.assert_allclose(R, (15 * (L @ LUMA)[:, None] * 0.05 / (4 * np.pi * lam)) ** 0.2, rtol=1e-9)


def test_first_order_baseline():
    g = np.zeros((4, 3, 3))
    g[:, :, 0] = [[2.0], [4.0], [0.0], [1e9]]  # grey gradient along x
    g[1, :, 1] = 3.0                            # |grad| = 5
    L = np.array([[1.0] * 3, [2.0] * 3, [1.0] * 3, [1.0] * 3])
    axes, R = first_order_regions(L, g, 0.25, 0.01, 1.0)
    np.testing.assert_allclose(R[:, 0], [0.125, 0.1, 1.0, 0.01])
    assert np.all(R == R[:, :1]) and np.all(axes == np.eye(3))
    _, R0 = first_order_regions(np.zeros((1, 3)), np.zeros((1, 3, 3)), 0.25, 0.01, 1.0)
    assert np.all(R0 == 0.01)
    # luminance, not the sum of channels: only red varies
    gr = np.zeros((1, 3, 3))
    gr[0, 0, 2] = 1.0
    _, Rr = first_order_regions(np.ones((1, 3)), gr, 0.5, 1e-6, 1e6)
    assert Rr[0, 0] == pytest.approx(0.5 / LUMA[0])


def test_empty_input():
    for sc in ("luminance", "worst"):
        axes, R = second_order_regions(np.zeros((0, 3)), np.zeros((0, 3, 3, 3)), 0.1, 0.01, 1.0, scalar=sc)
        assert axes.shape == (0, 3, 3) and R.shape == (0, 3)
    axes, R = first_order_regions(np.zeros((0, 3)), np.zeros((0, 3, 3)), 0.1, 0.01, 1.0)
    assert axes.shape == (0, 3, 3) and R.shape == (0, 3)


def test_defaults_and_user_errors():
    r_min, r_max = default_radius_limits((-1, -2, 0), (1, 2, 4))
    assert r_max == pytest.approx(0.1 * np.sqrt(4 + 16 + 16)) and r_min == pytest.approx(r_max / 200)
    with pytest.raises(SceneError, match="bounding box"):
        default_radius_limits((0, 0, 0), (0, 0, 0))
    L, H = grey(1.0, np.eye(3))
    with pytest.raises(SceneError, match="eps"):
        second_order_regions(L, H, 0.0, 0.1, 1.0)
    with pytest.raises(SceneError, match="r_min"):
        second_order_regions(L, H, 0.1, 2.0, 1.0)
    with pytest.raises(SceneError, match="ratio"):
        second_order_regions(L, H, 0.1, 0.1, 1.0, max_ratio=0.5)
    with pytest.raises(SceneError, match="'luma'.*luminance"):
        second_order_regions(L, H, 0.1, 0.1, 1.0, scalar="luma")
    with pytest.raises(SceneError, match="tolerance"):
        first_order_regions(L, np.zeros((1, 3, 3)), -1, 0.1, 1.0)
    H[0, 1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        second_order_regions(L, H, 0.1, 0.1, 1.0)
