"""Blender depsgraph -> core Scene (`volcache.core.scene.Scene`).

`export_scene(depsgraph, scene=None)` reads every object instance of the
depsgraph (instancing included; modifiers, curves and text evaluated to
meshes), the materials' Cycles node trees, the World, the lights and the
camera, and converts them with Cycles' conventions (shared CYCLES.md, and
the checks listed at the end of this docstring). What VolCache cannot
represent raises `SceneError` with a message naming the object, material,
node or setting; where an approximation is taken a sentence goes into
`scene.warnings`.

Geometry goes through `foreach_get` into NumPy, one `to_mesh()` per distinct
evaluated object (instances reuse it with their own matrix), never a Python
loop over vertices or triangles.

Conventions confirmed here against Cycles renders (bpy 5.0.1):
- Area light radiance P / (pi A) with A after object scale; `normalize` off
  gives P / pi (no division by the area); point light without radius is a
  delta of intensity P / (4 pi); a sun of irradiance E with any angle.
- `exposure` multiplies by 2^exposure; `use_temperature` multiplies the colour
  by `temperature_color`.
- A point light with radius and `use_soft_falloff` off is a sphere of radiance
  P / (4 pi^2 r^2); with soft falloff on (Blender's default) Cycles uses a
  disk of the same radiance and radius facing each shading point instead
  (`SoftPointLight`).
- A mesh without material renders as Cycles' default surface, a Principled
  BSDF with base colour 0.8 (so: grey 0.8 Lambertian plus a specular lobe,
  warned). A material whose output has nothing linked, or no output node,
  renders black and opaque.
- Volume Absorption sigma_a = (1 - colour) density; Volume Scatter
  sigma_t = colour density; Principled Volume sigma_a =
  max(1 - colour, 0) max(1 - sqrt(absorption colour), 0) density; Volume
  Coefficients as given.
- A container with inward-facing normals is rendered inside out by Cycles
  (the medium is entered through the far side): it is flipped here and
  warned about.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.errors import SceneError
from ..core.scene import (AreaLight, Bounces, Camera, Medium, PointLight, Scene, SoftPointLight,
                          SphereLight, SpotLight, SunLight)

# Albedo Lambertian stands in for Cycles' default surface (Principled BSDF,
# base colour 0.8) and for materials without a node tree.
DEFAULT_ALBEDO = 0.8

SURFACE_NODES = "Diffuse BSDF, Principled BSDF (as Lambertian), Emission, Add Shader, Mix Shader"
VOLUME_NODES = ("Volume Scatter, Volume Absorption, Principled Volume, Volume Coefficients, "
                "Add Shader, Mix Shader")
WORLD_NODES = "Background, Emission, Add Shader, Mix Shader"

# Object types whose evaluated geometry is a mesh (curves, text, metaballs).
MESH_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}
SKIPPED_TYPES = {"EMPTY", "CAMERA", "ARMATURE", "LATTICE", "SPEAKER", "LIGHT_PROBE",
                 "GPENCIL", "GREASEPENCIL", "IMAGE"}


class _Warnings(list):
    """scene.warnings without repeats."""

    def __init__(self):
        super().__init__()
        self.principled = []  # materials whose Principled BSDF became Lambertian (warned once)

    def add(self, msg):
        if msg not in self:
            self.append(msg)


# --------------------------------------------------------------------------- node helpers

def _input(node, name):
    """The visible input socket called `name` (Volume Scatter has a hidden
    duplicate "Weight" and hidden phase-model sockets, so `inputs[name]`
    may pick the wrong one)."""
    found = None
    for s in node.inputs:
        if s.name == name or s.identifier == name:
            if s.enabled:
                return s
            found = found or s
    if found is None:
        raise SceneError(f"node '{node.name}' has no input '{name}' (Blender version mismatch?)")
    return found


def _links(socket):
    return [l for l in socket.links if l.is_valid and not getattr(l, "is_muted", False)]


def _source(socket):
    """(node, output socket) feeding `socket`, through reroutes and muted
    nodes; None when nothing is connected."""
    links = _links(socket)
    if not links:
        return None
    node, out = links[0].from_node, links[0].from_socket
    for _ in range(256):
        if node.bl_idname == "NodeReroute":
            links = _links(node.inputs[0])
        elif getattr(node, "mute", False):
            # a muted node passes its internal link through (or nothing)
            inner = [l for l in node.internal_links if l.to_socket == out]
            if not inner:
                return None
            links = _links(inner[0].from_socket)
        else:
            return node, out
        if not links:
            return None
        node, out = links[0].from_node, links[0].from_socket
    raise SceneError(f"node '{node.name}': reroute cycle")


def _const(node, name, where, what="value"):
    """An unlinked input's value as float64 array (RGB for colours)."""
    s = _input(node, name)
    if _source(s) is not None:
        src = _source(s)[0]
        raise SceneError(f"{where}: input '{s.name}' of node '{node.name}' is linked to "
                         f"'{src.name}'; only constant (unlinked) {what}s are supported "
                         "(no textures or node math)")
    v = s.default_value
    try:
        a = np.array(v[:], dtype=np.float64)
    except TypeError:
        return float(v)
    return a[:3] if a.size >= 3 else a


def _is_linked(node, name):
    return _source(_input(node, name)) is not None


# --------------------------------------------------------------------------- shaders

class _Surf:
    """A linear combination of supported surface closures."""

    def __init__(self, albedo=(0, 0, 0), emission=(0, 0, 0)):
        self.albedo = np.asarray(albedo, np.float64)
        self.emission = np.asarray(emission, np.float64)

    def scaled(self, w):
        return _Surf(self.albedo * w, self.emission * w)

    def __add__(self, o):
        return _Surf(self.albedo + o.albedo, self.emission + o.emission)


class _Vol:
    def __init__(self, sigma_s=(0, 0, 0), sigma_a=(0, 0, 0)):
        self.sigma_s = np.asarray(sigma_s, np.float64)
        self.sigma_a = np.asarray(sigma_a, np.float64)

    def scaled(self, w):
        return _Vol(self.sigma_s * w, self.sigma_a * w)

    def __add__(self, o):
        return _Vol(self.sigma_s + o.sigma_s, self.sigma_a + o.sigma_a)


def _combine(node, where, recurse):
    """Add Shader / Mix Shader, or None if `node` is neither."""
    if node.type == "ADD_SHADER":
        a, b = [s for s in node.inputs if s.type == "SHADER"][:2]
        return recurse(a) + recurse(b)
    if node.type == "MIX_SHADER":
        f = float(np.clip(_const(node, "Fac", where, "mix factor"), 0.0, 1.0))
        a, b = [s for s in node.inputs if s.type == "SHADER"][:2]
        return recurse(a).scaled(1 - f) + recurse(b).scaled(f)
    return None


def _eval_surface(socket, where, warn, depth=0):
    src = _source(socket)
    if src is None:
        return _Surf()
    node = src[0]
    if depth > 64:
        raise SceneError(f"{where}: shader graph too deep")
    comb = _combine(node, where, lambda s: _eval_surface(s, where, warn, depth + 1))
    if comb is not None:
        return comb
    t = node.type
    if t == "BSDF_DIFFUSE":
        c = _const(node, "Color", where, "colour")
        if _is_linked(node, "Roughness") or float(_input(node, "Roughness").default_value) > 0:
            warn.add(f"{where}: Diffuse BSDF '{node.name}' has a roughness (Oren-Nayar in "
                     "Cycles); VolCache renders it Lambertian")
        if _is_linked(node, "Normal"):
            warn.add(f"{where}: the normal map on '{node.name}' is ignored")
        return _Surf(albedo=c)
    if t == "BSDF_PRINCIPLED":
        return _principled(node, where, warn)
    if t == "EMISSION":
        c = _const(node, "Color", where, "colour")
        s = float(_const(node, "Strength", where, "strength"))
        return _Surf(emission=c * s)
    names = {"BSDF_GLOSSY": "glossy", "BSDF_ANISOTROPIC": "glossy", "BSDF_GLASS": "transmissive",
             "BSDF_REFRACTION": "transmissive", "BSDF_TRANSPARENT": "transparent",
             "BSDF_TRANSLUCENT": "transmissive", "SUBSURFACE_SCATTERING": "subsurface",
             "BSDF_TOON": "toon", "BSDF_HAIR": "hair", "BSDF_HAIR_PRINCIPLED": "hair",
             "BSDF_SHEEN": "sheen", "BSDF_VELVET": "sheen", "BSDF_METALLIC": "metallic",
             "HOLDOUT": "holdout", "BSDF_RAY_PORTAL": "portal", "GROUP": "node group"}
    kind = names.get(t, "")
    raise SceneError(f"{where}: node '{node.name}' ({node.bl_label}{', ' + kind if kind else ''}) "
                     f"is not supported in a Surface; VolCache supports {SURFACE_NODES} "
                     "(Lambertian surfaces only)")


PRINCIPLED_IGNORED = ("Metallic", "Coat Weight", "Sheen Weight", "Anisotropic")


def _principled(node, where, warn):
    for name, what in (("Transmission Weight", "transmission"), ("Alpha", "alpha"),
                       ("Subsurface Weight", "subsurface scattering")):
        try:
            s = _input(node, name)
        except SceneError:
            continue
        v = float(s.default_value)
        bad = _source(s) is not None or (v < 1.0 if name == "Alpha" else v > 0.0)
        if bad:
            raise SceneError(f"{where}: Principled BSDF '{node.name}' has {what} "
                             f"('{name}' = {v:g}{', linked' if _source(s) else ''}); only "
                             "opaque Lambertian surfaces are supported (set it to "
                             f"{'1' if name == 'Alpha' else '0'} or use a Diffuse BSDF)")
    c = _const(node, "Base Color", where, "colour")
    em = np.zeros(3)
    try:
        ec = _const(node, "Emission Color", where, "colour")
        es = float(_const(node, "Emission Strength", where, "strength"))
        em = ec * es
    except SceneError as e:
        if "has no input" not in str(e):
            raise
    used = [n for n in PRINCIPLED_IGNORED
            if any(s.name == n for s in node.inputs) and float(_input(node, n).default_value) > 0]
    warn.principled.append(f"{where}" + (f" ({', '.join(used)} > 0)" if used else ""))
    return _Surf(albedo=c, emission=em)


def _check_isotropic(node, where):
    phase = getattr(node, "phase", "HENYEY_GREENSTEIN")
    if phase != "HENYEY_GREENSTEIN":
        raise SceneError(f"{where}: node '{node.name}' uses the {phase.replace('_', '-').title()} "
                         "phase function; only isotropic scattering (Henyey-Greenstein with "
                         "Anisotropy 0) is supported")
    g = _const(node, "Anisotropy", where, "anisotropy")
    if abs(float(g)) > 1e-6:
        raise SceneError(f"{where}: node '{node.name}' has Anisotropy {float(g):g}; only "
                         "isotropic media (Anisotropy 0) are supported")


def _eval_volume(socket, where, depth=0):
    src = _source(socket)
    if src is None:
        return _Vol()
    node = src[0]
    if depth > 64:
        raise SceneError(f"{where}: shader graph too deep")
    comb = _combine(node, where, lambda s: _eval_volume(s, where, depth + 1))
    if comb is not None:
        return comb
    t = node.type
    what = "homogeneous value (heterogeneous media are not supported)"
    if t in ("VOLUME_SCATTER", "VOLUME_ABSORPTION", "PRINCIPLED_VOLUME"):
        c = _const(node, "Color", where, what)
        d = max(float(_const(node, "Density", where, what)), 0.0)  # Cycles clamps at 0
        if t == "VOLUME_SCATTER":
            _check_isotropic(node, where)
            return _Vol(sigma_s=c * d)
        if t == "VOLUME_ABSORPTION":
            return _Vol(sigma_a=(1 - c) * d)
        _check_isotropic(node, where)
        for name in ("Emission Strength", "Blackbody Intensity"):
            if float(_const(node, name, where, what)) > 0:
                raise SceneError(f"{where}: Principled Volume '{node.name}' has '{name}' > 0; "
                                 "emissive media are not supported")
        ac = _const(node, "Absorption Color", where, what)
        sa = np.maximum(1 - c, 0) * np.maximum(1 - np.sqrt(np.maximum(ac, 0)), 0) * d
        return _Vol(sigma_s=c * d, sigma_a=sa)
    if t == "VOLUME_COEFFICIENTS":
        _check_isotropic(node, where)
        em = _const(node, "Emission Coefficients", where, what)
        if np.any(np.asarray(em) > 0):
            raise SceneError(f"{where}: Volume Coefficients '{node.name}' has emission; "
                             "emissive media are not supported")
        return _Vol(sigma_s=_const(node, "Scatter Coefficients", where, what),
                    sigma_a=_const(node, "Absorption Coefficients", where, what))
    if t == "EMISSION":
        raise SceneError(f"{where}: Emission '{node.name}' in a Volume (an emissive medium) "
                         f"is not supported; VolCache supports {VOLUME_NODES}")
    raise SceneError(f"{where}: node '{node.name}' ({node.bl_label}) is not supported in a "
                     f"Volume; VolCache supports {VOLUME_NODES} (homogeneous, isotropic)")


def _eval_world_surface(socket, where, depth=0):
    src = _source(socket)
    if src is None:
        return np.zeros(3)
    node = src[0]
    if node.type in ("ADD_SHADER", "MIX_SHADER"):
        a, b = [s for s in node.inputs if s.type == "SHADER"][:2]
        fa = fb = 1.0
        if node.type == "MIX_SHADER":
            f = float(np.clip(_const(node, "Fac", where, "mix factor"), 0.0, 1.0))
            fa, fb = 1 - f, f
        return (fa * _eval_world_surface(a, where, depth + 1)
                + fb * _eval_world_surface(b, where, depth + 1))
    if node.type in ("BACKGROUND", "EMISSION"):
        what = "colour (a texture or sky gives a non-constant background, not supported)"
        return _const(node, "Color", where, what) * float(_const(node, "Strength", where, what))
    raise SceneError(f"{where}: node '{node.name}' ({node.bl_label}) is not supported as the "
                     f"World surface; VolCache supports a constant {WORLD_NODES}")


class _MatInfo:
    """What a material is to VolCache: a surface (albedo, emission) or a
    container of a medium (volume only)."""

    def __init__(self, name, surface=None, volume=None):
        self.name, self.surface, self.volume = name, surface, volume

    @property
    def is_container(self):
        return self.surface is None


def _material_info(mat, warn):
    if mat is None:
        warn.add("a mesh without material (or with an empty slot) renders as Cycles' default "
                 "surface, a Principled BSDF with base colour 0.8; VolCache uses a grey "
                 f"Lambertian of albedo {DEFAULT_ALBEDO} (no specular highlight)")
        return _MatInfo("(default surface)", surface=_Surf(albedo=[DEFAULT_ALBEDO] * 3))
    where = f"material '{mat.name}'"
    nt = mat.node_tree
    if nt is None:
        warn.add(f"{where} has no node tree; rendered as a grey Lambertian (albedo "
                 f"{DEFAULT_ALBEDO})")
        return _MatInfo(mat.name, surface=_Surf(albedo=[DEFAULT_ALBEDO] * 3))
    out = nt.get_output_node("CYCLES")
    if out is None:
        warn.add(f"{where} has no Material Output for Cycles; Cycles renders it black")
        return _MatInfo(mat.name, surface=_Surf())
    surf_in, vol_in = _input(out, "Surface"), _input(out, "Volume")
    has_surface, has_volume = _source(surf_in) is not None, _source(vol_in) is not None
    disp = [s for s in out.inputs if s.name == "Displacement"]
    if disp and _source(disp[0]) is not None:
        warn.add(f"{where}: displacement is ignored")
    if has_surface:
        surf = _eval_surface(surf_in, where, warn)
        if has_volume:
            warn.add(f"{where}: its Volume is ignored (an opaque surface encloses it, so no "
                     "light reaches it in Cycles either)")
        return _MatInfo(mat.name, surface=surf)
    if has_volume:
        return _MatInfo(mat.name, volume=_eval_volume(vol_in, where))
    warn.add(f"{where}: nothing is linked to its Material Output; Cycles renders it black")
    return _MatInfo(mat.name, surface=_Surf())


# --------------------------------------------------------------------------- geometry

def _mesh_arrays(obj):
    """Local-space triangles (T, 3, 3) float64 and slot indices (T,) of an
    evaluated object, or None if it has no mesh."""
    try:
        mesh = obj.to_mesh()
    except RuntimeError:
        return None
    if mesh is None:
        return None
    try:
        if hasattr(mesh, "calc_loop_triangles"):
            mesh.calc_loop_triangles()
        nv, nt = len(mesh.vertices), len(mesh.loop_triangles)
        co = np.empty(nv * 3, np.float32)
        mesh.vertices.foreach_get("co", co)
        tri = np.empty(nt * 3, np.int32)
        mesh.loop_triangles.foreach_get("vertices", tri)
        mi = np.empty(nt, np.int32)
        mesh.loop_triangles.foreach_get("material_index", mi)
        mesh_mats = list(mesh.materials)
        smooth = np.zeros(len(mesh.polygons), bool)
        if len(smooth):
            mesh.polygons.foreach_get("use_smooth", smooth)
    finally:
        obj.to_mesh_clear()
    verts = co.reshape(-1, 3).astype(np.float64)[tri.reshape(-1, 3)]
    slots = [s.material for s in obj.material_slots] if len(obj.material_slots) else mesh_mats
    return verts, mi, slots, bool(smooth.any())


def _transform(verts, M):
    return verts @ M[:3, :3].T + M[:3, 3]


def _degenerate(v):
    """Zero-area (or collinear) triangles, relative to their edge lengths."""
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    cr = np.linalg.norm(np.cross(e1, e2), axis=1)
    return ~(cr > 1e-7 * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1))


def signed_volume(v):
    """Signed volume enclosed by triangles (T, 3, 3): positive for outward winding."""
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def _closure_check(v, where):
    """Raise unless triangles v (T, 3, 3) form a closed, consistently oriented
    surface: after welding by position every edge is shared by exactly two
    triangles, traversed once each way."""
    p = v.reshape(-1, 3)
    ext = float(np.ptp(p, axis=0).max()) if len(p) else 0.0
    tol = max(ext, 1e-9) * 1e-6
    _, ids = np.unique(np.round(p / tol).astype(np.int64), axis=0, return_inverse=True)
    ids = ids.reshape(-1, 3)
    ok = (ids[:, 0] != ids[:, 1]) & (ids[:, 1] != ids[:, 2]) & (ids[:, 0] != ids[:, 2])
    ids = ids[ok]
    if len(ids) < 4:
        raise SceneError(f"{where} is not a closed mesh (fewer than 4 faces); a medium "
                         "container must be closed (every edge shared by exactly two faces)")
    directed = np.concatenate([ids[:, [0, 1]], ids[:, [1, 2]], ids[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, counts = np.unique(undirected, axis=0, return_counts=True)
    if not (counts == 2).all():
        n_open, n_many = int((counts == 1).sum()), int((counts > 2).sum())
        raise SceneError(f"{where} is not a closed mesh ({n_open} open edges, {n_many} edges "
                         "shared by more than two faces); a medium container must be closed, "
                         "every edge shared by exactly two faces (fill the holes, or use the "
                         "World volume)")
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    if not (dcounts == 1).all():
        raise SceneError(f"{where} has faces with inconsistent orientation; recalculate its "
                         "normals (Mesh > Normals > Recalculate Outside)")


# --------------------------------------------------------------------------- lights

def _mat(m):
    return np.array([list(r) for r in m], dtype=np.float64)


def _light_node_factor(light, where):
    """Colour factor of a light's own node tree (an Emission into the Light
    Output; only unlinked values)."""
    if not getattr(light, "use_nodes", False) or light.node_tree is None:
        return np.ones(3)
    out = light.node_tree.get_output_node("CYCLES")
    if out is None:
        return np.ones(3)
    src = _source(_input(out, "Surface"))
    if src is None:
        return np.zeros(3)
    node = src[0]
    if node.type != "EMISSION":
        raise SceneError(f"{where}: node '{node.name}' in the light's node tree is not "
                         "supported (only an Emission node with constant values)")
    return (_const(node, "Color", where, "colour")
            * float(_const(node, "Strength", where, "strength")))


def _export_light(obj, M, warn, exposure, world_medium):
    L = obj.data
    where = f"light '{obj.name}'"
    if getattr(L.cycles, "is_portal", False):
        warn.add(f"{where} is a light portal; skipped")
        return None
    color = np.array(L.color[:3], np.float64)
    if getattr(L, "use_temperature", False):
        color = color * np.array(L.temperature_color[:3], np.float64)
    color = color * _light_node_factor(L, where)
    power = float(L.energy) * 2.0 ** float(getattr(L, "exposure", 0.0)) * exposure
    normalize = bool(getattr(L, "normalize", True))
    if not getattr(L, "use_shadow", True):
        warn.add(f"{where}: 'Cast Shadow' is off; VolCache always casts shadows")
    for attr, what in (("visible_diffuse", "diffuse"), ("visible_volume_scatter", "volume")):
        if not getattr(obj, attr, True):
            warn.add(f"{where}: its {what} ray visibility is off; VolCache ignores ray "
                     "visibility")
    if getattr(obj, "visible_camera", False):
        # Blender 5.0 creates lights hidden from camera rays; VolCache never shows them
        warn.add(f"{where}: its camera ray visibility is on; VolCache does not show lights "
                 "to camera rays (Blender's default)")
    if not np.any(color > 0) or power == 0:
        return None
    pos = M[:3, 3].copy()
    col = [M[:3, i] for i in range(3)]
    t = L.type
    if t == "POINT" or t == "SPOT":
        r = float(L.shadow_soft_size)
        if t == "SPOT" and r > 0:
            warn.add(f"{where}: spot light radius {r:g} is treated as 0 (a point spot); "
                     "Cycles renders a spherical spot")
            r = 0.0
        if t == "SPOT":
            if getattr(L, "use_square", False):
                raise SceneError(f"{where}: square spot lights are not supported (untick "
                                 "'Square')")
            s = np.linalg.norm(np.stack(col, 1), axis=0)
            if np.ptp(s) > 1e-6 * s.max():
                warn.add(f"{where}: non-uniform object scale makes Cycles' spot cone "
                         "elliptical; VolCache uses a round cone")
            cos_half = math.cos(float(L.spot_size) / 2)
            smooth = (1 - cos_half) * float(L.spot_blend)
            # r = 0: Cycles' Light::area is 4 -> intensity P / (4 pi); without
            # normalisation the factor is 1 / pi
            inten = power * color * (1 / (4 * math.pi) if normalize else 1 / math.pi)
            return SpotLight(pos, -col[2], inten, cos_half, smooth, name=obj.name)
        if r > 0:
            rad = power * color * (1 / (4 * math.pi ** 2 * r * r) if normalize else 1 / math.pi)
            if getattr(L, "use_soft_falloff", False):
                # Cycles' soft falloff: a disk of the sphere's radiance facing
                # each point it lights (is_sphere off in Cycles' kernel)
                return SoftPointLight(pos, r, rad, name=obj.name)
            return SphereLight(pos, r, rad, name=obj.name)
        inten = power * color * (1 / (4 * math.pi) if normalize else 1 / math.pi)
        return PointLight(pos, inten, name=obj.name)
    if t == "AREA":
        if float(L.spread) < math.pi - 1e-4:
            raise SceneError(f"{where}: area light spread {math.degrees(L.spread):.1f} deg is "
                             "not supported (only 180 deg, a Lambertian emitter)")
        shape = L.shape
        sx = float(L.size)
        sy = float(L.size_y) if shape in ("RECTANGLE", "ELLIPSE") else sx
        u, v = col[0] * sx, col[1] * sy
        ellipse = shape in ("DISK", "ELLIPSE")
        area = float(np.linalg.norm(u) * np.linalg.norm(v)) * (math.pi / 4 if ellipse else 1)
        if not area > 0:
            warn.add(f"{where} has zero area; skipped (Cycles ignores it too)")
            return None
        n = -col[2]
        if not np.linalg.norm(n) > 0:
            n = np.cross(u, v)
        rad = power * color / (math.pi * (area if normalize else 1.0))
        return AreaLight(pos, u, v, n, rad, "ellipse" if ellipse else "rectangle", name=obj.name)
    if t == "SUN":
        ang = float(L.angle)
        if world_medium:
            warn.add(f"{where}: a sun in a World volume gets no light through in Cycles "
                     "(infinite path); put the medium in a container mesh instead")
        irr = power * color
        if not normalize and ang > 0:
            # radiance = strength without normalisation -> irradiance over the disk
            irr = irr * math.pi * math.sin(ang / 2) ** 2
        return SunLight(col[2], irr, ang, name=obj.name)
    raise SceneError(f"{where}: light type {t} is not supported")


# --------------------------------------------------------------------------- camera

def _export_camera(scene, depsgraph, warn):
    cam = scene.camera
    if cam is None:
        raise SceneError(f"scene '{scene.name}' has no camera; add one and make it active "
                         "(Scene properties > Camera)")
    ev = cam.evaluated_get(depsgraph) if depsgraph is not None else cam
    data = ev.data
    where = f"camera '{cam.name}'"
    if cam.type != "CAMERA":
        raise SceneError(f"{where} is not a camera object")
    if data.type != "PERSP":
        kind = {"ORTHO": "orthographic", "PANO": "panoramic"}.get(data.type, data.type)
        raise SceneError(f"{where} is {kind}; only perspective cameras are supported")
    if data.dof.use_dof:
        warn.add(f"{where}: depth of field is ignored (VolCache uses a pinhole)")
    M = _mat(ev.matrix_world)
    R = M[:3, :3] / np.linalg.norm(M[:3, :3], axis=0)  # Cycles clears the camera's scale
    corners = np.array([list(c) for c in data.view_frame(scene=scene)], np.float64)
    xy = corners[:, :2] / -corners[:, 2:3]
    frame = (xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max())
    return Camera(M[:3, 3], R, frame, clip_start=float(data.clip_start),
                  clip_end=float(data.clip_end))


# --------------------------------------------------------------------------- scene

def _render_visible_objects(scene, view_layer):
    """Names of objects in a collection that renders (not excluded, not
    render-hidden), for depsgraphs in VIEWPORT mode that do not filter it."""
    names = set()

    def walk(lc):
        if lc.exclude or lc.collection.hide_render:
            return
        names.update(o.name for o in lc.collection.objects)
        for ch in lc.children:
            walk(ch)

    walk(view_layer.layer_collection)
    return names


def _check_ray_visibility(obj, where, warn):
    for attr, what in (("visible_camera", "camera"), ("visible_diffuse", "diffuse"),
                       ("visible_shadow", "shadow"), ("visible_volume_scatter", "volume")):
        if not getattr(obj, attr, True):
            warn.add(f"{where}: its {what} ray visibility is off; VolCache ignores ray "
                     "visibility (the object is exported as fully visible)")
    if getattr(obj, "is_holdout", False) or getattr(obj, "is_shadow_catcher", False):
        warn.add(f"{where}: holdout / shadow catcher is ignored")


def export_scene(depsgraph, scene=None):
    """The core Scene of an evaluated depsgraph (RENDER mode gives Cycles'
    render-quality geometry; VIEWPORT mode works too, with viewport modifier
    levels and render visibility checked here)."""
    scene = scene if scene is not None else depsgraph.scene
    warn = _Warnings()
    cyc = getattr(scene, "cycles", None)
    exposure = float(getattr(cyc, "film_exposure", 1.0)) if cyc is not None else 1.0

    # ---- world: background radiance and an optional medium filling all space
    background = np.zeros(3)
    world_vol = None
    world = scene.world
    if world is not None and world.node_tree is not None:
        out = world.node_tree.get_output_node("CYCLES")
        if out is not None:
            wh = f"World '{world.name}'"
            background = _eval_world_surface(_input(out, "Surface"), wh) * exposure
            if _source(_input(out, "Volume")) is not None:
                world_vol = _eval_volume(_input(out, "Volume"), wh)
                if not np.any(world_vol.sigma_s + world_vol.sigma_a > 0):
                    world_vol = None
    elif world is not None:
        background = np.array(world.color[:3], np.float64) * exposure

    # ---- objects
    check_vis = getattr(depsgraph, "mode", "RENDER") != "RENDER"
    view_layer = getattr(depsgraph, "view_layer", None) or scene.view_layers[0]
    visible = _render_visible_objects(scene, view_layer) if check_vis else None
    meshes = {}      # key -> (local verts, slot index, slots, name)
    placements = {}  # key -> list of 4x4 matrices
    lights = []
    for inst in depsgraph.object_instances:
        obj = inst.object
        orig = obj.original
        if check_vis:
            if orig.hide_render:
                continue
            if inst.is_instance:
                par = inst.parent.original if inst.parent is not None else None
                if par is not None and (par.hide_render or par.name not in visible):
                    continue
            elif orig.name not in visible:
                continue
        if not inst.is_instance and obj.is_instancer and not (
                orig.show_instancer_for_render if check_vis else inst.show_self):
            continue
        t = obj.type
        M = _mat(inst.matrix_world)
        if t == "LIGHT":
            li = _export_light(obj, M, warn, exposure, world_vol is not None)
            if li is not None:
                lights.append(li)
            continue
        if t in SKIPPED_TYPES:
            continue
        if t not in MESH_TYPES:
            kind = {"VOLUME": "volume objects (OpenVDB grids, heterogeneous)",
                    "CURVES": "hair curves", "POINTCLOUD": "point clouds"}.get(t, f"{t} objects")
            raise SceneError(f"object '{obj.name}': {kind} are not supported; VolCache "
                             "renders meshes (and curves/text converted to meshes)")
        key = (obj.name, obj.data.as_pointer() if obj.data is not None else 0)
        if key not in meshes:
            arr = _mesh_arrays(obj)
            if arr is None or len(arr[0]) == 0:
                meshes[key] = None
            else:
                meshes[key] = arr[:3] + (obj.name,)
                _check_ray_visibility(obj, f"object '{obj.name}'", warn)
                if arr[3]:
                    warn.add(f"object '{obj.name}' has smooth-shaded faces; VolCache shades "
                             "with the flat (geometric) normals, Cycles interpolates them")
        if meshes[key] is not None:
            placements.setdefault(key, []).append(M)

    # ---- materials, surfaces and containers
    infos = {}       # material name (or None) -> _MatInfo
    mat_index = {}   # material name -> core index (surfaces only)
    albedo, emission, names = [], [], []
    surf_v, surf_m, bound_v = [], [], []
    container_media = []  # (object name, material name, _Vol)
    n_degen = {}

    def info(mat):
        k = None if mat is None else mat.name_full
        if k not in infos:
            infos[k] = _material_info(mat, warn)
        return infos[k]

    for key, entry in meshes.items():
        if entry is None:
            continue
        verts, mi, slots, oname = entry
        mats = np.asarray(placements[key])
        nslot = max(len(slots), 1)
        mi = np.clip(mi, 0, nslot - 1)  # Cycles clamps out-of-range indices too
        slot_infos = [info(slots[i] if i < len(slots) else None) for i in range(nslot)]
        # world-space triangles of every placement: (P, T, 3, 3)
        placed = np.einsum("pij,tkj->ptki", mats[:, :3, :3], verts) + mats[:, None, None, :3, 3]
        for si, mi_info in enumerate(slot_infos):
            sel = mi == si
            if not sel.any():
                continue
            w = placed[:, sel].reshape(-1, 3, 3)
            bad = _degenerate(w)
            if bad.any():
                n_degen[oname] = n_degen.get(oname, 0) + int(bad.sum())
            if mi_info.is_container:
                vol = mi_info.volume
                if not np.any(vol.sigma_s + vol.sigma_a > 0):
                    warn.add(f"object '{oname}': material '{mi_info.name}' is a volume of "
                             "density 0; skipped")
                    continue
                where = f"medium container '{oname}' (material '{mi_info.name}')"
                local = verts[sel]
                _closure_check(local[~_degenerate(local)], where)
                if signed_volume(local) < 0:
                    warn.add(f"{where} has inward-facing normals: Cycles renders such a "
                             "container inside out; VolCache flips it. Recalculate its "
                             "normals (Recalculate Outside) for parity")
                per = placed[:, sel]  # (P, t, 3, 3): orient each placement on its own
                for p in range(per.shape[0]):
                    tri = per[p][~_degenerate(per[p])]
                    if signed_volume(tri) < 0:
                        tri = tri[:, [0, 2, 1]]
                    bound_v.append(tri)
                container_media.append((oname, mi_info.name, vol))
            else:
                w = w[~bad]
                if not len(w):
                    continue
                mk = mi_info.name
                if mk not in mat_index:
                    mat_index[mk] = len(names)
                    names.append(mk)
                    albedo.append(mi_info.surface.albedo)
                    emission.append(mi_info.surface.emission * exposure)
                surf_v.append(w)
                surf_m.append(np.full(len(w), mat_index[mk], np.int32))
    if warn.principled:
        warn.add("Principled BSDF is rendered as a Lambertian surface with its base colour; "
                 "specular, roughness, metallic, coat and sheen are ignored: "
                 + "; ".join(dict.fromkeys(warn.principled)))
    for oname, n in n_degen.items():
        warn.add(f"object '{oname}': {n} degenerate (zero-area) triangles dropped")

    # ---- the one medium
    medium = None
    if container_media:
        if world_vol is not None:
            raise SceneError(f"two media: the World '{world.name}' has a volume and mesh "
                             f"'{container_media[0][0]}' contains one (material "
                             f"'{container_media[0][1]}'); VolCache supports one homogeneous "
                             "medium, either in the World or in containers")
        o0, m0, v0 = container_media[0]
        for o1, m1, v1 in container_media[1:]:
            if not (np.allclose(v0.sigma_s, v1.sigma_s, rtol=1e-5, atol=1e-9)
                    and np.allclose(v0.sigma_a, v1.sigma_a, rtol=1e-5, atol=1e-9)):
                raise SceneError(f"two different media: container '{o0}' (material '{m0}', "
                                 f"sigma_s {_fmt(v0.sigma_s)}, sigma_a {_fmt(v0.sigma_a)}) and "
                                 f"container '{o1}' (material '{m1}', sigma_s "
                                 f"{_fmt(v1.sigma_s)}, sigma_a {_fmt(v1.sigma_a)}); VolCache "
                                 "supports one homogeneous medium (the same material on several "
                                 "containers is fine)")
        medium = _medium(v0, m0, False)
        if len(container_media) > 1:
            warn.add("several medium containers: where they overlap Cycles adds their "
                     "densities; VolCache does not")
    elif world_vol is not None:
        medium = _medium(world_vol, world.name, True)
        if np.any(background > 0):
            warn.add("the World background is not seen through an infinite medium (the "
                     "medium absorbs it at infinity, as in Cycles)")

    if not surf_v and medium is None and not lights:
        raise SceneError(f"scene '{scene.name}' has nothing VolCache can render: no visible "
                         "meshes, no lights and no medium")
    if not lights and not np.any(np.asarray(emission) > 0) and not np.any(background > 0):
        warn.add("nothing emits light (no lights, emissive materials or background): the "
                 "image will be black")

    bounces = Bounces()
    if cyc is not None:
        bounces = Bounces(total=int(cyc.max_bounces), diffuse=int(cyc.diffuse_bounces),
                          volume=int(cyc.volume_bounces),
                          transparent=int(cyc.transparent_max_bounces))
        if medium is not None and bounces.volume == 0:
            warn.add("Cycles' volume bounces is 0 (its default): single scattering only")
        # VolCache averages each pixel's area: Cycles' one-pixel box filter.
        # (A filter width of 0.01 is not that: Cycles then samples pixel centres.)
        if cyc.pixel_filter_type != "BOX" or abs(float(cyc.filter_width) - 1.0) > 1e-3:
            warn.add(f"Cycles filters pixels with {cyc.filter_width:g} px {cyc.pixel_filter_type}; "
                     "VolCache averages each pixel (a box of 1 px). For pixel parity set "
                     "Film > Pixel Filter to Box with a width of 1 px")
        if float(cyc.sample_clamp_direct) > 0 or float(cyc.sample_clamp_indirect) > 0:
            warn.add("Cycles' sample clamping is on; VolCache does not clamp")

    r = scene.render
    camera = _export_camera(scene, depsgraph, warn)
    width = int(r.resolution_x) * int(r.resolution_percentage) // 100
    height = int(r.resolution_y) * int(r.resolution_percentage) // 100
    if r.use_motion_blur:
        warn.add("motion blur is ignored")
    if r.use_border:
        warn.add("the render border is ignored (VolCache renders the whole frame)")

    return Scene(
        camera=camera, width=max(width, 1), height=max(height, 1),
        surface_vertices=np.concatenate(surf_v) if surf_v else np.zeros((0, 3, 3)),
        surface_material=np.concatenate(surf_m) if surf_m else np.zeros(0, np.int32),
        material_albedo=np.array(albedo).reshape(-1, 3),
        material_emission=np.array(emission).reshape(-1, 3),
        material_names=names,
        boundary_vertices=np.concatenate(bound_v) if bound_v else np.zeros((0, 3, 3)),
        medium=medium, lights=lights, background=background, bounces=bounces,
        warnings=list(warn), name=scene.name)


def _fmt(a):
    return "(" + ", ".join(f"{x:.4g}" for x in a) + ")"


def _medium(vol, name, fills_world):
    if np.any(vol.sigma_s < 0) or np.any(vol.sigma_a < 0):
        raise SceneError(f"medium '{name}': negative coefficients (sigma_s {_fmt(vol.sigma_s)}, "
                         f"sigma_a {_fmt(vol.sigma_a)}); keep colours within [0, 1]")
    return Medium(vol.sigma_s, vol.sigma_a, fills_world=fills_world, name=name)
