"""core.media: in-medium intervals and lengths against exact slab answers."""

import functools

import numpy as np
import pytest

from volcache.core.media import MediumGeometry, segment_lengths, transmittance_rgb
from volcache.core.raycast import RayCaster
from volcache.core.scene import Camera, Medium, Scene
from volcache.tests.conftest import box_triangles as _box

box_triangles = functools.partial(_box, dtype=np.float32)



SIGMA_S = np.array([0.5, 1.0, 0.0])
SIGMA_A = np.array([0.25, 0.0, 0.0])


def make(boxes=(), world=False, medium=True):
    bnd = (np.concatenate([box_triangles(lo, hi) for lo, hi in boxes])
           if boxes else np.zeros((0, 3, 3), np.float32))
    scene = Scene(camera=Camera.look_at((0.3, -6, 0.4), (0.5, 0, 0.5)), width=4, height=4,
                  boundary_vertices=bnd,
                  medium=Medium(SIGMA_S, SIGMA_A, fills_world=world) if medium else None)
    return MediumGeometry(scene, RayCaster(scene, threads=1))


def slab(lo, hi, o, d, tmax):
    """Exact [start, end] of ray parts in [0, tmax] inside the box; start = end = inf if none.
    The corners are rounded to float32 as the scene stores them."""
    lo, hi = np.float32(lo).astype(float), np.float32(hi).astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - o) / d
        t2 = (np.asarray(hi) - o) / d
    tn = np.maximum(np.minimum(t1, t2).max(axis=1), 0.0)
    tf = np.minimum(np.maximum(t1, t2).min(axis=1), tmax)
    ok = tf > tn
    return np.where(ok, tn, np.inf), np.where(ok, tf, np.inf)


def rays(rng, n, lo, hi, boxes):
    """Origins: a third inside each box, the rest anywhere in [lo, hi]."""
    o = rng.uniform(lo, hi, (n, 3))
    for i, (blo, bhi) in enumerate(boxes):
        sel = slice(i * n // (3 * len(boxes)), (i + 1) * n // (3 * len(boxes)))
        o[sel] = rng.uniform(blo, bhi, (len(o[sel]), 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = rng.uniform(0, 3, n)
    tmax[rng.random(n) < 0.5] = np.inf
    return o, d, tmax


CUBE = [((0, 0, 0), (1, 1, 1))]
TWO = [((0, 0, 0), (1, 1, 1)), ((1.5, -0.5, 0.2), (2.5, 0.7, 1.3))]


@pytest.mark.parametrize("boxes", [CUBE, TWO], ids=["cube", "two-boxes"])
def test_intervals_and_length_match_slabs(boxes):
    rng = np.random.default_rng(5)
    mg = make(boxes)
    o, d, tmax = rays(rng, 4000, (-1, -1.5, -1), (3.5, 2, 2), boxes)
    starts, ends = mg.intervals(o, d, tmax)
    exact = [slab(lo, hi, o, d, tmax) for lo, hi in boxes]
    es = np.stack([e[0] for e in exact], axis=1)
    ee = np.stack([e[1] for e in exact], axis=1)
    order = np.argsort(es, axis=1)
    es, ee = np.take_along_axis(es, order, 1), np.take_along_axis(ee, order, 1)
    width = max(int(np.isfinite(es).sum(axis=1).max()), 1)
    es, ee = es[:, :width], ee[:, :width]
    inside = np.isfinite(es[:, 0]) & (es[:, 0] == 0)
    assert inside.sum() > 1000 and (np.isfinite(es[:, 0]) & ~inside).sum() > 100
    assert starts.shape == (4000, width) and ends.shape == (4000, width)
    np.testing.assert_allclose(starts, es, atol=1e-9)
    np.testing.assert_allclose(ends, ee, atol=1e-9)
    exact_len = segment_lengths(es, ee).sum(axis=1)
    np.testing.assert_allclose(mg.length(o, d, tmax), exact_len, atol=1e-9)
    if len(boxes) == 2:
        assert (np.isfinite(es).sum(axis=1) == 2).sum() > 50


def test_origin_inside_with_no_crossing_before_tmax():
    mg = make(CUBE)
    o = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, 2.0], [0.5, 0.5, 2.0]])
    d = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [0, 0, 1.0]])
    tmax = np.array([0.2, np.inf, 1.5, 5.0])
    np.testing.assert_allclose(mg.length(o, d, tmax), [0.2, 0.5, 0.5, 0.0])
    s, e = mg.intervals(o, d, tmax)
    np.testing.assert_allclose(s[:, 0], [0, 0, 1, np.inf])
    np.testing.assert_allclose(e[:, 0], [0.2, 0.5, 1.5, np.inf])
    np.testing.assert_array_equal(mg.inside(o), [True, True, False, False])


def test_many_boxes_in_a_row():
    boxes = [((2 * i, 0, 0), (2 * i + 1, 1, 1)) for i in range(10)]
    mg = make(boxes)
    o = np.array([[-1.0, 0.5, 0.5], [4.5, 0.5, 0.5], [-1.0, 0.5, 0.5]])
    d = np.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    tmax = np.array([np.inf, np.inf, 5.5])
    np.testing.assert_allclose(mg.length(o, d, tmax), [10, 7.5, 2.5])
    s, e = mg.intervals(o, d, tmax)
    assert s.shape == (3, 10)
    np.testing.assert_allclose(s[0], 1 + 2 * np.arange(10))
    # beyond max_crossings the ray keeps the state after its last crossing found
    mg.max_crossings = 4
    np.testing.assert_allclose(mg.length(o[:1], d[:1], 6.0), [2.0])


def test_world_medium_and_no_medium():
    rng = np.random.default_rng(6)
    o, d, tmax = rays(rng, 200, (-1, -1, -1), (2, 2, 2), [])
    tmax[:3] = [0.0, np.inf, 1.0]
    world = make(world=True)
    s, e = world.intervals(o, d, tmax)
    assert s.shape == (200, 1)
    live = tmax > 0
    np.testing.assert_array_equal(s[live, 0], 0.0)
    np.testing.assert_array_equal(e[live, 0], tmax[live])
    np.testing.assert_array_equal(world.length(o, d, tmax), np.where(live, tmax, 0.0))
    tr = world.transmittance(o, d, tmax)
    st = SIGMA_S + SIGMA_A
    fin = np.isfinite(tmax)
    np.testing.assert_allclose(tr[fin], np.exp(-tmax[fin, None] * st))
    np.testing.assert_array_equal(tr[~fin], np.tile([0, 0, 1.0], ((~fin).sum(), 1)))  # zero blue
    for mg in (make(medium=False), make(world=False)):   # no medium; medium without containers
        assert mg.kind == "none"
        np.testing.assert_array_equal(mg.length(o, d, tmax), 0.0)
        np.testing.assert_array_equal(mg.transmittance(o, d, tmax), 1.0)
        t, found = mg.locate(*mg.intervals(o, d, tmax), np.full(200, 0.1))
        assert not found.any() and np.isinf(t).all()


@pytest.mark.parametrize("boxes", [TWO, None], ids=["two-boxes", "world"])
def test_locate_inverts_cumulative_length(boxes):
    rng = np.random.default_rng(7)
    mg = make(boxes) if boxes else make(world=True)
    o, d, tmax = rays(rng, 3000, (-1, -1.5, -1), (3.5, 2, 2), boxes or [])
    starts, ends = mg.intervals(o, d, tmax)
    total = mg.length(o, d, tmax)
    fin = np.isfinite(total)
    s = rng.uniform(0, 1.3, len(o)) * np.where(fin, total, 5.0)
    t, found = mg.locate(starts, ends, s)
    np.testing.assert_array_equal(found, (s <= total) & (total > 0))
    assert found.sum() > 800 and (~found).sum() > 200
    assert np.all(np.isinf(t[~found]))
    # the in-medium length of [0, t] is s, and t is inside one of the parts
    np.testing.assert_allclose(mg.length(o[found], d[found], t[found]), s[found], atol=1e-9)
    in_part = ((t[found, None] >= starts[found] - 1e-12) & (t[found, None] <= ends[found] + 1e-12))
    assert in_part.any(axis=1).all()
    # s = 0 gives the first entry into the medium
    t0, f0 = mg.locate(starts, ends, np.zeros(len(o)))
    has = np.isfinite(starts[:, 0])
    np.testing.assert_array_equal(f0, has)
    np.testing.assert_array_equal(t0[has], starts[has, 0])


def test_transmittance_matches_exp_formula():
    rng = np.random.default_rng(8)
    mg = make(TWO)
    o, d, tmax = rays(rng, 1000, (-1, -1.5, -1), (3.5, 2, 2), TWO)
    exact = sum(segment_lengths(*slab(lo, hi, o, d, tmax))[:, None] for lo, hi in TWO)[:, 0]
    tr = mg.transmittance(o, d, tmax)
    want = np.stack([np.exp(-(SIGMA_S[c] + SIGMA_A[c]) * exact) for c in range(3)], axis=1)
    np.testing.assert_allclose(tr, want, rtol=1e-9, atol=1e-12)
    assert (tr[:, 0] < 0.9).sum() > 100 and np.all(tr[:, 2] == 1.0)


def test_transmittance_rgb_helper():
    L = np.array([0.0, 1.0, 2.5, np.inf])
    tr = transmittance_rgb([0.2, 0.0, 3.0], L)
    assert tr.shape == (4, 3)
    np.testing.assert_allclose(tr[:, 0], np.exp(-0.2 * L))
    np.testing.assert_array_equal(tr[:, 1], 1.0)
    np.testing.assert_allclose(tr[:, 2], np.exp(-3.0 * L))


def test_grazing_rays_far_from_the_origin():
    """Rays entering or leaving a box at (100, 100, 100) through its top face at
    grazing angles (1e-4 to 0.1 rad): lengths exact in float64, where stepping
    along a ray past a grazing crossing would skip much of the box."""
    rng = np.random.default_rng(9)
    lo, hi = (100.0, 100.0, 100.0), (101.0, 101.0, 101.0)
    scene = Scene(camera=Camera.look_at((0, -6, 0), (0, 0, 0)), width=4, height=4,
                  boundary_vertices=box_triangles(lo, hi), medium=Medium(SIGMA_S, SIGMA_A))
    mg = MediumGeometry(scene, RayCaster(scene, threads=1))
    n = 4000
    ang = 10 ** rng.uniform(-4, -1, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    up = np.where(rng.random(n) < 0.5, 1.0, -1.0)   # leaving (up) or entering (down)
    d = np.stack([np.cos(phi) * np.cos(ang), np.sin(phi) * np.cos(ang), up * np.sin(ang)], 1)
    top = np.stack([rng.uniform(100.2, 100.8, n), rng.uniform(100.2, 100.8, n),
                    np.full(n, 101.0)], 1)
    o = top - 0.5 * d
    tmax = np.where(rng.random(n) < 0.5, np.inf, rng.uniform(0.3, 1.2, n))
    exact = segment_lengths(*slab(lo, hi, o, d, tmax))
    assert (exact > 0.1).sum() > 3000
    np.testing.assert_allclose(mg.length(o, d, tmax), exact, atol=1e-9)


def test_empty_batches():
    z = np.zeros((0, 3))
    for mg in (make(CUBE), make(world=True), make(medium=False)):
        s, e = mg.intervals(z, z, np.zeros(0))
        assert s.shape == e.shape == (0, 1)
        assert mg.length(z, z, 1.0).shape == (0,)
        assert mg.transmittance(z, z, 1.0).shape == (0, 3)
        assert mg.locate(s, e, np.zeros(0))[1].shape == (0,)


def test_rays_leaving_a_floor_that_is_the_containers_bottom():
    """A fog box standing on an opaque floor in the plane of its bottom face
    (a common Blender set-up): rays leaving the floor, with origins moved off it
    by offset_origin, start inside the box and see the exact in-medium length."""
    rng = np.random.default_rng(10)
    lo, hi = (-1.0, -1.0, 0.0), (1.0, 1.0, 1.5)
    floor = np.float32([[[-5, -5, 0], [5, -5, 0], [5, 5, 0]], [[-5, -5, 0], [5, 5, 0], [-5, 5, 0]]])
    scene = Scene(camera=Camera.look_at((0, -6, 2), (0, 0, 0)), width=4, height=4,
                  surface_vertices=floor, surface_material=[0, 0],
                  material_albedo=[[0.5] * 3], material_emission=[[0.0] * 3],
                  boundary_vertices=box_triangles(lo, hi), medium=Medium(SIGMA_S, SIGMA_A))
    rc = RayCaster(scene, threads=1)
    mg = MediumGeometry(scene, rc)
    n = 3000
    p = np.stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), np.zeros(n)], 1)
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = rc.offset_origin(p, np.tile([0, 0, 1.0], (n, 1)), d)
    exact = segment_lengths(*slab(lo, hi, p, d, np.inf))
    under = (np.abs(p[:, :2]) < 1).all(axis=1)
    assert under.sum() > 1000 and (exact[under] > 0).all()
    np.testing.assert_allclose(mg.length(o, d, np.inf), exact, atol=10 * rc.eps)
    np.testing.assert_array_equal(mg.inside(o), under)
