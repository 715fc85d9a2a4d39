"""VolCache's panels, and the stock panels it reuses.

Stock panels: like Cycles (addons_core/cycles/ui.py, get_panels), VolCache
adds its engine id to the COMPAT_ENGINES of Blender's own panels that are
marked for 'BLENDER_RENDER' (format, frame range, output, color management,
camera, ...), minus those for features the core does not have. register()
remembers which sets it changed and unregister() undoes exactly that.

Own panels: the VolCache settings in Render Properties, and small Light,
Material and World panels, since the stock ones for those are per engine
(Cycles' own share one COMPAT_ENGINES set among all Cycles panels, so adding
VolCache there would show every Cycles panel).
"""

import bpy

from . import properties

ENGINE = 'VOLCACHE'
AUTO_SHELL_HINT = "Up to 0: sized per lamp"

# 'BLENDER_RENDER' panels that make no sense for VolCache.
EXCLUDE_PANELS = {
    'DATA_PT_camera_dof',           # no depth of field in the core
    'DATA_PT_camera_dof_aperture',
    'DATA_PT_falloff_curve',        # custom light falloff is not supported
    'DATA_PT_light',                # VOLCACHE_LIGHT_PT_light below shows more
    'NODE_DATA_PT_light',
    'DATA_PT_preview',              # no preview renders (bl_use_preview False)
    'MATERIAL_PT_preview',
    'VIEWLAYER_PT_filter',
    'VIEWLAYER_PT_layer_passes',    # the passes are fixed (Combined + 3 layers)
    'RENDER_PT_stereoscopy',        # one view only
    'RENDER_PT_freestyle',          # no line rendering
    'VIEWLAYER_PT_freestyle',
}

_compat_added = []  # panel classes whose COMPAT_ENGINES we added ENGINE to


def _excluded(name):
    return name in EXCLUDE_PANELS or name.startswith('VIEWLAYER_PT_freestyle')


def compat_panels():
    """Stock panels to show for VolCache. A subclass may share its parent's
    COMPAT_ENGINES set, so a set that any excluded panel uses is left alone."""
    panels = [p for p in bpy.types.Panel.__subclasses__()
              if isinstance(getattr(p, 'COMPAT_ENGINES', None), set)]
    blocked = {id(p.COMPAT_ENGINES) for p in panels if _excluded(p.__name__)}
    return [p for p in panels
            if 'BLENDER_RENDER' in p.COMPAT_ENGINES and not _excluded(p.__name__)
            and id(p.COMPAT_ENGINES) not in blocked]


class VolCachePanel:
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES


class VOLCACHE_RENDER_PT_main(VolCachePanel, bpy.types.Panel):
    bl_label = "VolCache"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.volcache
        layout.prop(props, "method")
        if not properties.method_available(props.method):
            box = layout.box()
            box.label(text=f"{properties.method_label(props.method)} is not available yet",
                      icon='ERROR')
            box.label(text="Rendering with it is refused; choose Path Tracing")
        row = layout.row(align=True)
        row.scale_y = 1.3
        row.operator("volcache.render", text="Render", icon='RENDER_STILL')
        row.operator("volcache.build_cache", text="Build Cache", icon='OUTLINER_DATA_LIGHTPROBE')
        layout.operator("volcache.apply_preset", text="Fast Settings",
                        icon='PRESET').preset = "fast"


class VOLCACHE_RENDER_PT_sampling(VolCachePanel, bpy.types.Panel):
    bl_label = "Sampling"
    bl_parent_id = "VOLCACHE_RENDER_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.volcache
        col = layout.column(align=True)
        col.prop(props, "samples")
        col.prop(props, "time_budget")
        col = layout.column(align=True)
        col.prop(props, "seed")
        col.prop(props, "threads")


class VOLCACHE_RENDER_PT_cache(VolCachePanel, bpy.types.Panel):
    bl_label = "Cache"
    bl_parent_id = "VOLCACHE_RENDER_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.volcache
        # Shown but inactive for path tracing, so users see what a cache needs.
        layout.active = props.method in properties.CACHE_METHODS
        col = layout.column(align=True)
        col.prop(props, "eps_single")
        col.prop(props, "eps_multiple")
        col = layout.column(align=True)
        col.prop(props, "directions")
        col = layout.column(align=True)
        col.prop(props, "single_scattering")
        sub = col.column()
        sub.active = props.single_scattering in ("DIRECT", "AUTO")
        sub.prop(props, "direct_samples")
        cached = props.single_scattering in ("CACHE", "AUTO")
        sub = col.column()
        sub.active = cached
        sub.prop(props, "near_light_direct")
        row = sub.row()
        row.active = cached and props.near_light_direct
        row.prop(props, "near_light")
        if props.near_light_direct and props.near_light == 0.0:
            # 0 is not "no distance": the shell is sized per lamp (core/light_shell.py)
            hint = sub.row()
            hint.active = cached
            hint.label(text=AUTO_SHELL_HINT)
        sub.prop(props, "light_clip")
        row = sub.row()
        row.active = cached and props.method != "CACHE1"
        row.prop(props, "outline_fill")
        col.prop(props, "cache_bounces")
        col.prop(props, "surface_paths")
        col = layout.column(align=True)
        col.prop(props, "march_step")
        col.prop(props, "march_stride")
        col = layout.column(align=True)
        col.prop(props, "radius_min")
        col.prop(props, "radius_max")
        col.prop(props, "error_floor")
        col.prop(props, "multiple_gradient")


class VOLCACHE_RENDER_PT_output(VolCachePanel, bpy.types.Panel):
    bl_label = "Output"
    bl_parent_id = "VOLCACHE_RENDER_PT_main"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.volcache
        layout.prop(props, "filepath")
        layout.prop(props, "cache_path")


class VOLCACHE_RENDER_PT_records(VolCachePanel, bpy.types.Panel):
    bl_label = "Record Empties"
    bl_parent_id = "VOLCACHE_RENDER_PT_main"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        props = context.scene.volcache
        layout.prop(props, "show_records")
        layout.prop(props, "max_records")
        row = layout.row(align=True)
        row.operator("volcache.show_records", text="Show Records", icon='HIDE_OFF')
        row.operator("volcache.clear_records", text="Clear Records", icon='TRASH')


class VOLCACHE_RENDER_PT_film(VolCachePanel, bpy.types.Panel):
    """Film settings the export honours (Cycles' exposure). The stock film
    panels are EEVEE's and Cycles' own; VolCache filters pixels with a box
    and renders opaque, so only exposure applies."""
    bl_label = "Film"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        cscene = getattr(context.scene, "cycles", None)
        if cscene is not None and "film_exposure" in cscene.bl_rna.properties:
            layout.prop(cscene, "film_exposure")
        else:
            layout.label(text="Exposure is read from Cycles' settings (enable Cycles)")
        layout.label(text="Pixel filter: box, 1 pixel; film is always opaque")


# --------------------------------------------------------------------------- lights

class VOLCACHE_LIGHT_PT_light(bpy.types.Panel):
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "data"
    bl_label = "Light"
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        return context.light is not None and context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        layout = self.layout
        light = context.light
        layout.row().prop(light, "type", expand=True)
        layout.use_property_split = True
        col = layout.column()
        col.prop(light, "color")
        col.prop(light, "energy")
        if light.type in {'POINT', 'SPOT'}:
            col.prop(light, "shadow_soft_size", text="Radius")
        elif light.type == 'SUN':
            col.prop(light, "angle")
        elif light.type == 'AREA':
            col.prop(light, "shape")
            sub = col.column(align=True)
            if light.shape in {'SQUARE', 'DISK'}:
                sub.prop(light, "size")
            else:
                sub.prop(light, "size", text="Size X")
                sub.prop(light, "size_y", text="Y")


# --------------------------------------------------------------------------- materials, world

def _node_view(layout, id_data, input_name):
    """The shader nodes feeding `input_name` of the active output, as Cycles shows them."""
    ntree = getattr(id_data, "node_tree", None)
    if ntree is None:
        layout.label(text="No shader nodes")
        return False
    node = ntree.get_output_node('CYCLES')
    if node is None:
        layout.label(text="No output node")
        return False
    for sock in node.inputs:
        if sock.name == input_name:
            layout.template_node_view(ntree, node, sock)
            return True
    layout.label(text="Incompatible output node")
    return False


class VOLCACHE_PT_context_material(bpy.types.Panel):
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "material"
    bl_label = ""
    bl_options = {'HIDE_HEADER'}
    COMPAT_ENGINES = {ENGINE}

    @classmethod
    def poll(cls, context):
        ob = context.object
        if ob is not None and ob.type == 'GREASEPENCIL':
            return False
        return (context.material or ob) and context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        layout = self.layout
        ob = context.object
        if ob:
            row = layout.row()
            row.template_list("MATERIAL_UL_matslots", "", ob, "material_slots", ob,
                              "active_material_index", rows=3)
            col = row.column(align=True)
            col.operator("object.material_slot_add", icon='ADD', text="")
            col.operator("object.material_slot_remove", icon='REMOVE', text="")
            layout.template_ID(ob, "active_material", new="material.new")
        elif context.material:
            layout.template_ID(context.space_data, "pin_id")


def _node_panel(name, context_attr, socket, fallback_prop=None):
    """A Properties panel showing the node tree behind `socket` of the
    material or world in context (`context_attr`); without a node tree it
    shows `fallback_prop` (the viewport colour), or it hides when there is
    none. Cycles' own panels cannot be reused without all of Cycles' UI."""

    def poll(cls, context):
        data = getattr(context, context_attr)
        if data is None or context.engine not in cls.COMPAT_ENGINES:
            return False
        return fallback_prop is not None or data.node_tree is not None

    def draw(self, context):
        self.layout.use_property_split = True
        data = getattr(context, context_attr)
        if not _node_view(self.layout, data, socket) and fallback_prop is not None:
            self.layout.prop(data, fallback_prop)

    return type(name, (bpy.types.Panel,), {
        "bl_space_type": 'PROPERTIES', "bl_region_type": 'WINDOW',
        "bl_context": context_attr, "bl_label": socket, "COMPAT_ENGINES": {ENGINE},
        "poll": classmethod(poll), "draw": draw})


VOLCACHE_MATERIAL_PT_surface = _node_panel("VOLCACHE_MATERIAL_PT_surface", "material", "Surface",
                                           "diffuse_color")
VOLCACHE_MATERIAL_PT_volume = _node_panel("VOLCACHE_MATERIAL_PT_volume", "material", "Volume")
VOLCACHE_WORLD_PT_surface = _node_panel("VOLCACHE_WORLD_PT_surface", "world", "Surface", "color")
VOLCACHE_WORLD_PT_volume = _node_panel("VOLCACHE_WORLD_PT_volume", "world", "Volume")


classes = (
    VOLCACHE_RENDER_PT_main,
    VOLCACHE_RENDER_PT_sampling,
    VOLCACHE_RENDER_PT_cache,
    VOLCACHE_RENDER_PT_output,
    VOLCACHE_RENDER_PT_records,
    VOLCACHE_RENDER_PT_film,
    VOLCACHE_LIGHT_PT_light,
    VOLCACHE_PT_context_material,
    VOLCACHE_MATERIAL_PT_surface,
    VOLCACHE_MATERIAL_PT_volume,
    VOLCACHE_WORLD_PT_surface,
    VOLCACHE_WORLD_PT_volume,
)


def register():
    for panel in compat_panels():
        if ENGINE not in panel.COMPAT_ENGINES:
            panel.COMPAT_ENGINES.add(ENGINE)
            _compat_added.append(panel)
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
    while _compat_added:
        _compat_added.pop().COMPAT_ENGINES.discard(ENGINE)
