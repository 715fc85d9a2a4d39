"""Reading a .blend without the Blender UI (the command line's way in).

`load_blend(path) -> core Scene` opens the file in the bpy module
(`wm.open_mainfile`, which replaces whatever was loaded), switches its
viewport settings to the render ones, evaluates the depsgraph and exports it
with `export.export_scene`.

Why the switch: `bpy.context.evaluated_depsgraph_get()` is a VIEWPORT
depsgraph (viewport subdivision levels, objects hidden in the viewport left
out), while Cycles renders a RENDER one. bpy offers no way to build a render
depsgraph outside a render, so the loaded copy (never saved) gets its viewport
settings overwritten by the render settings first: modifier visibility and
levels, curve and metaball resolutions, particle counts, simplify, object and
collection visibility. Geometry nodes that branch on "Is Viewport" still see
the viewport.
"""

from __future__ import annotations

import os

from ..core.errors import SceneError

_BLEND_MAGIC = (b"BLENDER", b"\x28\xb5\x2f\xfd", b"\x1f\x8b")  # plain, zstd, gzip


def _check_path(path):
    if not os.path.exists(path):
        raise SceneError(f"'{path}' does not exist (expected a .blend file)")
    if os.path.isdir(path):
        raise SceneError(f"'{path}' is a folder, not a .blend file")
    with open(path, "rb") as f:
        head = f.read(8)
    if not head.startswith(_BLEND_MAGIC):
        raise SceneError(f"'{path}' is not a .blend file (it does not start like one)")


def _set(obj, attr, value):
    try:
        if getattr(obj, attr) != value:
            setattr(obj, attr, value)
    except (AttributeError, TypeError, ValueError, RuntimeError):
        pass


def use_render_settings(bpy, scene=None, view_layer=None):
    """Overwrite the viewport settings of the loaded data with the render
    ones, so that the (viewport) evaluated depsgraph matches what Cycles
    renders. Changes the loaded data: do not save it afterwards."""
    scene = scene or bpy.context.scene
    view_layer = view_layer or bpy.context.view_layer
    r = scene.render
    if r.use_simplify:
        _set(r, "simplify_subdivision", r.simplify_subdivision_render)
        _set(r, "simplify_child_particles", r.simplify_child_particles_render)
    for ob in bpy.data.objects:
        _set(ob, "hide_viewport", ob.hide_render)
        _set(ob, "show_instancer_for_viewport", ob.show_instancer_for_render)
        for m in ob.modifiers:
            _set(m, "show_viewport", m.show_render)
            if m.type in ("SUBSURF", "MULTIRES"):
                _set(m, "levels", m.render_levels)
        for ps in getattr(ob, "particle_systems", ()):
            st = ps.settings
            _set(st, "display_percentage", 100)
            if hasattr(st, "rendered_child_count"):
                _set(st, "child_percent", st.rendered_child_count)
    for cu in bpy.data.curves:
        if getattr(cu, "render_resolution_u", 0) > 0:
            _set(cu, "resolution_u", cu.render_resolution_u)
        if getattr(cu, "render_resolution_v", 0) > 0:
            _set(cu, "resolution_v", cu.render_resolution_v)
    for mb in bpy.data.metaballs:
        _set(mb, "resolution", mb.render_resolution)
    for col in bpy.data.collections:
        _set(col, "hide_viewport", col.hide_render)

    def unhide(lc):
        _set(lc, "hide_viewport", False)
        for ch in lc.children:
            unhide(ch)

    unhide(view_layer.layer_collection)
    for ob in view_layer.objects:
        try:
            if ob.hide_get(view_layer=view_layer):
                ob.hide_set(False, view_layer=view_layer)
        except RuntimeError:
            pass


def _names(coll):
    return ", ".join(f"'{x.name}'" for x in coll) or "none"


def _find(coll, name, what, owner):
    item = coll.get(name)
    if item is None:
        raise SceneError(f"{owner} has no {what} '{name}' (its {what}s: {_names(coll)})")
    return item


def _activate(bpy, attr, what, item):
    """Make `item` the context's `attr` through the window (which the bpy
    module has even in the background), as Blender's `-S` does for scenes."""
    if item == getattr(bpy.context, attr):
        return
    if bpy.context.window is None:
        raise SceneError(f"cannot switch to {what} '{item.name}' without a Blender window; "
                         f"make it the active {what} and save the file")
    setattr(bpy.context.window, attr, item)


def _choose(bpy, path, scene_name, view_layer_name):
    """Make the named scene and view layer the context's; None keeps the
    file's active one."""
    if scene_name is not None:
        _activate(bpy, "scene", "scene", _find(bpy.data.scenes, scene_name, "scene", f"'{path}'"))
    if view_layer_name is not None:
        sc = bpy.context.scene
        _activate(bpy, "view_layer", "view layer",
                  _find(sc.view_layers, view_layer_name, "view layer", f"scene '{sc.name}'"))


def load_blend(path, scene=None, view_layer=None):
    """The core Scene of the .blend at `path`: of its scene named `scene` and
    that scene's view layer named `view_layer` (None: the active ones), with
    render settings. Raises SceneError for a missing file, something that is
    not a .blend, a scene or view layer it does not have, or what the export
    does not support."""
    path = os.path.abspath(os.fspath(path))
    _check_path(path)
    import bpy

    try:
        bpy.ops.wm.open_mainfile(filepath=path, load_ui=False)
    except RuntimeError as e:
        raise SceneError(f"Blender could not open '{path}': {str(e).strip()}") from None
    from .export import export_scene

    _choose(bpy, path, scene, view_layer)
    use_render_settings(bpy)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    depsgraph.update()
    scene = export_scene(depsgraph, bpy.context.scene)
    scene.name = os.path.splitext(os.path.basename(path))[0]
    return scene
