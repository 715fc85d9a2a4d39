"""The record estimator (issue 3): in-scattered radiance L, its occlusion-aware
gradient ∇L and Hessian HL at a batch of medium points, for the single- and
the multiple-scattering cache, and the occlusion-unaware gradient of Jarosz
et al. 2008 on the same samples (METHOD.md; docs/derivatives.md has the
derivations and the measurements behind every choice here).

    est = RecordEstimator(scene, EstimatorSettings(directions=4096, steps=16))
    r = est.estimate(points (P, 3), seed=0)
    r.single.L (P, 3), r.single.grad (P, 3, 3) channel x axis,
    r.single.hess (P, 3, 3, 3), r.single.baseline_grad (P, 3, 3); same for
    r.multiple; r.stats (ray counts, timings).

What is estimated. L(x) = σ_s/(4π) ∫ L_i(x, ω) dω (isotropic phase), split by
where the light last came from: "single" is light arriving at x straight from
an emitter (lights, emissive triangles, the World, each attenuated by the
medium), "multiple" everything that scattered or reflected at least once
before (the medium's own in-scattered radiance J(y) along each ray, and the
light surfaces reflect toward x). The split and the bounce limits follow the
path tracer's layers (x is the path's first scatter).

Values (unbiased Monte Carlo):
- single: next-event estimation at x, `light_samples` stratified samples over
  the lights rays can reach (as `LightSet` samples them, pure light
  sampling), plus each delta light (point, spot, sun of angle 0) evaluated
  exactly with a shadow ray;
- multiple: the grid rays (one direction per sphere-grid node, a uniformly
  random rotation per point, weights = the nodes' dual-cell solid angles),
  each ray-marched with `steps` stratified distances shared by all rays of
  the point (stratum 0 = [0, near], then a mixture of log-uniform distances
  up to the scene's extent and exponential ones in σ_t), J(y) at every march
  point and the reflected radiance at every surface hit estimated with the
  path tracer's building blocks (`_VertexRadiance`).

Derivatives (biased, consistent; `proxy.py`):
- emitters and surfaces: the paper's triangulated proxy, each grid triangle of
  end points contributing σ_s/(4π) L(y_r) T(x, y_r) Ω_Δ(x), y_r its farthest
  vertex, all vertices fixed;
- the medium (medium_mode "volume-cv", chosen by measurement): a control
  variate c = J(x) (the record's own single + multiple estimate): the uniform
  part c·g(x), g = σ_s/(4π) ∫ h(dist to the medium's end) dω, is
  differentiated in the frame that moves with x (only the end points stay
  fixed: triangles of end points with h(r) = (1 − e^(−σr))/σ), and only the
  deviation J − c is carried by fixed march cells: fixed volume elements
  split among their vertices still in the medium, except cells where a ray
  ended well before the step (a depth jump: a silhouette), which take the
  patch form T·Ω_Δ(x). Stratum 0 (the ball of radius `near`) carries no
  deviation, and the medium's end points enter the derivatives no nearer
  than `near` (the near floor, below). "naive" is the paper's fixed-vertex
  march proxy as is and "patch-cv" the control variate with patch cells,
  kept for the comparisons.
  docs/derivatives.md §2.3 derives why, §3.2 measures it.
- the near floor: where the medium ends closer to x than `near` (x just
  inside a container's wall), its end points are differentiated as if at
  `near`, in the uniform part's h-triangles and in the patch cells. Their
  triangles are a few grid cells wide at a distance δ that goes to 0 at
  the wall, so the derivatives grew faster than 1/δ from geometry the grid
  does not resolve, while the deviation of the near ball is dropped anyway.
  Measured on the patio 5 mm / 2 cm / 5 cm under the haze's top (256
  directions, 8 seeds): the multiple cache's largest |λ| / L 285 / 20 / 5.0
  without the floor, 6.0 / 4.8 / 3.4 with it; ∂L/∂z at 2 cm −0.042 → −0.027
  against central differences of the value, −0.0003 ± 0.0032 (16 seeds,
  h = 2 cm: the gradient there stays too steep, docs/cache.md §7.1). 90%
  of the patio's multiple records sat within 9 cm of the top; at 400x300,
  ε 0.5 / 1.5, 0.25 / 0.75 and 0.1 / 0.3 the multiple cache went from
  162 / 134 / 213 records to 33 / 44 / 76, its RMSE from 2.75 / 3.38 /
  2.18e-3 to 3.29 / 3.69 / 2.35e-3 (docs/cache.md §7.7).
- emitters with `outline_fill` (an option, off): the share of each
  emitter that the proxy's triangles across its visible outline drop (they
  take the background behind it), given back in area measure
  (`_outline_fill`); the proxy alone loses much of a light a few grid cells
  wide, and its gradient with it (docs/cache.md §13).
- delta lights: closed-form value, gradient and Hessian of the unoccluded
  σ_s/(4π) I(ω) T/d² (spot falloff included), times the shadow ray's
  visibility; their occlusion is not differentiated (docs/derivatives.md
  measures what that costs).
- baseline (Jarosz 2008), on the same grid samples: each sample's gradient
  with its end vertex fixed and visibility ignored: medium vertex
  C (σ_t + 2/t) ω (volume measure), surface or emitter vertex
  C [(σ_t + 2/r) ω + (n + cosθ ω)/(r cosθ)] (area measure, n facing x),
  distant emitters 0; delta lights as above.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from . import nee, proxy
from .derivatives.area_measure import area_sample_hessian
from .errors import SceneError
from .lights import LightSet, MeshLight, PointSampler, SpotSampler, SunSampler
from .sampling import INV_4PI, INV_PI, cosine_hemisphere, dot, uniform_sphere
from .sphere_grid import SphereGrid, directions_for, random_rotations

FOUR_PI = 4.0 * np.pi
MEDIUM_MODES = ("volume-cv", "patch-cv", "naive")
# a vertex "at infinity" (escaped ray) sits this many scene diagonals away
FAR_DIAGONALS = 1e4
# march points (directions x steps) per derivative sub-batch: keeps its
# temporaries cache-sized (one point at the default 4096 x 16)
DERIV_CHUNK = 1 << 16
# grazing clamp of the baseline's cosine term (1/cos blows up at silhouettes)
MIN_COS = 1e-2


# --------------------------------------------------------------------------- results

@dataclass
class CacheEstimate:
    """One cache at P points: L (P, 3), grad (P, 3, 3) channel x axis,
    hess (P, 3, 3, 3) channel x axis x axis, baseline_grad (P, 3, 3) the
    occlusion-unaware Jarosz 2008 gradient on the same samples."""

    L: np.ndarray
    grad: np.ndarray
    hess: np.ndarray
    baseline_grad: np.ndarray

    @classmethod
    def zeros(cls, P):
        return cls(np.zeros((P, 3)), np.zeros((P, 3, 3)), np.zeros((P, 3, 3, 3)),
                   np.zeros((P, 3, 3)))

    def view(self, lo, hi):
        """Points lo..hi-1 (views: writing into them fills this estimate)."""
        return CacheEstimate(self.L[lo:hi], self.grad[lo:hi], self.hess[lo:hi],
                             self.baseline_grad[lo:hi])

    def as_dict(self, i):
        return {"L": self.L[i].tolist(), "grad": self.grad[i].tolist(),
                "hess": self.hess[i].tolist(), "baseline_grad": self.baseline_grad[i].tolist()}


@dataclass
class RecordEstimate:
    points: np.ndarray
    single: CacheEstimate
    multiple: CacheEstimate
    stats: dict = field(default_factory=dict)


@dataclass
class EstimatorSettings:
    """directions: about this many grid directions (or (n_theta, n_phi));
    steps: march strata per ray (>= 2; stratum 0 is the near ball);
    light_samples: NEE samples at x for the single cache's value;
    continuation: probability that a march point's path continues past its
      next-event estimate (Russian roulette, weight 1/p: unbiased);
    near: radius of stratum 0 (scene units; default 0.005 x scene diagonal);
    extent: distance the log-uniform strata reach (default: past the scene's
      bounding sphere as seen from each point);
    exp_share: share of the strata drawn from the exponential in σ_t;
    medium_mode: "volume-cv" (default), "patch-cv" or "naive";
    derivatives: False skips the proxy and the baseline (value only);
    proxy: False skips the occlusion-aware derivatives (the triangulated proxy
      and the medium's cells) and keeps the Jarosz 2008 baseline and the
      delta lights' closed forms: what cache1 uses, so that the baseline
      does not pay for cache2's Hessians in a timed comparison;
    outline_fill: the single cache's derivatives get back, in area measure,
      the emitters' share that the proxy's triangles across their visible
      outlines drop (`_outline_fill`); off (the default): the proxy alone,
      as the paper;
    multiple: False skips the multiple-scattering cache (left at zero);
    single_skip: LightSet indices of lights the single cache leaves out (the
      renderer samples them along its camera rays): their single scattering
      is in no single estimate, value or derivative (it still lights the
      medium the multiple cache sees);
    batch: march points per batch (memory bound)."""

    directions: object = 4096
    steps: int = 16
    light_samples: int = 32
    continuation: float = 0.5
    near: float | None = None
    extent: float | None = None
    exp_share: float = 0.5
    medium_mode: str = "volume-cv"
    derivatives: bool = True
    proxy: bool = True
    outline_fill: bool = False
    multiple: bool = True
    single_skip: tuple = ()
    batch: int = 1 << 19
    threads: int = 0

    def validate(self):
        if self.steps < 2:
            raise SceneError("the record estimator needs at least 2 march steps")
        if self.light_samples < 1:
            raise SceneError("light samples must be at least 1")
        if not 0 < self.continuation <= 1:
            raise SceneError("continuation probability must be in (0, 1]")
        if self.medium_mode not in MEDIUM_MODES:
            raise SceneError(f"medium mode '{self.medium_mode}' is not supported "
                             f"(choose one of: {', '.join(MEDIUM_MODES)})")
        if self.near is not None and not self.near > 0:
            raise SceneError("the near radius must be > 0")
        if not 0 <= self.exp_share < 1:
            raise SceneError("exp_share must be in [0, 1)")

    def grid(self):
        if isinstance(self.directions, (tuple, list)):
            return SphereGrid(int(self.directions[0]), int(self.directions[1]))
        n = int(self.directions)
        if n < 8:
            raise SceneError("the record estimator needs at least 8 directions")
        return SphereGrid(*directions_for(n))


# --------------------------------------------------------------------------- march plan

def march_plan(rng, P, K, near, extent, sigma, exp_share, truncate):
    """Stratified distances shared by all rays of a point.

    Stratum 0 is uniform on [0, near]; strata 1..K-1 split the mixture
    (1 - a) log-uniform on [near, extent] + a exponential(σ) from near
    (truncated at extent when `truncate`) in equal probability. One jittered
    sample per stratum. Returns t (P, K) and the quadrature weight
    mu = 1 / (K pdf(t)) (P, K): Σ_k mu_k f(t_k) is unbiased for ∫_0^∞ f dt."""
    near = float(near)
    R = np.maximum(np.asarray(extent, np.float64).reshape(-1), near * 1.0001)
    R = np.broadcast_to(R, (P,)).copy()
    a = float(exp_share) if sigma > 0 else 0.0
    xi = rng.random((P, K))
    t = np.empty((P, K))
    pdf = np.empty((P, K))
    t[:, 0] = near * xi[:, 0]
    pdf[:, 0] = 1.0 / (K * near)
    lr = np.log(R / near)[:, None]
    Rr = R[:, None]
    Z = -np.expm1(-sigma * (Rr - near)) if (truncate and a > 0) else np.ones_like(Rr)

    def G(tt):
        lg = np.minimum(np.log(tt / near) / lr, 1.0)
        if a == 0:
            return lg
        e = -np.expm1(-sigma * (tt - near)) / Z
        if truncate:
            e = np.minimum(e, 1.0)
        return a * e + (1 - a) * lg

    target = (np.arange(K - 1)[None, :] + xi[:, 1:]) / (K - 1)        # (P, K-1)
    lo = np.full(target.shape, np.log(near))
    hi = np.broadcast_to(np.log(Rr), target.shape).copy()
    beyond = target > G(np.exp(hi))            # only with an untruncated exponential
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = G(np.exp(mid)) < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    tk = np.exp(0.5 * (lo + hi))
    if beyond.any():
        # past the extent only the exponential part is left: invert it exactly
        e = (target - (1 - a)) / a
        tb = near - np.log1p(-np.minimum(e, 1 - 1e-16)) / sigma
        tk = np.where(beyond, np.broadcast_to(tb, tk.shape), tk)
    pg = np.where(tk < Rr, (1 - a) / (tk * lr), 0.0)
    if a > 0:
        pe = a * sigma * np.exp(-sigma * (tk - near)) / Z
        if truncate:
            pe = np.where(tk < Rr, pe, 0.0)
        pg = pg + pe
    t[:, 1:] = tk
    pdf[:, 1:] = (1.0 - 1.0 / K) * pg
    return t, 1.0 / (K * pdf)


# --------------------------------------------------------------------------- vertex radiance

class _Batch:
    """A batch's grid rays, end points and march values (the derivatives' inputs)."""

    PER_RAY = ("d", "hit", "t_s", "T_s", "n_f", "m_end", "t_e", "fin_e", "Le", "T_e", "n_e",
               "Lr")   # (P N, ...), grouped by point
    PER_POINT = ("x0", "R", "dg", "dh", "tk", "mu", "Tk", "live", "TJ", "Jw", "keep", "pk_",
                 "left_out")

    def __init__(self, **kw):
        self.__dict__.update(kw)

    def points(self, lo, hi, N):
        """The same for points lo..hi-1 (views)."""
        kw = dict(self.__dict__)
        for k in self.PER_RAY:
            if k in kw:
                kw[k] = kw[k][lo * N:hi * N]
        for k in self.PER_POINT:
            if k in kw:
                kw[k] = kw[k][lo:hi]
        if "kept" in kw:
            rq, nq, jw, pq, per = kw["kept"]
            K = kw["tk"].shape[1]
            a, b = int(per[:lo].sum()), int(per[:hi].sum())
            kw["kept"] = (rq[a:b] - lo * K, nq[a:b], jw[a:b], pq[a:b], per[lo:hi])
        return _Batch(**kw)


class _VertexRadiance:
    """Radiance at path vertices on top of the path tracer's building blocks.

    - `medium(y)`: in-scattered radiance J(y) = σ_s/(4π) ∫ L_i(y, ω) dω at
      medium points that are a path's 2nd scatter (x, the record, is the 1st);
    - `surface(s, n, albedo)`: Lambertian radiance reflected at surface points
      that are the 2nd vertex (after x).
    Both: one next-event estimate to the lights camera-mode rays cannot see
    (light objects and delta lights, weight 1), plus a continuation traced by
    the path tracer's `_Tracer.trace` (whose first segment, like a camera ray,
    counts emissive triangles and the World with weight 1 and skips light
    objects: so every light is found by exactly one technique). The tracer's
    bounce limits are lowered by the vertices already on the path, so the
    bounce budget is the scene's (Cycles' counting). A terminal vertex
    (limit reached) only collects the emission its continuation ray finds."""

    def __init__(self, scene, caster, geom, lights, tracer):
        self.scene = scene
        self.caster = caster
        self.geom = geom
        self.lights = lights
        self.tracer = tracer
        self.sigma_s = geom.sigma_s
        self.sigma_t = geom.sigma_t
        sub = [i for i, l in enumerate(lights.lights)
               if l is not lights.mesh and l is not lights.background]
        self.sub = np.array(sub, np.int64)
        if len(sub):
            p = lights.select[self.sub]
            self.sub_p = p / p.sum()
            self.sub_cdf = np.cumsum(self.sub_p)
        self.albedo = np.asarray(scene.material_albedo, np.float64)
        self.emission = np.asarray(scene.material_emission, np.float64)
        self.material = scene.surface_material
        b = scene.bounces
        self.total, self.diffuse, self.volume = b.total, b.diffuse, b.volume
        self.shadow_rays = 0
        self.rays = 0

    def _nee(self, p, n, rng):
        """One light sample per point among the camera-invisible lights:
        (wi, L·T·V / pdf) with n = 0 rows at medium points."""
        M = len(p)
        out = np.zeros((M, 3))
        wi = np.zeros((M, 3))
        if not len(self.sub) or M == 0:
            return wi, out
        j = np.minimum(np.searchsorted(self.sub_cdf, rng.random(M) * self.sub_cdf[-1],
                                       side="right"), len(self.sub) - 1)
        k = self.sub[j]
        u = rng.random((M, 2))
        wi, dist, L, pdf, delta, on_surf, _ = self.lights.sample(p, n, None, u, k=k)
        # LightSet's pdf includes its own selection probability: swap in ours
        pdf = pdf / self.lights.select[k] * self.sub_p[j]
        at_surface = (n * n).sum(axis=1) > 0
        ok = (pdf > 0) & (L.max(axis=1) > 0)
        ok &= ~at_surface | (dot(n, wi) > 0)
        m = np.nonzero(ok)[0]
        if not len(m):
            return wi, out
        o = p[m].copy()
        if at_surface.any():
            s = at_surface[m]
            o[s] = self.caster.offset_origin(p[m][s], n[m][s], wi[m][s])
        tmax = dist[m].copy()
        short = on_surf[m] & np.isfinite(tmax)
        tmax[short] = tmax[short] * (1.0 - 1e-6) - 4.0 * self.caster.eps
        vis = ~self.caster.occluded(o, wi[m], tmax)
        self.shadow_rays += len(m)
        c = L[m] / pdf[m][:, None]
        if vis.any():
            v = np.nonzero(vis)[0]
            c[v] *= self.geom.transmittance(o[v], wi[m][v], tmax[v])
        c[~vis] = 0.0
        out[m] = c
        return wi, out

    def _first_emission(self, o, d):
        """Emission a terminal continuation ray finds: emissive triangles and
        the World (light objects are left to the NEE), attenuated."""
        M = len(o)
        out = np.zeros((M, 3))
        if M == 0:
            return out
        hits = self.caster.intersect(o, d, np.inf)
        self.rays += M
        h = hits.hit
        if h.any() and len(self.emission):
            e = np.nonzero(h)[0]
            Le = self.emission[self.material[hits.tri[e]]]
            good = Le.max(axis=1) > 0
            e, Le = e[good], Le[good]
            if len(e):
                out[e] = Le * self.geom.transmittance(o[e], d[e], hits.t[e])
        if self.lights.background is not None and (~h).any():
            e = np.nonzero(~h)[0]
            out[e] = self.lights.background.eval_dir(d[e]) * self.geom.transmittance(
                o[e], d[e], np.full(len(e), np.inf))
        return out

    def _trace(self, o, d, rng, total, diffuse, volume):
        tr = self.tracer
        tr.max_total, tr.max_diffuse, tr.max_volume = total, diffuse, volume
        r0 = tr.rays + tr.shadow_rays
        acc = tr.trace(o.copy(), d.copy(), np.full(len(o), np.inf), rng, None)
        self.rays += tr.rays + tr.shadow_rays - r0
        return acc.values.sum(axis=0)

    def medium(self, y, rng, q=1.0):
        """J(y) (M, 3) at medium points y that are the 2nd scatter of a path."""
        M = len(y)
        J = np.zeros((M, 3))
        if M == 0:
            return J
        _, Lnee = self._nee(y, np.zeros((M, 3)), rng)
        J += Lnee * INV_4PI
        cont = rng.random(M) < q
        c = np.nonzero(cont)[0]
        if len(c):
            d = uniform_sphere(rng.random((len(c), 2)))
            if 2 > self.total or 2 > self.volume:          # y is terminal
                Li = self._first_emission(y[c], d)
            else:
                Li = self._trace(y[c], d, rng, self.total - 2, self.diffuse, self.volume - 2)
            J[c] += Li / q            # (1/4π) L_i / pdf, pdf = 1/4π
        return J * self.sigma_s[None, :]

    def surface(self, s, n, albedo, rng):
        """Reflected radiance (M, 3) at surface points s (normals n facing the
        viewer) that are the 2nd vertex of a path (after a medium scatter)."""
        M = len(s)
        Lr = np.zeros((M, 3))
        if M == 0:
            return Lr
        wi, Lnee = self._nee(s, n, rng)
        Lr += Lnee * (np.maximum(dot(n, wi), 0.0) * INV_PI)[:, None]
        d = cosine_hemisphere(rng.random((M, 2)), n)
        ok = dot(d, n) > 0
        k = np.nonzero(ok)[0]
        if len(k):
            o = self.caster.offset_origin(s[k], n[k], d[k])
            if 2 > self.total or 1 > self.diffuse:            # s is terminal
                Li = self._first_emission(o, d[k])
            else:
                Li = self._trace(o, d[k], rng, self.total - 2, self.diffuse - 1,
                                 self.volume - 1)
            Lr[k] += Li               # (1/π) cos L_i / (cos/π)
        return Lr * albedo


# --------------------------------------------------------------------------- delta lights

def _spot_factor(light, u, dist, want_hess):
    """Cycles' spot falloff A(cos), cos = u·axis, u from the light to x, with
    derivatives in x."""
    cos = u @ light.axis
    n = len(u)
    if light.smooth > 0:
        s = (cos - light.cos_half) / light.smooth
        inside = (s > 0) & (s < 1)
        sc = np.clip(s, 0.0, 1.0)
        A = sc * sc * (3.0 - 2.0 * sc)
        dA = np.where(inside, 6.0 * sc * (1.0 - sc) / light.smooth, 0.0)
        d2A = np.where(inside, 6.0 * (1.0 - 2.0 * sc) / light.smooth ** 2, 0.0)
    else:  # a hard cone edge: a step, not differentiated (like occlusion)
        A = (cos > light.cos_half).astype(np.float64)
        dA = d2A = np.zeros(n)
    gcos = (light.axis[None, :] - cos[:, None] * u) / dist[:, None]
    g = dA[:, None] * gcos
    if not want_hess:
        return A, g, None
    uu = u[:, :, None] * u[:, None, :]
    Hcos = (-(u[:, :, None] * gcos[:, None, :] + gcos[:, :, None] * u[:, None, :]) / dist[:, None, None]
            - (cos / dist ** 2)[:, None, None] * (np.eye(3)[None] - uu))
    H = d2A[:, None, None] * gcos[:, :, None] * gcos[:, None, :] + dA[:, None, None] * Hcos
    return A, g, H


def delta_lights(x0, lights, caster, geom, want_hess=True, which=None):
    """Single scattering from delta lights at points x0 (P, 3): closed-form
    value, gradient and Hessian of σ_s/(4π) I A(ω) T / d² (point, spot) and
    σ_s/(4π) E T (sun of angle 0), times the shadow ray's visibility (whose
    change is not differentiated). The medium's transmittance T is the
    measured one, its derivatives the homogeneous ones (exact in a medium that
    fills the segment). Returns value (P, 3), grad (P, 3, 3), hess (P, 3, 3, 3)
    and the number of shadow rays. `which`: only these LightSet indices."""
    P = len(x0)
    val = np.zeros((P, 3))
    grad = np.zeros((P, 3, 3))
    hess = np.zeros((P, 3, 3, 3))
    sig = geom.sigma_t
    pref = geom.sigma_s * INV_4PI
    rays = 0
    eye = np.eye(3)
    for i, light in enumerate(lights.lights):
        if not light.delta or (which is not None and i not in which):
            continue
        if isinstance(light, SunSampler):
            w = np.broadcast_to(light.dir, (P, 3)).copy()
            vis = ~caster.occluded(x0, w, np.full(P, np.inf))
            T = geom.transmittance(x0, w, np.full(P, np.inf))
            f = pref * light.E * T * vis[:, None]                                 # (P, 3)
            val += f
            # far-field transmittance: moving toward the sun shortens the path
            grad += (f * sig)[:, :, None] * w[:, None, :]
            if want_hess:
                hess += (f * sig * sig)[:, :, None, None] * (w[:, :, None] * w[:, None, :])[:, None]
            rays += P
            continue
        # point or spot: u from the light to x
        v = x0 - light.c
        d = np.linalg.norm(v, axis=1)
        good = d > 0
        d = np.where(good, d, 1.0)
        u = v / d[:, None]
        wi = -u
        vis = ~caster.occluded(x0, wi, d) & good
        T = geom.transmittance(x0, wi, d)
        rays += P
        # q = T / d² with the homogeneous local model, per channel
        g1 = sig[None, :] + 2.0 / d[:, None]                                     # (P, 3)
        q = T / (d * d)[:, None]
        gq = -(g1 * q)[:, :, None] * u[:, None, :]
        uu = u[:, :, None] * u[:, None, :]
        if want_hess:
            a = (g1 * g1 + 2.0 / (d * d)[:, None] + g1 / d[:, None]) * q
            Hq = a[:, :, None, None] * uu[:, None] - (g1 / d[:, None] * q)[:, :, None, None] * eye
        if isinstance(light, SpotSampler):
            A, gA, HA = _spot_factor(light, u, d, want_hess)
        else:
            A, gA, HA = np.ones(P), np.zeros((P, 3)), (np.zeros((P, 3, 3)) if want_hess else None)
        k = (pref * light.I)[None, :] * vis[:, None]                              # (P, 3)
        val += k * A[:, None] * q
        grad += k[:, :, None] * (A[:, None, None] * gq + q[:, :, None] * gA[:, None, :])
        if want_hess:
            cross = gq[:, :, :, None] * gA[:, None, None, :]
            hess += k[:, :, None, None] * (A[:, None, None, None] * Hq
                                           + q[:, :, None, None] * HA[:, None]
                                           + cross + np.swapaxes(cross, -1, -2))
    return val, grad, hess, rays


# --------------------------------------------------------------------------- the estimator

class RecordEstimator:
    """L, ∇L, HL of the single and multiple caches at medium points (see the
    module docstring). Build once per scene; `estimate` is reentrant for
    different point batches (the ray caster and light set are shared)."""

    def __init__(self, scene, settings=None, caster=None, geom=None):
        self.scene = scene
        self.settings = settings or EstimatorSettings()
        self.settings.validate()
        if caster is None or geom is None:
            from .integrators.path_tracer import _geometry
            caster, geom = _geometry(scene, self.settings.threads)
        self.caster, self.geom = caster, geom
        self._pool = None                   # the derivatives' threads (lazy)
        self._pool_lock = threading.Lock()
        from .integrators.path_tracer import _Tracer
        self.tracer = _Tracer(scene, None, caster, geom)
        self.lights = self.tracer.lights
        # the single cache's lights: all but `single_skip` (LightSet indices)
        self.single_skip = frozenset(int(i) for i in self.settings.single_skip)
        if any(not 0 <= i < len(self.lights) for i in self.single_skip):
            raise ValueError(f"single_skip {sorted(self.single_skip)}: the scene has "
                             f"{len(self.lights)} lights")
        self.single_lights = (None if not self.single_skip else
                              frozenset(range(len(self.lights))) - self.single_skip)
        self.radiance = _VertexRadiance(scene, caster, geom, self.lights, self.tracer)
        self.grid = self.settings.grid()
        self.gconst = proxy.grid_constants(self.grid)
        lo, hi = scene.bounds()
        self.center = 0.5 * (lo + hi)
        self.radius = 0.5 * float(np.linalg.norm(hi - lo))
        diag = 2.0 * self.radius
        self.diag = diag if diag > 0 else 1.0
        st = geom.sigma_t
        self.sigma_t = st
        self.sigma_s = geom.sigma_s
        pos = st[st > 0]
        self.sigma_ref = float(pos.min()) if len(pos) else 0.0
        self.medium = geom.present and self.sigma_s.max() > 0
        far = FAR_DIAGONALS * self.diag
        if self.sigma_ref > 0:
            far = max(far, 50.0 / self.sigma_ref)
        self.far = far
        self.albedo = np.asarray(scene.material_albedo, np.float64)
        self.emission = np.asarray(scene.material_emission, np.float64)
        self.material = scene.surface_material
        # which surface triangles emit (the first-emitter search, per grid ray)
        emissive = (self.emission.max(axis=1) > 0 if len(self.emission)
                    else np.zeros(0, bool))
        self.tri_emissive = (emissive[np.asarray(self.material)]
                             if emissive.any() and len(self.material) else None)
        b = scene.bounces
        # x is the path's first scatter: nothing beyond it when it is terminal
        self.multiple_allowed = self.medium and not (1 > b.total or 1 > b.volume)

    def near_radius(self):
        """The radius of stratum 0, the near ball (scene units)."""
        s = self.settings
        return s.near if s.near is not None else 0.005 * self.diag

    def _medium_ends(self, m_end):
        """The medium's end distances as the uniform part's h-triangles see
        them: no nearer than the near ball (the module doc's near floor),
        escaped rays (inf) at the far distance."""
        return np.where(np.isfinite(m_end), np.maximum(m_end, self.near_radius()), self.far)

    # ------------------------------------------------------------------ public
    def close(self):
        """Release the ray caster's and the derivatives' worker threads."""
        self.close_threads()
        self.caster.close()

    def close_threads(self):
        """Release the derivatives' worker threads only (a caster shared
        with its owner stays open; the next estimate starts them again)."""
        with self._pool_lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def estimate(self, points, seed=0, source=None, surface_source=None):
        """Estimate both caches at `points` (P, 3); points outside the medium
        get zeros. Reproducible for a given seed and batch size.

        `source`: optional callable J(y) (M, 3) -> (M, 3) replacing the
        path-traced in-scattered radiance at march points (the
        uniform/smooth-source tests; the control variate is then source(x)).
        `surface_source`: optional callable Lr(s, n) -> (M, 3) replacing the
        estimated radiance surfaces send toward x (s hit points, n normals
        facing x). Both are for tests and experiments with known answers."""
        s = self.settings
        x = np.asarray(points, np.float64).reshape(-1, 3)
        P = len(x)
        rng = np.random.default_rng(seed)
        single, multiple = CacheEstimate.zeros(P), CacheEstimate.zeros(P)
        stats = {"points": P, "directions": self.grid.n_dirs, "steps": s.steps,
                 "grid_rays": 0, "nee_rays": 0, "vertex_rays": 0, "triangles": 0,
                 "time_rays": 0.0, "time_radiance": 0.0, "time_proxy": 0.0, "cpu_proxy": 0.0,
                 "clamped": 0, "medium_mode": s.medium_mode}
        if P == 0:
            return RecordEstimate(x, single, multiple, stats)
        r0 = self.radiance.rays + self.radiance.shadow_rays
        inside = self.geom.inside(x) if self.medium else np.zeros(P, bool)
        per_point = self.grid.n_dirs * s.steps
        nb = max(1, int(s.batch // max(per_point, 1)))
        t0 = time.perf_counter()
        for lo in range(0, P, nb):
            hi = min(P, lo + nb)
            idx = np.arange(lo, hi)
            idx = idx[inside[idx]]
            if not len(idx):
                continue
            out = self._batch(x[idx], rng, source, surface_source, stats)
            for cache, part in ((single, out[0]), (multiple, out[1])):
                for name in ("L", "grad", "hess", "baseline_grad"):
                    getattr(cache, name)[idx] = getattr(part, name)
        stats["vertex_rays"] = self.radiance.rays + self.radiance.shadow_rays - r0
        stats["rays"] = stats["grid_rays"] + stats["nee_rays"] + stats["vertex_rays"]
        stats["time"] = time.perf_counter() - t0
        return RecordEstimate(x, single, multiple, stats)

    # ------------------------------------------------------------------ one batch
    def _batch(self, x0, rng, source, surface_source, stats):
        s = self.settings
        deriv = s.derivatives
        grid = self.grid
        P, N, K = len(x0), grid.n_dirs, s.steps
        sig = self.sigma_t
        pref = self.sigma_s * INV_4PI                                       # σ_s/(4π) (3,)
        w = grid.weights                                                    # (N,)
        tri = self.gconst["tri"]
        single, multiple = CacheEstimate.zeros(P), CacheEstimate.zeros(P)
        cstats = {}

        # ---- grid rays
        ta = time.perf_counter()
        R = random_rotations(P, rng)
        dirs = grid.rotated(R)                                              # (P, N, 3)
        o = np.repeat(x0, N, axis=0)
        d = dirs.reshape(-1, 3)
        hits = self.caster.intersect(o, d, np.inf)
        stats["grid_rays"] += P * N
        t_s = hits.t                                                        # inf: escaped
        hit = hits.hit
        n_geo = hits.normal
        n_f = np.where((dot(n_geo, d) < 0)[:, None], n_geo, -n_geo)         # facing x
        # medium along each ray: the first in-medium part starts at x
        if self.geom.kind == "containers":
            starts, ends = self.geom.intervals(o, d, t_s)
            first_ok = starts[:, 0] <= 1e-9 * self.diag
            m_end = np.where(first_ok, ends[:, 0], 0.0)
        else:
            starts = ends = None
            m_end = t_s.copy()
        T_s = self.geom.transmittance(o, d, t_s) if self.medium else np.ones((P * N, 3))
        stats["time_rays"] += time.perf_counter() - ta

        # ---- single: value by next-event estimation at x, delta lights exactly
        ta = time.perf_counter()
        held = self.single_lights
        single.L[:] = self._nee_value(x0, rng, stats, held)
        dv, dg, dh, dr = delta_lights(x0, self.lights, self.caster, self.geom, want_hess=deriv,
                                      which=held)
        stats["nee_rays"] += dr
        single.L += dv
        stats["time_radiance"] += time.perf_counter() - ta

        # ---- multiple: march plan, J at march points, reflected radiance at hits
        mult = self.multiple_allowed and s.multiple
        if mult:
            ta = time.perf_counter()
            ext = s.extent
            if ext is None:
                ext = np.linalg.norm(x0 - self.center, axis=1) + self.radius
                ext = np.maximum(ext, 0.25 * self.diag)
            near = self.near_radius()
            tk, mu = march_plan(rng, P, K, near, ext, self.sigma_ref, s.exp_share,
                                truncate=self.geom.kind == "containers")
            m2 = m_end.reshape(P, N)
            live = tk[:, :, None] < m2[:, None, :]                              # (P, K, N)
            extra = np.zeros_like(live)
            if starts is not None and starts.shape[1] > 1:
                s2 = starts[:, 1:].reshape(P, N, -1)
                e2 = ends[:, 1:].reshape(P, N, -1)
                tt = tk[:, :, None, None]
                extra = ((tt >= s2[:, None]) & (tt < e2[:, None])).any(axis=-1)
                extra &= tk[:, :, None] < t_s.reshape(P, N)[:, None, :]
            use = live | extra
            # transmittance x -> march point (the first part: T(t_k))
            Tk = np.exp(-tk[:, :, None] * sig[None, None, :])                   # (P, K, 3)
            Tpt = np.broadcast_to(Tk[:, :, None, :], (P, K, N, 3)).copy()
            if extra.any():
                pk, kk, nn = np.nonzero(extra)
                ray = pk * N + nn
                from .media import segment_lengths
                st_, en_ = starts[ray], ends[ray]
                tq = tk[pk, kk][:, None]
                with np.errstate(invalid="ignore"):
                    part = np.where(np.isfinite(st_), np.minimum(en_, tq) - np.minimum(st_, tq), 0.0)
                sin = part.clip(min=0).sum(axis=1)
                Tpt[pk, kk, nn] = np.exp(-sin[:, None] * sig[None, :])
            # importance roulette: far outside the scene (J falls like 1/dist²)
            # and behind optically thick medium (T small) a point is kept
            # with probability p and weight 1/p
            ext_b = np.broadcast_to(np.asarray(ext, np.float64).reshape(-1), (P,))
            pk_ = np.minimum(1.0, (ext_b[:, None] / np.maximum(tk, 1e-300)) ** 2)
            pk_ = np.broadcast_to(pk_[:, :, None], (P, K, N)) * np.minimum(
                1.0, Tpt.max(axis=-1) / 1e-3)
            keep = use & (rng.random((P, K, N)) < pk_)
            pk, kk, nn = np.nonzero(keep)
            y = x0[pk] + tk[pk, kk][:, None] * dirs[pk, nn]
            if source is not None:
                Jv = np.asarray(source(y), np.float64).reshape(-1, 3)
            else:
                Jv = self.radiance.medium(y, rng, s.continuation)
            Jw = np.zeros((P, K, N, 3))         # roulette-weighted (value)
            p_kept = pk_[pk, kk, nn]
            Jw_kept = Jv / p_kept[:, None]
            Jw[pk, kk, nn] = Jw_kept
            # reflected radiance at surface hits
            Lr = np.zeros((P * N, 3))
            alb = np.zeros((P * N, 3))
            if hit.any() and len(self.albedo):
                alb[hit] = self.albedo[self.material[hits.tri[hit]]]
            if surface_source is not None:
                refl = hit.copy()
            else:
                refl = hit & (alb.max(axis=1) > 0) & (T_s.max(axis=1) > 0)
            if refl.any():
                c = np.nonzero(refl)[0]
                p_s = o[c] + d[c] * t_s[c, None]
                if surface_source is not None:
                    Lr[c] = np.asarray(surface_source(p_s, n_f[c]), np.float64).reshape(-1, 3)
                else:
                    Lr[c] = self.radiance.surface(p_s, n_f[c], alb[c], rng)
            # value: (σ_s/4π) Σ_n w_n [Σ_k mu_k T J + T_s Lr]
            TJ = Tpt * Jw
            med = np.einsum("pk,pknc->pnc", mu, TJ)                               # (P, N, 3)
            surf = (T_s * Lr).reshape(P, N, 3)
            multiple.L[:] = pref[None, :] * np.einsum("n,pnc->pc", w, med + surf)
            stats["time_radiance"] += time.perf_counter() - ta

        if not deriv:
            return single, multiple

        # the lights the single cache leaves out (the renderer samples them
        # along its camera rays) still light the medium: the multiple
        # cache's control variate c = J(x) needs their single scattering too
        # (drawn after every value, so the values do not depend on single_skip)
        left_out = None
        if self.single_skip and mult:
            ta = time.perf_counter()
            left_out = self._nee_value(x0, rng, stats, self.single_skip)
            lv, _, _, lr = delta_lights(x0, self.lights, self.caster, self.geom,
                                        want_hess=False, which=self.single_skip)
            stats["nee_rays"] += lr
            left_out += lv
            stats["time_radiance"] += time.perf_counter() - ta

        # ---- derivatives (their inputs, kept for `_derivatives`)
        ta, ca = time.perf_counter(), time.process_time()
        t_e, Le, n_e, T_e, fin_e = self._emitters(o, d, hit, hits, t_s, T_s, n_geo)
        stats["time_proxy"] += time.perf_counter() - ta
        stats["cpu_proxy"] += time.process_time() - ca
        ctx = _Batch(x0=x0, R=R, d=d, hit=hit, t_s=t_s, T_s=T_s, n_f=n_f,
                     m_end=m_end, t_e=t_e, fin_e=fin_e, Le=Le, T_e=T_e, n_e=n_e,
                     dg=dg, dh=dh, mult=mult, source=source)
        if left_out is not None:
            ctx.left_out = left_out
        if mult:
            ctx.__dict__.update(tk=tk, mu=mu, Tk=Tk, live=live, TJ=TJ, Jw=Jw, keep=keep,
                                pk_=pk_, Lr=Lr,
                                kept=(pk * K + kk, nn, Jw_kept, p_kept, np.bincount(pk, minlength=P)))
        self._derivatives_batch(ctx, single, multiple, stats)
        return single, multiple

    def _derivatives_batch(self, ctx, single, multiple, stats):
        """`_derivatives` in sub-batches of points of a fixed size (cache-sized
        temporaries; the results do not depend on the thread count), on the
        estimator's threads."""
        P, N = len(ctx.x0), self.grid.n_dirs
        sub = max(1, DERIV_CHUNK // (N * self.settings.steps))
        parts = [(lo, min(P, lo + sub)) for lo in range(0, P, sub)]

        def run(part):
            return self._derivatives(ctx.points(*part, N), single.view(*part),
                                     multiple.view(*part))
        ta, ca = time.perf_counter(), time.process_time()
        pool = self._deriv_pool() if len(parts) > 1 else None
        for st in (pool.map(run, parts) if pool is not None else map(run, parts)):
            stats["triangles"] += st["triangles"]
            stats["clamped"] += st["clamped"]
        stats["time_proxy"] += time.perf_counter() - ta
        stats["cpu_proxy"] += time.process_time() - ca       # all threads

    def _deriv_pool(self):
        if self.caster.threads <= 1:
            return None
        with self._pool_lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.caster.threads,
                                                thread_name_prefix="volcache-deriv")
            return self._pool

    def _light_hits(self, o, d, tmax):
        """The first light object along each grid ray before tmax: distance
        (inf: none), radiance Le and the light's normal there."""
        t = np.full(len(o), np.inf)
        Le, n = np.zeros((len(o), 3)), np.zeros((len(o), 3))
        for i, light in self.lights.hittable:
            if i in self.single_skip:
                continue
            tl, Ll = light.intersect(o, d, np.minimum(tmax, t))
            c = np.flatnonzero(tl < t)
            if len(c):
                t[c] = tl[c]
                Le[c] = Ll
                n[c] = light.normal_at(o[c], o[c] + d[c] * tl[c, None])
        return t, Le, n

    def _transmittance_to(self, o, d, t, fin):
        """T(0, t) along the rays where fin (zeros elsewhere)."""
        T = np.zeros((len(o), 3))
        if fin.any():
            c = np.flatnonzero(fin)
            T[c] = self.geom.transmittance(o[c], d[c], t[c]) if self.medium else 1.0
        return T

    def _emitters(self, o, d, hit, hits, t_s, T_s, n_geo):
        """The first emitter along each grid ray (the single cache's proxy and
        baseline; the value is next-event estimation): distance t_e (inf:
        none, or a distant light / the World), radiance Le, emitter normal
        n_e, transmittance T_e."""
        P_N = len(o)
        t_e, Le, n_e = self._light_hits(o, d, t_s)
        if self.tri_emissive is not None and hit.any():
            em = np.zeros(P_N, bool)
            em[hit] = self.tri_emissive[hits.tri[hit]]
            em &= t_s < t_e
            if em.any():
                c = np.nonzero(em)[0]
                t_e[c] = t_s[c]
                Le[c] = self.emission[self.material[hits.tri[c]]]
                n_e[c] = n_geo[c]
        esc = ~hit & ~np.isfinite(t_e)
        distant = [l for i, l in self.lights.distant if i not in self.single_skip]
        if distant and esc.any():
            c = np.nonzero(esc)[0]
            for light in distant:
                Le[c] += light.eval_dir(d[c])
        fin_e = np.isfinite(t_e)
        T_e = self._transmittance_to(o, d, t_e, fin_e)
        if esc.any() and distant:
            np.copyto(T_e, T_s, where=esc[:, None])          # to infinity
        return t_e, Le, n_e, T_e, fin_e

    def _derivatives(self, b, single, multiple):
        """∇, H and the baseline gradient of both caches for a batch of points
        (fills single/multiple in place); b holds their rays and values.
        Returns the triangle and clamp counts. The proxy works in each
        point's grid frame (proxy.py) and is rotated to the world at the end;
        the baseline and the delta lights are in the world frame."""
        s = self.settings
        P, N = len(b.x0), self.grid.n_dirs
        sig = self.sigma_t
        pref = self.sigma_s * INV_4PI
        w = self.grid.weights
        rg = self.gconst["radial"]
        cstats = {}
        d, hit, t_s, T_s, n_f = b.d, b.hit, b.t_s, b.T_s, b.n_f
        t_e, fin_e, Le, T_e, n_e, dg, dh = b.t_e, b.fin_e, b.Le, b.T_e, b.n_e, b.dg, b.dh
        source, mult, x0, R = b.source, b.mult, b.x0, b.R
        stats = {"triangles": 0}
        # single: triangles of emitter (or end) vertices
        te_pos = np.where(fin_e, t_e, np.where(hit, t_s, self.far))
        far_e = ~fin_e & ~hit
        # no emitter on the grid rays (distant lights only): the emitters'
        # vertex set is the surfaces' (the same far vertices)
        memo = {} if mult and not fin_e.any() else None
        fill = s.outline_fill and fin_e.any()
        # the outline fill reads the single proxy's farthest vertices
        memo_s = memo if memo is not None else ({} if fill else None)
        if s.proxy:
            outs, ntri = proxy.end_triangles(
                rg, te_pos.reshape(P, N), [(Le.reshape(P, N, 3), T_e.reshape(P, N, 3), sig, "T")],
                far_e.reshape(P, N), stats=cstats, memo=memo_s)
            _, g, h = outs[0]
            stats["triangles"] += ntri
            g, h = proxy.to_world(R, g, h)
            if fill:
                g_f, h_f = self._outline_fill(b, te_pos, memo_s["vr"], P, N)
                g, h = g + g_f, h + h_f
            single.grad[:] = pref[None, :, None] * g + dg
            single.hess[:] = pref[None, :, None, None] * h + dh
        else:                      # the delta lights' closed forms only
            single.grad[:] = dg
            single.hess[:] = dh
        # baseline, single: emitter samples with their vertex fixed
        if fin_e.any():
            C = np.tile(w, P)[:, None] * T_e * Le                                # (P*N, 3)
            bg = _baseline_surface(C, d, te_pos, n_e, sig, fin_e, P) * pref[None, :, None]
            single.baseline_grad[:] = bg + dg
        else:
            single.baseline_grad[:] = dg

        if mult:
            tk, mu, TJ, Lr = b.tk, b.mu, b.TJ, b.Lr
            # multiple: surfaces, and (where the medium ends at the surface
            # hits, a world medium) the medium's moving-frame term on the
            # same triangles
            ts_pos = np.where(hit, t_s, self.far)
            if s.proxy:
                if source is not None:
                    c = np.asarray(source(x0), np.float64).reshape(P, 3)
                else:
                    c = single.L + multiple.L
                    if getattr(b, "left_out", None) is not None:
                        c = c + b.left_out
                self._multiple_proxy(b, c, ts_pos, multiple, cstats, stats, memo)
            # baseline, multiple: surface samples + march samples (strata >= 1)
            C = np.tile(w, P)[:, None] * T_s * Lr
            bg = _baseline_surface(C, d, ts_pos, n_f, sig, hit, P, zero_outside=True)
            # march samples of strata >= 1: Σ_k mu_k (σ + 2/t_k) T J per ray
            # (P, N, 3), as σ Σ_k mu T J + Σ_k (2 mu/t) T J (one product),
            # then Σ_n w_n ω_n in the grid frame
            K = tk.shape[1]
            coef = np.stack([mu[:, 1:], 2.0 * mu[:, 1:] / tk[:, 1:]], axis=1)     # (P, 2, K-1)
            Z = np.matmul(coef, TJ[:, 1:].reshape(P, K - 1, -1)).reshape(P, 2, N, 3)
            Z = sig[None, None, :] * Z[:, 0] + Z[:, 1]
            bm = np.matmul(np.swapaxes(Z, 1, 2), self.grid.directions * w[:, None])  # (P, 3, 3)
            bm = np.matmul(R[:, None], bm[..., None])[..., 0]
            multiple.baseline_grad[:] = (bg + bm) * pref[None, :, None]
        stats["clamped"] = cstats.get("clamped", 0)
        return stats

    def _outline_fill(self, b, te_pos, far_v, P, N):
        """The emitters' share the proxy drops (`outline_fill`), as (grad,
        hess) of the single cache before σ_s/4π, world frame. A triangle
        takes the vertex farthest from x0 (the paper's rule), so one across
        an emitter's visible outline takes the background behind it and
        drops the emitter in it: a light a few grid cells wide loses much of
        itself, and its gradient with it (world_fog's lamp: 0.47x a metre
        away at 1,024 directions, docs/cache.md §13). Each emitter vertex of
        such a triangle gets Ω_Δ/3 of it back, in area measure (the vertex
        fixed on the emitter: `_baseline_surface`'s gradient and
        `area_sample_hessian`). Where an occluder hides part of a light its
        rays end on the occluder, whose triangles take the light (farther),
        so nothing is added there: the occlusion change stays the proxy's.
        far_v: (P, M) each triangle's farthest vertex, the proxy's own."""
        sig = self.sigma_t
        tri, om = self.gconst["tri"], self.gconst["omega"]
        E = b.fin_e.reshape(P, N)
        on = E[:, tri[:, 0]] | E[:, tri[:, 1]] | E[:, tri[:, 2]]
        drop = on & ~np.take_along_axis(E, far_v, axis=1)
        share = np.zeros(P * N)
        p, m = np.nonzero(drop)
        for v in range(3):
            share += np.bincount(p * N + tri[m, v], weights=om[m] / 3.0, minlength=P * N)
        share *= b.fin_e
        k = np.flatnonzero(share)
        if not len(k):
            return np.zeros((P, 3, 3)), np.zeros((P, 3, 3, 3))
        C = share[:, None] * b.T_e * b.Le
        g = _baseline_surface(C, b.d, te_pos, b.n_e, sig, share > 0, P)
        h = area_sample_hessian(C[k], b.d[k], b.n_e[k], b.t_e[k], sig, MIN_COS, k // N, P)
        return g, h

    def _multiple_proxy(self, b, c, ts_pos, multiple, cstats, stats, memo):
        """The multiple cache's occlusion-aware ∇ and H (fills `multiple` in
        place): the surfaces' end triangles, the medium's moving-frame term
        and its march cells, with the control variate c (P, 3)."""
        s = self.settings
        P, N = len(b.x0), self.grid.n_dirs
        sig, pref, rg = self.sigma_t, self.sigma_s * INV_4PI, self.gconst["radial"]
        hit, m_end, R = b.hit, b.m_end, b.R
        tk, mu, Tk, live, Jw, keep, pk_, Lr, T_s = (b.tk, b.mu, b.Tk, b.live, b.Jw, b.keep,
                                                     b.pk_, b.Lr, b.T_s)
        layers = [(Lr.reshape(P, N, 3), T_s.reshape(P, N, 3), sig, "T")]
        g_part = None
        shared = False
        if s.medium_mode != "naive":
            # where every ray's medium ends at its surface hit (or both
            # escape: a world medium) the medium's end points are the
            # surface vertices, and the moving-frame term shares their
            # triangles; otherwise (container exits) it gets its own set
            hlayer, hscale = self._h_layer(c, N)
            shared = bool(((m_end == ts_pos) | (~hit & ~np.isfinite(m_end))).all())
            if shared:
                layers.append(hlayer)
        outs, ntri = proxy.end_triangles(rg, ts_pos.reshape(P, N), layers,
                                         (~hit).reshape(P, N), stats=cstats, memo=memo)
        stats["triangles"] += ntri
        _, mg, mh = outs[0]
        mg, mh = pref[None, :, None] * mg, pref[None, :, None, None] * mh
        if s.medium_mode != "naive":
            if shared:
                g_part = outs[1]
            else:
                fin = np.isfinite(m_end).reshape(P, N)
                tm = self._medium_ends(m_end)
                (g_part,), n2 = proxy.end_triangles(rg, tm.reshape(P, N), [hlayer], ~fin,
                                                    stats=cstats)
                stats["triangles"] += n2
            g_part = hscale(g_part)
        # multiple, medium
        gm, hm, ntri = self._medium_derivs(tk, mu, Tk, live, Jw, keep, pk_, b.kept, c,
                                           m_end, cstats, g_part=g_part)
        stats["triangles"] += ntri
        multiple.grad[:], multiple.hess[:] = proxy.to_world(R, mg + gm, mh + hm)

    # ------------------------------------------------------------------ pieces
    def _nee_value(self, x0, rng, stats, which=None):
        """Single scattering at x0 from the non-delta lights (of `which`):
        light sampling, `light_samples` stratified samples per point
        (`nee.single_scattering`)."""
        if not self.medium:
            return np.zeros((len(x0), 3))
        v, rays = nee.single_scattering(self.lights, self.caster, self.geom, x0, rng,
                                        int(self.settings.light_samples), which=which)
        stats["nee_rays"] += rays
        return v

    def _h_layer(self, c, N):
        """The moving-frame term's layer (value c per point, kind "h") and the
        function that turns its sums into c·g. In a grey medium g is the same
        for every channel: it is summed once (a 0/1 value per point) and
        scaled by c."""
        sig = self.sigma_t
        P = len(c)
        if np.all(sig == sig[0]):
            one = np.broadcast_to((c != 0).any(axis=1).astype(np.float64)[:, None, None], (P, N, 1))

            def scale(out):
                v, g, h = out
                return v * c, g * c[:, :, None], h * c[:, :, None, None]
            return (one, None, sig[:1], "h"), scale
        return (np.broadcast_to(c[:, None, :], (P, N, len(sig))), None, sig, "h"), lambda o: o

    def _medium_derivs(self, tk, mu, Tk, live, Jw, keep, p_keep, kept, c, m_end, cstats,
                       g_part=None):
        """∇, H of the medium part of the multiple cache (see the module doc),
        in the points' grid frames. kept: the kept march points (sorted by
        (p, k, n)) as row p K + k, node n, J/p and p there, and their count
        per point. `g_part`: the moving-frame term's (value, grad, hess) when
        the caller computed it on shared triangles."""
        s = self.settings
        mode = s.medium_mode
        P, K, N = live.shape
        tri = self.gconst["tri"]
        om = self.gconst["omega"]
        rg = self.gconst["radial"]
        sig = self.sigma_t
        pref = self.sigma_s * INV_4PI
        grad = np.zeros((P, 3, 3))
        hess = np.zeros((P, 3, 3, 3))
        ntri = 0
        use = live.copy()
        use[:, 0] = False                       # stratum 0: no deviation (near ball)
        # the proxy is linear in the deviation: weighting the points the
        # roulette kept by 1/p keeps it unbiased (dropped points carry none);
        # Jw = J/p at the kept points, 0 elsewhere. Only the live kept points
        # carry one: the deviations are evaluated there (sparse).
        cv = mode != "naive"
        sel = use & keep
        Jf = Jw.reshape(-1, Jw.shape[-1])                                    # (P K N, C)
        pf = p_keep.reshape(-1)

        def deviation(flat, pi):
            """J/p − c/p at march points flat = (p K + k) N + n of point pi
            (the deviation; only meant where live and kept)."""
            Jq = Jf[flat]
            if cv:
                Jq = Jq - (c[:1] if P == 1 else c[pi]) / pf[flat][..., None]
            return Jq
        m2 = m_end.reshape(P, N)
        if cv:
            # uniform part c·g(x): end points of the medium, h-form, moving frame
            if g_part is None:
                fin = np.isfinite(m2)
                hlayer, hscale = self._h_layer(c, N)
                outs, n1 = proxy.end_triangles(rg, self._medium_ends(m2), [hlayer], ~fin,
                                               stats=cstats)
                g_part = hscale(outs[0])
                ntri += n1
            _, g, h = g_part
            grad += pref[None, :, None] * g
            hess += pref[None, :, None, None] * h
        A = pref[None, None, :] * mu[:, :, None] * Tk                       # (P, K, 3)
        # cells at steps k >= 1 with a live vertex: a vertex is live while
        # t_k < its ray's medium end, so (t increasing) a triangle's cells
        # with a live vertex are k in [1, hi), hi = #{k: t_k < max end}.
        # The count is increasing in the end, so a triangle's is the largest
        # of its vertices' (counted per node: half as many as triangles); a
        # NaN end counts nothing and, as in max(), makes the triangle's NaN
        nan = np.isnan(m2)
        cnt = _count_below(tk, m2, "left")                                  # (P, N)
        if nan.any():
            cnt[nan] = K + 1
        t0c, t1c, t2c = rg.tri_cols
        hi = np.maximum(np.maximum(np.take(cnt, t0c, axis=1), np.take(cnt, t1c, axis=1)),
                        np.take(cnt, t2c, axis=1))                          # (P, M)
        if nan.any():
            hi[hi > K] = 0
        n_cells = int(np.maximum(hi - 1, 0).sum())
        if mode == "volume-cv":
            # a cell is a fixed volume element split among its live vertices,
            # unless one of its rays ended well before this step (a depth
            # jump: an occluder's silhouette; some vertex's end < t_(k-1),
            # i.e. k > #{j: t_j <= min end}), where the patch form carries
            # the parallax of the medium revealed behind it
            cnt = _count_below(tk, m2, "right")                             # NaN: 0
            lo = 1 + np.minimum(np.minimum(np.take(cnt, t0c, axis=1), np.take(cnt, t1c, axis=1)),
                                np.take(cnt, t2c, axis=1))                  # 1 + #{k: t_k <= min}
            pj, kj, mj = _cell_ranges(np.maximum(lo, 1), hi, K)
            # every kept point (sorted by (p, k, n)), its share zero unless
            # it is live (no compaction: cheaper than the gathers)
            rq, nq, dq, pq, per = kept
            fq = rq * N + nq
            share = proxy.node_shares_at(fq, nq, pj * K + kj, mj, om, tri,
                                         self.gconst["share"], P * K, N)
            share *= use.reshape(-1)[fq]
            # share · (J/p − c/p), channel rows (C, Q)
            e = np.empty((dq.shape[1], len(fq)))
            for ch in range(dq.shape[1]):
                d_ch = dq[:, ch]
                if cv:   # c of each point's run of march points
                    d_ch = d_ch - (c[0, ch] if P == 1 else np.repeat(c[:, ch], per)) / pq
                np.multiply(share, d_ch, out=e[ch])
            _, g, h = proxy.march_interior(tk, self.gconst["moments"], A, e, fq, sig)
            grad += g
            hess += h
            ntri += n_cells - len(pj)
        else:
            pj, kj, mj = _cell_ranges(np.ones(hi.shape, np.int64), hi, K)
        if len(pj):
            pk, kk = pj, kj
            tv = tri[mj]                                                    # (Q, 3)
            fv = ((pk * K + kk) * N)[:, None] + tv                          # (Q, 3)
            lv = use.reshape(-1)[fv]                                        # (Q, 3)
            # the cell's vertices: live ones at t_k, the others at their end,
            # no nearer than the near ball (the module doc's near floor)
            dist = np.where(lv, tk[pk, kk][:, None],
                            np.maximum(m2[pk[:, None], tv], self.near_radius()))
            # the cell's source: mean over its live vertices; G at the
            # first live vertex (all live vertices lie at t_k). Slot by slot:
            # NumPy's reductions over a 3-long axis are slow
            self_ = sel.reshape(-1)
            jsum = None
            for v in range(3):
                fvv = fv[:, v]
                dvv = np.where(self_[fvv][:, None], deviation(fvv, pk), 0.0)      # (Q, 3)
                jsum = dvv if jsum is None else jsum + dvv
            jbar = jsum / (lv[:, 0].astype(np.int64) + lv[:, 1] + lv[:, 2])[:, None]
            first = np.where(lv[:, 0], 0, np.where(lv[:, 1], 1, 2))
            val = A[pk, kk] * jbar / np.maximum(Tk[pk, kk], 1e-300)         # σ_s/4π mu (J-c)
            (_, g, h), = proxy.cell_sums(rg, P, pk, mj, dist, first,
                                         [(val, Tk[pk, kk], sig, "T")], stats=cstats)
            grad += g
            hess += h
            ntri += len(pk)
        return grad, hess, ntri


def _count_below(t, v, side):
    """#{k: t[p, k] < v[p, m]} ("left") or <= ("right") for the march steps
    t (P, K) and v (P, M), int64. A NaN counts nothing. One comparison per
    step added into a small-integer counter: 4x faster than np.searchsorted
    with unsorted keys (K is a few dozen at most)."""
    cmp = np.less if side == "left" else np.less_equal
    out = np.zeros(v.shape, np.uint8 if t.shape[1] < 256 else np.int64)
    for k in range(t.shape[1]):
        out += cmp(t[:, k:k + 1], v)
    return out.astype(np.int64)


def _cell_ranges(lo, hi, K):
    """The cells (p, k, m), sorted by (p, k, m), of triangles whose cells run
    over steps k in [lo, hi) (lo, hi (P, M)): the np.nonzero of the (P, K, M)
    mask without building it."""
    n = np.maximum(hi - lo, 0)
    pm = np.flatnonzero(n)
    cnt = n.reshape(-1)[pm]
    if not len(pm):
        e = np.zeros(0, np.int64)
        return e, e, e
    start = np.repeat(lo.reshape(-1)[pm] - np.cumsum(cnt) + cnt, cnt)
    k = start + np.arange(int(cnt.sum()))
    pmr = np.repeat(pm, cnt)
    M = lo.shape[1]
    p, m = pmr // M, pmr % M
    order = np.argsort((p * K + k) * M + m, kind="stable")
    return p[order], k[order], m[order]


def _baseline_surface(C, d, t, n, sigma, valid, P, zero_outside=False):
    """Jarosz 2008 gradient of samples ending on a surface or emitter at
    distance t along d (normal n, any side), vertex fixed, visibility
    ignored: C [(σ + 2/r) ω + (n_f + cosθ ω)/(r cosθ)] (area measure, n_f
    facing x), summed over each point's samples. C (P*N, 3) the samples'
    contributions (channel), rows grouped by point. Returns (P, 3, 3):
    σ Σ C ω + Σ C q with the channel-free q = 2ω/r + (n_f + cosθ ω)/(r cosθ),
    one batched product. zero_outside: C is already 0 where not valid (the
    surfaces' reflected radiance), so it needs no masking."""
    nv = int(np.count_nonzero(valid))
    sparse = nv < len(valid) // 4        # few samples (e.g. the single cache's emitters)
    if sparse:
        v = np.nonzero(valid)[0]
        if not nv:
            return np.zeros((P, C.shape[1], 3))
        C, d, t, n = C[v], d[v], t[v], n[v]
    cosn = dot(n, d)
    sgn = np.where(cosn < 0, 1.0, -1.0)                 # n_f = sgn n faces x
    cos = np.maximum(np.abs(cosn), MIN_COS)
    r = t if sparse else np.where(valid, t, 1.0)
    inv = 1.0 / (r * cos)
    two_r = 2.0 / r
    geo = np.empty((6, len(d)))                          # component rows
    for i in range(3):
        geo[i] = d[:, i]
        geo[3 + i] = two_r * d[:, i] + (sgn * n[:, i] + cos * d[:, i]) * inv
    if sparse:   # per-sample products, summed per point (v is sorted)
        X = (C[:, :, None] * geo.T[:, None, :]).reshape(nv, -1)
        pt = v // (len(valid) // P)
        R = np.zeros((P, X.shape[1]))
        st = np.flatnonzero(np.r_[True, pt[1:] != pt[:-1]])
        R[pt[st]] = np.add.reduceat(X, st, axis=0)
        R = R.reshape(P, -1, 6)
    else:
        Cv = (C if zero_outside else np.where(valid[:, None], C, 0.0)).reshape(P, -1, C.shape[1])
        R = np.matmul(np.swapaxes(Cv, 1, 2), geo.reshape(6, P, -1).transpose(1, 2, 0))
    return sigma[None, :, None] * R[:, :, :3] + R[:, :, 3:]


def estimate_records(scene, points, settings=None, seed=0, source=None):
    """One-shot helper: RecordEstimator(scene, settings).estimate(points)."""
    return RecordEstimator(scene, settings).estimate(points, seed=seed, source=source)
