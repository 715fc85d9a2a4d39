"""The reference renderer: an unbiased wavefront volumetric path tracer.

`render_pt(scene, settings, progress=None, cancel=None, preview=None) -> RenderResult`
(`preview` as in core/render.py: the finished passes' Combined before each
further pass, throttled)

All paths of a batch advance together, one bounce per loop iteration, as
NumPy arrays; finished paths are dropped (compaction) so each bounce only
touches live paths. A batch holds at most `settings.batch_pixels` paths, and
`settings.threads` batches are traced at once on as many threads (embreex and
NumPy's loops release the GIL), so memory is a few batches whatever the
image size.

What a path does (conventions of shared CYCLES.md, checked against Cycles by
tests/test_parity_lights.py):
- Camera: jittered samples inside the pixel (box filter), rays from
  `scene.camera.rays`. Camera rays do not see light objects (area, sphere,
  sun): Blender 5.0 creates lights with Object.visible_camera = False. They do
  see emissive meshes and the background.
- Medium (homogeneous, RGB, isotropic): free-flight distance sampling over the
  in-medium length of each segment with spectral (hero-channel) MIS: a path
  picks one channel h at the camera and samples every distance with it,
  s ~ sb[h] exp(-sb[h] s); its throughput is f / mean_c(p_c) with p_c the pdf
  of the whole path's distance events had channel c been used (the balance
  heuristic over channels, right in every channel). Per event this is the
  scatter weight sigma_s T(s) / p(s) and the pass-through weight T(L) / P(L),
  T = exp(-sigma_t s), with the channel average taken over the path rather
  than per event (per-event averaging multiplies a factor up to 3 per event).
  The sampling coefficient sb is sigma_s (not sigma_t): absorption becomes a
  weight instead of killed paths. Light objects crossed before the sampled
  distance are counted with weight T / P(passing them). Terminal rays (no
  scattering left) just take T.
- Surfaces: Lambertian (albedo / pi), geometric normal flipped toward the
  incoming ray, cosine-weighted continuation; emission two-sided.
- Next-event estimation to one light picked by `LightSet` (lights.py), with
  opaque occlusion and medium transmittance on the shadow ray, at every
  surface vertex and on every in-medium segment of a path that may still
  scatter: there at a point drawn from free flight conditioned to scatter
  inside the segment (so every segment gets an estimate, not only the ones
  whose path happens to scatter, as Cycles does). MIS (power heuristic) with
  the BSDF / phase sample for every light a ray can find (area, sphere,
  emissive triangles, sun with angle > 0, background); in media the phase
  sample's pdf is scaled by free-flight over conditional distance pdf at its
  vertex, the pair being two ways of reaching the same (point, direction).
  Delta lights by NEE only. Lights do not block rays (Cycles lights are
  transparent to every ray).
- The NEE point of a segment: the light is chosen first; toward a point,
  spot, area or sphere light the distance is drawn from the mixture
  m = EQ_MIX q + (1 - EQ_MIX) p_eq of the conditional free flight q and
  equiangular sampling toward the light's position or centre (Kulla &
  Fajardo 2012), otherwise from q alone. Its MIS partner is the path's
  free-flight scatter with a phase sample (pdf p_free p_phase; none for delta
  lights): the light sample's weight is the power heuristic of m p_l against
  p_free p_phase, the phase hit's the converse (m / p_free kept per path and
  light). Without the equiangular part the in-scattering next to a point
  light has infinite variance, and next to an area light it makes most of
  the image's noise; the mixture keeps one shadow ray per segment.
- Bounce limits as Cycles counts them (kernel/integrator/path_state.h): each
  scatter increments `bounce` and `volume` (medium) or `diffuse` (surface);
  when a counter exceeds its limit (Cycles stores limit + 1 in the kernel and
  compares with >=) the continuation ray is terminal: it still
  collects emission it finds (the MIS partner of the last NEE), but scatters
  no more. So limits of 0 still give direct lighting, and `volume = 0`
  (Cycles' default) gives single scattering only.
- Russian roulette from the 4th bounce on, survival min(1, max throughput).
- Sampling: jittered strata inside the pixel; the first vertex's choices
  (channel, free flight, NEE point, light, light sample, BSDF / phase
  direction) are Latin-hypercube stratified over the pixel's samples in a
  pass (`PixelStrata`), independent uniforms afterwards.
- Layers: a contribution goes to "Surface" if the path's first vertex after
  the camera is a surface (or the camera ray found emission directly), to
  "VolumeSingle" if that vertex is a medium scatter and the light comes
  straight from an emitter to it, else to "VolumeMultiple".
- Used by the cache renderer for the rest of its camera paths, the tracer
  may hold that renderer's multiple-scattering cache (`multiple_cache`): its
  in-medium segments then take their multiple scattering from the cache
  where it covers (`_cached_multiple`). The path tracer itself never sets it.
- Randomness: np.random.Generator seeded with (seed, pass, batch), batches
  splatted in order, so a render is reproducible bit for bit for a given seed
  whatever the thread count.
- Speed: (N, 3) arrays go through the column-wise helpers of sampling.py
  (max3, rows, set_rows, scale_rows, ...): NumPy's own reductions, gathers
  and broadcasts over a last axis of 3 are 5-30x slower. In a grey medium the
  spectral ratio bookkeeping is skipped (it is exactly 1).
"""

from __future__ import annotations

import concurrent.futures
import copy
import time

import numpy as np

from ..batches import ordered
from ..errors import Cancelled
from ..film import Film, PathAccumulator, PreviewThrottle
from ..lights import LightSet
from ..media import total_lengths, transmittance_rgb
from ..render import RenderResult
from ..sampling import (INV_4PI, INV_PI, PixelStrata, cosine_hemisphere, div_rows, dot,
                        equiangular_pdf, equiangular_sample, equiangular_setup, max3, mean3,
                        pixel_offsets, power_heuristic, rows, scale_rows, set_rows,
                        uniform_sphere)

# dimensions of the first-vertex strata (PixelStrata)
D_HERO, D_FREE, D_MNEE, D_SEL, D_LIGHT, D_BSDF, D_EQ_SEL, D_EQ, D_CACHE = range(1, 10)

EQ_MIX = 0.5          # share of conditional free flight in the NEE distance mixture

RR_START = 3          # bounces before Russian roulette may end a path
PASS_SPP = 16         # samples per pixel per pass with a fixed sample count
BUDGET_PASS_SPP = 1   # samples per pixel per pass with a time budget
BUDGET_FIT = 0.85     # a budget's next pass is planned to take at most this share of what is left
PROGRESS_EVERY = 0.25  # seconds between progress callbacks


def _geometry(scene, threads):
    """The colleague's ray caster and medium geometry (core/raycast.py, media.py)."""
    from ..media import MediumGeometry
    from ..raycast import RayCaster
    caster = RayCaster(scene, threads=threads)
    return caster, MediumGeometry(scene, caster)


def _length_upto(starts, ends, t):
    """In-medium length of [0, t] (t finite) given the in-medium intervals."""
    if starts.shape[1] == 1:   # one part per ray: no padding columns to sum
        s0 = starts[:, 0]
        with np.errstate(invalid="ignore"):
            part = np.minimum(ends[:, 0], t) - np.minimum(s0, t)
        return np.where(np.isfinite(s0), part, 0.0).clip(min=0.0)
    t = t[:, None]
    with np.errstate(invalid="ignore"):
        part = np.where(np.isfinite(starts), np.minimum(ends, t) - np.minimum(starts, t), 0.0)
    return part.clip(min=0.0).sum(axis=1)


def _scaled_exp(scale, sigma, x):
    """Columns scale_c * exp(-sigma_c * x) (N, 3); exp(0) = 1 where sigma_c
    = 0 even for infinite x (the transmittance convention)."""
    out = transmittance_rgb(sigma, x)
    for c in range(3):
        if scale[c] != 1.0:
            out[:, c] *= scale[c]
    return out


def _sub(x, idx):
    """x[idx] along the first axis; x itself when idx is None (all rows)."""
    if idx is None:
        return x
    return x.take(idx, axis=0)


class _Tracer:
    def __init__(self, scene, settings, caster, geom):
        self.scene = scene
        self.caster = caster
        self.geom = geom
        self.lights = LightSet(scene)
        med = scene.medium
        present = getattr(geom, "present", True)
        self.medium = med if present and med is not None and med.sigma_t.max() > 0 else None
        self.spectral = False
        if self.medium is not None:
            self.sigma_t = np.asarray(self.medium.sigma_t, np.float64)
            self.sigma_s = np.asarray(self.medium.sigma_s, np.float64)
            # distances are sampled with the scattering coefficient (absorption
            # enters as a weight exp(-sigma_a s) <= 1): no path is spent on
            # absorption events, and a purely absorbing medium is noise-free
            self.sigma_bar = self.sigma_s
            sb = self.sigma_bar
            # with the same sampling coefficient in every channel the channel
            # pdfs are equal: every ratio p_c / p_hero is exactly 1, so the
            # spectral bookkeeping (ratio) is skipped, with the same image
            self.spectral = not (sb[0] == sb[1] == sb[2])
        self.albedo = np.asarray(scene.material_albedo, np.float64)
        self.emission = np.asarray(scene.material_emission, np.float64)
        self.tri_material = scene.surface_material
        self.tri_emits = (self.emission.max(axis=1) > 0)[self.tri_material] if len(
            self.emission) else np.zeros(0, bool)
        b = scene.bounces
        self.max_total, self.max_diffuse, self.max_volume = b.total, b.diffuse, b.volume
        self.rays = 0
        self.shadow_rays = 0
        self.strata = None
        self.depth = 0
        # the cache renderer's multiple-scattering cache (a RadianceCache:
        # lookup(x) -> (L, weight sum, covered), coverage(x) -> weight sum),
        # or None: see _cached_multiple
        self.multiple_cache = None
        self.cache_lookups = 0
        # Russian roulette on the segment estimates of optically thin
        # segments (_thin_roulette); None: every segment (the path tracer)
        self.thin_q = None

    def fork(self):
        """A copy sharing the scene data, caster and lights, with its own
        per-batch state (strata, bounce depth) and ray counters: one per
        batch when batches run on several threads."""
        t = copy.copy(self)
        t.rays = t.shadow_rays = t.cache_lookups = 0
        t.strata = None
        t.depth = 0
        return t

    # ------------------------------------------------------------------ helpers
    def _u1(self, rng, path, dim):
        """Uniforms for the paths `path` (batch indices): stratified per pixel
        at the first vertex, independent afterwards."""
        if self.strata is not None and self.depth == 0:
            return self.strata.u1(rng, path, dim)
        return rng.random(len(path))

    def _u2(self, rng, path, dim):
        if self.strata is not None and self.depth == 0:
            return self.strata.u2(rng, path, dim)
        return rng.random((len(path), 2))

    @staticmethod
    def _layer(first, nvert):
        return np.where(first == 1, np.where(nvert <= 1, 1, 2), 0)

    def _eff(self, beta, ratio):
        """The balance-heuristic throughput beta / mean_c(ratio) (see trace)."""
        return div_rows(beta, mean3(ratio)) if self.spectral else beta

    def _nee(self, rng, acc, path, p, n, beta, fac, first, nvert, at_surface, dist_ratio=None,
             k=None):
        """Next-event estimation from points p (normals n, zero in media).
        `fac` is the albedo (surfaces) or None (isotropic phase). Medium
        points were placed by the NEE distance sampler: `dist_ratio` is its pdf
        over the free-flight pdf at the point (the MIS weight against the phase
        sample of a path scattering there) and `k` the light it was drawn for
        (None: choose here)."""
        M = len(p)
        if M == 0 or not len(self.lights):
            return
        u_sel = None if k is not None else self._u1(rng, path, D_SEL + (0 if at_surface else 10))
        u = self._u2(rng, path, D_LIGHT + (0 if at_surface else 10))
        wi, dist, L, pdf, delta, on_surf, k = self.lights.sample(p, n, u_sel, u, k=k)
        if at_surface:
            # f = albedo / pi * cos, the cosine-weighted pdf is cos / pi
            bsdf_pdf = np.maximum(dot(n, wi), 0.0) * INV_PI
            ok = (pdf > 0) & (bsdf_pdf > 0) & (max3(fac) > 0)
        else:
            bsdf_pdf = np.full(M, INV_4PI)   # f = 1 / (4 pi), the phase sample's pdf
            if dist_ratio is not None:
                bsdf_pdf = bsdf_pdf / dist_ratio
            ok = pdf > 0
        ok &= max3(L) > 0
        w = np.where(delta, 1.0, power_heuristic(pdf, bsdf_pdf))
        m = np.nonzero(ok)[0]
        if not len(m):
            return
        wi_m, p_m = rows(wi, m), rows(p, m)
        o = self.caster.offset_origin(p_m, rows(n, m), wi_m) if at_surface else p_m
        tmax = dist[m]
        # stop short of an emitting triangle so it does not shadow itself
        short = on_surf[m] & np.isfinite(tmax)
        tmax[short] = tmax[short] * (1.0 - 1e-6) - 4.0 * self.caster.eps
        vis = ~self.caster.occluded(o, wi_m, tmax)
        self.shadow_rays += len(m)
        v = np.nonzero(vis)[0]
        if not len(v):
            return
        mv = m[v]
        scale = w[mv] / pdf[mv]
        if at_surface:
            contrib = rows(beta, mv) * rows(fac, mv) * rows(L, mv)
            scale *= bsdf_pdf[mv]
        else:
            contrib = rows(beta, mv) * rows(L, mv)
            scale *= INV_4PI
        if self.medium is not None:
            contrib *= self.geom.transmittance(rows(o, v), rows(wi_m, v), tmax[v])
        acc.add(self._layer(first[mv], nvert[mv]), path[mv], scale_rows(contrib, scale))

    def _thin_roulette(self, rng, live, Lm):
        """(est, weight): the segments of `live` whose lamp sample and cache
        lookup are taken, and their weight (None: all 1). With thin_q set,
        a segment of optical thickness τ is estimated with probability
        min(1, (1 - e^-τ) / thin_q), weight 1/p: its estimates are of
        order 1 - e^-τ, so an optically thin one (the cache renderer's
        tails start a few ray offsets in front of their surface) costs a
        shadow ray and a lookup for almost nothing. Unbiased: each term
        keeps its expectation, and a scatter's coverage (which ends its
        path) does not depend on the draw."""
        if self.thin_q is None or not live.any():
            return live, None
        with np.errstate(invalid="ignore"):
            p = np.minimum(1.0, -np.expm1(-float(self.sigma_t.mean()) * Lm) / self.thin_q)
        k = np.nonzero(live & (p < 1.0))[0]
        if not len(k):
            return live, None
        kept = rng.random(len(k)) < p[k]
        est = live.copy()
        est[k[~kept]] = False
        w = np.ones(len(live))
        w[k[kept]] = 1.0 / p[k[kept]]
        return est, w

    def _cached_multiple(self, rng, acc, path, o, d, starts, ends, Lm, may, scatter, t_sc,
                         first, eff, look, seg_w):
        """The cache renderer's multiple scattering along the tracer's
        in-medium segments (the light of surfaces' bounces that scatters in
        the fog, of which path tracing gives the noisiest part): with c(x)
        the multiple cache's coverage, each segment of a path in `may` adds
        ∫ T(s) c(x(s)) L_m(x(s)) ds, one point from free flight in the mean
        σ_t conditioned on the segment, and a scatter at a covered point ends
        its path's scattering (terminal: only the emitters its continuation
        hits, which with the segment's NEE are single scattering, are still
        counted). Uncovered points stay path traced, so the sum is
        ∫ T [c L_cache + (1 - c) L_path] ds. `look` (of `may`): the
        segments that look up, `seg_w` their weights (_thin_roulette).
        Returns `covered` (N,) bool: the scatter points (of `scatter` and
        `may`) the cache covers."""
        n = len(path)
        covered = np.zeros(n, bool)
        k = np.nonzero(look)[0]
        sig = float(np.mean(self.sigma_t))
        if len(k):
            L = Lm[k]
            u = self._u1(rng, path[k], D_CACHE)
            norm = -np.expm1(-sig * L)
            s = -np.log1p(-u * norm) / sig
            q = sig * np.exp(-sig * s) / norm
            t, found = self.geom.locate(rows(starts, k), rows(ends, k), s)
            g = np.nonzero(found & (q > 0) & np.isfinite(t))[0]
            if len(g):
                kg = k[g]
                x = rows(o, kg) + scale_rows(rows(d, kg), t[g])
                Lc, _, ok = self.multiple_cache.lookup(x)
                self.cache_lookups += len(x)
                w = np.exp(-self.sigma_t[None, :] * s[g, None]) / q[g, None]
                val = eff(kg) * w * Lc * ok[:, None]
                if seg_w is not None:
                    val *= seg_w[kg, None]
                j = np.nonzero(max3(val) > 0)[0]
                if len(j):
                    acc.add(np.where(first[kg[j]] == 0, 0, 2), path[kg[j]], rows(val, j))
        sc = np.nonzero(scatter & may)[0]
        if len(sc):
            x = rows(o, sc) + scale_rows(rows(d, sc), t_sc[sc])
            covered[sc] = self.multiple_cache.covered(x)   # weights only, no values
            self.cache_lookups += len(x)
        return covered

    def _cond_pdf(self, c, s, L):
        """pdf of the NEE distance sampler in channel c: free flight
        conditioned on scattering within the in-medium length L,
        sb e^(-sb s) / (1 - e^(-sb L)); uniform 1 / L where sb = 0."""
        sb = float(self.sigma_bar[c])
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            if sb > 0:
                norm = -np.expm1(-sb * L)
                return sb * np.exp(-sb * s) / np.where(norm > 0, norm, 1.0)
            return np.where(np.isfinite(L), 1.0 / L, 0.0)

    def _cond_mean(self, s, L, r):
        """mean_c r_c q_c(s): the NEE distance pdf of a path with pdf ratios r
        (the balance heuristic over channels)."""
        if not self.spectral:
            return self._cond_pdf(0, s, L)
        return (r[:, 0] * self._cond_pdf(0, s, L) + r[:, 1] * self._cond_pdf(1, s, L)
                + r[:, 2] * self._cond_pdf(2, s, L)) / 3.0

    def _free_mean(self, s, r):
        """mean_c r_c sb_c e^(-sb_c s): the free-flight pdf of scattering at s."""
        sb = self.sigma_bar
        if not self.spectral:
            return sb[0] * np.exp(-sb[0] * s)
        return (r[:, 0] * (sb[0] * np.exp(-sb[0] * s)) + r[:, 1] * (sb[1] * np.exp(-sb[1] * s))
                + r[:, 2] * (sb[2] * np.exp(-sb[2] * s))) / 3.0

    def _medium_nee(self, rng, acc, path, o, d, starts, ends, Lm, beta, ratio, hero, first,
                    nvert):
        """Direct light in-scattered along in-medium segments of paths that may
        still scatter: one light per segment, then one point on it from the
        NEE distance sampler (conditional free flight, mixed with equiangular
        sampling toward compact lights; see the module docstring), so every
        segment, not only the ones whose path scatters, gets an estimate, as
        Cycles does. MIS-weighted against the phase sample of a path that
        scatters there."""
        lights = self.lights
        n_seg = len(path)
        k = lights.choose(self._u1(rng, path, D_SEL + 10))
        eq = lights.equiangular[k]
        use_eq = eq & (self._u1(rng, path, D_EQ_SEL) >= EQ_MIX)
        sb = self.sigma_bar
        sh = sb[hero]
        u = self._u1(rng, path, D_MNEE)
        with np.errstate(invalid="ignore", over="ignore"):
            s_c = np.where(sh > 0, -np.log1p(u * np.expm1(-sh * Lm)) / np.where(sh > 0, sh, 1.0),
                           u * Lm)
        t = np.full(n_seg, np.inf)
        ok = np.isfinite(s_c) & (s_c < Lm) & ~use_eq
        f_idx = np.nonzero(ok)[0]
        if len(f_idx):
            t[f_idx], found = self.geom.locate(rows(starts, f_idx), rows(ends, f_idx), s_c[f_idx])
            ok[f_idx[~found]] = False
        e_all = np.nonzero(eq)[0]
        setup = None
        if len(e_all):   # equiangular toward the chosen light, for its pdf or its sample
            ke = k[e_all]
            c = lights.positions[ke[0]] if (ke == ke[0]).all() else rows(lights.positions, ke)
            setup = equiangular_setup(_sub(o, None if len(e_all) == n_seg else e_all),
                                      _sub(d, None if len(e_all) == n_seg else e_all), c,
                                      _sub(starts, None if len(e_all) == n_seg else e_all),
                                      _sub(ends, None if len(e_all) == n_seg else e_all))
            sel = np.nonzero(use_eq[e_all])[0]
            if len(sel):
                sub_setup = tuple(x[sel] for x in setup)
                te, pe = equiangular_sample(self._u2(rng, path[e_all[sel]], D_EQ), sub_setup)
                good = (sub_setup[4] > 0) & (pe > 0) & np.isfinite(te)
                g = e_all[sel]
                t[g] = te
                ok[g] = good
        m = None if ok.all() else np.nonzero(ok)[0]
        if m is not None and not len(m):
            return
        t_m = _sub(t, m)
        # in-medium length to the point: the sampled one, or measured for
        # equiangular points
        s_m = _sub(s_c, m).copy()
        eq_m = _sub(use_eq, m)
        if eq_m.any():
            j = np.nonzero(eq_m)[0]
            mj = j if m is None else m[j]
            s_m[j] = _length_upto(rows(starts, mj), rows(ends, mj), t_m[j])
        L_m = _sub(Lm, m)
        r = _sub(ratio, m) if self.spectral else None
        R = mean3(r) if self.spectral else 1.0
        q = self._cond_mean(s_m, L_m, r)            # channel-balanced, times R
        pd = self._free_mean(s_m, r)
        mix = q
        if len(e_all):
            # equiangular pdf of the point for the segments whose light has one
            pos = np.full(n_seg, -1)
            pos[e_all] = np.arange(len(e_all))
            pm = _sub(pos, m)
            j = np.nonzero(pm >= 0)[0]
            if len(j):
                p_eq = equiangular_pdf(t_m[j], tuple(x[pm[j]] for x in setup))
                mix = q.copy()
                mix[j] = EQ_MIX * q[j] + (1.0 - EQ_MIX) * p_eq * (R[j] if self.spectral else 1.0)
        b = div_rows(_sub(beta, m) * _scaled_exp(self.sigma_s, self.sigma_t, s_m), mix)
        x = _sub(o, m) + scale_rows(_sub(d, m), t_m)
        fm = _sub(first, m)
        f = np.where(fm < 0, 1, fm)
        with np.errstate(divide="ignore"):
            ratio_pdf = mix / np.maximum(pd, 1e-300)
        self._nee(rng, acc, _sub(path, m), x, np.zeros_like(x), b, None, f, _sub(nvert, m) + 1,
                  False, ratio_pdf, _sub(k, m))

    # ------------------------------------------------------------------ a batch
    def _hero_pass(self, hero, length):
        """Factors for passing an in-medium length without scattering, for
        paths sampling distances with channel `hero`: (throughput factor
        T / P_hero (N, 3), pdf-ratio factor P_c / P_hero (N, 3), None in a
        grey medium where it is 1)."""
        sb = self.sigma_bar
        sh = sb[hero]
        T = transmittance_rgb(self.sigma_t, length)
        with np.errstate(invalid="ignore"):
            Ph = np.exp(-np.where(sh > 0, sh * length, 0.0))
        fb = div_rows(T, np.maximum(Ph, 1e-300))
        if not self.spectral:
            return fb, None
        fr = np.empty((len(length), 3))
        for c in range(3):
            diff = sb[c] - sh
            with np.errstate(invalid="ignore"):
                x = np.where(diff != 0, diff * length, 0.0)
            np.exp(-np.clip(x, -700.0, 700.0), out=fr[:, c])
        return fb, fr

    def trace(self, o, d, tmax, rng, cancel):
        """Trace one batch of camera rays; returns the per-path layer sums.

        Throughput bookkeeping (hero-channel spectral MIS over whole paths,
        Wilkie et al. 2014): a path draws all its free-flight distances with
        one channel `hero`; `beta` = f / p_hero and `ratio`_c = p_c / p_hero
        (products over the path's distance events), so the balance-heuristic
        throughput f / mean_c(p_c) is beta / mean(ratio), right in every
        channel and never above 3 f / p_c for any c. In a grey medium (the
        same sampling coefficient in every channel) ratio is 1 throughout and
        is not updated."""
        N = len(o)
        o = np.ascontiguousarray(o, np.float64)
        d = np.ascontiguousarray(d, np.float64)
        acc = PathAccumulator(N)
        lights = self.lights
        spectral = self.spectral
        path = np.arange(N)
        beta = np.ones((N, 3))
        ratio = np.ones((N, 3))
        self.depth = 0
        hero = np.minimum((self._u1(rng, path, D_HERO) * 3).astype(np.int64), 2)
        first = np.full(N, -1, np.int8)
        nvert = np.zeros(N, np.int32)
        bounce = np.zeros(N, np.int32)
        diffuse = np.zeros(N, np.int32)
        volume = np.zeros(N, np.int32)
        terminal = np.zeros(N, bool)
        camera = np.ones(N, bool)
        prev_pdf = np.full(N, np.inf)
        prev_n = np.zeros((N, 3))
        mis_scale = np.ones(N)   # light-sampling pdf factor of the last vertex (media)
        # m / p_free of the last scatter for each light in eq_hittable (its
        # NEE distance mixture; 1 after surfaces), for the MIS weight of
        # phase-sampled hits (mis_scale is q / p_free, for the other lights)
        eq_cols = ({i: j for j, i in enumerate(lights.eq_hittable)}
                   if self.medium is not None else {})
        eq_ratio = np.ones((N, len(eq_cols)))

        def eff(sel):
            return self._eff(rows(beta, sel), rows(ratio, sel) if spectral else None)

        def update(a, sel, factor):   # a[sel] *= factor for (N, 3) a
            set_rows(a, sel, rows(a, sel) * factor)

        for _ in range(self.max_total + 4):
            n_live = len(path)
            if n_live == 0:
                break
            if cancel is not None and cancel():
                raise Cancelled()
            hits = self.caster.intersect(o, d, tmax)
            self.rays += n_live
            hit = hits.hit
            t_end = np.where(hit, hits.t, tmax)

            def lay(sel):
                return self._layer(np.maximum(first[sel], 0), nvert[sel])

            # --- light objects on the segment (not seen by camera rays)
            light_hits = []
            if lights.hittable and not camera.all():
                for i, light in lights.hittable:
                    tl, Le = light.intersect(o, d, t_end)
                    tl = np.where(camera, np.inf, tl)
                    if np.isfinite(tl).any():
                        light_hits.append((i, light, tl, Le))

            # --- medium: free-flight sampling over the in-medium length
            scatter = np.zeros(n_live, bool)
            t_sc = np.full(n_live, np.inf)
            if self.medium is not None:
                starts, ends = self.geom.intervals(o, d, t_end)
                Lm = total_lengths(starts, ends)
                st, sb = self.sigma_t, self.sigma_bar
                sh = sb[hero]
                xi = self._u1(rng, path, D_FREE)
                with np.errstate(divide="ignore"):
                    s = np.where(sh > 0, -np.log1p(-xi) / np.where(sh > 0, sh, 1.0), np.inf)
                scatter = (s < Lm) & ~terminal
                if scatter.any():
                    k = np.nonzero(scatter)[0]
                    t_sc[k], found = self.geom.locate(rows(starts, k), rows(ends, k), s[k])
                    bad = ~found
                    if bad.any():  # numerically at the very end: treat as passing
                        scatter[k[bad]] = False
                        t_sc[k[bad]] = np.inf
                for i, light, tl, Le in light_hits:
                    m = np.nonzero(np.isfinite(tl) & (tl < t_sc))[0]
                    if not len(m):
                        continue
                    lm = _length_upto(rows(starts, m), rows(ends, m), tl[m])
                    fb, fr = self._hero_pass(hero[m], lm)
                    term = np.nonzero(terminal[m])[0]
                    if len(term):
                        set_rows(fb, term, transmittance_rgb(st, lm[term]))
                        if fr is not None:
                            fr[term] = 1.0
                    wgt = rows(beta, m) * fb
                    if spectral:
                        wgt = div_rows(wgt, mean3(rows(ratio, m) * fr))
                    self._add_light_hit(acc, path, m, wgt, i, light, o, d, tl, Le,
                                        prev_pdf, prev_n, mis_scale, first, nvert,
                                        eq_ratio[:, eq_cols[i]] if i in eq_cols else None)
                live = ~terminal & (Lm > 0)
                # the segment estimates (lamp sample, cache lookup) of optically
                # thin segments by Russian roulette (an option: thin_q)
                est, seg_w = self._thin_roulette(rng, live, Lm)
                if len(lights) and est.any():
                    e = None if est.all() else np.nonzero(est)[0]
                    b_est = beta if seg_w is None else scale_rows(beta, seg_w)
                    args = tuple(_sub(x, e) for x in (path, o, d, starts, ends, Lm, b_est, ratio))
                    self._medium_nee(rng, acc, *args, _sub(hero, e), _sub(first, e),
                                     _sub(nvert, e))
                if self.multiple_cache is not None:
                    # a scatter whose continuation would not be terminal anyway
                    may = live & (bounce < self.max_total) & (volume < self.max_volume)
                    covered_sc = self._cached_multiple(rng, acc, path, o, d, starts, ends, Lm,
                                                       may, scatter, t_sc, first, eff,
                                                       may & est, seg_w)
                # at a scatter point, the NEE sampler's pdf over the free-flight
                # pdf (before the event is booked): MIS weight of phase hits
                k_sc = np.nonzero(scatter)[0]
                if len(k_sc):
                    r = rows(ratio, k_sc) if spectral else None
                    pf = self._free_mean(s[k_sc], r)
                    mis_scale[k_sc] = self._cond_mean(s[k_sc], Lm[k_sc], r) / pf
                    if eq_cols:
                        if spectral:
                            pf = pf / mean3(r)
                        o_k, d_k = rows(o, k_sc), rows(d, k_sc)
                        st_k, en_k = rows(starts, k_sc), rows(ends, k_sc)
                        for i, j in eq_cols.items():
                            setup = equiangular_setup(o_k, d_k, lights.positions[i], st_k, en_k)
                            p_eq = equiangular_pdf(t_sc[k_sc], setup)
                            eq_ratio[k_sc, j] = (EQ_MIX * mis_scale[k_sc]
                                                 + (1.0 - EQ_MIX) * p_eq / pf)
                # throughput: pass-through T / P, scatter sigma_s T / p
                k = np.nonzero(~scatter & ~terminal)[0]
                if len(k):
                    fb, fr = self._hero_pass(hero[k], Lm[k])
                    update(beta, k, fb)
                    if spectral:
                        update(ratio, k, fr)
                k = np.nonzero(terminal)[0]
                if len(k):
                    update(beta, k, transmittance_rgb(st, Lm[k]))
                if len(k_sc):
                    k = k_sc
                    shk, sk = sh[k], s[k]
                    ph = shk * np.exp(-shk * sk)
                    update(beta, k, div_rows(_scaled_exp(self.sigma_s, st, sk), ph))
                    if spectral:
                        fr = np.empty((len(k), 3))
                        for c in range(3):
                            fr[:, c] = (sb[c] / shk) * np.exp(
                                -np.clip((sb[c] - shk) * sk, -700.0, 700.0))
                        update(ratio, k, fr)
            else:
                for i, light, tl, Le in light_hits:
                    m = np.nonzero(np.isfinite(tl))[0]
                    self._add_light_hit(acc, path, m, eff(m), i, light, o, d, tl, Le,
                                        prev_pdf, prev_n, mis_scale, first, nvert)

            # --- rays that leave the scene: background and sun discs
            esc = np.nonzero(~hit & ~scatter)[0]
            if len(esc) and lights.distant:
                b_esc = eff(esc)
                d_esc = rows(d, esc)
                cam_esc = camera[esc]
                for i, light in lights.distant:
                    Le = light.eval_dir(d_esc)
                    if light is not lights.background:
                        # a sun is a light object: not seen by camera rays
                        Le = Le * (~cam_esc)[:, None]
                    pl = lights.select[i] * light.pdf_dir(d_esc, rows(prev_n, esc)) * mis_scale[esc]
                    w = np.where(cam_esc, 1.0, power_heuristic(prev_pdf[esc], pl))
                    val = scale_rows(b_esc * Le, w)
                    good = max3(val) > 0
                    if good.any():
                        g = np.nonzero(good)[0]
                        acc.add(lay(esc[g]), path[esc[g]], rows(val, g))

            # --- surface hits
            surf = hit & ~scatter
            sidx = np.nonzero(surf)[0]
            p_s = n_s = None
            if len(sidx):
                first[sidx] = np.maximum(first[sidx], 0)
                tri = hits.tri[sidx]
                ts = hits.t[sidx]
                ds = rows(d, sidx)
                em = self.tri_emits[tri]
                if em.any():
                    e = np.nonzero(em)[0]
                    g = sidx[e]
                    Le = rows(self.emission, self.tri_material[tri[e]])
                    if lights.mesh is not None:
                        pl = lights.select[lights.mesh_index] * lights.mesh.pdf_hit_tri(
                            rows(ds, e), ts[e], tri[e], rows(hits.normal, g)) * mis_scale[g]
                        w = np.where(camera[g], 1.0, power_heuristic(prev_pdf[g], pl))
                    else:
                        w = np.ones(len(e))
                    acc.add(lay(g), path[g], scale_rows(eff(g) * Le, w))
                n_geo = rows(hits.normal, sidx)
                # the geometric normal flipped toward the incoming ray
                n_s = scale_rows(n_geo, np.where(dot(n_geo, ds) < 0, 1.0, -1.0))
                p_s = rows(o, sidx) + scale_rows(ds, ts)

            # --- medium scatter points
            midx = np.nonzero(scatter)[0]
            if len(midx):
                first[midx] = np.where(first[midx] < 0, 1, first[midx])
                p_m = rows(o, midx) + scale_rows(rows(d, midx), t_sc[midx])

            # --- NEE and continuation at surfaces
            alive = np.zeros(n_live, bool)
            if len(sidx):
                cont = np.nonzero(~terminal[sidx])[0]
                k = sidx[cont]
                if len(k):
                    nv = nvert[k] + 1
                    a = rows(self.albedo, self.tri_material[hits.tri[k]])
                    pk, nk = rows(p_s, cont), rows(n_s, cont)
                    self._nee(rng, acc, path[k], pk, nk, eff(k), a, first[k], nv, True)
                    wi = cosine_hemisphere(self._u2(rng, path[k], D_BSDF), nk)
                    cos = dot(wi, nk)
                    ok = cos > 0
                    update(beta, k, a)
                    mis_scale[k] = 1.0
                    if eq_cols:
                        eq_ratio[k] = 1.0
                    prev_pdf[k] = cos * INV_PI
                    set_rows(prev_n, k, nk)
                    nvert[k] = nv
                    bounce[k] += 1
                    diffuse[k] += 1
                    terminal[k] = (bounce[k] > self.max_total) | (diffuse[k] > self.max_diffuse)
                    set_rows(o, k, self.caster.offset_origin(pk, nk, wi))
                    set_rows(d, k, wi)
                    tmax[k] = np.inf
                    alive[k[ok & (max3(a) > 0)]] = True

            # --- continuation in the medium (its NEE was done per segment)
            if len(midx):
                nv = nvert[midx] + 1
                wi = uniform_sphere(self._u2(rng, path[midx], D_BSDF + 10))
                prev_pdf[midx] = INV_4PI
                set_rows(prev_n, midx, np.zeros((len(midx), 3)))
                nvert[midx] = nv
                bounce[midx] += 1
                volume[midx] += 1
                terminal[midx] = (bounce[midx] > self.max_total) | (volume[midx] > self.max_volume)
                if self.multiple_cache is not None:
                    # the cache holds what this scatter's path would bring
                    # besides the light straight from emitters (its NEE, done
                    # for the segment, and the emitters its continuation hits)
                    terminal[midx] |= covered_sc[midx]
                set_rows(o, midx, p_m)
                set_rows(d, midx, wi)
                tmax[midx] = np.inf
                alive[midx] = max3(rows(beta, midx)) > 0

            camera[:] = False
            self.depth += 1
            # --- Russian roulette on the balance-heuristic throughput
            rr = np.nonzero(alive & (bounce > RR_START) & ~terminal)[0]
            if len(rr):
                q = np.minimum(1.0, max3(eff(rr)))
                survive = rng.random(len(rr)) < q
                set_rows(beta, rr, div_rows(rows(beta, rr), np.where(survive, q, 1.0)))
                alive[rr[~survive]] = False

            if alive.all():
                continue
            keep = np.nonzero(alive)[0]
            (path, tmax, hero, first, nvert, bounce, diffuse, volume, terminal, camera,
             prev_pdf, mis_scale) = (x[keep] for x in (
                path, tmax, hero, first, nvert, bounce, diffuse, volume, terminal, camera,
                prev_pdf, mis_scale))
            o, d, beta, prev_n, eq_ratio = (rows(x, keep) for x in (o, d, beta, prev_n, eq_ratio))
            ratio = rows(ratio, keep) if spectral else np.ones((len(keep), 3))
        return acc

    def _add_light_hit(self, acc, path, m, weight, i, light, o, d, tl, Le, prev_pdf, prev_n,
                       mis_scale, first, nvert, eq_ratio=None):
        """A ray from the last vertex finds light i: its contribution with the
        power-heuristic weight against the light sample; at a medium vertex
        the light sample's pdf is scaled by the NEE distance pdf over the
        free-flight pdf (`eq_ratio` for lights with the equiangular mixture,
        else `mis_scale`)."""
        if not len(m):
            return
        scale = mis_scale[m] if eq_ratio is None else eq_ratio[m]
        pl = self.lights.select[i] * light.pdf_hit(rows(o, m), rows(d, m), tl[m],
                                                   rows(prev_n, m)) * scale
        w = power_heuristic(prev_pdf[m], pl)
        f = np.maximum(first[m], 0)
        acc.add(self._layer(f, nvert[m]), path[m], scale_rows(weight * Le[None, :], w))


def _next_pass_spp(settings, done_spp, elapsed, spp_time):
    """Samples per pixel of the next pass, 0 when done. A fixed count goes in
    passes of PASS_SPP. With a time budget the first pass has 1 sample, later
    ones as many as take about a tenth of the budget (at most PASS_SPP, so
    the first vertex stays stratified) and fit in BUDGET_FIT of what is
    left: a pass the budget cuts short is discarded, and one sized to end
    exactly at the budget was cut about every other render (patio: 102
    against 120 spp in the same 30 s), so the last passes shrink instead."""
    if settings.time_budget is None:
        return min(PASS_SPP, settings.spp - done_spp)
    if done_spp == 0:
        return BUDGET_PASS_SPP
    left = settings.time_budget - elapsed
    fit = int(BUDGET_FIT * left / max(spp_time, 1e-9))
    want = int(0.1 * settings.time_budget / max(spp_time, 1e-9))
    return max(0, min(PASS_SPP, fit, max(want, 1)))


def _run_pass(scene, settings, tracer, film, pass_i, m, W, H, batch, t_start, done_spp, n_paths,
              report, cancel, pool=None):
    """One pass of m samples per pixel, in batches; returns (paths traced so
    far, whether the time budget cut it short).

    Batch b of pass p draws everything from its own generator seeded with
    (seed, p, b) and is traced by its own fork of `tracer`, so batches are
    independent and may run on the threads of `pool` (embreex and most
    NumPy loops release the GIL). They are splatted in batch order, so the
    image is bit-identical for any thread count. Only the calling thread
    calls `cancel` and `report` (front ends' callables may not be
    thread-safe); workers stop at their next bounce when it says so."""
    n_pix = W * H
    total = n_pix * m
    budget = settings.time_budget
    starts = range(0, total, batch)

    def work(b_i, worker_cancel):
        start = starts[b_i]
        rng = np.random.default_rng([int(settings.seed) & 0xFFFFFFFF, pass_i, b_i])
        j = np.arange(start, min(start + batch, total))
        pixel = j // m
        sub = pixel_offsets(rng, j % m, m)
        u = ((pixel % W) + sub[:, 0]) / W
        v = ((pixel // W) + sub[:, 1]) / H
        o, d, tmax = scene.camera.rays(u, v)
        t = tracer.fork()
        t.strata = PixelStrata(pixel, j % m, m, settings.seed, pass_i) if m > 1 else None
        acc = t.trace(o, d, np.asarray(tmax, np.float64).copy(), rng, worker_cancel)
        return pixel, acc, t.rays, t.shadow_rays

    def finish(b_i, res):
        nonlocal n_paths
        pixel, acc, rays, shadow = res
        film.splat(pixel, acc)
        tracer.rays += rays
        tracer.shadow_rays += shadow
        n_paths += len(pixel)
        if budget is not None:
            report((time.perf_counter() - t_start) / budget)
        else:
            report((done_spp * n_pix + starts[b_i] + len(pixel)) / (settings.spp * n_pix))

    batches = ordered(len(starts), work, pool, cancel,
                      lambda: budget is not None and done_spp > 0
                      and time.perf_counter() - t_start > budget)
    for b_i, res in batches:
        finish(b_i, res)
    return n_paths, batches.aborted


def render_pt(scene, settings, progress=None, cancel=None, preview=None):
    t_start = time.perf_counter()
    W = max(1, int(round(scene.width * settings.resolution_scale)))
    H = max(1, int(round(scene.height * settings.resolution_scale)))
    caster, geom = _geometry(scene, settings.threads)
    tracer = _Tracer(scene, settings, caster, geom)
    film = Film(W, H)
    batch = max(1, int(settings.batch_pixels))
    last_progress = [0.0]
    previews = PreviewThrottle(preview)

    def report(frac):
        if progress is None:
            return
        now = time.perf_counter()
        if now - last_progress[0] >= PROGRESS_EVERY or frac >= 1.0:
            last_progress[0] = now
            progress(float(min(max(frac, 0.0), 1.0)), "rendering")

    report(0.0)
    done_spp = 0
    n_paths = 0
    spp_time = 0.0   # seconds per sample per pixel, from the last pass
    pass_i = -1
    n_threads = settings.n_threads
    pool = (concurrent.futures.ThreadPoolExecutor(n_threads, thread_name_prefix="volcache-pt")
            if n_threads > 1 else None)
    try:   # the thread pools are shut down however the render ends
        while True:
            m = _next_pass_spp(settings, done_spp, time.perf_counter() - t_start, spp_time)
            if m <= 0:
                break
            if pass_i >= 0:   # another pass follows: show the finished ones
                previews.after_pass(film)
            pass_i += 1
            t_pass = time.perf_counter()
            n_paths, aborted = _run_pass(
                scene, settings, tracer, film, pass_i, m, W, H, batch, t_start, done_spp,
                n_paths, report, cancel, pool)
            if aborted:
                film.discard_pass()
                break
            film.end_pass()
            done_spp += m
            spp_time = (time.perf_counter() - t_pass) / m
    finally:
        if pool is not None:
            pool.shutdown(wait=True)
        close = getattr(caster, "close", None)
        if close is not None:
            close()
    elapsed = time.perf_counter() - t_start
    report(1.0)
    rays = tracer.rays + tracer.shadow_rays
    stats = {
        "method": "pt",
        "spp": done_spp,
        "width": W,
        "height": H,
        "time": elapsed,
        "paths": n_paths,
        "rays": rays,
        "extension_rays": tracer.rays,
        "shadow_rays": tracer.shadow_rays,
        "rays_per_second": rays / elapsed if elapsed > 0 else 0.0,
        "samples_per_second": n_paths / elapsed if elapsed > 0 else 0.0,
        "seed": settings.seed,
        "threads": settings.n_threads,
    }
    return RenderResult(layers=film.layers(), stats=stats, warnings=list(scene.warnings))
