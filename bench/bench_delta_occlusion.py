"""What not differentiating a delta light's occlusion costs (issue 3; not a test).

    .venv/bin/python bench/bench_delta_occlusion.py [--directions 128 256] [--samples 4096]

Fog (sigma = 0.1) filling the world, a 1 x 1 x 0.5 box (z 1.5..2) under a
light at (0, 0, 4); records on the line y = 0, z = 0.5, which crosses the
box's shadow boundary at x_b = 0.875 (the plane through the light and the
box's top edge). Single cache only (light straight from the emitter).

- Point light (I = 10): L = sigma_s/(4 pi) I T/d^2 times the shadow ray's
  visibility, exactly (no random numbers). Its gradient and Hessian are
  differentiated in closed form with the visibility held fixed, so they are
  exact wherever the visibility is constant, and the step of L at x_b is not
  seen at all.
- Area light (0.5 x 0.5 facing down, radiance I/A: the same intensity
  straight down as the point light), whose occlusion the proxy
  differentiates: L by next-event estimation with --samples stratified
  samples, the same seed at every point (common random numbers: the
  differences below are smooth in x).

Printed per record at signed distance dx = x - x_b (negative: under the
box, the point light's umbra): L; the estimator's dL/dx against central differences of
the estimator's own L with steps h = 0.01 and 0.1 (a step wider than |dx|
straddles the boundary); the second-order valid radius R (eps 0.02,
isotropic, r_max 1, luminance) and whether the region crosses x_b; the
relative error of the record's first-order extrapolation L + grad L . d at
the region's edge toward the boundary (x + R sign(x_b - x)), against the
estimator's L there (relative to the larger of the two). In the docs:
docs/derivatives.md section 3.4.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))

SIGMA = 0.1
BOX_LO, BOX_HI = np.array([-0.5, -0.5, 1.5]), np.array([0.5, 0.5, 2.0])
LIGHT = np.array([0.0, 0.0, 4.0])
I = 10.0
Z = 0.5
XB = 0.5 * (LIGHT[2] - Z) / (LIGHT[2] - BOX_HI[2])          # 0.875
DX = np.array([-0.3, -0.15, -0.08, -0.04, 0.04, 0.08, 0.15, 0.3])
EPS, R_MIN, R_MAX = 0.02, 0.005, 1.0


def quad(c, u, v):
    p0, p1, p2, p3 = c - u - v, c + u - v, c + u + v, c - u + v
    return np.array([[p0, p1, p2], [p0, p2, p3]], float)


def box(lo, hi):
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    ex, ey, ez = np.diag(h)
    return np.concatenate([quad(c + ez, ex, ey), quad(c - ez, ey, ex), quad(c + ex, ey, ez),
                           quad(c - ex, ez, ey), quad(c + ey, ez, ex), quad(c - ey, ex, ez)])


def scene(light):
    from volcache.core.scene import Camera, Medium, Scene
    tris = box(BOX_LO, BOX_HI)
    return Scene(camera=Camera.look_at([0, -8, 2], [0, 0, 1]), width=8, height=8,
                 surface_vertices=tris, surface_material=np.zeros(len(tris), np.int32),
                 material_albedo=[[0.0] * 3], material_emission=[[0, 0, 0]],
                 medium=Medium([SIGMA] * 3, [0, 0, 0], fills_world=True), lights=[light])


def measure(name, light, a):
    from volcache.core.estimator import EstimatorSettings, RecordEstimator
    from volcache.core.valid_region import second_order_regions
    est = RecordEstimator(scene(light), EstimatorSettings(
        directions=tuple(a.directions), multiple=False, light_samples=a.samples))
    pts = np.stack([XB + DX, np.zeros_like(DX), np.full_like(DX, Z)], axis=1)
    r = est.estimate(pts, seed=a.seed)
    L, g = r.single.L[:, 0], r.single.grad[:, 0, 0]

    def value(x):
        return est.estimate(x, seed=a.seed).single.L[:, 0]
    ex = np.array([1.0, 0.0, 0.0])
    fd = {h: (value(pts + h * ex) - value(pts - h * ex)) / (2 * h) for h in (0.01, 0.1)}
    _, radii = second_order_regions(np.maximum(r.single.L, 1e-12), r.single.hess, EPS, R_MIN,
                                    R_MAX, anisotropic=False)
    R = radii[:, 0]
    toward = np.sign(XB - pts[:, 0])
    edge = pts + (R * toward)[:, None] * ex
    Le = value(edge)
    ext = L + g * R * toward
    err = (ext - Le) / np.maximum(np.maximum(L, Le), 1e-12)
    print(f"{name}:")
    print("   dx      L        dL/dx    FD h=0.01  FD h=0.1     R    crosses  extrapolation error at x + R")
    for i, d in enumerate(DX):
        print(f"  {d:+.2f}  {L[i]:.5f}  {g[i]:+.5f}  {fd[0.01][i]:+.5f}  {fd[0.1][i]:+.5f}  "
              f"{R[i]:.3f}  {str(R[i] > abs(d)):5s}    {100 * err[i]:+.0f}%")
    est.close()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--directions", type=int, nargs=2, default=[128, 256])
    ap.add_argument("--samples", type=int, default=4096, help="NEE samples (area light)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    from volcache.core.scene import AreaLight, PointLight
    print(f"sigma {SIGMA}, boundary x_b = {XB:.3f} at z = {Z}, grid {a.directions[0]} x "
          f"{a.directions[1]}, eps {EPS}")
    measure("point light (occlusion not differentiated)", PointLight(LIGHT, [I] * 3), a)
    side = 0.5
    measure(f"area light {side} x {side} (occlusion differentiated by the proxy)",
            AreaLight(LIGHT, [side, 0, 0], [0, side, 0], [0, 0, -1], [I / side ** 2] * 3), a)


if __name__ == "__main__":
    main()
