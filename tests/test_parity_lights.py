"""Parity with Cycles, one light type at a time.

Each case builds a tiny scene in bpy (a floor, a box, a thin World medium or a
medium container, one emitter) and renders it with Cycles; the same scene is
built by hand as a core Scene here, with the light conventions written out
below (radiance P / (pi A), P / (4 pi^2 r^2), intensity P / (4 pi), ...), and
rendered with the path tracer. The exporter's scene (volcache_addon.export) is
checked to agree with the hand-built one, so these conventions are the ones
the add-on uses.

Acceptance, per case, from two seeds of each renderer:
- per-channel image means within 3%;
- every 8x8-block mean within 5 sigma + 1%, sigma the standard error of the
  difference of the two renderers' block means estimated from the seed
  differences of their pixels (the 1% covers what noise estimates from two
  seeds miss: heavy tails, edges).
A factor pi or 4 pi wrong anywhere in a convention breaks the 3% criterion
by far; test_criterion_rejects_wrong_factors shows it on the rendered images.

Cycles is run with a box filter one pixel wide (pixel_filter_type BOX,
filter_width 1): the pixel average the path tracer computes. (filter_width
0.01 instead makes Cycles sample pixel centres only: no anti-aliasing, so
edges differ from any pixel-area estimate.)
"""

import dataclasses
import math
import os

import numpy as np
import pytest

from volcache.core.render import RenderSettings, render
from volcache.tests.conftest import compare, cycles_box, passes
from volcache.core.scene import (AreaLight, Bounces, Camera, Medium, PointLight, Scene,
                                 SoftPointLight, SphereLight, SpotLight, SunLight)

pytestmark = pytest.mark.slow

W, H = 48, 32
SPP_CYCLES = 128
SPP_PT = 64
BOUNCES = (3, 2, 1)             # total, diffuse, volume: all three limits bind somewhere
FLOOR_ALBEDO = (0.8, 0.6, 0.4)
BOX_ALBEDO = (0.3, 0.6, 0.8)
LIGHT_COLOUR = np.array([1.0, 0.85, 0.7])
WORLD_FOG = ((0.9, 0.7, 0.5), 0.06, (0.5, 0.5, 0.5), 0.03)   # scatter colour, density, absorb
BOX_FOG = ((0.9, 0.7, 0.5), 0.15, (0.5, 0.5, 0.5), 0.05)
SKY = (0.3, 0.4, 0.5)

# A sun or a sky gets no light through a World volume in Cycles (the path to
# them is infinite), so those cases put the medium in a box.
CASES = {"area_rect": "world", "area_disk": "world", "point_radius": "world",
         "point_soft": "world", "point_0": "world", "spot": "world", "sun_0": "box", "sun_cone": "box",
         "mesh": "world", "background": "box"}

_RENDERS = {}


# --------------------------------------------------------------------------- scene

def _cube(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    v = lo + c * (hi - lo)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    return v, [f for a, b, c_, d in quads for f in ((a, b, c_), (a, c_, d))]   # outward


def _quad(cx, cy, hx, hy, z):
    v = np.array([[cx - hx, cy - hy, z], [cx + hx, cy - hy, z], [cx + hx, cy + hy, z],
                  [cx - hx, cy + hy, z]], float)
    return v, [(0, 1, 2), (0, 2, 3)]


def _bpy_mesh(bpy, name, v, faces, mat):
    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, p)) for p in v], [], [tuple(f) for f in faces])
    me.update()
    me.materials.append(mat)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)


def _material(bpy, name, node, inputs, socket="Surface"):
    m = bpy.data.materials.new(name)
    nt = m.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    n = nt.nodes.new(node)
    for k, v in inputs.items():
        n.inputs[k].default_value = v
    nt.links.new(n.outputs[0], out.inputs[socket])
    return m


def _fog_nodes(nt, socket, fog):
    """Volume Scatter + Volume Absorption; returns Cycles' sigma_s, sigma_a:
    sigma_s = colour density, sigma_a = (1 - colour) density."""
    sc, sd, ac, ad = fog
    s = nt.nodes.new("ShaderNodeVolumeScatter")
    s.inputs["Color"].default_value = (*sc, 1)
    s.inputs["Density"].default_value = sd
    a = nt.nodes.new("ShaderNodeVolumeAbsorption")
    a.inputs["Color"].default_value = (*ac, 1)
    a.inputs["Density"].default_value = ad
    add = nt.nodes.new("ShaderNodeAddShader")
    nt.links.new(s.outputs[0], add.inputs[0])
    nt.links.new(a.outputs[0], add.inputs[1])
    nt.links.new(add.outputs[0], socket)
    return np.array(sc) * sd, (1 - np.array(ac)) * ad


def build(bpy, kind, medium):
    """Set up the bpy scene for `kind` and return the hand-built core Scene."""
    from mathutils import Vector
    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    sc.collection.objects.link(cam)
    cam.location = (0, -6, 3)
    cam.rotation_euler = (Vector((0, 0, 0.5)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    sc.camera = cam
    sc.cycles.max_bounces, sc.cycles.diffuse_bounces, sc.cycles.volume_bounces = BOUNCES

    tris, mats, albedo, emission = [], [], [], []

    def add(name, v, f, mat, alb, em=(0, 0, 0)):
        _bpy_mesh(bpy, name, v, f, mat)
        t = np.asarray(v)[np.asarray(f)]
        tris.append(t)
        mats.append(np.full(len(t), len(albedo)))
        albedo.append(alb)
        emission.append(em)

    diffuse = lambda name, c: _material(bpy, name, "ShaderNodeBsdfDiffuse", {"Color": (*c, 1)})
    add("Floor", *_quad(0, 0, 3, 3, 0), diffuse("floor", FLOOR_ALBEDO), FLOOR_ALBEDO)
    add("Box", *_cube((-1.0, -0.2, 0), (-0.2, 0.6, 0.8)), diffuse("box", BOX_ALBEDO), BOX_ALBEDO)

    world = bpy.data.worlds.new("World")
    sc.world = world
    nt = world.node_tree
    nt.nodes.clear()
    wout = nt.nodes.new("ShaderNodeOutputWorld")
    sky = SKY if kind == "background" else (0.0, 0.0, 0.0)
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (*sky, 1)
    nt.links.new(bg.outputs[0], wout.inputs["Surface"])
    boundary = np.zeros((0, 3, 3))
    if medium == "world":
        ss, sa = _fog_nodes(nt, wout.inputs["Volume"], WORLD_FOG)
        med = Medium(ss, sa, fills_world=True)
    else:
        fog = bpy.data.materials.new("fog")
        fog.node_tree.nodes.clear()
        fout = fog.node_tree.nodes.new("ShaderNodeOutputMaterial")
        ss, sa = _fog_nodes(fog.node_tree, fout.inputs["Volume"], BOX_FOG)
        v, f = _cube((-2.0, -2.0, 0.01), (2.0, 2.0, 2.0))
        _bpy_mesh(bpy, "Fog", v, f, fog)
        boundary = np.asarray(v)[np.asarray(f)]
        med = Medium(ss, sa, fills_world=False)

    def lamp(ltype, loc, rot=(0, 0, 0), energy=10.0, **kw):
        ld = bpy.data.lights.new("Lamp", ltype)
        ld.energy = energy
        ld.color = tuple(LIGHT_COLOUR)
        for k, val in kw.items():
            setattr(ld, k, val)
        ob = bpy.data.objects.new("Lamp", ld)
        sc.collection.objects.link(ob)
        ob.location, ob.rotation_euler = loc, rot
        bpy.context.view_layer.update()
        return np.array(ob.matrix_world)

    col = LIGHT_COLOUR
    lights = []
    if kind in ("area_rect", "area_disk"):
        rect = kind == "area_rect"
        P, sx, sy = 60.0, 1.2, 0.6
        M = lamp("AREA", (0.8, -0.3, 2.2), (math.radians(20), math.radians(-15), 0), P,
                 shape="RECTANGLE" if rect else "ELLIPSE", size=sx, size_y=sy)
        A = sx * sy * (1.0 if rect else math.pi / 4)
        # radiance P / (pi A), one-sided toward the light's -Z
        lights.append(AreaLight(M[:3, 3], M[:3, 0] * sx, M[:3, 1] * sy, -M[:3, 2],
                                col * P / (math.pi * A), "rectangle" if rect else "ellipse"))
    elif kind in ("point_radius", "point_0"):
        P, r = 150.0, (0.25 if kind == "point_radius" else 0.0)
        # soft falloff off: Cycles' exact sphere (on, it is a disk facing the point)
        M = lamp("POINT", (0.8, -0.6, 2.0), energy=P, shadow_soft_size=r, use_soft_falloff=False)
        if r > 0:
            lights.append(SphereLight(M[:3, 3], r, col * P / (4 * math.pi ** 2 * r * r)))
        else:
            lights.append(PointLight(M[:3, 3], col * P / (4 * math.pi)))
    elif kind == "point_soft":
        # Soft Falloff on (Blender's default): a disk of the sphere's radiance
        # facing each point it lights
        P, r = 150.0, 0.5
        M = lamp("POINT", (0.8, -0.6, 2.0), energy=P, shadow_soft_size=r, use_soft_falloff=True)
        lights.append(SoftPointLight(M[:3, 3], r, col * P / (4 * math.pi ** 2 * r * r)))
    elif kind == "spot":
        P, size, blend = 300.0, math.radians(50), 0.3
        loc = Vector((0.5, -1.5, 2.5))
        M = lamp("SPOT", loc, (-loc).to_track_quat("-Z", "Y").to_euler(), P, spot_size=size,
                 spot_blend=blend, shadow_soft_size=0.0)
        ch = math.cos(size / 2)
        # the point light's intensity times smoothstep((cos - ch) / ((1 - ch) blend))
        lights.append(SpotLight(M[:3, 3], -M[:3, 2], col * P / (4 * math.pi), ch, (1 - ch) * blend))
    elif kind in ("sun_0", "sun_cone"):
        E, ang = 3.0, (0.0 if kind == "sun_0" else math.radians(10))
        M = lamp("SUN", (0, 0, 5), (math.radians(35), math.radians(20), 0), E, angle=ang)
        lights.append(SunLight(M[:3, 2], col * E, ang))   # irradiance E toward the light's +Z
    elif kind == "mesh":
        strength = 6.0
        glow = _material(bpy, "glow", "ShaderNodeEmission",
                         {"Color": (*col, 1), "Strength": strength})
        add("Glow", *_quad(0.7, -0.3, 0.35, 0.3, 1.6), glow, (0, 0, 0), tuple(col * strength))
    bpy.context.view_layer.update()

    mw = np.array(cam.matrix_world)
    corners = [np.array(c) for c in cam.data.view_frame(scene=sc)]
    xs = [c[0] / -c[2] for c in corners]
    ys = [c[1] / -c[2] for c in corners]
    camera = Camera(mw[:3, 3], mw[:3, :3], (min(xs), max(xs), min(ys), max(ys)),
                    clip_start=cam.data.clip_start, clip_end=cam.data.clip_end)
    return Scene(camera=camera, width=W, height=H, surface_vertices=np.concatenate(tris),
                 surface_material=np.concatenate(mats), material_albedo=albedo,
                 material_emission=emission, boundary_vertices=boundary, medium=med,
                 lights=lights, background=sky, bounces=Bounces(*BOUNCES), name=kind)


def build_room(bpy, bounces, fog):
    """An open-fronted room (white floor, ceiling and back, red and green side
    walls) lit by a square area light under the ceiling, optionally filled with
    a dense fog container: interreflections and multiple scattering make every
    bounce limit visible. Returns the hand-built core Scene."""
    from mathutils import Vector
    bpy.ops.wm.read_homefile(use_empty=True)
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = W, H, 100
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    sc.collection.objects.link(cam)
    cam.location = (0, -5.5, 1.3)
    cam.rotation_euler = (Vector((0, 1, 1.2)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    sc.camera = cam
    sc.cycles.max_bounces, sc.cycles.diffuse_bounces, sc.cycles.volume_bounces = bounces
    x0, x1, y0, y1, z1 = -2.0, 2.0, -1.0, 3.0, 2.5
    walls = {  # name: (quad corners, albedo)
        "floor": ([(x0, y0, 0), (x1, y0, 0), (x1, y1, 0), (x0, y1, 0)], (0.8, 0.8, 0.8)),
        "ceiling": ([(x0, y0, z1), (x0, y1, z1), (x1, y1, z1), (x1, y0, z1)], (0.8, 0.8, 0.8)),
        "back": ([(x0, y1, 0), (x1, y1, 0), (x1, y1, z1), (x0, y1, z1)], (0.8, 0.8, 0.8)),
        "left": ([(x0, y0, 0), (x0, y1, 0), (x0, y1, z1), (x0, y0, z1)], (0.8, 0.2, 0.2)),
        "right": ([(x1, y0, 0), (x1, y0, z1), (x1, y1, z1), (x1, y1, 0)], (0.2, 0.8, 0.2)),
    }
    tris, mats, albedo = [], [], []
    for name, (v, alb) in walls.items():
        v = np.array(v, float)
        f = [(0, 1, 2), (0, 2, 3)]
        _bpy_mesh(bpy, name, v, f, _material(bpy, name, "ShaderNodeBsdfDiffuse",
                                             {"Color": (*alb, 1)}))
        tris.append(v[np.array(f)])
        mats.append(np.full(2, len(albedo)))
        albedo.append(alb)
    world = bpy.data.worlds.new("World")
    sc.world = world
    world.node_tree.nodes.clear()
    wout = world.node_tree.nodes.new("ShaderNodeOutputWorld")
    bg = world.node_tree.nodes.new("ShaderNodeBackground")
    bg.inputs["Color"].default_value = (0, 0, 0, 1)
    world.node_tree.links.new(bg.outputs[0], wout.inputs["Surface"])
    med, boundary = None, np.zeros((0, 3, 3))
    if fog is not None:
        m = bpy.data.materials.new("fog")
        m.node_tree.nodes.clear()
        fout = m.node_tree.nodes.new("ShaderNodeOutputMaterial")
        ss, sa = _fog_nodes(m.node_tree, fout.inputs["Volume"], fog)
        v, f = _cube((x0 + 0.02, y0 + 0.02, 0.02), (x1 - 0.02, y1 - 0.02, z1 - 0.02))
        _bpy_mesh(bpy, "Fog", v, f, m)
        boundary = np.asarray(v)[np.asarray(f)]
        med = Medium(ss, sa, fills_world=False)
    P, size = 80.0, 1.0
    ld = bpy.data.lights.new("Lamp", "AREA")
    ld.energy, ld.size, ld.color = P, size, tuple(LIGHT_COLOUR)
    ob = bpy.data.objects.new("Lamp", ld)
    sc.collection.objects.link(ob)
    ob.location = (0, 1.0, z1 - 0.05)          # faces down (the light's -Z)
    bpy.context.view_layer.update()
    M = np.array(ob.matrix_world)
    light = AreaLight(M[:3, 3], M[:3, 0] * size, M[:3, 1] * size, -M[:3, 2],
                      LIGHT_COLOUR * P / (math.pi * size * size))
    mw = np.array(cam.matrix_world)
    corners = [np.array(c) for c in cam.data.view_frame(scene=sc)]
    xs = [c[0] / -c[2] for c in corners]
    ys = [c[1] / -c[2] for c in corners]
    camera = Camera(mw[:3, 3], mw[:3, :3], (min(xs), max(xs), min(ys), max(ys)),
                    clip_start=cam.data.clip_start, clip_end=cam.data.clip_end)
    return Scene(camera=camera, width=W, height=H, surface_vertices=np.concatenate(tris),
                 surface_material=np.concatenate(mats), material_albedo=albedo,
                 material_emission=np.zeros((len(albedo), 3)), boundary_vertices=boundary,
                 medium=med, lights=[light], bounces=Bounces(*bounces), name="room")


# --------------------------------------------------------------------------- comparison

def _same_conventions(core, exported):
    """The exporter reads the bpy scene the way the hand-built scene states."""
    assert [l.kind for l in exported.lights] == [l.kind for l in core.lights]
    for a, b in zip(core.lights, exported.lights):
        for f in ("position", "u_axis", "v_axis", "normal", "radiance", "radius", "intensity",
                  "direction", "irradiance", "angle", "cos_half", "smooth"):
            if hasattr(a, f):
                np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-5, atol=1e-6,
                                           err_msg=f"{a.kind} light: {f}")
        if a.kind == "area":
            assert a.shape == b.shape
    np.testing.assert_allclose(exported.medium.sigma_s, core.medium.sigma_s, rtol=1e-5)
    np.testing.assert_allclose(exported.medium.sigma_a, core.medium.sigma_a, rtol=1e-5, atol=1e-9)
    assert exported.medium.fills_world == core.medium.fills_world
    np.testing.assert_allclose(exported.background, core.background, atol=1e-6)
    np.testing.assert_allclose(exported.camera.position, core.camera.position, atol=1e-5)
    np.testing.assert_allclose(exported.camera.rotation, core.camera.rotation, atol=1e-5)
    np.testing.assert_allclose(exported.camera.frame, core.camera.frame, rtol=1e-5)
    assert len(exported.surface_vertices) == len(core.surface_vertices)
    assert len(exported.boundary_vertices) == len(core.boundary_vertices)

    def emitted(s):
        v = s.surface_vertices.astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
        return (area[:, None] * s.material_emission[s.surface_material]).sum(axis=0)

    np.testing.assert_allclose(emitted(exported), emitted(core), rtol=1e-5, atol=1e-9)
    assert exported.bounces == core.bounces


def renders(bpy, kind, tmp_path):
    if kind not in _RENDERS:
        from volcache.volcache_addon.export import export_scene
        core = build(bpy, kind, CASES[kind])
        exported = export_scene(bpy.context.evaluated_depsgraph_get(), bpy.context.scene)
        c1, c2 = (cycles_box(bpy, SPP_CYCLES, tmp_path, s) for s in (1, 2))
        v1, v2 = (render(core, RenderSettings(spp=SPP_PT, seed=s)).combined[..., :3]
                  .astype(np.float64) for s in (1, 2))
        _RENDERS[kind] = (core, exported, c1, c2, v1, v2)
    return _RENDERS[kind]


# --------------------------------------------------------------------------- tests

@pytest.mark.parametrize("kind", list(CASES))
def test_light_matches_cycles(kind, bpy_empty, tmp_path):
    core, exported, c1, c2, v1, v2 = renders(bpy_empty, kind, tmp_path)
    _same_conventions(core, exported)
    assert (c1 + c2).mean() > 0.01, "the Cycles reference is black: scene set-up broken"
    fig = compare(c1, c2, v1, v2)
    print(f"\n{kind}: mean VolCache/Cycles {np.round(fig['mean_ratio'], 4)}, 8x8 blocks: "
          f"z rms {fig['block_z_rms']:.2f}, max rel {fig['block_max_rel']:.3f}, "
          f"worst/allowed {fig['block_worst']:.2f}")
    np.testing.assert_allclose(fig["mean_ratio"], 1.0, atol=0.03,
                               err_msg=f"{kind}: image means differ by more than 3%")
    assert fig["block_ok"], f"{kind}: 8x8 blocks differ beyond 5 sigma + 1% ({fig})"


ROOM_FOG = ((0.95, 0.9, 0.8), 0.6, (0.5, 0.5, 0.5), 0.02)


@pytest.mark.parametrize("bounces, fog", [
    ((1, 1, 0), None), ((3, 1, 0), None), ((1, 3, 0), None), ((0, 0, 0), ROOM_FOG),
    ((3, 3, 0), ROOM_FOG), ((3, 1, 2), ROOM_FOG)])
def test_bounce_limits_match_cycles(bounces, fog, bpy_empty, tmp_path):
    """Cycles' counting (total, diffuse, volume): with limit n, n + 1 scatter
    events of that kind do next-event estimation and the last continuation
    still collects emission. (3, 1, 0) and (1, 3, 0) equal (1, 1, 0): the
    smaller limit binds. In this room one bounce more or fewer changes the
    image mean well beyond the 3% tolerance (measured: a total/diffuse bounce
    +22% without fog; a volume bounce +32% (1 -> 2) and +7% (2 -> 3) in the
    fog; only a diffuse bounce inside the dense fog is smaller, +2.5%)."""
    core = build_room(bpy_empty, bounces, fog)
    c1, c2 = (cycles_box(bpy_empty, SPP_CYCLES, tmp_path, s) for s in (1, 2))
    v1, v2 = (render(core, RenderSettings(spp=SPP_PT, seed=s)).combined[..., :3]
              .astype(np.float64) for s in (1, 2))
    fig = compare(c1, c2, v1, v2)
    print(f"\nroom {bounces} fog={fog is not None}: mean VolCache/Cycles "
          f"{np.round(fig['mean_ratio'], 4)}, 8x8 blocks: z rms {fig['block_z_rms']:.2f}, "
          f"worst/allowed {fig['block_worst']:.2f}")
    np.testing.assert_allclose(fig["mean_ratio"], 1.0, atol=0.03)
    assert fig["block_ok"], fig


@pytest.mark.parametrize("kind", ["area_rect", "point_0"])
def test_criterion_rejects_wrong_factors(kind, bpy_empty, tmp_path):
    """A convention off by pi or 4 pi (the usual slips: P / A for P / (pi A),
    P / (4 pi^2) for P / (4 pi), a missing phase 1 / (4 pi)) scales these
    one-emitter images and fails the comparison."""
    _, _, c1, c2, v1, v2 = renders(bpy_empty, kind, tmp_path)
    assert passes(compare(c1, c2, v1, v2))
    for f in (math.pi, 1 / math.pi, 4 * math.pi, 1 / (4 * math.pi), 1.05):
        assert not passes(compare(c1, c2, v1 * f, v2 * f)), f"factor {f:g} went unnoticed"


def test_soft_falloff_is_not_the_sphere(bpy_empty, tmp_path):
    """The point light with Soft Falloff rendered as the sphere of the same
    radius and radiance (what VolCache did before it had the facing disk)
    fails the comparison with Cycles that the disk passes: the sphere is
    brighter near the lamp (L pi r^2 / d^2 against L pi r^2 / (d^2 + r^2) on
    a surface facing it)."""
    core, _, c1, c2, _, _ = renders(bpy_empty, "point_soft", tmp_path)
    (soft,) = core.lights
    sphere = dataclasses.replace(core, lights=[SphereLight(soft.position, soft.radius,
                                                           soft.radiance)])
    s1, s2 = (render(sphere, RenderSettings(spp=SPP_PT, seed=s)).combined[..., :3]
              .astype(np.float64) for s in (1, 2))
    fig = compare(c1, c2, s1, s2)
    print(f"\npoint_soft as a sphere: mean VolCache/Cycles {np.round(fig['mean_ratio'], 4)}")
    assert not passes(fig)
