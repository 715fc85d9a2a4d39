"""Spatial index over the records' valid ellipsoids: which records cover a point.

Structure (default `mode="grid"`): one uniform grid, hashed. A record is listed
in every cell of its bounding box that can touch its ellipsoid (a conservative
test in the ellipsoid's own frame, so thin rotated ellipsoids do not flood their
bounding boxes). The cell size is chosen from the records: the finest
h = 2^(j/4) for which the entries stay within `entries_per_record` (48) per
record on average; entries ~ coverage x volume / h^3 are then spent on the
large records, which fill most of the volume and answer most queries, while
small records share cells. A query point computes its cell, finds the cell's
entry range in an open-addressing hash table of the occupied cells (cell key
-> start, count; load <= 1/4, so most lookups end at the first probe), and
tests the listed records exactly:

- d^2 = |R^-1 A^T (x - x_i)|^2 <= 1 is evaluated in float32 from
  (point - cell centre) + (cell centre - record centre), both small numbers,
  and a thin band around d^2 = 1 (width 2e-6 (1 + axis ratio)^2, 30-50x the
  float32 error measured) is re-decided in float64 with exactly the
  arithmetic of `brute_force_query`. The answer is therefore exactly the
  brute-force set, not an approximation.
- Cell coordinates take 19 bits per axis in a key; each level keeps its
  occupied cell range (< 2^19 cells per axis, checked) and a point outside it
  gets no cell, so wrapped keys can never alias.

Incremental insertion: a batch's entries are merged into the key-sorted entry
arrays (O(entries) memory moves, no re-sort) and the cell table is rebuilt;
when later batches change the record sizes enough that the chosen cell is more
than 2x over (or 2x under) the budget, everything is re-gridded (O(log N)
times in all). The alternative `mode="levels"` is a hashed loose octree
queried on all levels at once (each record on the level with h ~ its
geometric-mean radius / `cells_per_radius`); it is kept for comparison.

Measured with bench/bench_cache_index.py (20k records with radii 0.00087 ..
0.17 = r_min .. r_max of a unit cube, axis ratios <= 10, mean coverage 5.4;
1M queries; CPU time on the shared 2-core machine, NumPy 1.26):
  grid (default)   1.4M uniform random queries/s, 2.3M/s along rays, ~970x
                   brute force; 1.1M entries, 46 MB; built in 0.8 s (1.2 s in
                   20 incremental batches); 18 candidates tested per point for
                   5.4 covering records.
  grid 16 / 128 entries per record: 1.2M / 1.6M q/s, 17 / 92 MB.
  levels (octree)  0.86-0.88M q/s, 67-178 MB: one hash lookup per level per
                   point (5-9 levels for r_max / r_min = 200) costs more than the
                   candidates it saves.
  RadianceCache.lookup (query + extrapolation + weights): 0.9M points/s
  uniform, 1.5M points/s along rays.
  covered (placement's question: inside any region?) with `grid_bounds`:
                   9.9M q/s uniform, 7.1M/s along rays, 7x the weight sum;
                   94% of the points answered by the coverage grid
                   (core/coverage_grid.py, 16 MB) without testing records.

Everything is vectorised over points, records and entries; the Python loops
are over chunks of 8192 points (which keeps the temporaries in cache), levels
and hash probe rounds.
"""

from __future__ import annotations

import threading

import numpy as np

from .coverage_grid import CoverageGrid

_BITS = 19                      # cell coordinate bits per axis in a key
_MASK = (1 << _BITS) - 1
_LEVEL_SHIFT = 3 * _BITS        # level id above the coordinates; 64 - 57 = 7 bits of level
_LEVEL_OFFSET = 64              # level exponent k in [-64, 62]; 63 would allow the key -1
_NO_CELL = -1                   # key of a point outside every level's occupied cell range
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def ellipsoid_matrix(axes, radii):
    """M = A diag(R^-2) A^T (n, 3, 3): d^2 = dx^T M dx is the squared
    ellipsoid-normalised distance."""
    axes = np.asarray(axes, np.float64).reshape(-1, 3, 3)
    radii = np.asarray(radii, np.float64).reshape(-1, 3)
    B = axes / radii[:, None, :]
    return np.einsum("nik,njk->nij", B, B)


def ellipsoid_matrices(axes, radii):
    """The 6 unique entries (xx, yy, zz, xy, xz, yz) of `ellipsoid_matrix`."""
    M = ellipsoid_matrix(axes, radii)
    return np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], M[:, 0, 1], M[:, 0, 2], M[:, 1, 2]], axis=1)


def ellipsoid_d2(delta, m6):
    """d^2 for offsets `delta` (K,3) = x - x_i and matrices `m6` (K,6) in float64,
    with the arithmetic (`_d2_columns`) that `brute_force_query` and the index's
    boundary band use, so they agree on which side of a boundary a point lies."""
    delta = np.asarray(delta, np.float64)
    m6 = np.asarray(m6, np.float64)
    return _d2_columns(delta[:, 0].copy(), delta[:, 1].copy(), delta[:, 2].copy(),
                       [np.ascontiguousarray(m6[:, j]) for j in range(6)])


def _d2_columns(dx, dy, dz, m):
    """d^2 = dx^T M dx from coordinate columns and the 6 columns of M (in place
    where it can: this is the hot loop of every query)."""
    xy = dx * dy
    xy *= m[3]
    t = dx * dz
    t *= m[4]
    xy += t
    np.multiply(dy, dz, out=t)
    t *= m[5]
    xy += t
    xy *= 2.0
    np.multiply(dx, dx, out=t)
    t *= m[0]
    xy += t
    np.multiply(dy, dy, out=t)
    t *= m[1]
    xy += t
    np.multiply(dz, dz, out=t)
    t *= m[2]
    xy += t
    return xy


def _d2_fast(dx, dy, dz, m):
    """Float32 fast pass of d^2 (Horner-like, in place); m holds xx, yy, zz and
    the cross terms already doubled (the index stores them so)."""
    a = m[0] * dx
    t = m[3] * dy
    a += t
    np.multiply(m[4], dz, out=t)
    a += t
    a *= dx
    b = np.multiply(m[1], dy, out=m[1])
    np.multiply(m[5], dz, out=t)
    b += t
    b *= dy
    a += b
    np.multiply(m[2], dz, out=t)
    t *= dz
    a += t
    return a


def brute_force_query(points, position, axes, radii, chunk=256):
    """All (point, record) pairs with d^2 <= 1 by testing every pair with the
    same arithmetic as the index: the reference for tests and benchmarks (O(M N))."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    position = np.asarray(position, np.float64).reshape(-1, 3)
    m6 = ellipsoid_matrices(axes, radii)
    m = [np.ascontiguousarray(m6[:, j]) for j in range(6)]
    pi, ri = [], []
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        d = [p[:, j, None] - position[None, :, j] for j in range(3)]   # (chunk, N) each
        i, r = np.nonzero(_d2_columns(*d, m) <= 1.0)
        pi.append(s + i)
        ri.append(r)
    e = np.zeros(0, np.int64)
    return (np.concatenate(pi) if pi else e), (np.concatenate(ri) if ri else e)


def _pack(level, ijk):
    """int64 cell keys from a level exponent (scalar or array) and cell coordinates."""
    lv = (np.asarray(level, np.int64) + _LEVEL_OFFSET) << _LEVEL_SHIFT
    return lv | ((ijk[:, 0] & _MASK) << (2 * _BITS)) | ((ijk[:, 1] & _MASK) << _BITS) | (ijk[:, 2] & _MASK)


class CacheIndex:
    """Which records' ellipsoids contain which points.

    index = CacheIndex(); ids = index.add(records)   # or add(position, axes, radii)
    point_idx, record_idx = index.query(points)      # every covering pair, exact
    inside = index.covered(points)                   # any region with weight > 0
    count = index.coverage(points)                   # or weighted=True: sum of weights

    Record ids are insertion order (0, 1, ... across batches), matching
    `Records.append`.

    Layout (`mode`):
    - "grid" (default): one grid for all records, cells of h = 2^(j/4) chosen
      from the records as the finest for which the index holds at most
      `entries_per_record` entries per record on average (estimated from the
      ellipsoids grown by 0.7 h). When later batches put the chosen cell more
      than 2x over the budget, or a finer one would fit in half of it, the grid
      is rebuilt (O(log N) rebuilds in all; `stats["rebuilds"]` counts them).
    - "levels": a multi-level grid (a hashed octree queried on all levels at
      once): each record on the level with h = 2^k in (g / 2c, g / c], g the
      geometric mean of its radii, c = `cells_per_radius`. One lookup per level
      per point; bench/bench_cache_index.py measures it slower and larger.
    - `cell_exponent` fixes a single grid's h = 2^cell_exponent (benchmarks).
    - `grid_bounds` (lo, hi): also keep a `CoverageGrid` over that box, so
      that `covered` answers points in cells wholly inside a region at once.
    - `min_entries`: a floor under the entry budget. A cache of a few hundred
      large records then gets cells finer than its radii (the render's
      lookups: patio's multiple cache 35 -> 22 candidates for 14 pairs per
      point; building 2^18 entries takes ~0.3 s).

    `add` either inserts the whole batch or, on an error, leaves the index as
    it was. `stats` accumulates queries, candidates tested, pairs found,
    float64 rechecks and rebuilds (for benchmarks).
    """

    def __init__(self, mode="grid", entries_per_record=48.0, cells_per_radius=1.0,
                 cell_exponent=None, chunk=1 << 13, grid_bounds=None, min_entries=0):
        if mode not in ("grid", "levels"):
            raise ValueError(f"CacheIndex mode {mode!r}: use 'grid' or 'levels'")
        if not (entries_per_record > 0 and cells_per_radius > 0):
            raise ValueError("entries_per_record and cells_per_radius must be > 0")
        self.mode = mode
        self.entries_per_record = float(entries_per_record)
        self.cells_per_radius = float(cells_per_radius)
        self.cell_exponent = cell_exponent
        self.min_entries = float(min_entries)
        self.chunk = int(chunk)
        self._grid_k = None                             # current level in "grid" mode
        # level k has cells of 2^(k / steps): quarter octaves let "grid" mode meet
        # its entry budget within ~1.7x (whole octaves change entries ~6-8x)
        self._steps = 4 if mode == "grid" and cell_exponent is None else 1
        # per record: position, axes, radii (to rebuild), M (6) in float64 for the
        # exact decision and in float32 for the fast pass; the largest axis ratio
        # sets the float32 margin
        self._pos = np.zeros((3, 0))
        self._axes = np.zeros((0, 3, 3))
        self._radii = np.zeros((0, 3))
        self._m64 = np.zeros((6, 0))
        self._m32 = np.zeros((6, 0), np.float32)
        self._max_ratio = 1.0
        self.stats = {"queries": 0, "candidates": 0, "pairs": 0, "rechecked": 0, "rebuilds": 0}
        self._stats_lock = threading.Lock()   # queries may run on several threads at once
        # `covered` answers most points from cells wholly inside a region
        self._grid = None if grid_bounds is None else CoverageGrid(*grid_bounds)
        self._clear_entries()

    def _clear_entries(self):
        self._levels = np.zeros(0, np.int64)
        # per level: occupied cell range [lo, hi] (unwrapped). Keys keep 19 bits per
        # axis, so the span must stay below 2^19 cells; query points outside the range
        # get _NO_CELL, which makes wrapped (aliased) keys impossible
        self._range = {}
        # entries (cell, record) sorted by cell key, with the offset from the record
        # centre to the cell's centre in float32 (small numbers: float32 is precise)
        self._ekey = np.zeros(0, np.int64)
        self._erec = np.zeros(0, np.intp)  # intp: np.take converts any other index type per call
        self._eoff = np.zeros((3, 0), np.float32)
        # open-addressing table of the distinct cells: key -> [start, start + count)
        self._tbits = 4
        self._tkey = np.zeros(1 << self._tbits, np.int64)
        self._tstart = np.full(1 << self._tbits, -1, np.int64)   # -1 = empty slot
        self._tcount = np.zeros(1 << self._tbits, np.int64)
        self._probes = 1

    def __len__(self):
        return self._pos.shape[1]

    @property
    def n_entries(self):
        return len(self._ekey)

    @property
    def levels(self):
        """Level numbers in use (cell size 2^(k / steps), see `cell_sizes`)."""
        return self._levels.copy()

    @property
    def cell_sizes(self):
        """Cell edge length of each level in use, in scene units."""
        return np.exp2(self._levels / self._steps)

    @property
    def nbytes(self):
        return sum(a.nbytes for a in (self._pos, self._axes, self._radii, self._m64, self._m32,
                                      self._ekey, self._erec, self._eoff, self._tkey,
                                      self._tstart, self._tcount))

    # -- building
    def add(self, position, axes=None, radii=None):
        """Insert a batch of records (a `Records` or the three arrays); returns their ids."""
        if axes is None:
            position, axes, radii = position.position, position.axes, position.radii
        position = np.asarray(position, np.float64).reshape(-1, 3)
        axes = np.asarray(axes, np.float64).reshape(-1, 3, 3)
        radii = np.asarray(radii, np.float64).reshape(-1, 3)
        n = len(position)
        if not (len(axes) == len(radii) == n):
            raise ValueError("CacheIndex.add: position, axes and radii differ in length")
        if not (np.isfinite(position).all() and np.isfinite(axes).all()
                and np.isfinite(radii).all() and (radii > 0).all()):
            raise ValueError("CacheIndex.add: records need finite positions/axes and radii > 0")
        first = len(self)
        ids = np.arange(first, first + n)
        if n == 0:
            return ids
        state = dict(self.__dict__, _range=dict(self._range), stats=dict(self.stats))  # arrays: replaced, never mutated
        marking = False
        try:
            self._add(position, axes, radii, first, ids)
            if self._grid is not None:
                marking = True
                self._grid.add(position, axes, radii)
            return ids
        except BaseException:
            self.__dict__.clear()
            self.__dict__.update(state)
            if marking:          # its counts may be half updated: answer without it
                self._grid = None
            raise

    def _add(self, position, axes, radii, first, ids):
        self._pos = np.concatenate([self._pos, position.T], axis=1)
        self._axes = np.concatenate([self._axes, axes])
        self._radii = np.concatenate([self._radii, radii])
        self._m64 = np.concatenate([self._m64, ellipsoid_matrices(axes, radii).T], axis=1)
        self._m32 = self._m64.astype(np.float32)
        self._m32[3:] *= 2.0  # cross terms doubled for _d2_fast
        self._max_ratio = max(self._max_ratio, float((radii.max(axis=1) / radii.min(axis=1)).max()))
        if self.mode == "grid" and self.cell_exponent is None:
            k = self._choose_grid_exponent()
            if k != self._grid_k:   # first batch, or the sizes drifted: rebuild all
                self._grid_k = k
                self.stats["rebuilds"] += first > 0
                self._clear_entries()
                self._insert(np.arange(len(self)))
                return ids
        self._insert(ids)
        return ids

    def _record_levels(self, idx):
        if self.cell_exponent is not None:
            return np.full(len(idx), int(self.cell_exponent), np.int64)
        if self.mode == "grid":
            return np.full(len(idx), self._grid_k, np.int64)
        # cell ~ geometric-mean radius / c: on its longest axis' level a thin
        # ellipsoid would share thick cells with many others, on its shortest
        # it would occupy thousands of cells
        g = np.cbrt(np.prod(self._radii[idx], axis=1))
        return np.floor(np.log2(g / self.cells_per_radius)).astype(np.int64)

    def _extents(self, idx):
        """Bounding-box half extents, padded so that rounding cannot put a point the
        exact test accepts outside the enumerated cells."""
        return (np.sqrt(np.einsum("njk,nk->nj", self._axes[idx] ** 2, self._radii[idx] ** 2)) * (1 + 1e-9)
                + 1e-12 * np.abs(self._pos[:, idx].T))

    def _choose_grid_exponent(self):
        """Finest 2^k whose estimated entry count fits the budget. The estimate,
        cells of the ellipsoid grown by 0.7 h per axis (at least one), was within
        0.82-1.12x of the true count on the benchmark layouts. Hysteresis: the
        current k stays while it holds at most 2x the budget and a finer grid
        would not fit in half of it."""
        radii = self._radii
        budget = max(self.entries_per_record * len(self), self.min_entries)
        est = lambda k: np.maximum(4 * np.pi / 3 * np.prod(radii / 2.0 ** (k / self._steps) + 0.7, axis=1),
                                   1).sum()
        k = self._grid_k
        if k is not None and est(k) <= 2 * budget and est(k - 1) >= budget / 2:
            return k
        k = int(np.ceil(self._steps * np.log(radii).mean() / np.log(2)))   # a typical radius
        while est(k) > budget:
            k += 1
        while est(k - 1) <= budget:
            k -= 1
        return k

    def _insert(self, idx):
        parts = [self._entries(idx[s:s + 4096]) for s in range(0, len(idx), 4096)]  # bounds temporaries
        self._merge(*(np.concatenate([p[j] for p in parts], axis=-1) for j in range(3)))

    def _entries(self, idx):
        level = self._record_levels(idx)
        if level.min() < -_LEVEL_OFFSET or level.max() >= _LEVEL_OFFSET - 1:
            raise ValueError("CacheIndex.add: record sizes need cells outside the supported range "
                             f"2^{-_LEVEL_OFFSET / self._steps:g} .. 2^{(_LEVEL_OFFSET - 2) / self._steps:g}")
        self._levels = np.union1d(self._levels, level)
        position, axes, radii = self._pos[:, idx].T, self._axes[idx], self._radii[idx]
        h = np.exp2(level / self._steps)
        ext = self._extents(idx)
        # the same expression as queries use (x * (1 / h)), so both agree on cells
        lo = np.floor((position - ext) * (1.0 / h)[:, None]).astype(np.int64)
        hi = np.floor((position + ext) * (1.0 / h)[:, None]).astype(np.int64)
        size = hi - lo + 1
        count = size.prod(axis=1)
        r = np.repeat(np.arange(len(idx)), count)
        local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        sz = size[r]
        ijk = lo[r] + np.stack([local // (sz[:, 1] * sz[:, 2]), (local // sz[:, 2]) % sz[:, 1],
                                local % sz[:, 2]], axis=1)
        # keep cells that can touch the ellipsoid: in its frame (units of radii) the
        # cell lies within a box of half-size t around the image y of its centre
        hr = h[r]
        off = (ijk + 0.5) * hr[:, None] - position[r]          # record centre -> cell centre
        y = np.einsum("njk,nj->nk", axes[r], off) / radii[r]
        t = 0.5 * hr[:, None] * np.abs(axes[r]).sum(axis=1) / radii[r]
        touch = (np.maximum(np.abs(y) - t, 0.0) ** 2).sum(axis=1) <= 1.0 + 1e-9
        lv, ijk = level[r][touch], ijk[touch]
        for k in np.unique(lv):
            c = ijk[lv == k]
            lo, hi = c.min(axis=0), c.max(axis=0)
            if k in self._range:
                lo, hi = np.minimum(lo, self._range[k][0]), np.maximum(hi, self._range[k][1])
            if np.any(hi - lo >= 1 << _BITS):
                raise ValueError(f"CacheIndex.add: the records span more than 2^{_BITS} cells of "
                                 f"size {2.0 ** (k / self._steps):g} along an axis; use larger cells "
                                 f"(a smaller entries_per_record)")
            self._range[k] = (lo, hi)
        # stored: off = cell centre - record centre, so x - record = (x - cell centre) + off
        return (_pack(lv, ijk), idx[r[touch]].astype(np.intp),
                off[touch].T.astype(np.float32))

    def _merge(self, keys, recs, offs):
        order = np.argsort(keys, kind="stable")
        keys, recs, offs = keys[order], recs[order], offs[:, order]
        at = np.searchsorted(self._ekey, keys, side="right")
        self._ekey = np.insert(self._ekey, at, keys)
        self._erec = np.insert(self._erec, at, recs)
        self._eoff = np.insert(self._eoff, at, offs, axis=1)
        # distinct cells and their ranges, then a fresh hash table (load <= 1/4:
        # most lookups are of empty cells, and those probe until an empty slot)
        head = np.flatnonzero(np.r_[True, self._ekey[1:] != self._ekey[:-1]])
        ckey = self._ekey[head]
        ccount = np.diff(np.r_[head, len(self._ekey)])
        bits = max(4, int(np.ceil(np.log2(4 * len(ckey) + 1))))
        size = 1 << bits
        tkey = np.zeros(size, np.int64)
        tstart = np.full(size, -1, np.int64)
        tcount = np.zeros(size, np.int64)
        pending = np.arange(len(ckey))
        slot = _hash(ckey, bits)
        probes = 0
        while len(pending):
            probes += 1
            s = slot[pending]
            free = tstart[s] < 0
            # one winner per free slot (the first pending cell that wants it)
            cand = pending[free]
            u, first = np.unique(s[free], return_index=True)
            win = cand[first]
            tkey[u], tstart[u], tcount[u] = ckey[win], head[win], ccount[win]
            done = np.zeros(len(ckey), bool)
            done[win] = True
            pending = pending[~done[pending]]
            slot[pending] = (slot[pending] + 1) & (size - 1)
        self._tbits, self._tkey, self._tstart, self._tcount = bits, tkey, tstart, tcount
        self._probes = probes  # longest probe sequence: lookups never need more

    def shrink(self, ids, radii):
        """Give records `ids` the smaller `radii` (each axis at most its old
        radius). Their entries stay: the cells listed for the old region
        contain the new one, and the exact test uses the new radii, so the
        answers are those of an index built anew (brute force), without
        rebuilding it."""
        ids = np.asarray(ids, np.intp).reshape(-1)
        radii = np.asarray(radii, np.float64).reshape(-1, 3)
        if len(ids) != len(radii):
            raise ValueError("CacheIndex.shrink: ids and radii differ in length")
        if not len(ids):
            return
        if not ((radii > 0).all() and (radii <= self._radii[ids] * (1 + 1e-12)).all()):
            raise ValueError("CacheIndex.shrink: radii must be > 0 and no larger than before")
        if self._grid is not None:
            self._grid.remove(self._pos[:, ids].T, self._axes[ids], self._radii[ids])
            self._grid.add(self._pos[:, ids].T, self._axes[ids], radii)
        self._radii = self._radii.copy()   # arrays are replaced, never mutated (see add)
        self._radii[ids] = radii
        self._m64 = self._m64.copy()
        self._m64[:, ids] = ellipsoid_matrices(self._axes[ids], radii).T
        self._m32 = self._m64.astype(np.float32)
        self._m32[3:] *= 2.0
        self._max_ratio = max(self._max_ratio, float((radii.max(axis=1) / radii.min(axis=1)).max()))

    # -- queries
    def query(self, points, return_d2=False):
        """Every (point_idx, record_idx) with the point inside the record's
        ellipsoid (d^2 <= 1, decided in float64 exactly as `brute_force_query`),
        grouped by chunk of points, no duplicates. With return_d2, also d^2 per
        pair (float32 precision; interpolation weights use it)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        out = [self._query_chunk(points[s:s + self.chunk], s)
               for s in range(0, len(points), self.chunk)]
        if not out:
            e = np.zeros(0, np.int64)
            return (e, e, np.zeros(0)) if return_d2 else (e, e)
        pi = np.concatenate([o[0] for o in out])
        ri = np.concatenate([o[1] for o in out])
        if return_d2:
            return pi, ri, np.concatenate([o[2] for o in out]).astype(np.float64)
        return pi, ri

    def _lookup(self, key):
        """Start and count of each key's cell (count 0 where the cell is empty)."""
        mask = (1 << self._tbits) - 1
        slot = _hash(key, self._tbits)
        # first probe for all keys without index bookkeeping: most end here
        ts = self._tstart[slot]
        hit = self._tkey[slot] == key
        hit &= ts >= 0
        start = np.where(hit, ts, 0)
        count = np.where(hit, self._tcount[slot], 0)
        active = np.flatnonzero((ts >= 0) & ~hit)   # slot taken by another cell: probe on
        for _ in range(self._probes - 1):
            if not len(active):
                break
            s = (slot[active] + 1) & mask
            slot[active] = s
            ts = self._tstart[s]
            hit = (ts >= 0) & (self._tkey[s] == key[active])
            start[active[hit]] = ts[hit]
            count[active[hit]] = self._tcount[s[hit]]
            active = active[(ts >= 0) & ~hit]
        return start, count

    def _query_chunk(self, pts, offset):
        m = len(pts)
        if len(self) == 0 or m == 0:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros(0, np.float32)
        L = len(self._levels)
        keys, rel = [], []
        for k in self._levels:
            h = 2.0 ** (k / self._steps)
            c = np.floor(pts * (1.0 / h))
            lo, hi = self._range[k]
            with np.errstate(invalid="ignore"):           # NaN points: any int, then out of range
                ci = c.astype(np.int64)
            out = ((ci < lo) | (ci > hi)).any(axis=1)
            key = _pack(k, ci)
            key[out] = _NO_CELL
            keys.append(key)
            rel.append((pts - (c + 0.5) * h).astype(np.float32))   # point - cell centre
        key = np.concatenate(keys)
        start, cnt = self._lookup(key)
        rel = np.concatenate(rel).T.copy()
        # expand (point, level) lookups into one row per entry of the cell found
        first = np.cumsum(cnt) - cnt
        total = int(first[-1] + cnt[-1])
        rep = np.repeat(np.arange(len(key)), cnt)
        e = np.arange(total) + np.repeat(start - first, cnt)
        ri = np.take(self._erec, e)
        dx = np.take(rel[0], rep)
        dx += np.take(self._eoff[0], e)
        dy = np.take(rel[1], rep)
        dy += np.take(self._eoff[1], e)
        dz = np.take(rel[2], rep)
        dz += np.take(self._eoff[2], e)
        d2 = _d2_fast(dx, dy, dz, [np.take(self._m32[j], ri) for j in range(6)])
        # float32 decides all but a thin band around the boundary, which is
        # decided in float64 with the brute-force arithmetic. The band's width,
        # 2e-6 (1 + max axis ratio)^2, is 30-50x the float32 error measured on
        # records up to 1e4 units from the origin (cancellation in d^2 grows like
        # the squared axis ratio; offsets to cell centres keep the inputs small)
        margin = np.float32(2e-6 * (1.0 + self._max_ratio) ** 2)
        keep = np.flatnonzero(d2 < np.float32(1.0) + margin)
        d2 = d2[keep]
        band = np.flatnonzero(d2 > np.float32(1.0) - margin)
        qi = np.take(rep, keep) % m      # lookups are level-major: lookup j is point j % m
        ri = np.take(ri, keep)
        if len(band):
            qb, rb = qi[band], ri[band]
            d64 = _d2_columns(*(np.take(pts[:, j], qb) - np.take(self._pos[j], rb) for j in range(3)),
                              [np.take(self._m64[j], rb) for j in range(6)])
            d2[band] = d64
            ok = np.ones(len(keep), bool)
            ok[band] = d64 <= 1.0
            qi, ri, d2 = qi[ok], ri[ok], d2[ok]
        with self._stats_lock:
            self.stats["queries"] += m
            self.stats["candidates"] += total
            self.stats["rechecked"] += len(band)
            self.stats["pairs"] += len(qi)
        return qi + offset, ri, d2

    def covered(self, points):
        """Per point: inside some record's region with a positive weight
        (d^2 < 1 as `query` returns it), the same answer as `coverage(...) > 0`.
        With `grid_bounds`, points in a cell some region holds whole
        (`coverage_grid`) are answered without testing records."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        out = np.zeros(len(points), bool)
        if not len(self) or not len(points):
            return out
        rest = np.arange(len(points))
        if self._grid is not None:
            out = self._grid.full(points)
            rest = np.flatnonzero(~out)
        for s in range(0, len(rest), self.chunk):
            r = rest[s:s + self.chunk]
            qi, _, d2 = self._query_chunk(points[r], 0)
            out[r[qi[d2 < np.float32(1.0)]]] = True
        return out

    def coverage(self, points, weighted=False):
        """Per point: the number of covering records, or with weighted=True the
        sum of their interpolation weights (`interpolation.smooth_weight`)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if not weighted:
            pi, _ = self.query(points)
            return np.bincount(pi, minlength=len(points))
        from .interpolation import smooth_weight
        pi, _, d2 = self.query(points, return_d2=True)
        return np.bincount(pi, weights=smooth_weight(d2), minlength=len(points))


def _hash(keys, bits):
    """Fibonacci hashing of int64 keys to `bits`-bit slots."""
    return ((keys.view(np.uint64) * _GOLDEN) >> np.uint64(64 - bits)).astype(np.int64)
