"""Pixel boxes of ellipsoids' silhouettes (core/silhouettes.py) against
brute force: camera rays through 6 x 6 points of every pixel, each tested
against the ellipsoid exactly."""

import numpy as np

from volcache.core.scene import Camera
from volcache.core.silhouettes import pixel_boxes

W, H = 40, 30
CAM = Camera.look_at([0.0, -6.0, 1.0], [0.0, 0.0, 0.5], fov_deg=50.0, aspect=W / H)


def random_ellipsoids(rng, n, centre_spread=2.5):
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    radii = rng.uniform(0.05, 1.0, (n, 3))
    position = rng.uniform(-centre_spread, centre_spread, (n, 3)) + [0.0, 1.0, 0.5]
    return position, q, radii


def hit_pixels(position, axes, radii, sub=6):
    """(n, H, W) bool: some of the pixel's sub x sub rays meets the ellipsoid."""
    j = (np.arange(sub) + 0.5) / sub
    px, py, jx, jy = np.meshgrid(np.arange(W), np.arange(H), j, j, indexing="ij")
    u, v = ((px + jx) / W).ravel(), ((py + jy) / H).ravel()
    o, d, _ = CAM.rays(u, v)
    out = []
    for c, A, r in zip(position, axes, radii):
        M = (A / r ** 2) @ A.T
        w = o - c
        a = np.einsum("ni,ij,nj->n", d, M, d)
        b = np.einsum("ni,ij,nj->n", d, M, w)
        k = np.einsum("ni,ij,nj->n", w, M, w) - 1.0
        disc = b * b - a * k
        far = (-b + np.sqrt(np.maximum(disc, 0))) / a
        hit = (disc > 0) & (far > 0)
        out.append(hit.reshape(W, H, sub * sub).any(axis=2).T)
    return np.array(out)


def test_boxes_hold_every_pixel_an_ellipsoid_covers_and_little_more():
    rng = np.random.default_rng(4)
    pos, axes, radii = random_ellipsoids(rng, 60)
    boxes = pixel_boxes(CAM, W, H, pos, axes, radii)
    hits = hit_pixels(pos, axes, radii)
    seen = inner = 0
    for box, hit in zip(boxes, hits):
        ys, xs = np.nonzero(hit)
        if not len(xs):
            continue
        seen += 1
        x0, x1, y0, y1 = box
        assert x0 <= xs.min() and xs.max() <= x1 and y0 <= ys.min() and ys.max() <= y1
        if x0 > 0 and y0 > 0 and x1 < W - 1 and y1 < H - 1:
            # wholly in the image, so tight: at most the rounding pixel and
            # one of sub-sampling each way
            inner += 1
            assert x0 >= xs.min() - 2 and x1 <= xs.max() + 2
            assert y0 >= ys.min() - 2 and y1 <= ys.max() + 2
    assert seen > 40 and inner > 15


def test_behind_the_camera_empty_and_around_it_everything():
    back = CAM.rotation[:, 2]                  # the camera's back axis
    pos = np.array([CAM.position + 3.0 * back,     # behind
                    CAM.position + 0.2 * back,     # straddles the camera's plane
                    CAM.position])                 # holds the camera
    axes = np.repeat(np.eye(3)[None], 3, axis=0)
    radii = np.array([[0.5] * 3, [1.0] * 3, [0.3] * 3])
    boxes = pixel_boxes(CAM, W, H, pos, axes, radii)
    assert boxes[0, 0] > boxes[0, 1]
    assert not hit_pixels(pos[:1], axes[:1], radii[:1]).any()
    assert (boxes[1:] == [0, W - 1, 0, H - 1]).all()


def test_ellipsoids_off_the_image_get_empty_boxes():
    right = CAM.rotation[:, 0]
    ahead = -CAM.rotation[:, 2]
    pos = np.array([CAM.position + 5.0 * ahead + 20.0 * right,
                    CAM.position + 5.0 * ahead - 20.0 * right])
    axes = np.repeat(np.eye(3)[None], 2, axis=0)
    boxes = pixel_boxes(CAM, W, H, pos, axes, np.full((2, 3), 0.5))
    assert (boxes[:, 0] > boxes[:, 1]).all()
