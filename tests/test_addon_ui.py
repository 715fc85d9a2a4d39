"""The panels poll and draw, for every method, with a stand-in layout that checks
each property and operator it is asked to show really exists."""

from types import SimpleNamespace

import pytest


class StandInLayout:
    """Records what a panel draws and fails on a property or operator that does not exist."""

    def __init__(self, bpy, log=None):
        self._bpy = bpy
        self.log = [] if log is None else log
        self.use_property_split = False
        self.use_property_decorate = True
        self.active = True
        self.enabled = True
        self.scale_y = 1.0

    def _icon(self, kw):
        icons = self._bpy.types.UILayout.bl_rna.functions["prop"].parameters["icon"].enum_items
        assert kw.get("icon", "NONE") in icons.keys(), kw["icon"]

    def _sub(self, *a, **k):
        return StandInLayout(self._bpy, self.log)

    row = column = box = split = column_flow = grid_flow = _sub

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, f"{data!r} has no property {name!r}"
        self._icon(kw)
        self.log.append(("prop", name))

    def operator(self, idname, **kw):
        mod, name = idname.split(".")
        assert name in dir(getattr(self._bpy.ops, mod)), idname
        self._icon(kw)
        self.log.append(("operator", idname))
        return SimpleNamespace()

    def label(self, text="", **kw):
        self._icon(kw)
        self.log.append(("label", text))

    def separator(self, **kw):
        pass

    def menu(self, *a, **kw):
        pass

    def template_list(self, *a, **kw):
        self.log.append(("template_list", a[0]))

    def template_ID(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.log.append(("template_ID", name))

    def template_node_view(self, ntree, node, socket):
        self.log.append(("node_view", socket.name))


def test_the_stand_in_only_has_what_uilayout_has(bpy_empty):
    """So a panel that passes here cannot call what a real layout lacks."""
    from bpy.types import UILayout
    methods = [n for n, v in vars(StandInLayout).items()
               if callable(v) and not n.startswith("_")]
    assert methods and all(n in UILayout.bl_rna.functions for n in methods), methods
    attrs = vars(StandInLayout(bpy_empty)).keys() - {"_bpy", "log"}
    assert attrs <= set(UILayout.bl_rna.properties.keys()), attrs


def draw(bpy, panel, context):
    layout = StandInLayout(bpy)
    panel.draw(SimpleNamespace(layout=layout, bl_space_type="PROPERTIES"), context)
    return layout.log


@pytest.fixture
def registered(bpy_empty):
    import volcache
    volcache.register()
    bpy_empty.context.scene.render.engine = "VOLCACHE"
    yield bpy_empty
    volcache.unregister()


def test_render_panels_poll_and_draw_for_every_method(registered):
    bpy = registered
    from volcache.volcache_addon import properties, ui
    sc = bpy.context.scene
    render_panels = [c for c in ui.classes if c.bl_context == "render"]
    for ident, *_ in properties.METHODS:
        sc.volcache.method = ident
        ctx = SimpleNamespace(scene=sc, engine="VOLCACHE")
        drawn = []
        for panel in render_panels:
            assert panel.poll(ctx)
            drawn += draw(bpy, panel, ctx)
        shown = {name for kind, name in drawn if kind == "prop"}
        assert set(properties._annotations()) <= shown  # every setting is in a panel
        ops = {name for kind, name in drawn if kind == "operator"}
        assert ops == {"volcache.render", "volcache.build_cache", "volcache.show_records",
                       "volcache.clear_records", "volcache.apply_preset"}
        warned = any(kind == "label" and "not available yet" in text for kind, text in drawn)
        assert warned == (not properties.method_available(ident))
    # "Up to" 0 is the shell sized per lamp, and the panel says so
    def hinted():
        ctx = SimpleNamespace(scene=sc, engine="VOLCACHE")
        drawn = [d for panel in render_panels for d in draw(bpy, panel, ctx)]
        return ("label", ui.AUTO_SHELL_HINT) in drawn
    sc.volcache.method = "CACHE2_ANISO"
    assert sc.volcache.near_light_direct and sc.volcache.near_light == 0.0 and hinted()
    sc.volcache.near_light = 0.5
    assert not hinted()
    sc.volcache.near_light, sc.volcache.near_light_direct = 0.0, False
    assert not hinted()
    sc.volcache.near_light_direct = True
    # the panels belong to the VolCache engine only
    for panel in render_panels:
        assert not panel.poll(SimpleNamespace(scene=sc, engine="CYCLES"))


def test_light_material_world_panels_draw(registered):
    bpy = registered
    from volcache.volcache_addon import ui
    mat = bpy.data.materials.new("fog")  # 5.0: materials and worlds come with nodes
    out = mat.node_tree.nodes["Material Output"]
    vol = mat.node_tree.nodes.new("ShaderNodeVolumeScatter")
    mat.node_tree.links.new(vol.outputs[0], out.inputs["Volume"])
    world = bpy.data.worlds.new("w")
    me = bpy.data.meshes.new("m")
    ob = bpy.data.objects.new("box", me)
    ob.data.materials.append(mat)
    for light_type in ("POINT", "SPOT", "SUN", "AREA"):
        light = bpy.data.lights.new(light_type, light_type)
        ctx = SimpleNamespace(light=light, engine="VOLCACHE")
        assert ui.VOLCACHE_LIGHT_PT_light.poll(ctx)
        log = draw(bpy, ui.VOLCACHE_LIGHT_PT_light, ctx)
        assert ("prop", "energy") in log
    ctx = SimpleNamespace(material=mat, object=ob, engine="VOLCACHE", world=world,
                          material_slot=None, space_data=None)
    for panel in (ui.VOLCACHE_PT_context_material, ui.VOLCACHE_MATERIAL_PT_surface,
                  ui.VOLCACHE_MATERIAL_PT_volume, ui.VOLCACHE_WORLD_PT_surface,
                  ui.VOLCACHE_WORLD_PT_volume):
        assert panel.poll(ctx), panel.__name__
        draw(bpy, panel, ctx)
    assert ("node_view", "Volume") in draw(bpy, ui.VOLCACHE_MATERIAL_PT_volume, ctx)
