"""The cached renderer (core/integrators/cached.py) through `core.render.render`:
the record-free limit against the path tracer, one record's extrapolation
integrated exactly along the camera rays, the renderer's lookups (exact under
one record, continuous across a region's boundary), point lights computed
directly, save/load bit for bit (core and CLI), its contract (layers, stats,
records, cancel, settings it refuses), and convergence to Cycles as the error
thresholds shrink on two sample scenes."""

import os
import pathlib

import numpy as np
import pytest

from volcache.core.errors import Cancelled, SceneError
from volcache.core.interpolation import RadianceCache
from volcache.core.placement import CACHES
from volcache.core.records import Records, load_cache, save_cache
from volcache.core.render import LAYERS, RenderSettings, render
from volcache.core.scene import Camera, Medium, PointLight, Scene
from volcache.tests.conftest import compare, cycles_box, passes
from volcache.tests.test_placement import box_triangles, lamp_box

SAMPLES = pathlib.Path(__file__).resolve().parents[1] / "sample_blends"


def one_record(pos, L, grad, radius):
    return Records(position=np.asarray(pos, float)[None], L=np.asarray(L, float)[None],
                   grad=np.asarray(grad, float)[None], hess=np.zeros((1, 3, 3, 3)),
                   axes=np.eye(3)[None], radii=np.full((1, 3), float(radius)))


def fast(**kw):
    """Cheap cache settings for the tiny scenes."""
    base = dict(method="cache2-aniso", spp=2, directions=32, record_steps=6, seed=0)
    base.update(kw)
    return RenderSettings(**base)


def assert_means_match(res, pt, layers):
    """Each layer's image mean over the renders `res` matches the path
    tracer's renders `pt` (one per seed each) within 5%, and within 3x the
    seed-to-seed spread of both, which bounds the noise of the means."""
    for layer in layers:
        c = np.array([r.layers[layer][..., :3].mean() for r in res])
        p = np.array([r.layers[layer][..., :3].mean() for r in pt])
        noise = np.hypot(*np.abs(np.diff([c, p], axis=1)).ravel()) + 0.01 * p.mean()
        assert abs(c.mean() - p.mean()) < 3 * noise, (layer, c, p)
        assert abs(c.mean() / p.mean() - 1) < 0.05, (layer, c, p)


# --------------------------------------------------------------------------- limits

def test_record_free_setting_gives_the_path_tracers_answer():
    """radius_min = radius_max = 1e-4: every march point gets a single record
    of its own, and every point that looks the multiple cache up (every 4th
    step) a multiple one (no interpolation), so the cache renders the estimator's unbiased
    values along the rays, and surfaces are path traced: every layer matches
    the path tracer within noise (two seeds each, image means). Four tails
    per camera sample: with one, the Surface layer's fireflies scatter its
    mean by 15% from seed to seed, more than two seeds can bound."""
    sc = lamp_box()
    res = [render(sc, fast(spp=4, radius_min=1e-4, radius_max=1e-4, march_step=0.4, seed=s,
                           surface_paths=4))
           for s in (1, 2)]
    for r in res:
        st = r.stats
        assert st["records"]["single"] == st["march_points"]
        looked_up = st["render_lookups_per_cache"]["multiple"]
        assert st["records"]["multiple"] == looked_up < st["march_points"] / 3
    pt = [render(sc, RenderSettings(spp=256, seed=s)) for s in (1, 2)]
    assert_means_match(res, pt, ("VolumeSingle", "VolumeMultiple", "Surface", "Combined"))


@pytest.mark.parametrize("sun", [False, True])
def test_direct_single_scattering_gives_the_path_tracers_answer(sun):
    """single_scattering="direct": no single records; the light reaching the
    fog straight from the area light (and a sun with a disk, sampled by
    in-medium length) is estimated along the camera rays, and every layer
    matches the path tracer within noise (image means, two seeds each; the
    multiple cache record-free, as above, so that only the direct estimate
    is on trial)."""
    from volcache.core.scene import SunLight
    sc = lamp_box()
    if sun:
        sc.lights = sc.lights + [SunLight(direction=np.array([0.3, -0.4, 0.866]),
                                          irradiance=np.array([2.0, 1.5, 1.0]), angle=0.05,
                                          name="Sun")]
    res = [render(sc, fast(spp=4, radius_min=1e-4, radius_max=1e-4, march_step=0.4,
                           single_scattering="direct", direct_samples=4, seed=s))
           for s in (1, 2)]
    for r in res:
        assert r.stats["records"]["single"] == 0 and r.stats["records"]["multiple"] > 0
        assert r.stats["render_lookups_per_cache"]["single"] == 0
        assert (r.stats["single_scattering"], r.stats["direct_samples"]) == ("direct", 4)
    pt = [render(sc, RenderSettings(spp=256, seed=s)) for s in (1, 2)]
    assert_means_match(res, pt, ("VolumeSingle", "VolumeMultiple", "Combined"))


def test_suns_are_sampled_along_the_camera_rays_by_default():
    """single_scattering="auto" (the default): the fog box's lamp is cached
    and its sun sampled along the camera rays, and every layer matches the
    path tracer within noise (image means, two seeds each; record-free
    caches, as above). The sun is 58% of the path tracer's VolumeSingle
    here, so a sun counted twice (cached and sampled) or not at all fails.
    Lit by the sun alone, the box gets no single cache; "cache" (the paper)
    caches the sun."""
    from volcache.core.scene import SunLight
    sun = SunLight(direction=np.array([0.3, -0.4, 0.866]), irradiance=np.array([2.0, 1.5, 1.0]),
                   angle=0.05, name="Sun")
    sc = lamp_box()
    sc.lights = sc.lights + [sun]
    assert RenderSettings().single_scattering == "auto"
    res = [render(sc, fast(spp=4, radius_min=1e-4, radius_max=1e-4, march_step=0.4,
                           direct_samples=4, seed=s))
           for s in (1, 2)]
    for r in res:
        st = r.stats
        assert st["lights_sampled_along_rays"] == ["Sun"] and st["single_cache"]
        assert st["records"]["single"] > 0 and st["direct_light_rays"] > 0
    pt = [render(sc, RenderSettings(spp=256, seed=s)) for s in (1, 2)]
    assert_means_match(res, pt, ("VolumeSingle", "VolumeMultiple", "Combined"))
    sc.lights = [sun]
    st = render(sc, fast()).stats
    assert not st["single_cache"] and st["records"]["single"] == 0
    assert st["render_lookups_per_cache"]["single"] == 0 and st["records"]["multiple"] > 0
    st = render(sc, fast(single_scattering="cache")).stats
    assert st["single_cache"] and st["records"]["single"] > 0
    assert st["lights_sampled_along_rays"] == []


def test_fog_next_to_a_light_is_estimated_directly():
    """near_light: the march points that close to the lamp take their single
    scattering from light samples, not from records. With a distance that
    holds the whole box nothing is cached for single scattering and every
    layer matches the path tracer within noise (image means, two seeds
    each; the multiple cache record-free, as above); at 0 every point is the
    cache's, and by default (None) the shell is sized per lamp
    (light_shell)."""
    sc = lamp_box()
    res = [render(sc, fast(spp=4, radius_min=1e-4, radius_max=1e-4, march_step=0.4,
                           near_light=10.0, seed=s))
           for s in (1, 2)]
    for r in res:
        st = r.stats
        assert st["records"]["single"] == 0 and st["render_lookups_per_cache"]["single"] == 0
        assert st["near_light_points"] == st["march_points"] > 0 and st["near_light_rays"] > 0
        assert st["near_light"] == 10.0 and st["light_clip"] == 1.0
    pt = [render(sc, RenderSettings(spp=256, seed=s)) for s in (1, 2)]
    assert_means_match(res, pt, ("VolumeSingle", "VolumeMultiple", "Combined"))
    off = render(sc, fast(near_light=0.0)).stats
    assert off["near_light_points"] == 0
    assert off["render_lookups_per_cache"]["single"] == off["march_points"]
    auto = render(sc, fast()).stats          # None, the default
    from volcache.core.placement import auto_shell, resolve_params
    shell = auto_shell(sc, resolve_params(sc, fast(), sc.width, sc.height))
    assert auto["near_light_lights"] == pytest.approx(list(shell))
    assert auto["near_light"] == pytest.approx(max(shell)) and max(shell) > 0
    assert 0 < auto["near_light_points"] < 0.25 * auto["march_points"]   # 0.42 m of a 2 m box
    assert auto["records"]["single"] < off["records"]["single"]
    with pytest.raises(SceneError, match="near light distance must be >= 0"):
        render(sc, fast(near_light=-1.0))


@pytest.mark.parametrize("stride, which", [(1, "single"), (4, "single"), (3, "single"),
                                           (1, "multiple"), (3, "multiple")])
def test_one_record_is_integrated_exactly_along_the_camera_rays(tmp_path, stride, which):
    """A loaded cache with one single-scattering record covering the whole
    fog box (and a black multiple one): nothing is placed, and each pixel is
    the pixel average of ∫ T(s) (L + ∇L·(x(s) - x_0)) ds over the ray's
    in-medium part, computed here in closed form on a 12x12 sub-pixel grid.
    With a march stride each sample takes every k-th step (k = 3 does not
    divide the 64 samples: the classes' random start keeps it unbiased); the
    multiple cache, looked up at every MULTIPLE_EVERY-th point, too."""
    sc = lamp_box(occluder=False, floor=False)
    sc.lights = []
    x0 = np.array([0.1, -0.2, 1.0])
    L0 = np.array([1.0, 0.5, 0.25])
    g = np.array([[0.2, -0.1, 0.3], [0.1, 0.1, 0.1], [0.0, 0.05, -0.05]])
    path = tmp_path / "one.npz"
    other = "multiple" if which == "single" else "single"
    save_cache(path, {which: one_record(x0, L0, g, 3.0),
                      other: one_record(x0, [0, 0, 0], np.zeros((3, 3)), 3.0)},
               {"method": "cache2-aniso"})
    r = render(sc, fast(spp=64, load_records=str(path), march_step=0.05, march_stride=stride))
    assert r.stats["march_stride"] == stride
    assert r.stats["records_new"] == {"single": 0, "multiple": 0}
    layer = {"single": "VolumeSingle", "multiple": "VolumeMultiple"}
    img = r.layers[layer[which]].astype(np.float64)
    assert np.all(r.layers[layer[other]] == 0) and np.all(r.layers["Surface"] == 0)
    # reference: closed form per sub-pixel ray through the convex box
    W, H, n = sc.width, sc.height, 12
    jj, ii, sy, sx = np.meshgrid(np.arange(H), np.arange(W), np.arange(n), np.arange(n),
                                 indexing="ij")
    u = (ii + (sx + 0.5) / n) / W
    v = (jj + (sy + 0.5) / n) / H
    o, d, _ = sc.camera.rays(u.ravel(), v.ravel())
    lo, hi = np.array([-1, -1, 0.0]), np.array([1, 1, 2.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a, t_b = (lo - o) / d, (hi - o) / d
    t0 = np.maximum(np.minimum(t_a, t_b).max(1), 0)
    t1 = np.maximum(t_a, t_b).min(1)
    S = np.maximum(t1 - t0, 0)
    sig = sc.medium.sigma_t
    A = L0 + (o + d * t0[:, None] - x0) @ g.T               # value at the entry point
    B = d @ g.T                                             # and its slope per unit length
    e = np.exp(-sig * S[:, None])
    val = A * (1 - e) / sig + B * (1 - e * (1 + sig * S[:, None])) / sig ** 2
    ref = val.reshape(H, W, n * n, 3).mean(axis=2)
    np.testing.assert_allclose(img.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=5e-3)
    lit = ref.sum(-1) > 0.05 * ref.sum(-1).max()
    np.testing.assert_allclose(img[lit], ref[lit], rtol=0.03, atol=1e-3)
    # the gradient matters: the image is far from the zeroth-order answer
    flat = (L0 * (1 - e) / sig).reshape(H, W, n * n, 3).mean(axis=2)
    assert np.abs(flat[lit] - ref[lit]).max() > 10 * np.abs(img[lit] - ref[lit]).max()


def test_renderer_lookup_is_exact_under_one_record_and_continuous_at_a_boundary():
    rec = one_record([0, 0, 0], [1.0, 2.0, 0.5], np.array([[0.5, 0, 0], [0, -1, 0], [0, 0, 2]]), 0.8)
    empty = RadianceCache()
    caches = {"single": RadianceCache(rec), "multiple": empty}
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (3000, 3))
    out = {k: c.lookup(p) for k, c in caches.items()}   # what the renderer calls
    L, w, cov = out["single"]
    inside = (p ** 2).sum(1) < 0.8 ** 2 * (1 - 1e-9)
    want = rec.L + np.clip(p @ rec.grad[0].T, -rec.L, rec.L)  # interpolation.extrapolate's clamp
    np.testing.assert_array_equal(cov, (p ** 2).sum(1) < 0.8 ** 2)
    np.testing.assert_allclose(L[inside], want[inside], rtol=1e-13, atol=1e-14)
    assert np.all(L[~inside] == 0) and not out["multiple"][2].any()
    # two overlapping records of different values: walking across the edge of
    # one region the interpolated value has no jump (differences shrink with
    # the step, as for a Lipschitz function)
    two = rec.append(one_record([0.9, 0, 0], [3.0, 3.0, 3.0], np.zeros((3, 3)), 0.6))
    caches = {"single": RadianceCache(two), "multiple": empty}
    for h in (1e-3, 1e-4):
        x = np.c_[np.arange(0.5, 1.0, h), np.zeros(int(round(0.5 / h))), np.zeros(int(round(0.5 / h)))]
        Lx = caches["single"].lookup(x)[0]
        jump = np.abs(np.diff(Lx, axis=0)).max()
        assert jump < 50 * h, (h, jump)        # a seam would be ~2 at any h


def test_point_lights_are_computed_directly_not_cached():
    """A point light in the fog box: the records' single cache holds nothing
    of it (the renderer integrates it along the rays by equiangular sampling),
    so with no other light there is no single cache, and the result matches
    the path tracer."""
    sc = lamp_box(occluder=False, floor=False)
    sc.lights = [PointLight(position=(0.2, 0.1, 1.2), intensity=(2.0, 2.0, 2.0), name="Bulb")]
    res = [render(sc, fast(spp=32, seed=s)) for s in (1, 2)]
    for r in res:
        assert r.stats["direct_light_rays"] > 0
        # no light is left for the single cache: none is placed
        assert not r.stats["single_cache"] and len(r.records["single"]) == 0
        assert (r.records["multiple"].L > 0).any()
    pt = [render(sc, RenderSettings(spp=512, seed=s)) for s in (1, 2)]
    # rays passing close to the bulb make both estimates heavy-tailed: compare
    # the means of two seeds each within their seed-to-seed spread
    c = np.array([r.layers["VolumeSingle"].mean() for r in res])
    p = np.array([r.layers["VolumeSingle"].mean() for r in pt])
    noise = np.hypot(c[0] - c[1], p[0] - p[1]) + 0.01 * p.mean()
    assert abs(c.mean() - p.mean()) < 3 * noise and abs(c.mean() / p.mean() - 1) < 0.06, (c, p)


# --------------------------------------------------------------------------- save / load

def test_save_and_load_reproduce_the_same_image_bit_for_bit(tmp_path):
    sc = lamp_box()
    s = fast()
    a = render(sc, s)
    path = tmp_path / "cache.npz"
    save_cache(path, a.records, {"method": s.method})
    b = render(sc, fast(load_records=str(path)))
    assert b.stats["records_new"] == {"single": 0, "multiple": 0}
    assert b.stats["records_loaded"] == a.stats["records"]
    for k in a.layers:
        np.testing.assert_array_equal(a.layers[k], b.layers[k], err_msg=k)
    caches, meta = load_cache(path)
    for k in CACHES:
        np.testing.assert_array_equal(caches[k].position, b.records[k].position)
    # the same render twice is identical, another seed is not
    np.testing.assert_array_equal(render(sc, s).combined, a.combined)
    assert not np.array_equal(render(sc, fast(seed=1)).combined, a.combined)
    # a loaded cache that covers only part of the rays gets records where needed
    half = {k: v.subset(np.arange(len(v)) % 2 == 0) for k, v in a.records.items()}
    save_cache(path, half, {"method": "cache1"})
    c = render(sc, fast(load_records=str(path)))
    assert sum(c.stats["records_new"].values()) > 0
    assert any("cache1" in w for w in c.warnings)
    assert c.stats["uncovered_lookups"] == 0


def test_a_loaded_cache_must_hold_the_lights_this_render_does_not_sample(tmp_path):
    """A cache built with the sun in its single records ("cache") would
    count the sun twice in a render that samples it along the rays
    ("auto"): that load is refused, naming the file, the lights and the
    setting to use; with the setting it was built with it renders bit for
    bit. A file from before the lights were recorded counts as "cache"."""
    from volcache.core.scene import SunLight
    sc = lamp_box()
    sc.lights = sc.lights + [SunLight(direction=np.array([0.3, -0.4, 0.866]),
                                      irradiance=np.ones(3), angle=0.05, name="Sun")]
    a = render(sc, fast(single_scattering="cache"))
    assert a.cache_meta["lights_sampled_along_rays"] == []
    path = tmp_path / "paper.npz"
    save_cache(path, a.records, a.cache_meta)
    with pytest.raises(SceneError) as e:
        render(sc, fast(load_records=str(path)))
    msg = str(e.value)
    assert "paper.npz" in msg and "'Sun'" in msg and "Single Scattering 'cache'" in msg, msg
    b = render(sc, fast(single_scattering="cache", load_records=str(path)))
    np.testing.assert_array_equal(a.combined, b.combined)
    old = tmp_path / "old.npz"
    save_cache(old, a.records, {"method": "cache2-aniso"})
    with pytest.raises(SceneError, match="twice or not at all"):
        render(sc, fast(load_records=str(old)))
    c = render(sc, fast())
    assert c.cache_meta["lights_sampled_along_rays"] == ["Sun"]
    save_cache(path, c.records, c.cache_meta)
    d = render(sc, fast(load_records=str(path)))
    np.testing.assert_array_equal(c.combined, d.combined)


def test_cli_summary_names_the_shell(tmp_path, capsys):
    """The render's summary says how far from the lamps the fog was
    light-sampled, and says nothing of it with the shell off; it names the
    suns sampled along the camera rays (--single-scattering auto)."""
    from volcache.volcache_addon.cli import main
    scene = tmp_path / "lamp.npz"
    lamp_box().save(scene)
    common = [str(scene), "-o", str(tmp_path / "a.exr"), "--method", "cache2-aniso", "--spp",
              "1", "--directions", "16", "--no-png"]
    assert main(["render", *common]) == 0
    out = capsys.readouterr().out
    from volcache.core.placement import resolve_params
    sc = lamp_box()
    shell = resolve_params(sc, RenderSettings(method="cache2-aniso"), sc.width, sc.height).shell
    assert shell > 0
    assert f"lamps sampled, not cached, within {shell:.3g} m of their surfaces" in out, out
    assert main(["render", *common, "--near-light", "0"]) == 0
    out = capsys.readouterr().out
    assert "lamps sampled" not in out and "sampled along the camera rays" not in out
    # a sun is named as sampled along the rays; alone, it leaves no single cache
    from volcache.core.scene import SunLight
    sc.lights = [SunLight(direction=np.array([0.0, 0.0, 1.0]), irradiance=np.ones(3),
                          angle=0.05, name="Noon")]
    sc.save(scene)
    assert main(["render", *common]) == 0
    out = capsys.readouterr().out
    assert "sampled along the camera rays, not cached: Noon (--single-scattering)" in out, out
    assert "records single 0," in out and "lamps sampled" not in out
    assert main(["render", *common, "--single-scattering", "cache"]) == 0
    assert "sampled along the camera rays" not in capsys.readouterr().out


def test_cli_records_round_trip(tmp_path):
    from volcache.volcache_addon.cli import main
    scene = tmp_path / "lamp.npz"
    lamp_box().save(scene)
    common = [str(scene), "--method", "cache2-iso", "--spp", "2", "--directions", "32",
              "--eps-single", "0.5", "--eps-multiple", "1.0", "--no-png", "-q"]
    rec = tmp_path / "rec.npz"
    assert main(["render", *common, "-o", str(tmp_path / "a.exr"), "--records", str(rec),
                 "--stats-json", str(tmp_path / "a.json")]) == 0
    assert main(["render", *common, "-o", str(tmp_path / "b.exr"), "--load-records", str(rec),
                 "--stats-json", str(tmp_path / "b.json")]) == 0
    assert (tmp_path / "a.exr").read_bytes() == (tmp_path / "b.exr").read_bytes()
    import json
    sa = json.loads((tmp_path / "a.json").read_text())["stats"]
    sb = json.loads((tmp_path / "b.json").read_text())["stats"]
    assert sa["records"] == sb["records"] and sum(sb["records_new"].values()) == 0
    for key in ("time_placing", "time_rendering", "cache_queries"):
        assert key in sa
    caches, meta = load_cache(rec)
    assert meta["method"] == "cache2-iso" and meta["eps_single"] == 0.5
    assert len(caches["single"]) == sa["records"]["single"]
    # user mistakes: exit 2, nothing written
    out = tmp_path / "c.exr"
    assert main(["render", str(scene), "-o", str(out), "--records", str(tmp_path / "x.npz")]) == 2
    assert main(["render", *common, "-o", str(out), "--load-records",
                 str(tmp_path / "missing.npz")]) == 2
    assert not out.exists() and not (tmp_path / "x.npz").exists()


# --------------------------------------------------------------------------- contract

def test_layers_stats_and_records():
    sc = lamp_box()
    phases = []
    r = render(sc, fast(method="cache1"), progress=lambda f, p: phases.append(p))
    assert set(r.layers) == set(LAYERS) | {"Combined", "Coverage"}
    for k, img in r.layers.items():
        assert img.shape[:2] == (sc.height, sc.width) and img.dtype == np.float32, k
    np.testing.assert_allclose(r.layers["Combined"][..., :3],
                               sum(r.layers[k] for k in LAYERS), rtol=1e-5, atol=1e-6)
    st = r.stats
    assert st["records"] == {k: len(r.records[k]) for k in CACHES}
    assert st["records"]["single"] > 0 and st["records"]["multiple"] > 0
    assert st["uncovered_lookups"] == 0
    per = st["render_lookups_per_cache"]
    # by default the shell about the lamp takes its points from the cache
    assert st["near_light"] > 0 and st["near_light_points"] > 0
    assert per["single"] + st["near_light_points"] == st["march_points"]
    assert sum(per.values()) == st["render_lookups"]
    from volcache.core.integrators.cached import MULTIPLE_EVERY
    assert abs(per["multiple"] * MULTIPLE_EVERY / st["march_points"] - 1) < 0.15, per
    assert st["cache_queries"] >= st["render_lookups"]
    assert st["time_placing"] > 0 and st["time_rendering"] > 0
    assert phases[0] == "placing records" and phases[-1] == "rendering"
    # cache1 regions are spheres
    rad = r.records["single"].radii
    np.testing.assert_array_equal(rad[:, 0], rad[:, 2])
    # every pixel whose ray crosses the fog has covered lookups
    cov = r.layers["Coverage"]
    assert (cov[..., 0] > 0).mean() > 0.5 and np.all(cov[..., 2] == 0)


def test_settings_the_cache_methods_refuse():
    sc = lamp_box()
    with pytest.raises(SceneError, match="Samples"):
        render(sc, fast(time_budget=1.0))
    with pytest.raises(SceneError, match="eps multiple"):
        render(sc, fast(eps_multiple=-1))
    with pytest.raises(SceneError, match="does not exist"):
        render(sc, fast(load_records="/nonexistent/cache.npz"))
    with pytest.raises(SceneError, match="gradient bound must be > 0"):
        render(sc, fast(gradient_bound=0.0))
    with pytest.raises(SceneError, match="single scattering 'both' is not supported"):
        render(sc, fast(single_scattering="both"))
    with pytest.raises(SceneError, match="direct samples must be at least 1"):
        render(sc, fast(single_scattering="direct", direct_samples=0))
    with pytest.raises(SceneError, match="march stride must be a whole number >= 1"):
        render(sc, fast(march_stride=2.5))
    for clip in (0.0, 1.5, float("nan")):
        with pytest.raises(SceneError, match=r"light clip must be in \(0, 1\]"):
            render(sc, fast(light_clip=clip))


def test_peak_cap_can_be_turned_off():
    """RenderSettings.peak_cap reaches placement; off, the records keep the
    estimator's gradients (some of which the cap scales down)."""
    from volcache.core.placement import resolve_params
    sc = lamp_box()
    assert resolve_params(sc, fast(), 8, 8).peak_cap
    assert not resolve_params(sc, fast(peak_cap=False), 8, 8).peak_cap
    on, off = (render(sc, fast(peak_cap=p)) for p in (True, False))
    g_on, g_off = (np.linalg.norm(r.records["multiple"].grad, axis=(1, 2)) for r in (on, off))
    n = min(len(g_on), len(g_off))
    assert not np.array_equal(g_on[:n], g_off[:n])


def test_outline_fill_reaches_the_single_caches_derivatives():
    """RenderSettings.outline_fill reaches placement and the stats; it
    changes the single records' gradients, not their values: the first
    round's representatives are the same points either way (placement picks
    them without random numbers), estimated with the same light samples."""
    from volcache.core.placement import resolve_params
    sc = lamp_box()
    assert not resolve_params(sc, fast(), 8, 8).outline_fill
    assert resolve_params(sc, fast(outline_fill=True), 8, 8).outline_fill
    # no shell: its points would leave the first round smaller than the
    # common prefix of positions compared below
    off, on = (render(sc, fast(outline_fill=f, near_light=0.0)) for f in (False, True))
    assert (off.stats["outline_fill"], on.stats["outline_fill"]) == (False, True)
    a, b = off.records["single"], on.records["single"]
    m = min(len(a), len(b))
    same = np.all(a.position[:m] == b.position[:m], axis=1)
    n = m if same.all() else int(np.argmin(same))
    assert n > 4, n          # the first round's records sit at the same points
    np.testing.assert_array_equal(a.L[:n], b.L[:n])
    assert not np.allclose(a.grad[:n], b.grad[:n])
    # the multiple cache has no emitters in its proxy's sense: untouched
    np.testing.assert_array_equal(off.records["multiple"].grad[:4], on.records["multiple"].grad[:4])


def test_options_the_method_does_not_use_are_named_in_a_warning():
    """An option the chosen method ignores says so instead of doing nothing
    silently: the outline fill with cache1 (no proxy), the near-light
    shell, the light clip and the fill with direct single scattering (no
    single cache). Options the method uses give no such warning."""
    sc = lamp_box()
    ignored = lambda res: [w for w in res.warnings if "ignored" in w]
    w = ignored(render(sc, fast(method="cache1", outline_fill=True)))
    assert len(w) == 1 and "outline fill" in w[0] and "cache1" in w[0], w
    res = render(sc, fast(single_scattering="direct", near_light=0.05, light_clip=0.5))
    w = ignored(res)
    assert len(w) == 1 and "near light and light clip act" in w[0], w
    assert res.stats["near_light_points"] == 0
    assert ignored(render(sc, fast(single_scattering="direct", outline_fill=True)))
    assert not ignored(render(sc, fast(near_light=0.05, light_clip=0.5, outline_fill=True)))
    # a sun alone, sampled along the camera rays ("auto"): no single cache either
    from volcache.core.scene import SunLight
    sc.lights = [SunLight(direction=np.array([0.0, 0.0, 1.0]), irradiance=np.ones(3),
                          angle=0.05, name="Sun")]
    w = ignored(render(sc, fast(light_clip=0.5)))
    assert len(w) == 1 and "light clip acts" in w[0] and "sampled along the camera rays" in w[0]
    assert not ignored(render(sc, fast(single_scattering="cache", light_clip=0.5)))


def test_cancel_stops_placement():
    sc = lamp_box()
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 3
    with pytest.raises(Cancelled):
        render(sc, fast(directions=256), cancel=cancel)


def test_cancel_during_the_threaded_render_stops_it_and_its_threads(monkeypatch):
    """Cancel once rendering has begun (its batches on two threads): the
    render raises Cancelled within a batch or so, and no worker thread of
    the session (batches, march, rays) outlives it."""
    import threading
    from volcache.core.integrators import cached
    monkeypatch.setattr(cached, "PROGRESS_EVERY", 0.0)   # report every batch
    sc = lamp_box()
    seen = []

    def progress(frac, phase):
        seen.append((phase, frac))

    def cancel():
        return any(p == "rendering" and f > 0 for p, f in seen)
    with pytest.raises(Cancelled):
        render(sc, fast(threads=2, batch_pixels=16, spp=4), progress=progress, cancel=cancel)
    done = [f for p, f in seen if p == "rendering"]
    assert done and max(done) < 0.5, done   # stopped early, not at the end
    left = [t.name for t in threading.enumerate() if t.name.startswith("volcache-")]
    assert not left, left


def test_scene_without_medium_is_the_path_tracer():
    sc = lamp_box()
    sc.medium, sc.boundary_vertices = None, np.zeros((0, 3, 3), np.float32)
    r = render(sc, fast(spp=64))
    assert r.stats["march_points"] == 0 and r.stats["records"] == {"single": 0, "multiple": 0}
    p = render(sc, RenderSettings(spp=64, seed=5))
    a, b = r.combined[..., :3].mean(), p.combined[..., :3].mean()
    assert abs(a / b - 1) < 0.03, (a, b)


# --------------------------------------------------------------------------- convergence

CONVERGENCE = {
    # scene: (Cycles spp, our spp, coarse (eps_single, eps_multiple), fine)
    "patio": (64, 4, (0.25, 0.75), (0.002, 0.05)),
    "statues": (256, 4, (0.25, 0.75), (0.002, 0.05)),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CONVERGENCE))
def test_cache_converges_to_cycles_as_eps_shrinks(name, bpy_empty, tmp_path):
    """40x30 pixels, 256 directions per record, two seeds each: at the fine
    thresholds the second-order anisotropic cache passes the parity test of
    the path tracer (image means within 3%, 8x8 blocks within 5 sigma + 1%);
    at the add-on's default (coarse) thresholds its blocks are further off."""
    from volcache.volcache_addon.export import export_scene
    bpy = bpy_empty
    bpy.ops.wm.open_mainfile(filepath=str(SAMPLES / f"{name}.blend"))
    sc = bpy.context.scene
    sc.render.resolution_percentage = 10
    spp_c, spp, coarse, fine = CONVERGENCE[name]
    cyc = [cycles_box(bpy, spp_c, tmp_path, seed) for seed in (1, 2)]
    scene = export_scene(bpy.context.evaluated_depsgraph_get(), sc)
    figs = {}
    for label, (es, em) in (("coarse", coarse), ("fine", fine)):
        ours = [render(scene, RenderSettings(method="cache2-aniso", spp=spp, seed=seed,
                                             directions=256, eps_single=es, eps_multiple=em)
                       ).combined[..., :3].astype(np.float64) for seed in (1, 2)]
        figs[label] = compare(*cyc, *ours)
        print(name, label, {k: np.round(np.asarray(v, float), 3).tolist()
                            for k, v in figs[label].items()})
    fine_fig = figs["fine"]
    np.testing.assert_allclose(fine_fig["mean_ratio"], 1.0, atol=0.03, err_msg=str(fine_fig))
    assert passes(fine_fig), fine_fig
    assert figs["coarse"]["block_worst"] > fine_fig["block_worst"], figs


def test_place_records_gives_the_renders_records(tmp_path):
    """The records-only entry point (Build Cache) places what the render
    would; rendering from them places nothing new and gives the same image."""
    from volcache.core.render import place_records
    sc = lamp_box()
    built = place_records(sc, fast())
    assert built.layers == {} and built.stats["time_rendering"] == 0
    a = render(sc, fast())
    for k in CACHES:
        np.testing.assert_array_equal(built.records[k].radii, a.records[k].radii)
    path = tmp_path / "built.npz"
    save_cache(path, built.records, {"method": "cache2-aniso"})
    b = render(sc, fast(load_records=str(path)))
    np.testing.assert_array_equal(a.combined, b.combined)
    with pytest.raises(SceneError, match="cache method"):
        place_records(sc, RenderSettings(method="pt"))


def test_later_sweeps_offer_only_points_of_shrunk_regions():
    """A placement sweep after the first re-offers only the points whose
    pixel the box of a region the neighbour check shrank holds
    (cached._Shrunk), and marches only the batches whose pixel rows those
    boxes reach; the records must be exactly those of sweeps over every
    point, with fewer coverage queries."""
    from volcache.core.integrators import cached
    from volcache.volcache_addon.blend_io import load_blend
    sc = load_blend(str(SAMPLES / "statues.blend"))
    s = fast(resolution_scale=0.05, threads=1)
    runs = []
    for every in (False, True):
        ses = cached._Session(sc, s, None)
        try:
            runs.append((ses.place(None, every_point=every), ses.sweeps,
                         ses.placer.stats.coverage_queries, ses.placer.stats.shrunk_old,
                         ses.skipped, ses.n_points))
        finally:
            ses.close()
    (fil, sw_f, q_f, sh_f, skip_f, n_f), (ref, sw_r, q_r, sh_r, skip_r, n_r) = runs
    # batches whose pixel rows no shrunk region reaches are not even marched
    assert skip_r == 0 < skip_f and n_f == n_r
    assert sw_r >= 2 and sh_r > 0, "the scene must make the neighbour check sweep again"
    assert (sw_f, sh_f) == (sw_r, sh_r)
    for k in CACHES:
        for name in ("position", "L", "grad", "radii", "axes"):
            np.testing.assert_array_equal(getattr(fil[k], name), getattr(ref[k], name), err_msg=name)
    assert q_f < q_r


def test_shrunk_regions_are_the_regions_before_shrinking():
    """cached._Shrunk remembers each shrunk record's region as it was when
    first seen (for records made later: after the call that made them): its
    pixel mask holds every pixel with a camera ray through such a region
    (brute force, 6 x 6 rays per pixel), and not the whole frame."""
    from types import SimpleNamespace
    from volcache.core.integrators.cached import _Shrunk
    from volcache.tests.test_silhouettes import CAM, H, W, hit_pixels
    rng = np.random.default_rng(3)

    def recs(n):
        q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
        return Records(position=rng.uniform(-1, 1, (n, 3)) + [0.0, 1.0, 0.5], L=np.ones((n, 3)),
                       grad=np.zeros((n, 3, 3)), hess=np.zeros((n, 3, 3, 3)),
                       axes=q, radii=rng.uniform(0.3, 0.8, (n, 3)))

    placer = SimpleNamespace(rec={k: recs(20) for k in CACHES},
                             stats=SimpleNamespace(shrunk_old=0))
    sh = _Shrunk(placer, CAM, (W, H))
    old = {k: placer.rec[k].radii.copy() for k in CACHES}
    # a call appends records to "single"; a later one shrinks old and new ones
    placer.rec["single"] = placer.rec["single"].append(recs(10))
    sh.update()
    assert not sh.pixel_mask().any()           # nothing shrank yet
    old["single"] = placer.rec["single"].radii.copy()
    shrunk = {"single": [2, 25], "multiple": [7]}
    for k, ids in shrunk.items():
        placer.rec[k].radii[ids] *= 0.5
    placer.stats.shrunk_old += 3
    sh.update()
    placer.rec["single"].radii[2] *= 0.5      # shrinking again keeps the first region
    placer.stats.shrunk_old += 1
    sh.update()
    mask = sh.pixel_mask().reshape(H, W)
    want = {}
    for k, ids in shrunk.items():
        r = placer.rec[k]
        want[k] = hit_pixels(r.position[ids], r.axes[ids], old[k][ids]).any(axis=0)
        # each cache's own mask: the place's later sweep offers a cache only those
        assert sh.pixel_mask(k).reshape(H, W)[want[k]].all(), k
    both = want["single"] | want["multiple"]
    assert both.sum() > 20 and (want["single"] & ~want["multiple"]).any()
    assert mask[both].all() and mask.sum() < 0.8 * W * H
    # the caches' masks are their own: single regions reach pixels multiple ones do not
    assert (sh.pixel_mask("single") & ~sh.pixel_mask("multiple")).any()
    np.testing.assert_array_equal(sh.pixel_mask(), sh.pixel_mask("single") | sh.pixel_mask("multiple"))


def test_batches_on_threads_give_the_same_image(monkeypatch):
    """The render's batches run on the session's threads, and placement's
    lookups split their points among them; the image and the counts must
    not depend on it (batches are splatted in plan order, each point's sum
    runs in the same order)."""
    from volcache.core import interpolation
    monkeypatch.setattr(interpolation, "SPLIT", 64)
    sc = lamp_box()
    kw = dict(batch_pixels=16, surface_paths=2)
    one = render(sc, fast(threads=1, **kw))
    two = render(sc, fast(threads=2, **kw))
    assert one.stats["render_lookups"] > 4 * 64
    assert one.stats["width"] * one.stats["height"] * 2 > 4 * 16   # several batches
    for name in ("Combined", "VolumeSingle", "VolumeMultiple", "Coverage"):
        np.testing.assert_array_equal(one.layers[name], two.layers[name], err_msg=name)
    for k in ("render_lookups", "bounce_lookups", "extension_rays", "shadow_rays",
              "uncovered_lookups", "direct_light_rays"):
        assert one.stats[k] == two.stats[k], k


class _FlatCache:
    """A stand-in multiple cache: L = kappa everywhere, covered everywhere."""

    def __init__(self, kappa):
        self.kappa = np.asarray(kappa, float)

    def lookup(self, x):
        n = len(x)
        return np.tile(self.kappa, (n, 1)), np.ones(n), np.ones(n, bool)

    def covered(self, x):
        return np.ones(len(x), bool)


def _trace(scene, cache, n, seed, o=None, d=None, thin_q=None, counts=None):
    """The tracer of the cache renderer on n camera rays of `scene` (or the
    given rays), with `cache` as its multiple cache; per-layer sums (3, n, 3).
    `counts`: a dict that gets the tracer's shadow rays."""
    from volcache.core.integrators.path_tracer import _geometry, _Tracer
    caster, geom = _geometry(scene, 1)
    tr = _Tracer(scene, RenderSettings(), caster, geom)
    tr.multiple_cache = cache
    tr.thin_q = thin_q
    rng = np.random.default_rng(seed)
    if o is None:
        o, d, tmax = scene.camera.rays(rng.random(n), rng.random(n))
    else:
        tmax = np.full(len(o), np.inf)
    out = tr.trace(np.asarray(o, float), np.asarray(d, float), np.asarray(tmax, float).copy(),
                   rng, None).values
    caster.close()
    if counts is not None:
        counts["shadow_rays"] = tr.shadow_rays
    return out, tr.cache_lookups


def test_thin_segment_roulette_keeps_every_layer():
    """thin_q = 1 leaves every segment's lamp sample and cache lookup to
    Russian roulette (probability 1 - e^-τ, weight its inverse): every
    layer's mean stays that of thin_q off within noise, for fewer shadow
    rays and lookups. Dropping the weight, or letting the draw decide
    whether a covered scatter ends its path, fails it."""
    sc = lamp_box()
    n = 60_000
    cache = _FlatCache([0.02, 0.03, 0.04])
    c_off, c_on = {}, {}
    off, look_off = _trace(sc, cache, n, 1, counts=c_off)
    on, look_on = _trace(sc, cache, n, 2, thin_q=1.0, counts=c_on)
    assert look_on < 0.8 * look_off and c_on["shadow_rays"] < 0.9 * c_off["shadow_rays"]
    for layer in range(3):
        m0, m1 = (x[layer].mean(axis=0) for x in (off, on))
        s0, s1 = (x[layer].std(axis=0) / np.sqrt(n) for x in (off, on))
        assert (np.abs(m0 - m1) < 4 * np.hypot(s0, s1) + 1e-12).all(), (layer, m0, m1)
        assert m0.min() > 0


def test_bounce_cache_of_zero_is_the_volume_bounce_limit_of_zero():
    """cache_bounces with a cache that covers everything and holds 0: every
    scatter of the tracer's paths ends their scattering, which is what a
    volume bounce limit of 0 does (Cycles' single scattering): every layer's
    mean agrees within noise. A tracer that kept scattering after a covered
    point (double counting what the cache holds) would be brighter."""
    import dataclasses
    sc = lamp_box()
    n = 60_000
    a, looks = _trace(sc, _FlatCache([0.0, 0.0, 0.0]), n, 1)
    b, _ = _trace(dataclasses.replace(sc, bounces=dataclasses.replace(sc.bounces, volume=0)),
                  None, n, 2)
    full, _ = _trace(sc, None, n, 3)
    assert looks > n
    for layer in range(3):
        ma, mb, mf = (x[layer].mean(axis=0) for x in (a, b, full))
        sa, sb = (x[layer].std(axis=0) / np.sqrt(n) for x in (a, b))
        assert (np.abs(ma - mb) < 4 * np.hypot(sa, sb) + 1e-12).all(), (layer, ma, mb)
    # and the full tracer's multiple scattering is really there to be missed
    assert full[2].mean() > 1.3 * a[2].mean() + 1e-3


def test_bounce_cache_integrates_its_radiance_along_the_segments():
    """A cache holding kappa everywhere, rays straight through the lamp box's
    fog (none hits a surface, the lamp off): the multiple layer of each ray
    is kappa ∫_0^Lm e^(-σ_t s) ds = kappa (1 - e^(-σ_t Lm)) / σ_t, Lm the
    in-medium length (2 here), for rays starting outside or inside the box."""
    import dataclasses
    sc = dataclasses.replace(lamp_box(occluder=False, floor=False), lights=[])
    n = 40_000
    kappa = np.array([0.3, 0.5, 0.7])
    st = float(sc.medium.sigma_t[0])
    rng = np.random.default_rng(4)
    for o0, Lm in (((0.0, -3.0, 1.0), 2.0), ((0.0, 0.0, 1.0), 1.0)):
        o = np.tile(o0, (n, 1)) + np.c_[rng.uniform(-0.5, 0.5, n), np.zeros(n),
                                         rng.uniform(-0.5, 0.5, n)]
        d = np.tile([0.0, 1.0, 0.0], (n, 1))
        out, looks = _trace(sc, _FlatCache(kappa), n, 5, o, d)
        want = kappa * (1.0 - np.exp(-st * Lm)) / st
        got = out[2].mean(axis=0)
        err = out[2].std(axis=0) / np.sqrt(n)
        assert (np.abs(got - want) < 4 * err + 1e-9).all(), (got, want)
        assert np.abs(got / want - 1).max() < 0.01
        assert out[0].max() == 0 and out[1].max() == 0


def test_surface_paths_take_pixel_positions_of_their_own():
    """The K tails of a camera sample start from camera rays of their own,
    stratified with the pixel's other tails over its m K strata: a pixel
    whose left half sees an emitter (the middle one of three columns) gets
    exactly half its radiance from 1 sample x 4 tails or 2 x 2, while a
    tail that reused its march's ray would give 0 or all of it."""
    w, h, le = 3, 1, 2.0
    quad = np.array([[[0, 0, -9], [9, 0, -9], [9, 0, 9]], [[0, 0, -9], [9, 0, 9], [0, 0, 9]]],
                    float)
    sc = Scene(camera=Camera.look_at((0, -4, 0), (0, 0, 0), fov_deg=40, aspect=w / h),
               width=w, height=h, surface_vertices=quad, surface_material=np.zeros(2, int),
               material_albedo=[[0, 0, 0]], material_emission=[[le, le, le]],
               boundary_vertices=box_triangles((-1, -1, -1), (1, 1, 1)),
               medium=Medium([0.0] * 3, [0.0] * 3), lights=[], name="half_lit")
    for spp, K in ((1, 4), (2, 2)):
        for seed in range(3):
            mid = render(sc, fast(spp=spp, surface_paths=K, seed=seed)).layers["Surface"][0, 1, :3]
            np.testing.assert_allclose(mid, le / 2, rtol=1e-6, err_msg=f"{spp} spp x {K} tails")
    ones = {float(render(sc, fast(spp=1, seed=s)).layers["Surface"][0, 1, 0]) for s in range(8)}
    assert ones == {0.0, le}, ones   # K = 1: the march's own ray, lit or not


def test_surface_paths_average_more_tracer_paths_to_the_same_answer():
    """surface_paths = 3: three tails per camera sample, each from a camera
    ray of its own, stratified together over the pixel, averaged. The
    Surface layer still matches the path tracer's within noise, the tracer
    traces about 3x the rays of one path per sample, and a bad count is
    refused with the setting's name."""
    sc = lamp_box()
    # the bounce cache off: the Surface layer is then the tracer's alone (with
    # it, the crude 32-direction cache's own error would be on trial too)
    kw = dict(spp=4, march_step=0.4, single_scattering="direct", direct_samples=2,
              cache_bounces=False)
    one = render(sc, fast(seed=1, **kw))
    # every other seed with small batches: the K tails of a batch are traced
    # in chunks of at most a batch (memory as with K = 1)
    three = [render(sc, fast(seed=s, surface_paths=3, batch_pixels=(1 << 16, 64)[s % 2], **kw))
             for s in range(1, 7)]
    pt = [render(sc, RenderSettings(spp=256, seed=s)) for s in (1, 2)]
    assert all(r.stats["surface_paths"] == 3 for r in three)
    ratio = three[0].stats["extension_rays"] / one.stats["extension_rays"]
    assert 2.5 < ratio < 3.5, ratio
    n_px = one.stats["width"] * one.stats["height"]
    assert three[0].stats["tail_camera_rays"] == 3 * 4 * n_px
    assert one.stats["tail_camera_rays"] == 0   # K = 1: the march's own camera rays
    c = np.array([r.layers["Surface"][..., :3].mean() for r in three])
    p = np.array([r.layers["Surface"][..., :3].mean() for r in pt])
    # the seeds' scatter (a few fireflies) sets the tolerance: 4 sigma of the difference
    noise = np.hypot(c.std(ddof=1) / np.sqrt(len(c)), abs(p[0] - p[1]) / 2)
    assert abs(c.mean() - p.mean()) < 4 * noise + 0.01 * p.mean(), (c, p)
    with pytest.raises(SceneError, match="surface paths"):
        render(sc, fast(surface_paths=0))
