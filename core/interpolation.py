"""Radiance from cache records at arbitrary points (METHOD.md "What a cache
record holds"): each covering record extrapolates to first order,
L_i + grad L_i . (x - x_i), with the first-order term clamped per channel to
[-L_i, +L_i] (so the extrapolation stays in [0, 2 L_i]), and the
extrapolations are averaged with weights of the ellipsoid-normalised distance
d = |R^-1 A^T (x - x_i)| (the index returns d^2 with each pair).

Why a symmetric clamp and not only the negative values: a record whose
gradient is noisy (multiple scattering at a few thousand directions) or much
steeper than its region (a shaft edge inside a region held at r_min) swings
both ways over its region; cutting only the negative side keeps the positive
swings and brightens the image on average (patio at 100x75, cache2-aniso:
volume light +10% and +8% on two seeds with the one-sided clamp, +9% and +3% with the
symmetric one, volume errors 11% and 45% lower; statues unchanged within noise,
bench/bench_cache.py). Where the metric trusts the gradient |grad . d| < L and
nothing changes.

- "smooth" (default): w = (1 - d^2)^2, which falls to 0 with zero slope at the
  region's boundary, so the interpolated field is continuous (and C^1 where
  the records' fields are) wherever coverage goes on; a record entering or
  leaving the sum never makes a seam.
- "ward": w = 1/d - 1 (the Ward-style weight of the Jarosz 2008 baseline,
  shifted to reach 0 at d = 1 so that it is continuous too; its slope there is
  not 0), capped at 1e6 at the record's centre.

Where no record has a positive weight the point is not covered: L = 0 there
and `covered` is False; the renderer (or placement) decides what to do.
"""

from __future__ import annotations

import dataclasses

import numpy as np

WEIGHTS = ("smooth", "ward")


def smooth_weight(d2):
    """(1 - d^2)^2 for d^2 < 1, else 0, from squared normalised distances."""
    t = np.clip(1.0 - np.asarray(d2, np.float64), 0.0, None)
    return t * t


def ward_weight(d2):
    """1/d - 1 for d < 1, else 0 (capped at 1e6 near d = 0)."""
    d = np.sqrt(np.maximum(np.asarray(d2, np.float64), 1e-12))
    return np.clip(1.0 / d - 1.0, 0.0, 1e6)


def weight(d2, kind="smooth"):
    if kind == "smooth":
        return smooth_weight(d2)
    if kind == "ward":
        return ward_weight(d2)
    raise ValueError(f"interpolation weight {kind!r}: use one of {', '.join(WEIGHTS)}")


class _Columns:
    """A Records' position, L, grad as contiguous columns (gathers by record id
    from (N, k) rows are several times slower than from k separate arrays)."""

    def __init__(self, records):
        self.n = len(records)
        self.pos = np.ascontiguousarray(records.position.T)                # (3, N)
        self.L = np.ascontiguousarray(records.L.T)                         # (3, N)
        self.grad = np.ascontiguousarray(records.grad.reshape(-1, 9).T)    # (9, N): c * 3 + axis


def extrapolate(records, point_idx, record_idx, points, _cols=None):
    """First-order extrapolation of each record to each paired point, the
    first-order term clamped to [-L_i, L_i] per channel: (K, 3) for K pairs."""
    c = _cols if _cols is not None else _Columns(records)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    d = [np.take(points[:, j], point_idx) - np.take(c.pos[j], record_idx) for j in range(3)]
    out = np.empty((len(point_idx), 3))
    for ch in range(3):
        L0 = np.take(c.L[ch], record_idx)
        g = np.take(c.grad[3 * ch], record_idx) * d[0]
        for j in (1, 2):
            g += np.take(c.grad[3 * ch + j], record_idx) * d[j]
        np.clip(g, -L0, L0, out=g)
        out[:, ch] = L0 + g
    return out


def interpolate(records, index, points, weight_kind="smooth", chunk=1 << 12, _cols=None):
    """Interpolated radiance at `points` (M,3) from `records` (a Records) and
    `index` (a CacheIndex holding the same records in the same order).

    Returns (L (M,3), weight_sum (M,), covered (M,) bool); L = 0 where not covered.
    Chunks of 4,096 points keep each chunk's pairs (tens of thousands) in
    the CPU's cache: patio's render lookups ran 1.2x faster than at 65,536.
    """
    if len(index) != len(records):
        raise ValueError(f"the index holds {len(index)} records but the cache has {len(records)}: "
                         f"add every batch to both")
    weight(np.zeros(0), weight_kind)  # validate the name before any work
    c = _cols if _cols is not None else _Columns(records)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    m = len(points)
    L = np.zeros((m, 3))
    wsum = np.zeros(m)
    for s in range(0, m, chunk):
        p = points[s:s + chunk]
        pi, ri, d2 = index.query(p, return_d2=True)
        if not len(pi):
            continue
        w = weight(d2, weight_kind)
        n = len(p)
        ws = np.bincount(pi, weights=w, minlength=n)
        ext = extrapolate(records, pi, ri, p, _cols=c)
        num = np.stack([np.bincount(pi, weights=w * ext[:, ch], minlength=n) for ch in range(3)], axis=1)
        ok = ws > 0
        L[s:s + n][ok] = num[ok] / ws[ok, None]
        wsum[s:s + n] = ws
    return L, wsum, wsum > 0


SPLIT = 1 << 15     # fewest points per thread when a pool splits a lookup


class RadianceCache:
    """Records and their index kept together, for placement and rendering:

    cache = RadianceCache(); cache.add(batch)          # a Records batch
    L, wsum, covered = cache.lookup(points)
    cache.coverage(points)                             # weight sums
    cache.covered(points)                              # weight sum > 0 (placement)

    With `pool` (a concurrent.futures executor), lookups and coverage
    queries of many points are split among its threads: NumPy releases the
    GIL in their gathers and arithmetic, and each point's sum runs in the
    same order, so the results do not depend on the split.

    `lookup_chunk`: points per `interpolate` chunk (default 4,096, the
    fastest on one thread). Lookups on several threads at once want larger
    chunks, with the index's `chunk` as large: each NumPy call holds the
    GIL to start and end, and handing it between threads costs more than
    the cache misses of larger temporaries (the renderer's batches,
    `cached.RENDER_LOOKUP_CHUNK`). Any chunk gives the same result bit for
    bit: a point's pairs and their order do not depend on it.
    """

    def __init__(self, records=None, weight_kind="smooth", pool=None, lookup_chunk=1 << 12,
                 **index_options):
        from .cache_index import CacheIndex
        from .records import Records
        weight(np.zeros(0), weight_kind)
        if not int(lookup_chunk) >= 1:
            raise ValueError(f"lookup_chunk must be >= 1, got {lookup_chunk}")
        self.weight_kind = weight_kind
        self.pool = pool
        self.lookup_chunk = int(lookup_chunk)
        self.records = Records.empty()
        self.index = CacheIndex(**index_options)
        self._cols = None
        if records is not None and len(records):
            self.add(records)

    def __len__(self):
        return len(self.records)

    def add(self, batch):
        """Append a Records batch (with axes/radii filled); returns its record ids."""
        ids = self.index.add(batch.position, batch.axes, batch.radii)
        self.records = self.records.append(batch)
        self._cols = None
        return ids

    def shrink(self, ids, radii):
        """Records `ids` get the smaller `radii` (the neighbour check's
        shrinking), without rebuilding the index."""
        self.index.shrink(ids, radii)
        new = self.records.radii.copy()
        new[np.asarray(ids, np.intp)] = radii
        self.records = dataclasses.replace(self.records, radii=new)

    def _split(self, fn, points):
        points = np.asarray(points, np.float64).reshape(-1, 3)
        n = 1 if self.pool is None else min(self.pool._max_workers, len(points) // SPLIT)
        if n < 2:
            return fn(points)
        res = list(self.pool.map(fn, np.array_split(points, n)))
        if isinstance(res[0], tuple):
            return tuple(np.concatenate([r[j] for r in res]) for j in range(len(res[0])))
        return np.concatenate(res)

    def lookup(self, points):
        if self._cols is None:
            self._cols = _Columns(self.records)
        return self._split(lambda p: interpolate(self.records, self.index, p, self.weight_kind,
                                                 chunk=self.lookup_chunk, _cols=self._cols),
                           points)

    def covered(self, points):
        """Per point: some record has a positive weight there (`CacheIndex.covered`)."""
        return self._split(self.index.covered, points)

    def coverage(self, points):
        """Sum of this cache's interpolation weights at each point (0 = uncovered)."""
        def one(p):
            pi, _, d2 = self.index.query(p, return_d2=True)
            return np.bincount(pi, weights=weight(d2, self.weight_kind), minlength=len(p))
        return self._split(one, points)
