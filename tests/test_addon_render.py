"""Rendering through Blender: the VOLCACHE engine (bpy.ops.render.render) and the
volcache.render operator write EXRs equal to the core's own output, and bad
scenes or paths end in the user-facing message, with no file.

The plumbing tests (orientation, passes, errors, cancel) replace
`core.render.render` by a stand-in that paints a known image, so they do
not depend on the path tracer; `test_*_matches_core` use the real one."""

import math
import os

import numpy as np
import pytest

W, H = 24, 16


def tiny_scene(bpy, fog=True, width=W, height=H):
    """Camera over a floor lit by an area light, with a closed box of fog."""
    import bmesh
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y = width, height
    sc.render.resolution_percentage = 100
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, -6, 2.5)
    cam.rotation_euler = (math.radians(70), 0, 0)
    sc.collection.objects.link(cam)
    sc.camera = cam
    me = bpy.data.meshes.new("floor")
    me.from_pydata([(-3, -3, 0), (3, -3, 0), (3, 3, 0), (-3, 3, 0)], [], [(0, 1, 2, 3)])
    sc.collection.objects.link(bpy.data.objects.new("Floor", me))
    light = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "AREA"))
    light.data.energy = 200
    light.location = (0, 0, 3)
    sc.collection.objects.link(light)
    sc.world = bpy.data.worlds.new("World")
    bg = sc.world.node_tree.nodes.get("Background")
    bg.inputs["Color"].default_value = (0, 0, 0, 1)
    if fog:
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=3.0)
        box = bpy.data.meshes.new("fog")
        bm.to_mesh(box)
        bm.free()
        mat = bpy.data.materials.new("Fog")
        nt = mat.node_tree
        out = nt.get_output_node("CYCLES")
        for n in [n for n in nt.nodes if n != out]:
            nt.nodes.remove(n)
        vs = nt.nodes.new("ShaderNodeVolumeScatter")
        next(s for s in vs.inputs if s.name == "Density").default_value = 0.3
        nt.links.new(vs.outputs[0], out.inputs["Volume"])
        box.materials.append(mat)
        ob = bpy.data.objects.new("FogBox", box)
        ob.location = (0, 0, 1.6)  # clear of the floor: no coplanar faces
        sc.collection.objects.link(ob)
    # 5.0: the media type picks the multilayer EXR format (file_format follows)
    sc.render.image_settings.media_type = "MULTI_LAYER_IMAGE"
    sc.render.image_settings.color_depth = "32"
    return sc


def read_passes(path):
    """{pass: (H, W, C) float32, row 0 = top} from a multilayer EXR, single- or
    multi-part (Blender 5.0 writes one part per pass)."""
    import OpenEXR
    out = {}
    with OpenEXR.File(str(path), separate_channels=True) as f:
        for part in f.parts:
            by_pass = {}
            for name, ch in part.channels.items():
                layer_pass, c = name.rsplit(".", 1)
                by_pass.setdefault(layer_pass.split(".", 1)[-1], {})[c] = np.asarray(ch.pixels)
            for pname, chans in by_pass.items():
                order = [c for c in "RGBAXYZ" if c in chans]
                out[pname] = np.stack([chans[c] for c in order], -1).astype(np.float32)
    return out


def make_heterogeneous(bpy):
    """Drive the fog's density by a texture: a heterogeneous medium."""
    nt = bpy.data.materials["Fog"].node_tree
    vs = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeVolumeScatter")
    tex = nt.nodes.new("ShaderNodeTexNoise")
    nt.links.new(tex.outputs[0], next(s for s in vs.inputs if s.name == "Density"))


@pytest.fixture
def registered(bpy_empty):
    import volcache
    volcache.register()
    yield bpy_empty
    volcache.unregister()


def painted(h, w):
    """A test pattern: R grows to the right, G downward (row 0 = top), B = 0.25."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    rgb = np.stack([x / w, y / h, np.full_like(x, 0.25)], -1)
    return rgb


@pytest.fixture
def standin_core(monkeypatch):
    """core.render.render replaced by a painter that records how it was called."""
    from volcache.core import render as core_render
    from volcache.core.errors import Cancelled
    calls = []

    def fake(scene, settings=None, progress=None, cancel=None, preview=None):
        settings.validate()
        calls.append(dict(scene=scene, settings=settings, progress=progress, cancel=cancel))
        for f in (0.0, 0.5, 1.0):
            if cancel is not None and cancel():
                raise Cancelled()
            if progress is not None:
                progress(f, "rendering")
        rgb = painted(scene.height, scene.width)
        layers = {"Combined": np.concatenate([rgb, np.ones_like(rgb[..., :1])], -1),
                  "Surface": rgb * 0.5, "VolumeSingle": rgb * 0.3, "VolumeMultiple": rgb * 0.2}
        return core_render.RenderResult(layers=layers, stats={"spp": settings.spp},
                                        warnings=["stand-in warning"])

    monkeypatch.setattr(core_render, "render", fake)
    return calls


# --------------------------------------------------------------------------- plumbing

def test_engine_fills_the_render_result_upright_with_all_passes(registered, standin_core, tmp_path):
    bpy = registered
    sc = tiny_scene(bpy)
    sc.render.engine = "VOLCACHE"
    sc.volcache.samples, sc.volcache.seed = 3, 11
    sc.render.filepath = str(tmp_path / "engine.exr")
    assert bpy.ops.render.render(write_still=True) == {'FINISHED'}
    (call,) = standin_core
    assert (call["settings"].spp, call["settings"].seed) == (3, 11)
    assert call["cancel"] is not None and call["cancel"]() is False
    assert (call["scene"].width, call["scene"].height) == (W, H)
    layers = read_passes(tmp_path / "engine.exr")
    want = painted(H, W)
    np.testing.assert_allclose(layers["Combined"][..., :3], want, atol=1e-6)
    for name, k in (("Surface", 0.5), ("VolumeSingle", 0.3), ("VolumeMultiple", 0.2)):
        np.testing.assert_allclose(layers[name], want * k, atol=1e-6)


@pytest.mark.parametrize("crop", [False, True])
def test_engine_render_region(registered, standin_core, tmp_path, crop):
    """With Render Region on, the region of the full-frame image lands where
    Blender puts it (whole frame saved with the rest black, or cropped)."""
    bpy = registered
    sc = tiny_scene(bpy)
    sc.render.engine = "VOLCACHE"
    r = sc.render
    r.use_border, r.use_crop_to_border = True, crop
    r.border_min_x, r.border_max_x, r.border_min_y, r.border_max_y = 0.25, 0.75, 0.5, 1.0
    r.filepath = str(tmp_path / "region.exr")
    bpy.ops.render.render(write_still=True)
    got = read_passes(tmp_path / "region.exr")["Combined"][..., :3]
    want = painted(H, W)[0:H // 2, W // 4:3 * W // 4]  # top half, middle columns
    if crop:
        np.testing.assert_allclose(got, want, atol=1e-6)
    else:
        np.testing.assert_allclose(got[0:H // 2, W // 4:3 * W // 4], want, atol=1e-6)
        assert np.all(got[H // 2:] == 0) and np.all(got[:, :W // 4] == 0)


def test_operator_writes_exr_and_loads_the_image(registered, standin_core, tmp_path):
    bpy = registered
    from volcache.core.exr import read_exr
    tiny_scene(bpy)
    out = tmp_path / "sub" / "op"  # folder made, '.exr' added
    assert bpy.ops.volcache.render(filepath=str(out)) == {'FINISHED'}
    layers = read_exr(str(out) + ".exr")
    assert set(layers) == {"Combined", "Surface", "VolumeSingle", "VolumeMultiple"}
    np.testing.assert_allclose(layers["Combined"][..., :3], painted(H, W), atol=1e-6)
    img = next(i for i in bpy.data.images if i.filepath and os.path.samefile(
        bpy.path.abspath(i.filepath), str(out) + ".exr"))
    assert img.type == "MULTILAYER"  # passes selectable in the Image Editor


def test_relative_default_path_is_next_to_the_blend(registered, standin_core, tmp_path):
    bpy = registered
    tiny_scene(bpy)
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert bpy.context.scene.volcache.filepath == "//volcache.exr"
    assert bpy.ops.volcache.render() == {'FINISHED'}
    assert (tmp_path / "volcache.exr").is_file()
    assert bpy.ops.volcache.render(filepath="//renders/out.exr") == {'FINISHED'}
    assert (tmp_path / "renders" / "out.exr").is_file()


def test_unwritable_output_path_is_a_clear_error(registered, standin_core, tmp_path):
    bpy = registered
    tiny_scene(bpy)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(RuntimeError, match="VolCache cannot write .*cannot make the folder"):
        bpy.ops.volcache.render(filepath=str(blocker / "out.exr"))
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.volcache.render(filepath=str(tmp_path) + os.sep)
    assert standin_core == []  # refused before rendering
    assert sorted(os.listdir(tmp_path)) == ["a_file"]


def test_write_failure_after_rendering_is_reported(registered, standin_core, tmp_path, monkeypatch):
    """A write that fails late (disk full, permissions) still gives the message."""
    bpy = registered
    from volcache.core.errors import SceneError
    from volcache.operators import render as op_render
    tiny_scene(bpy)

    def failing(*a, **k):
        raise SceneError("cannot write 'x.exr': No space left on device")
    monkeypatch.setattr(op_render, "write_exr", failing)
    with pytest.raises(RuntimeError, match="No space left on device"):
        bpy.ops.volcache.render(filepath=str(tmp_path / "x.exr"))


def test_unavailable_method_is_refused_by_engine_and_operator(registered, standin_core, tmp_path):
    bpy = registered
    from volcache.volcache_addon import properties
    sc = tiny_scene(bpy)
    unavailable = [m for m in properties.CACHE_METHODS if not properties.method_available(m)]
    if not unavailable:
        pytest.skip("every method is available")
    sc.volcache.method = unavailable[0]
    sc.render.engine = "VOLCACHE"
    sc.render.filepath = str(tmp_path / "e.exr")
    with pytest.raises(RuntimeError, match="not available yet"):
        bpy.ops.render.render(write_still=True)
    with pytest.raises(RuntimeError, match="not available yet"):
        bpy.ops.volcache.render(filepath=str(tmp_path / "o.exr"))
    with pytest.raises(RuntimeError, match="not available yet"):
        bpy.ops.volcache.build_cache()
    assert not os.listdir(tmp_path) and standin_core == []


@pytest.mark.parametrize("how", ["engine", "operator"])
def test_bad_scene_gives_the_export_message_and_no_file(registered, standin_core, tmp_path, how):
    bpy = registered
    sc = tiny_scene(bpy)
    make_heterogeneous(bpy)
    out = tmp_path / "bad.exr"
    with pytest.raises(RuntimeError) as e:
        if how == "engine":
            sc.render.engine = "VOLCACHE"
            sc.render.filepath = str(out)
            bpy.ops.render.render(write_still=True)
        else:
            bpy.ops.volcache.render(filepath=str(out))
    msg = str(e.value)
    assert "Fog" in msg and "linked" in msg  # names the material and what is wrong
    assert "Traceback" not in msg and "unexpectedly" not in msg
    assert not out.exists() and standin_core == []


@pytest.mark.parametrize("how", ["engine", "operator"])
def test_no_camera(registered, standin_core, tmp_path, how):
    bpy = registered
    sc = tiny_scene(bpy)
    sc.camera = None
    bpy.data.objects.remove(bpy.data.objects["Cam"])
    out = tmp_path / "nocam.exr"
    with pytest.raises(RuntimeError, match="(?i)no camera"):
        if how == "engine":
            sc.render.engine = "VOLCACHE"
            sc.render.filepath = str(out)
            bpy.ops.render.render(write_still=True)
        else:
            bpy.ops.volcache.render(filepath=str(out))
    assert not out.exists()


def test_cancelled_job_writes_nothing(registered, standin_core, tmp_path):
    bpy = registered
    from volcache.operators.render import prepare_job
    tiny_scene(bpy)
    job = prepare_job(bpy.context, str(tmp_path / "c.exr"))
    job.cancel_event.set()  # what Esc does in the modal operator
    job.run()
    assert job.cancelled and job.result is None and job.error is None
    assert not (tmp_path / "c.exr").exists()
    job = prepare_job(bpy.context, str(tmp_path / "d.exr"))
    job.run()  # the worker's code path, here on this thread
    assert job.done.is_set() and job.error is None and (tmp_path / "d.exr").is_file()
    assert job.fraction == 1.0


def test_engine_shows_previews_when_the_core_offers_them(registered, monkeypatch, tmp_path):
    """If core.render.render takes a `preview` callable, the engine passes one
    and copies each preview into the Render Result (a wrong shape is ignored)."""
    bpy = registered
    from volcache.core import render as core_render
    seen = []

    def with_preview(scene, settings=None, progress=None, cancel=None, preview=None):
        rgb = painted(scene.height, scene.width)
        rgba = np.concatenate([rgb, np.ones_like(rgb[..., :1])], -1)
        preview(rgba * 0.5)
        preview(np.zeros((2, 2, 4), np.float32))  # wrong size (and throttled): no harm
        seen.append(preview)
        return core_render.RenderResult(layers={"Combined": rgba})

    monkeypatch.setattr(core_render, "render", with_preview)
    sc = tiny_scene(bpy)
    sc.render.engine = "VOLCACHE"
    sc.render.filepath = str(tmp_path / "p.exr")
    bpy.ops.render.render(write_still=True)
    assert len(seen) == 1 and callable(seen[0])
    np.testing.assert_allclose(read_passes(tmp_path / "p.exr")["Combined"][..., :3],
                               painted(H, W), atol=1e-6)


def test_progress_relay_forwards_only_on_its_own_thread():
    import threading
    from volcache.volcache_addon.engine import ProgressRelay
    seen, images = [], []
    relay = ProgressRelay(lambda f, p: seen.append((f, p)), images.append, interval=0.0)
    relay(0.25, "rendering")
    t = threading.Thread(target=relay, args=(0.5, "rendering"))
    t.start()
    t.join()
    relay(1.0, "rendering", image="img")
    assert seen == [(0.25, "rendering"), (1.0, "rendering")] and images == ["img"]
    assert relay.fraction == 1.0


# --------------------------------------------------------------------------- the real core

@pytest.fixture
def path_tracer():
    try:
        from volcache.core.integrators import path_tracer  # noqa: F401
        from volcache.core import media  # noqa: F401  (the tracer's own dependency)
    except ImportError as e:
        pytest.skip(f"path tracer not available yet: {e}")


def _core_reference(bpy, seed, spp):
    from volcache.core.render import render
    from volcache.volcache_addon.export import export_scene
    from volcache.volcache_addon.properties import to_render_settings
    sc = bpy.context.scene
    scene = export_scene(bpy.context.evaluated_depsgraph_get(), sc)
    return render(scene, to_render_settings(sc.volcache, seed=seed, spp=spp)).layers


def test_engine_matches_core(registered, path_tracer, tmp_path):
    bpy = registered
    sc = tiny_scene(bpy)
    sc.render.engine = "VOLCACHE"
    sc.volcache.samples, sc.volcache.seed = 4, 5
    sc.render.filepath = str(tmp_path / "engine.exr")
    bpy.ops.render.render(write_still=True)
    got = read_passes(tmp_path / "engine.exr")["Combined"]
    want = _core_reference(bpy, 5, 4)["Combined"]
    assert got.shape == (H, W, 4) and np.isfinite(want).all() and want[..., :3].max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_operator_matches_core(registered, path_tracer, tmp_path):
    bpy = registered
    from volcache.core.exr import read_exr
    sc = tiny_scene(bpy)
    sc.volcache.samples, sc.volcache.seed = 4, 9
    bpy.ops.volcache.render(filepath=str(tmp_path / "op.exr"))
    got = read_exr(str(tmp_path / "op.exr"))
    want = _core_reference(bpy, 9, 4)
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5, atol=1e-6)


def test_modal_operator_cancels_on_esc_and_finishes_on_timer(registered, monkeypatch, tmp_path):
    """The UI path without a UI: invoke's worker thread runs the job while
    modal() gets TIMER events; Esc sets the cancel event, the core stops,
    the operator ends CANCELLED with nothing written. A second run without
    Esc finishes and writes the file."""
    import threading
    import time
    from types import SimpleNamespace
    bpy = registered
    from volcache.core import render as core_render
    from volcache.core.errors import Cancelled
    from volcache.operators import render as op_render
    started = threading.Event()

    def slow(scene, settings=None, progress=None, cancel=None):
        started.set()
        for i in range(60):  # ~0.6 s unless cancelled
            if cancel():
                raise Cancelled()
            progress(i / 60, "rendering")
            time.sleep(0.01)
        rgba = np.ones((scene.height, scene.width, 4), np.float32)
        return core_render.RenderResult(layers={"Combined": rgba})

    monkeypatch.setattr(core_render, "render", slow)
    tiny_scene(bpy)
    Op = op_render.VOLCACHE_OT_render
    reports = []
    wm = bpy.context.window_manager

    def event(**kw):  # a stand-in with only what bpy.types.Event really has
        assert set(kw) <= set(bpy.types.Event.bl_rna.properties.keys()), kw
        return SimpleNamespace(**kw)

    def run(path, esc):
        job = op_render.prepare_job(bpy.context, str(path))
        timer = object()
        me = SimpleNamespace(_job=job, _timer=timer, report=lambda kind, msg: reports.append((kind, msg)))
        me._status = lambda ctx: Op._status(me, ctx)
        me._cleanup = lambda ctx: None
        ctx = SimpleNamespace(window_manager=wm, workspace=None, scene=bpy.context.scene, screen=None)
        threading.Thread(target=job.run, daemon=True).start()
        started.wait(5)
        if esc:
            assert Op.modal(me, ctx, event(type='ESC', value='PRESS')) == {'RUNNING_MODAL'}
            assert job.cancel_event.is_set()
        # other events pass through to the UI
        assert Op.modal(me, ctx, event(type='MOUSEMOVE', value='NOTHING')) == {'PASS_THROUGH'}
        tick = event(type='TIMER', value='NOTHING')
        for _ in range(1000):  # a hang guard, not a timing check
            r = Op.modal(me, ctx, tick)
            if r != {'RUNNING_MODAL'}:
                return r
            time.sleep(0.01)
        raise AssertionError("the job never finished")

    assert run(tmp_path / "esc.exr", esc=True) == {'CANCELLED'}
    assert not (tmp_path / "esc.exr").exists()
    assert any("cancelled" in m for _, m in reports)
    started.clear()
    assert run(tmp_path / "done.exr", esc=False) == {'FINISHED'}
    assert (tmp_path / "done.exr").is_file()


def test_command_line_style_render_of_a_saved_blend(registered, tmp_path):
    """What `blender -b scene.blend --python-expr "bpy.ops.volcache.render(filepath='//out.exr')"`
    and `blender -b scene.blend -E VOLCACHE -f 1` do, in a fresh process with
    the bpy module: open the file, render with the operator, then with the
    engine as an animation of frame 1."""
    import subprocess
    import sys
    bpy = registered
    sc = tiny_scene(bpy, width=12, height=8)
    sc.volcache.samples = 2
    sc.render.filepath = "//frame_"
    sc.frame_start = sc.frame_end = 1
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    script = (
        "import sys, bpy, volcache\n"
        "volcache.register()\n"
        "bpy.ops.wm.open_mainfile(filepath=sys.argv[1])\n"
        "assert bpy.context.scene.volcache.samples == 2\n"
        "bpy.ops.volcache.render(filepath='//out.exr')\n"
        "bpy.context.scene.render.engine = 'VOLCACHE'\n"
        "bpy.ops.render.render(animation=True)\n")
    try:
        from volcache.core.integrators import path_tracer  # noqa: F401
    except ImportError:
        pytest.skip("path tracer not available yet")
    r = subprocess.run([sys.executable, "-c", script, str(blend)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    from volcache.core.exr import read_exr
    assert read_exr(str(tmp_path / "out.exr"))["Combined"].shape == (8, 12, 4)
    assert read_passes(tmp_path / "frame_0001.exr")["Combined"].shape == (8, 12, 4)


def test_compositor_sees_the_volcache_passes(registered):
    """update_render_passes: a Render Layers node offers the core's layers."""
    bpy = registered
    sc = bpy.context.scene
    sc.render.engine = "VOLCACHE"
    tree = bpy.data.node_groups.new("volcache_passes_test", "CompositorNodeTree")
    try:
        sc.compositing_node_group = tree
        node = tree.nodes.new("CompositorNodeRLayers")
        node.scene = sc
        outputs = {o.name for o in node.outputs if o.enabled}
        assert {"Image", "Surface", "VolumeSingle", "VolumeMultiple"} <= outputs
    finally:
        sc.compositing_node_group = None
        bpy.data.node_groups.remove(tree)


def test_operator_exr_is_named_after_the_view_layer(registered, standin_core, tmp_path):
    bpy = registered
    from volcache.core.exr import read_exr
    tiny_scene(bpy)
    bpy.context.view_layer.name = "Fog Layer.001"
    bpy.ops.volcache.render(filepath=str(tmp_path / "vl.exr"))
    assert set(read_exr(str(tmp_path / "vl.exr"), view_layer="Fog Layer.001")) >= {"Combined"}


def test_build_cache_writes_the_records_and_shows_them(registered, tmp_path):
    """Build Cache places records with the core (no image), writes the cache
    file, and the Empties it shows are those records."""
    bpy = registered
    from volcache.core.records import load_cache
    sc = tiny_scene(bpy, width=12, height=8)
    sc.cycles.volume_bounces = 2  # Cycles' default 0 would mean no multiple scattering
    props = sc.volcache
    props.method = "CACHE2_ANISO"
    props.directions = 256
    props.cache_path = str(tmp_path / "cache.npz")
    props.show_records = True
    bpy.ops.volcache.build_cache()
    caches, meta = load_cache(tmp_path / "cache.npz")
    assert meta["method"] == "cache2-aniso"
    assert len(caches["single"]) > 0 and len(caches["multiple"]) > 0
    for kind in ("single", "multiple"):
        coll = bpy.data.collections[f"VolCache {kind.capitalize()}"]
        shown = np.array([tuple(o.location) for o in coll.objects])
        expect = caches[kind].position
        assert len(shown) == min(len(expect), props.max_records)
        # every Empty sits on a record (Blender stores locations in float32)
        nearest = np.linalg.norm(shown[:, None] - expect[None], axis=-1).min(axis=1)
        assert nearest.max() < 1e-5
    assert sorted(os.listdir(tmp_path)) == ["cache.npz"]
