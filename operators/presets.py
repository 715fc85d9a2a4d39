"""`volcache.apply_preset`: the render settings set to one of the core's presets."""

import bpy
from bpy.props import EnumProperty

from ..core import render as core_render
from ..core.errors import SceneError
from ..volcache_addon import properties

LABELS = {"fast": ("Fast", "The fastest route to a clean image on the sample scenes")}


def _description(name):
    """The preset's label text and what it sets, from the core's own values."""
    label, why = LABELS[name]
    sets = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in core_render.PRESETS[name].items())
    return label, f"{why}: {sets}"


class VOLCACHE_OT_apply_preset(bpy.types.Operator):
    bl_idname = "volcache.apply_preset"
    bl_label = "Apply VolCache Preset"
    bl_description = "Set the VolCache render settings to a preset (other settings are kept)"
    bl_options = {'REGISTER', 'UNDO'}

    preset: EnumProperty(
        name="Preset",
        items=[(k, *_description(k)) for k in sorted(core_render.PRESETS)],
        description="Which settings to apply")

    def execute(self, context):
        try:
            properties.apply_preset(context.scene.volcache, self.preset)
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"VolCache: {LABELS[self.preset][0]} settings applied")
        return {'FINISHED'}


classes = (VOLCACHE_OT_apply_preset,)
