"""VolCache's operators: render, build cache, show and clear records, presets."""

from . import presets, records, render

classes = render.classes + records.classes + presets.classes


def register():
    import bpy
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    import bpy
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
