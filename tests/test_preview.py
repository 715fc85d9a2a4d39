"""Progressive previews (`core.render.render(..., preview=)`, issue 5): the
path tracer and the cache renderer hand the finished passes' Combined to
`preview` on the calling thread between passes, which never changes the
final image, and the VOLCACHE engine copies each preview into the Render
Result."""

import threading

import numpy as np
import pytest

from volcache.core import film as core_film
from volcache.core.integrators import cached
from volcache.core.render import RenderSettings, render
from volcache.tests.test_addon_render import read_passes, registered, tiny_scene  # noqa: F401
from volcache.tests.test_path_tracer import room_scene
from volcache.tests.test_placement import lamp_box


class Recorder:
    """A preview callable that keeps every image and the thread it came on."""

    def __init__(self, events=None):
        self.images, self.threads = [], []
        self.events = events

    def __call__(self, image):
        self.images.append(image.copy())
        self.threads.append(threading.get_ident())
        if self.events is not None:
            self.events.append("preview")


def rms(a, b):
    return float(np.sqrt(np.mean((a[..., :3].astype(np.float64) - b[..., :3]) ** 2)))


@pytest.fixture
def unthrottled(monkeypatch):
    monkeypatch.setattr(core_film, "PREVIEW_EVERY", 0.0)


def assert_same_layers(a, b):
    assert set(a.layers) == set(b.layers)
    for k in a.layers:
        np.testing.assert_array_equal(a.layers[k], b.layers[k], err_msg=k)


# --------------------------------------------------------------------------- path tracer

def test_pt_previews_are_the_finished_passes(unthrottled):
    """48 spp = 3 passes of 16: two previews (none after the last), each
    exactly the image a render of the passes finished so far gives, on the
    calling thread although two worker threads trace; the final layers are
    those of the render without preview, bit for bit."""
    sc = room_scene()
    s = dict(seed=5, threads=2, batch_pixels=128)   # several batches per pass on the pool
    rec = Recorder()
    out = render(sc, RenderSettings(spp=48, **s), preview=rec)
    assert_same_layers(out, render(sc, RenderSettings(spp=48, **s)))
    assert len(rec.images) == 2
    assert set(rec.threads) == {threading.get_ident()}
    for k, img in enumerate(rec.images):
        assert img.shape == (16, 24, 4) and img.dtype == np.float32
        np.testing.assert_array_equal(img[..., 3], 1.0)
        partial = render(sc, RenderSettings(spp=16 * (k + 1), **s)).combined
        np.testing.assert_array_equal(img, partial)
    final = out.combined
    assert rms(rec.images[0], final) > rms(rec.images[1], final) > 0


def test_pt_single_pass_gives_no_preview_and_previews_are_throttled(monkeypatch):
    rec = Recorder()
    render(room_scene(), RenderSettings(spp=16, seed=1), preview=rec)
    assert rec.images == []                  # one pass: the final result is all there is
    monkeypatch.setattr(core_film, "PREVIEW_EVERY", 1e9)
    render(room_scene(), RenderSettings(spp=48, seed=1), preview=rec)
    assert len(rec.images) == 1              # the first at once, then throttled


def test_preview_errors_propagate(unthrottled):
    def broken(image):
        raise RuntimeError("preview broke")

    with pytest.raises(RuntimeError, match="preview broke"):
        render(room_scene(), RenderSettings(spp=32, seed=1), preview=broken)


def test_film_combined_is_layers_combined():
    f = core_film.Film(3, 2)
    acc = core_film.PathAccumulator(6)
    acc.values[:] = np.random.default_rng(0).random(acc.values.shape)
    f.splat(np.arange(6), acc)
    black = np.zeros((2, 3, 4), np.float32)
    black[..., 3] = 1.0
    np.testing.assert_array_equal(f.combined(), black)   # no pass finished yet
    f.end_pass()
    f.splat(np.arange(6), acc)   # a pass in progress is not shown
    img = f.combined()
    np.testing.assert_array_equal(img, f.layers()["Combined"])
    assert img.shape == (2, 3, 4) and img.dtype == np.float32 and img[..., :3].max() > 0
    assert img is not f.combined()


# --------------------------------------------------------------------------- cache renderer

def test_cache_previews_come_after_placement_between_render_passes(unthrottled, monkeypatch):
    monkeypatch.setattr(cached, "PASS_SPP", 1)   # 3 spp = 3 passes, cheaply
    events = []
    place = cached._Session.place

    def placing(self, cancel):
        out = place(self, cancel)
        events.append("placed")
        return out

    monkeypatch.setattr(cached._Session, "place", placing)
    sc = lamp_box()
    s = dict(method="cache1", spp=3, directions=32, record_steps=6, seed=2, threads=2)
    rec = Recorder(events)
    out = render(sc, RenderSettings(**s), preview=rec)
    assert events == ["placed", "preview", "preview"]
    assert set(rec.threads) == {threading.get_ident()}
    for img in rec.images:
        assert img.shape == (sc.height, sc.width, 4) and img.dtype == np.float32
    final = out.combined
    assert rms(rec.images[0], final) > rms(rec.images[1], final) > 0
    assert_same_layers(out, render(sc, RenderSettings(**s)))


# --------------------------------------------------------------------------- the engine

def test_relay_previews_only_from_its_own_thread_and_throttled():
    from volcache.volcache_addon.engine import ProgressRelay
    images = []
    relay = ProgressRelay(lambda f, p: None, images.append, image_interval=1e9)
    t = threading.Thread(target=relay.preview, args=("from a worker",))
    t.start()
    t.join()
    relay.preview("first")
    relay.preview("second")
    assert images == ["first"]


def test_engine_fills_the_render_result_while_rendering(registered, monkeypatch, tmp_path,
                                                         unthrottled):
    """F12 with the real path tracer at 48 spp: the Render Result gets the
    two previews' Combined (each a partial image, not the final one) and
    then every pass of the final image, which is what is saved."""
    from volcache.volcache_addon import engine, result_image
    bpy = registered
    monkeypatch.setattr(engine, "IMAGE_EVERY", 0.0)
    fills = []
    fill = result_image.fill_render_result

    def counting(result, layers):
        fills.append({k: np.array(v) for k, v in layers.items()})
        return fill(result, layers)

    monkeypatch.setattr(result_image, "fill_render_result", counting)
    sc = tiny_scene(bpy)
    sc.render.engine = "VOLCACHE"
    sc.volcache.samples, sc.volcache.seed = 48, 3
    sc.render.filepath = str(tmp_path / "p.exr")
    bpy.ops.render.render(write_still=True)
    assert [sorted(f) for f in fills[:2]] == [["Combined"], ["Combined"]]
    assert len(fills) == 3 and "Surface" in fills[2]
    final = fills[2]["Combined"]
    for f in fills[:2]:
        assert f["Combined"].shape == final.shape and rms(f["Combined"], final) > 0
    np.testing.assert_array_equal(read_passes(tmp_path / "p.exr")["Combined"], final)
