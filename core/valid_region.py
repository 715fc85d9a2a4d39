"""Valid regions of cache records: the ellipsoid (or sphere) in which a record's
first-order extrapolation is trusted.

Two metrics, both returning `(axes (N,3,3), radii (N,3))` in the `Records`
convention (columns of `axes` are unit axes, a rotation with det +1; `radii`
the semi-axis lengths along them, sorted ascending so column 0 is the
shortest axis):

- `second_order_regions` (METHOD.md "Second-order error control"): with
  lambda_i, e_i the eigenpairs of the scalar Hessian,
  R_i = (15 L eps / (4 pi |lambda_i|))^(1/5); anisotropic = the ellipsoid on the
  e_i, isotropic = the sphere of radius min_i R_i.
  Note on the constant: integrating the METHOD.md error
  e(x*) = |dx^T H dx| / (2 L) restricted to one eigen-term over the ball of
  radius R_i gives |lambda_i| / (2L) * 4 pi R_i^5 / 15 = eps / 2, not eps: the
  published constant 15/(4 pi) corresponds to the error without the 1/2. We
  keep the published formula so that `eps` means what it means in the paper
  (regions are 2^(1/5) = 1.15x smaller than the "exact" ones);
  tests/test_valid_region.py pins the eps/2.
- `first_order_regions`, the baseline of Jarosz et al. 2008:
  R = tolerance * L / |grad L|, isotropic.

Scalar: luminance (Rec.709 weights) of L and HL by default, or the worst
channel (`scalar="worst"`). Luminance is the default because
  * the error that is seen is mostly luminance error, and the baseline's
    metric is perceptual too;
  * it takes one eigendecomposition per record, and the Hessian is linear, so
    the luminance Hessian is exactly the Hessian of the luminance;
  * a channel that is faint where the others are not (the edge of a coloured
    light's penumbra) has a huge *relative* curvature while carrying almost no
    energy: "worst channel" lets that channel, and its estimator noise, force
    small regions there.
  Measured with bench/bench_valid_region.py (point light, single scattering in
  a chromatic medium, sigma_t = (0.1, 0.3, 1.0)/m, exact derivatives,
  eps = 0.02, records at r = 0.5..4 m): worst-channel regions are 0.79-0.96x
  the luminance radii, 0.61-0.92x the volume (1.1-1.6x the records). With
  luminance regions the integrated luminance error is 0.91-0.94 eps, red and
  green stay below eps, and blue (7% of the luminance) reaches 1.1-2.6 eps;
  worst-channel regions keep blue at 0.92-1.05 eps. Use "worst" when
  colour-exact caching matters more than the record count.

`peak_cap` limits a gradient rather than a region: the factor that keeps
the first-order term within the rise of the record's own concave quadratic
(placement's docstring has why and what it measured).

Units: eps is an *integrated* error (relative error x volume), so it has the
units of length^3: scaling a scene by s needs eps x s^3 for the same layout.

Clamps (all radii): `r_min <= R <= r_max` in scene units; L <= 0 gives r_min
(relative error is unbounded there), lambda -> 0 gives r_max; then the long
axes are capped at `max_ratio` times the shortest (shrinking the long axes,
never growing the short one, keeps the error bound). `default_radius_limits`
derives the clamps from the scene's bounding box: r_max = 0.1 x diagonal, so a
handful of records spans the scene where radiance is flat, and
r_min = r_max / 200 = diagonal / 2000, about one pixel's footprint for a
1000-pixel-wide view of the whole scene: smaller regions would resolve detail
no pixel can show.
"""

from __future__ import annotations

import numpy as np

from .errors import SceneError

LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec.709 / sRGB luminance weights


def default_radius_limits(bounds_min, bounds_max, max_fraction=0.1, min_over_max=1 / 200):
    """(r_min, r_max) from a scene's bounding box (e.g. `Scene.bounds()`)."""
    diag = float(np.linalg.norm(np.asarray(bounds_max, float) - np.asarray(bounds_min, float)))
    if not (np.isfinite(diag) and diag > 0):
        raise SceneError("the scene's bounding box is empty or infinite: cannot derive cache "
                         "radii from it; give r_min and r_max explicitly")
    r_max = max_fraction * diag
    return r_max * min_over_max, r_max


def _check(r_min, r_max, max_ratio=1.0):
    if not (0 < r_min <= r_max < np.inf):
        raise SceneError(f"cache radii: need 0 < r_min <= r_max (finite), got r_min={r_min}, "
                         f"r_max={r_max}")
    if not max_ratio >= 1:
        raise SceneError(f"cache radii: the axis ratio cap must be >= 1, got {max_ratio}")


def _finite_or_raise(name, *arrays):
    bad = ~np.all([np.isfinite(a.reshape(len(a), int(np.prod(a.shape[1:])))).all(axis=1)
                   for a in arrays], axis=0)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} record(s) have non-finite L or derivatives "
                         f"(first: {int(np.argmax(bad))}); drop or re-estimate them before "
                         f"computing valid regions")


def _eigen_radii(Ls, Hs, eps):
    """Per record: eigenvectors (columns) and unclamped radii of a scalar L, H.
    Radii are 0 where L <= 0 and inf where lambda == 0 (before clamping)."""
    Hs = 0.5 * (Hs + np.swapaxes(Hs, -1, -2))  # estimator noise can leave H slightly asymmetric
    lam, vec = np.linalg.eigh(Hs)
    num = (15.0 * eps / (4.0 * np.pi)) * np.maximum(Ls, 0.0)[:, None]
    alam = np.abs(lam)
    with np.errstate(divide="ignore", invalid="ignore"):
        r5 = np.where(alam > 0, num / np.where(alam > 0, alam, 1.0), np.inf)
    r5 = np.where(num > 0, r5, 0.0)  # L <= 0 wins over lambda == 0: r_min, as documented
    return vec, r5 ** 0.2


def _finish(vec, R, r_min, r_max, anisotropic, max_ratio):
    R = np.clip(R, r_min, r_max)
    n = len(R)
    if not anisotropic:
        return np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.repeat(R.min(axis=1, keepdims=True), 3, 1)
    order = np.argsort(R, axis=1, kind="stable")
    R = np.take_along_axis(R, order, axis=1)
    vec = np.take_along_axis(vec, order[:, None, :], axis=2)
    R = np.minimum(R, max_ratio * R[:, :1])
    flip = np.linalg.det(vec) < 0
    vec[flip, :, 2] *= -1.0  # an axis' sign is free; make it a rotation
    return np.ascontiguousarray(vec), R


def gradient_bound(vec, R, Ls, g, kappa):
    """Radii along the columns of `vec` limited to kappa Ls / |g . v_i|: the
    first-order term of the extrapolation then changes L by at most kappa L
    along each axis (vec (N,3,3), R (N,3), Ls (N,) scalar L, g (N,3) its
    gradient)."""
    gi = np.abs(np.einsum("nji,nj->ni", vec, g))
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(gi > 0, kappa * np.maximum(Ls, 0.0)[:, None] / np.where(gi > 0, gi, 1.0),
                         np.inf)
    return np.minimum(R, bound)


def peak_cap(axes, radii, g, H):
    """Scale factors (N,) in (0, 1] for gradients g (N,3) of a scalar with
    Hessian H (N,3,3) and regions (axes, radii): where the record's own
    quadratic model L + g.d + d^T H d / 2 is concave along g (lambda_u =
    u^T H u < 0, u = g / |g|) it rises by at most |g|^2 / (2 |lambda_u|) (at
    s* = |g| / |lambda_u| along u), and the scaled gradient's first-order term
    never exceeds that rise anywhere in the region (its largest value there is
    |R A^T g|). Elsewhere 1."""
    g = np.asarray(g, np.float64)
    gn = np.linalg.norm(g, axis=1)
    u = g / np.where(gn > 0, gn, 1.0)[:, None]
    lam_u = np.einsum("ni,nij,nj->n", u, 0.5 * (H + np.swapaxes(H, 1, 2)), u)
    reach = np.linalg.norm(np.einsum("nji,nj->ni", axes, g) * radii, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rise = np.where(lam_u < 0, gn * gn / (2.0 * np.abs(lam_u)), np.inf)
        return np.where(reach > rise, rise / reach, 1.0)


def second_order_regions(L, hess, eps, r_min, r_max, *, anisotropic=True, max_ratio=10.0,
                         scalar="luminance", grad=None, kappa=None):
    """Valid regions from the Hessian (METHOD.md "Second-order error control").

    L (N,3) RGB, hess (N,3,3,3) channel x axis x axis, eps > 0 the integrated
    relative error budget. scalar: "luminance" (default) or "worst" (per record,
    the channel with L_c > 0 whose shortest radius is smallest). With `grad`
    (N,3,3) and `kappa`, each eigen-axis is also limited by `gradient_bound`
    on the luminance gradient (placement's first-order bound). Returns
    (axes (N,3,3), radii (N,3)), radii ascending.
    """
    L = np.asarray(L, np.float64).reshape(-1, 3)
    hess = np.asarray(hess, np.float64).reshape(-1, 3, 3, 3)
    if len(L) != len(hess):
        raise ValueError(f"{len(L)} radiance values but {len(hess)} Hessians")
    if not eps > 0:
        raise SceneError(f"cache error threshold eps must be > 0, got {eps}")
    _check(r_min, r_max, max_ratio)
    _finite_or_raise("second_order_regions", L, hess)
    if scalar == "luminance":
        vec, R = _eigen_radii(L @ LUMA, np.einsum("c,ncij->nij", LUMA, hess), eps)
    elif scalar == "worst":
        n = len(L)
        vec_c, R_c = _eigen_radii(L.T.reshape(-1), np.swapaxes(hess, 0, 1).reshape(-1, 3, 3), eps)
        vec_c, R_c = vec_c.reshape(3, n, 3, 3), R_c.reshape(3, n, 3)
        key = R_c.min(axis=2)                      # (3, N) shortest radius per channel
        key = np.where(L.T > 0, key, np.inf)       # dark channels carry no relative error
        c = np.argmin(key, axis=0)                 # all dark -> channel 0, whose R is 0 -> r_min
        idx = np.arange(n)
        vec, R = vec_c[c, idx], R_c[c, idx]
    else:
        raise SceneError(f"cache metric scalar '{scalar}' is not supported: use 'luminance' or "
                         f"'worst'")
    if grad is not None and kappa is not None:
        grad = np.asarray(grad, np.float64).reshape(-1, 3, 3)
        _finite_or_raise("second_order_regions", grad)
        R = gradient_bound(vec, R, L @ LUMA, np.einsum("c,nci->ni", LUMA, grad), kappa)
    return _finish(vec, R, r_min, r_max, anisotropic, max_ratio)


def first_order_regions(L, grad, tolerance, r_min, r_max):
    """Jarosz et al. 2008 baseline: isotropic R = tolerance * L / |grad L| of the
    luminance, clamped to [r_min, r_max] (L <= 0 -> r_min, grad = 0 -> r_max)."""
    L = np.asarray(L, np.float64).reshape(-1, 3)
    grad = np.asarray(grad, np.float64).reshape(-1, 3, 3)
    if len(L) != len(grad):
        raise ValueError(f"{len(L)} radiance values but {len(grad)} gradients")
    if not tolerance > 0:
        raise SceneError(f"cache tolerance must be > 0, got {tolerance}")
    _check(r_min, r_max)
    _finite_or_raise("first_order_regions", L, grad)
    Ls = np.maximum(L @ LUMA, 0.0)
    g = np.linalg.norm(np.einsum("c,nci->ni", LUMA, grad), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        R = np.where(g > 0, tolerance * Ls / np.where(g > 0, g, 1.0), np.inf)
    R = np.where(Ls > 0, R, 0.0)
    R = np.clip(R, r_min, r_max)
    n = len(L)
    return np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.repeat(R[:, None], 3, 1)
