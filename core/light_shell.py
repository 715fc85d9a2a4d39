"""How far from each light the single cache's near-light shell reaches when
it is sized automatically (`RenderSettings.near_light = None`).

No single-scattering region may reach a light (`placement.clip_at_lights`):
its longest axis is held to κ s (κ = `light_clip`, s = its distance to the
light's surface). Close to a lamp the method's own metric asks for regions
larger than that, so there the clip, not the metric, sizes the records, and
the lamp's surroundings are tiled with records as small as their distance to
it (statues at 200x150: 1,402 of 1,718 single records; docs/cache.md §12).
The shell is that zone: its radius is the largest distance at which the
metric's longest axis would exceed κ s, and inside it the renderer samples
the lamp instead (`nee.single_scattering`). Outside it every record is sized
by its metric, as the method intends.

The metric's radii come from the lamp's own fall-off: single scattering next
to a lamp is σ_s/(4π) ∫ L_e T dω ≈ const · Ω(x), the lamp's solid angle
(transmittance varies little over the shell; phase and L_e are constants
that cancel in the metric's L / |λ| and L / |∇L|). So the radii are the
method's (`radii_of`, the same function that sizes records) of L = Ω with
Ω's closed-form gradient and Hessian (METHOD.md "Solid angle of a triangle
seen from x" for area lights; the radial closed forms below for spheres and
disks), probed along rays out of the lamp. A sharper ε makes the shell
smaller, a smaller κ larger; a first-order metric's regions (R = tol L/|∇L|
≈ tol s/2 for a 1/s² fall-off) rarely reach the clip, so its shell is thin.
"""

from __future__ import annotations

import numpy as np

from .derivatives.solid_angle import triangle_solid_angle

PROBES = 96          # heights per probe ray, log-spaced
REFINE = 64          # ... and between the last binding one and the next, linear
ELLIPSE_SIDES = 32   # an elliptic area light as a polygon of this many sides
TILT = np.radians(45.0)  # area lights: probe rays along the normal and tilted this far


def _radial(f, f1, f2, d, u):
    """Ω, ∇Ω, HΩ of a radial function f(d) at points d u (u unit rows):
    ∇ = f' u, H = f'' u uᵀ + (f'/d)(I − u uᵀ)."""
    uu = u[:, :, None] * u[:, None, :]
    H = f2[:, None, None] * uu + (f1 / d)[:, None, None] * (np.eye(3) - uu)
    return f, f1[:, None] * u, H


def sphere_solid_angle(d, u, radius):
    """A sphere of `radius` seen from distance d > radius to its centre:
    Ω = 2π(1 − c), c = √(1 − ρ²/d²); Ω' = −2πρ²/(d³c);
    Ω'' = 2πρ² (3/(d⁴c) + ρ²/(d⁶c³))."""
    r2 = radius * radius
    c = np.sqrt(np.maximum(1.0 - r2 / (d * d), 1e-300))
    f = 2.0 * np.pi * (1.0 - c)
    f1 = -2.0 * np.pi * r2 / (d ** 3 * c)
    f2 = 2.0 * np.pi * r2 * (3.0 / (d ** 4 * c) + r2 / (d ** 6 * c ** 3))
    return _radial(f, f1, f2, d, u)


def disk_solid_angle(d, u, radius):
    """A disk of `radius` that faces the viewer (a soft point light) at
    distance d: Ω = 2π(1 − d/√(d²+ρ²)); Ω' = −2πρ²(d²+ρ²)^(−3/2);
    Ω'' = 6πρ²d(d²+ρ²)^(−5/2)."""
    r2 = radius * radius
    q = d * d + r2
    f = 2.0 * np.pi * (1.0 - d / np.sqrt(q))
    f1 = -2.0 * np.pi * r2 * q ** -1.5
    f2 = 6.0 * np.pi * r2 * d * q ** -2.5
    return _radial(f, f1, f2, d, u)


def polygon_corners(light):
    """An area light's outline as corners (m, 3) in order around it (the
    winding does not matter: Ω is unsigned): the rectangle, or an ellipse
    as ELLIPSE_SIDES corners."""
    c, u, v = (np.asarray(a, np.float64) for a in (light.position, light.u_axis, light.v_axis))
    if getattr(light, "shape", "rectangle") == "ellipse":
        t = np.linspace(0.0, 2.0 * np.pi, ELLIPSE_SIDES, endpoint=False)
        return c + 0.5 * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    return c + 0.5 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) @ np.stack([u, v])


def polygon_solid_angle(x, corners, centre):
    """Ω, ∇Ω, HΩ of a convex planar polygon seen from points x (n, 3) off
    its plane: the sum over the fan of triangles (centre, corner i, corner
    i+1), all of one orientation from x, so their unsigned Ω add."""
    n = len(x)
    om, g, H = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
    nxt = np.roll(corners, -1, axis=0)
    for a, b in zip(corners, nxt):
        o, gi, Hi = triangle_solid_angle(x, np.broadcast_to(centre, x.shape),
                                         np.broadcast_to(a, x.shape), np.broadcast_to(b, x.shape))
        om, g, H = om + o, g + gi, H + Hi
    return om, g, H


def _rays(light):
    """Probe rays of a light: unit directions out of its centre (the normal
    and tilted ones for an area light, any one for a round light), or None
    for lights without a surface (point, spot, sun: sampled along the rays
    everywhere)."""
    if light.kind == "area":
        u, v = np.asarray(light.u_axis, float), np.asarray(light.v_axis, float)
        if not (np.linalg.norm(u) > 0 and np.linalg.norm(v) > 0):
            return None
        nrm = np.asarray(light.normal, float)
        dirs = [nrm]
        for t in (u, v):
            t = t / np.linalg.norm(t)
            dirs += [np.cos(TILT) * nrm + np.sin(TILT) * t, np.cos(TILT) * nrm - np.sin(TILT) * t]
        return np.array(dirs)
    if light.kind in ("sphere", "soft_point"):
        return np.array([[0.0, 0.0, 1.0]])
    return None


def _probe(light, dirs, s):
    """Points at heights s (rays, k) along the rays `dirs` (rays, 3) of a
    light, flattened, with Ω, ∇Ω, HΩ there: an area light's heights are over
    its plane (the distance to the lamp is measured apart: more than s once a
    tilted ray has left its outline), a round light's over its sphere."""
    c = np.asarray(light.position, float)
    if light.kind == "area":
        nrm = np.asarray(light.normal, float)
        x = (c + (s / (dirs @ nrm)[:, None])[..., None] * dirs[:, None, :]).reshape(-1, 3)
        return (x,) + polygon_solid_angle(x, polygon_corners(light), c)
    rho = float(light.radius)
    d = (rho + s).reshape(-1)
    u = np.repeat(dirs, s.shape[1], axis=0)
    fn = sphere_solid_angle if light.kind == "sphere" else disk_solid_angle
    return (c + d[:, None] * u,) + fn(d, u, rho)


def shell_distances(scene, radii_of, clip, r_floor, r_hi, distances):
    """Per light of `scene.lights`: the shell radius (m, 0 for lights without
    a surface or where the clip never sizes a region).

    radii_of(L (n, 3), grad (n, 3, 3), hess (n, 3, 3, 3)) -> radii (n, 3):
    the cache method's valid-region radii; clip: κ; r_floor: the clip's
    floor (no region is clipped below it); r_hi: the largest radius the
    method gives (no clip binds beyond r_hi / κ); distances(light, x) ->
    distance of points x to that light's surface (the clip's own measure,
    `placement.light_distance`).

    Per probe ray a coarse log-spaced sweep finds the last height at which
    the clip binds, a fine linear one between it and the next height the
    crossing (to 1/REFINE of that step)."""
    def binds(light, dirs, h):
        x, om, g, H = _probe(light, dirs, h)
        one = np.ones(3)
        longest = np.asarray(radii_of(om[:, None] * one, g[:, None, :] * one[None, :, None],
                                      H[:, None] * one[None, :, None, None])).max(axis=1)
        dist = distances(light, x)
        ok = (om > 0) & (longest > np.maximum(clip * dist, r_floor))
        return ok.reshape(h.shape), dist.reshape(h.shape)

    s_lo = 1e-3 * r_floor
    s = np.geomspace(s_lo, max(r_hi / clip, 2.0 * s_lo), PROBES)
    out = []
    for light in scene.lights:
        dirs = _rays(light)
        if dirs is None:
            out.append(0.0)
            continue
        ok, dist = binds(light, dirs, np.broadcast_to(s, (len(dirs), PROBES)))
        if not ok.any():
            out.append(0.0)
            continue
        # the last binding height per ray (rays that never bind: the first)
        last = np.where(ok.any(axis=1), PROBES - 1 - np.argmax(ok[:, ::-1], axis=1), 0)
        hi = s[np.minimum(last + 1, PROBES - 1)]
        fine = s[last][:, None] + (hi - s[last])[:, None] * np.linspace(0.0, 1.0, REFINE)
        ok_f, dist_f = binds(light, dirs, fine)
        ok_f &= ok.any(axis=1)[:, None]
        out.append(float(max(dist[ok].max(), dist_f[ok_f].max(initial=0.0))))
    return tuple(out)
