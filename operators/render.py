"""`volcache.render` and `volcache.build_cache`.

`execute` renders synchronously (background mode, scripts, tests: Blender
runs `execute` for 'INVOKE_DEFAULT' in background mode too). `invoke` from
the UI exports the scene on the main thread, then renders in a worker thread
while a timer drives the progress bar and the status text; Esc cancels. The
worker (`RenderJob.run`) never touches bpy: it gets the exported core scene
and plain settings, and hands back the core's result or an error message.

The scene comes from `context.evaluated_depsgraph_get()`, which is the
VIEWPORT depsgraph (viewport subdivision levels); Blender has no Python API
for a render-mode depsgraph outside a RenderEngine, so F12 with the VolCache
engine is the way to get render-level geometry.
"""

import dataclasses
import os
import threading
import time
import traceback

import bpy
from bpy.props import StringProperty

from ..core import render as core_render
from ..core.errors import Cancelled, SceneError
from ..volcache_addon import properties, records_view, result_image


def export_current(context):
    try:
        from ..volcache_addon.export import export_scene
    except ImportError as e:
        raise SceneError(f"VolCache's scene export is missing ({e})") from None
    return export_scene(context.evaluated_depsgraph_get(), context.scene)


def write_exr(path, layers, view_layer, metadata=None):
    from ..core.exr import write_exr as _write
    return _write(path, layers, view_layer=view_layer, metadata=metadata)


def output_path(path):
    """The absolute output path; '.exr' is appended when no extension is given."""
    if not path:
        raise SceneError("VolCache: no output file is set (Render Properties > VolCache > Output)")
    p = result_image.abspath(path)
    if os.path.isdir(p) or path.endswith(("/", os.sep)):
        raise SceneError(f"VolCache output '{path}' is a folder; give a file name ending in .exr")
    if not os.path.splitext(p)[1]:
        p += ".exr"
    return p


class RenderJob:
    """Everything the worker needs, prepared on the main thread."""

    def __init__(self, scene, settings, path, view_layer):
        self.scene = scene
        self.settings = settings
        self.path = path
        self.view_layer = view_layer
        self.cancel_event = threading.Event()
        self.fraction = 0.0
        self.phase = "starting"
        self.result = None
        self.error = None
        self.cancelled = False
        self.seconds = 0.0
        self.done = threading.Event()
        self.on_progress = None  # called only in the thread that made the job
        self._thread = threading.get_ident()

    def progress(self, fraction, phase="rendering", *args, **kw):
        self.fraction = float(fraction)
        self.phase = phase
        if self.on_progress is not None and threading.get_ident() == self._thread:
            self.on_progress(self.fraction, phase)

    def run(self):
        """Render and write the EXR. No bpy in here: runs in a worker thread."""
        t0 = time.perf_counter()
        try:
            result = core_render.render(self.scene, self.settings, progress=self.progress,
                                        cancel=self.cancel_event.is_set)
            self.phase = "writing"
            if self.cancel_event.is_set():
                raise Cancelled()
            meta = {"volcache_settings": dataclasses.asdict(self.settings)}
            write_exr(self.path, result.layers, self.view_layer, metadata=meta)
            self.result = result
        except Cancelled:
            self.cancelled = True
        except SceneError as e:
            self.error = str(e)
        except Exception as e:
            traceback.print_exc()
            self.error = f"VolCache failed unexpectedly: {type(e).__name__}: {e}"
        finally:
            self.seconds = time.perf_counter() - t0
            self.done.set()


def prepare_job(context, filepath):
    """Export and check everything on the main thread. Raises SceneError."""
    bl_scene = context.scene
    props = bl_scene.volcache
    settings = properties.to_render_settings(props)
    path = output_path(filepath or props.filepath)
    scene = export_current(context)
    folder = os.path.dirname(path)
    try:  # as Blender's own render output does, make missing folders
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise SceneError(f"VolCache cannot write '{path}': cannot make the folder "
                         f"'{folder}' ({e.strerror or e})") from None
    if not os.access(folder, os.W_OK):
        raise SceneError(f"VolCache cannot write '{path}': the folder '{folder}' is not writable")
    view_layer = getattr(context, "view_layer", None)
    return RenderJob(scene, settings, path, result_image.view_layer_name(bl_scene, view_layer))


def finish_job(op, context, job):
    """Report the outcome and show the image (main thread). Returns the
    operator's return set."""
    for w in getattr(job.scene, "warnings", ()) or ():
        op.report({'WARNING'}, w)
    if job.error:
        op.report({'ERROR'}, job.error)
        return {'CANCELLED'}
    if job.cancelled or job.result is None:
        op.report({'WARNING'}, "VolCache render cancelled; nothing was written")
        return {'CANCELLED'}
    for w in getattr(job.result, "warnings", ()) or ():
        if w not in (getattr(job.scene, "warnings", ()) or ()):  # the core repeats them
            op.report({'WARNING'}, w)
    try:
        img = result_image.load_image(job.path)
        result_image.show_in_image_editor(context, img)
    except RuntimeError as e:  # the file is written; showing it is a bonus
        op.report({'WARNING'}, f"VolCache wrote '{job.path}' but could not load it: {e}")
    records = getattr(job.result, "records", None)
    if records and context.scene.volcache.show_records:
        show_record_dict(op, context.scene, records, context.scene.volcache.max_records)
    s = job.scene
    op.report({'INFO'}, f"VolCache wrote '{job.path}' ({s.width}x{s.height}, "
                        f"{job.seconds:.1f} s)")
    return {'FINISHED'}


def show_record_dict(op, scene, caches, max_count):
    """Empties for each cache in `caches` ({"single": Records, ...}); reports
    how many are shown."""
    parts = []
    sub = False
    for kind in ("single", "multiple"):
        if kind in caches and caches[kind] is not None:
            shown, total = records_view.show_records(scene, kind, caches[kind], max_count)
            parts.append(f"{shown} of {total} {kind}" if shown < total else f"{total} {kind}")
            sub |= shown < total
    msg = "VolCache: showing " + (" and ".join(parts) or "no") + " records"
    if sub:
        msg += f" (an even subset: at most {max_count} per cache, see Max Empties)"
    op.report({'INFO'}, msg)
    return parts


class VOLCACHE_OT_render(bpy.types.Operator):
    bl_idname = "volcache.render"
    bl_label = "VolCache Render"
    bl_description = ("Render the scene with VolCache's settings and write the "
                      "multilayer OpenEXR (Combined, Surface, VolumeSingle, VolumeMultiple)")
    bl_options = {'REGISTER'}

    filepath: StringProperty(
        name="File Path", subtype='FILE_PATH', options=properties.path_options('SKIP_SAVE'),
        description="EXR file to write; empty uses the Output setting of the scene")

    _job = None
    _timer = None
    running = False  # one modal render at a time

    @classmethod
    def poll(cls, context):
        return context.scene is not None and not VOLCACHE_OT_render.running

    def execute(self, context):
        try:
            job = prepare_job(context, self.filepath)
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        wm = context.window_manager
        wm.progress_begin(0, 100)
        job.on_progress = lambda f, phase: wm.progress_update(100 * f)
        try:
            job.run()
        finally:
            wm.progress_end()
        return finish_job(self, context, job)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            job = prepare_job(context, self.filepath)
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self._job = job
        VOLCACHE_OT_render.running = True
        wm = context.window_manager
        try:
            wm.progress_begin(0, 100)
            self._timer = wm.event_timer_add(0.1, window=context.window)
            wm.modal_handler_add(self)
            threading.Thread(target=job.run, name="volcache-render", daemon=True).start()
            self._status(context)
        except Exception:
            self._cleanup(context)  # never leave the operator locked (poll False)
            raise
        return {'RUNNING_MODAL'}

    def _status(self, context):
        job = self._job
        text = (f"VolCache: {job.phase} {100 * job.fraction:.0f}%  (Esc to cancel)"
                if not job.cancel_event.is_set() else "VolCache: cancelling...")
        if context.workspace is not None:
            context.workspace.status_text_set(text)

    def modal(self, context, event):
        job = self._job
        if event.type == 'ESC' and event.value == 'PRESS':
            job.cancel_event.set()
            self._status(context)
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':  # (Event has no timer field: any tick polls the job)
            return {'PASS_THROUGH'}
        if not job.done.is_set():
            context.window_manager.progress_update(100 * job.fraction)
            self._status(context)
            return {'RUNNING_MODAL'}
        self._cleanup(context)
        return finish_job(self, context, job)

    def cancel(self, context):  # Blender closing the window/file mid-render
        if self._job is not None:
            self._job.cancel_event.set()
            self._job.done.wait(5.0)
        self._cleanup(context)

    def _cleanup(self, context):
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        VOLCACHE_OT_render.running = False


class VOLCACHE_OT_build_cache(bpy.types.Operator):
    bl_idname = "volcache.build_cache"
    bl_label = "Build VolCache Cache"
    bl_description = ("Place and compute the cache records only (no image) and save "
                      "them to the Cache File, for inspection with Show Records")
    bl_options = {'REGISTER'}

    def execute(self, context):
        props = context.scene.volcache
        if props.method not in properties.CACHE_METHODS:
            self.report({'ERROR'}, "Build Cache needs a cache method: choose one of the "
                                   "cache methods in Render Properties > VolCache > Method")
            return {'CANCELLED'}
        from ..core import render as core_render
        from ..core.errors import Cancelled
        from ..core.records import save_cache
        try:
            settings = properties.to_render_settings(props)
            path = result_image.abspath(props.cache_path)
            scene = export_current(context)
            wm = context.window_manager
            wm.progress_begin(0, 100)
            try:
                result = core_render.place_records(
                    scene, settings, progress=lambda f, phase="": wm.progress_update(100 * f))
            finally:
                wm.progress_end()
            save_cache(path, result.records, dict(result.cache_meta or {},
                                                  scene=context.scene.name))
        except Cancelled:
            self.report({'WARNING'}, "VolCache: Build Cache cancelled; nothing was written")
            return {'CANCELLED'}
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        counts = ", ".join(f"{len(r)} {k}" for k, r in result.records.items())
        self.report({'INFO'}, f"VolCache: {counts} records written to '{path}'")
        if props.show_records:
            show_record_dict(self, context.scene, result.records, props.max_records)
        return {'FINISHED'}


classes = (VOLCACHE_OT_render, VOLCACHE_OT_build_cache)
