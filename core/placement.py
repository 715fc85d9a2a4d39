"""Lazy placement of cache records, driven by the render's own rays (issue 4).

    params = resolve_params(scene, settings, width, height)
    placer = Placer(scene, params, caster, geom, seed, loaded={"single": Records, ...})
    placer.cover(points, cancel)          # until every point is covered
    placer.records()                      # {"single": Records, "multiple": Records}
    placer.cache("single")                # RadianceCache (records + index)

Two caches, "single" and "multiple" scattering (METHOD.md "What a cache record
holds"), each with its own error threshold and its own records; one estimator
batch computes a point's records for both (`core/estimator.py`).

Placement, per batch of medium points (the march points of a batch of the
render's camera rays, `integrators/cached.py`):
1. the points no record of a cache covers (interpolation weight 0) are
   pending for that cache;
2. a well-spread subset of the pending points is picked by a voxel grid:
   each pending point has a scale h (a rung of the ladder r_max 2^-k, down to
   r_min); in each cell of side h the point nearest the cell's centre is the
   representative (deterministic, no random numbers);
3. the representatives' records are estimated in one vectorised estimator
   batch (both caches where both need a record, the cheaper single-only
   estimator where only the single cache does), given valid regions by the
   method's metric, clipped at light surfaces (single cache,
   `clip_at_lights`), checked against their neighbours
   (`consistency_scales`, which may shrink older records too), and inserted;
4. a pending point still uncovered gets the scale of the record its cell
   produced (the ladder rung at or below that record's shortest radius, and
   at most h/2), so the next round places records as dense as the records
   that region turned out to need; 1-4 repeat until nothing is pending.
Every representative is covered by its own record, so each round covers at
least one point per occupied cell and the loop ends; `MAX_ROUNDS` is a guard.
Everything is deterministic for a given seed (estimator seeds derive from
(seed, call, round, chunk)).

Metrics (`METHOD_METRICS`):
- cache2-aniso: second-order, ellipsoids (`valid_region.second_order_regions`,
  axis ratio capped at `max_ratio`); cache2-iso: the sphere of the smallest
  radius; the occlusion-aware ∇L is stored for extrapolation.
- cache1 (Jarosz et al. 2008): R = tolerance · L / |∇L| with the
  occlusion-unaware gradient (`baseline_grad`), which is also the gradient
  the records extrapolate with; isotropic; the same clamps and floor.

Error thresholds. For cache1 the user's value is the dimensionless
tolerance of Jarosz 2008 (0.25 single, 0.75 multiple in their figures).
For cache2, ε is an integrated error (relative error × volume, units of
length³, valid_region's docstring); the user's ε is normalised by the scene:
ε = ε_user · (diag / 10)³ with diag the diagonal of `Scene.bounds()`
(diag / 10 is the default r_max). With that scale a record of radius r_max
has relative extrapolation error ≈ (15 / 8π) ε_user ≈ 0.6 ε_user at its
boundary (e_boundary = |λ| R² / 2L and R⁵ = 15 L ε / 4π|λ|), and records of
radius r have 0.6 ε_user (r_max / r)³: the budget is integrated, so small
records may err more, relatively, over their small volume.

Absolute error floor. In full umbra L = ∇L = HL = 0 and a relative
criterion gives r_min (valid_region), so shadows would cost the most
records. The metric therefore sees L' = max(L, floor) (luminance; added
equally to the three channels) with floor = `floor` × the mean luminance of
the cache's records so far (this batch included): the error allowed where
the light is dim is `floor` × typical L × ε, an absolute error. The stored L
is the estimate itself. A cache whose records are all black gets r_max.

Curvature floor (cache2). The proxy's Hessian is a point estimate that
misses what its sphere grid cannot resolve: a light spanning less than a few
grid cells (statues' key light is under one cell at 256 directions, the
patio's sun at any affordable count), changes beyond the grid's reach. Where
it reports |λ| ≈ 0 the metric would give r_max at any ε, and the cache would
not converge as ε → 0. So |λ| is taken as at least L' / ℓ² (ℓ = diag / 10),
which caps every radius at r_cap = (15 ε ℓ² / 4π)^(1/5) = ℓ (1.19 ε_user)^(1/5)
(0.79 ℓ at ε_user = 0.25, 0.41 ℓ at 0.01). cache1's occlusion-unaware
gradient has no such blindness (each sample's own gradient), so it keeps
r_max.

Neighbour check (`consistency_scales`, all methods). A dark record
(luminance below the floor) got its region from the floor, not from what it
knows, and cannot see the light that starts some way off; a lit record next
to an umbra cannot see the umbra. Overlapping dark/lit pairs must agree
(luminances within `tau` = 50% of the larger) at a point both cover; where
they do not, both shrink until that point is outside, and the next rounds
fill the gap with new records. It refines down to r_check, the radius whose
whole ball may be wrong within the budget: (3 ε / 4π)^(1/3) for cache2,
tolerance × ℓ for cache1, so it too goes to 0 with ε. Lit/lit pairs are left
to the metric. Measured (40x30, 4 spp, 256 directions, default ε, single
cache against a 2048-spp path-traced reference): fog_box 445 records and
VolumeSingle mean 1.32, block error 18% without the check, 769 records,
1.015 and 2.4% with it; statues 268 records, 0.99 and 9.9% without, 1435,
1.009 and 5.1% with. (Before the light clipping the same fog_box cache was
0.72: black records above the one-sided lamp reached under it.)

Light clipping (`clip_at_lights`, single cache). Rays pass through lights,
and the in-scattered radiance jumps at an area light's polygon (its dark
back) and at a sphere light's surface (the uniform, 4π-lit inside, where a
record has ∇L = HL = 0): no region may cross one. world_fog's sphere light
made VolumeSingle 5.9x too bright without it, 1.01 with it. `light_clip`
(a fraction, default 1: up to the light) holds the longest axis to that
fraction of the distance instead: next to a lamp the light falls off
convexly, and the first-order extrapolation across a region as large as
its distance to the lamp is well under it (statues' glow 5% dark at 400x300;
docs/cache.md §12). The second-order metric does not stop it: its error is
integrated over the region, and near a lamp it allows regions larger than
the distance to the lamp.

Near lights (`near_lights`, single cache, `near_light` δ per light; by
default sized per light by `auto_shell`, 0: off). Clipped regions are as
small as their distance to the light, so without more the shell around a
lamp in the fog is tiled by ever smaller records (statues at 200x150: 1,402
of 1,718 single records sized by the clip). Points closer than δ to a
light's surface are never pending for the single cache: the renderer
samples the lamps there (`nee.single_scattering`), and the neighbour check
ignores disagreements at midpoints inside the shell, where no lookup uses
the records. `auto_shell` makes δ the distance out to which the method's
own regions would be sized by the clip (`core/light_shell.py`).
docs/cache.md §12 and §14 have the measurements.

Gradient bound (cache2, off by default: `gradient_bound` / `grad_bound` κ).
The second-order metric trusts the gradient; where the proxy's gradient is
noisy (multiple-scattering records a few cm above a sunlit, slatted floor:
the patio's median |∇L| R / L is 4 at their region's edge, up to 9) the
extrapolation swings by several L. κ limits every axis to κ L / |∇L · e_i|.
Measured at 100x75, 16 spp, against Cycles (volume light RMSE / mean ratio):
patio 9.5e-3 / 1.056 off, 7.0e-3 / 1.038 at κ = 1, 6.2e-3 / 1.018 at
κ = 0.5 (31 -> 94 -> 384 multiple records); statues 9.9e-3 / 1.007 off,
1.04e-2 / 1.016 at κ = 1 (1.9x the records, 1.6x the time) and 1.55e-2 at
κ = 0.5 (5.5x the time). It helps where gradients are noisy and costs where
they are good, so it stays an option.

Peak cap on the stored gradients (cache2, on: `peak_cap`). A record's
first-order extrapolation keeps rising over its whole region, while its own
quadratic model L + ∇L·d + dᵀHd/2, where concave along ∇L (λ_u = uᵀHu < 0,
u = ∇L/|∇L|), rises by at most |∇L|²/(2|λ_u|). The integrated budget lets
regions grow well past that peak (e at the boundary ≈ 0.6 ε_user (r_max/R)³,
above 1 for the patio's multiple records), and then the extrapolation is too
bright on both sides of the record, because a concave error has one sign:
the patio's multiple cache was 1.11 of Cycles' Volume Indirect, with its
first-order terms adding +12% to the zero-order interpolation (+0.23 L
where the true change was +0.08 L, sampled lookups against estimates at 1024
directions), and its gradients along ∇L 1.3-2.6x central differences of the
estimator's value at 7 of 9 points. So the stored gradient (all channels, one factor) is
scaled until its largest first-order change over the region, |R Aᵀ ∇L|,
equals that rise (`valid_region.peak_cap`, luminance); radii are unchanged.
The record's own Hessian is the evidence, so records whose quadratic is flat
or convex along ∇L keep their gradients, and single-scattering records (whose
proxy misses lights under a grid cell) are in practice never capped. 100x75,
16 spp, 256 directions, ε 0.25/0.75, seeds 1-3, against Cycles 1024 spp with
the volume passes split: patio VolumeMultiple 1.106/1.111/1.116 -> 1.013/
1.006/1.034 of Volume Indirect, volume RMSE 7.8/11.2/7.7e-3 -> 6.7/8.3/
7.2e-3 (42 of 87 multiple records capped, median factor 0.11, seed 1);
statues 1.13/1.71/1.45e-2 -> 1.02/1.71/1.46e-2 (132 of 399 capped), same
records and time; fog_box (seed 2) multiple 1.069 -> 1.039.

Multiple gradients (`multiple_gradient`, RenderSettings' default 0.5; 1: the
paper's). The multiple cache's stored ∇L (every method's: cache1's baseline
gradient too, so the comparison stays fair) is scaled by this factor after
its region is sized; it extrapolates L_i + f ∇L_i · (x − x_i). One
estimate of the multiple-scattering gradient is too noisy, and too steep
next to the medium's walls and surfaces, for the regions it is extrapolated
over: with the full gradient the multiple cache is 4-8% bright on the
sample scenes at any ε or direction count measured, and f = 0.5 lowers its
RMSE by 31-36% on statues, patio and fog_box (11% on world_fog) and its
excess (patio +4.8 -> +1.4%, fog_box +8.3 -> +5.6%; docs/cache.md §7 item 9). The regions are the metric's, from the full
estimate; the single cache is untouched.

Radius limits. r_max = diag / 10 (valid_region.default_radius_limits).
r_min defaults to the larger of diag / 2000 and the footprint of one pixel
at the distance from the camera to the centre of the scene's bounds: a
region smaller than a pixel shows no detail a pixel could, and r_min sets
the record count where light changes sharply (shadow edges).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .cache_index import CacheIndex
from .errors import Cancelled, SceneError
from .interpolation import RadianceCache, extrapolate
from .light_shell import shell_distances
from .records import Records
from .sampling import rows
from .valid_region import (LUMA, default_radius_limits, first_order_regions, peak_cap,
                           second_order_regions)

CACHE_METHODS = ("cache1", "cache2-iso", "cache2-aniso")
CACHES = ("single", "multiple")
# method -> (metric, anisotropic)
METHOD_METRICS = {"cache1": ("first-order", False), "cache2-iso": ("second-order", False),
                  "cache2-aniso": ("second-order", True)}
EPS_LENGTH = 0.1          # ε = ε_user (EPS_LENGTH · diag)³ for the second-order metric
DEFAULT_FLOOR = 0.05      # absolute error floor, fraction of the cache's mean luminance
DEFAULT_MAX_RATIO = 10.0  # anisotropic axis-ratio cap
DEFAULT_GRAD_BOUND = None  # second order: radii <= kappa L / |grad L . e_i| if set (docstring)
DEFAULT_TAU = 0.5         # neighbour check: relative disagreement that shrinks records
MAX_ROUNDS = 64           # guard on placement rounds per batch of points
COVERAGE_CHUNK = 1 << 16  # points per coverage query
INDEX_CHUNK = 1 << 13     # points per index query chunk in placement (docs/cache.md §4: 2^15 measured, not better)
LIGHT_CLIP_FLOOR = 16.0   # light clipping may shrink records down to r_min / 16


@dataclass
class CacheParams:
    """Everything placement needs, resolved from RenderSettings and the scene."""

    method: str
    metric: str
    anisotropic: bool
    eps_user: dict
    eps: dict                # per cache: absolute ε (second-order) or tolerance (first-order)
    r_min: float
    r_max: float
    max_ratio: float = DEFAULT_MAX_RATIO
    grad_bound: float | None = DEFAULT_GRAD_BOUND
    peak_cap: bool = True     # second order: gradients capped at their quadratic's peak (docstring)
    floor: float = DEFAULT_FLOOR
    tau: float = DEFAULT_TAU
    midpoint: bool = True
    dark: float = 1.0         # a record is dark below this fraction of the floor
    r_check: dict = field(default_factory=dict)   # per cache: smallest radius the neighbour check sets
    r_cap: dict = field(default_factory=dict)     # per cache: largest radius (curvature floor)
    directions: int = 1024
    steps: int = 16
    light_samples: int = 32
    weight_kind: str = "smooth"
    threads: int = 0
    diag: float = 1.0
    near_light: tuple = ()    # single cache, per light: no records this close to it (`near_lights`)
    light_clip: float = 1.0   # single cache: regions reach at most this fraction of the distance to a light
    outline_fill: bool = False  # second order: the estimator's `outline_fill` (docs/cache.md §13)
    multiple_gradient: float = 1.0  # multiple cache: stored gradients x this (module docstring)

    @property
    def shell(self):
        """The largest near-light distance over the lights (0: no shell)."""
        return max(self.near_light, default=0.0)

    def ladder(self):
        """Cell sizes of the thinning grid: r_max, r_max/2, ... down to r_min,
        then on down to the light clipping's floor (only records clipped at a
        light are that small, and only their cells use those rungs)."""
        lo = self.r_min / LIGHT_CLIP_FLOOR
        k = int(np.floor(np.log2(self.r_max / lo))) if self.r_max > lo else 0
        h = self.r_max * 0.5 ** np.arange(k + 1)
        if h[-1] > lo * (1 + 1e-12):
            h = np.append(h, lo)
        return h


def scene_diagonal(scene):
    lo, hi = scene.bounds()
    return float(np.linalg.norm(np.asarray(hi, float) - np.asarray(lo, float)))


def pixel_footprint(scene, width):
    """Width of one pixel at the distance from the camera to the centre of the
    scene's bounds (the frame spans x0..x1 at depth 1)."""
    lo, hi = scene.bounds()
    c = 0.5 * (np.asarray(lo, float) + np.asarray(hi, float))
    cam = scene.camera
    depth = abs(float((c - cam.position) @ -cam.rotation[:, 2]))
    x0, x1 = cam.frame[:2]
    return depth * abs(x1 - x0) / max(int(width), 1)


def resolve_params(scene, settings, width, height):
    """CacheParams for a render of `width` x `height` pixels."""
    method = settings.method
    if method not in METHOD_METRICS:
        raise SceneError(f"method '{method}' is not a cache method ({', '.join(CACHE_METHODS)})")
    metric, aniso = METHOD_METRICS[method]
    diag = scene_diagonal(scene)
    d_min, d_max = default_radius_limits(*scene.bounds())
    r_max = float(settings.radius_max) if settings.radius_max else d_max
    r_min = float(settings.radius_min) if settings.radius_min else None
    if r_min is None:
        r_min = max(d_min, pixel_footprint(scene, width))
        r_min = min(r_min, r_max)
    if not (0 < r_min <= r_max < np.inf):
        raise SceneError(f"cache radii: Min Radius ({r_min:g}) must be > 0 and not above "
                         f"Max Radius ({r_max:g})")
    eps_user = {"single": float(settings.eps_single), "multiple": float(settings.eps_multiple)}
    for k, v in eps_user.items():
        if not v > 0:
            raise SceneError(f"the {k}-scattering cache error (eps_{k}) must be > 0, got {v:g}")
    if metric == "second-order":
        scale = (EPS_LENGTH * diag) ** 3
        eps = {k: v * scale for k, v in eps_user.items()}
    else:
        eps = dict(eps_user)
    # the neighbour check refines a lit/dark boundary down to the radius whose
    # whole region may be wrong within the budget: volume = ε (second order),
    # tolerance x diag / 10 (first order)
    if metric == "second-order":
        r_check = {k: (3.0 * v / (4.0 * np.pi)) ** (1.0 / 3.0) for k, v in eps.items()}
    else:
        r_check = {k: v * EPS_LENGTH * diag for k, v in eps.items()}
    r_check = {k: float(min(max(v, r_min), r_max)) for k, v in r_check.items()}
    # second order: a curvature floor |λ| >= L' / ℓ², ℓ = EPS_LENGTH diag, caps
    # every radius at (15 ε ℓ² / 4π)^(1/5) (module docstring)
    ell = EPS_LENGTH * diag
    if metric == "second-order":
        r_cap = {k: (15.0 * v * ell * ell / (4.0 * np.pi)) ** 0.2 for k, v in eps.items()}
    else:
        r_cap = {k: r_max for k in eps}
    r_cap = {k: float(min(max(v, r_min), r_max)) for k, v in r_cap.items()}
    params = CacheParams(method=method, metric=metric, anisotropic=aniso, eps_user=eps_user,
                       eps=eps, r_min=r_min, r_max=r_max, r_check=r_check, r_cap=r_cap,
                       max_ratio=float(getattr(settings, "max_ratio", DEFAULT_MAX_RATIO)),
                       grad_bound=getattr(settings, "gradient_bound", DEFAULT_GRAD_BOUND),
                       peak_cap=bool(getattr(settings, "peak_cap", True)),
                       floor=float(getattr(settings, "error_floor", DEFAULT_FLOOR)),
                       directions=int(settings.directions), steps=int(settings.record_steps),
                       weight_kind=getattr(settings, "cache_weight", "smooth"),
                       threads=int(settings.threads), diag=diag,
                       light_clip=float(getattr(settings, "light_clip", 1.0)),
                       outline_fill=bool(getattr(settings, "outline_fill", False)),
                       multiple_gradient=float(getattr(settings, "multiple_gradient", 1.0)))
    near = getattr(settings, "near_light", 0.0)     # RenderSettings' default: None, per light
    if near is None:
        params.near_light = auto_shell(scene, params)
    else:
        params.near_light = (float(near),) * len(scene.lights)
    return params


def auto_shell(scene, params):
    """Per light: the near-light shell where the method's own regions would
    be sized by the light clip, not by its metric (`core/light_shell.py`)."""
    def radii_of(L, grad, hess):
        return regions(params, L, grad, hess, "single")[1]

    def distance(light, x):
        return light_distance(light, x)[1]     # no bound: every point, in order

    r_hi = params.r_max if params.metric == "first-order" else params.r_cap["single"]
    return shell_distances(scene, radii_of, params.light_clip, params.r_min / LIGHT_CLIP_FLOOR,
                           r_hi, distance)


# --------------------------------------------------------------------------- regions

def metric_L(L, floor_lum):
    """L with its luminance raised to at least `floor_lum` (the same amount
    added to every channel: the luminance weights sum to 1)."""
    lum = L @ LUMA
    return L + np.maximum(floor_lum - lum, 0.0)[:, None]


def make_records(params, positions, est, floor_lum, which):
    """Records of one cache from a CacheEstimate `est` at `positions`, with
    the method's valid regions. Records with non-finite values are dropped;
    returns (Records, kept mask)."""
    L, hess = est.L, est.hess
    grad = est.baseline_grad if params.metric == "first-order" else est.grad
    ok = (np.isfinite(L).all(axis=1) & np.isfinite(grad.reshape(len(L), -1)).all(axis=1)
          & np.isfinite(hess.reshape(len(L), -1)).all(axis=1))
    if not ok.all():
        L, grad, hess, positions = L[ok], grad[ok], hess[ok], positions[ok]
    axes, radii = regions(params, metric_L(L, floor_lum), grad, hess, which)
    if params.metric == "second-order" and params.peak_cap:
        # the stored gradient's rise over the region <= its own quadratic's peak rise
        s = peak_cap(axes, radii, np.einsum("c,nci->ni", LUMA, grad),
                     np.einsum("c,ncij->nij", LUMA, hess))
        grad = grad * s[:, None, None]
    if which == "multiple" and params.multiple_gradient != 1.0:
        # the multiple cache's gradients are shrunk (module docstring, "Multiple
        # gradients"); regions were sized above with the full estimate
        grad = grad * params.multiple_gradient
    return Records(position=positions, L=L, grad=grad, hess=hess, axes=axes, radii=radii), ok


def regions(params, Lm, grad, hess, which):
    """The method's valid regions (axes, radii) of cache `which` for metric
    radiance Lm (N, 3) (`metric_L`), its gradient (N, 3, 3) (the baseline's
    for the first-order metric) and Hessian (N, 3, 3, 3)."""
    eps = params.eps[which]
    if params.metric == "first-order":
        return first_order_regions(Lm, grad, eps, params.r_min, params.r_max)
    return second_order_regions(Lm, hess, eps, params.r_min, params.r_cap[which],
                                anisotropic=params.anisotropic, max_ratio=params.max_ratio,
                                grad=grad, kappa=params.grad_bound)


# --------------------------------------------------------------------------- thinning

def thin(points, h, origin):
    """Voxel-grid thinning: points (n, 3) with cell sizes h (n,) (rungs of a
    ladder, so equal sizes share a grid). Returns (rep, group): the indices of
    one representative per occupied cell (the point nearest the cell centre,
    ties to the lower index) and each point's cell number (index into rep)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    q = (points - origin) / h[:, None]
    cell = np.floor(q).astype(np.int64)
    d2 = ((q - cell - 0.5) ** 2).sum(axis=1)
    hk = np.unique(h, return_inverse=True)[1]
    order = np.lexsort((np.arange(n), d2, cell[:, 2], cell[:, 1], cell[:, 0], hk))
    key = np.stack([hk[order], cell[order, 0], cell[order, 1], cell[order, 2]], axis=1)
    new = np.ones(n, bool)
    new[1:] = (key[1:] != key[:-1]).any(axis=1)
    rep = order[new]
    group = np.empty(n, np.int64)
    group[order] = np.cumsum(new) - 1
    return rep, group


def _seed(*parts):
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


# --------------------------------------------------------------------------- light surfaces

def light_distance(light, x, within=np.inf):
    """Distance from points x (n, 3) to the surface of one light rays pass
    through (an area light's polygon, bounded by its rectangle; a sphere
    light's or soft point light's sphere): (indices, distances) of the
    points that may be closer than `within` to it (a bounding-sphere test
    first: march points are millions), or None for a light without such a
    surface."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    if light.kind == "area":
        u, v = np.asarray(light.u_axis, float), np.asarray(light.v_axis, float)
        lu, lv = np.linalg.norm(u), np.linalg.norm(v)
        if not (lu > 0 and lv > 0):
            return None
        bound = 0.5 * np.hypot(lu, lv)
    elif light.kind in ("sphere", "soft_point"):
        # a soft point light's disk faces x, so its nearest point is the
        # centre; its sphere is the scale of its near field all the same
        # (world_fog, its lamp made soft, 80x60, eps 0.1: VolumeSingle 12%
        # bright about the lamp with the centre, 4% with the sphere)
        bound = float(light.radius)
    else:
        return None
    i, q = _near_bound(x, light.position, bound + within)
    if light.kind == "area":
        a = np.clip(q @ (u / lu), -lu / 2, lu / 2)
        b = np.clip(q @ (v / lv), -lv / 2, lv / 2)
        dist = np.linalg.norm(q - a[:, None] * (u / lu) - b[:, None] * (v / lv), axis=1)
    else:
        dist = np.abs(np.linalg.norm(q, axis=1) - bound)
    return i, dist


def light_distances(scene, x, within=np.inf):
    """Distance from points x (n, 3) to the nearest surface of a light rays
    pass through (`light_distance`), inf without such lights. With `within`,
    points farther than that from every light may get inf instead of their
    distance."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    out = np.full(len(x), np.inf)
    for light in scene.lights:
        got = light_distance(light, x, within)
        if got is not None:
            out[got[0]] = np.minimum(out[got[0]], got[1])
    return out


def _near_bound(x, centre, r):
    """Indices of the points x within r of centre (all of them for r = inf),
    and their offsets from it."""
    c = np.asarray(centre, np.float64)
    if not np.isfinite(r):
        return np.arange(len(x)), x - c
    # per axis, offsets only for the points kept: every march point asks (2x
    # faster than offsetting all of them); the bound is only a pre-test
    d0 = x[:, 0] - c[0]
    d2 = d0 * d0
    for a in (1, 2):
        da = x[:, a] - c[a]
        da *= da
        d2 += da
    i = np.flatnonzero(d2 < r * r)
    return i, rows(x, i) - c


def near_lights(scene, x, distance):
    """Per point: closer than `distance` to the surface of a light rays pass
    through (`light_distance`): the single cache's near-light shell, which
    gets no records (module docstring, "Near lights"). `distance`: one for
    every light, or one per light of `scene.lights` (`CacheParams.near_light`);
    <= 0: no point is near that light."""
    x = np.asarray(x, np.float64).reshape(-1, 3)
    dist = np.broadcast_to(np.asarray(distance, np.float64), (len(scene.lights),))
    out = np.zeros(len(x), bool)
    for light, d in zip(scene.lights, dist):
        if not d > 0:
            continue
        got = light_distance(light, x, within=d)
        if got is not None:
            out[got[0][got[1] < d]] = True
    return out


def clip_at_lights(scene, rec, r_floor, fraction=1.0):
    """Shrink records (in place) whose region would reach a light's surface.
    Lights are transparent: a ray goes through an area light or into a
    sphere light and the in-scattered radiance jumps there (the dark back of
    a one-sided area light, the uniform 4π-lit inside of a sphere light),
    while a record's derivatives see nothing of it (the inside of a sphere
    light is flat). So no region may cross a light: its longest axis is kept
    below the distance to the nearest light surface, down to `r_floor`
    (below r_min: a region that crosses a lamp's plane by a fraction of r_min
    already draws a bright line where camera rays graze the lamp; fog_box at
    100x75 had pixels 7x too bright along its lamp's plane with r_min as
    the floor). `fraction` < 1 keeps the longest axis below that fraction of
    the distance: the light's fall-off is convex, and a first-order
    extrapolation across a region as large as the distance to the lamp is
    well below it (the light-clip paragraph of the module docstring).
    Returns the number of records shrunk."""
    if not len(rec):
        return 0
    d = float(fraction) * light_distances(scene, rec.position)
    cap = np.maximum(d, r_floor)
    s = np.minimum(1.0, cap / rec.radii[:, 2])
    s = np.maximum(s, np.minimum(1.0, r_floor / rec.radii[:, 0]))
    rec.radii *= s[:, None]
    return int((s < 1).sum())


# --------------------------------------------------------------------------- consistency

def _norm_dist(rec, ids, pts):
    """Ellipsoid-normalised distance |R^-1 A^T (p - x)| of points to records."""
    y = np.einsum("nji,nj->ni", rec.axes[ids], pts - rec.position[ids]) / rec.radii[ids]
    return np.sqrt((y * y).sum(axis=1))


def _extrap_lum(rec, ids, pts):
    """Luminance of the records `ids` extrapolated to `pts` (one point per id)
    as a lookup extrapolates them (`interpolation.extrapolate`'s clamp)."""
    return extrapolate(rec, np.arange(len(ids)), ids, pts) @ LUMA


_NEIGHBOURS = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])


def _hash_cells(q):
    """int64 keys of integer cell coordinates (N, 3) (21 bits per axis, offset)."""
    q = q + (1 << 20)
    return (q[:, 0] << 42) | (q[:, 1] << 21) | q[:, 2]


def sphere_pairs(pos, R, qi, tj):
    """Pairs (q, t), q in `qi`, t in `tj`, q != t, whose spheres (centres pos,
    radii R) overlap: |x_q - x_t| < R_q + R_t. Memory stays proportional to
    the pairs that are actually near. With levels l = floor(log2(R_top / R))
    (R in (R_top 2^-(l+1), R_top 2^-l]):
    - targets on the query's level or finer: a CacheIndex of the queries'
      spheres of radius 2 R_top 2^-l_q, queried with the target centres;
    - coarser targets: per level, a hash of their centres in cells of
      2 R_top 2^-l, where each finer query looks in its 27 neighbouring cells."""
    from .cache_index import CacheIndex
    qi, tj = np.asarray(qi, np.int64), np.asarray(tj, np.int64)
    e = np.zeros(0, np.int64)
    if not len(qi) or not len(tj):
        return e, e
    top = float(R.max())
    lvl = np.floor(np.log2(top / R) + 1e-12).astype(np.int64)
    reach = 2.0 * top * 2.0 ** -lvl.astype(float)           # >= 2 R on every level
    idx = CacheIndex(chunk=INDEX_CHUNK)
    idx.add(pos[qi], np.broadcast_to(np.eye(3), (len(qi), 3, 3)),
            np.repeat(reach[qi][:, None], 3, axis=1))
    pt, pq = idx.query(pos[tj])
    qa, ta = qi[pq], tj[pt]
    keep = lvl[ta] >= lvl[qa]
    qs, ts = [qa[keep]], [ta[keep]]
    origin = pos.min(axis=0)
    for lv in np.unique(lvl[tj]):
        q = qi[lvl[qi] > lv]
        if not len(q):
            continue
        members = tj[lvl[tj] == lv]
        size = 2.0 * top * 2.0 ** -float(lv)
        mk = _hash_cells(np.floor((pos[members] - origin) / size).astype(np.int64))
        order = np.argsort(mk, kind="stable")
        mk, members = mk[order], members[order]
        qc = np.floor((pos[q] - origin) / size).astype(np.int64)
        for off in _NEIGHBOURS:
            key = _hash_cells(qc + off)
            lo = np.searchsorted(mk, key, "left")
            cnt = np.searchsorted(mk, key, "right") - lo
            tot = int(cnt.sum())
            if not tot:
                continue
            first = np.cumsum(cnt) - cnt
            k = np.arange(tot) - np.repeat(first - lo, cnt)
            qs.append(np.repeat(q, cnt))
            ts.append(members[k])
    q, t = np.concatenate(qs), np.concatenate(ts)
    ok = (q != t) & (np.linalg.norm(pos[q] - pos[t], axis=1) < R[q] + R[t])
    return q[ok], t[ok]


def overlap_pairs(rec, first_new, involve=None):
    """Pairs (i, j), each unordered pair once, of records whose bounding
    spheres (longest radius) overlap, at least one of them new (id >=
    first_new); with `involve` (bool per record), only pairs where at least
    one record is flagged."""
    n = len(rec)
    R = rec.radii.max(axis=1)
    pos = rec.position
    new = np.arange(first_new, n)
    allr = np.arange(n)
    if involve is None:
        parts = [sphere_pairs(pos, R, new, allr)]
    else:
        flagged = np.nonzero(involve)[0]
        parts = [sphere_pairs(pos, R, new[involve[new]], allr),
                 sphere_pairs(pos, R, new[~involve[new]], flagged)]
    a = np.concatenate([np.maximum(*p) for p in parts])
    b = np.concatenate([np.minimum(*p) for p in parts])
    key = np.unique(a * n + b)
    return key // n, key % n


def consistency_scales(old, new, tau, floor_lum, r_min, midpoint=True, dark_lum=None,
                       ignore=None):
    """Neighbour check between the `new` records and all records (old + new),
    for pairs where one record is dark (luminance below `floor_lum`).

    A dark record (full umbra, the back of a one-sided emitter) has
    L = ∇L = HL = 0: its local model cannot see the light that starts some
    way off, and with the error floor it gets a large region that would
    spread darkness into lit fog; a lit record next to an umbra cannot see
    the umbra either (its proxy sees the occluder pass in front of the
    background, not of the light). So a dark record and a record whose
    regions overlap must agree: where one region holds the other's centre,
    its extrapolation there is compared with that record's value (and only
    it shrinks); otherwise both extrapolations are compared at the middle of
    the part of the segment between the centres that lies in both regions
    (and both shrink). They disagree when the larger luminance is above
    `floor_lum` and the two differ by more than `tau` times it; each record
    involved then shrinks (all its axes by one factor, its shortest axis kept
    >= r_min) until the test point is on its boundary. The points that lose
    coverage get records of their own in the next rounds, so lit/dark
    boundaries are refined down to the size the records need (or r_min).
    Pairs of lit records are left to the method's metric. `ignore(points)`
    -> bool marks the points where no lookup uses these records (the single
    cache's near-light shell, `near_lights`): a midpoint there is no test
    (the front and back of an area light disagree across it, which is what
    the shell is for). Returns scale factors <= 1 (s_old (n_old,), s_new (n_new,))."""
    n_old, n_new = len(old), len(new)
    s_all = np.ones(n_old + n_new)
    if n_new == 0 or n_old + n_new < 2:
        return s_all[:n_old], s_all[n_old:]
    rec = old.append(new) if n_old else new
    lum = rec.L @ LUMA
    dark = lum < (floor_lum if dark_lum is None else dark_lum)
    if not dark.any():
        return s_all[:n_old], s_all[n_old:]
    i, j = overlap_pairs(rec, n_old, involve=dark)
    xi, xj = rec.position[i], rec.position[j]
    if not len(i):
        return s_all[:n_old], s_all[n_old:]
    a_i = _norm_dist(rec, i, xj)              # where x_j lies in i's region
    a_j = _norm_dist(rec, j, xi)

    def bad(va, vb):
        top = np.maximum(va, vb)
        return (top > floor_lum) & (np.abs(va - vb) > tau * top)

    shrink_rec, shrink_s = [], []
    # each side of a pair: a record whose region holds its partner's centre
    # (a < 1) shrinks when its extrapolation there disagrees with the partner
    for a, me, other, x_other in ((a_i, i, j, xj), (a_j, j, i, xi)):
        k = np.nonzero(a < 1.0)[0]
        if len(k):
            b = bad(_extrap_lum(rec, me[k], x_other[k]), lum[other[k]])
            shrink_rec.append(me[k[b]])
            shrink_s.append(a[k[b]])
    with np.errstate(divide="ignore"):
        lo = np.maximum(0.0, 1.0 - 1.0 / a_j)
        hi = np.minimum(1.0, 1.0 / a_i)
    cC = (a_i >= 1.0) & (a_j >= 1.0) & (lo < hi) & midpoint
    if cC.any():
        k = np.nonzero(cC)[0]
        t = 0.5 * (lo[k] + hi[k])
        p = xi[k] + t[:, None] * (xj[k] - xi[k])
        b = bad(_extrap_lum(rec, i[k], p), _extrap_lum(rec, j[k], p))
        if ignore is not None:
            b &= ~ignore(p)
        kb = k[b]
        shrink_rec += [i[kb], j[kb]]
        shrink_s += [t[b] * a_i[kb], (1.0 - t[b]) * a_j[kb]]
    if shrink_rec:
        r = np.concatenate(shrink_rec)
        sc = np.concatenate(shrink_s) * (1.0 - 1e-6)
        np.minimum.at(s_all, r, sc)
    # keep the shortest axis >= r_min (records already at r_min stay)
    s_all = np.maximum(s_all, np.minimum(1.0, r_min / rec.radii[:, 0]))
    return s_all[:n_old], s_all[n_old:]


# --------------------------------------------------------------------------- placer

@dataclass
class PlacementStats:
    rounds: int = 0
    estimated_full: int = 0         # points estimated for both caches
    estimated_single: int = 0       # points estimated for the single cache only
    dropped_nonfinite: int = 0
    dropped_outside: int = 0
    uncovered: int = 0              # points left uncovered by the round guard
    coverage_queries: int = 0
    shrunk_new: int = 0             # new records shrunk by the neighbour check
    shrunk_old: int = 0             # older records shrunk by it
    clipped_at_lights: int = 0      # records shrunk so as not to cross a light
    near_light_points: int = 0      # points left to the renderer's NEE (`near_lights`)
    time_estimating: float = 0.0
    time_regions: float = 0.0
    time_coverage: float = 0.0
    estimator_rays: int = 0
    calls: int = 0
    new_records: dict = field(default_factory=lambda: {k: 0 for k in CACHES})

    def as_dict(self):
        d = dict(self.__dict__)
        d["new_records"] = dict(self.new_records)
        return d


class Placer:
    """The two caches and the machinery that fills them where points need it."""

    def __init__(self, scene, params, caster, geom, seed=0, loaded=None, estimators=None,
                 single_skip=(), pool=None, cache_single=True):
        """`single_skip`: LightSet indices of the lights the single cache
        leaves out (the renderer samples them along its camera rays: point,
        spot and, by default, sun lights; `EstimatorSettings.single_skip`).
        `pool`: an executor whose threads share the coverage queries.
        cache_single=False: no single-scattering records (the renderer
        estimates all of it directly)."""
        from .estimator import EstimatorSettings, RecordEstimator
        self.pool = pool
        self.scene = scene
        self.params = params
        self.geom = geom
        self.seed = int(seed)
        self.stats = PlacementStats()
        lo, _ = scene.bounds()
        self.origin = np.asarray(lo, np.float64)
        self.ladder = params.ladder()
        self.k_rmin = int(np.nonzero(self.ladder >= params.r_min * (1 - 1e-12))[0].max())
        if estimators is None:
            # cache1 extrapolates with the Jarosz gradient and sizes regions
            # by it: the occlusion-aware proxy would be work it never uses
            common = dict(directions=params.directions, steps=params.steps,
                          light_samples=params.light_samples, threads=params.threads,
                          proxy=params.metric != "first-order", outline_fill=params.outline_fill,
                          single_skip=tuple(single_skip))
            full = RecordEstimator(scene, EstimatorSettings(**common), caster=caster, geom=geom)
            single = RecordEstimator(scene, EstimatorSettings(multiple=False, **common),
                                     caster=caster, geom=geom)
            estimators = (full, single)
        self.est_full, self.est_single = estimators
        # the multiple cache exists only when a path may scatter again after
        # its first scatter (bounce limits), as the path tracer's layers
        self.active = ((["single"] if cache_single else [])
                       + (["multiple"] if self.est_full.multiple_allowed else []))
        self.rec = {k: Records.empty() for k in CACHES}
        self._rc = {k: None for k in CACHES}
        self.n_loaded = {k: 0 for k in CACHES}
        if loaded:
            for k in CACHES:
                r = loaded.get(k)
                if r is not None and len(r):
                    self.rec[k] = r
                    self.n_loaded[k] = len(r)
        # points per estimator call: its own internal batch, so a cancel is
        # seen between calls of about a second
        per_point = max(1, self.est_full.grid.n_dirs * params.steps)
        self.chunk = max(1, int(self.est_full.settings.batch // per_point))

    # ------------------------------------------------------------------ helpers
    def records(self):
        return dict(self.rec)

    def cache(self, k):
        """The RadianceCache (records + index) of cache k, built on first use
        and then kept in step: new records are added, shrunk ones shrunk."""
        if self._rc[k] is None:
            # every march point asks it whether it is covered: the coverage
            # grid over the scene answers most of them (core/coverage_grid.py)
            self._rc[k] = RadianceCache(self.rec[k], weight_kind=self.params.weight_kind,
                                        pool=self.pool, grid_bounds=self.scene.bounds(),
                                        chunk=INDEX_CHUNK)
        return self._rc[k]

    def _floor(self, which, new_L):
        """The luminance floor of the metric for a cache (module docstring)."""
        lum = np.concatenate([self.rec[which].L @ LUMA, new_L @ LUMA])
        typical = float(lum.mean()) if len(lum) else 0.0
        if not typical > 0:
            return 1.0   # an all-black cache: any positive floor gives r_max
        return self.params.floor * typical

    def _estimate(self, est, pts, call, rnd, tag, cancel):
        """Estimate in chunks of the estimator's batch (cancel between them)."""
        from .estimator import CacheEstimate
        P = len(pts)
        single, multiple = CacheEstimate.zeros(P), CacheEstimate.zeros(P)
        for ci, lo in enumerate(range(0, P, self.chunk)):
            if cancel is not None and cancel():
                raise Cancelled()
            hi = min(P, lo + self.chunk)
            r = est.estimate(pts[lo:hi], seed=_seed(self.seed, 0xCAC4E, call, rnd, tag, ci))
            self.stats.estimator_rays += int(r.stats.get("rays", 0))
            for cache, part in ((single, r.single), (multiple, r.multiple)):
                for name in ("L", "grad", "hess", "baseline_grad"):
                    getattr(cache, name)[lo:hi] = getattr(part, name)
        return single, multiple

    def _near_light(self, k):
        """The near-light shell test of cache k (`near_lights`), or None."""
        if k != "single" or not self.params.shell > 0:
            return None
        return lambda p: near_lights(self.scene, p, self.params.near_light)

    def _uncovered(self, pts, cache):
        """Per point: no record of `cache` has a positive weight there."""
        t = time.perf_counter()
        out = np.ones(len(pts), bool)
        if len(cache):
            for lo in range(0, len(pts), COVERAGE_CHUNK):
                out[lo:lo + COVERAGE_CHUNK] = ~cache.covered(pts[lo:lo + COVERAGE_CHUNK])
        self.stats.coverage_queries += len(pts)
        self.stats.time_coverage += time.perf_counter() - t
        return out

    def _gather(self, k, want, ests):
        """This cache's estimates for the representatives `want`, sorted by point."""
        from .estimator import CacheEstimate
        idx_parts, est_parts = [], []
        for tag, (idx, (es, em)) in ests.items():
            e = es if k == "single" else em
            sel = np.nonzero(np.isin(idx, want))[0]
            if len(sel):
                idx_parts.append(idx[sel])
                est_parts.append((e, sel))
        order = np.concatenate(idx_parts)
        cat = {n: np.concatenate([getattr(e, n)[s] for e, s in est_parts])
               for n in ("L", "grad", "hess", "baseline_grad")}
        srt = np.argsort(order, kind="stable")
        return order[srt], CacheEstimate(**{n: v[srt] for n, v in cat.items()})

    # ------------------------------------------------------------------ public
    def cover(self, points, cancel=None, only=None):
        """Place records until every point (n, 3) is covered by both caches
        (the points must lie in the medium). only: {cache: mask (n,)}, the
        points that cache must cover (default all; the renderer looks the
        multiple cache up at a share of the march points). Returns the
        number of new records per cache."""
        from .estimator import CacheEstimate
        x = np.asarray(points, np.float64).reshape(-1, 3)
        call = self.stats.calls
        self.stats.calls += 1
        added = {k: 0 for k in CACHES}
        if not len(x):
            return added
        never = {k: np.zeros(len(x), bool) for k in self.active}
        for k, mask in (only or {}).items():
            if k in never:
                never[k] = ~np.asarray(mask, bool).reshape(len(x))
        near = self._near_light("single")
        if near is not None and "single" in never:
            shell = near(x)                    # the renderer's NEE takes them
            self.stats.near_light_points += int((shell & ~never["single"]).sum())
            never["single"] |= shell
        pend, scale = {}, {}
        for k in self.active:
            cand = np.flatnonzero(~never[k])
            pend[k] = cand[self._uncovered(x[cand], self.cache(k))]
            scale[k] = np.zeros(len(x), np.int64)      # ladder rung per point
        rnd = 0
        while any(len(v) for v in pend.values()):
            if rnd >= MAX_ROUNDS:
                self.stats.uncovered += int(sum(len(v) for v in pend.values()))
                break
            if cancel is not None and cancel():
                raise Cancelled()
            self.stats.rounds += 1
            reps, groups = {}, {}
            for k in self.active:
                r, g = thin(x[pend[k]], self.ladder[scale[k][pend[k]]], self.origin)
                reps[k], groups[k] = pend[k][r], g
            rep_m = np.unique(reps["multiple"]) if "multiple" in reps else np.zeros(0, np.int64)
            rep_s_only = (np.setdiff1d(reps["single"], rep_m) if "single" in reps
                          else np.zeros(0, np.int64))
            t0 = time.perf_counter()
            ests = {}
            for tag, est, idx in ((0, self.est_full, rep_m), (1, self.est_single, rep_s_only)):
                if len(idx):
                    ests[tag] = (idx, self._estimate(est, x[idx], call, rnd, tag, cancel))
            self.stats.time_estimating += time.perf_counter() - t0
            self.stats.estimated_full += len(rep_m)
            self.stats.estimated_single += len(rep_s_only)
            t0 = time.perf_counter()
            for k in self.active:
                want = reps[k]
                if not len(want):
                    continue
                order, est = self._gather(k, want, ests)
                # a point the estimator finds outside the medium (a container's
                # boundary, to rounding) would give an all-zero record: skip it
                inside = self.geom.inside(x[order])
                self.stats.dropped_outside += int((~inside).sum())
                never[k][order[~inside]] = True
                order = order[inside]
                est = CacheEstimate(est.L[inside], est.grad[inside], est.hess[inside],
                                    est.baseline_grad[inside])
                floor_lum = self._floor(k, est.L)
                rec, ok = make_records(self.params, x[order], est, floor_lum, k)
                self.stats.dropped_nonfinite += int((~ok).sum())
                made = order[ok]                      # points that got a record (sorted)
                if k == "single":   # multiple scattering is continuous across lights
                    self.stats.clipped_at_lights += clip_at_lights(
                        self.scene, rec, self.params.r_min / LIGHT_CLIP_FLOOR,
                        self.params.light_clip)
                old_shrunk = False
                if len(rec):
                    s_old, s_new = consistency_scales(self.rec[k], rec, self.params.tau,
                                                      floor_lum, self.params.r_check[k],
                                                      self.params.midpoint,
                                                      self.params.dark * floor_lum,
                                                      ignore=self._near_light(k))
                    if (s_new < 1).any():
                        rec.radii *= s_new[:, None]
                        self.stats.shrunk_new += int((s_new < 1).sum())
                    if (s_old < 1).any():
                        ids = np.nonzero(s_old < 1)[0]
                        shrunk = self.rec[k].subset(ids)     # their regions before shrinking
                        self.rec[k].radii *= s_old[:, None]
                        self.stats.shrunk_old += len(ids)
                        old_shrunk = True
                        if self._rc[k] is not None:
                            self._rc[k].shrink(ids, self.rec[k].radii[ids])
                    self.rec[k] = self.rec[k].append(rec)
                    if self._rc[k] is not None:
                        self._rc[k].add(rec)
                    added[k] += len(rec)
                    self.stats.new_records[k] += len(rec)
                # new scale of the pending points: the rung at or below their
                # cell's record's shortest radius, and at least one rung finer
                p, g = pend[k], groups[k]
                rg = np.full(len(want), np.inf)
                if len(made):
                    pos = np.minimum(np.searchsorted(made, want), len(made) - 1)
                    has = made[pos] == want
                    rg[has] = rec.radii[pos[has], 0]
                rmin = rg[g]
                with np.errstate(divide="ignore"):
                    rung = np.ceil(np.log2(self.params.r_max / rmin) - 1e-9)
                rung = np.where(np.isfinite(rung), rung, 0).astype(np.int64)
                # cells finer than r_min only under records clipped at a light
                finer = np.clip(np.maximum(scale[k][p] + 1, rung), 0, len(self.ladder) - 1)
                scale[k][p] = np.where(rung > self.k_rmin, finer, np.minimum(finer, self.k_rmin))
                # what is still uncovered: only the new records can have changed
                # it, and the older records that shrank, inside their old regions
                if old_shrunk:
                    was = CacheIndex(chunk=INDEX_CHUNK)
                    was.add(shrunk)
                    cand = np.union1d(p, np.flatnonzero(was.covered(x)))
                    still = cand[self._uncovered(x[cand], self.cache(k))]
                elif len(rec):
                    still = p[self._uncovered(x[p], RadianceCache(
                        rec, weight_kind=self.params.weight_kind, pool=self.pool,
                        chunk=INDEX_CHUNK))]
                else:
                    still = p
                pend[k] = still[~never[k][still]]
            self.stats.time_regions += time.perf_counter() - t0
            rnd += 1
        return added
