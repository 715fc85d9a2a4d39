"""Solid angles of the triangles of a fixed direction grid whose vertices sit
at distances t along the grid directions from the viewpoint x0
(y_i = x0 + t_i ω_i, fixed while x moves), with ∇Ω and HΩ at x0, in the
grid's own frame (the record estimator's vertex sets: every grid ray ends
at such a vertex).

With r_i = t_i ω_i and n_i = t_i, everything reduces to per-edge scalars
times constants of the grid:
- Ω(x0) is the spherical triangle's own solid angle (no t at all);
- METHOD.md's edge form ∇Ω = Σ_edges (r_i × r_j)(n_i + n_j) / [n_i n_j (n_i n_j + r_i·r_j)]
  becomes ∇Ω = Σ_edges λ ĉ, λ = a_i + a_j, a = 1/t, ĉ = ρ ω_i × ω_j,
  ρ = 1/(1 + ω_i·ω_j);
- an edge term e = (r_i × r_j) φ differentiates to φ ∂(r_i × r_j)
  (antisymmetric, so it drops out of the symmetric sum over a triangle's
  three edges) plus (r_i × r_j) ∇φᵀ with ∇φ = α_i ω_i + α_j ω_j
  (∇n = −ω, ∇(r_i·r_j) = −(r_i + r_j)); with ρ this simplifies to
    HΩ = Σ_edges a_i² C_i + a_j² C_j + λ² D,
    C_i = ρ sym(c ω_iᵀ), C_j = ρ sym(c ω_jᵀ), D = ρ (C_i + C_j), c = ω_i × ω_j
  (sym(X) = (X + Xᵀ)/2; packed 6-entry form (0,0) (0,1) (0,2) (1,1) (1,2) (2,2)).
Each edge is shared by two triangles with opposite orientation, so a sum
Σ_Δ w_Δ ∇Ω_Δ over the grid is Σ_edges (w_L − w_R) λ ĉ (L the triangle in
which the edge runs i -> j), and the same for HΩ: per point, a few scalar
products per edge and one matrix product with the constants.

Compared with the Van Oosterom–Strackee form on the vertex positions
(`solid_angle.py`) this needs no positions at all and keeps its accuracy for
triangles with vertices at very different distances (a vertex "at infinity"
next to near ones), where the position-based float64 form loses digits.
Requires t > 0 (callers floor it); the grid's triangles are wound
counter-clockwise seen from outside (A > 0 from the centre).
"""

from __future__ import annotations

import numpy as np

_P6 = np.array([0, 0, 0, 1, 1, 2])
_Q6 = np.array([0, 1, 2, 1, 2, 2])


def matmul_rows(a, b):
    """np.matmul(a, b) for a (..., C, K) with few rows, never as a BLAS
    matrix-vector product: NumPy hands a one-row product to gemv, which
    OpenBLAS splits over threads from m n >= 9216 (gemm only from
    m n k >= 2^18), and the workers then spin for a while, doubling the
    derivatives' CPU on an idle machine. A single row is padded with a zero
    row (a gemm; the callers keep m n k below 2^18)."""
    if a.shape[-2] != 1:
        return np.matmul(a, b)
    pad = np.zeros(a.shape[:-2] + (2, a.shape[-1]))
    pad[..., 0, :] = a[..., 0, :]
    return np.matmul(pad, b)[..., :1, :]


def _sym6(a, b):
    """Packed sym(a bᵀ) = (a bᵀ + b aᵀ)/2 for rows (n, 3) -> (n, 6)."""
    return 0.5 * (a[:, _P6] * b[:, _Q6] + a[:, _Q6] * b[:, _P6])


class RadialGrid:
    """Edge and triangle constants of a direction grid (directions (N, 3)
    unit vectors, triangles (M, 3) wound counter-clockwise from outside).

    Attributes: directions, triangles, omega (M,) the triangles' solid
    angles from the centre, ends (E, 2) each edge's nodes (i, j) as it runs
    in its first triangle, left/right (E,) its two triangles (right = M when
    the edge has only one), chat (E, 3), rho (E,), CD2 (2, E, 6) the stacked
    C_i, C_j rows (CD: the same as (2E, 6); D = ρ (C_i + C_j)); per triangle (slots k = its vertices in order, edge k = slot k ->
    slot k+1): tchat (M, 3, 3) the signed ĉ of its edges, tC (M, 3, 6) the
    signed C of slot v summed over its two edges, tD (M, 3, 6) the signed D
    of edge k, and uu (N, 6) the packed ωωᵀ of the nodes."""

    def __init__(self, directions, triangles):
        w = np.asarray(directions, np.float64)
        tri = np.asarray(triangles, np.int64)
        N, M = len(w), len(tri)
        self.directions, self.triangles = w, tri
        self.n_nodes, self.n_triangles = N, M
        w0, w1, w2 = w[tri[:, 0]], w[tri[:, 1]], w[tri[:, 2]]
        V = np.einsum("mi,mi->m", w0, np.cross(w1, w2))
        W = 1.0 + np.einsum("mi,mi->m", w0, w1) + np.einsum("mi,mi->m", w1, w2) \
            + np.einsum("mi,mi->m", w0, w2)
        self.omega = 2.0 * np.arctan2(np.abs(V), W)
        # directed edges of every triangle: edge k runs slot k -> slot k+1
        i = tri.reshape(-1)
        j = tri[:, [1, 2, 0]].reshape(-1)
        key = np.minimum(i, j) * N + np.maximum(i, j)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        first = np.r_[True, ks[1:] != ks[:-1]]
        eid_sorted = np.cumsum(first) - 1
        E = int(eid_sorted[-1]) + 1 if len(ks) else 0
        eid = np.empty(3 * M, np.int64)
        eid[order] = eid_sorted
        lead = order[first]                      # the first directed copy of each edge
        self.ends = np.stack([i[lead], j[lead]], axis=1)
        self.left = lead // 3
        self.right = np.full(E, M, np.int64)
        sign = np.where(np.isin(np.arange(3 * M), lead), 1.0, -1.0)
        other = np.nonzero(sign < 0)[0]
        self.right[eid[other]] = other // 3
        counts = np.bincount(eid, minlength=E)
        if (counts > 2).any():
            raise ValueError("an edge is shared by more than two triangles")
        wi, wj = w[self.ends[:, 0]], w[self.ends[:, 1]]
        rho = 1.0 / (1.0 + np.einsum("ei,ei->e", wi, wj))
        c = np.cross(wi, wj)
        self.chat = rho[:, None] * c
        Ci = rho[:, None] * _sym6(c, wi)
        Cj = rho[:, None] * _sym6(c, wj)
        D = rho[:, None] * (Ci + Cj)
        self.rho = rho
        self.CD2 = np.stack([Ci, Cj])                                 # (2, E, 6)
        self.CD = self.CD2.reshape(-1, 6)
        # per triangle, in its own slot order
        eid = eid.reshape(M, 3)
        sign = sign.reshape(M, 3)
        self.tri_edges, self.tri_sign = eid, sign
        self.tchat = sign[:, :, None] * self.chat[eid]                 # (M, 3 edges, 3)
        # C of the edge's start (i) and end (j) as the triangle runs it
        Cs = np.where(sign[:, :, None] > 0, Ci[eid], Cj[eid])         # slot k's C on edge k
        Ce = np.where(sign[:, :, None] > 0, Cj[eid], Ci[eid])         # slot k+1's C on edge k
        sC = sign[:, :, None]
        self.tC = sC * Cs + np.roll(sC * Ce, 1, axis=1)               # slot v: edges v and v-1
        self.tD = sC * D[eid]
        # the same as component rows (45, M): ĉ[i, edge], C[j, slot], D[j, edge]
        self._rows = np.concatenate([self.tchat.transpose(2, 1, 0).reshape(9, M),
                                     self.tC.transpose(2, 1, 0).reshape(18, M),
                                     self.tD.transpose(2, 1, 0).reshape(18, M)])
        self.uu = w[:, _P6] * w[:, _Q6]
        self.n_edges = E
        # 32-bit copies of the index arrays gathered per point (less to stream)
        self.left, self.right, self.ends = (x.astype(np.int32) for x in
                                            (self.left, self.right, self.ends))
        self.tri32 = tri.astype(np.int32)
        # each slot's nodes as a contiguous index array, and the per-triangle
        # constants triangle-major: np.take of contiguous indices / rows is
        # 2-3x faster than fancy indexing with a strided column / along axis 1
        self.tri_cols = [np.ascontiguousarray(tri[:, k]) for k in range(3)]
        self._left, self._right = self.left.astype(np.intp), self.right.astype(np.intp)
        self._ends0, self._ends1 = (np.ascontiguousarray(self.ends[:, k], np.intp) for k in (0, 1))
        self._rowsT = np.ascontiguousarray(self._rows.T)              # (M, 45)
        self.tchat_rows = self._rows[:9].reshape(3, 3, M)             # ĉ[comp, edge]
        wT = np.ascontiguousarray(w.T)
        self.u_p6, self.u_q6 = wT[_P6], wT[_Q6]                       # (6, N) ω rows
        self.uT = wT                                                  # (3, N)

    # ------------------------------------------------------------------ sums
    def edge_sums(self, a, X, want_hess=True, chunk=None, extra=None):
        """Σ_Δ X_Δ ∇Ω_Δ and Σ_Δ X_Δ HΩ_Δ per point, for per-triangle
        coefficients X (C, P, M) (channel rows) and inverse vertex distances
        a = 1/t (P, N). Returns (P, C, 3) and (P, C, 6) (packed), or None for
        the latter; with `extra` (R, P, M) more rows whose Σ_Δ Y_Δ ∇Ω_Δ
        alone is wanted, also those (P, R, 3). Edges go in chunks of about 2^16 / (P C) (the
        temporaries stay in cache), and of under 2^18 / (6 max(C, 2)): the
        Hessian products per point, (C, n) @ (n, 6), stay below OpenBLAS's
        threading threshold (`matmul_rows`)."""
        C, P, M = X.shape
        E = self.n_edges
        if chunk is None:
            chunk = min(max(1024, (1 << 16) // max(P * C, 1)),
                        ((1 << 18) - 1) // (6 * max(C, 2)))
        Xp = np.concatenate([X, np.zeros((C, P, 1))], axis=2)        # right = M: nothing
        g = np.zeros((P, C, 3))
        h = np.zeros((P, C, 6)) if want_hess else None
        if extra is not None:
            R = extra.shape[0]
            Yp = np.concatenate([extra, np.zeros((R, P, 1))], axis=2)
            gy = np.zeros((P, R, 3))
        for lo in range(0, E, chunk):
            sl = slice(lo, min(lo + chunk, E))
            n = sl.stop - lo
            dX = np.take(Xp, self._left[sl], axis=2)
            dX -= np.take(Xp, self._right[sl], axis=2)               # (C, P, n)
            dX = dX.transpose(1, 0, 2)                                # (P, C, n)
            ai = np.take(a, self._ends0[sl], axis=1)
            aj = np.take(a, self._ends1[sl], axis=1)
            lam = ai + aj                                             # (P, n)
            g += matmul_rows(dX * lam[:, None, :], self.chat[sl])
            if extra is not None:
                dY = np.take(Yp, self._left[sl], axis=2)
                dY -= np.take(Yp, self._right[sl], axis=2)
                gy += matmul_rows(dY.transpose(1, 0, 2) * lam[:, None, :], self.chat[sl])
            if want_hess:
                # a_i² C_i + a_j² C_j + λ² ρ (C_i + C_j): two weights, two
                # constants (contiguous slices, no copy per chunk)
                rl2 = self.rho[sl] * lam * lam
                h += matmul_rows(dX * (ai * ai + rl2)[:, None, :], self.CD2[0, sl])
                h += matmul_rows(dX * (aj * aj + rl2)[:, None, :], self.CD2[1, sl])
        return (g, h) if extra is None else (g, h, gy)

    def triangle_derivs(self, a, m, want_hess=True):
        """Ω (Q,), ∇Ω (3, Q) and packed HΩ (6, Q) (component rows) of
        triangles m (Q,) whose vertices (in the triangle's slot order) have
        inverse distances a (Q, 3)."""
        k = self._rows.shape[0] if want_hess else 9
        c = np.ascontiguousarray(np.take(self._rowsT, m, axis=0)[:, :k].T)    # (k, Q)
        Q = len(m)
        at = np.ascontiguousarray(a.T)                                # (3 slots, Q)
        lam = at + np.roll(at, -1, axis=0)                            # edge k: slots k, k+1
        # whole (component, edge/slot, Q) blocks: a few calls instead of one
        # per entry (these sets are small, so the calls are what costs)
        g = (c[:9].reshape(3, 3, Q) * lam).sum(axis=1)
        if not want_hess:
            return self.omega[m], g, None
        h = (c[9:27].reshape(6, 3, Q) * (at * at)).sum(axis=1) \
            + (c[27:45].reshape(6, 3, Q) * (lam * lam)).sum(axis=1)
        return self.omega[m], g, h
