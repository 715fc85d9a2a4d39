"""The one entry point every front end uses (CLI, operators, RenderEngine).

`render(scene, settings, progress=None, cancel=None, preview=None) -> RenderResult`

- `progress(fraction, phase)` is called now and then with 0 <= fraction <= 1
  and a short phase name ("rendering"; the cache methods first report
  "placing records").
- `cancel()` returns True when the work must stop; the core then raises
  `core.errors.Cancelled` within a second or two and writes nothing.
- `preview(image)` shows a render in progress: `image` is the mean of the
  progressive passes finished so far, Combined only, (H, W, 4) float32,
  row 0 = top, as the final `layers["Combined"]` (a new array the callee may
  keep). It is called from the thread that called `render` (never from the
  core's worker threads, so it may touch a front end's UI), after a pass
  when another one follows (the final result follows the last; a render of
  one pass gives no preview), at most every `film.PREVIEW_EVERY` seconds.
  "pt": after each pass of PASS_SPP samples (of 1 sample first with a time
  budget); cache methods: between the passes of the rendering phase, none
  while placing records. Previews only read the film: the layers are bit
  for bit those of the same render without a preview. An exception it
  raises ends the render and propagates.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError

# pt: the path tracer (integrators/path_tracer.py); the cache methods
# (integrators/cached.py, placement.py): cache1 = Jarosz et al. 2008 first-order
# cache, cache2-iso / cache2-aniso = the second-order occlusion-aware cache with
# spheres / ellipsoids (METHOD.md).
METHODS = ("pt", "cache1", "cache2-iso", "cache2-aniso")
CACHE_METHODS = METHODS[1:]
# the cache methods' single scattering (integrators/cached.py): "auto" caches
# the finite lights and samples suns along the camera rays, "cache" caches
# every light but point and spot lights (the paper), "direct" samples all
SINGLE_SCATTERING = ("auto", "cache", "direct")

# Named starting points (RenderSettings fields). "fast": the fastest route to a
# clean image measured on the sample scenes (docs/cache.md §8-11; statues
# 0.16-0.21x, patio 0.48-0.51x Cycles' RMSE at equal time, the latter with
# eps_multiple 0.1): the lamps sampled along the camera rays, only multiple
# scattering cached, 4 surface paths per camera sample, lookups every 4th step.
PRESETS = {
    "fast": dict(method="cache2-aniso", single_scattering="direct", direct_samples=4,
                 surface_paths=4, march_stride=4, directions=256, spp=16),
}

# Layers every method fills (H, W, 3) besides "Combined" (H, W, 4, alpha 1).
# A path's contribution goes to the layer of its first vertex after the camera:
# a surface (with the emission seen directly) or a medium scatter, split into
# light reaching that scatter directly from an emitter (single) or later.
LAYERS = ("Surface", "VolumeSingle", "VolumeMultiple")


def _whole(v, lo):
    """v is a whole number (int or integral float) of at least lo."""
    return float(v) == int(v) and v >= lo


@dataclass
class RenderSettings:
    method: str = "pt"
    spp: int = 16                      # samples per pixel (the budget if time_budget is None)
    time_budget: float | None = None   # seconds; progressive passes until spent
    resolution_scale: float = 1.0      # fraction of the scene's resolution
    seed: int = 0
    threads: int = 0                   # 0: all cores
    batch_pixels: int = 1 << 16        # paths per wavefront batch, bounds memory
    # --- cache methods only (placement.py has the details)
    eps_single: float = 0.25           # error threshold of the single-scattering cache
    eps_multiple: float = 0.75         # ... and of the multiple-scattering cache
    #   cache1: Jarosz 2008's tolerance (dimensionless); cache2-*: integrated
    #   error, normalised: eps_abs = eps * (diag / 10)^3 (diag of Scene.bounds())
    directions: int = 1024             # sphere-grid directions per record estimate
    record_steps: int = 16             # march strata per direction of a record estimate
    march_step: float | None = None    # camera-ray march step (m); 0/None: from scene and sigma_t
    march_stride: int | None = None    # each camera sample looks up every k-th step; 0/None: 1
    radius_min: float | None = None    # record radius limits (m); 0/None: from the scene
    radius_max: float | None = None
    error_floor: float = 0.05          # metric uses max(L, floor x the cache's mean L)
    max_ratio: float = 10.0            # anisotropic regions: longest / shortest axis cap
    gradient_bound: float | None = None  # cache2: radii <= this x L / |grad L| per axis; None: off
    peak_cap: bool = True              # cache2: gradients capped at their quadratic's peak rise
    cache_bounces: bool = True         # cache methods: bounce rays' fog looks the multiple cache up
    surface_paths: int = 1             # cache methods: tails per camera sample (K > 1: own camera rays)
    single_scattering: str = "auto"    # "auto": suns (and point/spot lights) sampled along camera rays, the rest cached; "cache" (the paper): all but point/spot cached; "direct": none cached
    direct_samples: int = 4            # "direct": light samples per camera ray and light
    near_light: float | None = None    # single cache: NEE, not records, this close to a light (m); None: per light, where the clip would size the records (core/light_shell.py); 0: off (the paper)
    light_clip: float = 1.0            # single cache: a region reaches at most this fraction of its distance to a light
    outline_fill: bool = False         # cache2: the emitters' share the proxy drops at their outlines (docs/cache.md §13)
    multiple_gradient: float = 0.5     # multiple cache: stored gradients x this (placement docstring; 1: the paper's)
    load_records: str | None = None    # a cache file (save_cache) to start from

    def validate(self):
        if self.method not in METHODS:
            raise SceneError(f"method '{self.method}' is not supported "
                             f"(choose one of: {', '.join(METHODS)})")
        if self.spp < 1:
            raise SceneError("samples per pixel must be at least 1")
        if self.time_budget is not None and not self.time_budget > 0:
            raise SceneError("the time budget must be a positive number of seconds")
        if not 0 < self.resolution_scale <= 4:
            raise SceneError("resolution scale must be in (0, 400] percent")
        if self.method in CACHE_METHODS:
            for name in ("eps_single", "eps_multiple"):
                v = getattr(self, name)
                if not (v is not None and np.isfinite(v) and v > 0):
                    raise SceneError(f"{name.replace('_', ' ')}: the cache error threshold "
                                     f"must be a number > 0, got {v}")
            if int(self.directions) < 8:
                raise SceneError(f"directions: a cache record needs at least 8 directions, "
                                 f"got {self.directions}")
            if int(self.record_steps) < 2:
                raise SceneError("record steps: at least 2 march steps per direction")
            if self.single_scattering not in SINGLE_SCATTERING:
                raise SceneError(f"single scattering '{self.single_scattering}' is not "
                                 f"supported (choose {' or '.join(map(repr, SINGLE_SCATTERING))})")
            if int(self.direct_samples) < 1:
                raise SceneError(f"direct samples must be at least 1, got {self.direct_samples}")
            if not _whole(self.surface_paths, 1):
                raise SceneError(f"surface paths must be a whole number >= 1, got "
                                 f"{self.surface_paths}")
            if self.march_stride is not None and not _whole(self.march_stride, 0):
                raise SceneError(f"march stride must be a whole number >= 1 (0 = 1), got "
                                 f"{self.march_stride}")
            if self.near_light is not None and not (np.isfinite(self.near_light)
                                                    and self.near_light >= 0):
                raise SceneError(f"near light distance must be >= 0 (0 = off), got "
                                 f"{self.near_light}")
            if not (np.isfinite(self.multiple_gradient) and 0 <= self.multiple_gradient <= 1):
                raise SceneError(f"multiple gradient must be in [0, 1] (a factor on the "
                                 f"multiple cache's gradients; 1: the paper's), got "
                                 f"{self.multiple_gradient}")
            if not (np.isfinite(self.light_clip) and 0 < self.light_clip <= 1):
                raise SceneError(f"light clip must be in (0, 1] (a fraction of a record's "
                                 f"distance to the nearest light), got {self.light_clip}")
            for name in ("march_step", "radius_min", "radius_max"):
                v = getattr(self, name)
                if v is not None and not (np.isfinite(v) and v >= 0):
                    raise SceneError(f"{name.replace('_', ' ')} must be >= 0 (0 = derive "
                                     f"from the scene), got {v}")
            if self.radius_min and self.radius_max and not self.radius_min <= self.radius_max:
                raise SceneError(f"radius min ({self.radius_min:g}) must not exceed radius "
                                 f"max ({self.radius_max:g})")
            if not self.error_floor >= 0:
                raise SceneError(f"error floor must be >= 0, got {self.error_floor}")
            if not self.max_ratio >= 1:
                raise SceneError(f"max ratio (axis ratio cap) must be >= 1, got {self.max_ratio}")
            if self.gradient_bound is not None and not self.gradient_bound > 0:
                raise SceneError(f"gradient bound must be > 0 (or None: off), got "
                                 f"{self.gradient_bound}")

    @property
    def n_threads(self):
        return self.threads if self.threads > 0 else (os.cpu_count() or 1)


@dataclass
class RenderResult:
    """Images are float32, row 0 = top. `layers["Combined"]` is (H, W, 4).
    `records`: the cache methods' caches {"single": Records, "multiple":
    Records} (None for pt), for save_cache and the add-on's Empties;
    `cache_meta`: what a saved cache file should record of the settings
    that made it (save_cache's meta; a load checks its lights)."""

    layers: dict
    stats: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    records: dict | None = None
    cache_meta: dict | None = None

    @property
    def combined(self):
        return self.layers["Combined"]


def render(scene, settings=None, progress=None, cancel=None, preview=None):
    settings = settings or RenderSettings()
    settings.validate()
    if settings.method == "pt":
        from .integrators.path_tracer import render_pt
        return render_pt(scene, settings, progress=progress, cancel=cancel, preview=preview)
    if settings.method in CACHE_METHODS:
        from .integrators.cached import render_cached
        return render_cached(scene, settings, progress=progress, cancel=cancel, preview=preview)
    raise SceneError(f"method '{settings.method}' is not supported")


def place_records(scene, settings, progress=None, cancel=None):
    """The cache methods' records only, as `render` would place them for the
    same settings (no image): a RenderResult with `records`, `stats`, empty
    `layers`. For Build Cache; save them with `records.save_cache`."""
    settings = settings or RenderSettings(method="cache2-aniso")
    settings.validate()
    if settings.method not in CACHE_METHODS:
        raise SceneError(f"placing records needs a cache method ({', '.join(CACHE_METHODS)}), "
                         f"not '{settings.method}'")
    from .integrators.cached import place_records as _place
    return _place(scene, settings, progress=progress, cancel=cancel)
