"""Light sampling and evaluation for the path tracer (vectorised).

Every emitter of a core Scene becomes one sampler here: the scene's light
dataclasses, one `MeshLight` for all emissive triangles, and one
`BackgroundLight` for a non-black `scene.background`. Values follow Cycles'
conventions (shared CYCLES.md); the scene already holds radiance for lights
rays can hit and intensity / irradiance for delta lights.

A sampler's `sample(p, n, u)` gives, for N shading points p (N, 3) with
normals n (zero rows at medium points) and uniforms u (N, 2):
  wi (N, 3) unit direction toward the light, dist (N,) distance to the sampled
  point (inf for distant lights), L (N, 3) the radiance arriving along wi
  (for delta lights the irradiance-like value I / d^2 or E, with pdf 1), and
  pdf (N,) the solid-angle pdf of wi (0 where the sample is invalid).
Lights rays can hit (area, sphere, soft point) have `intersect(o, d, tmax)
-> (t, L)` and `normal_at(o, q)`, their normal at hit points q;
distant lights (sun with angle > 0, background) have `eval_dir(d) -> L`; all
non-delta lights have a pdf for MIS given how a ray reached them.

Point, spot, area, sphere and soft point lights also carry
`LightSet.equiangular` / `positions` (the point, or the centre) for the path
tracer's equiangular sampling of scatter distances toward them (Kulla &
Fajardo 2012); `eq_hittable` lists those rays can also find (area, sphere,
soft point).

Light selection (`LightSet`): one light per next-event estimate, chosen with
probability half proportional to an estimate of its power into the scene's
bounding sphere and half uniform, so that no light is starved by a poor
estimate. The choice is independent of the shading point, so MIS only needs
the light's own pdf times its selection probability.
"""

from __future__ import annotations

import numpy as np

from .raycast import scene_bounds
from .sampling import (INV_4PI, INV_PI, concentric_disk, cone_pdf, cosine_hemisphere,
                       div_rows, dot, dotv, luminance, norm3, one_minus_cos_from_sin2, outer3,
                       rows, set_rows, smoothstep, to_world, uniform_cone, uniform_sphere,
                       uniform_triangle)


def _unit_towards(w):
    """(unit directions, lengths, lengths with 0 replaced by 1) of rows w."""
    dist = norm3(w)
    safe = np.where(dist > 0, dist, 1.0)
    return div_rows(w, safe), dist, safe


def _rows_if(ok, v):
    """(N, 3) rows v (a finite 3-vector) where ok, zeros elsewhere."""
    return outer3(ok.astype(np.float64), v)


class _Light:
    delta = False          # reached only by next-event estimation
    hittable = False       # has intersect(): rays can find it
    distant = False        # has eval_dir(): found by rays that escape
    on_surface = False     # sampled points lie on scene triangles (shadow rays stop short)

    def power(self, radius):
        raise NotImplementedError


# Rectangles seen under a solid angle below this are sampled by area (the
# spherical rectangle's angle sum loses digits as it tends to 2 pi).
MIN_SPHERICAL_SOLID_ANGLE = 1e-3
# ... and so are rectangles farther than this many diagonals from the point:
# there area sampling is almost uniform in solid angle already (d^2 / cos
# varies by a few percent over the light) and costs a third.
SPHERICAL_NEAR = 4.0


class AreaSampler(_Light):
    """Rectangle or ellipse, one-sided toward `normal`. Rectangles are sampled
    uniformly in the solid angle they subtend (Urena, Fajardo, King 2013, "An
    area-preserving parametrization for spherical rectangles"), as Cycles
    does: from points close to the light, area sampling's pdf in solid angle
    (d^2 / (A cos)) goes to zero over most of it and its noise up (fog next
    to the light). Ellipses, sheared rectangles and rectangles under a tiny
    solid angle are sampled uniformly by area."""

    hittable = True

    def __init__(self, light):
        self.c = light.position
        self.u = light.u_axis
        self.v = light.v_axis
        self.n = light.normal
        self.Le = light.radiance
        self.ellipse = light.shape == "ellipse"
        self.area = light.area
        # dual basis: local coordinates of a point in the light's plane even if
        # the edges are not orthogonal (sheared object transforms)
        m = np.stack([self.u, self.v], axis=1)
        self._dual = np.linalg.pinv(m)  # (2, 3)
        self.name = light.name
        lu, lv = float(np.linalg.norm(self.u)), float(np.linalg.norm(self.v))
        self.spherical = (not self.ellipse and lu > 0 and lv > 0
                          and abs(float(self.u @ self.v)) <= 1e-9 * lu * lv)
        if self.spherical:
            # the rectangle in its own frame: corner, unit edges, side lengths
            self._x, self._y = self.u / lu, self.v / lv
            self._z = np.cross(self._x, self._y)
            self._corner = self.c - 0.5 * self.u - 0.5 * self.v
            self._ex, self._ey = lu, lv
            self._cx, self._cy, self._cz = (float(self._corner @ a)
                                            for a in (self._x, self._y, self._z))
            self._cn = float(self.c @ self.n)
            self._near2 = (SPHERICAL_NEAR ** 2) * (lu * lu + lv * lv)

    def _near(self, p):
        """Points on the emitting side within SPHERICAL_NEAR diagonals."""
        d2 = 0.0
        for j in range(3):
            e = p[:, j] - self.c[j]
            d2 = d2 + e * e
        return (d2 < self._near2) & (dotv(p, self.n) > self._cn)

    def _spherical(self, p):
        """Where the spherical rectangle sampler applies among near points p
        (front side, solid angle not tiny) and its quantities there: (use, S,
        x0, x1, y0, y1, z0, zsign, g2 + g3, r0, r2) in the rectangle's frame,
        z0 <= 0."""
        x0 = self._cx - dotv(p, self._x)
        y0 = self._cy - dotv(p, self._y)
        z0 = self._cz - dotv(p, self._z)
        zsign = np.where(z0 > 0, -1.0, 1.0)   # flip z to look at the rectangle from above
        z0 = -np.abs(z0)
        x1, y1 = x0 + self._ex, y0 + self._ey
        zz = z0 * z0
        r0, r1 = np.sqrt(zz + y0 * y0), np.sqrt(zz + x1 * x1)
        r2, r3 = np.sqrt(zz + y1 * y1), np.sqrt(zz + x0 * x0)
        # the angles between the planes through p and the edges, from the
        # edge normals n0 = (0, z0, -y0) / r0, n1 = (-z0, 0, x1) / r1,
        # n2 = (0, -z0, y1) / r2, n3 = (z0, 0, -x0) / r3 (closed forms of
        # the cross products of the corners)
        with np.errstate(divide="ignore", invalid="ignore"):
            g0 = np.arccos(np.clip(y0 * x1 / (r0 * r1), -1.0, 1.0))
            g1 = np.arccos(np.clip(-x1 * y1 / (r1 * r2), -1.0, 1.0))
            g2 = np.arccos(np.clip(y1 * x0 / (r2 * r3), -1.0, 1.0))
            g3 = np.arccos(np.clip(-x0 * y0 / (r3 * r0), -1.0, 1.0))
        S = g0 + g1 + g2 + g3 - 2.0 * np.pi
        front = dotv(p, self.n) > self._cn
        use = front & (S >= MIN_SPHERICAL_SOLID_ANGLE) & np.isfinite(S)
        return use, S, x0, x1, y0, y1, z0, zsign, g2 + g3, r0, r2

    def power(self, radius):
        return luminance(self.Le) * np.pi * self.area

    def sample(self, p, n, u):
        if not self.spherical:
            return self._sample_area(p, n, u)
        near = np.nonzero(self._near(p))[0]
        if len(near) == len(p):
            use, *geo = self._spherical(p)
            if use.all():
                return self._sample_spherical(p, u, *geo)
            k, pk, uk = np.nonzero(use)[0], p, u
        else:
            pk, uk = rows(p, near), rows(u, near)
            use, *geo = self._spherical(pk)
            k = np.nonzero(use)[0]
        wi, dist, L, pdf = self._sample_area(p, n, u)
        if len(k):
            w_, d_, L_, p_ = self._sample_spherical(rows(pk, k), rows(uk, k), *(a[k] for a in geo))
            rk = k if len(near) == len(p) else near[k]
            set_rows(wi, rk, w_)
            set_rows(L, rk, L_)
            dist[rk], pdf[rk] = d_, p_
        return wi, dist, L, pdf

    def _sample_spherical(self, p, u, S, x0, x1, y0, y1, z0, zsign, g23, r0, r2):
        """Urena et al. 2013, Algorithm 1, in the rectangle's frame; pdf 1 / S."""
        eps = 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            b0, b1 = -y0 / r0, y1 / r2                 # n0.z, n2.z
            au = u[:, 0] * S - g23
            fu = (np.cos(au) * b0 - b1) / np.sin(au)
            cu = np.clip(np.copysign(1.0, fu) / np.sqrt(fu * fu + b0 * b0), -1 + eps, 1 - eps)
            xu = np.clip(-(cu * z0) / np.sqrt(1.0 - cu * cu), x0, x1)
            dd = np.sqrt(xu * xu + z0 * z0)
            h0 = y0 / np.sqrt(dd * dd + y0 * y0)
            h1 = y1 / np.sqrt(dd * dd + y1 * y1)
            hv = h0 + u[:, 1] * (h1 - h0)
            hv2 = hv * hv
            yv = np.where(hv2 < 1 - eps, hv * dd / np.sqrt(np.maximum(1 - hv2, eps)), y1)
        zl = z0 * zsign
        w = np.empty_like(p)
        for j in range(3):
            w[:, j] = xu * self._x[j] + yv * self._y[j] + zl * self._z[j]
        wi, dist, _ = _unit_towards(w)
        ok = np.isfinite(dist) & (dist > 0) & (S > 0)
        pdf = np.where(ok, 1.0 / np.where(ok, S, 1.0), 0.0)
        return wi, dist, _rows_if(ok, self.Le), pdf

    def _sample_area(self, p, n, u):
        if self.ellipse:
            d = 0.5 * concentric_disk(u)
        else:
            d = u - 0.5
        d0, d1 = d[:, 0], d[:, 1]
        w = np.empty((len(p), 3))
        for j in range(3):   # q - p, q = c + d0 u + d1 v the sampled point
            w[:, j] = self.c[j] + d0 * self.u[j] + d1 * self.v[j] - p[:, j]
        wi, dist, _ = _unit_towards(w)
        cos_l = -dotv(wi, self.n)
        ok = (cos_l > 0) & (dist > 0)
        pdf = np.where(ok, dist * dist / (self.area * np.where(ok, cos_l, 1.0)), 0.0)
        return wi, dist, _rows_if(ok, self.Le), pdf

    def intersect(self, o, d, tmax):
        """Front-side hits only (the back is invisible, as in Cycles)."""
        n, c = self.n, self.c
        dn = dotv(d, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((c[0] - o[:, 0]) * n[0] + (c[1] - o[:, 1]) * n[1] + (c[2] - o[:, 2]) * n[2]) / dn
        ok = (dn < 0) & (t > 0) & (t < tmax)
        tt = np.where(ok, t, 0.0)
        x = y = 0.0
        for j in range(3):   # local coordinates of the hit point in the plane
            q = o[:, j] + d[:, j] * tt - c[j]
            x = x + q * self._dual[0, j]
            y = y + q * self._dual[1, j]
        if self.ellipse:
            inside = 4.0 * (x * x + y * y) <= 1.0
        else:
            inside = (np.abs(x) <= 0.5) & (np.abs(y) <= 0.5)
        ok &= inside
        return np.where(ok, t, np.inf), self.Le

    def normal_at(self, o, q):
        """The emitting side's normal at hit points q (seen from origins o)."""
        return np.broadcast_to(self.n, q.shape)

    def pdf_hit(self, o, d, t, n):
        """Solid-angle pdf of the direction d from o (normal n, unused) hitting
        the light at t."""
        cos_l = np.abs(dotv(d, self.n))
        area = t * t / (self.area * np.maximum(cos_l, 1e-300))
        if not self.spherical:
            return area
        k = np.nonzero(self._near(o))[0]
        if len(k):
            use, S = self._spherical(rows(o, k))[:2]
            area[k] = np.where(use, 1.0 / np.where(use, S, 1.0), area[k])
        return area


class _RoundLight(_Light):
    """A point light with radius r and radiance Le about its centre c (a
    sphere or Soft Falloff's facing disk): far away both are a point of
    intensity Le pi r^2 (P / 4 pi)."""

    hittable = True

    def __init__(self, light):
        self.c = light.position
        self.r = light.radius
        self.Le = light.radiance
        self.name = light.name

    def power(self, radius):
        return luminance(self.Le) * 4.0 * np.pi ** 2 * self.r ** 2


class SphereSampler(_RoundLight):
    """Sphere of uniform radiance. From outside it samples the cone the sphere
    subtends; from inside (Cycles lets the inner side emit too) it samples the
    cosine hemisphere at surfaces and the sphere in media, and rays leaving
    the inside hit the far side."""

    def _one_minus_cos(self, p):
        w = self.c - p
        d2 = dot(w, w)
        outside = d2 > self.r * self.r
        sin2 = np.minimum(self.r * self.r / np.maximum(d2, 1e-300), 1.0)
        return one_minus_cos_from_sin2(sin2), outside, d2

    def _inside_pdf(self, d, n):
        at_surface = dot(n, n) > 0
        return np.where(at_surface, np.maximum(dot(d, n), 0.0) * INV_PI, INV_4PI)

    def sample(self, p, n, u):
        omc, outside, d2 = self._one_minus_cos(p)
        axis = div_rows(self.c - p, np.sqrt(np.maximum(d2, 1e-300)))
        wi = uniform_cone(u, axis, 1.0 - omc)
        pdf = cone_pdf(np.maximum(omc, 1e-300))
        inside = ~outside
        if inside.any():
            at_surface = dot(n, n) > 0
            w_in = uniform_sphere(u[inside])
            s_in = at_surface[inside]
            if s_in.any():
                w_in[s_in] = cosine_hemisphere(u[inside][s_in], n[inside][s_in])
            wi[inside] = w_in
            pdf = np.where(inside, self._inside_pdf(wi, n), pdf)
        oc = p - self.c
        b = dot(oc, wi)
        cterm = dot(oc, oc) - self.r * self.r
        sq = np.sqrt(np.maximum(b * b - cterm, 0.0))
        dist = np.where(outside, -b - sq, -b + sq)
        L = np.broadcast_to(self.Le, (len(p), 3)).copy()
        return wi, dist, L, pdf

    def normal_at(self, o, q):
        """The sphere's outward normal at hit points q (seen from origins o)."""
        return _unit_towards(q - self.c)[0]

    def intersect(self, o, d, tmax):
        """Near side from outside, far side from inside (as Cycles'
        ray_sphere_intersect)."""
        oc = o - self.c
        b = dot(oc, d)
        cterm = dot(oc, oc) - self.r * self.r
        disc = b * b - cterm
        sq = np.sqrt(np.maximum(disc, 0.0))
        t = np.where(cterm > 0, -b - sq, -b + sq)
        ok = (disc > 0) & (t > 0) & (t < tmax)
        return np.where(ok, t, np.inf), self.Le

    def pdf_hit(self, o, d, t, n):
        omc, outside, _ = self._one_minus_cos(o)
        return np.where(outside, cone_pdf(np.maximum(omc, 1e-300)), self._inside_pdf(d, n))


class FacingDiskSampler(_RoundLight):
    """Cycles' point light with radius and Soft Falloff on: a disk of radius
    r and uniform radiance about the light's centre c whose normal points
    from c toward the point it lights, so its geometry depends on that
    point (Cycles' point_light_sample / point_light_intersect: the disk
    faces the shading point, and a ray's origin when a ray finds it).
    Sampled uniformly by area: pdf = t^2 / (pi r^2 cos), cos the angle at
    the disk between its normal and the direction back to the point."""

    def normal_at(self, o, q):
        """The disk's normal as seen from origins o: from c toward o."""
        return _unit_towards(o - self.c)[0]

    def _pdf(self, t, cos):
        with np.errstate(divide="ignore", invalid="ignore"):
            pdf = t * t / (np.pi * self.r * self.r * cos)
        return np.where((cos > 0) & (t > 0), pdf, 0.0)

    def sample(self, p, n, u):
        axis, d, _ = _unit_towards(self.c - p)       # toward the light: -(disk normal)
        disk = concentric_disk(u) * self.r
        # a point of the disk: the frame about `axis` (any frame: the disk is round)
        local = np.column_stack([disk, np.zeros(len(p))])
        y = self.c + to_world(local, np.where(d[:, None] > 0, axis, [[0.0, 0.0, 1.0]]))
        wi, t, _ = _unit_towards(y - p)
        pdf = np.where(d > 0, self._pdf(t, dot(axis, wi)), 0.0)
        L = np.broadcast_to(self.Le, (len(p), 3)).copy()
        return wi, t, L, pdf

    def intersect(self, o, d, tmax):
        """The disk facing each ray's origin (Cycles' ray_disk_intersect with
        the normal from c toward the origin)."""
        w = self.c - o
        dist = norm3(w)
        # the plane through c perpendicular to w: t (d . w) = |w|^2
        dw = dot(d, w)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = dist * dist / dw
            q = o + d * t[:, None] - self.c
        ok = (dw > 0) & (dist > 0) & (t > 0) & (t < tmax) & (dot(q, q) <= self.r * self.r)
        return np.where(ok, t, np.inf), self.Le

    def pdf_hit(self, o, d, t, n):
        axis = _unit_towards(self.c - o)[0]
        return self._pdf(t, dot(axis, d))


class PointSampler(_Light):
    """Delta point light (intensity W/sr)."""

    delta = True

    def __init__(self, light):
        self.c = light.position
        self.I = light.intensity
        self.name = light.name

    def power(self, radius):
        return luminance(self.I) * 4.0 * np.pi

    def _geometry(self, p):
        return _unit_towards(self.c - p)

    def sample(self, p, n, u):
        wi, dist, safe = self._geometry(p)
        L = outer3(1.0 / (safe * safe), self.I)
        return wi, dist, L, np.where(dist > 0, 1.0, 0.0)


class SpotSampler(PointSampler):
    """Delta spot light: the point light's intensity times Cycles' smoothstep
    falloff in the angle from the cone axis (no cone normalisation)."""

    def __init__(self, light):
        super().__init__(light)
        self.I = light.intensity
        self.axis = light.direction
        self.cos_half = light.cos_half
        self.smooth = light.smooth

    def power(self, radius):
        return luminance(self.I) * 4.0 * np.pi * max(0.5 * (1.0 - self.cos_half), 1e-3)

    def attenuation(self, cos_theta):
        if self.smooth > 0:
            return smoothstep((cos_theta - self.cos_half) / self.smooth)
        return (cos_theta > self.cos_half).astype(np.float64)

    def sample(self, p, n, u):
        wi, dist, L, pdf = super().sample(p, n, u)
        att = self.attenuation(-dotv(wi, self.axis))
        for j in range(3):
            L[:, j] *= att
        return wi, dist, L, pdf


class SunSampler(_Light):
    """Distant light: a delta direction of irradiance E when angle = 0, else a
    cone of half-angle angle/2 and radiance E / (pi sin^2(angle/2))."""

    def __init__(self, light):
        self.dir = light.direction
        self.E = light.irradiance
        half = 0.5 * light.angle
        self.delta = not half > 0
        self.distant = not self.delta
        if not self.delta:
            self.one_minus_cos = 2.0 * np.sin(0.5 * half) ** 2
            self.cos_max = 1.0 - self.one_minus_cos
            self.Le = self.E / (np.pi * np.sin(half) ** 2)
            self._pdf = cone_pdf(self.one_minus_cos)
        self.name = light.name

    def power(self, radius):
        return luminance(self.E) * np.pi * radius * radius

    def sample(self, p, n, u):
        N = len(p)
        dist = np.full(N, np.inf)
        if self.delta:
            return (np.broadcast_to(self.dir, (N, 3)).copy(), dist,
                    np.broadcast_to(self.E, (N, 3)).copy(), np.ones(N))
        wi = uniform_cone(u, np.broadcast_to(self.dir, (N, 3)), self.cos_max)
        return wi, dist, np.broadcast_to(self.Le, (N, 3)).copy(), np.full(N, self._pdf)

    def _inside(self, d):
        # compare 1 - cos directly: cos_max is too close to 1 for small suns
        return (1.0 - dotv(d, self.dir)) < self.one_minus_cos

    def eval_dir(self, d):
        return _rows_if(self._inside(d), self.Le)

    def pdf_dir(self, d, n):
        return np.where(self._inside(d), self._pdf, 0.0)


class BackgroundSampler(_Light):
    """Constant world colour: cosine-weighted about the normal at surfaces,
    uniform on the sphere at medium points (n = 0)."""

    distant = True

    def __init__(self, colour):
        self.Le = np.asarray(colour, np.float64)
        self.name = "World"

    def power(self, radius):
        return luminance(self.Le) * np.pi * 4.0 * np.pi * radius * radius

    def sample(self, p, n, u):
        N = len(p)
        at_surface = dot(n, n) > 0
        wi = uniform_sphere(u)
        if at_surface.any():
            wi[at_surface] = cosine_hemisphere(u[at_surface], n[at_surface])
        pdf = self.pdf_dir(wi, n)
        return wi, np.full(N, np.inf), np.broadcast_to(self.Le, (N, 3)).copy(), pdf

    def eval_dir(self, d):
        return np.broadcast_to(self.Le, (len(d), 3))

    def pdf_dir(self, d, n):
        at_surface = dot(n, n) > 0
        return np.where(at_surface, np.maximum(dot(d, n), 0.0) * INV_PI, INV_4PI)


class MeshLight(_Light):
    """All emissive triangles as one light: a triangle is chosen with
    probability proportional to area times emitted luminance, then a point
    uniformly on it. Two-sided, radiance = material emission."""

    on_surface = True

    def __init__(self, scene):
        idx = scene.emissive_triangles
        tri = scene.surface_vertices[idx].astype(np.float64)
        self.tri_index = idx
        self.v0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        cr = np.cross(self.e1, self.e2)
        self.areas = 0.5 * np.linalg.norm(cr, axis=1)
        self.normals = cr / np.maximum(2.0 * self.areas, 1e-300)[:, None]
        self.Le_tri = scene.material_emission[scene.surface_material[idx]].astype(np.float64)
        w = self.areas * luminance(self.Le_tri)
        self.total = float(w.sum())
        self.prob = w / self.total if self.total > 0 else w
        self.cdf = np.cumsum(self.prob)
        # area-measure pdf of every scene triangle (0 for non-emitters), for MIS
        self.pdf_area_by_tri = np.zeros(len(scene.surface_vertices))
        with np.errstate(divide="ignore", invalid="ignore"):
            self.pdf_area_by_tri[idx] = np.where(self.areas > 0, self.prob / self.areas, 0.0)
        self.name = "emissive mesh"

    def power(self, radius):
        return 2.0 * np.pi * float((self.areas * luminance(self.Le_tri)).sum())

    def sample(self, p, n, u):
        N = len(p)
        # reuse u[:, 0] for the triangle choice and rescale it for the point
        k = np.minimum(np.searchsorted(self.cdf, u[:, 0] * self.cdf[-1], side="right"),
                       len(self.cdf) - 1)
        lo = np.where(k > 0, self.cdf[k - 1], 0.0)
        width = np.maximum(self.cdf[k] - lo, 1e-300)
        u0 = np.clip((u[:, 0] * self.cdf[-1] - lo) / width, 0.0, 1.0 - 1e-12)
        b = uniform_triangle(np.stack([u0, u[:, 1]], axis=1))
        b1, b2 = b[:, 0], b[:, 1]
        v0, e1, e2 = rows(self.v0, k), rows(self.e1, k), rows(self.e2, k)
        w = np.empty((N, 3))
        for j in range(3):   # q - p, q = v0 + b1 e1 + b2 e2 the sampled point
            w[:, j] = v0[:, j] + b1 * e1[:, j] + b2 * e2[:, j] - p[:, j]
        wi, dist, _ = _unit_towards(w)
        cos_l = np.abs(dot(wi, rows(self.normals, k)))
        ok = (cos_l > 0) & (dist > 0)
        pdf = np.where(ok, self.prob[k] / self.areas[k] * dist * dist / np.where(ok, cos_l, 1.0), 0.0)
        L = rows(self.Le_tri, k)
        L[~ok] = 0.0
        return wi, dist, L, pdf

    def pdf_hit_tri(self, d, t, tri, normal):
        """Solid-angle pdf of reaching scene triangle `tri` at distance t."""
        cos_l = np.abs(dot(d, normal))
        return self.pdf_area_by_tri[tri] * t * t / np.maximum(cos_l, 1e-300)


_SAMPLERS = {"area": AreaSampler, "sphere": SphereSampler, "soft_point": FacingDiskSampler,
             "point": PointSampler, "spot": SpotSampler, "sun": SunSampler}


class LightSet:
    """The scene's emitters and the probability of choosing each for NEE."""

    def __init__(self, scene):
        self.lights = []
        for light in scene.lights:
            s = _SAMPLERS[light.kind](light)
            if _is_black(s):
                continue
            self.lights.append(s)
        self.mesh = None
        if len(scene.emissive_triangles):
            mesh = MeshLight(scene)
            if mesh.total > 0:
                self.mesh = mesh
                self.lights.append(mesh)
        self.background = None
        if np.asarray(scene.background).max() > 0:
            self.background = BackgroundSampler(scene.background)
            self.lights.append(self.background)
        lo, hi = scene_bounds(scene)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
        n = len(self.lights)
        if n:
            pw = np.array([max(float(l.power(radius)), 0.0) for l in self.lights])
            pw = pw / pw.sum() if pw.sum() > 0 else np.full(n, 1.0 / n)
            self.select = 0.5 * pw + 0.5 / n
        else:
            self.select = np.zeros(0)
        self.select_cdf = np.cumsum(self.select)
        self.hittable = [(i, l) for i, l in enumerate(self.lights) if l.hittable]
        self.distant = [(i, l) for i, l in enumerate(self.lights) if l.distant]
        self.mesh_index = self.lights.index(self.mesh) if self.mesh is not None else -1
        # point and spot lights get equiangular distance sampling in media (their
        # in-scattering is singular at the light, distance sampling alone has
        # infinite variance in pixels that see the light); area and sphere
        # lights too, toward their centres (the in-scattering next to them is
        # bounded but steep: free-flight points rarely land there)
        self.equiangular = np.array([isinstance(l, (PointSampler, AreaSampler, SphereSampler,
                                                    FacingDiskSampler))
                                     for l in self.lights], bool)
        # the equiangular lights rays can hit: their columns in the tracer's
        # per-path equiangular pdf ratios (MIS of phase-sampled hits)
        self.eq_hittable = [i for i, l in enumerate(self.lights)
                            if self.equiangular[i] and l.hittable]
        self.positions = np.array([getattr(l, "c", np.zeros(3)) for l in self.lights]).reshape(-1, 3)

    def __len__(self):
        return len(self.lights)

    def choose(self, u_select):
        """Light index per uniform, with probabilities `self.select`."""
        return np.minimum(np.searchsorted(self.select_cdf, u_select * self.select_cdf[-1],
                                          side="right"), len(self.lights) - 1)

    def sample(self, p, n, u_select, u, k=None):
        """Choose a light per point (or use indices k) and sample it. Returns
        wi, dist, L, pdf (solid angle, times the selection probability; 1 x
        selection for delta lights), delta (N,) bool, on_surface (N,) bool and
        the light index k (N,)."""
        N = len(p)
        wi = np.zeros((N, 3))
        dist = np.zeros(N)
        L = np.zeros((N, 3))
        pdf = np.zeros(N)
        delta = np.zeros(N, bool)
        on_surface = np.zeros(N, bool)
        if not self.lights or N == 0:
            return wi, dist, L, pdf, delta, on_surface, np.zeros(N, np.int64)
        if k is None:
            k = self.choose(u_select)
        if len(self.lights) == 1 or (k == k[0]).all():   # one light: no gathers
            i = int(k[0])
            light = self.lights[i]
            wi, dist, L, pdf = light.sample(p, n, u)
            return (wi, dist, L, pdf * self.select[i], np.full(N, light.delta),
                    np.full(N, light.on_surface), k)
        for i, light in enumerate(self.lights):
            m = np.nonzero(k == i)[0]
            if not len(m):
                continue
            w_, d_, L_, p_ = light.sample(rows(p, m), rows(n, m), rows(u, m))
            set_rows(wi, m, w_)
            set_rows(L, m, L_)
            dist[m], pdf[m] = d_, p_ * self.select[i]
            delta[m] = light.delta
            on_surface[m] = light.on_surface
        return wi, dist, L, pdf, delta, on_surface, k


def _is_black(s):
    for attr in ("Le", "I", "E"):
        v = getattr(s, attr, None)
        if v is not None:
            return not np.asarray(v).max() > 0
    return False
