"""The cached renderer (issue 4): `cache1`, `cache2-iso`, `cache2-aniso`.

`render_cached(scene, settings, progress=None, cancel=None, preview=None) -> RenderResult`
`place_records(scene, settings, progress=None, cancel=None) -> RenderResult`
(phase 1 only: `records` and `stats`, no layers)
`preview` (core/render.py) is called during phase 2 only, between its passes:
placement has no image to show.

What is cached and what is path traced. A camera ray (jittered in its pixel,
box filter, as the path tracer's) is split at a distance t_tail:
- on [0, t_tail] the medium's in-scattered radiance is taken from the two
  caches: the ray is marched with stratified, jittered steps of in-medium
  length `march_step` (one uniform point per step; the last step is the
  remainder), and each point adds T(s) Δ (L_single(x) + L_multiple(x)) with
  T = exp(-σ_t s), s the in-medium length from the camera, Δ the step's
  length, L the caches' interpolated in-scattered radiance (σ_s/4π ∫ L_i,
  the estimator's L). This replaces exactly the path tracer's contributions
  whose first vertex is a medium scatter on [0, t_tail]: light from an
  emitter straight to that scatter ("VolumeSingle") and everything after
  ("VolumeMultiple"), except the single scattering of point and spot
  lights (and, by default, sun lights), which is not cached but estimated
  along the same part of the ray by distance samples per ray and light
  (`_DirectLights`: it is singular at a point light, 1/d², a spot cone's
  edge cuts it, a sun's shadows cut its shafts), and the
  single scattering at points closer than `near_light` to an area or
  sphere light's surface, where no single record may reach
  (`placement.near_lights`): those take NEAR_LIGHT_SAMPLES light samples
  each (`nee.single_scattering`) instead of the single cache;
- from t_tail on, the path tracer itself (`path_tracer._Tracer.trace`)
  traces the rest of the camera path from the point o + t_tail d, with its
  throughput multiplied by T(0, t_tail): a surface hit by the camera ray
  (emission seen, next-event estimation, further bounces with medium
  scattering and everything, Cycles' bounce counting from the first vertex),
  and the medium beyond t_tail if there is any. t_tail is a little before
  the surface (at its hit distance minus a few ray offsets, more for grazing
  rays), so the tracer starts in front of it; with a medium filling the
  world, t_tail is at most where the ray leaves the scene's bounding sphere
  (records are only placed near the scene; the far fog is path traced);
- a camera ray that leaves the scene without a hit (no medium beyond the
  cached part) sees the World background, attenuated by T.
The fog the tracer's rays cross after t_tail (surfaces' bounce rays above
all) takes its multiple scattering from the multiple cache where the cache
covers it (`cache_bounces`, on; `_Tracer._cached_multiple`): each such
segment adds ∫ T c L_multiple ds at one free-flight point, and a scatter at
a covered point keeps only its single scattering (its path's scattering
ends there), so uncovered fog stays path traced. With `surface_paths` K > 1
each camera sample's tail is K tails, each from a camera ray of its own
through the pixel (positions and first vertices stratified together over
the pixel's m K), averaged: the pixel is ∫ (march + tail) over its area,
two integrals that need not share their positions, so the surfaces, their
edges and shadows get K times the samples of the march, whose lookups and
lamp samples cost more per sample. Light objects stay invisible to camera
rays, as in the path tracer.

Batches (camera rays of one pass, in runs of pixels) are independent, each
with generators seeded by (seed, pass, batch) and its own fork of the
tracer, and run on the session's threads; they are splatted in plan order,
so the image does not depend on the thread count (`core/batches.py`).

single_scattering: which lights' single scattering `_DirectLights` samples
along [0, t_tail] instead of the single cache. "auto" (the default): point,
spot and sun lights (the paper's cache is for finite lights; a sun's sharp
shafts defeat it, docs/cache.md §15), the rest cached; a scene lit by suns
alone places no single records. "cache" (the paper): all but point and
spot lights cached. "direct" (an option): no single-scattering cache;
`_DirectLights` estimates the single scattering of every light, `direct_samples`
distance samples per ray and light (equiangular toward lights with a
position, uniform in-medium length for the sun and the World), and only the
multiple cache is placed and looked up. Per volume layer the single cache
was what lost to Cycles at equal time (docs/cache.md §7.6): next-event
estimation along the camera ray has no interpolation error, and skipping
the single records (90% of statues' records) removes most of placement.

Placement (`core/placement.py`) is driven by exactly the march points of the
render: a first phase generates every batch of camera rays of the render
(seeded by (seed, pass, batch)) and places records until all their march
points are covered (the multiple cache's: those that look it up, below);
the second phase regenerates the same rays and looks
the caches up. The cache is therefore complete before the first lookup, so
a render that loads the cache it saved (and so places nothing) gives the
same image bit for bit. The cache index is rebuilt once from the final
records before rendering, so both runs also sum the same records in the
same order.

Layers: "Surface", "VolumeSingle", "VolumeMultiple" as the path tracer
(path-traced contributions keep the tracer's own layer), "Combined", and
"Coverage": per pixel, the mean over its lookups of the single (R) and
multiple (G) caches' interpolation weight sums, and (B) the fraction of
its lookups that found no record (0 after a complete placement). The
multiple cache is looked up at every k_m-th point of a ray's march, k_m =
MULTIPLE_EVERY // march stride (weight k_m, from a start the pixel's samples
take in turn): it varies slowly, and its lookups cost more (its larger
regions overlap more). Placement offers it those points only.

Stats: record counts per cache (loaded, new, total), placing vs rendering
time, cache queries (render lookups and placement coverage queries),
estimator calls and rays, march points.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..batches import ordered
from ..errors import SceneError
from ..film import Film, PathAccumulator, PreviewThrottle
from ..interpolation import RadianceCache
from ..nee import single_scattering
from ..placement import CACHES, Placer, near_lights, resolve_params
from ..render import RenderResult
from ..sampling import PixelStrata, dot, pixel_offsets, rows
from ..silhouettes import pixel_boxes
from .path_tracer import PASS_SPP, PROGRESS_EVERY, _geometry, _Tracer

STEPS_PER_DIAGONAL = 64    # default march step: diag / 64 ...
STEP_OPTICAL = 0.25        # ... and at most 0.25 mean free paths
MAX_POINTS_PER_BATCH = 1 << 20
MULTIPLE_EVERY = 4         # the multiple cache is looked up at every 4th march step
MAX_SWEEPS = 4             # placement passes over the render's rays (see phase 1)
RENDER_MIN_ENTRIES = 1 << 18  # render caches' index: finer cells, fewer candidates per pair (docs/cache.md §4)
RENDER_LOOKUP_CHUNK = 1 << 14  # render lookups' points per chunk, index queries' too (docs/cache.md §4)
TAIL_OFFSETS = 8.0         # t_tail = t_hit - 8 ray offsets / max(|cos|, MIN_TAIL_COS)
MIN_TAIL_COS = 0.05
NEAR_LIGHT_SAMPLES = 2     # light samples per march point next to a light (placement.near_lights)
THIN_Q = 0.05              # tracer segments with 1 - e^-τ below this: roulette (_Tracer._thin_roulette)


def default_march_step(scene):
    """diag / 64, and at most a quarter of the densest channel's mean free path.

    diag / 64 rather than / 128: at statues 100x75, 16 spp, the Combined
    error against Cycles per second was best at / 32 and / 64 (error^2 x time
    4.4e-3 and 5.6e-3 against 1.1e-2 at / 128 and 8.1e-3 at / 16); / 64 keeps
    the march noise of shaft edges below the surfaces' path-tracing noise."""
    lo, hi = scene.bounds()
    diag = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
    step = diag / STEPS_PER_DIAGONAL if diag > 0 else 1.0
    m = scene.medium
    if m is not None and m.sigma_t.max() > 0:
        step = min(step, STEP_OPTICAL / float(m.sigma_t.max()))
    return step


def march_stride(settings):
    """The camera rays' march stride k (settings.march_stride; 0/None: 1).

    With k > 1 a camera sample looks the caches up at every k-th step of its
    march only (weight k), from a class that consecutive samples of a pixel
    take in turn: a pixel's samples together still visit every step, at 1/k
    of the lookups, which are most of the rendering and placing time. It
    trades stratification along each ray for time: with one cache,
    statues 100x75 at 16 spp, volume RMSE 1.13e-2 / 1.23e-2 / 1.42e-2 at
    k = 1 / 2 / 4 for 1 / 0.5 / 0.3 of the rendering time."""
    k = settings.march_stride
    return int(k) if k else 1


def _add_to(values, idx, add):
    """values[:, idx] += add for values (layers, N, 3), idx possibly repeated."""
    if len(idx) < 2 or (np.diff(idx) > 0).all():
        values[:, idx] += add
        return
    n = values.shape[1]
    for li in range(values.shape[0]):
        for c in range(3):
            values[li, :, c] += np.bincount(idx, weights=add[li, :, c], minlength=n)


class _BatchResult:
    """What one rendered batch hands back to be splatted in plan order."""

    __slots__ = ("pixel", "acc", "span", "cov_sum", "cov_cnt", "lookups", "uncovered",
                 "direct_rays", "rays", "shadow_rays", "bounce_lookups", "tail_rays",
                 "near_light_points", "near_light_rays")


class MarchBatch:
    """One batch of camera rays and their march points (all arrays)."""

    __slots__ = ("pixel", "sample", "o", "d", "tmax", "t_tail", "traced", "escaped", "T_tail",
                 "ray", "q", "x", "w", "starts", "ends", "Lm")


class _Marcher:
    """Camera rays of the render and their march points, regenerated
    identically for placement and rendering from (seed, pass, batch)."""

    def __init__(self, scene, settings, caster, geom, W, H, step, stride=1):
        self.scene, self.caster, self.geom = scene, caster, geom
        self.W, self.H = W, H
        self.seed = int(settings.seed)
        self.step = float(step)
        self.sigma_t = np.asarray(geom.sigma_t, np.float64)
        self.medium = geom.present and self.sigma_t.max() > 0
        lo, hi = scene.bounds()
        self.centre = 0.5 * (np.asarray(lo, float) + np.asarray(hi, float))
        self.radius = 0.5 * float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
        self.world = geom.kind == "world"
        self.stride = int(stride)

    def stride_class(self, pass_i, pixel, sample, k=None):
        """The step class (0 .. stride-1) of each camera sample: consecutive
        samples of a pixel take consecutive classes (a pass of m samples,
        m a multiple of the stride, visits every step of the march equally
        often), from a start hashed from (seed, pass, pixel) that makes each
        sample's class uniform, so the march stays unbiased for any m."""
        h = (np.asarray(pixel, np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             ^ np.uint64((self.seed * 0x85EBCA77 + pass_i * 0xC2B2AE3D + 0x27D4EB2F) & (2**64 - 1)))
        h ^= h >> np.uint64(29)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(32)
        k = self.stride if k is None else int(k)
        start = (h % np.uint64(k)).astype(np.int64)
        return (start + np.asarray(sample, np.int64)) % k

    def every(self, mb, pass_i, k):
        """A mask of about 1/k of the batch's march points: every k-th point
        of each ray from a start that consecutive samples of a pixel take in
        turn (as the stride's classes, from another hash), so each point is
        chosen with probability 1/k (weight k keeps the march unbiased)."""
        if k <= 1:
            return np.ones(len(mb.ray), bool)
        start = self.stride_class(pass_i + 0x5EED, mb.pixel, mb.sample, k)
        return (mb.q + start[mb.ray]) % k == 0

    def _sphere_exit(self, o, d):
        oc = o - self.centre
        b = dot(d, oc)
        c = (oc * oc).sum(axis=1) - (self.radius * 1.0001) ** 2
        disc = b * b - c
        t = -b + np.sqrt(np.maximum(disc, 0.0))
        return np.where(disc >= 0, np.maximum(t, 0.0), 0.0)

    def camera(self, rng, pixel, index, m):
        """Camera rays of pixels `pixel` at sample `index` of a pass of m per
        pixel (stratified jittered offsets): (o, d, tmax)."""
        W, H = self.W, self.H
        sub = pixel_offsets(rng, index, m)
        u = ((pixel % W) + sub[:, 0]) / W
        v = ((pixel // W) + sub[:, 1]) / H
        o, d, tmax = self.scene.camera.rays(u, v)
        return o, d, np.asarray(tmax, np.float64).copy()

    def tails(self, o, d, tmax):
        """Where each ray's cached part ends and the tracer takes over:
        (t_tail, traced: a surface or the far fog follows, escaped)."""
        hits = self.caster.intersect(o, d, tmax)
        hit = hits.hit
        t_tail = tmax.copy()
        if hit.any():
            k = np.nonzero(hit)[0]
            ph = o[k] + d[k] * hits.t[k, None]
            cos = np.abs(dot(hits.normal[k], d[k]))
            back = TAIL_OFFSETS * self.caster.offset(ph) / np.maximum(cos, MIN_TAIL_COS)
            t_tail[k] = np.maximum(hits.t[k] - back, 0.0)
        cut = np.zeros(len(o), bool)
        if self.world and self.medium:
            te = self._sphere_exit(o, d)
            cut = te < t_tail
            t_tail = np.minimum(t_tail, te)
        traced = hit | cut
        return t_tail, traced, ~traced

    def transmittance(self, o, d, t):
        """T(0, t) of each ray (N, 3), and its in-medium intervals and length."""
        if not self.medium:
            return np.ones((len(o), 3)), None, None, None
        starts, ends = self.geom.intervals(o, d, t)
        with np.errstate(invalid="ignore"):
            Lm = np.where(np.isfinite(starts), ends - starts, 0.0).sum(axis=1)
        return np.exp(-self.sigma_t[None, :] * Lm[:, None]), starts, ends, Lm

    def batch(self, pass_i, b_i, start, stop, m):
        mb = MarchBatch()
        rng = np.random.default_rng([self.seed & 0xFFFFFFFF, pass_i, b_i, 0x3A7C4])
        j = np.arange(start, stop)
        pixel = j // m
        o, d, tmax = self.camera(rng, pixel, j % m, m)
        n = len(j)
        t_tail, traced, escaped = self.tails(o, d, tmax)
        mb.pixel, mb.sample, mb.o, mb.d, mb.tmax, mb.t_tail = pixel, j % m, o, d, tmax, t_tail
        mb.traced, mb.escaped = traced, escaped
        mb.T_tail, mb.starts, mb.ends, mb.Lm = self.transmittance(o, d, t_tail)
        if not self.medium:
            mb.ray = mb.q = np.zeros(0, np.int64)
            mb.x = np.zeros((0, 3))
            mb.w = np.zeros((0, 3))
            return mb
        starts, ends, Lm = mb.starts, mb.ends, mb.Lm   # Lm: in-medium length of [0, t_tail]
        # stratified jittered steps over the in-medium length [0, Lm]; with a
        # stride k a ray takes every k-th step from its class c (weight k)
        ns = np.ceil(Lm / self.step).astype(np.int64)
        ns[Lm <= 0] = 0
        k = self.stride
        if k > 1:
            c = self.stride_class(pass_i, pixel, mb.sample)
            cnt = np.where(ns > c, (ns - c + k - 1) // k, 0)
        else:
            c, cnt = np.zeros(n, np.int64), ns
        ray = np.repeat(np.arange(n), cnt)
        first = np.cumsum(cnt) - cnt
        q = np.arange(len(ray)) - np.repeat(first, cnt)
        a = (c[ray] + q * k) * self.step
        b = np.minimum(a + self.step, Lm[ray])
        s = a + rng.random(len(ray)) * (b - a)
        t, found = self.geom.locate(rows(starts, ray), rows(ends, ray), s)
        keep = found & (b > a)
        wlen = b - a
        if not keep.all():
            ray, q, s, t, wlen = ray[keep], q[keep], s[keep], t[keep], wlen[keep]
        if k > 1:
            wlen *= k
        mb.ray, mb.q = ray, q
        # `rows` (take): row gathers by index are several times faster than o[ray]
        mb.x = rows(o, ray)
        mb.x += rows(d, ray) * t[:, None]
        sig = self.sigma_t
        if np.all(sig == sig[0]):    # grey medium: one exponential per point
            mb.w = np.repeat((wlen * np.exp(-sig[0] * s))[:, None], 3, axis=1)
        else:
            mb.w = wlen[:, None] * np.exp(-sig[None, :] * s[:, None])
        return mb


class _DirectLights:
    """Single scattering of the lights the single cache does not hold,
    computed along the cached part of the camera rays (not cached): point
    and spot lights always; sun lights too with single_scattering "auto"
    (the default); every light with "direct". Per ray and light, `samples`
    distance samples on the ray's in-medium intervals of [0, t_tail]
    (equiangular toward a light with a position, Kulla & Fajardo 2012;
    uniform in-medium length for the sun and the World), a shadow ray, the
    medium's transmittance both ways; a pixel's samples are stratified
    together in the distance and on the lamp (`add`).
    Why these lights: a point or spot light's in-scattering is singular at
    the light (1/d²) and cut by the spot cone's edge, and a sun's is cut by
    the sharp shadows of its shafts, which the proxy cannot see (a 1.5° sun
    is under one grid cell: no derivatives, docs/cache.md §7 item 2); the
    paper's cache is for finite lights. No finite set of records with
    first-order extrapolation represents them, while this estimator has
    bounded variance (patio: docs/cache.md §15).
    `idx` (LightSet indices) is what the records' single cache leaves out
    (`EstimatorSettings.single_skip`)."""

    def __init__(self, lights, caster, geom, mode="auto", samples=1):
        from ..lights import PointSampler, SunSampler
        self.lights = lights
        self.caster, self.geom = caster, geom
        every = mode == "direct"
        suns = mode in ("auto", "direct")
        self.idx = [i for i, l in enumerate(lights.lights)
                    if every or isinstance(l, PointSampler)
                    or (suns and isinstance(l, SunSampler))]
        # one sample per ray for point lights alone (the paper's mode), as
        # before; a sun's shafts along a ray take `samples`
        many = every or any(isinstance(lights.lights[i], SunSampler) for i in self.idx)
        self.samples = max(1, int(samples)) if many else 1
        # LightSet indices of the lights the single cache holds
        self.cached = [i for i in range(len(lights.lights)) if i not in self.idx]
        self.sigma_s = np.asarray(geom.sigma_s, np.float64)
        self.sigma_t = np.asarray(geom.sigma_t, np.float64)

    def __bool__(self):
        return bool(self.idx) and self.geom.present

    def names(self):
        return [getattr(self.lights.lights[i], "name", type(self.lights.lights[i]).__name__)
                for i in self.idx]

    def add(self, mb, rng, out, m=1, seed=0, pass_i=0):
        """Add the estimate per ray to out (N, 3). The S samples of the m
        camera samples of a pixel in pass pass_i are stratified together:
        m * S strata in the distance along the ray and on the lamp
        (`PixelStrata`; Latin hypercube, each sample still uniform)."""
        from ..sampling import PixelStrata
        S = self.samples
        base = (PixelStrata(mb.pixel, mb.sample * S, m * S, seed, pass_i ^ 0xD12EC7)
                if m * S > 1 else None)
        rays = 0
        for s in range(S):
            st = None if base is None else base.resampled(mb.sample * S + s)
            rays += self._add(mb, rng, out, 1.0 / S, st)
        return rays

    def _add(self, mb, rng, out, scale, strata=None):
        from ..sampling import INV_4PI, equiangular_invert, equiangular_setup
        from .path_tracer import _length_upto
        if mb.starts is None:
            return 0
        n = len(mb.o)
        every = np.arange(n)
        rays = 0
        for i in self.idx:
            light = self.lights.lights[i]
            u_t = rng.random(n) if strata is None else strata.u1(rng, every, 2 * i)
            if self.lights.equiangular[i]:   # toward the light's centre
                c = np.broadcast_to(light.c, (n, 3))
                setup = equiangular_setup(mb.o, mb.d, c, mb.starts, mb.ends)
                t, p_eq = equiangular_invert(u_t, setup)
                ok = (setup[4] > 0) & (p_eq > 0) & np.isfinite(t)
            else:                            # distant lights: uniform in-medium length
                Lm = mb.Lm
                t, found = self.geom.locate(mb.starts, mb.ends, u_t * Lm)
                with np.errstate(divide="ignore"):
                    p_eq = np.where(Lm > 0, 1.0 / Lm, 0.0)
                ok = found & (Lm > 0) & np.isfinite(t)
            m = np.nonzero(ok)[0]
            if not len(m):
                continue
            x = mb.o[m] + mb.d[m] * t[m, None]
            if light.delta:
                u = np.zeros((len(m), 2))
            else:
                u = rng.random((len(m), 2)) if strata is None else strata.u2(rng, m, 2 * i + 1)
            wi, dist, L, pdf, _, _, _ = self.lights.sample(x, np.zeros_like(x), None, u,
                                                           k=np.full(len(m), i))
            sel = self.lights.select[i]
            good = (pdf > 0) & (L.max(axis=1) > 0)
            m, x, wi, dist, L, pdf = (a[good] for a in (m, x, wi, dist, L, pdf))
            if not len(m):
                continue
            s_in = _length_upto(mb.starts[m], mb.ends[m], t[m])
            val = (self.sigma_s[None, :] * INV_4PI * L * (scale * sel / pdf)[:, None]
                   * np.exp(-self.sigma_t[None, :] * s_in[:, None]) / p_eq[m][:, None])
            vis = ~self.caster.occluded(x, wi, dist)
            rays += len(m)
            if vis.any():
                v = np.nonzero(vis)[0]
                val[v] *= self.geom.transmittance(x[v], wi[v], dist[v])
            val[~vis] = 0.0
            np.add.at(out, m, val)
        return rays


class _Shrunk:
    """The regions, before shrinking, of the records the neighbour check
    shrank since this object was made (radii only ever shrink, so the first
    radii seen bound every later region of a record), as the pixel boxes of
    their silhouettes (`silhouettes.pixel_boxes`): a camera ray whose pixel
    no box holds cannot reach one."""

    def __init__(self, placer, camera, size):
        """size: (W, H) of the render."""
        self.placer = placer
        self.camera, self.size = camera, size
        self.radii = {k: placer.rec[k].radii.copy() for k in CACHES}
        self.seen = {k: np.zeros(len(placer.rec[k]), bool) for k in CACHES}
        self.n_shrunk = placer.stats.shrunk_old
        # per cache: pixel boxes of the regions, one array per update, and
        # (boxes it was painted from, mask)
        self.boxes = {k: [] for k in CACHES}
        self._mask = {k: (0, None) for k in CACHES}

    def update(self):
        """After each placement call: note the records that shrank and the
        radii of the new ones (a record made and shrunk within one call
        mattered only to that call's points, which the call covers)."""
        changed = self.placer.stats.shrunk_old != self.n_shrunk
        self.n_shrunk = self.placer.stats.shrunk_old
        for k in CACHES:
            rec, r0 = self.placer.rec[k], self.radii[k]
            n = len(r0)
            if changed:
                new = np.nonzero(~self.seen[k] & (rec.radii[:n] < r0).any(axis=1))[0]
                if len(new):
                    self.seen[k][new] = True
                    self.boxes[k].append(pixel_boxes(self.camera, *self.size,
                                                     rec.position[new], rec.axes[new], r0[new]))
            if len(rec) > n:
                self.radii[k] = np.concatenate([r0, rec.radii[n:]])
                self.seen[k] = np.concatenate([self.seen[k], np.zeros(len(rec) - n, bool)])

    def pixel_mask(self, cache=None):
        """(W H,) bool: the pixels some region's box holds (of `cache`, or of
        either). Safe to call while another thread updates."""
        if cache is None:
            return self.pixel_mask(CACHES[0]) | self.pixel_mask(CACHES[1])
        boxes = list(self.boxes[cache])
        n, mask = self._mask[cache]
        if mask is None or n != len(boxes):
            W, H = self.size
            b = np.concatenate(boxes) if boxes else np.zeros((0, 4), np.int64)
            b = b[(b[:, 0] <= b[:, 1]) & (b[:, 2] <= b[:, 3])]
            # paint the boxes with a 2-D difference array
            acc = np.zeros((H + 1, W + 1), np.int64)
            np.add.at(acc, (b[:, 2], b[:, 0]), 1)
            np.add.at(acc, (b[:, 2], b[:, 1] + 1), -1)
            np.add.at(acc, (b[:, 3] + 1, b[:, 0]), -1)
            np.add.at(acc, (b[:, 3] + 1, b[:, 1] + 1), 1)
            mask = (acc.cumsum(axis=0).cumsum(axis=1)[:H, :W] > 0).ravel()
            self._mask[cache] = (len(boxes), mask)
        return mask


def _plan(settings, W, H, points_per_ray):
    """The render's passes and batches: [(pass_i, m, b_i, start, stop)]."""
    n_pix = W * H
    batch = max(1, min(int(settings.batch_pixels),
                       MAX_POINTS_PER_BATCH // max(1, int(points_per_ray))))
    out = []
    done, pass_i = 0, 0
    while done < settings.spp:
        m = min(PASS_SPP, settings.spp - done)
        total = n_pix * m
        for b_i, start in enumerate(range(0, total, batch)):
            out.append((pass_i, m, b_i, start, min(start + batch, total)))
        done += m
        pass_i += 1
    return out


def _ignored_options(s, params, cache_single=True):
    """Warnings for options given (settings s, resolved params) that the
    chosen method does not use: a user who asks for them should know they
    did nothing. cache_single: whether a single-scattering cache is placed."""
    out = []
    if s.outline_fill and s.method == "cache1":
        out.append("outline fill acts on the occlusion-aware proxy of cache2-iso and "
                   "cache2-aniso; cache1 has none, so it was ignored")
    if not cache_single:
        given = [name for name, on in (("near light", bool(s.near_light)),  # None (auto): no ask
                                       ("light clip", s.light_clip != 1.0),
                                       ("outline fill", s.outline_fill)) if on]
        if given:
            one = len(given) == 1
            why = ("with direct single scattering there is none" if s.single_scattering == "direct"
                   else "this scene's lights are all sampled along the camera rays (sun, point "
                        "and spot lights), so there is none")
            out.append(f"{' and '.join(given)} {'acts' if one else 'act'} on the "
                       f"single-scattering cache; {why}, so {'it was' if one else 'they were'} "
                       "ignored")
    return out


class _Session:
    """What both phases share: geometry, caches, the render's rays."""

    def __init__(self, scene, settings, progress):
        self.t_start = time.perf_counter()
        if settings.time_budget is not None:
            raise SceneError(f"method '{settings.method}' renders a fixed number of samples per "
                             "pixel (the cache is placed for exactly the render's rays): set "
                             "Samples (--spp) instead of a Time Limit (--time-budget), which "
                             "only Path Tracing takes")
        self.scene, self.settings, self.progress = scene, settings, progress
        self.W = W = max(1, int(round(scene.width * settings.resolution_scale)))
        self.H = H = max(1, int(round(scene.height * settings.resolution_scale)))
        self._last = 0.0
        self.warnings = list(scene.warnings)
        self.caster, self.geom = _geometry(scene, settings.threads)
        self.pool = (ThreadPoolExecutor(settings.n_threads, thread_name_prefix="volcache-cache")
                     if settings.n_threads > 1 else None)
        try:
            self._setup()
        except BaseException:
            self.close()
            raise

    def _setup(self):
        scene, settings, caster, geom = self.scene, self.settings, self.caster, self.geom
        self.params = resolve_params(scene, settings, self.W, self.H)
        loaded = None
        if settings.load_records:
            from ..records import load_cache
            loaded, meta = load_cache(settings.load_records)
            if meta.get("method") not in (None, settings.method):
                self.warnings.append(
                    f"the loaded cache '{settings.load_records}' was built with method "
                    f"'{meta.get('method')}', not '{settings.method}': its records keep their "
                    "regions; new records use this method's")
        step = float(settings.march_step) if settings.march_step else default_march_step(scene)
        if not step > 0:
            raise SceneError(f"the march step must be > 0, got {step:g}")
        self.step = step
        self.stride = march_stride(settings)
        self.marcher = _Marcher(scene, settings, caster, geom, self.W, self.H, step, self.stride)
        lo, hi = scene.bounds()
        diag = float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))
        self.plan = _plan(settings, self.W, self.H, np.ceil(diag / step / self.stride) + 1)
        self.tracer = _Tracer(scene, settings, caster, geom)
        self.direct = _DirectLights(self.tracer.lights, caster, geom,
                                    mode=settings.single_scattering,
                                    samples=settings.direct_samples)
        # no light left for the single cache (a sun alone, with "auto"): no
        # single records at all, as with "direct" (a scene without lights
        # keeps its cache: a loaded one may hold light)
        self.cache_single = (settings.single_scattering != "direct"
                             and (bool(self.direct.cached) or not self.direct.idx))
        if loaded is not None and self.cache_single and len(loaded.get("single", ())):
            self._check_loaded_lights(settings.load_records, meta)
        self.warnings += _ignored_options(settings, self.params, self.cache_single)
        self.placer = Placer(scene, self.params, caster, geom, seed=settings.seed, loaded=loaded,
                             single_skip=self.direct.idx, pool=self.pool,
                             cache_single=self.cache_single)
        self.t_place = self.t_render = 0.0
        self.sweeps = self.n_points = self.skipped = 0

    def _check_loaded_lights(self, path, meta):
        """A loaded single cache holds the lights it was built with: if this
        render samples others along its camera rays, its records would count
        a light twice or not at all, so refuse it with what to change."""
        saved = meta.get("lights_sampled_along_rays")
        mode = meta.get("single_scattering")
        if saved is None:    # files from before docs/cache.md §15: the paper's mode
            mode = "cache"
            saved = _DirectLights(self.tracer.lights, self.caster, self.geom, mode=mode).names()
        now = self.direct.names()
        if sorted(map(str, saved)) != sorted(map(str, now)):
            def say(names):
                return ", ".join(f"'{n}'" for n in names) if names else "no light"
            raise SceneError(
                f"the cache file '{path}' was built with {say(saved)} sampled along the camera "
                f"rays (Single Scattering '{mode or 'unknown'}') and its single-scattering "
                f"records hold the other lights; this render samples {say(now)} "
                f"('{self.settings.single_scattering}'), so they would count a light twice or "
                f"not at all. Render with Single Scattering '{mode or 'as it was built'}' "
                "(--single-scattering), or build the cache again")

    def cache_meta(self):
        """What a saved cache file records of the settings that made it."""
        s = self.settings
        return {"method": s.method, "seed": s.seed, "eps_single": s.eps_single,
                "eps_multiple": s.eps_multiple, "directions": s.directions,
                "single_scattering": s.single_scattering, "multiple_gradient": s.multiple_gradient,
                "lights_sampled_along_rays": self.direct.names()}

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True)
        placer = getattr(self, "placer", None)
        if placer is not None:        # the estimators' own threads (the caster is ours)
            placer.est_full.close_threads()
            placer.est_single.close_threads()
        close = getattr(self.caster, "close", None)
        if close is not None:
            close()

    def report(self, frac, phase):
        if self.progress is None:
            return
        now = time.perf_counter()
        if now - self._last >= PROGRESS_EVERY or frac >= 1.0:
            self._last = now
            self.progress(float(min(max(frac, 0.0), 1.0)), phase)

    # ---- phase 1: place records for every march point of the render. The
    # neighbour check may shrink older records and uncover points of batches
    # already done: sweep again until a sweep shrinks none. A later sweep
    # offers placement only the points under the pixel boxes of the regions
    # that shrank since the previous sweep began (`_Shrunk`): every point
    # outside those regions is still covered by the records that covered it
    # when its batch was placed, so the records are those of a sweep over
    # all points, for a fraction of the queries.
    def place(self, cancel, every_point=False):
        """every_point: offer placement every point in every sweep (the
        reference the filtered sweeps must reproduce, for tests)."""
        t0 = time.perf_counter()
        placer, plan = self.placer, self.plan
        self.report(0.0, "placing records")
        shrunk_args = (placer, self.scene.camera, (self.W, self.H))
        shrunk_now = _Shrunk(*shrunk_args)
        shrunk_before = None
        # the next batch's camera rays and march points are made on a thread
        # of their own while this one's are covered
        ahead = ThreadPoolExecutor(1, thread_name_prefix="volcache-march") if self.pool else None

        def reached(i):
            """A later sweep: whether a region that shrank can reach the
            pixels of batch i (else none of its points is offered, and the
            batch need not be marched)."""
            if shrunk_before is None or every_point:
                return True
            pass_i, m, b_i, s0, s1 = plan[i]
            p0, p1 = s0 // m, (s1 - 1) // m + 1
            return bool(shrunk_before.pixel_mask()[p0:p1].any()
                        or shrunk_now.pixel_mask()[p0:p1].any())

        def march(i, stop):
            if not reached(i):
                return None
            pass_i, m, b_i, s0, s1 = plan[i]
            return self.marcher.batch(pass_i, b_i, s0, s1, m)
        nothing = np.zeros((0, 3))
        try:
            while True:
                self.sweeps += 1
                shrunk = placer.stats.shrunk_old
                for i, mb in ordered(len(plan), march, ahead, cancel):
                    if mb is None and reached(i):      # a region shrank since
                        mb = march(i, None)
                    if mb is None:
                        # no point offered; the call still counts (its seeds do)
                        self.skipped += 1
                        placer.cover(nothing, cancel)
                        self.report((i + 1) / len(plan), "placing records")
                        continue
                    if self.sweeps == 1:
                        self.n_points += len(mb.x)
                    x = mb.x
                    # the multiple cache only where the render looks it up
                    look_m = self._multiple_share(mb, plan[i][0])
                    if shrunk_before is not None and not every_point:
                        # only points whose pixel a shrunk region's box holds
                        # can be inside one, and each cache is offered only
                        # those under its own regions' boxes. They are offered
                        # without testing which are inside: placement's own
                        # coverage test (the whole cache's coverage grid) drops
                        # the covered ones for less than that test cost
                        # (statues 400x300: 9.8 s for it, 2.2 s for covering
                        # what it kept, 63% of the points)
                        pix = mb.pixel[mb.ray]
                        want = {k: (shrunk_before.pixel_mask(k) | shrunk_now.pixel_mask(k))[pix]
                                for k in CACHES}
                        sel = np.flatnonzero(want["single"] | want["multiple"])
                        x = x[sel]
                        only = {"single": want["single"][sel],
                                "multiple": look_m[sel] & want["multiple"][sel]}
                    else:
                        only = {"multiple": look_m}
                    # called for every batch: its seeds count calls
                    placer.cover(x, cancel, only=only)
                    shrunk_now.update()
                    self.report((i + 1) / len(plan), "placing records")
                if placer.stats.shrunk_old == shrunk or self.sweeps >= MAX_SWEEPS:
                    break
                shrunk_before, shrunk_now = shrunk_now, _Shrunk(*shrunk_args)
        finally:
            if ahead is not None:
                ahead.shutdown(wait=True)
        self.t_place = time.perf_counter() - t0
        return placer.records()

    # ---- phase 2: render with the final caches (one index build, so a loaded
    # cache and a freshly placed one sum in the same order)
    def render(self, cancel, preview=None):
        t0 = time.perf_counter()
        settings, plan, W, H = self.settings, self.plan, self.W, self.H
        records = self.placer.records()
        # batches run on the session's threads (each lookup then on its own
        # batch's thread: a worker must not wait on the pool it runs on)
        # chunks larger than one thread's fastest: the batches' threads then
        # hand the GIL over less often (docs/cache.md §4)
        caches = {k: RadianceCache(records[k], weight_kind=self.params.weight_kind,
                                   min_entries=RENDER_MIN_ENTRIES, chunk=RENDER_LOOKUP_CHUNK,
                                   lookup_chunk=RENDER_LOOKUP_CHUNK)
                  for k in CACHES}
        for c in caches.values():
            c.lookup(np.zeros((0, 3)))   # its columns, built once before threads share it
        tracer = self.tracer
        # the rest of the camera paths (surfaces' bounces) takes the multiple
        # scattering in the fog from the cache where it covers
        tracer.multiple_cache = (caches["multiple"] if settings.cache_bounces
                                 and "multiple" in self.placer.active else None)
        tracer.cache_lookups = 0
        # the tails' first segments, a few ray offsets long, are mostly left
        # to Russian roulette: 36% of patio's lookups, 0.6% of their light
        tracer.thin_q = THIN_Q
        self.direct_rays = self.uncovered = self.tail_rays = 0
        self.near_light_points = self.near_light_rays = 0
        self.lookups = {k: 0 for k in CACHES}
        film = Film(W, H)
        previews = PreviewThrottle(preview)
        n_pix = W * H
        cov_sum = np.zeros((n_pix, 3))
        cov_cnt = np.zeros((n_pix, 2))   # points that looked up the single, the multiple cache

        def work(i, worker_cancel):
            return self._render_batch(plan[i], caches, tracer.fork(), worker_cancel)

        pass_now = plan[0][0] if plan else 0
        # splatted in plan order: the image does not depend on the threads
        for i, res in ordered(len(plan), work, self.pool, cancel):
            if plan[i][0] != pass_now:
                film.end_pass()
                pass_now = plan[i][0]
                previews.after_pass(film)
            film.splat(res.pixel, res.acc)
            lo, hi = res.span
            cov_sum[lo:hi] += res.cov_sum
            cov_cnt[lo:hi] += res.cov_cnt
            for k, n in res.lookups.items():
                self.lookups[k] += n
            self.uncovered += res.uncovered
            self.direct_rays += res.direct_rays
            self.near_light_points += res.near_light_points
            self.near_light_rays += res.near_light_rays
            tracer.rays += res.rays
            tracer.shadow_rays += res.shadow_rays
            tracer.cache_lookups += res.bounce_lookups
            self.tail_rays += res.tail_rays
            self.report((i + 1) / len(plan), "rendering")
        film.end_pass()
        layers = film.layers()
        n_look = np.stack([cov_cnt[:, 0], cov_cnt[:, 1], cov_cnt.sum(axis=1)], axis=1)
        cov = np.where(n_look > 0, cov_sum / np.maximum(n_look, 1), 0.0)
        layers["Coverage"] = cov.reshape(H, W, 3).astype(np.float32)
        self.t_render = time.perf_counter() - t0
        return layers

    def _render_batch(self, item, caches, tracer, cancel):
        """One batch of the plan: its camera rays' march lookups, lamp
        samples and tracer paths, with its own generators (seeded by seed,
        pass and batch) and its own fork of the tracer, so batches are
        independent of each other and of the thread they run on."""
        pass_i, m, b_i, s0, s1 = item
        settings = self.settings
        seed = int(settings.seed) & 0xFFFFFFFF
        mb = self.marcher.batch(pass_i, b_i, s0, s1, m)
        N = len(mb.pixel)
        out = _BatchResult()
        out.pixel = mb.pixel
        lo, hi = (int(mb.pixel.min()), int(mb.pixel.max()) + 1) if N else (0, 0)
        out.span = (lo, hi)
        out.cov_sum, out.cov_cnt = np.zeros((hi - lo, 3)), np.zeros((hi - lo, 2))
        out.lookups = {k: 0 for k in CACHES}
        out.uncovered = out.direct_rays = out.tail_rays = 0
        out.near_light_points = out.near_light_rays = 0
        acc = PathAccumulator(N)
        if len(mb.x):
            km = self._multiple_every()
            sel = np.nonzero(self._multiple_share(mb, pass_i))[0]
            for li, k, idx, wk in ((1, "single", None, 1.0), (2, "multiple", sel, float(km))):
                if k not in self.placer.active:
                    continue
                pts, ray = (mb.x, mb.ray) if idx is None else (rows(mb.x, idx), mb.ray[idx])
                if k == "single" and self.params.shell > 0:
                    L, ws, ok = self._single_near_lights(pts, pass_i, b_i, caches[k], out)
                else:
                    L, ws, ok = caches[k].lookup(pts)
                    out.lookups[k] += len(pts)
                val = (mb.w if idx is None else rows(mb.w, idx)) * L * wk
                _add_to(acc.values[li:li + 1], ray, val[None])
                px = mb.pixel[ray] - lo
                bad = (~ok).astype(float)
                out.uncovered += int(bad.sum())
                out.cov_sum[:, li - 1] += np.bincount(px, weights=ws, minlength=hi - lo)
                out.cov_sum[:, 2] += np.bincount(px, weights=bad, minlength=hi - lo)
                out.cov_cnt[:, li - 1] += np.bincount(px, minlength=hi - lo)
        if self.direct:
            rng_d = np.random.default_rng([seed, pass_i, b_i, 0xDE17A])
            out.direct_rays = self.direct.add(mb, rng_d, acc.values[1], m, seed, pass_i)
        # the rest of each camera path: the path tracer from t_tail on
        rng = np.random.default_rng([seed, pass_i, b_i, 0x7AC3])
        K = max(1, int(settings.surface_paths))
        if K == 1:
            self._tails(pass_i, np.arange(N), mb.pixel, mb.sample, m, mb.o, mb.d, mb.tmax,
                        mb.t_tail, mb.traced, mb.T_tail, acc, tracer, rng, cancel, 1)
        else:
            # K tails per camera sample, each from a camera ray of its own
            # through the pixel, stratified with the others over the
            # pixel's m K: the pixel is ∫ (march + tail), two integrals over
            # its area, so the tails may take K times the march's positions
            # (the surfaces' edges and shadows are sampled m K times), and
            # at most a batch of them at once (memory as with K = 1)
            rng_c = np.random.default_rng([seed, pass_i, b_i, 0x7A115])
            step = max(1, int(settings.batch_pixels) // K)
            for c0 in range(0, N, step):
                tc = np.arange(c0, min(c0 + step, N))
                rep = np.repeat(tc, K)
                pixel, index = mb.pixel[rep], mb.sample[rep] * K + np.tile(np.arange(K), len(tc))
                o, d, tmax = self.marcher.camera(rng_c, pixel, index, m * K)
                t_tail, traced, _ = self.marcher.tails(o, d, tmax)
                T_tail = self.marcher.transmittance(o, d, t_tail)[0]
                out.tail_rays += len(o)
                self._tails(pass_i, rep, pixel, index, m * K, o, d, tmax, t_tail, traced,
                            T_tail, acc, tracer, rng, cancel, K)
        out.acc = acc
        out.rays, out.shadow_rays = tracer.rays, tracer.shadow_rays
        out.bounce_lookups = tracer.cache_lookups
        return out

    def _multiple_every(self):
        """k_m: the multiple cache is smooth, so the render looks it up at
        every k_m-th step of the march (weight k_m, docs/cache.md §4)."""
        return max(1, MULTIPLE_EVERY // self.stride)

    def _multiple_share(self, mb, pass_i):
        """The march points of a batch that look the multiple cache up (the
        same mask in placement and in the render)."""
        return self.marcher.every(mb, pass_i, self._multiple_every())

    def _single_near_lights(self, pts, pass_i, b_i, cache, out):
        """The single scattering at march points: from the cache, except
        next to a light's surface (`placement.near_lights`), where placement
        left no records and `NEAR_LIGHT_SAMPLES` light samples per point
        estimate it. Returns (L, weight sum, covered) as a lookup does (the
        near points count as covered, with weight sum 0)."""
        near = near_lights(self.scene, pts, self.params.near_light)
        L, ws, ok = np.zeros((len(pts), 3)), np.zeros(len(pts)), np.ones(len(pts), bool)
        far = np.flatnonzero(~near)
        if len(far):
            L[far], ws[far], ok[far] = cache.lookup(pts[far])
            out.lookups["single"] += len(far)
        n = np.flatnonzero(near)
        if len(n):
            seed = int(self.settings.seed) & 0xFFFFFFFF
            rng = np.random.default_rng([seed, pass_i, b_i, 0x4EA71])
            L[n], rays = single_scattering(self.tracer.lights, self.caster, self.geom, pts[n], rng,
                                           NEAR_LIGHT_SAMPLES, which=self.direct.cached)
            out.near_light_points += len(n)
            out.near_light_rays += rays
        return L, ws, ok

    def _tails(self, pass_i, of, pixel, index, mk, o, d, tmax, t_tail, traced, T_tail, acc,
               tracer, rng, cancel, K):
        """Rays o, d of camera samples `of` (batch indices; K rays each):
        the tracer from t_tail on where a surface or far fog follows, else
        the World; each adds T(0, t_tail) x its value / K to its sample.
        The tracer's first vertices are stratified over the pixel's mk."""
        tr = np.nonzero(traced)[0]
        step = max(1, int(self.settings.batch_pixels))   # paths per trace
        for c0 in range(0, len(tr), step):
            tc = tr[c0:c0 + step]
            tracer.strata = (PixelStrata(pixel[tc], index[tc], mk, self.settings.seed, pass_i)
                             if mk > 1 else None)
            o2 = o[tc] + d[tc] * t_tail[tc, None]
            tmax2 = np.maximum(tmax[tc] - t_tail[tc], 0.0)
            sub = tracer.trace(o2, d[tc].copy(), tmax2, rng, cancel).values
            _add_to(acc.values, of[tc], sub * (T_tail[tc] / K)[None])
        bg = tracer.lights.background
        if bg is not None:
            e = np.nonzero(~traced)[0]
            if len(e):
                _add_to(acc.values[:1], of[e], (bg.eval_dir(d[e]) * (T_tail[e] / K))[None])

    def stats(self):
        settings, params, placer = self.settings, self.params, self.placer
        records = placer.records()
        ps = placer.stats
        lookups = dict(getattr(self, "lookups", {}))
        queries = sum(lookups.values())
        st = {
            "method": settings.method,
            "spp": int(settings.spp),
            "width": self.W,
            "height": self.H,
            "seed": settings.seed,
            "threads": settings.n_threads,
            "time": time.perf_counter() - self.t_start,
            "time_placing": self.t_place,
            "time_rendering": self.t_render,
            "records": {k: len(records[k]) for k in CACHES},
            "records_loaded": dict(placer.n_loaded),
            "records_new": dict(ps.new_records),
            "cache_queries": queries + ps.coverage_queries + self.tracer.cache_lookups,
            "render_lookups": queries,
            "render_lookups_per_cache": lookups,
            "bounce_lookups": self.tracer.cache_lookups,
            "placement_coverage_queries": ps.coverage_queries,
            "march_points": self.n_points,
            "placement_sweeps": self.sweeps,
            "placement_batches_skipped": self.skipped,
            "uncovered_lookups": getattr(self, "uncovered", 0),
            "march_step": self.step,
            "march_stride": self.stride,
            "single_scattering": settings.single_scattering,
            "single_cache": self.cache_single,
            "lights_sampled_along_rays": self.direct.names() if self.direct else [],
            "direct_samples": int(settings.direct_samples),
            "surface_paths": int(settings.surface_paths),
            "eps_user": params.eps_user,
            "eps": params.eps,
            "radius_min": params.r_min,
            "radius_max": params.r_max,
            "radius_check": params.r_check,
            "radius_cap": params.r_cap,
            "error_floor": params.floor,
            "directions": int(placer.est_full.grid.n_dirs),
            "placement": ps.as_dict(),
            "extension_rays": self.tracer.rays,
            "shadow_rays": self.tracer.shadow_rays,
            "direct_light_rays": getattr(self, "direct_rays", 0),   # _DirectLights' shadow rays
            "tail_camera_rays": getattr(self, "tail_rays", 0),
            "near_light": params.shell,
            "near_light_lights": list(params.near_light),
            "light_clip": params.light_clip,
            "outline_fill": params.outline_fill,
            "multiple_gradient": params.multiple_gradient,
            "near_light_points": getattr(self, "near_light_points", 0),
            "near_light_rays": getattr(self, "near_light_rays", 0),
        }
        for k in CACHES:
            r = records[k]
            if len(r):
                rad = r.radii
                st[f"radius_{k}"] = {
                    "median_min": float(np.median(rad[:, 0])),
                    "median_max": float(np.median(rad[:, 2])),
                    "at_r_min": float(np.mean(rad[:, 0] <= params.r_min * (1 + 1e-9))),
                    "at_r_max": float(np.mean(rad[:, 2] >= params.r_max * (1 - 1e-9))),
                }
        return st


def render_cached(scene, settings, progress=None, cancel=None, preview=None):
    session = _Session(scene, settings, progress)
    try:
        session.place(cancel)
        layers = session.render(cancel, preview)
    finally:
        session.close()
    result = RenderResult(layers=layers, stats=session.stats(), warnings=session.warnings,
                          records=session.placer.records(), cache_meta=session.cache_meta())
    session.report(1.0, "rendering")
    return result


def place_records(scene, settings, progress=None, cancel=None):
    """Phase 1 only (Build Cache): the records the render with these settings
    would use, placed for exactly its rays. Returns a RenderResult without
    layers: `records` and `stats` (time_rendering 0)."""
    session = _Session(scene, settings, progress)
    try:
        records = session.place(cancel)
    finally:
        session.close()
    session.report(1.0, "placing records")
    return RenderResult(layers={}, stats=session.stats(), warnings=session.warnings,
                        records=records, cache_meta=session.cache_meta())
