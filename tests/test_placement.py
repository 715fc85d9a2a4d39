"""Record placement (core/placement.py): the thinning grid, the metric's
floor, resolved settings, the neighbour check and the light clipping against
hand-made records, and lazy placement itself on a small lamp-in-a-fog-box
scene: every point covered, nothing placed twice, deterministic for a seed,
regions small at a shadow's edge and large in smooth fog (also on the sample
scenes fog_box vs statues)."""

import pathlib

import numpy as np
import pytest

from volcache.core.errors import SceneError
from volcache.core.integrators.path_tracer import _geometry
from volcache.core.placement import (CACHES, EPS_LENGTH, LIGHT_CLIP_FLOOR, Placer, clip_at_lights,
                                     consistency_scales, light_distances, metric_L, near_lights,
                                     overlap_pairs,
                                     pixel_footprint, resolve_params, scene_diagonal, thin)
from volcache.core.records import Records
from volcache.core.render import RenderSettings
from volcache.core.scene import AreaLight, Camera, Medium, Scene
from volcache.tests.conftest import box_triangles
from volcache.core.valid_region import LUMA

SAMPLES = pathlib.Path(__file__).resolve().parents[1] / "sample_blends"


# --------------------------------------------------------------------------- scenes



def plate(x0, x1, y0, y1, z):
    """Two triangles of a horizontal rectangle."""
    a, b, c, d = (x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)
    return np.array([[a, b, c], [a, c, d]], float)


def lamp_box(w=16, h=12, occluder=True, floor=True, sigma_s=0.5, sigma_a=0.1):
    """A fog box [-1, 1]^2 x [0, 2] with a square area light near its top
    shining down and (optionally) an opaque plate under one half of it, which
    casts a shadow shaft; a floor plate inside the box."""
    surf = []
    if occluder:
        surf.append(plate(0.0, 0.8, -0.4, 0.4, 1.2))
    if floor:
        surf.append(plate(-1.2, 1.2, -1.2, 1.2, 0.05))
    tris = np.concatenate(surf) if surf else np.zeros((0, 3, 3))
    light = AreaLight(position=(0, 0, 1.9), u_axis=(0.6, 0, 0), v_axis=(0, 0.6, 0),
                      normal=(0, 0, -1), radiance=(6.0, 6.0, 6.0), name="Lamp")
    return Scene(camera=Camera.look_at((0, -4.5, 1.0), (0, 0, 1.0), fov_deg=40, aspect=w / h),
                 width=w, height=h, surface_vertices=tris,
                 surface_material=np.zeros(len(tris), int), material_albedo=[[0.5, 0.5, 0.5]],
                 material_emission=[[0, 0, 0]], boundary_vertices=box_triangles((-1, -1, 0), (1, 1, 2)),
                 medium=Medium([sigma_s] * 3, [sigma_a] * 3), lights=[light], name="lamp_box")


def medium_points(scene, n, seed=0):
    """Random points inside the lamp box's fog (away from its walls)."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.9, 0.9, n), rng.uniform(-0.9, 0.9, n), rng.uniform(0.1, 1.85, n)]


def make_records(pos, L, grad=None, radii=None):
    n = len(pos)
    return Records(position=np.asarray(pos, float), L=np.asarray(L, float),
                   grad=np.zeros((n, 3, 3)) if grad is None else grad,
                   hess=np.zeros((n, 3, 3, 3)), axes=np.broadcast_to(np.eye(3), (n, 3, 3)),
                   radii=np.asarray(radii, float))


# --------------------------------------------------------------------------- pieces

def test_thinning_keeps_one_point_per_cell_nearest_its_centre():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 3, (4000, 3))
    h = np.where(rng.random(4000) < 0.5, 1.0, 0.25)
    origin = np.zeros(3)
    rep, group = thin(pts, h, origin)
    cell = np.floor(pts / h[:, None]).astype(int)
    key = [tuple(k) for k in np.c_[h, cell]]
    # groups are exactly the (size, cell) classes
    by_key = {}
    for i, k in enumerate(key):
        by_key.setdefault(k, set()).add(group[i])
    assert all(len(g) == 1 for g in by_key.values())
    assert len(rep) == len(by_key) == group.max() + 1
    # each representative belongs to its group and is the nearest to the centre
    d2 = (((pts / h[:, None]) - cell - 0.5) ** 2).sum(1)
    for g in rng.choice(len(rep), 50, replace=False):
        members = np.nonzero(group == g)[0]
        assert group[rep[g]] == g
        assert d2[rep[g]] == d2[members].min()
    # deterministic, and independent of the order the points come in
    perm = rng.permutation(len(pts))
    rep2, _ = thin(pts[perm], h[perm], origin)
    assert sorted(perm[rep2].tolist()) == sorted(rep.tolist())


def test_metric_floor_raises_dim_luminance_only():
    L = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.01, 0.0, 0.02]])
    out = metric_L(L, 0.5)
    np.testing.assert_allclose(out @ LUMA, np.maximum(L @ LUMA, 0.5))
    np.testing.assert_array_equal(out[1], L[1])
    # the same amount is added to every channel
    d = out - L
    np.testing.assert_allclose(d[:, 0], d[:, 2])


def test_resolved_settings_normalise_eps_and_derive_radii():
    sc = lamp_box()
    diag = scene_diagonal(sc)
    p = resolve_params(sc, RenderSettings(method="cache2-aniso", eps_single=0.5,
                                          eps_multiple=2.0), sc.width, sc.height)
    assert p.anisotropic and p.metric == "second-order"
    np.testing.assert_allclose(p.eps["single"], 0.5 * (EPS_LENGTH * diag) ** 3)
    np.testing.assert_allclose(p.eps["multiple"], 2.0 * (EPS_LENGTH * diag) ** 3)
    np.testing.assert_allclose(p.r_max, 0.1 * diag)
    np.testing.assert_allclose(p.r_min, max(diag / 2000, pixel_footprint(sc, sc.width)))
    assert p.r_min <= p.r_check["single"] <= p.r_max and p.r_cap["single"] <= p.r_max
    # cache1: the tolerance as given, spheres
    q = resolve_params(sc, RenderSettings(method="cache1", eps_single=0.25), 16, 12)
    assert q.eps["single"] == 0.25 and not q.anisotropic and q.metric == "first-order"
    # a finer image has a smaller pixel footprint
    assert resolve_params(sc, RenderSettings(method="cache2-iso"), 160, 120).r_min < p.r_min
    # explicit radii win; contradicting ones are refused with the setting named
    r = resolve_params(sc, RenderSettings(method="cache2-iso", radius_min=0.01, radius_max=0.3), 16, 12)
    assert (r.r_min, r.r_max) == (0.01, 0.3)
    with pytest.raises(SceneError, match="Min Radius"):
        resolve_params(sc, RenderSettings(method="cache2-iso", radius_min=0.5, radius_max=0.3), 16, 12)
    with pytest.raises(SceneError, match="radius min"):
        RenderSettings(method="cache1", radius_min=0.5, radius_max=0.3).validate()
    with pytest.raises(SceneError, match="eps single"):
        RenderSettings(method="cache1", eps_single=0.0).validate()


def test_overlap_pairs_are_the_brute_force_pairs():
    """Every pair with a new record whose bounding spheres overlap, once, for
    radii over three orders of magnitude."""
    rng = np.random.default_rng(4)
    n, first_new = 1500, 1200
    R = np.exp(rng.uniform(np.log(0.002), np.log(0.5), n))
    radii = np.sort(np.c_[R, R * rng.uniform(0.3, 1, n), R * rng.uniform(0.3, 1, n)], axis=1)
    rec = make_records(rng.uniform(0, 2, (n, 3)), np.ones((n, 3)), radii=radii)
    i, j = overlap_pairs(rec, first_new)
    got = set(zip(i.tolist(), j.tolist()))
    d = np.linalg.norm(rec.position[:, None] - rec.position[None], axis=-1)
    Rm = radii[:, 2]
    a, b = np.nonzero((d < Rm[:, None] + Rm[None]) & (np.arange(n)[:, None] > np.arange(n)[None]))
    want = {(x, y) for x, y in zip(a.tolist(), b.tolist()) if x >= first_new}
    assert got == want and len(want) > 100
    # only pairs with a flagged record
    flag = rng.random(n) < 0.2
    i, j = overlap_pairs(rec, first_new, involve=flag)
    assert set(zip(i.tolist(), j.tolist())) == {(x, y) for x, y in want if flag[x] or flag[y]}


def test_dark_record_shrinks_where_a_lit_neighbour_disagrees():
    """A dark record (L = 0) with a large region holding a lit record's
    centre shrinks until that centre is on its boundary; a lit record holding
    a dark centre shrinks too; two lit records that disagree are left to the
    metric; records that agree are left alone."""
    floor = 0.05
    old = make_records([[0, 0, 0]], [[0, 0, 0]], radii=[[1.0] * 3])             # dark, big
    new = make_records([[0.5, 0, 0], [5, 0, 0], [5.3, 0, 0], [9, 0, 0], [9.2, 0, 0]],
                       [[1, 1, 1], [1, 1, 1], [3, 3, 3], [1, 1, 1], [1.1, 1.1, 1.1]],
                       radii=[[0.2] * 3, [1.0] * 3, [1.0] * 3, [1.0] * 3, [1.0] * 3])
    s_old, s_new = consistency_scales(old, new, 0.5, floor, r_min=1e-3)
    np.testing.assert_allclose(s_old, [0.5], rtol=1e-5)        # lit centre now on its boundary
    np.testing.assert_allclose(s_new, 1.0)                     # lit-lit (5, 5.3) and agreeing pairs
    # a lit record whose region holds a dark record's centre shrinks
    lit = make_records([[0, 0, 0]], [[1, 1, 1]], radii=[[1.0] * 3])
    dark = make_records([[0.4, 0, 0]], [[0, 0, 0]], radii=[[0.1] * 3])
    s_l, s_d = consistency_scales(lit, dark, 0.5, floor, r_min=1e-3)
    np.testing.assert_allclose(s_l, [0.4], rtol=1e-5)
    np.testing.assert_allclose(s_d, [1.0])
    # neither centre inside the other's region: both shrink to exclude the test point
    a = make_records([[0, 0, 0]], [[0, 0, 0]], radii=[[0.6] * 3])
    b = make_records([[1.0, 0, 0]], [[2, 2, 2]], radii=[[0.6] * 3])
    s_a, s_b = consistency_scales(a, b, 0.5, floor, r_min=1e-3)
    np.testing.assert_allclose(s_a, [0.5 / 0.6], rtol=1e-5)
    np.testing.assert_allclose(s_b, [0.5 / 0.6], rtol=1e-5)
    # the shortest axis never goes below the given minimum
    s_old, _ = consistency_scales(old, new, 0.5, floor, r_min=0.8)
    np.testing.assert_allclose(s_old, [0.8])


def test_neighbour_check_judges_the_extrapolation_a_lookup_returns():
    """The check compares what the render will see: a dim record (below the
    floor, so checked) whose steep gradient would reach its lit neighbour's
    value unclamped (0.9 + 3.1 = 4) but which a lookup clamps to 2 L = 1.8
    disagrees with that neighbour (L = 4) and shrinks; with a neighbour of
    L = 2.5 both views agree and nothing shrinks."""
    from volcache.core.interpolation import RadianceCache
    floor, tau = 1.0, 0.5
    g = np.zeros((1, 3, 3))
    g[0, :, 0] = 3.1 / 0.5
    dim = make_records([[0, 0, 0]], [[0.9] * 3], grad=g, radii=[[1.0] * 3])
    seen = float(RadianceCache(dim).lookup([[0.5, 0, 0]])[0][0] @ LUMA)
    np.testing.assert_allclose(seen, 1.8)
    for lit_L in (4.0, 2.5):
        lit = make_records([[0.5, 0, 0]], [[lit_L] * 3], radii=[[0.1] * 3])
        s_dim, s_lit = consistency_scales(dim, lit, tau, floor, r_min=1e-3)
        disagree = abs(seen - lit_L) > tau * max(seen, lit_L)
        np.testing.assert_allclose(s_dim, [0.5 if disagree else 1.0], rtol=1e-5)
        np.testing.assert_allclose(s_lit, [1.0])


def test_stored_gradients_do_not_extrapolate_past_the_fields_peak():
    """Records of a concave field L = 1 - k |x - c|^2 / 2 (a bright core, as
    multiple scattering in the middle of a medium) with exact derivatives:
    the second-order regions grow past the peak c, where the first-order
    term would keep rising; the stored gradient's largest first-order change
    over the region (brute force over its boundary) stays within the field's
    own rise L(c) - L(x_i). A convex field keeps its gradients."""
    from volcache.core.estimator import CacheEstimate
    from volcache.core.placement import CacheParams, make_records
    rng = np.random.default_rng(2)
    n, k, c = 40, 0.02, np.array([0.3, -0.2, 0.5])
    x = c + rng.normal(size=(n, 3))
    params = CacheParams(method="cache2-aniso", metric="second-order", anisotropic=True,
                         eps_user={"multiple": 1.0}, eps={"multiple": 1.0}, r_min=1e-3,
                         r_max=5.0, r_cap={"multiple": 5.0})
    v = rng.normal(size=(3000, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    for sign in (-1.0, 1.0):
        L = 1.0 + sign * 0.5 * k * ((x - c) ** 2).sum(axis=1)
        g = sign * k * (x - c)
        est = CacheEstimate(np.repeat(L[:, None], 3, 1), np.repeat(g[:, None], 3, 1),
                            np.broadcast_to(sign * k * np.eye(3), (n, 3, 3, 3)).copy(),
                            np.zeros((n, 3, 3)))
        rec, ok = make_records(params, x, est, 0.0, "multiple")
        assert ok.all()
        if sign > 0:
            np.testing.assert_array_equal(rec.grad, est.grad)
            continue
        d = np.einsum("nij,nj,mj->nmi", rec.axes, rec.radii, v)
        first = np.einsum("nmi,ni->nm", d, rec.grad[:, 0]).max(axis=1)
        rise = 1.0 - L
        reach = np.linalg.norm(g, axis=1) * rec.radii[:, 2]   # unscaled gradient's reach (lower bound)
        assert (reach > 1.5 * rise).sum() > n // 2            # regions do reach past the peak
        assert (first <= rise * (1 + 1e-9)).all()
        np.testing.assert_allclose(rec.grad[:, 0] / np.linalg.norm(rec.grad[:, 0], axis=1)[:, None],
                                   g / np.linalg.norm(g, axis=1)[:, None], atol=1e-12)


def test_regions_do_not_cross_a_light():
    sc = lamp_box()
    # under the lamp's centre, above it, and far to the side
    rec = make_records([[0, 0, 1.6], [0, 0, 1.95], [0.9, 0.9, 0.3]], np.ones((3, 3)),
                       radii=[[0.2, 0.5, 0.8]] * 3)
    d = light_distances(sc, rec.position)
    np.testing.assert_allclose(d[:2], [0.3, 0.05], atol=1e-12)
    n = clip_at_lights(sc, rec, 0.05)
    assert n == 2
    # the longest axis ends at the light, but the shortest not below r_min
    np.testing.assert_allclose(rec.radii[0], np.array([0.2, 0.5, 0.8]) * 0.3 / 0.8)
    np.testing.assert_allclose(rec.radii[1], [0.05, 0.125, 0.2])
    np.testing.assert_allclose(rec.radii[2], [0.2, 0.5, 0.8])


def test_light_clip_keeps_regions_a_fraction_of_their_distance_from_a_light():
    """fraction < 1: the longest axis ends at that fraction of the distance
    to the light (a convex fall-off is not extrapolated across the whole
    distance), still no shorter axis below the floor, and far records alone."""
    sc = lamp_box()
    pos = [[0, 0, 1.6], [0, 0, 1.95], [0, 0, 1.0], [0.9, 0.9, 0.3]]
    radii = [[0.2, 0.5, 0.8]] * 4
    d = light_distances(sc, np.array(pos, float))
    np.testing.assert_allclose(d[:3], [0.3, 0.05, 0.9], atol=1e-12)
    full = make_records(pos, np.ones((4, 3)), radii=radii)
    half = make_records(pos, np.ones((4, 3)), radii=radii)
    assert clip_at_lights(sc, full, 0.01) == 2
    assert clip_at_lights(sc, half, 0.01, fraction=0.5) == 3
    axes = np.array([0.2, 0.5, 0.8])
    np.testing.assert_allclose(full.radii[0], axes * 0.3 / 0.8)
    np.testing.assert_allclose(half.radii[0], axes * 0.15 / 0.8)
    np.testing.assert_allclose(full.radii[1], axes * 0.05 / 0.8)
    np.testing.assert_allclose(half.radii[1], axes * 0.01 / 0.2)    # the shortest axis' floor
    np.testing.assert_allclose(full.radii[2], axes)
    np.testing.assert_allclose(half.radii[2], axes * 0.45 / 0.8)
    np.testing.assert_allclose(half.radii[3], axes)
    assert 0.5 * d[3] > 0.8


def test_light_distances_within_a_bound_are_the_distances():
    """`within` skips the points far from every light (a bounding-sphere
    test), and gives the others their exact distances: the near-light test
    of millions of march points must be cheap, not different."""
    sc = lamp_box()
    rng = np.random.default_rng(4)
    x = np.c_[rng.uniform(-1, 1, (20000, 2)), rng.uniform(0, 2, 20000)]
    full = light_distances(sc, x)
    for within in (0.05, 0.3, 1.0):
        d = light_distances(sc, x, within=within)
        close = full < within
        assert close.sum() > 50
        np.testing.assert_array_equal(d[close], full[close])
        assert (d[~close] >= within).all()
        np.testing.assert_array_equal(near_lights(sc, x, within), close)
    assert not near_lights(sc, x, 0.0).any()


# --------------------------------------------------------------------------- placement

def placer_for(scene, method="cache2-aniso", seed=0, directions=64, **kw):
    settings = RenderSettings(method=method, directions=directions, record_steps=6, **kw)
    params = resolve_params(scene, settings, scene.width, scene.height)
    caster, geom = _geometry(scene, 0)
    return Placer(scene, params, caster, geom, seed=seed)


def test_cover_places_records_until_every_point_is_covered():
    sc = lamp_box()
    x = medium_points(sc, 3000)
    pl = placer_for(sc)
    added = pl.cover(x)
    assert added["single"] > 0 and added["multiple"] > 0
    # the single cache covers all but the shell about the lamp (the default's)
    near = near_lights(sc, x, pl.params.near_light)
    assert pl.params.shell > 0 and 0 < near.sum() < 0.2 * len(x)
    for k in CACHES:
        assert len(pl.rec[k]) == added[k]
        y = x[~near] if k == "single" else x
        assert (pl.cache(k).coverage(y) > 0).all(), k
        r = pl.rec[k]
        # below r_min only where clipped at the lamp (single scattering)
        floor = pl.params.r_min / (LIGHT_CLIP_FLOOR if k == "single" else 1.0)
        assert np.isfinite(r.L).all() and (r.radii >= floor * (1 - 1e-9)).all()
        assert (r.radii <= pl.params.r_max * (1 + 1e-9)).all()
    # far fewer records than points: the thinning spreads them out
    assert len(pl.rec["multiple"]) < len(x) / 4
    # covering the same points again places nothing
    assert pl.cover(x) == {"single": 0, "multiple": 0}
    # deterministic for a seed (another placer, the same arrays), not across seeds
    pl2 = placer_for(sc)
    pl2.cover(x)
    for k in CACHES:
        for f in ("position", "L", "grad", "hess", "axes", "radii"):
            np.testing.assert_array_equal(getattr(pl.rec[k], f), getattr(pl2.rec[k], f))
    pl3 = placer_for(sc, seed=5)
    pl3.cover(x)
    assert not np.array_equal(pl3.rec["single"].L, pl.rec["single"].L)


def test_no_single_records_next_to_a_light():
    """near_light: the points that close to the lamp are left to the
    renderer's NEE (`near_lights`): no single record is placed there, every
    other point is covered, the multiple cache covers all, and the shell's
    points cost no records (fewer than without it)."""
    sc = lamp_box()
    x = medium_points(sc, 3000)
    # a layer through the lamp (its square is [-0.3, 0.3]^2 at z = 1.9)
    x[:300] = np.c_[np.random.default_rng(3).uniform(-0.25, 0.25, (300, 2)),
                    np.linspace(1.86, 1.94, 300)]
    off = placer_for(sc, near_light=0.0)
    off.cover(x)
    pl = placer_for(sc, near_light=0.05)
    assert pl.params.near_light == (0.05,) and pl.params.shell == 0.05
    pl.cover(x)
    near = near_lights(sc, x, 0.05)
    assert 250 < near.sum() < 600 and pl.stats.near_light_points == near.sum()
    assert (light_distances(sc, pl.rec["single"].position) >= 0.05).all()
    assert (pl.cache("single").coverage(x[~near]) > 0).all()
    assert (pl.cache("multiple").coverage(x) > 0).all()
    assert len(pl.rec["single"]) < len(off.rec["single"])


def test_light_clip_keeps_the_glow_under_a_lamp_as_bright_as_its_light():
    """Under an area lamp the single scattering falls off convexly, and the
    records just outside the near-light shell, clipped at their full
    distance to the lamp, extrapolate it too dark (0.75 of what the lamp's
    own light samples give, on these points); regions held to half that
    distance (light_clip 0.5) come within a few percent of it (0.96), with
    8x the records. The outline fill (docs/cache.md §13) does as well
    (0.96) with the regions unclipped and about the records of neither:
    the proxy's gradients there were too flat, and the regions too large."""
    from volcache.core.nee import single_scattering
    sc = lamp_box(occluder=False)
    rng = np.random.default_rng(7)
    # the fog under the lamp (its square [-0.3, 0.3]^2 at z = 1.9, facing down)
    x = np.c_[rng.uniform(-0.35, 0.35, (4000, 2)), rng.uniform(1.3, 1.84, 4000)]
    looked, count = {}, {}
    for name, clip, fill in (("unclipped", 1.0, False), ("clip", 0.5, False),
                             ("fill", 1.0, True)):
        pl = placer_for(sc, near_light=0.05, light_clip=clip, outline_fill=fill)
        pl.cover(x)
        d = light_distances(sc, pl.rec["single"].position)
        assert (pl.rec["single"].radii[:, 2] <= np.maximum(clip * d, pl.params.r_min
                                                           / LIGHT_CLIP_FLOOR) * (1 + 1e-9)).all()
        looked[name] = pl.cache("single").lookup(x)[0] @ LUMA
        count[name] = len(pl.rec["single"])
    outside = ~near_lights(sc, x, 0.05)
    truth, _ = single_scattering(pl.est_single.lights, pl.est_single.caster, pl.geom,
                                 x[outside], np.random.default_rng(1), 512)
    truth = truth @ LUMA
    ratio = {k: float(v[outside].sum() / truth.sum()) for k, v in looked.items()}
    bias = abs(ratio["unclipped"] - 1.0)
    assert ratio["unclipped"] < 0.97          # the bias this guards against is there
    for k in ("clip", "fill"):
        assert abs(ratio[k] - 1.0) < 0.5 * bias and ratio[k] > 0.93, (k, ratio)
    assert count["fill"] < 0.3 * count["clip"], count


def test_cache1_skips_the_proxy_and_places_the_same_records():
    """cache1 sizes and extrapolates with the Jarosz gradient only: its
    estimators skip the occlusion-aware proxy (so a timed comparison does not
    charge the baseline for cache2's Hessians), and its records are those an
    estimator with the proxy gives, bit for bit. cache2 keeps the proxy."""
    from volcache.core.estimator import EstimatorSettings, RecordEstimator
    sc = lamp_box()
    x = medium_points(sc, 1500)
    lean = placer_for(sc, method="cache1")
    assert not lean.est_full.settings.proxy and not lean.est_single.settings.proxy
    assert placer_for(sc).est_full.settings.proxy
    p = lean.params
    common = dict(directions=p.directions, steps=p.steps, light_samples=p.light_samples)
    caster = lean.est_full.caster
    ests = tuple(RecordEstimator(sc, EstimatorSettings(multiple=m, **common), caster=caster,
                                 geom=lean.geom) for m in (True, False))
    full = Placer(sc, p, lean.est_full.caster, lean.geom, seed=0, estimators=ests)
    lean.cover(x)
    full.cover(x)
    for k in CACHES:
        a, b = lean.rec[k], full.rec[k]
        assert len(a) > 0
        for name in ("position", "L", "grad", "axes", "radii"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), (k, name)


def test_loaded_records_are_reused():
    sc = lamp_box()
    x = medium_points(sc, 800)
    pl = placer_for(sc)
    pl.cover(x)
    pl2 = Placer(sc, pl.params, pl.est_full.caster, pl.geom, seed=1, loaded=pl.records(),
                 estimators=(pl.est_full, pl.est_single))
    assert pl2.n_loaded == {k: len(pl.rec[k]) for k in CACHES}
    assert pl2.cover(x) == {"single": 0, "multiple": 0}
    more = medium_points(sc, 800, seed=3)
    assert sum(pl2.cover(more).values()) < sum(len(pl.rec[k]) for k in CACHES)


def test_regions_shrink_at_a_shadow_edge_and_grow_in_smooth_fog():
    """Lamp box with and without the occluder plate: with it, single-
    scattering records near the shadow shaft's boundary (the plane x = 0 under
    the plate's edge) are smaller than the records far from it, and smaller
    than the records at the same places without the occluder."""
    x = medium_points(lamp_box(), 4000, seed=2)
    x = x[x[:, 2] < 1.1]                       # below the plate
    radii = {}
    for occ in (True, False):
        sc = lamp_box(occluder=occ, floor=False)
        pl = placer_for(sc, directions=256, eps_single=0.02)
        pl.active = ["single"]
        pl.cover(x)
        radii[occ] = pl.rec["single"]
    r = radii[True]
    near = np.abs(r.position[:, 0]) < 0.15
    far = r.position[:, 0] < -0.5
    assert near.sum() > 5 and far.sum() > 5
    g = lambda rec, m: np.exp(np.log(rec.radii[m, 0]).mean())   # geometric mean, shortest axis
    assert g(r, near) < 0.7 * g(r, far), (g(r, near), g(r, far))
    r0 = radii[False]
    near0 = np.abs(r0.position[:, 0]) < 0.15
    assert g(r, near) < 0.7 * g(r0, near0), (g(r, near), g(r0, near0))
    # and the shadow costs records: more with the occluder than without
    assert len(r) > len(r0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["statues", "patio"])
def test_sample_scene_shafts_cost_records(name, bpy_empty):
    """A sample scene with its occluders (statues, the patio's roof and
    slats) against the same scene without them, records placed for the same
    march points (20x15 pixels, 1 spp): the light shafts' edges need more
    single-scattering records, and more of them at the neighbour check's
    smallest radius. (That fog_box's smooth fog would get larger regions than
    statues' does not hold: its lamp is close to the fog, so its field curves
    more than statues' far field; and at affordable direction counts the
    occlusion-aware proxy hardly sees statues' key light, which spans less
    than one grid cell at 256 directions, or the patio's small sun.)"""
    import dataclasses
    from volcache.core.integrators.cached import _Marcher
    from volcache.volcache_addon.blend_io import load_blend
    full = load_blend(str(SAMPLES / f"{name}.blend"))
    W, H = 20, 15
    settings = RenderSettings(method="cache2-aniso", spp=1, directions=256,
                              resolution_scale=W / full.width)
    caster, geom = _geometry(full, 0)
    # march points every diag / 128 (not the renderer's default step, which
    # may change): enough points in the shafts at 20x15 pixels
    x = _Marcher(full, settings, caster, geom, W, H, scene_diagonal(full) / 128).batch(
        0, 0, 0, W * H, 1).x
    stats = {}
    for occ in (True, False):
        sc = full if occ else dataclasses.replace(
            full, surface_vertices=np.zeros((0, 3, 3)), surface_material=np.zeros(0, int))
        params = resolve_params(sc, settings, W, H)
        caster, geom = _geometry(sc, 0)
        pl = Placer(sc, params, caster, geom)
        pl.active = ["single"]
        pl.cover(x)
        # all but the points next to a lamp (`near_lights`: the renderer's NEE)
        far = ~near_lights(sc, x, params.near_light)
        assert (pl.cache("single").coverage(x[far]) > 0).all()
        r = pl.rec["single"]
        stats[occ] = (len(r), float(np.mean(r.radii[:, 0] <= params.r_check["single"] * 1.001)))
    print(name, stats)
    assert stats[True][0] > 1.3 * stats[False][0], stats
    assert stats[True][1] > stats[False][1], stats


@pytest.mark.parametrize("method", ["cache2-aniso", "cache1"])
def test_multiple_gradient_scales_the_multiple_caches_stored_gradients(method):
    """multiple_gradient f: the multiple cache's records store f times the
    gradient they would have (after the peak cap), with the same values and
    regions (sized from the full estimate); the single cache is untouched.
    Every method's, so the comparison with cache1 stays fair."""
    from volcache.core.estimator import CacheEstimate
    from volcache.core.placement import make_records as place_records_of
    sc = lamp_box()
    rng = np.random.default_rng(4)
    n = 12
    est = CacheEstimate(L=rng.uniform(0.1, 1, (n, 3)), grad=rng.normal(0, 0.3, (n, 3, 3)),
                        hess=rng.normal(0, 0.5, (n, 3, 3, 3)),
                        baseline_grad=rng.normal(0, 0.3, (n, 3, 3)))
    est.hess = 0.5 * (est.hess + np.swapaxes(est.hess, -1, -2))
    pos = medium_points(sc, n, seed=4)
    full = resolve_params(sc, RenderSettings(method=method, multiple_gradient=1.0), 16, 12)
    half = resolve_params(sc, RenderSettings(method=method, multiple_gradient=0.5), 16, 12)
    assert (full.multiple_gradient, half.multiple_gradient) == (1.0, 0.5)
    for which, f in (("multiple", 0.5), ("single", 1.0)):
        a, _ = place_records_of(full, pos, est, 0.0, which)
        b, _ = place_records_of(half, pos, est, 0.0, which)
        np.testing.assert_array_equal(a.L, b.L)
        np.testing.assert_array_equal(a.radii, b.radii)
        np.testing.assert_allclose(b.grad, f * a.grad, rtol=1e-15, atol=0)
        assert np.abs(a.grad).max() > 0
    with pytest.raises(SceneError, match=r"multiple gradient must be in \[0, 1\]"):
        RenderSettings(method=method, multiple_gradient=1.5).validate()
