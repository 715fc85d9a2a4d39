"""The reference path tracer (core/integrators/path_tracer.py) against answers
known in closed form: furnaces (a closed emitting Lambertian sphere, a
scattering-only medium under a uniform sky), single scattering from a point
light in a thin medium (numerical integral), Cycles' bounce counting; and its
contract: determinism, cancel, layers, time budget, resolution scale."""

import numpy as np
import pytest

from volcache.core.errors import Cancelled
from volcache.core.render import LAYERS, RenderSettings, render
from volcache.core.scene import AreaLight, Bounces, Camera, Medium, PointLight, Scene


def icosphere(radius=1.0, subdiv=2):
    """Closed triangulated sphere, outward winding."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    tris = v[np.array(f)]
    tris /= np.linalg.norm(tris, axis=2, keepdims=True)
    for _ in range(subdiv):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = [(x + y) / np.linalg.norm(x + y, axis=1, keepdims=True)
                      for x, y in ((a, b), (b, c), (c, a))]
        tris = np.concatenate([np.stack(q, 1) for q in
                               ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    return tris * radius


def furnace_scene(albedo, bounces, w=16, h=12):
    tris = icosphere(1.0, 2)
    return Scene(camera=Camera.look_at((0, 0, 0), (1, 0.2, 0.1), fov_deg=70, aspect=w / h),
                 width=w, height=h, surface_vertices=tris,
                 surface_material=np.zeros(len(tris), int),
                 material_albedo=[albedo], material_emission=[[1.0, 2.0, 0.5]], bounces=bounces)


# --------------------------------------------------------------------------- furnaces

@pytest.mark.parametrize("bounces, terms", [
    (Bounces(total=0, diffuse=100, volume=0), 2),     # emission + direct light only
    (Bounces(total=2, diffuse=100, volume=0), 4),
    (Bounces(total=10, diffuse=1, volume=0), 3),      # the diffuse limit binds
    (Bounces(total=64, diffuse=64, volume=0), 66),    # Russian roulette on the way
])
def test_closed_emitting_sphere_counts_bounces_like_cycles(bounces, terms):
    """Inside a closed sphere of emission E and albedo a every pixel sees
    E (1 + a + ... + a^(n+1)) with n the bounces allowed (Cycles: with limit
    n, n + 1 scatter events do NEE and the last continuation still finds
    emission)."""
    a = np.array([0.5, 0.3, 0.8])
    sc = furnace_scene(a, bounces)
    img = render(sc, RenderSettings(spp=64, seed=3)).combined[..., :3]
    E = np.array([1.0, 2.0, 0.5])
    expected = E * sum(a ** k for k in range(terms))
    # long paths (Russian roulette) are noisier
    np.testing.assert_allclose(img.mean(axis=(0, 1)), expected, rtol=0.01 if terms < 10 else 0.02)
    # one term more or fewer is far outside the tolerance (in some channel)
    assert np.any(E * a ** terms > 0.03 * expected) or terms > 10
    np.testing.assert_allclose(img, np.broadcast_to(expected, img.shape),
                               rtol=0.15 if terms < 10 else 0.4)


def medium_furnace(sigma_s, volume_bounces, sigma_a=(0, 0, 0), w=16, h=12):
    return Scene(camera=Camera.look_at((0, -3.0, 0.3), (0, 0, 0), fov_deg=45, aspect=w / h),
                 width=w, height=h, boundary_vertices=icosphere(1.0, 2),
                 medium=Medium(sigma_s, sigma_a, fills_world=False),
                 background=(1.0, 0.5, 0.25), bounces=Bounces(512, 0, volume_bounces))


def test_scattering_medium_under_uniform_sky_is_invisible():
    """A non-absorbing medium in uniform radiance leaves it unchanged, in
    every channel (different sigma_s per channel tests the spectral MIS)."""
    res = render(medium_furnace((0.5, 1.0, 2.0), 512), RenderSettings(spp=64, seed=1))
    img = res.combined[..., :3]
    bg = np.array([1.0, 0.5, 0.25])
    np.testing.assert_allclose(img.mean(axis=(0, 1)), bg, rtol=0.015)
    blocks = img.reshape(3, 4, 4, 4, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(blocks, np.broadcast_to(bg, blocks.shape), rtol=0.08)
    # light through the sphere is mostly scattered light, in the volume layers
    c = res.layers["VolumeMultiple"][6, 8] + res.layers["VolumeSingle"][6, 8]
    assert np.all(c > 0.5 * bg)


def test_volume_bounce_limit_zero_is_single_scattering():
    """Cycles' default volume_bounces = 0: one scatter with NEE, nothing more.
    The sphere then looks darker than the sky, and VolumeMultiple is empty."""
    res = render(medium_furnace((0.5, 1.0, 2.0), 0), RenderSettings(spp=16, seed=1))
    assert not res.layers["VolumeMultiple"].any()
    centre = res.combined[5:7, 7:9, :3].mean(axis=(0, 1))
    assert np.all(centre < 0.9 * np.array([1.0, 0.5, 0.25]))


# --------------------------------------------------------------------------- single scattering

def single_scatter_reference(cam, w, h, sigma_s, sigma_t, c, intensity, sub=3):
    """Pixel averages (h, w, 3) of int_0^inf T(t) sigma_s/(4 pi) I T(r)/r^2 dt
    along camera rays in an infinite medium (substitution t = D + H tan th)."""
    ii, jj = np.meshgrid((np.arange(sub) + 0.5) / sub, (np.arange(sub) + 0.5) / sub)
    px, py = np.meshgrid(np.arange(w), np.arange(h))
    u = ((px[..., None] + ii.ravel()) / w).ravel()
    v = ((py[..., None] + jj.ravel()) / h).ravel()
    o, d, _ = cam.rays(u, v)
    D = (c - o) @ np.eye(3)
    D = np.einsum("ij,ij->i", c - o, d)
    H = np.linalg.norm(c - o - d * D[:, None], axis=1)
    x, wq = np.polynomial.legendre.leggauss(400)
    th0 = np.arctan(-D / H)
    th = th0[:, None] + (x[None, :] + 1) / 2 * (np.pi / 2 - th0)[:, None]
    jac = (np.pi / 2 - th0)[:, None] / 2 * wq[None, :]
    t = D[:, None] + H[:, None] * np.tan(th)
    r = H[:, None] / np.cos(th)
    out = np.empty((len(u), 3))
    for k in range(3):
        g = np.exp(-sigma_t[k] * (t + r)) / H[:, None]
        out[:, k] = (g * jac).sum(axis=1) * sigma_s[k] / (4 * np.pi) * intensity[k]
    return out.reshape(h, w, sub * sub, 3).mean(axis=2)


def test_single_scattering_from_point_light_matches_integral():
    w, h = 16, 12
    cam = Camera.look_at((0, 0, 0), (0, 1, 0), fov_deg=40, aspect=w / h)
    sigma_s, sigma_a = np.array([0.05, 0.1, 0.2]), np.array([0.02, 0.0, 0.05])
    c, I = np.array([0.8, 1.5, 0.3]), np.array([10.0, 10.0, 10.0])
    sc = Scene(camera=cam, width=w, height=h, medium=Medium(sigma_s, sigma_a, fills_world=True),
               lights=[PointLight(c, I)], bounces=Bounces(8, 8, 0))
    res = render(sc, RenderSettings(spp=256, seed=2))
    ref = single_scatter_reference(cam, w, h, sigma_s, sigma_s + sigma_a, c, I)
    img = res.combined[..., :3]
    np.testing.assert_allclose(img.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=0.01)
    blk = lambda x: x.reshape(3, 4, 4, 4, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(blk(img), blk(ref), rtol=0.03)
    # all of it is single scattering
    np.testing.assert_allclose(res.layers["VolumeSingle"], img, rtol=1e-6)
    assert not res.layers["Surface"].any() and not res.layers["VolumeMultiple"].any()
    # the phase function's 1 / (4 pi) is needed: missing it is 12x too bright
    assert np.abs(img.mean() - 4 * np.pi * ref.mean()) > 0.5 * ref.mean()


# --------------------------------------------------------------------------- contract

def room_scene(volume_bounces=2, w=24, h=16):
    floor = np.array([[[-3, -3, 0], [3, -3, 0], [3, 3, 0]], [[-3, -3, 0], [3, 3, 0], [-3, 3, 0]]], float)
    box = icosphere(0.5, 1) + np.array([0.3, 0.4, 0.5])
    tris = np.concatenate([floor, box])
    mat = np.r_[np.zeros(2, int), np.ones(len(box), int)]
    return Scene(camera=Camera.look_at((0, -5, 2.5), (0, 0, 0.4), fov_deg=45, aspect=w / h),
                 width=w, height=h, surface_vertices=tris, surface_material=mat,
                 material_albedo=[[0.8, 0.7, 0.6], [0.3, 0.6, 0.9]],
                 material_emission=[[0, 0, 0], [0, 0, 0]],
                 medium=Medium((0.1, 0.08, 0.05), (0.02, 0.02, 0.02), fills_world=True),
                 lights=[AreaLight((0, 0, 2.5), (1, 0, 0), (0, 0.8, 0), (0, 0, -1), (8, 8, 8)),
                         PointLight((-1.5, -1, 1.5), (3, 3, 3))],
                 bounces=Bounces(4, 4, volume_bounces))


def test_layers_sum_to_combined():
    res = render(room_scene(2), RenderSettings(spp=8, seed=4))
    comb = res.layers["Combined"]
    assert comb.shape == (16, 24, 4) and comb.dtype == np.float32
    np.testing.assert_array_equal(comb[..., 3], 1.0)
    total = sum(res.layers[name].astype(np.float64) for name in LAYERS)
    np.testing.assert_allclose(total, comb[..., :3], rtol=1e-5, atol=1e-7)
    for name in LAYERS:
        assert res.layers[name].shape == (16, 24, 3) and res.layers[name].max() > 0
    single = render(room_scene(0), RenderSettings(spp=4, seed=4))
    # with volume_bounces = 0 a path whose first vertex is a medium scatter ends there
    assert not single.layers["VolumeMultiple"].any()


def test_deterministic_for_a_seed_and_any_thread_count():
    sc = room_scene()
    a = render(sc, RenderSettings(spp=4, seed=7, threads=1, batch_pixels=37)).combined
    b = render(sc, RenderSettings(spp=4, seed=7, threads=2, batch_pixels=37)).combined
    c = render(sc, RenderSettings(spp=4, seed=8, threads=1)).combined
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0


def test_cancel_raises_cancelled_between_bounces():
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) >= 3

    fractions = []
    with pytest.raises(Cancelled):
        render(room_scene(), RenderSettings(spp=64, seed=1, batch_pixels=256),
               progress=lambda f, phase: fractions.append(f), cancel=cancel)
    assert len(calls) == 3
    assert max(fractions, default=0.0) < 0.1


def test_time_budget_averages_finished_passes():
    sc = furnace_scene(np.array([0.5, 0.5, 0.5]), Bounces(1, 100, 0), w=8, h=6)
    res = render(sc, RenderSettings(time_budget=0.3, seed=1))
    assert res.stats["spp"] >= 1 and res.stats["paths"] >= res.stats["spp"] * 48
    expected = np.array([1.0, 2.0, 0.5]) * 1.75
    np.testing.assert_allclose(res.combined[..., :3].mean(axis=(0, 1)), expected, rtol=0.03)


def test_budget_passes_leave_a_margin_for_their_own_spread():
    """A pass the time budget cuts short is discarded, so each planned pass
    must take at most 0.85 of what is left at the last pass's speed, and
    one is still planned while a sample fits in that share."""
    from volcache.core.integrators.path_tracer import PASS_SPP, _next_pass_spp
    s = RenderSettings(time_budget=10.0)
    assert _next_pass_spp(s, 0, 0.0, 0.0) == 1
    for elapsed in np.linspace(0.5, 9.99, 60):
        for spp_time in (0.01, 0.05, 0.2, 0.7):
            m = _next_pass_spp(s, 3, elapsed, spp_time)
            left = 10.0 - elapsed
            assert 0 <= m <= PASS_SPP and m * spp_time <= 0.85 * left + 1e-12, (elapsed, spp_time)
            assert (m >= 1) == (0.85 * left >= spp_time), (elapsed, spp_time, m)


def test_resolution_scale_progress_and_stats():
    sc = room_scene()
    seen = []
    res = render(sc, RenderSettings(spp=2, resolution_scale=0.5),
                 progress=lambda f, phase: seen.append((f, phase)))
    assert res.combined.shape == (8, 12, 4)
    fr = [f for f, _ in seen]
    assert fr[-1] == 1.0 and all(0 <= f <= 1 for f in fr) and fr == sorted(fr)
    assert {p for _, p in seen} == {"rendering"}
    st = res.stats
    assert st["spp"] == 2 and st["paths"] == 8 * 12 * 2
    assert st["rays"] >= st["paths"] and st["rays_per_second"] > 0 and st["time"] > 0


def test_first_vertex_strata_are_latin_hypercubes():
    """PixelStrata: in every dimension the samples of a pixel take each
    stratum once, in an order independent between dimensions and pixels,
    whichever batch a sample falls in."""
    from volcache.core.sampling import PixelStrata
    m, pixels = 16, 50
    pix, smp = np.repeat(np.arange(pixels), m), np.tile(np.arange(m), pixels)
    st = PixelStrata(pix, smp, m, seed=3, pass_index=1)
    rng = np.random.default_rng(0)
    idx = np.arange(len(pix))
    u, v = st.u1(rng, idx, 1), st.u1(rng, idx, 2)
    for x in (u, v):
        strata = np.sort((x * m).astype(int).reshape(pixels, m), axis=1)
        np.testing.assert_array_equal(strata, np.tile(np.arange(m), (pixels, 1)))
    assert np.mean((u * m).astype(int) == (v * m).astype(int)) < 0.2   # not the same order
    g = st.u2(rng, idx, 3)
    cells = np.sort(((g[:, 0] * 4).astype(int) + 4 * (g[:, 1] * 4).astype(int)).reshape(pixels, m), 1)
    np.testing.assert_array_equal(cells, np.tile(np.arange(m), (pixels, 1)))
    # a batch holding only part of the pixels' samples sees the same strata
    half = idx[::3]
    np.testing.assert_array_equal(st._rank(half, 1), st._rank(idx, 1)[::3])
    # S sub-samples per sample (the direct lights'): resampled(j * S + s)
    # over m * S strata gives each of a pixel's m * S strata once
    S = 4
    big = PixelStrata(pix, smp * S, m * S, seed=3, pass_index=1)
    u = np.concatenate([big.resampled(smp * S + s).u1(rng, idx, 1) for s in range(S)])
    strata = np.sort((u * m * S).astype(int).reshape(S, pixels, m).transpose(1, 0, 2)
                     .reshape(pixels, m * S), axis=1)
    np.testing.assert_array_equal(strata, np.tile(np.arange(m * S), (pixels, 1)))
