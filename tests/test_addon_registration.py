"""Registering and unregistering the add-on leaves Blender as it was, twice in a row,
and every setting and operator property explains itself."""

import pytest


def _snapshot(bpy):
    from bpy.types import Panel
    compat = {p.__name__: frozenset(p.COMPAT_ENGINES) for p in Panel.__subclasses__()
              if isinstance(getattr(p, "COMPAT_ENGINES", None), set) and p.is_registered}
    handlers = {name: len(getattr(bpy.app.handlers, name)) for name in dir(bpy.app.handlers)
                if not name.startswith("_") and isinstance(getattr(bpy.app.handlers, name), list)}
    # the engine enum is dynamic (its RNA items list only EEVEE): ask Python instead
    engines = {getattr(c, "bl_idname", None) for c in bpy.types.RenderEngine.__subclasses__()
               if c.is_registered}
    return {
        "types": set(dir(bpy.types)),
        "scene_props": set(bpy.types.Scene.bl_rna.properties.keys()),
        "scene_attrs": {a for a in dir(bpy.types.Scene) if not a.startswith("_")},
        "compat": compat,
        "handlers": handlers,
        "ops": set(dir(bpy.ops.volcache)),
        "engines": engines,
    }


def _was_registered(bpy):
    return hasattr(bpy.types, "VOLCACHE_RENDER_PT_main")


def test_register_unregister_twice_leaves_bpy_types_as_they_were(bpy_empty):
    bpy = bpy_empty
    import volcache
    registered_before = _was_registered(bpy)
    if registered_before:
        volcache.unregister()
    before = _snapshot(bpy)
    assert "VOLCACHE" not in before["engines"]
    try:
        for _ in range(2):
            volcache.register()
            now = _snapshot(bpy)
            assert "VOLCACHE" in now["engines"]
            bpy.context.scene.render.engine = "VOLCACHE"  # the enum accepts it
            assert {"VOLCACHE_RENDER_PT_main",
                    "VOLCACHE_OT_render"} <= now["types"] - before["types"]
            assert "volcache" in now["scene_props"]
            assert {"render", "build_cache", "show_records", "clear_records"} <= now["ops"]
            # the stock panels VolCache reuses know its engine
            for name in ("RENDER_PT_format", "RENDER_PT_output", "RENDER_PT_color_management",
                         "RENDER_PT_frame_range", "DATA_PT_lens"):
                assert "VOLCACHE" in now["compat"][name], name
            for name in ("DATA_PT_camera_dof", "VIEWLAYER_PT_layer_passes", "DATA_PT_light"):
                assert "VOLCACHE" not in now["compat"].get(name, ()), name
            from volcache.volcache_addon import ui
            leaked = [n for n, e in now["compat"].items() if "VOLCACHE" in e and ui._excluded(n)]
            assert not leaked  # no excluded panel shows through a shared set
            volcache.unregister()
            after = _snapshot(bpy)
            with pytest.raises(TypeError):
                bpy.context.scene.render.engine = "VOLCACHE"
            for key in before:
                assert after[key] == before[key], key
    finally:
        if registered_before:
            volcache.register()


def test_register_twice_without_unregister_is_harmless(bpy_empty):
    import volcache
    volcache.register()
    try:
        volcache.register()
        assert bpy_empty.context.scene.volcache.method == "PT"
    finally:
        volcache.unregister()
    assert not hasattr(bpy_empty.types.Scene, "volcache")


@pytest.fixture
def registered(bpy_empty):
    import volcache
    volcache.register()
    yield bpy_empty
    volcache.unregister()


def _props(rna):
    return [p for p in rna.properties if p.identifier not in ("rna_type", "name")]


def test_every_setting_has_a_description_and_sane_limits(registered):
    bpy = registered
    from volcache.volcache_addon import properties
    props = _props(properties.VolCacheSettings.bl_rna)
    assert len(props) >= 15
    for p in props:
        assert len(p.description) > 20, p.identifier
        if p.type in ("INT", "FLOAT"):
            assert p.hard_min <= p.soft_min <= p.default <= p.soft_max <= p.hard_max, p.identifier
    for item in properties.VolCacheSettings.bl_rna.properties["method"].enum_items:
        assert item.description, item.identifier
    for op in (bpy.ops.volcache.render, bpy.ops.volcache.build_cache,
               bpy.ops.volcache.show_records, bpy.ops.volcache.clear_records):
        rna = op.get_rna_type()
        assert rna.description, op.idname()
        for p in _props(rna):
            assert p.description, (op.idname(), p.identifier)


def test_settings_map_to_the_core(registered):
    from volcache.core.errors import SceneError
    from volcache.core.render import METHODS, RenderSettings
    from volcache.volcache_addon.properties import CORE_METHOD, to_render_settings
    sc = registered.context.scene
    p = sc.volcache
    assert p.filepath == "//volcache.exr"
    p.samples, p.seed, p.threads, p.time_budget = 7, 42, 1, 0.0
    s = to_render_settings(p)
    assert isinstance(s, RenderSettings)
    assert (s.method, s.spp, s.seed, s.threads, s.time_budget) == ("pt", 7, 42, 1, None)
    p.time_budget = 2.5
    assert to_render_settings(p).time_budget == 2.5
    p.method = next(i for i, c in CORE_METHOD.items() if c == "cache2-aniso")
    assert to_render_settings(p).single_scattering == "auto"   # the core's default
    assert to_render_settings(p).single_scattering == RenderSettings().single_scattering
    p.single_scattering = "CACHE"
    assert to_render_settings(p).single_scattering == "cache"
    p.single_scattering, p.direct_samples = "DIRECT", 12
    s = to_render_settings(p)
    assert (s.single_scattering, s.direct_samples) == ("direct", 12)
    p.single_scattering = "AUTO"
    assert s.cache_bounces
    p.cache_bounces = False
    assert not to_render_settings(p).cache_bounces
    p.cache_bounces = True
    assert s.march_stride == 1
    p.march_stride = 4
    assert to_render_settings(p).march_stride == 4
    p.march_stride = 1
    p.surface_paths = 3
    assert to_render_settings(p).surface_paths == 3
    p.surface_paths = 1
    # near lamps: on by default, sized per lamp (None, the core's default);
    # a distance; or off
    assert p.near_light_direct and to_render_settings(p).near_light is None
    assert RenderSettings().near_light is None
    p.near_light = 0.3
    assert to_render_settings(p).near_light == pytest.approx(0.3)
    p.near_light_direct = False
    assert to_render_settings(p).near_light == 0.0
    p.near_light_direct, p.near_light = True, 0.0
    # the lamp clip and the error floor: the core's defaults, then what is set
    d = RenderSettings()
    s = to_render_settings(p)
    assert (s.light_clip, s.error_floor) == (d.light_clip, pytest.approx(d.error_floor))
    p.light_clip, p.error_floor = 0.5, 0.34
    s = to_render_settings(p)
    assert (s.light_clip, s.error_floor) == (0.5, pytest.approx(0.34))
    p.light_clip, p.error_floor = d.light_clip, d.error_floor
    assert s.multiple_gradient == pytest.approx(d.multiple_gradient)   # the core's default
    p.multiple_gradient = 1.0
    assert to_render_settings(p).multiple_gradient == 1.0
    p.multiple_gradient = d.multiple_gradient
    assert to_render_settings(p).outline_fill is d.outline_fill is False
    p.outline_fill = True
    assert to_render_settings(p).outline_fill is True
    p.outline_fill = False
    p.method = next(i for i, c in CORE_METHOD.items() if c == "pt")
    for ident, core in CORE_METHOD.items():
        if core not in METHODS:
            p.method = ident
            with pytest.raises(SceneError, match="not available yet"):
                to_render_settings(p)


def test_fast_preset_sets_what_the_core_preset_says(registered):
    """The Fast Settings button (volcache.apply_preset) gives the core's
    'fast' preset once translated, and leaves the other settings alone."""
    from volcache.core.render import PRESETS
    from volcache.volcache_addon.properties import to_render_settings
    p = registered.context.scene.volcache
    p.seed, p.eps_multiple, p.samples = 9, 0.1, 3
    assert registered.ops.volcache.apply_preset(preset="fast") == {'FINISHED'}
    s = to_render_settings(p)
    assert {f: getattr(s, f) for f in PRESETS["fast"]} == PRESETS["fast"]
    assert s.seed == 9 and s.eps_multiple == pytest.approx(0.1)   # a float property: float32
    assert p.method == "CACHE2_ANISO" and p.single_scattering == "DIRECT"
