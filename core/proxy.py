"""The triangulated proxy of the record estimator (METHOD.md, "Occlusion-aware
derivatives"): sums over sphere-grid triangles of closed-form contributions
whose vertices stay fixed while the record point x moves.

Everything is vectorised over (points, triangles); the callers in
`estimator.py` build the vertex sets from the traced grid rays. Derivatives are
in x at x0 (the record point), RGB: value (P, C), grad (P, C, 3),
hess (P, C, 3, 3).

Frame. Every vertex the estimator differentiates lies on a grid ray,
x0 + t R ω_n (R the point's random rotation, ω_n the grid's fixed
directions), so the grid-ray functions (`end_triangles`, `march_interior`,
`cell_sums`) take the distances t only and work in the grid's own frame,
where the directions and all per-edge and per-triangle geometry are
constants (`derivatives.radial`); `to_world` rotates their results.
`patch_sum` is the same product rule for triangles given by arbitrary vertex
positions (world frame; the reference the grid forms are tested against).

Building blocks:

- `end_triangles`: triangles of the rays' end points (surface hits, emitter
  hits, medium exits). Each contributes val_r · G(x) · Ω_Δ(x) with y_r its
  vertex farthest from x0 (the paper's rule: a triangle spanning an occluder
  silhouette takes the radiance of what lies behind it) and G one of
    "T": the transmittance to y_r, T(x) = T_r exp(-σ (|y_r - x| - |y_r - x0|))
         (T_r measured, so a container's partial path is kept; its derivative
         is the homogeneous one, METHOD.md ∇T = σ T d/r, HT = σT[(σ/r² + 1/r³)ddᵀ − I/r]);
    "h": the medium's optical reach h(r) = (1 − e^(−σ r))/σ = ∫_0^r T dt, whose
         solid-angle integral is the in-scattered radiance of a uniform unit
         source (used for the medium part's moving-frame term, estimator.py);
         evaluated as h − 1/σ, which is the same in a sum over a closed tiling.
  Vertices "at infinity" (escaped rays) sit at a large finite distance so
  their triangles have a solid angle; their G is constant (T(∞) with the
  far-field gradient σ T ω for "T", 1/σ for "h").
- `march_interior`: ray-march cells whose three vertices are all live march
  points at the same step (a spherical shell cell around x0). Differentiated
  as a fixed *volume* element (kernel T/r², METHOD.md's pitfall: a shell
  triangle's solid angle behaves like an oriented patch, a slab of medium does
  not), split among the cell's three vertices (each gets Ω_Δ/3 at its own
  direction), so a direction-symmetric grid cancels odd terms exactly.
- `cell_sums` (patch cells): cells with vertices at different depths (some
  rays ended on a surface before this step keep their end point) use the
  patch form T·Ω_Δ(x) of `end_triangles`: the parallax between near and far
  vertices is what carries the change of visible medium behind a silhouette.
"""

from __future__ import annotations

import numpy as np

from .derivatives.radial import RadialGrid, matmul_rows
from .derivatives.solid_angle import triangle_solid_angle_rows

FOUR_PI = 4.0 * np.pi
# vertex distances are floored at this fraction of the largest one involved
# (a vertex at x0 itself: its triangles' derivatives are clamped, and counted)
T_FLOOR = 1e-10
# "h" triangles whose end point lies deeper than this optical depth (in the
# thinnest channel) contribute less than e^-30 relative and are skipped
H_SKIP_DEPTH = 30.0
# below this share of a vertex set's triangles in use, end_triangles sums the
# used ones one by one instead of over all edges
SPARSE_SHARE = 0.35
# with at most this many points, per-point sums are small matrix products
SEGMENT_PRODUCTS = 8

# the 6 unique entries of a symmetric 3x3 matrix and their expansion
_P6 = np.array([0, 0, 0, 1, 1, 2])
_Q6 = np.array([0, 1, 2, 1, 2, 2])


# the packed entry of each of the 9 entries of a symmetric 3x3 matrix
_FULL9 = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])


def _sym6_to_full(h6, diag=None):
    """(..., 6) unique entries -> (..., 3, 3), minus `diag` (...) times I."""
    h = np.array(h6, copy=True) if diag is not None else h6
    if diag is not None:
        h[..., [0, 3, 5]] -= diag[..., None]
    return np.take(h, _FULL9, axis=-1).reshape(h6.shape[:-1] + (3, 3))


def grid_constants(grid):
    """Per-grid constants that do not depend on the rotation: the triangle
    list, the radial edge/triangle geometry (`RadialGrid`, in the grid's
    frame: Ω of each triangle seen from the centre, which is its Ω from x0
    for any vertex distances), each node's share of the cells around it when
    all are in the medium, and the direction moments (1, ω, ωωᵀ packed)
    (N, 10)."""
    d = grid.directions
    t = grid.triangles
    rg = RadialGrid(d, t)
    om = rg.omega
    share = np.zeros(grid.n_dirs)
    for v in range(3):
        share += np.bincount(t[:, v], weights=om / 3.0, minlength=grid.n_dirs)
    dm = np.concatenate([np.ones((len(d), 1)), d, rg.uu], axis=1)
    return {"omega": om, "tri": t, "share": share, "radial": rg, "moments": dm}


def to_world(R, grad, hess):
    """Rotate grid-frame derivatives (P, C, 3), (P, C, 3, 3) by the points'
    rotations R (P, 3, 3): R g, R H Rᵀ."""
    g = np.matmul(R[:, None], grad[..., None])[..., 0]
    h = np.matmul(np.matmul(R[:, None], hess), np.swapaxes(R, 1, 2)[:, None])
    return g, h


def _inverse_distances(t, stats=None):
    """1/t with t floored at T_FLOOR of the largest distance along the last
    axis (counted as "clamped" in stats)."""
    if t.shape[-1] == 3:      # a triangle's three: a reduction over 3 is slow in NumPy
        tmax = np.maximum(np.maximum(t[..., 0], t[..., 1]), t[..., 2])[..., None]
    else:
        tmax = t.max(axis=-1, keepdims=True)
    floor = T_FLOOR * tmax + 1e-300
    if stats is not None:
        stats["clamped"] = stats.get("clamped", 0) + int(np.count_nonzero(t < floor))
    return 1.0 / np.maximum(t, floor)


# --------------------------------------------------------------------------- G factors

def _coef_T(r, T, sigma, far):
    """G = T(x) = T_r exp(-σ(|y - x| - r0)) (T measured at x0): its gradient is
    s u and its Hessian a uuᵀ - b I (u = (y - x0)/r), per (channel, vertex),
    channel rows (C, n): s = σT, a = σT(σ + 1/r), b = σT/r (METHOD.md's ∇T,
    HT); far vertices keep the far-field σ² T uuᵀ."""
    sig = sigma[:, None]
    sT = sig * T
    inv_r = np.where(far, 0.0, 1.0 / r)
    return T, sT, sT * (sig + inv_r), sT * inv_r


def _coef_h(r, sigma, far):
    """G = h(r) - 1/σ = -e^(-σr)/σ, with h(r) = (1 - e^(-σr))/σ = ∫_0^r T dt.
    The constant shift changes nothing in a sum over triangles that tile the
    sphere (Σ∇Ω = ΣHΩ = 0), and makes the triangles whose end point is
    optically far (T -> 0, escaped rays) vanish, so they can be skipped.
    ∇h = h'∇r = -T u, Hh = h''∇r∇rᵀ + h' Hr = -σT uuᵀ + T(I - uuᵀ)/r:
    s = -T, a = -T(σ + 1/r), b = -T/r (channel rows (C, n)). A channel with
    σ = 0 gets 0 (its σ_s is 0 too)."""
    sig = sigma[:, None]
    nT = np.exp(-sig * r[None, :])
    nT *= -1.0
    nT[:, far] = 0.0
    nT[sigma <= 0] = 0.0
    safe = np.where(sig > 0, sig, 1.0)
    inv_r = np.where(far, 0.0, 1.0 / r)
    return nT / safe, nT, nT * (sig + inv_r), nT * inv_r


# --------------------------------------------------------------------------- sums

def _segment_sums(P, p_idx, X):
    """Σ over the columns of X (W, J) grouped by the sorted point index p_idx
    -> (P, W). (Component rows: reduceat along the last axis is ~8x faster
    than along the first of a (J, W) array.)"""
    out = np.zeros((P, X.shape[0]))
    if not len(p_idx):
        return out
    starts = np.flatnonzero(np.r_[True, p_idx[1:] != p_idx[:-1]])
    out[p_idx[starts]] = np.add.reduceat(X, starts, axis=1).T
    return out


def _rows(*arrays):
    """(J, 3) arrays -> C-contiguous component rows (3, J)."""
    return [np.ascontiguousarray(a.T) for a in arrays]


def _coefs(kind, r, T, sigma, far):
    if kind == "T":
        return _coef_T(r, T, sigma, far)
    if kind == "h":
        return _coef_h(r, sigma, far)
    raise ValueError(kind)


def _product_sums(P, p_idx, om, gom, hom, u, r, layers, far, want_hess=True):
    """The product rule summed per point, from channel-free geometry rows:
    Ω (J,), ∇Ω (3, J), packed HΩ (6, J) of each triangle, u (3, J) the unit
    vector and r (J,) the distance to the vertex G is evaluated at. With G's
    gradient s u and Hessian a uuᵀ - b I (METHOD.md):
      value = Σ val G Ω
      grad  = Σ (val G) ∇Ω + (val Ω s) u
      hess  = Σ (val G) HΩ + (val s)(u ∇Ωᵀ + ∇Ω uᵀ) + (val Ω a) uuᵀ - (val Ω b) I
    so every term is a (triangle, channel) coefficient times a channel-free
    geometric row: one segment sum over the triangles does it (a small
    matrix product per point when there are few points)."""
    if want_hess:
        geo = np.concatenate([om[None], gom, hom,                             # val G
                              om * u, u[_P6] * gom[_Q6] + gom[_P6] * u[_Q6],  # val s
                              om * (u[_P6] * u[_Q6]), om[None]], axis=0)      # val a | −val b
        spans = ((0, 10), (10, 19), (19, 25), (25, 26))
    else:
        geo = np.concatenate([om[None], gom, om * u], axis=0)
        spans = ((0, 4), (4, 7))
    if p_idx[0] == p_idx[-1]:        # one point (sorted)
        starts = np.zeros(1, np.int64)
    else:
        starts = np.flatnonzero(np.r_[True, p_idx[1:] != p_idx[:-1]])
    bounds = np.r_[starts, len(p_idx)]
    outs = []
    for val, T, sigma, kind in layers:
        C = val.shape[1]
        vr = np.ascontiguousarray(val.T)                                # (C, J)
        G, s, a, b = _coefs(kind, r, None if T is None else np.ascontiguousarray(T.T),
                            sigma, far)
        coefs = (vr * G, vr * s, vr * a, vr * b)[:len(spans)]
        S = np.zeros((P, C, geo.shape[0]))
        if len(starts) <= SEGMENT_PRODUCTS:
            for i, p in enumerate(p_idx[starts]):
                sl = slice(bounds[i], bounds[i + 1])
                for cf, (lo, hi) in zip(coefs, spans):
                    S[p, :, lo:hi] = matmul_rows(cf[:, sl], geo[lo:hi, sl].T)
        else:
            X = np.empty((C, geo.shape[0], len(r)))
            for cf, (lo, hi) in zip(coefs, spans):
                np.multiply(cf[:, None, :], geo[None, lo:hi], out=X[:, lo:hi])
            S = _segment_sums(P, p_idx, X.reshape(C * geo.shape[0], -1)).reshape(P, C, -1)
        value = S[:, :, 0]
        grad = S[:, :, 1:4] + S[:, :, spans[1][0]:spans[1][0] + 3]
        hess = None
        if want_hess:
            hess = _sym6_to_full(S[:, :, 4:10] + S[:, :, 13:19] + S[:, :, 19:25], S[:, :, 25])
        outs.append((value, grad, hess))
    return outs


def _zeros(P, layers, want_hess):
    out = []
    for val, *_ in layers:
        C = val.shape[-1]
        out.append((np.zeros((P, C)), np.zeros((P, C, 3)),
                    np.zeros((P, C, 3, 3)) if want_hess else None))
    return out


def patch_sum(P, x0, p_idx, y0, y1, y2, yr, layers, far, want_hess=True, stats=None):
    """Σ_j val_j · G_j(x) · Ω_j(x) per point, with derivatives at x0, for one
    or more value layers sharing the triangles (the solid angles are computed
    once), for triangles given by their vertex positions (world frame).

    p_idx (J,) point of each triangle, sorted; y0, y1, y2 (J, 3) its
    vertices; yr (J, 3) the vertex G is evaluated at; far (J,) yr is a vertex
    at infinity; layers: list of (val (J, C), T (J, C) or None, sigma (C,),
    kind "T" | "h"). Returns one (value (P, C), grad (P, C, 3), hess
    (P, C, 3, 3)) per layer (`_product_sums`)."""
    if not len(p_idx):
        return _zeros(P, layers, want_hess)
    x = x0[p_idx]
    om, gom, hom = triangle_solid_angle_rows(*_rows(x, y0, y1, y2), want_hess=want_hess,
                                             stats=stats)
    d = (yr - x).T
    r = np.maximum(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-300)
    return _product_sums(P, p_idx, om, gom, hom, d / r, r, layers, far, want_hess)


def cell_sums(rg, P, p_idx, m, dist, first, layers, want_hess=True, stats=None, far=None):
    """`patch_sum` for grid triangles m (Q,) of points p_idx (Q,) (sorted)
    whose vertices (slot order) lie at distances dist (Q, 3) along the grid
    directions, G taken at slot `first` (Q,) (far (Q,): that vertex is at
    infinity); grid frame."""
    if not len(p_idx):
        return _zeros(P, layers, want_hess)
    a = _inverse_distances(dist, stats)
    om, gom, hom = rg.triangle_derivs(a, m, want_hess)
    q = np.arange(len(m))
    node = rg.triangles[m, first]
    u = rg.directions[node].T
    r = dist[q, first]
    return _product_sums(P, p_idx, om, gom, hom, u, r, layers,
                         np.zeros(len(m), bool) if far is None else far, want_hess)


def _farthest(r, cols):
    """(P, M) index of each triangle's vertex farthest from x0 (the first of
    equal ones, as argmax), from the vertices' distances r (P, N); cols the
    triangles' three slot columns (contiguous, `RadialGrid.tri_cols`)."""
    t0, t1, t2 = cols
    best = np.take(r, t0, axis=1)
    r1 = np.take(r, t1, axis=1)
    m = r1 > best
    v = np.where(m, t1, t0)
    best = np.where(m, r1, best)
    return np.where(np.take(r, t2, axis=1) > best, t2, v)


def _channel_rows(val):
    """(P, N, C) -> C-contiguous channel rows (C, P N)."""
    return np.ascontiguousarray(val.reshape(-1, val.shape[-1]).T)


def _nonzero_rows(rows):
    """Channel rows (C, n) -> (n,) whether any channel is non-zero (rows
    OR'ed: a reduction over a short axis is slow in NumPy)."""
    out = rows[0] != 0
    for c in range(1, len(rows)):
        out |= rows[c] != 0
    return out


def end_triangles(rg, r, layers, far, want_hess=True, stats=None, memo=None):
    """Proxy sums over the grid triangles of one vertex set, for one or more
    value layers on it, in the points' grid frames (`to_world`).

    rg the grid's `RadialGrid`; r (P, N) each ray's vertex distance (the
    vertex is x0 + r ω_n); far (P, N) vertex at infinity; layers: list of
    (val (P, N, C) the radiance the vertex sends toward x (0 where nothing),
    T (P, N, C) the measured transmittance x0 -> vertex (or None for kind
    "h"), sigma (C,), kind). A triangle takes val, T and G at its vertex
    farthest from x0 (the paper's rule: a triangle spanning an occluder
    silhouette takes what lies behind it). Only triangles with a non-zero
    value in some layer count; a layer may carry a 5th element, a (P, M)
    mask of the triangles it applies to. Returns a list of (value, grad,
    hess) per layer and the number of triangles counted.

    val, G and u depend only on a triangle's far vertex, so the product rule
    (`_product_sums`) is applied per node: the Ω-only terms with the
    triangles' Ω summed per far vertex, the ∇Ω / HΩ terms with per-triangle
    coefficients summed over the grid's edges (`RadialGrid.edge_sums`).

    memo: a dict shared by calls on the same vertex set (r and far equal),
    which then find each triangle's far vertex computed once."""
    P, N = r.shape
    tri = rg.triangles
    M = len(tri)
    pi = np.arange(P)[:, None]
    if memo is not None and "node" in memo:
        vr, node = memo["vr"], memo["node"]
    else:
        vr = _farthest(r, rg.tri_cols)                                # (P, M)
        node = (pi * N + vr).reshape(-1)                              # far vertex, flat
        if memo is not None:
            memo.update(vr=vr, node=node)
    keep = np.zeros(vr.shape, bool)
    masks, rows = [], []
    for layer in layers:
        val, T, sigma, kind = layer[:4]
        # channel rows (C, P N): contiguous for the tests here and the sums below
        vT = _channel_rows(val)
        TT = None if T is None else _channel_rows(T)
        rows.append((vT, TT))
        nzn = _nonzero_rows(vT)                                       # per node
        if kind == "T":
            nzn &= _nonzero_rows(TT)                                  # T >= 0
        else:   # h - 1/σ ∝ e^(-σr): nothing from optically far end points
            sr = r * sigma[sigma > 0].min(initial=np.inf)
            nzn &= (~far & (sr < H_SKIP_DEPTH)).reshape(-1)
        nz = np.take(nzn, node).reshape(P, M)
        if len(layer) > 4 and layer[4] is not None:
            nz &= layer[4]
        masks.append(nz)
        keep |= nz
    n_tri = int(np.count_nonzero(keep))
    if not n_tri:
        return _zeros(P, layers, want_hess), 0
    if n_tri < SPARSE_SHARE * keep.size:
        # few triangles (e.g. the emitters of the single cache): each on its own
        p_idx, m_idx = np.nonzero(keep)
        v_idx = vr[p_idx, m_idx]
        tm = np.take(tri, m_idx, axis=0)                              # (Q, 3)
        first = np.where(tm[:, 0] == v_idx, 0, np.where(tm[:, 1] == v_idx, 1, 2))
        lay = []
        for layer, nz in zip(layers, masks):
            val, T, sigma, kind = layer[:4]
            v = val[p_idx, v_idx] * nz[p_idx, m_idx][:, None]
            lay.append((v, None if T is None else T[p_idx, v_idx], sigma, kind))
        return cell_sums(rg, P, p_idx, m_idx, r[p_idx[:, None], tm], first, lay,
                         want_hess, stats, far=far[p_idx, v_idx]), n_tri
    a = _inverse_distances(r, stats)
    rn = np.maximum(r, 1e-300).reshape(-1)
    farf = far.reshape(-1)
    u = rg.directions                                                 # (N, 3), grid frame
    gtri = None
    if want_hess and any(layer[0].shape[-1] > 1 for layer in layers):
        # each triangle's ∇Ω = Σ_edges λ ĉ (component rows (3, P M)), for the u ∇Ωᵀ term
        at = [np.take(a, c_, axis=1) for c_ in rg.tri_cols]
        lam = [at[0] + at[1], at[1] + at[2], at[2] + at[0]]
        tc = rg.tchat_rows                                            # (3 comps, 3 edges, M)
        gtri = [(lam[0] * tc[i, 0] + lam[1] * tc[i, 1] + lam[2] * tc[i, 2]).reshape(-1)
                for i in range(3)]
    om_pm = rg.omega if P == 1 else np.tile(rg.omega, P)
    cache = []
    outs = []
    for layer, nz, (v, Tr) in zip(layers, masks, rows):
        val, T, sigma, kind = layer[:4]
        C = val.shape[-1]
        # one channel: the u ∇Ωᵀ term by edges too (Σ_Δ Y_Δ ∇Ω_Δᵀ with
        # Y = val s u at the far vertex: three more rows in the edge sums),
        # cheaper than each triangle's ∇Ω summed per node
        by_edges = want_hess and C == 1
        sums = None
        for m_, s_ in cache:        # layers on the same triangles share the sums
            if m_ is nz or np.array_equal(m_, nz):
                sums = s_
        if sums is None:
            # unused triangles weighted 0 (adding zeros: the same sums, and
            # faster than selecting the used ones first)
            wgt = nz.reshape(-1).astype(np.float64)
            Om = np.bincount(node, weights=om_pm * wgt, minlength=P * N).reshape(P, N)
            sums = [Om, None, wgt]
            cache.append((nz, sums))
        if want_hess and not by_edges and sums[1] is None:
            sums[1] = np.stack([np.bincount(node, weights=g_ * sums[2], minlength=P * N)
                                for g_ in gtri]).reshape(3, P, N)
        Om, gs = sums[0], sums[1]
        # channel rows (C, P N) from here on
        G, s, a_, b_ = _coefs(kind, rn, Tr, sigma, farf)
        c1 = v * G
        vs = (v * s).reshape(C, P, N)
        # Ω terms per node
        value = (c1.reshape(C, P, N) * Om).sum(axis=2).T                  # (P, C)
        grad = matmul_rows((vs * Om).transpose(1, 0, 2), u)                # (P, C, 3)
        # ∇Ω / HΩ terms per triangle (coefficient of its far vertex), by edges
        X = np.take(c1, node, axis=1) * nz.reshape(-1)                      # (C, P M)
        if by_edges:
            uT = rg.uT if P == 1 else np.tile(rg.uT, (1, P))                # (3, P N)
            vsu = (vs.reshape(C, 1, P * N) * uT).reshape(3 * C, P * N)
            Y = np.take(vsu, node, axis=1) * nz.reshape(-1)                 # (3 C, P M)
            ge, he, gy = rg.edge_sums(a, X.reshape(C, P, M), want_hess,
                                      extra=Y.reshape(3 * C, P, M))
            Mc = gy.reshape(P, C, 3, 3)                                      # Σ Y ∇Ωᵀ
            ug_sum = Mc[..., _P6, _Q6] + Mc[..., _Q6, _P6]                  # (P, C, 6)
        else:
            ge, he = rg.edge_sums(a, X.reshape(C, P, M), want_hess)
        grad = grad + ge
        hess = None
        if want_hess:
            va = (v * a_).reshape(C, P, N) * Om
            vb = ((v * b_).reshape(C, P, N) * Om).sum(axis=2).T
            if not by_edges:
                ug = rg.u_p6[:, None] * gs[_Q6]                              # u gsᵀ + gs uᵀ
                ug += gs[_P6] * rg.u_q6[:, None]                            # (6, P, N)
                ug_sum = matmul_rows(vs.transpose(1, 0, 2), ug.transpose(1, 2, 0))
            h6 = he + ug_sum + matmul_rows(va.transpose(1, 0, 2), rg.uu)
            hess = _sym6_to_full(h6, vb)
        outs.append((value, grad, hess))
    return outs, n_tri


def march_interior(t, moments, A, e, flat, sigma, want_hess=True):
    """Fixed volume cells at march steps, split among their vertices (grid frame).

    t (P, K) step distances; moments (N, 10) the grid directions' (1, ω,
    ωωᵀ packed); A (P, K, C) the step's factor σ_s/(4π) μ_k T(t_k); e (C, Q)
    at the live march points flat = (p K + k) N + n (Q,) each: the solid angle the
    node carries at the step (Σ Ω_Δ/3 over its interior cells,
    `node_shares_at`) times the source value its cells carry (J − c for the
    control variate). The kernel of a fixed cell at distance t along ω is
    φ(x) = T(x,y) t²/|y − x|² (volume measure):
      ∇φ = φ (σ + 2/t) ω,   Hφ = φ [(g² + 2/t² + g/t) ωωᵀ − (g/t) I],  g = σ + 2/t.
    Returns value, grad, hess per point (P, C), (P, C, 3), (P, C, 3, 3).

    The node sums Σ_n e_n (1, ω_n, ω_nω_nᵀ) per point and step are matrix
    products of e, scattered into (C, K, N) per point, with the constant
    moments; the step factors are applied after. flat must be sorted."""
    P, K = t.shape
    N = moments.shape[0]
    C = e.shape[0]
    dm = moments if want_hess else moments[:, :4]
    # point by point (the (C, K, N) block of one point stays in cache), in
    # products of as many (channel, step) rows as keep m·n·k below 2^18:
    # OpenBLAS splits a larger one over threads whose workers then spin for
    # a while, which on a shared 2-core machine costs more CPU than it saves
    # (`matmul_rows`); 2x faster than one product per (point, step)
    step = max(1, ((1 << 18) - 1) // (N * dm.shape[1]))
    S = np.empty((P, K, C, dm.shape[1]))
    bounds = np.searchsorted(flat, np.arange(P + 1) * (K * N))          # flat is sorted
    for p in range(P):
        lo, hi = bounds[p], bounds[p + 1]
        Y = np.zeros((C, K * N))
        f = flat[lo:hi] - p * K * N
        for c in range(C):
            Y[c][f] = e[c, lo:hi]
        rows = Y.reshape(C * K, N)
        Sp = np.empty((C * K, dm.shape[1]))
        for i in range(0, C * K, step):
            Sp[i:i + step] = matmul_rows(rows[i:i + step], dm)
        S[p] = Sp.reshape(C, K, -1).transpose(1, 0, 2)                   # (K, C, 10)
    with np.errstate(divide="ignore"):
        inv_t = np.where(t > 0, 1.0 / t, 0.0)[:, :, None]              # (P, K, 1)
    g1 = sigma[None, None, :] + 2.0 * inv_t                            # (P, K, C)
    value = np.einsum("pkc,pkc->pc", A, S[..., 0])
    grad = np.einsum("pkc,pkci->pci", A * g1, S[..., 1:4])
    if not want_hess:
        return value, grad, None
    a = g1 * g1 + 2.0 * inv_t * inv_t + g1 * inv_t
    b = g1 * inv_t
    h6 = np.einsum("pkc,pkcj->pcj", A * a, S[..., 4:])
    diag = np.einsum("pkc,pkc->pc", A * b, S[..., 0])
    hess = _sym6_to_full(h6, diag)
    return value, grad, hess


def node_shares_at(flat, node, jrow, jtri, omega_tri, tri, full_share, n_rows, N):
    """The solid angle each live march point carries: Ω_Δ / 3 of every cell
    around its node, except the cells marked as depth jumps, which the patch
    form takes whole. Points are given as flat = row N + node, row = p K + k,
    and their node, the jump cells as (jrow, jtri); full_share (N,) is Σ Ω_Δ/3 over all cells
    around each node. Returns (Q,). (A node whose ray ended carries nothing:
    there is no medium behind its surface; such points are not passed.)"""
    share = np.take(full_share, node)
    if len(jrow) and len(flat):
        # the jump cells' vertices among the points (flat is sorted): sums of
        # their Ω_Δ/3 per point, without a (rows, N) array
        w = np.repeat(omega_tri[jtri] / 3.0, 3)
        key = (jrow[:, None] * N + np.take(tri, jtri, axis=0)).reshape(-1)
        # sorted keys search faster; a stable order keeps each point's sum
        # in the same order
        o = np.argsort(key, kind="stable")
        key, w = key[o], w[o]
        pos = np.minimum(np.searchsorted(flat, key), len(flat) - 1)
        hit = flat[pos] == key
        share = share - np.bincount(pos[hit], weights=w[hit], minlength=len(flat))
    return share
