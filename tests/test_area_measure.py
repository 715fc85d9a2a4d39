"""The area-measure Hessian of emitter samples (core/derivatives/area_measure.py)
against central differences of f(x) = T(|y - x|) cos(theta) / |y - x|^2, and
summed over an emitter's samples against differences of the exact in-scattered
radiance of an unoccluded disk in a thin medium."""

import numpy as np

from volcache.core.derivatives.area_measure import area_sample_hessian


def f(x, y, n, sigma):
    """(M, channels) T cos / r^2 of samples y (M, 3), normals n, seen from x (M, 3)."""
    v = y - x
    r = np.linalg.norm(v, axis=1)
    cos = np.abs(np.einsum("ij,ij->i", n, v)) / r
    return np.exp(-np.outer(r, sigma)) * (cos / r ** 2)[:, None]


def fd_hessian(fun, x, h=1e-4):
    M = len(x)
    H = np.zeros((M,) + fun(x).shape[1:] + (3, 3))
    E = np.eye(3) * h
    for i in range(3):
        for j in range(3):
            H[..., i, j] = (fun(x + E[i] + E[j]) - fun(x + E[i] - E[j])
                            - fun(x - E[i] + E[j]) + fun(x - E[i] - E[j])) / (4 * h * h)
    return H


def test_one_sample_hessian_matches_central_differences():
    rng = np.random.default_rng(4)
    M = 50
    x0 = rng.normal(size=(M, 3))
    y = x0 + rng.normal(size=(M, 3)) * 1.5
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    sigma = np.array([0.0, 0.3, 1.2])
    v = y - x0
    r = np.linalg.norm(v, axis=1)
    u = v / r[:, None]
    keep = np.abs(np.einsum("ij,ij->i", n, u)) > 0.2      # away from grazing
    x0, y, n, r, u = x0[keep], y[keep], n[keep], r[keep], u[keep]
    C = f(x0, y, n, sigma)
    got = area_sample_hessian(C, u, n, r, sigma, 1e-6, np.arange(len(r)), len(r))
    want = fd_hessian(lambda x: f(x, y, n, sigma), x0)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-6 * np.abs(want).max())
    # the sign of n does not matter (either side faces x)
    got2 = area_sample_hessian(C, u, -n, r, sigma, 1e-6, np.arange(len(r)), len(r))
    np.testing.assert_allclose(got2, got)


def disk_fluence(x, c, nd, R, k=400):
    """The solid angle of a disk (centre c, normal nd, radius R) from points x,
    by a fine polar quadrature of cos / r^2 over its area (exact to ~1e-6)."""
    t1 = np.cross(nd, [1.0, 0, 0]) if abs(nd[0]) < 0.9 else np.cross(nd, [0, 1.0, 0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(nd, t1)
    g, wg = np.polynomial.legendre.leggauss(k)
    rho = 0.5 * R * (g + 1)
    phi = np.linspace(0, 2 * np.pi, 2 * k, endpoint=False)
    P = c + rho[:, None, None] * (np.cos(phi)[None, :, None] * t1 + np.sin(phi)[None, :, None] * t2)
    dA = (0.5 * R * wg)[:, None] * rho[:, None] * (2 * np.pi / (2 * k))
    out = []
    for xi in np.atleast_2d(x):
        v = P - xi
        r2 = (v * v).sum(-1)
        cos = np.abs(v @ nd) / np.sqrt(r2)
        out.append((cos / r2 * dA).sum())
    return np.array(out)[:, None]


def test_summed_over_a_disks_samples_it_is_the_disks_hessian():
    """Uniform area samples of a disk (sigma 0: the solid angle) give the
    Hessian of its solid angle at x0, which differences of the quadrature
    confirm; the point sits off the axis, 0.9 disk radii away."""
    rng = np.random.default_rng(7)
    c, nd, R = np.zeros(3), np.array([0, 0, 1.0]), 0.5
    x0 = np.array([0.3, -0.2, 0.45])
    M = 400_000
    q = np.sqrt(rng.random(M)) * R
    a = rng.random(M) * 2 * np.pi
    y = np.stack([q * np.cos(a), q * np.sin(a), np.zeros(M)], axis=1)
    v = y - x0
    r = np.linalg.norm(v, axis=1)
    u = v / r[:, None]
    sigma = np.zeros(1)
    C = f(np.broadcast_to(x0, y.shape), y, np.broadcast_to(nd, y.shape), sigma) * (np.pi * R * R / M)
    got = area_sample_hessian(C, u, np.broadcast_to(nd, y.shape), r, sigma, 1e-6,
                              np.zeros(M, np.int64), 1)[0, 0]
    want = fd_hessian(lambda x: disk_fluence(x, c, nd, R), x0[None], h=1e-3)[0, 0]
    scale = np.abs(want).max()
    assert np.abs(got - want).max() < 0.03 * scale, (got, want)
