"""Vectorised sampling helpers: directions, disks, cones, pixel strata, MIS.

Every function works on arrays of N samples at once (N, 2) or (N,) uniforms
in [0, 1) and returns arrays; pdfs are in solid angle (per steradian) unless
said otherwise.
"""

from __future__ import annotations

import numpy as np

INV_PI = 1.0 / np.pi
INV_4PI = 1.0 / (4.0 * np.pi)


def dot(a, b):
    """Row-wise dot product of (N, 3) arrays."""
    return np.einsum("ij,ij->i", a, b)


# Row helpers for (N, 3) float64 arrays. NumPy is slow on a short last axis:
# a reduction over it (a.max(axis=1)) or fancy indexing of whole rows (a[idx])
# runs its inner loop three elements at a time, 5-30x slower than these,
# which loop over N instead (and give the same values: the reductions add and
# compare in the same order).
_ROW = np.dtype((np.void, 24))


def max3(a):
    """a.max(axis=1) of an (N, 3) array."""
    return np.maximum(np.maximum(a[:, 0], a[:, 1]), a[:, 2])


def sum3(a):
    """a.sum(axis=1) of an (N, 3) array."""
    return a[:, 0] + a[:, 1] + a[:, 2]


def mean3(a):
    """a.mean(axis=1) of an (N, 3) array."""
    return (a[:, 0] + a[:, 1] + a[:, 2]) / 3.0


def norm3(a):
    """Row lengths of an (N, 3) array."""
    return np.sqrt(dot(a, a))


def rows(a, idx):
    """a[idx] for an (N, 3) (or any 2-D) array and integer indices."""
    return a.take(idx, axis=0)


def set_rows(a, idx, v):
    """a[idx] = v for a C-contiguous (N, 3) float64 array, unique integer
    indices idx and v (M, 3) or (3,)."""
    v = np.ascontiguousarray(np.broadcast_to(v, (len(idx), 3)), np.float64)
    a.view(_ROW).reshape(-1)[idx] = v.view(_ROW).reshape(-1)


def scale_rows(a, x):
    """a * x[:, None] for (N, 3) a and (N,) x."""
    out = np.empty(a.shape)
    for c in range(3):
        np.multiply(a[:, c], x, out=out[:, c])
    return out


def div_rows(a, x):
    """a / x[:, None] for (N, 3) a and (N,) x."""
    out = np.empty(a.shape)
    for c in range(3):
        np.divide(a[:, c], x, out=out[:, c])
    return out


def dotv(a, v):
    """a @ v for (N, 3) a and a 3-vector v, without BLAS (whose threads
    would spin on the cores the tracer's own threads use)."""
    return a[:, 0] * v[0] + a[:, 1] * v[1] + a[:, 2] * v[2]


def outer3(x, v):
    """x[:, None] * v[None, :] for (N,) x and a 3-vector v."""
    out = np.empty((len(x), 3))
    for c in range(3):
        np.multiply(x, v[c], out=out[:, c])
    return out


def normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def luminance(rgb):
    """Rec.709 luminance, used only to weight choices (light selection)."""
    rgb = np.asarray(rgb, np.float64)
    return rgb[..., 0] * 0.2126 + rgb[..., 1] * 0.7152 + rgb[..., 2] * 0.0722


def onb(n):
    """Two unit tangents (N, 3) completing unit normals n (N, 3) to a right-handed
    frame (Duff et al. 2017, branchless)."""
    n = np.asarray(n, np.float64)
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, s


def to_world(local, n):
    """Local (x, y, z) coordinates about the frame with z = n, to world."""
    return _to_world_xyz(local[:, 0], local[:, 1], local[:, 2], n)


def _to_world_xyz(x, y, z, n):
    """to_world from coordinate columns, one output column at a time (the
    frame of `onb`, the same arithmetic)."""
    n = np.asarray(n, np.float64)
    nx, ny, nz = n[:, 0], n[:, 1], n[:, 2]
    sign = np.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t = (1.0 + sign * nx ** 2 * a, sign * b, -sign * nx)
    s = (b, sign + ny ** 2 * a, -ny)
    out = np.empty((len(n), 3))
    for j in range(3):
        out[:, j] = x * t[j] + y * s[j] + z * n[:, j]
    return out


def uniform_sphere(u):
    """Directions uniform on the sphere; pdf 1 / (4 pi)."""
    z = 1.0 - 2.0 * u[:, 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def concentric_disk(u):
    """Points uniform on the unit disk (Shirley-Chiu), (N, 2)."""
    a = 2.0 * u[:, 0] - 1.0
    b = 2.0 * u[:, 1] - 1.0
    first = np.abs(a) > np.abs(b)
    safe_a = np.where(a == 0, 1.0, a)
    safe_b = np.where(b == 0, 1.0, b)
    r = np.where(first, a, b)
    phi = np.where(first, (np.pi / 4) * (b / safe_a), np.pi / 2 - (np.pi / 4) * (a / safe_b))
    zero = (a == 0) & (b == 0)
    r = np.where(zero, 0.0, r)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


def cosine_hemisphere(u, n):
    """Directions about unit normals n with pdf cos(theta) / pi."""
    d = concentric_disk(u)
    x, y = d[:, 0], d[:, 1]
    z = np.sqrt(np.maximum(0.0, 1.0 - (x * x + y * y)))
    return _to_world_xyz(x, y, z, n)


def uniform_cone(u, axis, cos_max):
    """Directions uniform in the cone of half-angle acos(cos_max) about unit
    `axis` (N, 3); cos_max scalar or (N,). pdf = 1 / (2 pi (1 - cos_max))."""
    cos_max = np.broadcast_to(np.asarray(cos_max, np.float64), u[:, 0].shape)
    # 1 - cos computed as a product keeps precision for tiny cones (the sun)
    one_minus = (1.0 - cos_max)
    cos_t = 1.0 - u[:, 0] * one_minus
    sin_t = np.sqrt(np.maximum(0.0, u[:, 0] * one_minus * (2.0 - u[:, 0] * one_minus)))
    phi = 2.0 * np.pi * u[:, 1]
    return _to_world_xyz(sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t, axis)


def cone_pdf(one_minus_cos_max):
    return 1.0 / (2.0 * np.pi * one_minus_cos_max)


def one_minus_cos_from_sin2(sin2):
    """1 - sqrt(1 - sin2) without cancellation for small sin2."""
    sin2 = np.asarray(sin2, np.float64)
    return sin2 / (1.0 + np.sqrt(np.maximum(0.0, 1.0 - sin2)))


def uniform_triangle(u):
    """Barycentric (b1, b2) uniform on a triangle (N, 2)."""
    su = np.sqrt(u[:, 0])
    return np.stack([1.0 - su, u[:, 1] * su], axis=1)


def power_heuristic(pa, pb):
    """w_a = pa^2 / (pa^2 + pb^2), 0 where both are 0; pa = inf gives 1."""
    pa = np.asarray(pa, np.float64)
    pb = np.asarray(pb, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        a2 = pa * pa
        w = a2 / (a2 + pb * pb)
    w = np.where(np.isinf(pa), 1.0, w)
    return np.where(np.isfinite(w), w, 0.0)


def smoothstep(x):
    """Cycles' smoothstepf: 0 below 0, 1 above 1, 3x^2 - 2x^3 between."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def strata_grid(m):
    """Split m samples into an a x b jittered grid (a * b <= m, as square as
    possible); the remaining m - a * b samples are plain uniform."""
    a = max(1, int(np.floor(np.sqrt(m))))
    b = max(1, m // a)
    return a, b


def pixel_offsets(rng, sample_index, m):
    """Sub-pixel positions in [0, 1)^2 for samples with index `sample_index`
    (N,) inside a pass of m samples per pixel: stratified jittered on the
    a x b grid of `strata_grid(m)`, uniform for the rest."""
    a, b = strata_grid(m)
    u = rng.random((len(sample_index), 2))
    i = np.asarray(sample_index)
    in_grid = i < a * b
    sx = np.where(in_grid, i % a, 0)
    sy = np.where(in_grid, i // a, 0)
    return np.where(in_grid[:, None],
                    np.stack([(sx + u[:, 0]) / a, (sy + u[:, 1]) / b], axis=1), u)


# ----------------------------------------------------------------- equiangular

def equiangular_setup(o, d, c, starts, ends):
    """Equiangular sampling (Kulla & Fajardo 2012) of ray distances toward
    points c (N, 3), or one point (3,), over in-medium intervals (starts,
    ends) (N, K). Returns (delta, h, theta_start (N, K), theta_width (N, K),
    total (N,)): the foot of the perpendicular from c, its distance to the
    ray, and the angles."""
    c = np.asarray(c, np.float64)
    one = c.ndim == 1
    w = np.empty(o.shape)
    for j in range(3):
        np.subtract(c[j] if one else c[:, j], o[:, j], out=w[:, j])
    delta = dot(w, d)
    h2 = 0.0
    for j in range(3):   # |c - o - d delta|, one column at a time
        e = w[:, j] - d[:, j] * delta
        h2 = h2 + e * e
    h = np.maximum(np.sqrt(h2), 1e-9 * np.maximum(1.0, np.abs(delta)))
    if starts.shape[1] == 1:
        th0 = np.arctan((starts[:, 0] - delta) / h)[:, None]
        th1 = np.arctan((ends[:, 0] - delta) / h)[:, None]
        wd = np.maximum(th1 - th0, 0.0)
        return delta, h, th0, wd, wd[:, 0].copy()
    th0 = np.arctan((starts - delta[:, None]) / h[:, None])
    th1 = np.arctan((ends - delta[:, None]) / h[:, None])
    wd = np.maximum(th1 - th0, 0.0)
    return delta, h, th0, wd, wd.sum(axis=1)


def equiangular_sample(u, setup):
    """Distances (N,) and their pdf (per unit length); u (N, 2)."""
    delta, h, th0, w, total = setup
    cum = np.cumsum(w, axis=1)
    target = u[:, 0] * total
    k = np.minimum((cum <= target[:, None]).sum(axis=1), w.shape[1] - 1)
    theta = np.take_along_axis(th0, k[:, None], 1)[:, 0] + u[:, 1] * np.take_along_axis(
        w, k[:, None], 1)[:, 0]
    t = delta + h * np.tan(theta)
    return t, equiangular_pdf(t, setup)


def equiangular_invert(u, setup):
    """Distances (N,) and their pdf from one uniform u (N,) through the
    inverse CDF over all the intervals at once (monotone in u, so strata of u
    are strata of the ray: what stratified samples need; `equiangular_sample`
    spends one uniform on the interval and one inside it)."""
    delta, h, th0, w, total = setup
    cum = np.cumsum(w, axis=1)
    target = u * total
    # the first interval whose end reaches the target (`<`: u = 1 ends in the
    # last non-empty interval, not in an empty one after it)
    k = np.minimum((cum < target[:, None]).sum(axis=1), w.shape[1] - 1)
    before = np.take_along_axis(cum - w, k[:, None], 1)[:, 0]
    wk = np.take_along_axis(w, k[:, None], 1)[:, 0]
    theta = (np.take_along_axis(th0, k[:, None], 1)[:, 0]
             + np.clip(target - before, 0.0, wk))
    t = delta + h * np.tan(theta)
    return t, equiangular_pdf(t, setup)


def equiangular_pdf(t, setup):
    """pdf of distances t (N,) assumed inside the intervals."""
    delta, h, _, _, total = setup
    with np.errstate(divide="ignore", invalid="ignore"):
        p = h / (total * (h * h + (t - delta) ** 2))
    return np.where(total > 0, p, 0.0)


# ----------------------------------------------------------------- first-bounce strata

def _mix64(z):
    """splitmix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    z = np.asarray(z, np.uint64)
    with np.errstate(over="ignore"):
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


class PixelStrata:
    """Stratified uniforms for the first vertex of camera paths (Latin
    hypercube per pixel): in each dimension the m samples of a pixel in a pass
    take the m strata (2D: the cells of the a x b jittered grid) in a random
    order of their own, drawn from a hash of (seed, pass, pixel, dimension) so
    a pixel split across batches still gets one permutation. Every sample
    stays uniform and its dimensions independent; the pixel's samples are
    stratified in each. It removes most of the noise of the binary choices at
    the first vertex (scatter or fly on, which light, which channel)."""

    def __init__(self, pixel, sample, m, seed, pass_index):
        self.pixel = np.asarray(pixel, np.int64)
        self.sample = np.asarray(sample, np.int64)
        self.m = int(m)
        self.a, self.b = strata_grid(self.m)
        with np.errstate(over="ignore"):
            self._base = _mix64(np.full(1, int(seed) & 0xFFFFFFFF, np.uint64)
                                * np.uint64(0x100000001B3) + np.uint64(int(pass_index)))
        self._pixels = None   # distinct pixels and each path's row among them (lazy)
        self._tables = {}     # dim -> each distinct pixel's permutation (P, m)
        self._ranks = {}      # dim -> rank of every path's sample (N,)

    def resampled(self, sample):
        """The same paths with other sample indices (0 .. m-1), sharing the
        permutations: e.g. m = m0 * S strata for S sub-samples per camera
        sample, sub-sample s of sample j taking index j * S + s."""
        other = object.__new__(PixelStrata)
        other.__dict__.update(self.__dict__)
        other.sample = np.asarray(sample, np.int64)
        other._ranks = {}
        return other

    def _all_ranks(self, dim):
        """Ranks of all paths for `dim`: a pixel's m hashes are computed once
        (not once per sample) and ranked by sorting; equal to counting the
        hashes below each sample's own (64-bit hashes of a pixel do not tie)."""
        r = self._ranks.get(dim)
        if r is not None:
            return r
        if self._pixels is None:
            px = self.pixel
            if len(px) and (px[1:] >= px[:-1]).all():   # a batch: runs of one pixel
                start = np.empty(len(px), bool)
                start[0] = True
                np.not_equal(px[1:], px[:-1], out=start[1:])
                self._pixels = px[start], np.cumsum(start) - 1
            else:
                self._pixels = np.unique(px, return_inverse=True)
        upix, row = self._pixels
        rank = self._tables.get(dim)
        if rank is None:
            with np.errstate(over="ignore"):
                base = _mix64(self._base + upix.astype(np.uint64) * np.uint64(0xD6E8FEB86659FD93)
                              + np.full(1, dim, np.uint64) * np.uint64(0xA0761D6478BD642F))
                h = _mix64(base[:, None] + np.arange(self.m, dtype=np.uint64)[None, :]
                           * np.uint64(0x9E3779B97F4A7C15))
            rank = np.argsort(np.argsort(h, axis=1), axis=1)   # inverse of the sorting order
            self._tables[dim] = rank
        r = rank.reshape(-1)[row * self.m + self.sample]
        self._ranks[dim] = r
        return r

    def _rank(self, idx, dim):
        """Position of each path's sample in its pixel's permutation for `dim`."""
        return self._all_ranks(dim)[idx]

    def u1(self, rng, idx, dim):
        return (self._rank(idx, dim) + rng.random(len(idx))) / self.m

    def u2(self, rng, idx, dim):
        a, b = self.a, self.b
        cell = self._rank(idx, dim)
        u = rng.random((len(idx), 2))
        in_grid = cell < a * b
        xy = np.stack([(cell % a + u[:, 0]) / a, (cell // a + u[:, 1]) / b], axis=1)
        return np.where(in_grid[:, None], xy, u)
