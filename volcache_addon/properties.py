"""VolCache's settings on the Scene (`scene.volcache`) and their mapping to the core.

`to_render_settings(props)` is the one place where Blender-side settings turn
into `core.render.RenderSettings`; the panel, the operators and the render
engine all go through it, so a setting means the same thing everywhere.

Methods the core does not list in `core.render.METHODS` yet stay in the menu
(so files saved now keep their choice) but say "not available yet" and are
refused by `to_render_settings` with a message naming the method.
"""

import dataclasses

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty,
                       PointerProperty, StringProperty)

from ..core import render as core_render
from ..core.errors import SceneError

# Blender identifier -> (core name, label, what it does in a user's words).
METHODS = (
    ("PT", "pt", "Path Tracing",
     "Unbiased reference: traces full light paths through fog and surfaces; "
     "noise falls as more samples are taken"),
    ("CACHE1", "cache1", "First-Order Cache",
     "Baseline radiance cache (Jarosz et al. 2008): records with gradients and "
     "round valid regions; ignores occlusion in the gradients"),
    ("CACHE2_ISO", "cache2-iso", "Second-Order Cache, Isotropic",
     "Occlusion-aware records with Hessians; each record is valid in a sphere "
     "sized by the second-order error estimate"),
    ("CACHE2_ANISO", "cache2-aniso", "Second-Order Cache, Anisotropic",
     "Occlusion-aware records with Hessians; each record is valid in an "
     "ellipsoid stretched along the directions where light changes slowly"),
)
CORE_METHOD = {ident: core for ident, core, _, _ in METHODS}
CACHE_METHODS = tuple(ident for ident, core, _, _ in METHODS if core != "pt")


def method_available(ident):
    return CORE_METHOD.get(ident) in core_render.METHODS


def method_label(ident):
    for i, _, label, _ in METHODS:
        if i == ident:
            return label
    return ident


def path_options(*options):
    """Options for a file path property: Blender 4.5 added
    'PATH_SUPPORTS_BLEND_RELATIVE' (and warns about '//' on operator paths
    without it); 4.2 to 4.4 refuse the unknown option at registration."""
    opts = set(options)
    if bpy.app.version >= (4, 5, 0):
        opts.add('PATH_SUPPORTS_BLEND_RELATIVE')
    return opts


def _method_items():
    # Built at registration from what the core can do now; a method that lands
    # later shows up without a "not available yet" after the add-on reloads.
    items = []
    for n, (ident, core, label, desc) in enumerate(METHODS):
        if core not in core_render.METHODS:
            label += " (not available yet)"
            desc += ". Not available yet in this version of VolCache"
        items.append((ident, label, desc, n))
    return items


def _annotations():
    return {
        "method": EnumProperty(
            name="Method", items=_method_items(), default="PT",
            description="How the fog's light is computed"),
        "samples": IntProperty(
            name="Samples", default=16, min=1, max=1 << 20, soft_min=1, soft_max=4096,
            description="Samples per pixel. More samples give less noise and take "
                        "proportionally longer (the budget when no time limit is set)"),
        "time_budget": FloatProperty(
            name="Time Limit", default=0.0, min=0.0, max=7 * 24 * 3600.0, soft_max=3600.0,
            subtype='TIME_ABSOLUTE', unit='TIME_ABSOLUTE', step=100,
            description="Stop after this many seconds of rendering and keep the samples "
                        "taken so far. 0 renders exactly the number of samples"),
        "seed": IntProperty(
            name="Seed", default=0, min=0, max=2**31 - 1,
            description="Random seed. The same seed, scene and settings give the same "
                        "image; change it to get a different noise pattern"),
        "threads": IntProperty(
            name="Threads", default=0, min=0, max=1024, soft_max=64,
            description="Number of CPU threads to use. 0 uses all cores"),
        "eps_single": FloatProperty(
            name="Error Single", default=0.25, min=1e-4, max=100.0, soft_min=0.01,
            soft_max=2.0, precision=3, step=1,
            description="Error budget for the single-scattering cache (light reaching "
                        "the fog straight from the lamps). Smaller values place more "
                        "records and render more accurately but more slowly"),
        "eps_multiple": FloatProperty(
            name="Error Multiple", default=0.75, min=1e-4, max=100.0, soft_min=0.01,
            soft_max=4.0, precision=3, step=1,
            description="Error budget for the multiple-scattering cache (light that has "
                        "bounced in the fog or off surfaces). It varies slowly, so a "
                        "larger budget than for single scattering is usually fine"),
        "directions": IntProperty(
            name="Directions", default=4096, min=64, max=1 << 18, soft_min=256,
            soft_max=65536,
            description="Directions traced from each cache record to estimate its "
                        "light and how that light changes nearby. More directions give "
                        "steadier records and smoother shadows in the fog, at a cost "
                        "proportional to the count"),
        "single_scattering": EnumProperty(
            name="Single Scattering",
            items=[("AUTO", "Cache, Sample Suns", "Cache the light reaching the fog straight "
                    "from the lamps; sample Sun lights (and point and spot lights) along "
                    "each camera ray instead: the paper's cache is for lamps of finite size, "
                    "and a sun's sharp light shafts need more records than sampling costs"),
                   ("CACHE", "Cache", "Cache the light reaching the fog straight from every "
                    "lamp but point and spot lights, Sun lights too, as the paper does"),
                   ("DIRECT", "Direct", "Sample every lamp along each camera ray instead and "
                    "cache only the light that bounced: faster and more accurate on the "
                    "sample scenes")],
            default="AUTO",
            description="How the light reaching the fog straight from the lamps is computed"),
        "direct_samples": IntProperty(
            name="Direct Samples", default=4, min=1, max=1024, soft_max=64,
            description="Samples per camera ray and lamp sampled along it (Sun lights "
                        "with Cache, Sample Suns; every lamp with Direct). More give "
                        "smoother light shafts at a cost per sample"),
        "near_light_direct": BoolProperty(
            name="Sample Lamps Up Close", default=True,
            description="With Cache single scattering: next to a lamp's surface, sample "
                        "the lamps instead of using cache records. Records there would be "
                        "cut short by the Lamp Clip (no record may reach through a lamp) "
                        "and tile the lamp's surroundings; off: the paper's cache "
                        "everywhere (docs/cache.md section 14)"),
        "near_light": FloatProperty(
            name="Up to", default=0.0, min=0.0, max=100.0, soft_max=2.0,
            subtype='DISTANCE', unit='LENGTH', precision=3,
            description="How close to a lamp's surface the lamps are sampled instead "
                        "of cached (0: automatic, per lamp: as far out as the cache's own "
                        "records would be cut short by the Lamp Clip; smaller at a smaller "
                        "Single Error)"),
        "light_clip": FloatProperty(
            name="Lamp Clip", default=1.0, min=0.05, max=1.0, subtype='FACTOR',
            description="With Cache single scattering: no record reaches farther than this "
                        "fraction of its distance to a lamp's surface. The light falls off "
                        "fast next to a lamp and records under-estimate it across a region "
                        "as large as that distance: 0.5 brightens the fog around lamps to "
                        "where it should be, at the cost of more records next to small "
                        "lamps; with Sample Lamps Up Close and an Error Floor of 0.34 it "
                        "gave the statues sample its lowest error for the time (docs/cache.md "
                        "section 12)"),
        "outline_fill": BoolProperty(
            name="Fill Lamp Outlines", default=False,
            description="Cache methods with occlusion-aware gradients: give the single "
                        "cache's gradients back the part of each lamp or emissive mesh that "
                        "the occlusion proxy drops along its outline. Lamps a few grid cells "
                        "wide then light the fog around them as bright as they should; "
                        "with Sample Lamps Up Close at 0.24 m it reached the statues "
                        "sample's error with the fewest records (docs/cache.md section 13)"),
        "multiple_gradient": FloatProperty(
            name="Multiple Gradient", default=0.5, min=0.0, max=1.0,
            description="The multiple-scattering cache's gradients are scaled by this "
                        "before they extrapolate (1: the paper's). One estimate of them is "
                        "too noisy, and too steep next to the fog's walls, for the regions "
                        "it spans: 0.5 left the sample scenes' multiple scattering 31-36% "
                        "closer to Cycles (docs/cache.md section 7, item 9)"),
        "error_floor": FloatProperty(
            name="Error Floor", default=0.05, min=0.0, max=100.0, soft_max=1.0,
            description="Records darker than this fraction of their cache's mean are sized "
                        "as if they were that bright, so dim fog does not fill with small "
                        "records. With Sample Lamps Up Close the mean falls (the bright "
                        "records next to lamps are gone): on the statues sample 0.34 kept "
                        "placement as fast as without it"),
        "cache_bounces": BoolProperty(
            name="Cache Bounce Fog", default=True,
            description="Take the light that scatters in the fog along surfaces' bounce "
                        "rays from the multiple-scattering cache where it covers, instead "
                        "of tracing it: much less noise on surfaces seen through fog, at "
                        "the cache's own small error"),
        "march_step": FloatProperty(
            name="March Step", default=0.1, min=1e-4, max=100.0, soft_min=0.005,
            soft_max=2.0, subtype='DISTANCE', unit='LENGTH', precision=3,
            description="Distance between the points where rays look up the cache "
                        "inside the fog. Smaller steps resolve finer light shafts "
                        "and take longer"),
        "surface_paths": IntProperty(
            name="Surface Paths", default=1, min=1, max=64, soft_max=8,
            description="Surface paths per camera sample, each through a point of "
                        "the pixel of its own, averaged. Surfaces, their edges and "
                        "shadows then get more samples than the fog in front of them, "
                        "which the cache makes cheap: 2 to 4 render the sample scenes "
                        "cleanest for the time"),
        "march_stride": IntProperty(
            name="March Stride", default=1, min=1, max=64, soft_max=16,
            description="Each camera sample looks the cache up at every n-th march step "
                        "only (the pixel's samples take the steps in turn). Fewer lookups "
                        "per sample, so more Samples fit in the same time: with Direct "
                        "single scattering, 64 samples at stride 4 render the sample "
                        "scenes cleanest"),
        "radius_min": FloatProperty(
            name="Min Radius", default=0.02, min=1e-5, max=100.0, soft_min=0.001,
            soft_max=1.0, subtype='DISTANCE', unit='LENGTH', precision=3,
            description="Smallest region a cache record may cover. Stops the cache "
                        "from filling sharp shadow edges with huge numbers of records"),
        "radius_max": FloatProperty(
            name="Max Radius", default=2.0, min=1e-4, max=1e4, soft_min=0.01,
            soft_max=20.0, subtype='DISTANCE', unit='LENGTH', precision=3,
            description="Largest region a cache record may cover. Keeps records from "
                        "reaching too far where the light looks flat"),
        "filepath": StringProperty(
            name="Output", default="//volcache.exr", subtype='FILE_PATH',
            options=path_options(),
            description="Multilayer OpenEXR file the Render button writes "
                        "('//' means the folder of the .blend file)"),
        "cache_path": StringProperty(
            name="Cache File", default="//volcache_cache.npz", subtype='FILE_PATH',
            options=path_options(),
            description="File where Build Cache stores the cache records and where "
                        "Show Records reads them ('//' means the folder of the .blend file)"),
        "show_records": BoolProperty(
            name="Create Record Empties", default=False,
            description="After a cache render or build, show each cache record as a "
                        "sphere Empty shaped like its valid region (collections "
                        "'VolCache Single' and 'VolCache Multiple')"),
        "max_records": IntProperty(
            name="Max Empties", default=2500, min=1, max=1_000_000, soft_min=10,
            soft_max=50_000,
            description="Most Empties to create per cache. Above this an evenly "
                        "drawn subset of the records is shown. Blender's object "
                        "deletion slows with the square of the count: 2 x 2,500 "
                        "Empties clear in about 0.2 s, 2 x 5,000 in about 0.8 s"),
    }


class VolCacheSettings(bpy.types.PropertyGroup):
    """Filled by register(): the enum's labels depend on what the core can do."""


def register():
    VolCacheSettings.__annotations__ = _annotations()
    bpy.utils.register_class(VolCacheSettings)
    bpy.types.Scene.volcache = PointerProperty(
        type=VolCacheSettings, name="VolCache",
        description="Settings of the VolCache renderer")


def unregister():
    del bpy.types.Scene.volcache
    bpy.utils.unregister_class(VolCacheSettings)


# --------------------------------------------------------------------------- mapping

# property name -> RenderSettings field, for the settings only the cache
# methods read. Kept here so a rename in the core is a one-line change.
CACHE_FIELDS = {
    "eps_single": "eps_single",
    "eps_multiple": "eps_multiple",
    "directions": "directions",
    "direct_samples": "direct_samples",
    "cache_bounces": "cache_bounces",
    "march_step": "march_step",
    "march_stride": "march_stride",
    "surface_paths": "surface_paths",
    "radius_min": "radius_min",
    "radius_max": "radius_max",
    "light_clip": "light_clip",
    "outline_fill": "outline_fill",
    "error_floor": "error_floor",
    "multiple_gradient": "multiple_gradient",
}


def apply_preset(props, name):
    """Set the scene's VolCache settings to the core's preset `name`
    (`core.render.PRESETS`), leaving the others as they are."""
    ident = {core: i for i, core, _, _ in METHODS}
    field_to_prop = {f: p for p, f in CACHE_FIELDS.items()}
    for field, value in core_render.PRESETS[name].items():
        if field == "method":
            props.method = ident[value]
        elif field == "spp":
            props.samples = value
        elif field == "single_scattering":
            props.single_scattering = value.upper()
        elif field in field_to_prop:
            setattr(props, field_to_prop[field], value)
        else:  # a preset field this file does not map: the add-on and core disagree
            raise SceneError(f"VolCache internal error: preset '{name}' sets '{field}', "
                             "which the add-on has no setting for")


def to_render_settings(props, **overrides):
    """`scene.volcache` -> `core.render.RenderSettings`.

    Raises SceneError for a method the core does not have yet, or for settings
    that contradict each other."""
    ident = props.method
    if not method_available(ident):
        raise SceneError(f"VolCache method '{method_label(ident)}' is not available yet "
                         f"in this version (available: "
                         f"{', '.join(method_label(i) for i, *_ in METHODS if method_available(i))}); "
                         "choose Path Tracing in Render Properties > VolCache")
    kw = dict(
        method=CORE_METHOD[ident],
        spp=int(props.samples),
        time_budget=float(props.time_budget) if props.time_budget > 0 else None,
        resolution_scale=1.0,  # export gives the final pixel counts (resolution %)
        seed=int(props.seed),
        threads=int(props.threads),
    )
    if ident in CACHE_METHODS:
        if not props.radius_min < props.radius_max:
            raise SceneError(f"VolCache: Min Radius ({props.radius_min:g}) must be smaller "
                             f"than Max Radius ({props.radius_max:g})")
        known = {f.name for f in dataclasses.fields(core_render.RenderSettings)}
        missing = [f for f in CACHE_FIELDS.values() if f not in known]
        if missing:  # a mismatch between this file and the core: say so loudly
            raise SceneError("VolCache internal error: the core's RenderSettings has no "
                             f"field(s) {', '.join(missing)}; the add-on and core disagree")
        for prop, field in CACHE_FIELDS.items():
            kw[field] = getattr(props, prop)
        kw["single_scattering"] = props.single_scattering.lower()
        # off: 0; on: the distance, or None (the core derives it) for 0
        kw["near_light"] = (float(props.near_light) or None) if props.near_light_direct else 0.0
    kw.update(overrides)
    settings = core_render.RenderSettings(**kw)
    settings.validate()
    return settings
