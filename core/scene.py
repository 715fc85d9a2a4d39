"""The core scene: plain arrays and small dataclasses, nothing from Blender.

This is the only thing the core reads. `volcache_addon.export` builds it from a
depsgraph; tests build it by hand; `Scene.save`/`Scene.load` keep it in one
`.npz` so the core runs without Blender.

Conventions (all world space, Blender units = metres, Z up):
- Surfaces are a triangle soup `surface_vertices` (T, 3, 3) float32 with a
  material index per triangle. Materials are Lambertian (RGB albedo) and may
  emit (RGB radiance, two-sided, as Cycles' mesh emission).
- Medium containers are closed meshes given as `boundary_vertices` (B, 3, 3)
  float32 with outward-facing winding (normal = (v1 - v0) x (v2 - v0)). Rays
  pass through them; whether a ray starts inside is read from the sign of its
  first boundary crossing, so no inside/outside state is carried along paths.
- One homogeneous, isotropic medium (RGB sigma_s, sigma_a per metre) fills
  either all space (`Medium.fills_world`) or the inside of the containers.
- Lights are a list of the dataclasses below, with Cycles' conversions from
  Blender's energy already applied (see shared CYCLES.md): radiance for lights
  rays can hit, intensity (W/sr) or irradiance (W/m^2) for delta lights.
- Images are stored row 0 = top; `width`, `height` are the final pixel counts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError

FORMAT_VERSION = 1


def _vec(v, n=3, dtype=np.float64):
    a = np.asarray(v, dtype=dtype).reshape(-1)
    if a.shape != (n,):
        raise SceneError(f"expected {n} numbers, got {a.size}")
    return a


def _normalize(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise SceneError("a direction of zero length was given")
    return v / n


# --------------------------------------------------------------------------- camera

@dataclass
class Camera:
    """A perspective pinhole camera.

    `rotation` has as columns the camera's right (+X), up (+Y) and back (+Z)
    axes in world space; the camera looks along -Z as in Blender.
    `frame` = (x_min, x_max, y_min, y_max) of the image rectangle on the plane
    z = -1 in camera space, with sensor fit and lens shift already applied
    (Blender's `Camera.view_frame` divided by its depth).
    Rays start `clip_start` along the view axis (Cycles skips everything,
    medium included, closer than that) and end at `clip_end`.
    """

    position: np.ndarray
    rotation: np.ndarray
    frame: np.ndarray
    clip_start: float = 0.0
    clip_end: float = 1e30

    def __post_init__(self):
        self.position = _vec(self.position)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.frame = _vec(self.frame, 4)

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), fov_deg=40.0, aspect=4 / 3,
                clip_start=0.0):
        """A camera at `eye` looking at `target`; `fov_deg` spans the wider side
        (Blender's sensor fit AUTO)."""
        eye = _vec(eye)
        back = _normalize(eye - _vec(target))
        right = _normalize(np.cross(_vec(up), back))
        upv = np.cross(back, right)
        half = np.tan(np.radians(fov_deg) / 2)
        if aspect >= 1:
            hx, hy = half, half / aspect
        else:
            hx, hy = half * aspect, half
        return cls(eye, np.stack([right, upv, back], axis=1), (-hx, hx, -hy, hy),
                   clip_start=clip_start)

    def rays(self, u, v):
        """Primary rays through film coordinates u, v in [0, 1] (u to the right,
        v downward: v = 0 is the top row). Returns origins and unit directions,
        float64 arrays (N, 3), and the distance each ray may travel."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        x0, x1, y0, y1 = self.frame
        local = np.stack([x0 + (x1 - x0) * u, y1 - (y1 - y0) * v,
                          -np.ones_like(u)], axis=-1)
        # distance along a ray to the clip plane at depth clip_start
        scale = np.linalg.norm(local, axis=-1)
        d = local @ self.rotation.T
        d /= scale[:, None]
        o = self.position + d * (self.clip_start * scale)[:, None]
        tmax = (self.clip_end - self.clip_start) * scale
        return o, d, tmax


# --------------------------------------------------------------------------- lights

@dataclass
class AreaLight:
    """A one-sided planar emitter (Cycles area light).

    `u_axis`, `v_axis` are the full edge vectors (size and size_y after object
    scale), centred on `position`; `normal` is the emitting side (the light's
    local -Z). `shape` is 'rectangle' or 'ellipse' (squares and disks are
    those with equal sides). `radiance` is P / (pi A) times colour.
    """

    position: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    normal: np.ndarray
    radiance: np.ndarray
    shape: str = "rectangle"
    name: str = ""

    kind = "area"

    def __post_init__(self):
        self.position, self.u_axis, self.v_axis = (_vec(self.position), _vec(self.u_axis),
                                                   _vec(self.v_axis))
        self.normal = _normalize(self.normal)
        self.radiance = _vec(self.radiance)
        if self.shape not in ("rectangle", "ellipse"):
            raise SceneError(f"area light '{self.name}': shape '{self.shape}' is not "
                             "supported (rectangle, square, disk, ellipse are)")

    @property
    def area(self):
        a = float(np.linalg.norm(np.cross(self.u_axis, self.v_axis)))
        return a * (np.pi / 4 if self.shape == "ellipse" else 1.0)


@dataclass
class SphereLight:
    """A point light with radius > 0: a sphere of uniform radiance
    P / (4 pi^2 r^2) times colour (as seen from outside)."""

    position: np.ndarray
    radius: float
    radiance: np.ndarray
    name: str = ""

    kind = "sphere"

    def __post_init__(self):
        self.position, self.radiance = _vec(self.position), _vec(self.radiance)
        self.radius = float(self.radius)
        if not self.radius > 0:
            raise SceneError(f"sphere light '{self.name}' needs a radius > 0")


@dataclass
class SoftPointLight:
    """A point light with radius > 0 and Cycles' Soft Falloff on (Blender's
    default): a disk of radius r and uniform radiance P / (4 pi^2 r^2) times
    colour, centred on the light and facing whatever it lights (each shading
    point, each ray's origin). Far away it is the sphere's (and the point
    light's) P / (4 pi d^2); at distance d on its axis the irradiance is
    P / (4 pi (d^2 + r^2)), finite at the centre."""

    position: np.ndarray
    radius: float
    radiance: np.ndarray
    name: str = ""

    kind = "soft_point"

    def __post_init__(self):
        self.position, self.radiance = _vec(self.position), _vec(self.radiance)
        self.radius = float(self.radius)
        if not self.radius > 0:
            raise SceneError(f"soft point light '{self.name}' needs a radius > 0")


@dataclass
class PointLight:
    """A delta point light of radiant intensity `intensity` (W/sr, RGB)."""

    position: np.ndarray
    intensity: np.ndarray
    name: str = ""

    kind = "point"

    def __post_init__(self):
        self.position, self.intensity = _vec(self.position), _vec(self.intensity)


@dataclass
class SpotLight:
    """A delta spot light: intensity times
    smoothstep((cos(theta) - cos_half) / smooth), with smooth =
    (1 - cos_half) * blend; `direction` is the cone axis (light's local -Z)."""

    position: np.ndarray
    direction: np.ndarray
    intensity: np.ndarray
    cos_half: float
    smooth: float
    name: str = ""

    kind = "spot"

    def __post_init__(self):
        self.position, self.intensity = _vec(self.position), _vec(self.intensity)
        self.direction = _normalize(self.direction)
        self.cos_half, self.smooth = float(self.cos_half), float(self.smooth)


@dataclass
class SunLight:
    """A distant light. `direction` points from the scene toward the sun.
    `irradiance` is E (W/m^2, RGB) on a surface facing it; `angle` is the
    apparent diameter in radians (0: a delta direction)."""

    direction: np.ndarray
    irradiance: np.ndarray
    angle: float = 0.0
    name: str = ""

    kind = "sun"

    def __post_init__(self):
        self.direction = _normalize(self.direction)
        self.irradiance = _vec(self.irradiance)
        self.angle = float(self.angle)


LIGHT_TYPES = {c.kind: c for c in (AreaLight, SphereLight, SoftPointLight, PointLight, SpotLight,
                                   SunLight)}


# --------------------------------------------------------------------------- medium

@dataclass
class Medium:
    """Homogeneous isotropic medium; coefficients per metre, RGB."""

    sigma_s: np.ndarray
    sigma_a: np.ndarray
    fills_world: bool = False
    name: str = ""

    def __post_init__(self):
        self.sigma_s, self.sigma_a = _vec(self.sigma_s), _vec(self.sigma_a)
        if (self.sigma_s < 0).any() or (self.sigma_a < 0).any():
            raise SceneError(f"medium '{self.name}': coefficients must be >= 0")

    @property
    def sigma_t(self):
        return self.sigma_s + self.sigma_a


@dataclass
class Bounces:
    """Cycles' path-length limits (a volume scatter counts against `volume`,
    a diffuse reflection against `diffuse`, both against `total`)."""

    total: int = 12
    diffuse: int = 4
    volume: int = 4
    transparent: int = 8


# --------------------------------------------------------------------------- scene

@dataclass
class Scene:
    camera: Camera
    width: int
    height: int
    surface_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))
    surface_material: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    material_albedo: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    material_emission: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    material_names: list = field(default_factory=list)
    boundary_vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3), np.float32))
    medium: Medium | None = None
    lights: list = field(default_factory=list)
    background: np.ndarray = field(default_factory=lambda: np.zeros(3))
    bounces: Bounces = field(default_factory=Bounces)
    warnings: list = field(default_factory=list)
    name: str = ""

    def __post_init__(self):
        self.width, self.height = int(self.width), int(self.height)
        self.surface_vertices = np.ascontiguousarray(self.surface_vertices, np.float32).reshape(-1, 3, 3)
        self.surface_material = np.ascontiguousarray(self.surface_material, np.int32).reshape(-1)
        self.material_albedo = np.ascontiguousarray(self.material_albedo, np.float32).reshape(-1, 3)
        self.material_emission = np.ascontiguousarray(self.material_emission, np.float32).reshape(-1, 3)
        self.boundary_vertices = np.ascontiguousarray(self.boundary_vertices, np.float32).reshape(-1, 3, 3)
        self.background = _vec(self.background)
        self.material_names = list(self.material_names) or [
            f"material_{i}" for i in range(len(self.material_albedo))]
        self.validate()

    # -- checks that hold for every scene, however it was built
    def validate(self):
        if self.width < 1 or self.height < 1:
            raise SceneError(f"resolution {self.width}x{self.height} is empty")
        nm = len(self.material_albedo)
        if len(self.material_emission) != nm or len(self.material_names) != nm:
            raise SceneError("materials: albedo, emission and names differ in length")
        if len(self.surface_material) != len(self.surface_vertices):
            raise SceneError("surfaces: one material index per triangle is needed")
        if len(self.surface_material) and (self.surface_material.min() < 0
                                           or self.surface_material.max() >= nm):
            raise SceneError("surfaces: a material index is out of range")
        if len(self.boundary_vertices) and (self.medium is None or self.medium.fills_world):
            raise SceneError("medium containers were given but no contained medium")
        for light in self.lights:
            if type(light) not in LIGHT_TYPES.values():
                raise SceneError(f"unknown light object {light!r}")

    @property
    def emissive_triangles(self):
        """Indices of surface triangles whose material emits."""
        em = self.material_emission.max(axis=1) > 0
        return np.nonzero(em[self.surface_material])[0] if len(em) else np.zeros(0, np.int64)

    def bounds(self):
        """Axis-aligned box of everything finite (triangles, containers, lights,
        camera), used for default radii and ray offsets."""
        pts = [self.surface_vertices.reshape(-1, 3), self.boundary_vertices.reshape(-1, 3),
               self.camera.position[None]]
        for light in self.lights:
            if hasattr(light, "position"):
                pts.append(light.position[None])
        p = np.concatenate([np.asarray(a, np.float64) for a in pts])
        return p.min(axis=0), p.max(axis=0)

    # -- (de)serialisation: one .npz, arrays as arrays, the rest as JSON
    def to_arrays(self):
        arrays = {
            "surface_vertices": self.surface_vertices,
            "surface_material": self.surface_material,
            "material_albedo": self.material_albedo,
            "material_emission": self.material_emission,
            "boundary_vertices": self.boundary_vertices,
        }
        meta = {
            "format": FORMAT_VERSION,
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "camera": _plain(self.camera),
            "material_names": self.material_names,
            "medium": _plain(self.medium) if self.medium is not None else None,
            "lights": [dict(_plain(l), kind=l.kind) for l in self.lights],
            "background": self.background.tolist(),
            "bounces": dataclasses.asdict(self.bounces),
            "warnings": list(self.warnings),
        }
        arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        return arrays

    @classmethod
    def from_arrays(cls, arrays):
        meta = json.loads(bytes(np.asarray(arrays["meta_json"], np.uint8)).decode())
        if meta.get("format") != FORMAT_VERSION:
            raise SceneError(f"scene file format {meta.get('format')} is not supported "
                             f"(this VolCache reads format {FORMAT_VERSION})")
        lights = []
        for d in meta["lights"]:
            d = dict(d)
            lights.append(LIGHT_TYPES[d.pop("kind")](**d))
        return cls(
            camera=Camera(**meta["camera"]),
            width=meta["width"], height=meta["height"],
            surface_vertices=arrays["surface_vertices"],
            surface_material=arrays["surface_material"],
            material_albedo=arrays["material_albedo"],
            material_emission=arrays["material_emission"],
            material_names=meta["material_names"],
            boundary_vertices=arrays["boundary_vertices"],
            medium=Medium(**meta["medium"]) if meta["medium"] else None,
            lights=lights,
            background=meta["background"],
            bounces=Bounces(**meta["bounces"]),
            warnings=meta["warnings"],
            name=meta["name"],
        )

    def save(self, path):
        """Write the scene to `path` (.npz) atomically."""
        path = os.fspath(path)
        d = os.path.dirname(os.path.abspath(path))
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=d)
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **self.to_arrays())
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path):
        try:
            with np.load(os.fspath(path), allow_pickle=False) as z:
                return cls.from_arrays({k: z[k] for k in z.files})
        except (OSError, KeyError, ValueError) as e:
            if isinstance(e, SceneError):
                raise
            raise SceneError(f"'{path}' is not a VolCache scene file: {e}") from None


def _plain(obj):
    """A dataclass as JSON-friendly dict (arrays to lists)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
    return out
