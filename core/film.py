"""Film: per-pixel sums of path contributions, split into the render layers.

Contributions are summed per path during a batch (`PathAccumulator`), then
splatted to pixels with one bincount per layer and channel (box filter: every
sample counts fully for the pixel it was taken in). A pass is added to the
image only once it is complete, so a time-limited render is the average of the
passes that finished, and `combined()` (for previews while rendering) shows
the same average of the passes finished so far.
"""

from __future__ import annotations

import time

import numpy as np

from .render import LAYERS
from .sampling import rows, set_rows

PREVIEW_EVERY = 0.5   # seconds between previews (each one costs an image copy)


class PathAccumulator:
    """Contributions of the N paths of one batch, per layer: (n_layers, N, 3)."""

    def __init__(self, n_paths):
        self.values = np.zeros((len(LAYERS), n_paths, 3))
        self._n = int(n_paths)
        self._rows = self.values.reshape(-1, 3)   # (layer, path) -> row layer * N + path

    def add(self, layer, path, value):
        """layer (M,) int index into LAYERS, path (M,) unique path indices."""
        r = np.asarray(layer, np.int64) * self._n + path
        set_rows(self._rows, r, rows(self._rows, r) + value)


class Film:
    def __init__(self, width, height):
        self.width, self.height = int(width), int(height)
        n = self.width * self.height
        self.sums = np.zeros((len(LAYERS), n, 3))
        self.samples = np.zeros(n)
        self._pass = np.zeros_like(self.sums)
        self._pass_samples = np.zeros(n)

    def splat(self, pixel, acc):
        """Add a batch's path sums to the current pass (pixel (N,) indices)."""
        if not len(pixel):
            return
        # only the pixels the batch covers (a batch is a run of pixels: the
        # whole image per bincount would cost more than the batch at 1080p)
        lo, hi = int(pixel.min()), int(pixel.max()) + 1
        local = pixel - lo
        for li in range(acc.values.shape[0]):
            for c in range(3):
                self._pass[li, lo:hi, c] += np.bincount(local, weights=acc.values[li, :, c],
                                                        minlength=hi - lo)
        self._pass_samples[lo:hi] += np.bincount(local, minlength=hi - lo)

    def end_pass(self):
        self.sums += self._pass
        self.samples += self._pass_samples
        self._pass[:] = 0.0
        self._pass_samples[:] = 0.0

    def discard_pass(self):
        self._pass[:] = 0.0
        self._pass_samples[:] = 0.0

    def _means(self):
        denom = np.maximum(self.samples, 1.0)[:, None]
        return [self.sums[li] / denom for li in range(len(LAYERS))]

    def _combined(self, means):
        total = np.zeros((self.width * self.height, 3))
        for img in means:
            total += img
        combined = np.ones((self.width * self.height, 4))
        combined[:, :3] = total
        return combined.reshape(self.height, self.width, 4).astype(np.float32)

    def combined(self):
        """The finished passes' Combined (H, W, 4) float32, row 0 = top, exactly
        as `layers()["Combined"]` would give it now; a new array each call."""
        return self._combined(self._means())

    def layers(self):
        """The finished passes' average: float32 images, row 0 = top."""
        h, w = self.height, self.width
        means = self._means()
        out = {name: img.reshape(h, w, 3).astype(np.float32) for name, img in zip(LAYERS, means)}
        out["Combined"] = self._combined(means)
        return out


class PreviewThrottle:
    """`render`'s `preview(image)` contract (core/render.py) for one render:
    `after_pass(film)` hands `film.combined()` to `preview`, at most every
    `every` seconds (PREVIEW_EVERY), the first time at once. Integrators call
    it from the render's own thread before starting another pass, so the last
    pass (the final result follows) gives no preview; it only reads the film."""

    def __init__(self, preview, every=None):
        self.preview = preview
        self.every = PREVIEW_EVERY if every is None else every
        self._last = -float("inf")

    def after_pass(self, film):
        if self.preview is None:
            return
        now = time.perf_counter()
        if now - self._last < self.every:
            return
        self.preview(film.combined())
        # from the end of the call: a slow front end still leaves `every` s to render
        self._last = time.perf_counter()
