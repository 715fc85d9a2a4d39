"""Cells that lie wholly inside some record's valid region: a point in one of
them is covered without testing a single record.

Placement asks one question of every march point of the render, before and
after each batch of new records: is it inside any region? The index
(`cache_index.CacheIndex`) answers it exactly but lists every covering record
of every point: on the patio at 400x300 those queries took 12 of placement's
20 s, with most points under several large regions. This grid answers the
common case in one array lookup: a dense grid over a box (the scene's
bounds), each cell counting the records whose region contains the whole cell.
A point in a cell with a non-zero count is covered; any other point (outside
the box, or in a cell no region holds whole) goes to the index.

Which cells a region holds whole: d(x) = |R^-1 A^T (x - x_i)| changes by at
most |x - y| / r_min between two points (r_min the region's shortest
radius), so every point of a cell of half-diagonal δ around the centre c has
d <= d(c) + δ / r_min. A cell counts when that bound is <= FULL_D (0.99):
d^2 <= 0.98 everywhere in it, far inside the index's float32 band around
d^2 = 1, so the index would find the point covered too (and its weight
(1 - d^2)^2 > 0). Regions whose shortest radius is under ~2 cells
(rho < 0.5) hold few cells whole and are not marked.

Counts, not flags, so that a region the neighbour check shrinks is taken
out (its old cells decremented) and put back with its new radii. Marking costs
a few operations per cell held: each region's z columns of cells give their
interval of held cells in closed form.
"""

from __future__ import annotations

import numpy as np

FULL_D = 0.99            # largest bound on d inside a marked cell (docstring)
DEFAULT_CELLS = 1 << 22  # cells of the grid (16 MB of int32 counts)
MARK_CELLS = 1 << 22     # cells marked at once (bounds the temporaries)


class CoverageGrid:
    """grid = CoverageGrid(lo, hi); grid.add(position, axes, radii)
    grid.full(points) -> True where a point is certainly covered."""

    def __init__(self, lo, hi, cells=DEFAULT_CELLS):
        lo = np.asarray(lo, np.float64).reshape(3)
        hi = np.asarray(hi, np.float64).reshape(3)
        span = np.maximum(hi - lo, 1e-9 * max(1.0, float(np.abs(lo).max())))
        self.h = float(np.cbrt(np.prod(span) / max(1, int(cells))))
        self.h = max(self.h, float(span.max()) / 1024)   # flat boxes: at most 1024 per axis
        self.lo = lo
        self.shape = np.maximum(np.ceil(span / self.h).astype(np.int64), 1)
        self.count = np.zeros(int(np.prod(self.shape)), np.int32)
        self.delta = 0.5 * np.sqrt(3.0) * self.h      # half-diagonal of a cell

    @property
    def nbytes(self):
        return self.count.nbytes

    def _chunks(self, position, axes, radii):
        """The flat ids of the cells wholly inside the regions (with repeats
        across regions), in chunks of about MARK_CELLS ids."""
        position = np.asarray(position, np.float64).reshape(-1, 3)
        axes = np.asarray(axes, np.float64).reshape(-1, 3, 3)
        radii = np.asarray(radii, np.float64).reshape(-1, 3)
        rho = FULL_D - self.delta / radii.min(axis=1)
        use = np.nonzero(rho > 0.5)[0]      # regions at least ~2 cells thick
        vol = np.cumsum(4.0 / 3.0 * np.pi * np.prod(rho[use, None] * radii[use] / self.h + 1, axis=1))
        start = 0
        while start < len(use):
            stop = max(start + 1, int(np.searchsorted(vol, vol[start] + MARK_CELLS)))
            u = use[start:stop]
            yield self._cells(position[u], axes[u], radii[u], rho[u])
            start = stop

    def _cells(self, position, axes, radii, rho):
        """A cell counts when d(centre) <= rho = FULL_D - delta / r_min;
        along each z column of cells d^2 is a quadratic in z, so each
        (region, column) gives an interval of cells in closed form."""
        from .cache_index import ellipsoid_matrices
        xx, yy, zz, xy, xz, yz = ellipsoid_matrices(axes, radii).T
        # columns (i, j) whose centres lie within the x, y extent of d <= rho
        ext = rho[:, None] * np.sqrt(np.einsum("njk,nk->nj", axes ** 2, radii ** 2))
        lo = np.maximum(np.ceil((position - ext - self.lo) / self.h - 0.5), 0).astype(np.int64)
        hi = np.minimum(np.floor((position + ext - self.lo) / self.h - 0.5),
                        self.shape - 1).astype(np.int64)
        ni = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0)
        nj = np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
        ncol = ni * nj
        r = np.repeat(np.arange(len(rho)), ncol)
        local = np.arange(int(ncol.sum())) - np.repeat(np.cumsum(ncol) - ncol, ncol)
        i = lo[r, 0] + local // nj[r]
        j = lo[r, 1] + local % nj[r]
        dx = self.lo[0] + (i + 0.5) * self.h - position[r, 0]
        dy = self.lo[1] + (j + 0.5) * self.h - position[r, 1]
        # d^2(dz) = a dz^2 + 2 b dz + c <= rho^2
        a = zz[r]
        b = xz[r] * dx + yz[r] * dy
        c = xx[r] * dx * dx + 2.0 * xy[r] * dx * dy + yy[r] * dy * dy - rho[r] ** 2
        disc = b * b - a * c
        ok = np.nonzero(disc >= 0)[0]
        r, i, j, a, b, disc = r[ok], i[ok], j[ok], a[ok], b[ok], disc[ok]
        root = np.sqrt(disc)
        z0 = position[r, 2] + (-b - root) / a - self.lo[2]
        z1 = position[r, 2] + (-b + root) / a - self.lo[2]
        k0 = np.maximum(np.ceil(z0 / self.h - 0.5), 0).astype(np.int64)
        k1 = np.minimum(np.floor(z1 / self.h - 0.5), self.shape[2] - 1).astype(np.int64)
        n = np.maximum(k1 - k0 + 1, 0)
        first = (i * self.shape[1] + j) * self.shape[2] + k0
        return np.repeat(first - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))

    def _bump(self, cells, sign):
        if not len(cells):
            return
        # a chunk's regions are few and near each other, so their cells span a
        # small part of the grid: count over that span only (a bincount over
        # all 4M cells took most of the time of marking), and sort-free, which
        # np.unique is not
        lo, hi = int(cells.min()), int(cells.max()) + 1
        if hi - lo <= 8 * len(cells) or len(cells) > len(self.count) // 16:
            n = np.bincount(cells - lo, minlength=hi - lo).astype(np.int32)
            if sign < 0:
                np.negative(n, out=n)
            self.count[lo:hi] += n
        else:
            u, n = np.unique(cells, return_counts=True)
            self.count[u] += (sign * n).astype(np.int32)

    def add(self, position, axes, radii):
        for cells in self._chunks(position, axes, radii):
            self._bump(cells, 1)

    def remove(self, position, axes, radii):
        """Take out regions added before with exactly these radii."""
        for cells in self._chunks(position, axes, radii):
            self._bump(cells, -1)

    def full(self, points):
        """Per point: True if some region holds the point's whole cell (so the
        point is covered); False says nothing."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        # per axis, no (N, 3) temporaries or row gathers: every march point
        # asks (5x faster than the row form); the flat id is exact in float64
        inv = 1.0 / self.h
        inside = np.ones(len(points), bool)
        flat = None
        for a in range(3):
            c = np.floor((points[:, a] - self.lo[a]) * inv)
            inside &= (c >= 0) & (c < self.shape[a])      # NaN: False
            flat = c if flat is None else flat * self.shape[a] + c
        flat = np.where(inside, flat, 0.0).astype(np.int64)
        out = np.take(self.count, flat) > 0
        out &= inside
        return out
