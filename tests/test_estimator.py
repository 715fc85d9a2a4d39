"""The record estimator (core/estimator.py, core/proxy.py) against answers
known exactly: solid angles of clipped polygons, transmittance-weighted
quadratures over visible faces, closed-form media. Tolerances come from the
measurements in docs/derivatives.md (quoted next to each assert); the
reference derivatives are central differences of exact functions (h = 1e-3,
error < 1e-5 relative), so the errors measured are the proxy's.
"""

import numpy as np
import pytest

from volcache.core.estimator import EstimatorSettings, RecordEstimator, march_plan
from volcache.core.scene import (AreaLight, Bounces, Camera, Medium, PointLight, Scene,
                                 SpotLight)

CAM = Camera.look_at([0, -8, 2], [0, 0, 1])
GL_S, GL_W = np.polynomial.legendre.leggauss(24)
GL_S, GL_W = 0.5 * (GL_S + 1), 0.5 * GL_W


# --------------------------------------------------------------------------- geometry helpers

def quad(c, u, v):
    c, u, v = map(np.asarray, (c, u, v))
    p0, p1, p2, p3 = c - u - v, c + u - v, c + u + v, c - u + v
    return np.array([[p0, p1, p2], [p0, p2, p3]], float)


def box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    ex, ey, ez = np.diag(h)
    return np.concatenate([quad(c + ez, ex, ey), quad(c - ez, ey, ex), quad(c + ex, ey, ez),
                           quad(c - ex, ez, ey), quad(c + ey, ez, ex), quad(c - ey, ex, ez)])


def box_corners(lo, hi):
    return np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                     for c in (lo[2], hi[2])], float)


def hull2d(p):
    """Convex hull, counter-clockwise (monotone chain)."""
    p = sorted(map(tuple, p))

    def half(pts):
        h = []
        for q in pts:
            while len(h) >= 2 and np.cross(np.subtract(h[-1], h[-2]), np.subtract(q, h[-2])) <= 0:
                h.pop()
            h.append(q)
        return h
    lo, up = half(p), half(p[::-1])
    return np.array(lo[:-1] + up[:-1])


def clip(subject, clipper):
    """Sutherland-Hodgman: convex polygon `subject` clipped by convex CCW `clipper` (2D)."""
    out = list(map(np.asarray, subject))
    for i in range(len(clipper)):
        a, b = np.asarray(clipper[i]), np.asarray(clipper[(i + 1) % len(clipper)])
        inp, out = out, []
        side = lambda q: np.cross(b - a, q - a)
        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sq >= 0:
                if sp < 0:
                    out.append(p + (q - p) * sp / (sp - sq))
                out.append(q)
            elif sp >= 0:
                out.append(p + (q - p) * sp / (sp - sq))
        if not out:
            return np.zeros((0, 2))
    return np.array(out)


def reach_integral(x, poly3, sigma):
    """∫ e^(-σ r) cosθ / r² dA over a planar convex polygon (3D vertices):
    the transmittance-weighted solid angle. Fan triangles, collapsed Gauss."""
    if len(poly3) < 3:
        return 0.0
    tot = 0.0
    n = np.cross(poly3[1] - poly3[0], poly3[2] - poly3[0])
    n /= np.linalg.norm(n)
    for i in range(1, len(poly3) - 1):
        A, B, C = poly3[0], poly3[i], poly3[i + 1]
        area2 = np.linalg.norm(np.cross(B - A, C - A))
        s, t = np.meshgrid(GL_S, GL_S, indexing="ij")
        w = np.outer(GL_W, GL_W) * (1 - s)
        p = A + s[..., None] * (B - A) + ((1 - s) * t)[..., None] * (C - A)
        d = p - x
        r = np.linalg.norm(d, axis=-1)
        tot += area2 * np.sum(w * np.exp(-sigma * r) * np.abs(d @ n) / r ** 3)
    return tot


def shadow_polygon(x, corners, z, rect):
    """The part of the axis-aligned rectangle rect = (x0, x1, y0, y1) at height
    z hidden by the box (corners) as seen from x, as a 3D polygon."""
    s = (z - x[2]) / (corners[:, 2] - x[2])
    q = x[:2] + s[:, None] * (corners[:, :2] - x[:2])
    x0, x1, y0, y1 = rect
    sq = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    p = clip(sq, hull2d(q))
    return np.concatenate([p, np.full((len(p), 1), z)], axis=1) if len(p) else np.zeros((0, 3))


def rect3(rect, z):
    x0, x1, y0, y1 = rect
    return np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)


def fd(f, x, h=1e-3):
    """Central differences: gradient (3,) and Hessian (3, 3) of a scalar f."""
    E = np.eye(3)
    g = np.array([(f(x + h * E[i]) - f(x - h * E[i])) / (2 * h) for i in range(3)])
    H = np.array([[(f(x + h * (E[i] + E[j])) - f(x + h * (E[i] - E[j]))
                    - f(x - h * (E[i] - E[j])) + f(x - h * (E[i] + E[j]))) / (4 * h * h)
                   for j in range(3)] for i in range(3)])
    return g, H


def world(sigma, tris=None, lights=(), albedo=0.0, bounces=None):
    tris = np.zeros((0, 3, 3)) if tris is None else np.asarray(tris)
    return Scene(camera=CAM, width=8, height=8, surface_vertices=tris,
                 surface_material=np.zeros(len(tris), np.int32),
                 material_albedo=[[albedo] * 3], material_emission=[[0, 0, 0]],
                 medium=Medium([sigma] * 3, [0, 0, 0], fills_world=True), lights=list(lights),
                 bounces=bounces or Bounces())


def averaged(est, pts, nrot, seed=0, **kw):
    """Estimate at each point under `nrot` independent grid rotations and
    average (red channel): (L, grad, hess, baseline_grad, raw estimate)."""
    r = est.estimate(np.repeat(pts, nrot, axis=0), seed=seed, **kw)
    P = len(pts)
    out = []
    for cache in (r.single, r.multiple):
        out.append(tuple(a[:, 0].reshape((P, nrot) + a.shape[2:]).mean(axis=1)
                         for a in (cache.L, cache.grad, cache.hess, cache.baseline_grad)))
    return out[0], out[1], r


def rel(a, b):
    return np.linalg.norm(a - b, axis=tuple(range(1, a.ndim))) / np.linalg.norm(
        b, axis=tuple(range(1, b.ndim)))


# --------------------------------------------------------------------------- exact: straight occluder edge

LIGHT_2x2 = dict(position=[0, 0, 4], u_axis=[2, 0, 0], v_axis=[0, 2, 0], normal=[0, 0, -1])


def edge_reference(x, sigma):
    """Single scattering / (σ_s L_e / 4π) under a half-plane occluder z = 2, x < 0:
    the light is visible for q_x >= x_x (1 - 1/s), s = (2 - x_z)/(4 - x_z)."""
    s = (2 - x[2]) / (4 - x[2])
    X = np.clip(x[0] * (1 - 1 / s), -1, 1)
    return reach_integral(x, rect3((X, 1, -1, 1), 4.0), sigma)


def edge_scene(sigma):
    occ = quad([-10, 0, 2], [10, 0, 0], [0, 10, 0])
    return world(sigma, occ, [AreaLight(radiance=[1, 1, 1], **LIGHT_2x2)])


EDGE_PTS = np.array([[xx, yy, 0.0] for xx in (-0.6, -0.3, 0.0, 0.3, 0.6) for yy in (0.0, 0.4)])


def edge_errors(**settings):
    """Worst gradient error and worst H_xx error (relative to max |H_xx|)
    under the straight edge for grids 32x64, 64x128, 128x256."""
    sigma = 1e-3
    k = sigma / (4 * np.pi)
    ref = [fd(lambda y: edge_reference(y, sigma), p) for p in EDGE_PTS]
    G = np.array([r[0] for r in ref])
    H = np.array([r[1] for r in ref])
    sc = edge_scene(sigma)
    errs = []
    for grid in ((32, 64), (64, 128), (128, 256)):
        est = RecordEstimator(sc, EstimatorSettings(directions=grid, multiple=False,
                                                    light_samples=64, **settings))
        (L, g, h, gb), _, _ = averaged(est, EDGE_PTS, 4, seed=3)
        errs.append((rel(g / k, G).max(),
                     (np.abs(h[:, 0, 0] / k - H[:, 0, 0]) / np.abs(H[:, 0, 0]).max()).max()))
    return errs


def test_straight_edge_converges_to_exact_derivatives():
    """METHOD.md's convergence test: σ_t = 1e-3, 2x2 emitter at height 4,
    occluder edge at height 2, points under the penumbra, 4 rotations.
    Measured (docs/derivatives.md): worst gradient error 16% / 9% / 4.5% /
    2.3%, worst H_xx error (relative to max |H_xx|) 16% / 8.8% / 4.2% / 2.3%
    for 32x64 ... 256x512."""
    (g0, h0), (g1, h1), (g2, h2) = errs = edge_errors()
    assert g0 > g1 > g2 and h0 > h1 > h2, errs      # converges
    assert g2 < 0.07 and h2 < 0.07, errs             # measured 4.5%, 4.2%
    assert g0 < 0.25 and h0 < 0.25, errs             # measured 16%, 16%


def test_occlusion_unaware_gradient_misses_the_moving_shadow():
    """Same geometry, σ_t = 0.1 (METHOD.md: the unaware gradient is off by 90%
    or more at penumbra points). Measured: occlusion-aware 1-5%, Jarosz 2008
    66-95% at 128x256 (2 rotations)."""
    sigma = 0.1
    k = sigma / (4 * np.pi)
    G = np.array([fd(lambda y: edge_reference(y, sigma), p)[0] for p in EDGE_PTS])
    est = RecordEstimator(edge_scene(sigma), EstimatorSettings(directions=(128, 256),
                                                               multiple=False, light_samples=1024))
    (L, g, h, gb), _, _ = averaged(est, EDGE_PTS, 2, seed=1)
    e_aware, e_unaware = rel(g / k, G), rel(gb / k, G)
    assert e_aware.max() < 0.08, e_aware
    assert e_unaware.min() > 0.6, e_unaware
    assert (e_unaware > 5 * e_aware).all()
    # the value (NEE, 1024 stratified samples x 2) is unbiased: within 3% here
    Lref = np.array([edge_reference(p, sigma) for p in EDGE_PTS])
    assert np.abs(L / k / Lref - 1).max() < 0.03


# --------------------------------------------------------------------------- exact: box occluder

BOX_LO, BOX_HI = np.array([-0.5, -0.5, 1.5]), np.array([0.5, 0.5, 2.0])
LIGHT_RECT = (-1.0, 1.0, -1.0, 1.0)


def box_single_reference(x, sigma):
    """Visible light = light - (light ∩ hull of the projected box)."""
    full = reach_integral(x, rect3(LIGHT_RECT, 4.0), sigma)
    hidden = reach_integral(x, shadow_polygon(x, box_corners(BOX_LO, BOX_HI), 4.0, LIGHT_RECT),
                            sigma)
    return full - hidden


BOX_PTS = np.array([[0.8, 0.3, 0.2], [1.1, -0.9, 0.3], [0.9, 0.9, 0.0], [1.0, 0.2, 0.6]])


def test_box_occluder_single_scattering_near_a_wall():
    """Area light, box occluder between it and the points, a floor (wall) below
    them; exact single scattering by polygon clipping. Here the box's shadow
    crosses the light's edges (T-junctions of the visibility boundary), where
    the fixed-vertex proxy's mixed second derivatives keep an O(1) bias
    (docs/derivatives.md), so gradients are checked here and Hessians in the
    next test. Measured at 128x256, 4 rotations: gradient 3-11%, Jarosz 2008
    60-97%."""
    sigma = 0.1
    k = sigma / (4 * np.pi)
    tris = np.concatenate([box(BOX_LO, BOX_HI), quad([0, 0, -1], [4, 0, 0], [0, 4, 0])])
    sc = world(sigma, tris, [AreaLight(radiance=[1, 1, 1], **LIGHT_2x2)], albedo=0.5)
    G = np.array([fd(lambda y: box_single_reference(y, sigma), p)[0] for p in BOX_PTS])
    est = RecordEstimator(sc, EstimatorSettings(directions=(128, 256), multiple=False,
                                                light_samples=1024))
    (L, g, h, gb), _, _ = averaged(est, BOX_PTS, 4, seed=2)
    eg, eb = rel(g / k, G), rel(gb / k, G)
    assert eg.max() < 0.15, eg
    assert (eb > 4 * eg).all(), (eb, eg)
    Lref = np.array([box_single_reference(p, sigma) for p in BOX_PTS])
    assert np.abs(L / k / Lref - 1).max() < 0.03


def test_box_occluder_hessian_without_t_junctions():
    """A 4x4 light and a small box whose whole shadow (as seen from each
    point) falls inside the light: the visibility boundary has only the box's
    crease edges and corners, and gradients and Hessians converge.
    Measured (Frobenius, 4 rotations) at 64x128 / 128x256 / 256x512:
    gradient 25/14/7.5% and 59/16/4.5%, Hessian 48/25/13.5% and 94/28/14%;
    Jarosz 2008 gradient 72% and 65%."""
    sigma = 0.1
    k = sigma / (4 * np.pi)
    lo, hi, rect = np.array([-0.2, -0.2, 1.5]), np.array([0.2, 0.2, 2.0]), (-2.0, 2.0, -2.0, 2.0)

    def Lx(x):
        hidden = shadow_polygon(x, box_corners(lo, hi), 4.0, rect)
        return reach_integral(x, rect3(rect, 4.0), sigma) - reach_integral(x, hidden, sigma)
    pts = np.array([[0.3, 0.1, 0.5], [0.4, 0.4, 0.6]])
    for p in pts:   # no T-junction: the shadow is not clipped by the light's edges
        q = shadow_polygon(p, box_corners(lo, hi), 4.0, (-9, 9, -9, 9))
        assert np.abs(q[:, :2]).max() < 1.9
    ref = [fd(Lx, p) for p in pts]
    G = np.array([r[0] for r in ref])
    H = np.array([r[1] for r in ref])
    tris = np.concatenate([box(lo, hi), quad([0, 0, -1], [4, 0, 0], [0, 4, 0])])
    sc = world(sigma, tris, [AreaLight([0, 0, 4], [4, 0, 0], [0, 4, 0], [0, 0, -1], [1, 1, 1])])
    errs = []
    for grid in ((64, 128), (128, 256)):
        est = RecordEstimator(sc, EstimatorSettings(directions=grid, multiple=False,
                                                    light_samples=16))
        (L, g, h, gb), _, _ = averaged(est, pts, 4, seed=2)
        errs.append((rel(g / k, G), rel(h / k, H), rel(gb / k, G)))
    (g0, h0, _), (g1, h1, b1) = errs
    assert (g1 < g0).all() and (h1 < h0).all(), errs
    assert g1.max() < 0.22 and h1.max() < 0.35, errs
    assert (b1 > 2.5 * g1).all(), errs


def test_box_occluder_gradient_vs_common_random_numbers():
    """The reference the brief asks for: central differences of a high-sample
    radiance estimate with common random numbers (the estimator's own NEE
    value, 2^14 light samples, same seed at x ± h), at a penumbra point.
    The occlusion-aware gradient agrees with it, the unaware one does not."""
    sigma = 0.1
    tris = np.concatenate([box(BOX_LO, BOX_HI), quad([0, 0, -1], [4, 0, 0], [0, 4, 0])])
    sc = world(sigma, tris, [AreaLight(radiance=[1, 1, 1], **LIGHT_2x2)])
    x = np.array([1.1, -0.9, 0.3])
    crn = RecordEstimator(sc, EstimatorSettings(directions=16, multiple=False, derivatives=False,
                                                light_samples=1 << 14))

    def L(y):
        return crn.estimate(y[None], seed=7).single.L[0, 0]
    h = 0.02   # the penumbra is ~0.5 wide here; jumps of single samples average out
    g_ref = np.array([(L(x + h * e) - L(x - h * e)) / (2 * h) for e in np.eye(3)])
    est = RecordEstimator(sc, EstimatorSettings(directions=(128, 256), multiple=False,
                                                light_samples=16))
    (_, g, _, gb), _, _ = averaged(est, x[None], 4, seed=2)
    e_aware = np.linalg.norm(g[0] - g_ref) / np.linalg.norm(g_ref)
    e_unaware = np.linalg.norm(gb[0] - g_ref) / np.linalg.norm(g_ref)
    assert e_aware < 0.1, (e_aware, g[0], g_ref)
    assert e_unaware > 0.5, (e_unaware, gb[0], g_ref)


# --------------------------------------------------------------------------- exact: media

def test_uniform_medium_has_no_gradient_or_curvature():
    """Infinite medium, uniform source (METHOD.md): ∇L = HL = 0. The chosen
    control-variate formulation gives exactly 0 (the uniform part is
    differentiated in the moving frame, where it has no boundary); the
    paper's fixed-vertex march proxy ("naive") gives METHOD.md's spurious
    isotropic Hessian (measured 0.75 for σ_t = 0.5, 8.4 for σ_t = 2)."""
    one = lambda y: np.ones((len(y), 3))
    for sigma in (0.5, 2.0):
        sc = world(sigma)
        for mode in ("volume-cv", "naive"):
            est = RecordEstimator(sc, EstimatorSettings(directions=(16, 32), steps=16, near=0.02,
                                                        extent=30.0, medium_mode=mode))
            r = est.estimate(np.zeros((2, 3)), seed=0, source=one)
            ev = np.linalg.eigvalsh(r.multiple.hess[:, 0].mean(0))
            if mode == "volume-cv":
                assert np.abs(r.multiple.grad).max() < 1e-12
                assert np.abs(r.multiple.hess).max() < 1e-12
            else:
                assert ev.min() > 0.5 * sigma ** 2 * (1 + 2 * np.log(1 / (sigma * 0.1))) / 3


@pytest.mark.parametrize("sigma", [0.5, 2.0])
def test_smooth_source_known_answer(sigma):
    """S(y) = 1 + 0.3 y_x + 0.2 y_x², infinite medium, σ_s = σ_t: ∂L/∂x = 0.3,
    H_xx = 0.4, H_yy = H_zz = 0 at x = 0. Measured (volume-cv, 32x64, 32 steps,
    4 rotations): ∂L/∂x 0.291-0.298, H_xx 0.393-0.397, |H_yy| <= 0.002;
    patch-cv (METHOD.md's subtraction) H_xx 0.36-0.37, H_yy -0.05."""
    S = lambda y: (1 + 0.3 * y[:, 0] + 0.2 * y[:, 0] ** 2)[:, None] * np.ones((1, 3))
    est = RecordEstimator(world(sigma), EstimatorSettings(directions=(32, 64), steps=32, near=0.02,
                                                          extent=30.0))
    r = est.estimate(np.zeros((4, 3)), seed=1, source=S)
    g = r.multiple.grad[:, 0].mean(0)
    H = r.multiple.hess[:, 0].mean(0)
    assert abs(g[0] - 0.3) < 0.015 and np.abs(g[1:]).max() < 0.01, g
    assert abs(H[0, 0] - 0.4) < 0.02, H
    assert np.abs(H - np.diag([H[0, 0], 0, 0])).max() < 0.01, H


def test_cube_occluder_uniform_source_exact():
    """Uniform source c = 1 around an opaque cube (crease silhouettes):
    L = σ_s/σ [1 − (1/4π) Σ_visible faces ∫ e^(−σr) dΩ], exact. The medium's
    occlusion change is carried by the moving-frame term c·g(x). Measured at
    128x256: gradient 3-5%, Hessian 1-4% (12%/14% at the far point, where
    both are small); the Jarosz 2008 gradient 22-47% and not converging."""
    sigma, hs = 0.5, 0.5
    lo, hi = np.full(3, -hs), np.full(3, hs)

    def Lx(x):
        tot = 0.0
        for ax in range(3):
            for sgn in (-1, 1):
                if sgn * x[ax] <= hs:
                    continue
                o = [i for i in range(3) if i != ax]
                face = np.zeros((4, 3))
                face[:, ax] = sgn * hs
                face[:, o[0]] = [-hs, hs, hs, -hs]
                face[:, o[1]] = [-hs, -hs, hs, hs]
                tot += reach_integral(x, face, sigma)
        return 1 - tot / (4 * np.pi)
    pts = np.array([[1.2, 0.3, 0.1], [1.0, 0.9, 0.2], [0.3, 0.2, 1.5]])
    ref = [fd(Lx, p) for p in pts]
    G = np.array([r[0] for r in ref])
    H = np.array([r[1] for r in ref])
    est = RecordEstimator(world(sigma, box(lo, hi)), EstimatorSettings(directions=(128, 256),
                                                                       steps=8))
    _, (L, g, h, gb), _ = averaged(est, pts, 2, seed=0, source=lambda y: np.ones((len(y), 3)))
    eg, eh, eb = rel(g, G), rel(h, H), rel(gb, G)
    assert eg.max() < 0.07 and eh.max() < 0.07, (eg, eh)
    assert (eb > 3 * eg).all(), (eb, eg)


def test_box_near_a_wall_multiple_exact():
    """Multiple cache near a wall with a box between the points and the wall:
    a uniform medium source c and a prescribed surface radiance Lr0 (test
    hooks), so L = c σ_s/σ (1 − I/4π) + σ_s/(4π) Lr0 I with
    I = ∫_visible surfaces e^(−σr) dΩ (visible box faces + wall minus the
    box's projected hull), exact. Checked separately for the surface part
    (c = 0) and the medium part (Lr0 = 0). Measured at 64x128 / 128x256 /
    256x512: gradient 2-3% / 1.3% / 0.6%; Hessian 5-13% / 6-11.5% / 6-10%:
    the wall point revealed at the box's silhouette slides along the wall as
    x moves, and its transmittance changes with it, which fixed vertices do
    not follow (docs/derivatives.md, "sliding revealed points")."""
    sigma = 0.5
    blo, bhi = np.array([-0.5, -0.5, -0.6]), np.array([0.5, 0.5, -0.2])
    wall = (-4.0, 4.0, -4.0, 4.0)
    tris = np.concatenate([box(blo, bhi), quad([0, 0, -1], [4, 0, 0], [0, 4, 0])])

    def I(x):
        tot = reach_integral(x, rect3(wall, -1.0), sigma)
        tot -= reach_integral(x, shadow_polygon(x, box_corners(blo, bhi), -1.0, wall), sigma)
        c, hs = 0.5 * (blo + bhi), 0.5 * (bhi - blo)
        for ax in range(3):
            for sgn in (-1, 1):
                if sgn * (x[ax] - c[ax]) <= hs[ax]:
                    continue
                o = [i for i in range(3) if i != ax]
                face = np.tile(c, (4, 1))
                face[:, ax] += sgn * hs[ax]
                face[:, o[0]] += hs[o[0]] * np.array([-1, 1, 1, -1])
                face[:, o[1]] += hs[o[1]] * np.array([-1, -1, 1, 1])
                tot += reach_integral(x, face, sigma)
        return tot
    pts = np.array([[0.6, 0.1, 0.3], [-0.9, -0.4, 0.4]])
    ref = [fd(I, p) for p in pts]
    GI = np.array([r[0] for r in ref])
    HI = np.array([r[1] for r in ref])
    est = RecordEstimator(world(sigma, tris), EstimatorSettings(directions=(128, 256), steps=8))
    pref = sigma / (4 * np.pi)
    for c, Lr0 in ((0.0, 3.0), (1.0, 0.0)):
        k = pref * (Lr0 - c / sigma)          # L = const + k I
        _, (L, g, h, gb), _ = averaged(
            est, pts, 2, seed=4, source=lambda y: np.full((len(y), 3), c),
            surface_source=lambda s, n: np.full((len(s), 3), Lr0))
        eg, eh = rel(g, k * GI), rel(h, k * HI)
        assert eg.max() < 0.03 and eh.max() < 0.15, (c, Lr0, eg, eh)


# --------------------------------------------------------------------------- delta lights

def test_delta_lights_closed_form_vs_differences():
    """Point and spot lights: the closed-form value, gradient and Hessian of
    σ_s/(4π) I A(ω) T/d² against central differences of the estimator's own
    (deterministic) value, in the lit region; zero in the box's hard shadow."""
    sigma = 0.3
    lights = [PointLight([0.3, -0.2, 3.0], [20, 10, 5]),
              SpotLight([-0.4, 0.5, 3.5], [0.1, -0.1, -1], [30, 30, 30],
                        cos_half=np.cos(0.6), smooth=(1 - np.cos(0.6)) * 0.5)]
    sc = world(sigma, box(BOX_LO, BOX_HI), lights)
    est = RecordEstimator(sc, EstimatorSettings(directions=16, multiple=False, light_samples=1))

    def L(y):
        return est.estimate(np.asarray(y)[None], seed=0).single.L[0]
    for x in ([1.3, 0.2, 0.5], [-0.9, 1.1, 0.1]):
        x = np.array(x)
        r = est.estimate(x[None], seed=0).single
        for c in range(3):
            g, H = fd(lambda y: L(y)[c], x, h=1e-4)
            assert np.allclose(r.grad[0, c], g, rtol=1e-5, atol=1e-9 * abs(r.L[0, c]))
            assert np.allclose(r.hess[0, c], H, rtol=1e-3, atol=1e-6 * np.abs(H).max())
    assert np.abs(est.estimate(np.array([[0.3, -0.2, 0.5]]), seed=0).single.L).max() == 0


# --------------------------------------------------------------------------- plumbing

def test_march_plan_is_unbiased():
    rng = np.random.default_rng(0)
    for sigma, K, trunc in ((0.5, 16, False), (2.0, 4, True)):
        t, mu = march_plan(rng, 10000, K, 0.02, 30.0, sigma, 0.5, trunc)
        est = (mu * np.exp(-sigma * t) * t).sum(1)
        exact = (1 - np.exp(-sigma * 30) * (1 + sigma * 30)) / sigma ** 2 if trunc else 1 / sigma ** 2
        assert abs(est.mean() / exact - 1) < 4 * est.std() / np.sqrt(len(est)) / exact + 1e-3


def _boxed_lamp(*more_lights):
    """A box occluder over a floor under the 2x2 lamp, three points (lit,
    lit, umbra) and small estimator settings."""
    tris = np.concatenate([box(BOX_LO, BOX_HI), quad([0, 0, -1], [4, 0, 0], [0, 4, 0])])
    sc = world(0.2, tris, [AreaLight(radiance=[3, 2, 1], **LIGHT_2x2), *more_lights], albedo=0.6)
    pts = np.array([[0.5, 0.2, 0.4], [1.5, -1.0, 0.0], [0.0, 0.0, 0.8]])
    return sc, tris, pts, dict(directions=256, steps=4, light_samples=8)


def test_derivatives_do_not_change_values_and_shapes():
    sc, tris, pts, s = _boxed_lamp()
    a = RecordEstimator(sc, EstimatorSettings(**s)).estimate(pts, seed=5)
    b = RecordEstimator(sc, EstimatorSettings(derivatives=False, **s)).estimate(pts, seed=5)
    for cache in ("single", "multiple"):
        ca, cb = getattr(a, cache), getattr(b, cache)
        assert ca.L.shape == (3, 3) and ca.grad.shape == (3, 3, 3)
        assert ca.hess.shape == (3, 3, 3, 3) and ca.baseline_grad.shape == (3, 3, 3)
        assert np.array_equal(ca.L, cb.L)
        assert np.allclose(ca.hess, np.swapaxes(ca.hess, -1, -2), atol=1e-12 * np.abs(ca.hess).max())
        assert np.isfinite(ca.hess).all()
    assert (a.multiple.L > 0).all() and (a.single.L[:, 0] >= a.single.L[:, 2]).all()
    assert a.single.L[:2].min() > 0 and a.single.L[2].max() == 0     # lit, lit, umbra
    # Cycles' default volume bounces = 0: single scattering only
    sc0 = world(0.2, tris, [AreaLight(radiance=[3, 2, 1], **LIGHT_2x2)], albedo=0.6,
                bounces=Bounces(volume=0))
    c = RecordEstimator(sc0, EstimatorSettings(**s)).estimate(pts, seed=5)
    assert np.array_equal(c.multiple.L, np.zeros((3, 3)))
    assert np.allclose(c.single.L, a.single.L)



def test_baseline_without_the_proxy_is_the_same_baseline():
    """proxy=False (what cache1 asks for) skips the occlusion-aware
    derivatives only: the values and the Jarosz gradient are those of the
    full estimate, bit for bit, and ∇L, HL keep just the delta lights'
    closed forms (a point light here, so they are not all zero)."""
    sc, _, pts, s = _boxed_lamp(PointLight(position=[1.5, 1.5, 1.5], intensity=[5, 5, 5]))
    full = RecordEstimator(sc, EstimatorSettings(**s)).estimate(pts, seed=5)
    base = RecordEstimator(sc, EstimatorSettings(proxy=False, **s)).estimate(pts, seed=5)
    for cache in ("single", "multiple"):
        a, b = getattr(full, cache), getattr(base, cache)
        assert np.array_equal(a.L, b.L)
        assert np.array_equal(a.baseline_grad, b.baseline_grad)
        assert np.abs(a.grad - b.grad).max() > 0          # the proxy's part is gone
    # the single cache's ∇L and HL: the point light's closed forms, nothing else
    delta = RecordEstimator(sc, EstimatorSettings(**s))
    from volcache.core.estimator import delta_lights
    _, dg, dh, _ = delta_lights(pts, delta.lights, delta.caster, delta.geom)
    assert np.abs(dg).max() > 0
    assert np.array_equal(base.single.grad, dg) and np.array_equal(base.single.hess, dh)
    assert not base.multiple.grad.any() and not base.multiple.hess.any()

@pytest.mark.parametrize("angle", [0.6, 0.0])
def test_single_skip_leaves_a_light_out_of_the_single_cache_only(angle):
    """single_skip (the renderer samples a sun along its camera rays): in
    the fog box lit by its lamp and a sun, the single estimate with the sun
    skipped is the lamp-only box's single estimate (value, ∇L, HL,
    baseline), to rounding; the multiple estimate still sees the medium the
    sun lights, bit for bit the estimate without the skip. The sun matters:
    alone it gives more single scattering than the lamp at most points. A
    sun with a disk wide enough for grid rays to hit (light sampling, the
    proxy's distant emitters) and one of angle 0 (closed form,
    `delta_lights`)."""
    from volcache.core.scene import SunLight
    from volcache.tests.test_placement import lamp_box, medium_points
    sun = SunLight(direction=np.array([0.3, -0.4, 0.866]), irradiance=np.array([4.0, 3.0, 2.0]),
                   angle=angle, name="Sun")
    lamp_only = lamp_box()
    sc, sun_only = lamp_box(), lamp_box()
    sc.lights = lamp_only.lights + [sun]
    sun_only.lights = [sun]
    pts = medium_points(sc, 8, seed=3)
    s = dict(directions=128, steps=4, light_samples=16)
    skip = RecordEstimator(sc, EstimatorSettings(single_skip=(1,), **s)).estimate(pts, seed=5)
    every = RecordEstimator(sc, EstimatorSettings(**s)).estimate(pts, seed=5)
    alone = RecordEstimator(lamp_only, EstimatorSettings(**s)).estimate(pts, seed=5)
    for f in ("L", "grad", "hess", "baseline_grad"):
        a, b = getattr(skip.single, f), getattr(alone.single, f)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * max(np.abs(b).max(), 1e-30))
    assert np.array_equal(skip.multiple.L, every.multiple.L)
    assert (skip.multiple.L > 0).all()
    by_sun = RecordEstimator(sun_only, EstimatorSettings(**s)).estimate(pts, seed=5).single.L
    assert (by_sun.sum(axis=1) > alone.single.L.sum(axis=1)).sum() >= 5, (by_sun, alone.single.L)
    with pytest.raises(ValueError, match="single_skip"):
        RecordEstimator(sc, EstimatorSettings(single_skip=(5,), **s))


def test_patch_sums_match_differences_of_their_own_function():
    """proxy.patch_sum's factored product rule against central differences of
    Σ val · G(x) · Ω(x) for random triangles, both G kinds, far vertices."""
    from volcache.core import proxy
    from volcache.core.derivatives import triangle_solid_angle
    rng = np.random.default_rng(0)
    J, P = 40, 3
    x0 = rng.normal(size=(P, 3))
    p = np.sort(rng.integers(0, P, J))
    y = [rng.normal(size=(J, 3)) * 3 for _ in range(3)]
    val, T = rng.random((J, 3)), rng.random((J, 3))
    sig = np.array([0.3, 0.5, 1.0])
    far = np.zeros(J, bool)
    r0 = np.linalg.norm(y[1] - x0[p], axis=1)
    for kind in ("T", "h"):
        (v, g, h), = proxy.patch_sum(P, x0, p, *y, y[1], [(val, T, sig, kind)], far)
        for q in range(P):
            m = p == q

            def f(x, c):
                om = triangle_solid_angle(np.broadcast_to(x, (m.sum(), 3)), *(yy[m] for yy in y))[0]
                r = np.linalg.norm(y[1][m] - x, axis=1)
                # "h" is h(r) - 1/σ (the same in a sum over a closed tiling)
                G = (T[m, c] * np.exp(-sig[c] * (r - r0[m])) if kind == "T"
                     else -np.exp(-sig[c] * r) / sig[c])
                return np.sum(val[m, c] * G * om)
            for c in range(3):
                gf, hf = fd(lambda x: f(x, c), x0[q], h=1e-4)
                assert abs(v[q, c] - f(x0[q], c)) < 1e-12
                assert np.allclose(g[q, c], gf, rtol=1e-6, atol=1e-9)
                assert np.allclose(h[q, c], hf, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("bounces", [Bounces(), Bounces(total=3, diffuse=1, volume=2)])
def test_values_match_a_brute_force_path_traced_estimate(bounces):
    """single + multiple at a point = σ_s E[L_i] over uniform directions traced
    by the path tracer itself (an emissive mesh, which its camera-like first
    segment sees), with the scene's bounce limits. Measured: agreement
    within 0.1-0.5% (the noise is 2-3% per record here)."""
    from volcache.core.sampling import uniform_sphere
    tris = np.concatenate([quad([0, 0, -1], [3, 0, 0], [0, 3, 0]),
                           quad([0, 0, 2.5], [0.7, 0, 0], [0, 0.7, 0])])
    sc = Scene(camera=CAM, width=8, height=8, surface_vertices=tris,
               surface_material=np.array([0, 0, 1, 1], np.int32),
               material_albedo=[[0.7, 0.6, 0.5], [0, 0, 0]], material_emission=[[0, 0, 0], [4, 4, 4]],
               medium=Medium([0.3] * 3, [0.05, 0.1, 0.2], fills_world=True), bounces=bounces)
    x = np.array([[0.4, 0.2, 0.3]])
    est = RecordEstimator(sc, EstimatorSettings(directions=1024, steps=8, light_samples=64,
                                                derivatives=False))
    n_rec = 8
    r = est.estimate(np.repeat(x, n_rec, 0), seed=0)
    tot = r.single.L + r.multiple.L
    tr = est.tracer
    tr.max_total, tr.max_diffuse, tr.max_volume = bounces.total - 1, bounces.diffuse, bounces.volume - 1
    rng = np.random.default_rng(1)
    n = 1 << 16
    acc = tr.trace(np.repeat(x, n, 0), uniform_sphere(rng.random((n, 2))), np.full(n, np.inf),
                   rng, None)
    Li = 0.3 * acc.values.sum(0)
    ref, ref_err = Li.mean(0), Li.std(0) / np.sqrt(n)
    err = np.sqrt(ref_err ** 2 + tot.var(0) / n_rec)
    assert (np.abs(tot.mean(0) - ref) < 4 * err).all(), (tot.mean(0), ref, err)
    assert (r.multiple.L.mean(0) > 0.3 * tot.mean(0)).all()      # multiple scattering matters here


# --------------------------------------------------------------------------- the near floor

def test_multiple_derivatives_stay_bounded_at_a_container_wall():
    """A uniform source (c = 1, albedo 1) in a closed container: the multiple
    cache's derivatives near the container's top face. Closer than the near
    radius the medium's end points are differentiated as if at `near` (the
    estimator's near floor), so from δ = near to near/20 the largest |λ| / L
    grows 3.5x (measured, 32x64 directions); without the floor the exit
    triangles at distance δ made it 30x (625 against 21). Ten near radii in,
    where the floor does not act, the derivatives are the exact field's:
    L = 1 − (1/4π) Σ_faces ∫ e^(−σr) dΩ (measured: ∂L/∂z 0.2%, H_zz 3%)."""
    from volcache.tests.conftest import box_triangles
    sigma = 0.5
    sc = Scene(camera=CAM, width=8, height=8, surface_vertices=np.zeros((0, 3, 3)),
               surface_material=np.zeros(0, np.int32), material_albedo=[[0.0] * 3],
               material_emission=[[0, 0, 0]],
               medium=Medium([sigma] * 3, [0, 0, 0], fills_world=False),
               boundary_vertices=box_triangles((-1, -1, -1), (1, 1, 1)), lights=[],
               bounces=Bounces())
    faces = []
    for ax in range(3):
        for sgn in (-1, 1):
            o = [i for i in range(3) if i != ax]
            f = np.zeros((4, 3))
            f[:, ax] = sgn
            f[:, o[0]] = [-1, 1, 1, -1]
            f[:, o[1]] = [-1, -1, 1, 1]
            faces.append(f)

    def exact(x):
        return 1 - sum(reach_integral(x, f, sigma) for f in faces) / (4 * np.pi)
    est = RecordEstimator(sc, EstimatorSettings(directions=(32, 64), steps=8))
    near = est.near_radius()
    one = lambda y: np.ones((len(y), 3))

    def at(frac):
        x = np.array([0.1, 0.2, 1 - frac * near])
        _, (L, g, h, _), _ = averaged(est, x[None], 4, seed=0, source=one)
        return x, L[0], g[0], h[0]
    worst = {}
    for frac in (1.0, 0.05):
        _, L, _, h = at(frac)
        worst[frac] = np.abs(np.linalg.eigvalsh(h)).max() / L
    assert worst[0.05] < 5 * worst[1.0], worst
    x, L, g, h = at(10.0)
    G, H = fd(exact, x)
    assert abs(g[2] - G[2]) < 0.02 * abs(G[2]), (g, G)
    assert abs(h[2, 2] - H[2, 2]) < 0.1 * abs(H[2, 2]), (h, H)


# --------------------------------------------------------------------------- outline_fill

def sphere_reference(x, c, r):
    """Solid angle of a sphere (centre c, radius r) from x: 2 pi (1 - cos)."""
    d2 = ((np.asarray(x) - c) ** 2).sum()
    return 2 * np.pi * (1 - np.sqrt(1 - r * r / d2))


def small_light_errors(sc, pts, ref, rot=4, seed=5):
    """Worst relative gradient and Hessian errors of the single cache at
    1,024 directions against `ref` (a function of x: the closed form / k),
    without and with `outline_fill`."""
    sigma = sc.medium.sigma_t[0]
    k = sigma / (4 * np.pi)
    fds = [fd(ref, p) for p in pts]
    G, H = np.array([q[0] for q in fds]), np.array([q[1] for q in fds])
    errs = {}
    for fill in (False, True):
        est = RecordEstimator(sc, EstimatorSettings(directions=1024, multiple=False,
                                                    outline_fill=fill))
        (L, g, h, gb), _, _ = averaged(est, pts, rot, seed=seed)
        errs[fill] = (rel(g / k, G).max(), rel(h / k, H).max())
    return errs


def test_outline_fill_gives_a_small_lights_derivatives_where_the_proxy_cannot():
    """A sphere light (r 0.25) 1.2 m away in a thin fog subtends a few of
    1,024 grid cells: the proxy's triangles across its outline take the
    background and its gradient comes out at about half; `outline_fill`
    gives those triangles' light back in area measure. Measured, worst of
    three points against differences of the closed form (4 rotations):
    gradient 54% -> 20%, Hessian 45% -> 37%."""
    from volcache.core.scene import SphereLight
    sigma, c, r = 1e-3, np.array([0.0, 0.0, 2.0]), 0.25
    sc = world(sigma, lights=[SphereLight(c, r, [1, 1, 1])])
    pts = c + np.array([[1.2, 0, 0], [0, 0.9, -0.8], [-0.7, -0.7, 0.6]])
    errs = small_light_errors(sc, pts, lambda y: sphere_reference(y, c, r))
    assert errs[True][0] < 0.3 and errs[True][0] < 0.5 * errs[False][0], errs
    assert errs[True][1] < errs[False][1], errs


@pytest.mark.parametrize("kind", ["area light", "emissive mesh"])
def test_outline_fill_also_gives_a_small_emitters_derivatives(kind):
    """A 0.4 m square emitter 1.5 m above the points (a few grid cells), as
    a light object and as an emissive mesh quad: the fill applies to both.
    Measured (worst of three points, 4 rotations): gradient 84% -> 12%,
    Hessian 84% -> 13%, the same for both."""
    sigma, z, a = 1e-3, 1.5, 0.2
    if kind == "area light":
        sc = world(sigma, lights=[AreaLight(position=[0, 0, z], u_axis=[2 * a, 0, 0],
                                            v_axis=[0, 2 * a, 0], normal=[0, 0, -1],
                                            radiance=[1, 1, 1])])
    else:
        sc = world(sigma, quad([0, 0, z], [0, a, 0], [a, 0, 0]))   # wound to face down
        sc = Scene(camera=sc.camera, width=8, height=8, surface_vertices=sc.surface_vertices,
                   surface_material=np.zeros(2, np.int32), material_albedo=[[0, 0, 0]],
                   material_emission=[[1, 1, 1]], medium=sc.medium, lights=[],
                   bounces=Bounces())
    pts = np.array([[0.3, 0.1, 0.0], [-0.5, 0.4, 0.2], [0.1, -0.7, -0.3]])
    errs = small_light_errors(sc, pts, lambda y: reach_integral(y, rect3((-a, a, -a, a), z),
                                                                sigma))
    assert errs[True][0] < 0.5 * errs[False][0], errs
    assert errs[True][1] < 0.5 * errs[False][1], errs


def test_outline_fill_converges_under_an_occluder_edge_as_the_proxy_does():
    """The penumbra of METHOD.md's straight edge with `outline_fill`: where
    the occluder hides the light its rays end on the occluder, whose
    triangles take the light, so nothing is filled in there and the
    occlusion change stays the proxy's. Measured 20% / 10.5% / 5.4%
    (gradient) and 21% / 9.4% / 5.1% (H_xx) for 32x64 ... 128x256, against
    the proxy alone's 16% / 9% / 4.5%; the earlier control variate
    (proxy(occluded) - proxy(unoccluded) + the unoccluded light in area
    measure, docs/cache.md §13) added the hidden part of the light's outline
    and gave 40% / 21% / 11%."""
    (g0, h0), (g1, h1), (g2, h2) = errs = edge_errors(outline_fill=True)
    assert g0 > g1 > g2 and h0 > h1 > h2, errs
    assert g2 < 0.07 and h2 < 0.07, errs
    assert g0 < 0.25 and h0 < 0.25, errs
