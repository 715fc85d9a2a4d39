"""Cache index benchmark: a million point queries against ~20k anisotropic
records: the adaptive hashed grid (default, at three entry budgets) vs the
multi-level grid (a hashed octree) vs brute force; and placement's
covered-or-not question with the coverage grid against the weight sum.
A script, not a test: prints figures (the report and core/cache_index.py
quote them).

    .venv/bin/python bench/bench_cache_index.py [--records 20000] [--queries 1000000]

Layout, meant to look like a placed cache: a unit cube (diagonal 1.73, so the
default clamps are r_max = 0.173, r_min = r_max / 200), a radius field that is
small near a "light" point and along a "shadow edge" line and large elsewhere
(clamped, so both ends of [r_min, r_max] are populated), records drawn with
density ~ 1 / volume so that every point is covered a similar number of times
(about `--coverage`), axis ratios up to 10 in random orientations, inserted in
random order. Queries are uniform random points in the cube (the incoherent
worst case), points along random rays (what a ray marcher asks) and points
near the light (where the smallest records are). Every index is checked
against brute force on the first `--brute` queries.
"""
import argparse
import time

import numpy as np

from volcache.core.cache_index import CacheIndex, brute_force_query
from volcache.core.interpolation import RadianceCache
from volcache.core.records import Records


LIGHT = (0.3, 0.7, 0.8)


def layout(n, coverage, rng, small_first=False):
    r_max = 0.1 * np.sqrt(3.0)
    r_min = r_max / 200

    def radius(x):  # smooth field: small near the light and the shadow edge
        d_light = np.linalg.norm(x - LIGHT, axis=1)
        d_edge = np.linalg.norm((x - [0.5, 0.5, 0.4])[:, :2] @ np.array([[0.6], [0.8]]), axis=1)
        return np.minimum(d_light, 2 * d_edge) + 1e-4   # scaled and clamped below

    # geometric-mean radius g = clamp(scale * field), record density ~ 1 / g^3 so
    # that coverage is about even; `scale` (bisection) makes the expected coverage
    # n * E[volume] equal `coverage`. Axis ratios rho <= 10 keep the volume and,
    # with g kept in [3.2 r_min, r_max / 3.2], every radius in [r_min, r_max].
    cand = rng.random((100 * n, 3))
    base = radius(cand)
    g_lo, g_hi = r_min * np.sqrt(10), r_max / np.sqrt(10)
    lo, hi = 1e-3, 1e3
    for _ in range(60):
        scale = np.sqrt(lo * hi)
        g = np.clip(scale * base, g_lo, g_hi)
        cov = n * 4 / 3 * np.pi * len(g) / np.sum(g ** -3.0)  # cube volume is 1
        lo, hi = (scale, hi) if cov < coverage else (lo, scale)
    w = g ** -3.0
    # with replacement (the few candidates nearest the light carry most of the
    # weight), each draw jittered by up to g/2 so that no two records coincide
    pick = rng.choice(len(cand), n, replace=True, p=w / w.sum())
    if small_first:  # placement order: the smallest (most urgent) records first
        pick = pick[np.argsort(g[pick], kind="stable")]
    pos = cand[pick] + rng.uniform(-0.5, 0.5, (n, 3)) * g[pick, None]
    rho = np.exp(rng.uniform(0, np.log(10), (n, 1)))        # long / short axis ratio
    radii = np.clip(g[pick, None] * rho ** np.array([[-0.5, 0.0, 0.5]]), r_min, r_max)
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return pos, q, radii


def ray_points(m, rng, steps=64):
    o = rng.random((m // steps, 3))
    d = rng.normal(size=(m // steps, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    t = np.linspace(0, 0.8, steps)
    return (o[:, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, 3)


def timed(f, repeat=3):
    """Best of `repeat` (CPU seconds, wall seconds), result. CPU time is what the
    figures quote: the machine is shared, and these NumPy passes are single-threaded."""
    best_cpu = best_wall = np.inf
    for _ in range(repeat):
        c, t = time.process_time(), time.perf_counter()
        out = f()
        best_cpu = min(best_cpu, time.process_time() - c)
        best_wall = min(best_wall, time.perf_counter() - t)
    return (best_cpu, best_wall), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--records", type=int, default=20000)
    ap.add_argument("--queries", type=int, default=1000000)
    ap.add_argument("--coverage", type=float, default=6.0)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--brute", type=int, default=2000, help="queries checked by brute force")
    a = ap.parse_args()
    rng = np.random.default_rng(1)
    pos, axes, radii = layout(a.records, a.coverage, rng)
    pts = rng.random((a.queries, 3))
    rays = ray_points(a.queries, rng)
    print(f"{a.records} records, radii {radii.min():.4g}..{radii.max():.4g} "
          f"(long/short up to {np.max(radii[:, 2] / radii[:, 0]):.1f}), {a.queries} queries, numpy {np.__version__}")

    # brute force on a subset, extrapolated
    sub = pts[:a.brute]
    (t_bf, _), (bp, br) = timed(lambda: brute_force_query(sub, pos, axes, radii), repeat=1)
    bf_rate = len(sub) / t_bf
    truth = set(zip(bp.tolist(), br.tolist()))
    print(f"brute force: {bf_rate:,.0f} queries/s ({len(sub)} queries in {t_bf:.2f} s CPU; "
          f"{len(bp) / len(sub):.2f} covering records per point)")

    configs = [("grid (default, 48/rec)", dict()),
               ("grid 16 entries/rec", dict(entries_per_record=16)),
               ("grid 128 entries/rec", dict(entries_per_record=128)),
               ("levels c=1", dict(mode="levels", cells_per_radius=1.0)),
               ("levels c=1.5", dict(mode="levels", cells_per_radius=1.5))]
    # stress: points near the light, where the smallest records are densest
    u = rng.normal(size=(100000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    near = np.array(LIGHT) + u * 0.03 * rng.random((100000, 1)) ** (1 / 3)
    print("figures: CPU seconds (best of 3) as queries/s; wall clock in brackets for the main column")
    print(f"{'index':23s} {'build':>6s} {'in ' + str(a.batches):>6s} {'entries':>9s} {'MB':>6s} {'lvls':>4s} "
          f"{'cand/pt':>7s} {'pairs/pt':>8s} {'uniform q/s (wall)':>22s} {'+d2 q/s':>10s} {'rays q/s':>10s} "
          f"{'near light':>18s} {'vs brute':>8s}")
    for name, kw in configs:
        (t_b1, _), idx = timed(lambda: _build(kw, pos, axes, radii, 1), repeat=1)
        (t_bn, _), inc = timed(lambda: _build(kw, pos, axes, radii, a.batches), repeat=1)
        ip, ir = idx.query(sub)
        exact = len(ip) == len(bp) and set(zip(ip.tolist(), ir.tolist())) == truth
        idx.stats.update(queries=0, candidates=0, pairs=0)
        (t_q, w_q), _ = timed(lambda: idx.query(pts))
        st = dict(idx.stats)
        (t_d, _), _ = timed(lambda: idx.query(pts, return_d2=True), repeat=2)
        (t_r, _), _ = timed(lambda: idx.query(rays), repeat=2)
        idx.stats.update(queries=0, candidates=0, pairs=0)
        (t_n, _), _ = timed(lambda: idx.query(near), repeat=1)
        sn = dict(idx.stats)
        print(f"{name:23s} {t_b1:5.2f}s {t_bn:5.2f}s {idx.n_entries:9d} {idx.nbytes / 2**20:6.1f} "
              f"{len(idx.levels):4d} {st['candidates'] / st['queries']:7.2f} {st['pairs'] / st['queries']:8.2f} "
              f"{a.queries / t_q:12,.0f} ({a.queries / w_q:7,.0f}) {a.queries / t_d:10,.0f} "
              f"{len(rays) / t_r:10,.0f} {len(near) / t_n:9,.0f} ({sn['candidates'] / sn['queries']:.0f}/"
              f"{sn['pairs'] / sn['queries']:.0f}) {a.queries / t_q / bf_rate:7.0f}x"
              + ("" if exact else "  MISMATCH vs brute force")
              + (f"  [{inc.stats['rebuilds']} rebuilds in {a.batches} batches]" if inc.stats["rebuilds"] else ""))
    idx = _build({}, pos, axes, radii, 1)
    (t_c, _), _ = timed(lambda: idx.coverage(pts), repeat=2)
    (t_w, _), _ = timed(lambda: idx.coverage(pts, weighted=True), repeat=2)
    print(f"default index: coverage count {a.queries / t_c:,.0f} q/s, weighted {a.queries / t_w:,.0f} q/s")
    # placement's question, covered or not: with the coverage grid (cells wholly
    # inside a region answer without testing records) against the weight sum
    (t_g, _), gidx = timed(lambda: _build(dict(grid_bounds=(np.zeros(3), np.ones(3))), pos, axes, radii,
                                          a.batches), repeat=1)
    (t_cv, _), cv = timed(lambda: gidx.covered(pts), repeat=2)
    (t_cr, _), _ = timed(lambda: gidx.covered(rays), repeat=2)
    same = np.array_equal(cv, idx.coverage(pts, weighted=True) > 0)
    print(f"covered with the coverage grid ({gidx._grid.nbytes / 2**20:.0f} MB, index + grid built in "
          f"{a.batches} batches in {t_g:.2f} s): uniform {a.queries / t_cv:,.0f} q/s "
          f"({t_w / t_cv:.1f}x the weighted coverage), rays {len(rays) / t_cr:,.0f} q/s; "
          f"{gidx._grid.full(pts).mean():.1%} of points answered by the grid"
          + ("" if same else "  MISMATCH vs the weighted coverage"))
    # the whole lookup the renderer does: query + first-order extrapolation + weights
    n = len(pos)
    rec = Records(position=pos, L=rng.random((n, 3)) + 0.5, grad=rng.normal(size=(n, 3, 3)),
                  hess=np.zeros((n, 3, 3, 3)), axes=axes, radii=radii)
    cache = RadianceCache(rec)
    (t_i, _), (_, _, cov) = timed(lambda: cache.lookup(pts), repeat=2)
    (t_ir, _), _ = timed(lambda: cache.lookup(rays), repeat=2)
    print(f"RadianceCache.lookup (interpolated RGB): uniform {a.queries / t_i:,.0f} points/s, "
          f"rays {len(rays) / t_ir:,.0f} points/s; {cov.mean():.1%} of uniform points covered")


def _build(kw, pos, axes, radii, batches):
    idx = CacheIndex(**kw)
    for b in np.array_split(np.arange(len(pos)), batches):
        idx.add(pos[b], axes[b], radii[b])
    return idx


if __name__ == "__main__":
    main()
