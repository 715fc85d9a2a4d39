"""Second derivatives in the viewpoint x of emitter samples in area measure.

A grid ray from x0 along u that ends on an emitter at distance r, point y,
normal n (facing x0), stands for the area element dA = ω r² / cosθ of the
emitter; with y and n fixed, its contribution to the in-scattered radiance
at x is C f(x) / f(x0), with

    f(x) = T(|y − x|) cosθ(x) / |y − x|²,   cosθ = n·(x − y) / |x − y|,

and C = ω T(r) Le its value at x0. Summed over the samples of an unoccluded
emitter this is exact for every x near x0 (the emitter's surface, not the
directions, is fixed; a sphere's moving horizon adds nothing to first order,
its integrand being 0 there). The estimator's `outline_fill` uses it for the
share of an emitter that the triangulated proxy drops at its outline
(docs/cache.md §13). `estimator._baseline_surface` is
the gradient, ∇f / f = σ u + 3 u / r + n / (r cosθ); this is the Hessian.

With v = y − x, a = −n·v = r cosθ and φ(r) = T r⁻³ (f = a φ), k = σ + 3/r:

    H f / f = k (n uᵀ + u nᵀ) / a + (k² + 3/r²) u uᵀ − k (I − u uᵀ) / r,

which splits by powers of σ (per channel) into sample-only geometry:
    H f / f = σ G1 + σ² G2 + G0,
    G1 = A + (6/r) B,  G2 = B,  G0 = (3/r) A + (12/r²) B,
    A = (n uᵀ + u nᵀ) / a − (I − u uᵀ) / r,  B = u uᵀ.
"""

from __future__ import annotations

import numpy as np

# the six components of a symmetric 3x3 (xx, yy, zz, xy, xz, yz)
_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def area_sample_geometry(u, n, r, min_cos):
    """G0, G1, G2 (each (6, M)) of samples with unit directions u (M, 3)
    from x0, emitter normals n (M, 3) of either side and distances r (M,);
    cosθ is clamped at min_cos as the gradient's is."""
    cosn = np.einsum("ij,ij->i", n, u)
    nf = n * np.where(cosn < 0, 1.0, -1.0)[:, None]     # facing x0: nf·u < 0
    a = r * np.maximum(np.abs(cosn), min_cos)
    inv_r = 1.0 / r
    G = np.empty((3, 6, len(r)))
    for c, (i, j) in enumerate(_SYM):
        eye = 1.0 if i == j else 0.0
        B = u[:, i] * u[:, j]
        A = (nf[:, i] * u[:, j] + u[:, i] * nf[:, j]) / a - (eye - B) * inv_r
        G[0, c] = 3.0 * inv_r * A + 12.0 * inv_r * inv_r * B
        G[1, c] = A + 6.0 * inv_r * B
        G[2, c] = B
    return G


def area_sample_hessian(C, u, n, r, sigma, min_cos, point, P):
    """Σ over each point's samples of C H f / f: (P, channels, 3, 3).
    C (M, channels) the samples' contributions at x0, u, n, r as in
    `area_sample_geometry`, sigma (channels,) σ_t, point (M,) each sample's
    point index (sorted), P the number of points."""
    out = np.zeros((P, C.shape[1], 3, 3))
    if not len(r):
        return out
    G = area_sample_geometry(u, n, r, min_cos)                       # (3, 6, M)
    X = C[:, :, None, None] * G.transpose(2, 0, 1)[:, None]           # (M, ch, 3, 6)
    S = np.zeros((P,) + X.shape[1:])
    st = np.flatnonzero(np.r_[True, point[1:] != point[:-1]])
    S[point[st]] = np.add.reduceat(X, st, axis=0)
    s = np.asarray(sigma, np.float64)[None, :, None]
    H6 = S[:, :, 0] + s * S[:, :, 1] + s * s * S[:, :, 2]             # (P, ch, 6)
    for c, (i, j) in enumerate(_SYM):
        out[:, :, i, j] = H6[:, :, c]
        out[:, :, j, i] = H6[:, :, c]
    return out
