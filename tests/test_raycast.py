"""core.raycast against a brute-force float64 Möller–Trumbore over all triangles."""

import functools

import numpy as np
import pytest

from volcache.core.raycast import RayCaster
from volcache.core.scene import Camera, Medium, Scene
from volcache.tests.conftest import box_triangles as _box

box_triangles = functools.partial(_box, dtype=np.float32)


def make_scene(surf=None, bnd=None, cam=(0.0, -5.0, 0.0)):
    surf = np.zeros((0, 3, 3)) if surf is None else np.asarray(surf)
    bnd = np.zeros((0, 3, 3)) if bnd is None else np.asarray(bnd)
    return Scene(
        camera=Camera.look_at(cam, np.asarray(cam) + (0, 1, 0)), width=4, height=4,
        surface_vertices=surf, surface_material=np.zeros(len(surf), np.int32),
        material_albedo=[[0.5, 0.5, 0.5]], material_emission=[[0, 0, 0]],
        boundary_vertices=bnd,
        medium=Medium([0.1] * 3, [0.0] * 3) if len(bnd) else None)


def random_soup(rng, n, size=0.6, box=1.0):
    c = rng.uniform(-box, box, (n, 1, 3))
    return (c + rng.uniform(-size, size, (n, 3, 3))).astype(np.float32)


def random_rays(rng, n, box=2.0):
    o = rng.uniform(-box, box, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = rng.uniform(0.0, 2 * box, n)
    tmax[rng.random(n) < 0.4] = np.inf
    return o, d, tmax


def brute(verts, o, d):
    """(N, T) plane distances t, barycentric margins min(u, v, w) and cosines
    d . n of every ray against every triangle, in float64."""
    v = np.asarray(verts, np.float64)
    v0, e1, e2 = v[:, 0], v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    p = np.cross(d[:, None], e2[None])
    det = np.einsum("tk,ntk->nt", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o[:, None] - v0[None]
        u = np.einsum("ntk,ntk->nt", s, p) * inv
        q = np.cross(s, e1[None])
        w = np.einsum("nk,ntk->nt", d, q) * inv
        t = np.einsum("tk,ntk->nt", e2, q) * inv
    margin = np.minimum(np.minimum(u, w), 1 - u - w)
    n = np.cross(e1, e2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    cos = d @ n.T
    bad = ~np.isfinite(t) | ~np.isfinite(margin)
    t[bad], margin[bad] = np.inf, -1.0
    return t, margin, cos, n


AMBIG = 1e-6


def classify(t, margin, lo, hi):
    """Pairs hitting in (lo, hi]; rays with a pair too close to an edge or to
    an end of the range for float32 to decide are marked ambiguous."""
    lo = np.broadcast_to(np.asarray(lo, float)[..., None] if np.ndim(lo) else lo, t.shape)
    hi = np.broadcast_to(np.asarray(hi, float)[:, None], t.shape)
    scale = 1e-5 * (1 + np.abs(t))
    in_range = (t > lo) & (t <= hi)
    near_range = (t > lo - scale) & (t <= hi + scale)
    hit = in_range & (margin > 0)
    ambiguous = near_range & (np.abs(margin) < AMBIG)
    ambiguous |= (margin > -AMBIG) & ((np.abs(t - lo) < scale) | (np.abs(t - hi) < scale))
    return hit, ambiguous.any(axis=1)


@pytest.fixture(scope="module")
def soup_case():
    rng = np.random.default_rng(1)
    verts = random_soup(rng, 150, size=0.8)
    o, d, tmax = random_rays(rng, 4000, box=1.5)
    return verts, o, d, tmax


def test_intersect_matches_brute_force(soup_case):
    verts, o, d, tmax = soup_case
    rc = RayCaster(make_scene(surf=verts), threads=1)
    h = rc.intersect(o, d, tmax)
    t, margin, cos, n = brute(verts, o, d)
    hit, amb = classify(t, margin, 0.0, tmax)
    tt = np.where(hit, t, np.inf)
    order = np.sort(tt, axis=1)
    # two hits at nearly the same distance: either triangle is right
    with np.errstate(invalid="ignore"):
        amb |= np.isfinite(order[:, 1]) & (order[:, 1] - order[:, 0] < 1e-5)
    ok = ~amb
    assert ok.sum() > 3800 and hit[ok].any(axis=1).sum() > 1000
    want_hit = hit.any(axis=1)
    np.testing.assert_array_equal(h.hit[ok], want_hit[ok])
    m = ok & want_hit
    want_tri = np.argmin(tt, axis=1)
    np.testing.assert_array_equal(h.tri[m], want_tri[m])
    np.testing.assert_allclose(h.t[m], tt[m, want_tri[m]], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h.normal[m], n[want_tri[m]], atol=1e-12)
    # misses: inf distance, -1, zero normals; hits within (0, tmax]
    assert np.all(np.isinf(h.t[~h.hit])) and np.all(h.tri[~h.hit] == -1)
    assert np.all(h.normal[~h.hit] == 0)
    assert np.all((h.t[h.hit] > 0) & (h.t[h.hit] <= tmax[h.hit]))


def test_normals_are_not_flipped():
    tri = np.float32([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]])
    rc = RayCaster(make_scene(surf=tri))
    o = np.array([[0.2, 0.2, 1.0], [0.2, 0.2, -1.0]])
    d = np.array([[0, 0, -1.0], [0, 0, 1.0]])
    h = rc.intersect(o, d, np.inf)
    np.testing.assert_array_equal(h.normal, [[0, 0, 1], [0, 0, 1]])
    np.testing.assert_allclose(h.t, [1, 1])


def test_occluded_matches_brute_force(soup_case):
    verts, o, d, tmax = soup_case
    rc = RayCaster(make_scene(surf=verts), threads=1)
    occ = rc.occluded(o, d, tmax)
    t, margin, _, _ = brute(verts, o, d)
    # occluded looks at (0, tmax - shortening); a hit inside the shortening is
    # neither required nor forbidden
    short = rc.offset(o) + 2.0 ** -18 * np.where(np.isfinite(tmax), tmax, 0)
    hit, amb = classify(t, margin, 0.0, tmax - short)
    hit_long, amb_long = classify(t, margin, 0.0, tmax)
    ok = ~amb & ~amb_long & (hit.any(axis=1) == hit_long.any(axis=1))
    assert ok.sum() > 3800 and occ[ok].sum() > 1000 and (~occ[ok]).sum() > 1000
    np.testing.assert_array_equal(occ[ok], hit.any(axis=1)[ok])


def test_boundary_hits_match_brute_force(soup_case):
    verts, o, d, tmax = soup_case
    rc = RayCaster(make_scene(bnd=verts), threads=1)
    K = 6
    T, E = rc.boundary_hits(o, d, tmax, max_crossings=K)
    assert T.shape == E.shape == (len(o), K)
    t, margin, cos, _ = brute(verts, o, d)
    hit, amb = classify(t, margin, 0.0, tmax)
    tt = np.where(hit, t, np.inf)
    order = np.argsort(tt, axis=1)
    ts = np.take_along_axis(tt, order, axis=1)
    cs = np.take_along_axis(cos, order, axis=1)
    # crossings closer together than the step past a crossing, or grazing ones
    with np.errstate(invalid="ignore"):
        amb |= (np.diff(ts, axis=1) < 1e-2).any(axis=1)
    amb |= (np.isfinite(ts) & (np.abs(cs) < 0.02)).any(axis=1)
    ok = ~amb
    nhit = hit.sum(axis=1)
    assert ok.sum() > 3000 and (nhit[ok] >= 3).sum() > 300 and (nhit[ok] > K).sum() > 10
    np.testing.assert_allclose(T[ok], ts[ok, :K], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(E[ok], (np.isfinite(ts) & (cs < 0))[ok, :K])
    # sorted and padded
    fin = np.isfinite(T)
    assert np.all(np.diff(np.where(fin, T, 1e300), axis=1)[fin[:, 1:]] > 0)
    assert not E[np.isinf(T)].any()


def test_boundary_hits_next_beyond():
    # unit cube boundary, rays along +x from inside with a short tmax
    cube = box_triangles((0, 0, 0), (1, 1, 1))
    rc = RayCaster(make_scene(bnd=cube))
    o = np.array([[0.5, 0.3, 0.4], [-1.0, 0.3, 0.4], [-1.0, 0.3, 0.4]])
    d = np.array([[1.0, 0, 0]] * 3)
    tmax = np.array([0.1, 0.5, 1.5])
    T, E = rc.boundary_hits(o, d, tmax, max_crossings=4)
    assert np.all(np.isinf(T[:2])) and np.allclose(T[2], [1, np.inf, np.inf, np.inf])
    T, E = rc.boundary_hits(o, d, tmax, max_crossings=4, next_beyond=True)
    np.testing.assert_allclose(T[:, :2], [[0.5, np.inf], [1.0, np.inf], [1.0, 2.0]])
    np.testing.assert_array_equal(E[:, :2], [[False, False], [True, False], [True, False]])




def test_results_do_not_depend_on_threads_or_chunks():
    rng = np.random.default_rng(2)
    verts = random_soup(rng, 40)
    o, d, tmax = random_rays(rng, 6000)
    scene = make_scene(surf=verts, bnd=verts)
    out = []
    for threads, chunk in ((1, 1 << 20), (1, 500), (2, 500), (3, 777)):
        rc = RayCaster(scene, threads=threads)
        rc.chunk = chunk
        h = rc.intersect(o, d, tmax)
        out.append((h.t, h.tri, h.normal, rc.occluded(o, d, tmax),
                    *rc.boundary_hits(o, d, tmax, 8, next_beyond=True)))
        rc.close()
    for other in out[1:]:
        for a, b in zip(out[0], other):
            np.testing.assert_array_equal(a, b)


def test_empty_scene_and_empty_batches():
    rng = np.random.default_rng(3)
    o, d, tmax = random_rays(rng, 100)
    rc = RayCaster(make_scene())
    assert rc.eps > 0
    h = rc.intersect(o, d, tmax)
    assert not h.hit.any() and np.all(np.isinf(h.t)) and h.normal.shape == (100, 3)
    assert not rc.occluded(o, d, tmax).any()
    T, E = rc.boundary_hits(o, d, tmax)
    assert T.shape == (100, 16) and np.all(np.isinf(T)) and not E.any()
    rc = RayCaster(make_scene(surf=random_soup(rng, 5), bnd=random_soup(rng, 5)))
    z = np.zeros((0, 3))
    assert len(rc.intersect(z, z, 1.0).t) == 0
    assert rc.occluded(z, z, np.zeros(0)).shape == (0,)
    assert rc.boundary_hits(z, z, 1.0)[0].shape == (0, 16)


def test_tmax_limits():
    tri = np.float32([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]])
    rc = RayCaster(make_scene(surf=tri))
    o = np.tile([0.0, 0.0, 1.0], (5, 1))
    d = np.tile([0.0, 0.0, -1.0], (5, 1))
    tmax = np.array([0.0, 0.5, 1.0 - 1e-6, 1.0 + 1e-6, np.inf])
    h = rc.intersect(o, d, tmax)
    np.testing.assert_array_equal(h.hit, [False, False, False, True, True])
    np.testing.assert_array_equal(h.t[3:], [1.0, 1.0])
    # occluded: a surface at (about) tmax does not block, one well before does
    occ = rc.occluded(o, d, np.array([0.0, 0.5, 1.0, 1.0 + 10 * rc.eps, np.inf]))
    np.testing.assert_array_equal(occ, [False, False, False, True, True])
    # a scalar tmax works as well
    assert rc.intersect(o, d, 2.0).hit.all()


def test_origin_on_a_surface_is_not_a_hit():
    tri = np.float32([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]], [[-1, -1, 2], [1, -1, 2], [0, 1, 2]]])
    rc = RayCaster(make_scene(surf=tri))
    o = np.array([[0.0, 0.0, 0.0], [0.25, -0.5, 0.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    h = rc.intersect(o, d, np.inf)
    np.testing.assert_array_equal(h.tri, [1, 1])
    np.testing.assert_allclose(h.t, [2, 2])


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.0), (5000.0, -3000.0, 2000.0)])
def test_rays_leaving_a_surface_do_not_hit_it_again(centre):
    """A big scene (triangles of ~1 km) far from the origin: rays bounced off
    the hit points, with origins moved by offset_origin, in all directions
    including nearly tangent ones, never meet the triangle they left."""
    rng = np.random.default_rng(4)
    centre = np.asarray(centre)
    verts = (centre + rng.uniform(-500, 500, (60, 1, 3))
             + rng.uniform(-400, 400, (60, 3, 3))).astype(np.float32)
    scene = make_scene(surf=verts, cam=tuple(centre + (0, -2000, 0)))
    rc = RayCaster(scene, threads=1)
    n = 20000
    o = centre + rng.uniform(-1000, 1000, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    h = rc.intersect(o, d, np.inf)
    m = h.hit
    assert m.sum() > 4000
    p = o[m] + h.t[m, None] * d[m]
    nrm = h.normal[m]
    d2 = rng.normal(size=(m.sum(), 3))
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    # a quarter of them within ~1e-4 rad of the tangent plane
    k = len(d2) // 4
    d2[:k] -= np.einsum("ij,ij->i", d2[:k], nrm[:k])[:, None] * nrm[:k]
    d2[:k] += nrm[:k] * rng.uniform(-1e-4, 1e-4, (k, 1))
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    o2 = rc.offset_origin(p, nrm, d2)
    # the offset moved the point to the side d2 points to
    assert np.all(np.einsum("ij,ij->i", o2 - p, d2) >= 0)
    h2 = rc.intersect(o2, d2, np.inf)
    assert not np.any(h2.tri == h.tri[m])
    # shadow rays from the bounced origins back to the hit point of the first
    # ray: never blocked by the surface the point lies on
    y = p
    o3 = rc.offset_origin(p + 50.0 * nrm * np.where(rng.random(len(p)) < 0.5, 1, -1)[:, None],
                          nrm, -nrm)
    v = y - o3
    dist = np.linalg.norm(v, axis=1)
    occ = rc.occluded(o3, v / dist[:, None], dist)
    h3 = rc.intersect(o3, v / dist[:, None], dist * 0.999)
    # where nothing else is in the way, the target's own surface must not block
    assert not np.any(occ[~h3.hit])
