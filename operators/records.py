"""`volcache.show_records` and `volcache.clear_records`: cache records as Empties."""

import os

import bpy
from bpy.props import StringProperty

from ..core.errors import SceneError
from ..volcache_addon import properties, records_view, result_image
from .render import show_record_dict


def load_cache(path):
    """`core.records.load_cache` with user-facing errors."""
    from ..core.records import load_cache as _load
    if not os.path.isfile(path):
        raise SceneError(f"VolCache: no cache file at '{path}'; build the cache first "
                         "(Build Cache) or set Cache File")
    caches, _meta = _load(path)
    return caches


class VOLCACHE_OT_show_records(bpy.types.Operator):
    bl_idname = "volcache.show_records"
    bl_label = "Show VolCache Records"
    bl_description = ("Show the records of the Cache File as sphere Empties shaped like "
                      "their valid regions (collections 'VolCache Single' and "
                      "'VolCache Multiple'), replacing earlier ones")
    bl_options = {'REGISTER', 'UNDO'}

    filepath: StringProperty(
        name="Cache File", subtype='FILE_PATH', options=properties.path_options('SKIP_SAVE'),
        description="Cache file to read; empty uses the scene's Cache File setting")

    def execute(self, context):
        props = context.scene.volcache
        try:
            caches = load_cache(result_image.abspath(self.filepath or props.cache_path))
            show_record_dict(self, context.scene, caches, props.max_records)
        except SceneError as e:
            self.report({'ERROR'}, str(e))
            return {'CANCELLED'}
        return {'FINISHED'}


class VOLCACHE_OT_clear_records(bpy.types.Operator):
    bl_idname = "volcache.clear_records"
    bl_label = "Clear VolCache Records"
    bl_description = "Delete the record Empties and their collections"
    bl_options = {'REGISTER', 'UNDO'}

    def execute(self, context):
        n = records_view.clear_records()
        self.report({'INFO'}, f"VolCache: removed {n} record Empties")
        return {'FINISHED'}


classes = (VOLCACHE_OT_show_records, VOLCACHE_OT_clear_records)
