"""Shared fixtures. Importing bpy is deferred to the fixtures that need it, and
BLENDER_USER_RESOURCES points at a temporary folder first, so tests never touch
a real Blender user folder."""

import os
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="volcache-bl-user-"))

import numpy as np
import pytest


@pytest.fixture
def bpy_empty():
    """The bpy module with an empty scene (add-ons stay enabled)."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


def read_exr_rgba(path):
    """An EXR's first RGBA (or Combined) channels as float32 (H, W, 4), row 0 = top."""
    import OpenEXR
    with OpenEXR.File(str(path)) as f:
        ch = f.parts[0].channels
        if "RGBA" in ch:
            return np.asarray(ch["RGBA"].pixels, np.float32)
        grouped = [n for n in ch if n.endswith("Combined") and ch[n].pixels.ndim == 3]
        if grouped:  # OpenEXR groups <layer>.Combined.R/G/B/A into one (H, W, 4) channel
            return np.asarray(ch[grouped[0]].pixels, np.float32)
        names = [n for n in ch if n.endswith("Combined.R")]
        base = names[0][:-1]
        return np.stack([np.asarray(ch[base + c].pixels, np.float32) for c in "RGBA"], -1)


def cycles_box(bpy, spp, tmp_path, seed=0):
    """Render the current bpy scene with Cycles on the CPU as a reference:
    a one-pixel box filter (pixel_filter_type BOX, filter_width 1: the pixel
    average our path tracer computes; filter_width 0.01 instead samples pixel
    centres only), no denoising, adaptive sampling or clamping. Returns RGB
    float64 (H, W, 3), row 0 = top."""
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    c = sc.cycles
    c.device, c.samples, c.seed = "CPU", spp, seed
    c.use_denoising = c.use_adaptive_sampling = False
    c.sample_clamp_direct = c.sample_clamp_indirect = 0
    c.pixel_filter_type, c.filter_width = "BOX", 1.0
    sc.render.image_settings.file_format = "OPEN_EXR"
    sc.render.image_settings.color_depth = "32"
    sc.render.filepath = os.path.join(str(tmp_path), f"cycles_{seed}.exr")
    bpy.ops.render.render(write_still=True)
    return read_exr_rgba(sc.render.filepath)[..., :3].astype(np.float64)


def box_triangles(lo, hi, dtype=np.float64):
    """A closed box with outward winding (normal (v1 - v0) x (v2 - v0)), 12
    triangles (12, 3, 3)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = lo + np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * (hi - lo)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    v = c[np.array([t for a, b, cc, dd in quads for t in ((a, b, cc), (a, cc, dd))])]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    flip = np.einsum("ij,ij->i", n, v.mean(axis=1) - (lo + hi) / 2) < 0
    v[flip] = v[flip][:, ::-1]
    return v.astype(dtype)


def block_means(img, b=8):
    """Average over b x b pixel tiles (edges cropped)."""
    h, w = img.shape[0] // b * b, img.shape[1] // b * b
    return img[:h, :w].reshape(h // b, b, w // b, b, -1).mean(axis=(1, 3))


def compare(c1, c2, v1, v2, b=8):
    """Figures of the parity acceptance test for Cycles (c1, c2) and VolCache
    (v1, v2) images of two seeds each: per-channel mean ratio, and per-block
    errors against sigma, the standard error of the difference of the two
    renderers' block means estimated from the seed differences of their
    pixels. A block passes within 5 sigma + 1% (the 1% covers what a two-seed
    noise estimate misses: heavy tails, edges)."""
    C, V = (c1 + c2) / 2, (v1 + v2) / 2
    mc, mv = C.mean(axis=(0, 1)), V.mean(axis=(0, 1))
    bc, bv = block_means(C, b), block_means(V, b)
    var = (block_means((c1 - c2) ** 2, b) + block_means((v1 - v2) ** 2, b)) / (4 * b * b)
    sigma = np.sqrt(var)
    err = np.abs(bv - bc)
    return {
        "mean_ratio": mv / np.maximum(mc, 1e-12),
        "block_z_rms": float(np.sqrt(np.mean((err / np.maximum(sigma, 1e-12)) ** 2))),
        "block_max_rel": float((err / np.maximum(bc, 0.01 * bc.max())).max()),
        "block_ok": bool(np.all(err <= 5 * sigma + 0.01 * np.abs(bc))),
        "block_worst": float((err / (5 * sigma + 0.01 * np.abs(bc) + 1e-12)).max()),
    }


def passes(fig):
    return bool(np.all(np.abs(fig["mean_ratio"] - 1) < 0.03) and fig["block_ok"])
