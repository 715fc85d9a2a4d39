"""`volcache.apply_preset`: the render settings set to one of the core's presets."""

import bpy
from bpy.props import EnumProperty

from ..core import render as core_render
from ..core.errors import SceneError
from ..volcache_addon import properties

DESCRIPTIONS = {
    "fast": ("Fast", "The fastest route to a clean image on the sample scenes: Second-Order "
             "Cache, Anisotropic, lamps sampled along the camera rays (Direct), 4 surface "
             "paths, cache lookups every 4th step, 256 directions, 16 samples"),
}


class VOLCACHE_OT_apply_preset(bpy.types.Operator):
    bl_idname = "volcache.apply_preset"
    bl_label = "Apply VolCache Preset"
    bl_description = "Set the VolCache render settings to a preset (other settings are kept)"
    bl_options = {'REGISTER', 'UNDO'}

    preset: EnumProperty(
        name="Preset",
        items=[(k, *DESCRIPTIONS[k]) for k in sorted(core_render.PRESETS)],
        description="Which settings to apply")

    def execute(self, context):
        try:
            properties.apply_preset(context.scene.volcache, self.preset)
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        self.report({'INFO'}, f"VolCache: {DESCRIPTIONS[self.preset][0]} settings applied")
        return {'FINISHED'}


classes = (VOLCACHE_OT_apply_preset,)
