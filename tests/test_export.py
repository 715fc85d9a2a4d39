"""Blender -> core Scene export: tiny scenes built with bpy in-process, the
exported numbers checked against Cycles' conventions (shared CYCLES.md)
computed here, and every user mistake checked for its message."""

import math

import numpy as np
import pytest

from volcache.core.errors import SceneError
from volcache.core.scene import (AreaLight, PointLight, SoftPointLight, SphereLight, SpotLight,
                                 SunLight)
from volcache.volcache_addon import blend_io
from volcache.volcache_addon.export import export_scene, signed_volume


# --------------------------------------------------------------------------- builders

def export(bpy):
    return export_scene(bpy.context.evaluated_depsgraph_get())


def add_camera(bpy, location=(0, -10, 0), rotation=(math.pi / 2, 0, 0), lens=50.0):
    cam = bpy.data.cameras.new("Cam")
    cam.lens = lens
    ob = bpy.data.objects.new("Cam", cam)
    bpy.context.scene.collection.objects.link(ob)
    ob.location, ob.rotation_euler = location, rotation
    bpy.context.scene.camera = ob
    return ob


def node_material(bpy, name, kind, socket="Surface", **inputs):
    """A material whose output `socket` is fed by one node of type `kind`."""
    m = bpy.data.materials.new(name)
    nt = m.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    node = nt.nodes.new(kind)
    set_inputs(node, inputs)
    nt.links.new(node.outputs[0], out.inputs[socket])
    return m


def set_inputs(node, inputs):
    for k, v in inputs.items():
        s = [i for i in node.inputs if i.name == k and i.enabled][0]
        s.default_value = (*v, 1.0) if isinstance(v, tuple) and len(v) == 3 and s.type == "RGBA" else v


def plane(bpy, mat=None, location=(0, 0, 0), size=2.0):
    bpy.ops.mesh.primitive_plane_add(size=size, location=location)
    ob = bpy.context.object
    if mat is not None:
        ob.data.materials.append(mat)
    return ob


def cube(bpy, mat=None, location=(0, 0, 0), size=2.0, name=None):
    bpy.ops.mesh.primitive_cube_add(size=size, location=location)
    ob = bpy.context.object
    if name:
        ob.name = name
    if mat is not None:
        ob.data.materials.append(mat)
    return ob


def add_light(bpy, kind, name="L", location=(0, 0, 3), rotation=(0, 0, 0), **props):
    data = bpy.data.lights.new(name, kind)
    for k, v in props.items():
        setattr(data, k, v)
    ob = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(ob)
    ob.location, ob.rotation_euler = location, rotation
    return ob


def fog(bpy, name="Fog", **inputs):
    return node_material(bpy, name, "ShaderNodeVolumeScatter", "Volume", **inputs)


def world_nodes(bpy):
    w = bpy.data.worlds.new("W")
    bpy.context.scene.world = w
    return w.node_tree, w.node_tree.get_output_node("CYCLES")


@pytest.fixture
def bpy(bpy_empty):
    """An empty scene with a camera."""
    add_camera(bpy_empty)
    return bpy_empty


# --------------------------------------------------------------------------- surfaces

def test_diffuse_and_emission_numbers_and_world_space(bpy):
    plane(bpy, node_material(bpy, "Blue", "ShaderNodeBsdfDiffuse", Color=(0.2, 0.4, 0.6)),
          location=(1, 2, 3))
    plane(bpy, node_material(bpy, "Glow", "ShaderNodeEmission", Color=(1.0, 0.5, 0.25),
                             Strength=3.0), location=(0, 0, -1))
    s = export(bpy)
    assert s.material_names == ["Blue", "Glow"] or s.material_names == ["Glow", "Blue"]
    i = s.material_names.index("Blue")
    j = s.material_names.index("Glow")
    np.testing.assert_allclose(s.material_albedo[i], (0.2, 0.4, 0.6), rtol=1e-6)
    np.testing.assert_allclose(s.material_emission[i], 0)
    np.testing.assert_allclose(s.material_albedo[j], 0)
    np.testing.assert_allclose(s.material_emission[j], (3.0, 1.5, 0.75), rtol=1e-6)
    blue = s.surface_vertices[s.surface_material == i]
    assert blue.shape == (2, 3, 3)
    np.testing.assert_allclose(blue.reshape(-1, 3).mean(0), (1, 2, 3), atol=1e-6)
    assert np.ptp(blue[..., 0]) == pytest.approx(2.0)
    assert list(s.emissive_triangles) == list(np.nonzero(s.surface_material == j)[0])


def test_principled_is_lambertian_with_emission_and_one_warning(bpy):
    m = node_material(bpy, "P", "ShaderNodeBsdfPrincipled", **{
        "Base Color": (0.3, 0.2, 0.1), "Emission Color": (1.0, 0.0, 0.5),
        "Emission Strength": 2.0, "Metallic": 0.5})
    plane(bpy, m)
    plane(bpy, m.copy(), location=(0, 0, 2))
    s = export(bpy)
    np.testing.assert_allclose(s.material_albedo[0], (0.3, 0.2, 0.1), rtol=1e-6)
    np.testing.assert_allclose(s.material_emission[0], (2.0, 0.0, 1.0), rtol=1e-6)
    w = [x for x in s.warnings if "Principled BSDF" in x]
    assert len(w) == 1 and "specular" in w[0] and "metallic" in w[0].lower()
    assert "'P'" in w[0] and "'P.001'" in w[0] and "Metallic" in w[0]


@pytest.mark.parametrize("name,value", [("Transmission Weight", 0.5), ("Alpha", 0.5),
                                         ("Subsurface Weight", 0.2)])
def test_principled_transmission_alpha_sss_are_errors(bpy, name, value):
    plane(bpy, node_material(bpy, "Glassy", "ShaderNodeBsdfPrincipled", **{name: value}))
    with pytest.raises(SceneError, match=rf"material 'Glassy'.*Principled BSDF.*'{name}'"):
        export(bpy)


def test_no_material_is_cycles_default_grey(bpy):
    plane(bpy)
    ob = plane(bpy, location=(0, 0, 1))
    ob.data.materials.append(None)  # an empty slot
    s = export(bpy)
    assert len(s.material_names) == 1
    np.testing.assert_allclose(s.material_albedo[0], 0.8, rtol=1e-6)
    np.testing.assert_allclose(s.material_emission[0], 0)
    assert len(s.surface_vertices) == 4
    assert any("default surface" in w for w in s.warnings)


def test_output_with_nothing_linked_or_no_output_renders_black(bpy):
    m1 = bpy.data.materials.new("Unlinked")
    for l in list(m1.node_tree.links):
        m1.node_tree.links.remove(l)
    m2 = bpy.data.materials.new("NoOutput")
    m2.node_tree.nodes.remove(m2.node_tree.get_output_node("CYCLES"))
    plane(bpy, m1)
    plane(bpy, m2, location=(0, 0, 1))
    add_light(bpy, "POINT", energy=10)
    s = export(bpy)
    np.testing.assert_allclose(s.material_albedo, 0)
    np.testing.assert_allclose(s.material_emission, 0)
    assert any("'Unlinked'" in w and "black" in w for w in s.warnings)
    assert any("'NoOutput'" in w and "black" in w for w in s.warnings)


def test_add_and_mix_shader_combine_linearly(bpy):
    m = bpy.data.materials.new("Combo")
    nt = m.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    a = nt.nodes.new("ShaderNodeBsdfDiffuse")
    set_inputs(a, {"Color": (1.0, 0.0, 0.0)})
    b = nt.nodes.new("ShaderNodeBsdfDiffuse")
    set_inputs(b, {"Color": (0.0, 0.0, 1.0)})
    e = nt.nodes.new("ShaderNodeEmission")
    set_inputs(e, {"Color": (1.0, 1.0, 1.0), "Strength": 4.0})
    mix = nt.nodes.new("ShaderNodeMixShader")
    mix.inputs["Fac"].default_value = 0.25
    add = nt.nodes.new("ShaderNodeAddShader")
    reroute = nt.nodes.new("NodeReroute")
    nt.links.new(a.outputs[0], mix.inputs[1])
    nt.links.new(b.outputs[0], mix.inputs[2])
    nt.links.new(mix.outputs[0], add.inputs[0])
    nt.links.new(e.outputs[0], reroute.inputs[0])
    nt.links.new(reroute.outputs[0], add.inputs[1])
    nt.links.new(add.outputs[0], out.inputs["Surface"])
    plane(bpy, m)
    s = export(bpy)
    np.testing.assert_allclose(s.material_albedo[0], (0.75, 0.0, 0.25), rtol=1e-6)
    np.testing.assert_allclose(s.material_emission[0], (4.0, 4.0, 4.0), rtol=1e-6)


@pytest.mark.parametrize("kind", ["ShaderNodeBsdfGlossy", "ShaderNodeBsdfGlass",
                                  "ShaderNodeBsdfRefraction", "ShaderNodeBsdfTransparent",
                                  "ShaderNodeBsdfTranslucent", "ShaderNodeSubsurfaceScattering",
                                  "ShaderNodeBsdfToon", "ShaderNodeBsdfHairPrincipled",
                                  "ShaderNodeHoldout", "ShaderNodeBsdfSheen"])
def test_unsupported_surface_shaders_are_errors(bpy, kind):
    m = node_material(bpy, "Shiny", kind)
    node_name = [n.name for n in m.node_tree.nodes if n.type != "OUTPUT_MATERIAL"][0]
    plane(bpy, m)
    with pytest.raises(SceneError, match=rf"material 'Shiny': node '{node_name}'.*not "
                                         r"supported.*Diffuse BSDF"):
        export(bpy)


def test_texture_on_surface_colour_is_an_error(bpy):
    m = node_material(bpy, "Tex", "ShaderNodeBsdfDiffuse")
    nt = m.node_tree
    tex = nt.nodes.new("ShaderNodeTexNoise")
    nt.links.new(tex.outputs["Color"], [n for n in nt.nodes if n.type == "BSDF_DIFFUSE"][0]
                 .inputs["Color"])
    plane(bpy, m)
    with pytest.raises(SceneError, match=r"material 'Tex'.*'Color' of node 'Diffuse BSDF' is "
                                         r"linked to 'Noise Texture'.*constant"):
        export(bpy)


def test_shared_material_listed_once(bpy):
    m = node_material(bpy, "Grey", "ShaderNodeBsdfDiffuse", Color=(0.5, 0.5, 0.5))
    plane(bpy, m)
    plane(bpy, m, location=(0, 0, 1))
    s = export(bpy)
    assert s.material_names == ["Grey"] and len(s.surface_vertices) == 4


def test_degenerate_triangles_dropped_and_counted(bpy):
    me = bpy.data.meshes.new("Degen")
    verts = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (2, 0, 0), (3, 0, 0), (4, 0, 0), (5, 5, 5)]
    faces = [(0, 1, 2), (3, 4, 5), (6, 6, 0)]  # a good one, a collinear one, a collapsed one
    me.from_pydata(verts, [], faces, shade_flat=True)
    ob = bpy.data.objects.new("Degen", me)
    bpy.context.scene.collection.objects.link(ob)
    s = export(bpy)
    assert len(s.surface_vertices) == 1
    assert any("'Degen'" in w and "2 degenerate" in w for w in s.warnings)


# --------------------------------------------------------------------------- geometry

def test_collection_instances_and_array_modifier(bpy):
    coll = bpy.data.collections.new("Prop")
    bpy.context.scene.collection.children.link(coll)
    me_cube = cube(bpy, location=(0, 0, 0))
    for c in me_cube.users_collection:
        c.objects.unlink(me_cube)
    coll.objects.link(me_cube)
    bpy.context.view_layer.layer_collection.children["Prop"].exclude = True
    for i in range(3):
        e = bpy.data.objects.new(f"Inst{i}", None)
        e.instance_type = "COLLECTION"
        e.instance_collection = coll
        e.location = (10 * i, 0, 0)
        bpy.context.scene.collection.objects.link(e)
    s = export(bpy)
    assert len(s.surface_vertices) == 3 * 12
    cx = np.sort(np.unique(np.round(s.surface_vertices.reshape(-1, 12 * 3, 3).mean(1)[:, 0])))
    np.testing.assert_allclose(cx, [0, 10, 20])

    arr = cube(bpy, location=(0, 50, 0))
    mod = arr.modifiers.new("Array", "ARRAY")
    mod.count = 4
    s = export(bpy)
    assert len(s.surface_vertices) == 3 * 12 + 4 * 12
    ys = s.surface_vertices[..., 1]
    assert (ys > 40).sum() == 4 * 12 * 3
    xs = s.surface_vertices[ys > 40][..., 0]
    assert xs.max() == pytest.approx(7.0)  # 4 cubes of size 2 side by side from x = -1


def test_subdivision_modifier_applied_and_curves_meshed(bpy):
    ob = cube(bpy)
    m = ob.modifiers.new("Sub", "SUBSURF")
    m.levels = 1
    bpy.ops.curve.primitive_bezier_circle_add(location=(0, 0, 5))
    bpy.context.object.data.extrude = 0.2
    s = export(bpy)
    n_cube = 6 * 4 * 2
    assert len(s.surface_vertices) > n_cube
    z = s.surface_vertices.reshape(-1, 9)[:, 2::3].mean(1)
    assert (z < 2).sum() == n_cube


def test_render_hidden_objects_and_collections_skipped(bpy):
    plane(bpy).hide_render = True
    coll = bpy.data.collections.new("Hidden")
    bpy.context.scene.collection.children.link(coll)
    coll.hide_render = True
    ob = plane(bpy, location=(0, 0, 1))
    for c in ob.users_collection:
        c.objects.unlink(ob)
    coll.objects.link(ob)
    keep = plane(bpy, location=(0, 0, 2))
    s = export(bpy)
    assert len(s.surface_vertices) == 2
    np.testing.assert_allclose(s.surface_vertices[..., 2], 2)
    keep.hide_render = True
    with pytest.raises(SceneError, match="nothing VolCache can render"):
        export(bpy)


# --------------------------------------------------------------------------- media

def test_volume_scatter_container(bpy):
    cube(bpy, fog(bpy, Color=(0.5, 0.6, 0.7), Density=0.2), name="FogBox", size=4)
    s = export(bpy)
    assert s.medium is not None and not s.medium.fills_world
    np.testing.assert_allclose(s.medium.sigma_s, 0.2 * np.array([0.5, 0.6, 0.7]), rtol=1e-6)
    np.testing.assert_allclose(s.medium.sigma_a, 0, atol=1e-12)
    assert s.boundary_vertices.shape == (12, 3, 3) and len(s.surface_vertices) == 0
    assert signed_volume(s.boundary_vertices.astype(np.float64)) == pytest.approx(64.0, rel=1e-6)


def _principled_volume_sigma_a(c, ac, d):
    return np.maximum(1 - np.array(c), 0) * np.maximum(1 - np.sqrt(np.array(ac)), 0) * d


@pytest.mark.parametrize("kind,inputs,sigma_s,sigma_a", [
    ("ShaderNodeVolumeAbsorption", {"Color": (0.2, 0.5, 0.9), "Density": 2.0},
     (0, 0, 0), (1.6, 1.0, 0.2)),
    ("ShaderNodeVolumePrincipled", {"Color": (0.3, 0.5, 0.8), "Absorption Color": (0.25, 0.5, 0.0),
                                    "Density": 0.5},
     (0.15, 0.25, 0.4), _principled_volume_sigma_a((0.3, 0.5, 0.8), (0.25, 0.5, 0.0), 0.5)),
    ("ShaderNodeVolumeCoefficients", {"Absorption Coefficients": (0.1, 0.2, 0.3),
                                      "Scatter Coefficients": (0.4, 0.5, 0.6)},
     (0.4, 0.5, 0.6), (0.1, 0.2, 0.3)),
])
def test_volume_nodes_coefficients_in_world(bpy, kind, inputs, sigma_s, sigma_a):
    nt, out = world_nodes(bpy)
    node = nt.nodes.new(kind)
    set_inputs(node, inputs)
    nt.links.new(node.outputs[0], out.inputs["Volume"])
    add_light(bpy, "POINT", energy=10)
    s = export(bpy)
    assert s.medium.fills_world and len(s.boundary_vertices) == 0
    np.testing.assert_allclose(s.medium.sigma_s, sigma_s, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(s.medium.sigma_a, sigma_a, rtol=1e-6, atol=1e-12)


def test_scatter_plus_absorption_add_shader(bpy):
    m = fog(bpy, "Sum", Color=(1.0, 0.8, 0.6), Density=0.5)
    nt = m.node_tree
    out = nt.get_output_node("CYCLES")
    sc = [n for n in nt.nodes if n.type == "VOLUME_SCATTER"][0]
    ab = nt.nodes.new("ShaderNodeVolumeAbsorption")
    set_inputs(ab, {"Color": (0.5, 0.5, 0.0), "Density": 0.2})
    add = nt.nodes.new("ShaderNodeAddShader")
    nt.links.new(sc.outputs[0], add.inputs[0])
    nt.links.new(ab.outputs[0], add.inputs[1])
    nt.links.new(add.outputs[0], out.inputs["Volume"])
    cube(bpy, m)
    s = export(bpy)
    np.testing.assert_allclose(s.medium.sigma_s, (0.5, 0.4, 0.3), rtol=1e-6)
    np.testing.assert_allclose(s.medium.sigma_a, (0.1, 0.1, 0.2), rtol=1e-6)


def test_texture_into_density_is_an_error(bpy):
    m = fog(bpy, "Smoke")
    nt = m.node_tree
    tex = nt.nodes.new("ShaderNodeTexNoise")
    nt.links.new(tex.outputs["Fac"], [n for n in nt.nodes if n.type == "VOLUME_SCATTER"][0]
                 .inputs["Density"])
    cube(bpy, m)
    with pytest.raises(SceneError, match=r"material 'Smoke'.*'Density' of node 'Volume "
                                         r"Scatter'.*heterogeneous"):
        export(bpy)


def test_anisotropy_is_an_error(bpy):
    cube(bpy, fog(bpy, "Forward", Anisotropy=0.5))
    with pytest.raises(SceneError, match=r"material 'Forward'.*'Volume Scatter' has "
                                         r"Anisotropy 0.5.*isotropic"):
        export(bpy)


def test_two_media_are_an_error_but_one_material_on_two_containers_is_fine(bpy):
    f = fog(bpy, "FogA", Density=0.1)
    cube(bpy, f, name="BoxA")
    cube(bpy, f, location=(5, 0, 0), name="BoxB")
    s = export(bpy)
    assert s.boundary_vertices.shape == (24, 3, 3)
    cube(bpy, fog(bpy, "FogB", Density=0.3), location=(10, 0, 0), name="BoxC")
    with pytest.raises(SceneError, match=r"two different media.*'FogA'.*'BoxC'.*'FogB'"):
        export(bpy)


def test_world_volume_and_container_are_two_media(bpy):
    nt, out = world_nodes(bpy)
    node = nt.nodes.new("ShaderNodeVolumeScatter")
    nt.links.new(node.outputs[0], out.inputs["Volume"])
    cube(bpy, fog(bpy, "Fog"), name="Box")
    with pytest.raises(SceneError, match=r"two media.*World 'W'.*'Box'"):
        export(bpy)


def test_open_container_is_an_error(bpy):
    import bmesh
    ob = cube(bpy, fog(bpy), name="Leaky")
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.delete(bm, geom=[bm.faces[0]], context="FACES_ONLY")
    bm.to_mesh(ob.data)
    bm.free()
    with pytest.raises(SceneError, match=r"container 'Leaky'.*not a closed mesh \(4 open "
                                         r"edges"):
        export(bpy)


def test_container_welded_by_position_is_closed(bpy):
    import bmesh
    ob = cube(bpy, fog(bpy), name="Split")
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bmesh.ops.split_edges(bm, edges=bm.edges[:])  # every face on its own vertices
    bm.to_mesh(ob.data)
    bm.free()
    assert len(ob.data.vertices) == 24
    s = export(bpy)
    assert s.boundary_vertices.shape == (12, 3, 3)


def test_inward_container_is_flipped_and_warned(bpy):
    import bmesh
    ob = cube(bpy, fog(bpy), name="Inside")
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bmesh.ops.reverse_faces(bm, faces=bm.faces[:])
    bm.to_mesh(ob.data)
    bm.free()
    me = ob.data
    loc = np.array([v.co[:] for v in me.vertices])
    me.calc_loop_triangles()
    tri = np.array([t.vertices[:] for t in me.loop_triangles])
    assert signed_volume(loc[tri]) < 0  # the mesh really is inside out
    s = export(bpy)
    assert signed_volume(s.boundary_vertices.astype(np.float64)) == pytest.approx(8.0, rel=1e-6)
    assert any("'Inside'" in w and "inward" in w for w in s.warnings)


def test_mirrored_container_instance_stays_outward(bpy):
    ob = cube(bpy, fog(bpy), name="Mirror")
    ob.scale = (-1, 1, 2)
    s = export(bpy)
    assert signed_volume(s.boundary_vertices.astype(np.float64)) == pytest.approx(16.0, rel=1e-6)
    assert not any("inward" in w for w in s.warnings)


def test_inconsistent_container_orientation_is_an_error(bpy):
    import bmesh
    ob = cube(bpy, fog(bpy), name="Mixed")
    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bm.faces.ensure_lookup_table()
    bmesh.ops.reverse_faces(bm, faces=[bm.faces[0]])
    bm.to_mesh(ob.data)
    bm.free()
    with pytest.raises(SceneError, match=r"'Mixed'.*inconsistent orientation.*Recalculate"):
        export(bpy)


def test_volume_inside_surface_is_ignored(bpy):
    m = node_material(bpy, "Both", "ShaderNodeBsdfDiffuse")
    sc = m.node_tree.nodes.new("ShaderNodeVolumeScatter")
    m.node_tree.links.new(sc.outputs[0], m.node_tree.get_output_node("CYCLES").inputs["Volume"])
    cube(bpy, m)
    s = export(bpy)
    assert s.medium is None and len(s.surface_vertices) == 12
    assert any("'Both'" in w and "Volume is ignored" in w for w in s.warnings)


# --------------------------------------------------------------------------- world

def test_world_background_colour_times_strength(bpy):
    nt, out = world_nodes(bpy)
    bg = nt.nodes["Background"]
    set_inputs(bg, {"Color": (0.1, 0.2, 0.4), "Strength": 2.5})
    plane(bpy)
    s = export(bpy)
    np.testing.assert_allclose(s.background, (0.25, 0.5, 1.0), rtol=1e-6)


def test_world_texture_is_an_error(bpy):
    nt, out = world_nodes(bpy)
    sky = nt.nodes.new("ShaderNodeTexSky")
    nt.links.new(sky.outputs[0], nt.nodes["Background"].inputs["Color"])
    plane(bpy)
    with pytest.raises(SceneError, match=r"World 'W'.*'Color' of node 'Background' is linked "
                                         r"to 'Sky Texture'"):
        export(bpy)


# --------------------------------------------------------------------------- lights

def only_light(s, cls):
    assert len(s.lights) == 1 and isinstance(s.lights[0], cls), s.lights
    return s.lights[0]


def test_point_light_intensity_with_exposure_and_colour(bpy):
    add_light(bpy, "POINT", location=(1, 2, 3), energy=100.0, color=(1.0, 0.5, 0.25),
              shadow_soft_size=0.0, exposure=1.5)
    l = only_light(export(bpy), PointLight)
    np.testing.assert_allclose(l.position, (1, 2, 3))
    np.testing.assert_allclose(l.intensity, 100 * 2 ** 1.5 / (4 * math.pi) * np.array([1, .5, .25]),
                               rtol=1e-6)


def test_point_light_radius_is_a_sphere_or_with_soft_falloff_a_facing_disk(bpy):
    add_light(bpy, "POINT", energy=50.0, shadow_soft_size=0.3, use_soft_falloff=False)
    s = export(bpy)
    l = only_light(s, SphereLight)
    assert l.radius == pytest.approx(0.3)
    np.testing.assert_allclose(l.radiance, 50 / (4 * math.pi ** 2 * 0.09), rtol=1e-6)
    bpy.data.lights["L"].use_soft_falloff = True      # Blender's default
    s = export(bpy)
    l = only_light(s, SoftPointLight)
    assert l.radius == pytest.approx(0.3)
    np.testing.assert_allclose(l.radiance, 50 / (4 * math.pi ** 2 * 0.09), rtol=1e-6)
    assert not any("Soft Falloff" in w for w in s.warnings)


def test_light_temperature_and_normalize_off(bpy):
    ob = add_light(bpy, "POINT", energy=10.0, shadow_soft_size=0.0, use_temperature=True,
                   temperature=3000.0, normalize=False)
    tc = np.array(ob.data.temperature_color[:3])
    assert tc[0] > tc[2]
    l = only_light(export(bpy), PointLight)
    np.testing.assert_allclose(l.intensity, 10 / math.pi * tc, rtol=1e-6)


def test_spot_light_cone_and_radius_warning(bpy):
    add_light(bpy, "SPOT", name="Spot", location=(0, 0, 5), rotation=(math.pi / 2, 0, 0),
              energy=200.0, spot_size=math.radians(60), spot_blend=0.3, shadow_soft_size=0.2)
    s = export(bpy)
    l = only_light(s, SpotLight)
    np.testing.assert_allclose(l.direction, (0, 1, 0), atol=1e-6)  # local -Z rotated 90 deg about X
    assert l.cos_half == pytest.approx(math.cos(math.radians(30)))
    assert l.smooth == pytest.approx((1 - math.cos(math.radians(30))) * 0.3)
    np.testing.assert_allclose(l.intensity, 200 / (4 * math.pi), rtol=1e-6)
    assert any("'Spot'" in w and "radius" in w and "treated as 0" in w for w in s.warnings)


@pytest.mark.parametrize("shape,size,size_y,scale,ellipse", [
    ("SQUARE", 1.5, 9.0, (2, 1, 1), False), ("RECTANGLE", 1.5, 0.5, (2, 3, 1), False),
    ("DISK", 2.0, 9.0, (1, 1, 1), True), ("ELLIPSE", 2.0, 1.0, (1, 2, 5), True)])
def test_area_light_shapes_after_object_scale(bpy, shape, size, size_y, scale, ellipse):
    ob = add_light(bpy, "AREA", location=(0, 0, 4), energy=100.0, shape=shape, size=size,
                   size_y=size_y, color=(1.0, 0.8, 0.6))
    ob.scale = scale
    l = only_light(export(bpy), AreaLight)
    sy = size if shape in ("SQUARE", "DISK") else size_y
    np.testing.assert_allclose(l.u_axis, (size * scale[0], 0, 0), rtol=1e-6)
    np.testing.assert_allclose(l.v_axis, (0, sy * scale[1], 0), rtol=1e-6)
    np.testing.assert_allclose(l.normal, (0, 0, -1), atol=1e-6)
    area = size * scale[0] * sy * scale[1] * (math.pi / 4 if ellipse else 1)
    assert l.shape == ("ellipse" if ellipse else "rectangle")
    assert l.area == pytest.approx(area)
    np.testing.assert_allclose(l.radiance, 100 / (math.pi * area) * np.array([1, .8, .6]),
                               rtol=1e-6)


def test_area_light_rotated_and_unnormalized(bpy):
    add_light(bpy, "AREA", location=(1, 1, 1), rotation=(0, math.pi / 2, 0), energy=30.0,
              size=2.0, normalize=False)
    l = only_light(export(bpy), AreaLight)
    np.testing.assert_allclose(l.normal, (-1, 0, 0), atol=1e-6)  # local -Z after 90 deg about Y
    np.testing.assert_allclose(l.position, (1, 1, 1), atol=1e-6)
    np.testing.assert_allclose(l.radiance, 30 / math.pi, rtol=1e-6)


def test_area_light_spread_is_an_error(bpy):
    add_light(bpy, "AREA", name="Narrow", energy=10.0, spread=math.radians(60))
    with pytest.raises(SceneError, match=r"light 'Narrow'.*spread 60.0.*not supported"):
        export(bpy)


def test_sun_light(bpy):
    add_light(bpy, "SUN", rotation=(math.radians(30), 0, 0), energy=3.0, angle=math.radians(2))
    l = only_light(export(bpy), SunLight)
    np.testing.assert_allclose(l.direction, (0, -math.sin(math.radians(30)),
                                             math.cos(math.radians(30))), atol=1e-6)
    np.testing.assert_allclose(l.irradiance, 3.0, rtol=1e-6)
    assert l.angle == pytest.approx(math.radians(2))


def test_sun_in_world_volume_is_warned(bpy):
    nt, out = world_nodes(bpy)
    node = nt.nodes.new("ShaderNodeVolumeScatter")
    nt.links.new(node.outputs[0], out.inputs["Volume"])
    add_light(bpy, "SUN", energy=3.0)
    s = export(bpy)
    assert any("sun in a World volume" in w for w in s.warnings)


def test_film_exposure_scales_every_emitter(bpy):
    bpy.context.scene.cycles.film_exposure = 2.0
    add_light(bpy, "POINT", energy=4 * math.pi, shadow_soft_size=0.0)
    plane(bpy, node_material(bpy, "Glow", "ShaderNodeEmission", Strength=1.5))
    s = export(bpy)
    np.testing.assert_allclose(s.lights[0].intensity, 2.0, rtol=1e-6)
    np.testing.assert_allclose(s.material_emission[0], 3.0, rtol=1e-6)


# --------------------------------------------------------------------------- camera, settings

def test_camera_frame_rotation_resolution(bpy_empty):
    bpy = bpy_empty
    ob = add_camera(bpy, location=(1, -8, 2), rotation=(math.radians(80), 0, math.radians(10)))
    ob.data.shift_x = 0.1
    ob.data.clip_start, ob.data.clip_end = 0.5, 50.0
    ob.scale = (2, 2, 2)  # Cycles ignores the camera's scale
    sc = bpy.context.scene
    sc.render.resolution_x, sc.render.resolution_y, sc.render.resolution_percentage = 400, 300, 50
    plane(bpy)
    s = export(bpy)
    assert (s.width, s.height) == (200, 150)
    hx = 18 / 50  # sensor 36 mm, lens 50 mm, horizontal fit
    np.testing.assert_allclose(s.camera.frame, (-hx + 0.1 * 2 * hx, hx + 0.1 * 2 * hx,
                                                -hx * 0.75, hx * 0.75), rtol=1e-5)
    np.testing.assert_allclose(s.camera.position, (1, -8, 2), atol=1e-6)
    R = np.array(ob.matrix_world.to_3x3().normalized())
    np.testing.assert_allclose(s.camera.rotation, R, atol=1e-6)
    assert (s.camera.clip_start, s.camera.clip_end) == pytest.approx((0.5, 50.0))
    # the ray through the frame's centre on z = -1 (shifted) is the view axis plus shift
    fx = (s.camera.frame[0] + s.camera.frame[1]) / 2
    local = np.array([fx, 0, -1]) / np.linalg.norm([fx, 0, -1])
    _, d, _ = s.camera.rays(np.array([0.5]), np.array([0.5]))
    np.testing.assert_allclose(d[0], R @ local, atol=1e-6)


def test_vertical_sensor_fit(bpy_empty):
    ob = add_camera(bpy_empty)
    ob.data.sensor_fit = "VERTICAL"
    r = bpy_empty.context.scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = 400, 300, 100
    plane(bpy_empty)
    s = export(bpy_empty)
    hy = 12 / 50  # sensor height 24 mm, lens 50 mm
    np.testing.assert_allclose(s.camera.frame, (-hy * 4 / 3, hy * 4 / 3, -hy, hy), rtol=1e-5)


@pytest.mark.parametrize("kind,word", [("ORTHO", "orthographic"), ("PANO", "panoramic")])
def test_non_perspective_camera_is_an_error(bpy, kind, word):
    bpy.context.scene.camera.data.type = kind
    plane(bpy)
    with pytest.raises(SceneError, match=rf"camera 'Cam' is {word}; only perspective"):
        export(bpy)


def test_no_camera_is_an_error(bpy_empty):
    plane(bpy_empty)
    with pytest.raises(SceneError, match=r"scene 'Scene' has no camera"):
        export(bpy_empty)


def test_empty_scene_is_an_error(bpy):
    with pytest.raises(SceneError, match=r"nothing VolCache can render"):
        export(bpy)


def test_bounces_from_cycles_settings(bpy):
    cy = bpy.context.scene.cycles
    cy.max_bounces, cy.diffuse_bounces, cy.volume_bounces, cy.transparent_max_bounces = 20, 7, 5, 3
    plane(bpy)
    b = export(bpy).bounces
    assert (b.total, b.diffuse, b.volume, b.transparent) == (20, 7, 5, 3)


def test_scene_saves_and_loads(bpy, tmp_path):
    from volcache.core.scene import Scene
    cube(bpy, fog(bpy), size=6)
    plane(bpy, node_material(bpy, "D", "ShaderNodeBsdfDiffuse"))
    add_light(bpy, "AREA", energy=10.0)
    s = export(bpy)
    s.save(tmp_path / "s.npz")
    t = Scene.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(t.boundary_vertices, s.boundary_vertices)
    assert [l.kind for l in t.lights] == ["area"] and t.warnings == s.warnings


# --------------------------------------------------------------------------- blend_io

def test_load_blend_missing_or_not_a_blend(tmp_path):
    with pytest.raises(SceneError, match=r"does not exist"):
        blend_io.load_blend(tmp_path / "nope.blend")
    junk = tmp_path / "junk.blend"
    junk.write_text("not a blend file")
    with pytest.raises(SceneError, match=r"not a \.blend file"):
        blend_io.load_blend(junk)


def test_load_blend_uses_render_settings(bpy, tmp_path):
    ob = cube(bpy)
    m = ob.modifiers.new("Sub", "SUBSURF")
    m.levels, m.render_levels = 0, 1
    hidden = plane(bpy, location=(0, 0, 5))
    hidden.hide_viewport = True  # hidden in the viewport, rendered
    gone = plane(bpy, location=(0, 0, 9))
    gone.hide_render = True
    path = tmp_path / "t.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True)
    s = blend_io.load_blend(path)
    assert s.name == "t"
    z = s.surface_vertices[..., 2].mean(1)
    assert (z < 2).sum() == 6 * 4 * 2  # render level 1
    assert (np.abs(z - 5) < 1e-6).sum() == 2 and not (z > 8).any()
