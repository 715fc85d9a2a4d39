"""The VolCache render engine: F12, `bpy.ops.render.render`, `blender -E VOLCACHE`.

Blender calls `render(depsgraph)` with the RENDER-mode depsgraph (render
subdivision levels, render visibility). The engine exports it, hands it to
`core.render.render` with a progress callable, a preview callable and
`test_break` as the cancel callable, and copies the core's layers into the
Render Result (Combined plus the Surface / VolumeSingle / VolumeMultiple
passes). While rendering, each preview (the Combined of the passes finished
so far) fills the Render Result's Combined, as Cycles' progressive display.

Nothing here raises into Blender: a user mistake (SceneError) becomes
`report({'ERROR'})` + `error_set()`, which Blender shows in the render window
and which makes `bpy.ops.render.render` raise RuntimeError with the message
in scripts; Esc (`test_break`) ends the render quietly with no result.
"""

import threading
import time
import traceback

import bpy

from ..core import render as core_render
from ..core.errors import Cancelled, SceneError
from . import properties, result_image

IMAGE_EVERY = 0.5   # seconds between Render Result updates from previews


def _export_scene(depsgraph, scene):
    try:
        from .export import export_scene
    except ImportError as e:  # a broken install, not a user mistake; name it
        raise SceneError(f"VolCache's scene export is missing ({e})") from None
    return export_scene(depsgraph, scene)


class ProgressRelay:
    """The core's `progress(fraction, phase)` and `preview(image)` (the
    method `preview`) for Blender: both forward only from the thread that
    created the relay (bpy is not thread-safe), progress not more often than
    `interval` seconds except for phase changes, images to `on_image` not
    more often than `image_interval` seconds. `relay(f, phase, image=img)`
    is progress and preview at once."""

    def __init__(self, on_progress, on_image=None, interval=0.2, image_interval=0.5):
        self.on_progress = on_progress
        self.on_image = on_image
        self.interval = interval
        self.image_interval = image_interval
        self.thread = threading.get_ident()
        self.fraction = 0.0
        self.phase = ""
        self._last = 0.0
        self._last_image = -float("inf")

    def __call__(self, fraction, phase="rendering", image=None):
        self.fraction = float(min(max(fraction, 0.0), 1.0))
        changed = phase != self.phase
        self.phase = phase
        if threading.get_ident() != self.thread:
            return
        now = time.monotonic()
        if changed or now - self._last >= self.interval or self.fraction >= 1.0:
            self._last = now
            self.on_progress(self.fraction, self.phase)
        if image is not None:
            self.preview(image)

    def preview(self, image):
        if threading.get_ident() != self.thread or self.on_image is None:
            return
        now = time.monotonic()
        if now - self._last_image >= self.image_interval:
            self._last_image = now
            self.on_image(image)


class VolCacheRenderEngine(bpy.types.RenderEngine):
    bl_idname = 'VOLCACHE'
    bl_label = "VolCache"
    bl_use_preview = False           # no material/light preview renders
    bl_use_postprocess = True        # compositing and sequencer apply as usual
    bl_use_shading_nodes_custom = False  # use the standard shader nodes
    bl_use_eevee_viewport = True     # Material Preview shading uses EEVEE

    def render(self, depsgraph):
        if self.is_preview:
            return
        result = None
        try:
            result = self._render(depsgraph)
        except Cancelled:
            self.update_stats("VolCache", "Cancelled")
        except SceneError as e:
            self._fail(str(e))
        except Exception as e:  # never let an exception escape into Blender
            traceback.print_exc()
            self._fail(f"VolCache failed unexpectedly: {type(e).__name__}: {e}")
        finally:
            if getattr(self, "_open_result", None) is not None:
                # only reached on failure/cancel: discard the partial result
                self.end_result(self._open_result, cancel=True)
                self._open_result = None
        return result

    def _fail(self, message):
        self.report({'ERROR'}, message)
        self.error_set(message)
        self.update_stats("VolCache", "Error")

    def _render(self, depsgraph):
        self._open_result = None
        bl_scene = depsgraph.scene
        props = bl_scene.volcache
        self.update_stats("VolCache", "Exporting scene")
        self.update_progress(0.0)
        settings = properties.to_render_settings(props)
        scene = _export_scene(depsgraph, bl_scene)
        for w in getattr(scene, "warnings", ()):
            self.report({'WARNING'}, w)
        if self.test_break():
            raise Cancelled()

        width, height = self.resolution_x, self.resolution_y
        if (scene.width, scene.height) != (width, height):
            raise SceneError(f"VolCache: the export gave {scene.width}x{scene.height} pixels "
                             f"but Blender renders {width}x{height}")

        for name, channels, chan_id, _ in result_image.EXTRA_PASSES:
            self.add_pass(name, channels, chan_id)
        result = self.begin_result(0, 0, width, height)
        self._open_result = result

        def on_progress(fraction, phase):
            self.update_progress(fraction)
            self.update_stats("VolCache", f"{phase.capitalize()} {100 * fraction:.0f}%")

        def on_image(image):
            try:
                result_image.fill_render_result(
                    result, self._crop({"Combined": image}, result, bl_scene))
                self.update_result(result)
            except (ValueError, TypeError):
                pass  # a preview of another shape: ignore, the final image follows

        relay = ProgressRelay(on_progress, on_image, image_interval=IMAGE_EVERY)
        relay(0.0, "rendering")
        t0 = time.perf_counter()
        out = core_render.render(scene, settings, progress=relay, cancel=self.test_break,
                                 preview=relay.preview)
        result_image.fill_render_result(result, self._crop(out.layers, result, bl_scene))
        self._open_result = None
        self.end_result(result)
        for w in getattr(out, "warnings", ()):
            if w not in scene.warnings:  # the core repeats the scene's warnings
                self.report({'WARNING'}, w)
        self.update_progress(1.0)
        self.update_stats("VolCache", f"Done in {time.perf_counter() - t0:.1f} s")

    @staticmethod
    def _crop(layers, result, bl_scene):
        """With Render Region on, Blender's result covers only the region;
        the core rendered the whole frame, so cut the region out (row 0 =
        top in the core, the region's y counts from the bottom)."""
        rw, rh = result.resolution_x, result.resolution_y
        out = {}
        for name, img in layers.items():
            h, w = img.shape[:2]
            if (w, h) == (rw, rh):
                out[name] = img
                continue
            r = bl_scene.render
            x0 = min(max(int(round(r.border_min_x * w)), 0), max(w - rw, 0))
            y0 = min(max(int(round(r.border_min_y * h)), 0), max(h - rh, 0))
            out[name] = img[h - y0 - rh:h - y0, x0:x0 + rw]
        return out

    def update_render_passes(self, scene=None, renderlayer=None):
        # What the compositor's Render Layers node offers for this engine.
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", 'COLOR')
        for name, channels, chan_id, kind in result_image.EXTRA_PASSES:
            self.register_pass(scene, renderlayer, name, channels, chan_id, kind)


classes = (VolCacheRenderEngine,)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
