"""Where ellipsoids show in the image: the pixel box of each ellipsoid's
silhouette seen from a pinhole camera (`scene.Camera`).

Every camera ray lies on a line x = P + s q through the camera's position P
(q the film point (X, Y, -1) in camera space, turned to the world). The line
meets the ellipsoid (x - c)ᵀ M (x - c) <= 1 where the quadratic in s has real
roots: (qᵀ M w)² >= qᵀ M q (wᵀ M w - 1), w = P - c. That is a cone of
directions, qᵀ Q q >= 0 with Q = M w wᵀ M - (wᵀ M w - 1) M, and on the film
plane a conic whose bounding box comes from its dual conic C⁻¹: the tangent
lines X = const solve C⁻¹₁₁ - 2 X C⁻¹₁₃ + X² C⁻¹₃₃ = 0 (and Y likewise).

For an ellipsoid wholly in front of the camera's plane the conic is an
ellipse and its box is exact (widened by a pixel each way for rounding).
An ellipsoid wholly behind the plane meets no camera ray: its box is empty.
One that straddles the plane (or holds P) may reach any pixel: its box is
the whole image.
"""

from __future__ import annotations

import numpy as np

from .cache_index import ellipsoid_matrix

FRONT_MARGIN = 1e-9   # relative margin of "wholly in front of the camera's plane"


def pixel_boxes(camera, W, H, position, axes, radii):
    """(n, 4) int64 inclusive pixel boxes (x0, x1, y0, y1) of the ellipsoids'
    silhouettes on a W x H image (x to the right, y downward as the film
    coordinates of `Camera.rays`); an empty box has x0 > x1."""
    position = np.asarray(position, np.float64).reshape(-1, 3)
    axes = np.asarray(axes, np.float64).reshape(-1, 3, 3)
    radii = np.asarray(radii, np.float64).reshape(-1, 3)
    n = len(position)
    W, H = int(W), int(H)
    boxes = np.empty((n, 4), np.int64)
    boxes[:] = (0, W - 1, 0, H - 1)
    if not n:
        return boxes
    P = np.asarray(camera.position, np.float64)
    R = np.asarray(camera.rotation, np.float64)
    fx0, fx1, fy0, fy1 = (float(v) for v in camera.frame)
    view = -R[:, 2]
    depth = (position - P) @ view
    # the ellipsoid's half extent along the view axis: |diag(r) Aᵀ v|
    ext = np.sqrt(((np.einsum("nji,j->ni", axes, view) * radii) ** 2).sum(axis=1))
    behind = depth + ext <= 0
    front = (depth - ext > FRONT_MARGIN * (np.abs(depth) + ext)) & ~behind
    boxes[behind] = (1, 0, 1, 0)
    f = np.flatnonzero(front)
    if not len(f):
        return boxes
    M = ellipsoid_matrix(axes[f], radii[f])
    w = P[None, :] - position[f]
    Mw = np.einsum("nij,nj->ni", M, w)
    k = np.einsum("ni,ni->n", w, Mw)
    Q = Mw[:, :, None] * Mw[:, None, :] - (k - 1.0)[:, None, None] * M
    # camera space, then the film plane z = -1: q = D h, h = (X, Y, 1)
    D = np.array([1.0, 1.0, -1.0])
    C = np.einsum("ji,njk,kl->nil", R, Q, R) * D[None, :, None] * D[None, None, :]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        Cs = np.linalg.inv(C)
        ok = np.ones(len(f), bool)
        lim = []
        for a in (0, 1):
            c11, c13, c33 = Cs[:, a, a], Cs[:, a, 2], Cs[:, 2, 2]
            disc = c13 * c13 - c11 * c33
            r = np.sqrt(disc)
            v0, v1 = (c13 - r) / c33, (c13 + r) / c33
            ok &= np.isfinite(v0) & np.isfinite(v1) & (disc >= 0)
            lim.append((np.minimum(v0, v1), np.maximum(v0, v1)))
        (X0, X1), (Y0, Y1) = lim
        sx, sy = W / (fx1 - fx0), H / (fy1 - fy0)
        # film X -> column (X - x0) sx; film Y -> row (y1 - Y) sy
        box = np.stack([np.floor((X0 - fx0) * sx) - 1, np.floor((X1 - fx0) * sx) + 1,
                        np.floor((fy1 - Y1) * sy) - 1, np.floor((fy1 - Y0) * sy) + 1], axis=1)
    box = np.clip(np.nan_to_num(box), -2.0, float(max(W, H) + 2))
    box = box.astype(np.int64)
    box[:, [0, 2]] = np.maximum(box[:, [0, 2]], 0)
    box[:, 1] = np.minimum(box[:, 1], W - 1)
    box[:, 3] = np.minimum(box[:, 3], H - 1)
    # a box wholly off the image is empty (x0 > x1 or y0 > y1 after the clip)
    boxes[f[ok]] = box[ok]
    return boxes
