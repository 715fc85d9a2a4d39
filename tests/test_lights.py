"""Light samplers (core/lights.py): Monte Carlo irradiance from each light's
own sampling against closed forms, and the pdfs MIS needs (sampling vs
evaluation from a hit, normalisation over the light's solid angle)."""

import numpy as np
import pytest

from volcache.core.lights import LightSet
from volcache.core.raycast import RayCaster
from volcache.core.sampling import (dot, equiangular_invert, equiangular_pdf, equiangular_sample,
                                    equiangular_setup,
                                    uniform_sphere)
from volcache.core.scene import (AreaLight, Camera, PointLight, Scene, SoftPointLight, SphereLight,
                                 SpotLight, SunLight)

N = 200_000


def scene_with(lights=(), tris=None, emission=None, background=(0, 0, 0)):
    kw = {}
    if tris is not None:
        tris = np.asarray(tris, np.float64)
        kw = dict(surface_vertices=tris, surface_material=np.arange(len(tris)),
                  material_albedo=np.zeros((len(tris), 3)), material_emission=emission)
    return Scene(camera=Camera.look_at((0, -5, 1), (0, 0, 0)), width=4, height=4,
                 lights=list(lights), background=background, **kw)


def only(scene):
    ls = LightSet(scene)
    assert len(ls) == 1
    return ls.lights[0]


def irradiance(light, p, n, seed=0, count=N):
    """MC irradiance at point p (3,) with normal n (3,) (zero: fluence in a
    medium) from the light's own sampling, and its standard error."""
    rng = np.random.default_rng(seed)
    P = np.broadcast_to(np.asarray(p, float), (count, 3)).copy()
    Nn = np.broadcast_to(np.asarray(n, float), (count, 3)).copy()
    wi, dist, L, pdf = light.sample(P, Nn, rng.random((count, 2)))
    cos = np.maximum(dot(wi, Nn), 0.0) if np.any(n) else np.ones(count)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(pdf[:, None] > 0, L * cos[:, None] / pdf[:, None], 0.0)
    return f.mean(axis=0), f.std(axis=0) / np.sqrt(count)


def lambert_polygon(verts, p, n):
    """Irradiance / radiance of a uniform polygon fully above the horizon of
    (p, n): Lambert's formula, E/L = |sum theta_i n.(r_i x r_i+1)/|..|| / 2."""
    r = np.asarray(verts, float) - p
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    total = 0.0
    for i in range(len(r)):
        a, b = r[i], r[(i + 1) % len(r)]
        c = np.cross(a, b)
        theta = np.arctan2(np.linalg.norm(c), a @ b)
        total += theta * (n @ c) / np.linalg.norm(c)
    return abs(total) / 2


def rotation(ax, ay):
    cx, sx, cy, sy = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    return ry @ rx


# --------------------------------------------------------------------------- area

def tilted_area(shape, sx=1.2, sy=0.6):
    R = rotation(0.35, -0.25)
    c = np.array([0.3, -0.2, 2.0])
    return AreaLight(c, R[:, 0] * sx, R[:, 1] * sy, -R[:, 2], (2.0, 1.0, 0.5), shape), R, c


def test_area_rectangle_irradiance_matches_lambert_formula():
    light, R, c = tilted_area("rectangle")
    s = only(scene_with([light]))
    corners = [c + R[:, 0] * 0.6 * a + R[:, 1] * 0.3 * b for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    for p, n in (((0, 0, 0), (0, 0, 1)), ((1.0, 0.5, 0.3), (0.3, 0.1, 0.95))):
        p, n = np.array(p, float), np.array(n, float) / np.linalg.norm(n)
        est, err = irradiance(s, p, n)
        exact = light.radiance * lambert_polygon(corners, p, n)
        np.testing.assert_allclose(est, exact, rtol=5 * err.max() / exact.max() + 1e-3)
        assert np.all(np.abs(est - exact) < 5 * err + 1e-9)


def test_area_ellipse_irradiance_matches_fine_polygon():
    light, R, c = tilted_area("ellipse")
    s = only(scene_with([light]))
    phi = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    poly = c + np.outer(0.6 * np.cos(phi), R[:, 0]) + np.outer(0.3 * np.sin(phi), R[:, 1])
    p, n = np.zeros(3), np.array([0.0, 0.0, 1.0])
    est, err = irradiance(s, p, n)
    exact = light.radiance * lambert_polygon(poly, p, n)
    assert np.all(np.abs(est - exact) < 5 * err + 1e-4 * exact)


def test_disk_irradiance_on_axis_closed_form():
    R_, h = 0.5, 1.5
    light = AreaLight((0, 0, h), (2 * R_, 0, 0), (0, 2 * R_, 0), (0, 0, -1), (1, 1, 1), "ellipse")
    est, err = irradiance(only(scene_with([light])), np.zeros(3), np.array([0, 0, 1.0]))
    exact = np.pi * R_ ** 2 / (h ** 2 + R_ ** 2)
    assert abs(est[0] - exact) < 5 * err[0]
    # a factor pi (radiance taken as P / A) would be far outside the noise
    assert abs(est[0] * np.pi - exact) > 100 * err[0]


def test_area_light_is_one_sided():
    light = AreaLight((0, 0, 1), (1, 0, 0), (0, 1, 0), (0, 0, -1), (1, 1, 1))
    s = only(scene_with([light]))
    est, _ = irradiance(s, np.array([0, 0, 2.0]), np.array([0, 0, -1.0]), count=1000)
    assert np.all(est == 0)
    o = np.array([[0.1, 0.1, 2.0], [0.1, 0.1, 0.0]])
    d = np.array([[0, 0, -1.0], [0, 0, 1.0]])
    t, _ = s.intersect(o, d, np.full(2, np.inf))
    assert np.isinf(t[0]) and t[1] == pytest.approx(1.0)


# --------------------------------------------------------------------------- sphere

def test_sphere_irradiance_outside_closed_form():
    r, Le = 0.3, np.array([3.0, 2.0, 1.0])
    light = SphereLight((0, 0, 2.0), r, Le)
    s = only(scene_with([light]))
    for n in ((0, 0, 1.0), (np.sin(0.5), 0, np.cos(0.5))):
        n = np.array(n)
        est, err = irradiance(s, np.zeros(3), n)
        exact = Le * np.pi * (r / 2.0) ** 2 * n[2]   # cap fully above the horizon
        assert np.all(np.abs(est - exact) < 5 * err + 1e-12)


def test_sphere_lights_its_inside_like_cycles():
    """Cycles' sphere light emits toward its inside too: a surface inside sees
    pi L, a medium point 4 pi L (fluence)."""
    Le = np.array([1.0, 2.0, 3.0])
    s = only(scene_with([SphereLight((0, 0, 0), 1.0, Le)]))
    est, err = irradiance(s, np.array([0.2, 0.1, -0.3]), np.array([0, 0, 1.0]))
    assert np.all(np.abs(est - np.pi * Le) < 5 * err + 1e-9)
    est, _ = irradiance(s, np.array([0.2, 0.1, -0.3]), np.zeros(3), count=1000)
    np.testing.assert_allclose(est, 4 * np.pi * Le, rtol=1e-12)
    # a ray from inside hits the far side
    t, _ = s.intersect(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.full(1, np.inf))
    assert t[0] == pytest.approx(1.0)


# --------------------------------------------------------------------------- soft point

def test_soft_point_irradiance_is_a_disk_facing_the_point():
    """Cycles' Soft Falloff: a disk of the sphere's radiance facing the
    shading point. On a surface facing the light at distance d that is the
    disk's on-axis irradiance L pi r^2 / (d^2 + r^2) (the sphere's is
    L pi r^2 / d^2), finite even inside the radius; tilted by a, the disk
    still faces the point, so the irradiance is that times cos a."""
    r, Le = 0.5, np.array([3.0, 2.0, 1.0])
    s = only(scene_with([SoftPointLight((0, 0, 2.0), r, Le)]))
    for d in (2.0, 0.6, 0.2):
        p = np.array([0, 0, 2.0 - d])
        for a in (0.0, 0.4):
            n = np.array([np.sin(a), 0, np.cos(a)])
            est, err = irradiance(s, p, n)
            exact = Le * np.pi * r * r / (d * d + r * r) * np.cos(a)
            assert np.all(np.abs(est - exact) < 5 * err + 1e-12), (d, a, est, exact)
            sphere = Le * np.pi * r * r / (d * d) * np.cos(a)
            if d < 1.0:     # the sphere would be far off here (and inside it at 0.2)
                assert np.all(np.abs(est - sphere) > 20 * err)
    # in a medium (fluence): the disk's solid angle 2 pi (1 - d / sqrt(d^2 + r^2))
    d = 0.7
    est, err = irradiance(s, np.array([0.0, d, 2.0]), np.zeros(3))
    exact = Le * 2 * np.pi * (1 - d / np.hypot(d, r))
    assert np.all(np.abs(est - exact) < 5 * err + 1e-12)


def test_soft_point_rays_find_the_disk_facing_their_origin():
    s = only(scene_with([SoftPointLight((0, 0, 2.0), 0.5, (1, 1, 1))]))
    o = np.array([[0, 0, 0.0], [3.0, 0, 2.0], [0.45, 0, 0.0], [0.55, 0, 0.0], [0, 0, 4.0]])
    c = np.array([0, 0, 2.0])
    d = np.array([[0, 0, 1.0], [-1.0, 0, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, -1.0]])
    t, _ = s.intersect(o, d, np.full(len(o), np.inf))
    # the disk faces each origin: through its centre from below, from the side
    # and from above alike; a vertical ray from (0.45, 0, 0) crosses the disk
    # tilted toward that origin inside its radius, one from 0.55 misses it
    np.testing.assert_allclose(t[[0, 1, 4]], [2.0, 3.0, 2.0])
    q = o[2] + t[2] * d[2] - c
    w = (c - o[2]) / np.linalg.norm(c - o[2])
    assert abs(q @ w) < 1e-12 and np.linalg.norm(q) <= 0.5
    assert np.isinf(t[3])
    # away from the light: no hit
    t, _ = s.intersect(np.zeros((1, 3)), np.array([[0, 0, -1.0]]), np.full(1, np.inf))
    assert np.isinf(t[0])


# --------------------------------------------------------------------------- sun, background

def test_sun_cone_irradiance_is_the_given_irradiance():
    E = np.array([3.0, 2.0, 1.0])
    for ang in (np.radians(0.53), np.radians(10.0), np.radians(40.0)):
        sun = SunLight((0.2, -0.3, 1.0), E, ang)
        s = only(scene_with([sun]))
        est, err = irradiance(s, np.zeros(3), sun.direction)
        assert np.all(np.abs(est - E) < 5 * err + 1e-9 * E)
        tilt = np.array([0.0, 0.0, 1.0])
        est, err = irradiance(s, np.zeros(3), tilt)
        assert np.all(np.abs(est - E * sun.direction[2]) < 5 * err + 1e-9 * E)


def test_delta_sun_point_spot_values():
    E = np.array([1.0, 2.0, 3.0])
    s = only(scene_with([SunLight((0, 0, 1), E, 0.0)]))
    assert s.delta
    wi, dist, L, pdf = s.sample(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 2)))
    assert np.isinf(dist).all() and (pdf == 1).all()
    np.testing.assert_allclose(L, [E, E])
    I = np.array([4.0, 4.0, 4.0])
    s = only(scene_with([PointLight((0, 0, 2), I)]))
    wi, dist, L, pdf = s.sample(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)))
    np.testing.assert_allclose(L[0], I / 4)
    np.testing.assert_allclose(wi[0], (0, 0, 1))
    # spot: full inside the inner cone, Cycles' smoothstep in the blend zone,
    # zero outside; no cos factor and no cone normalisation
    cos_half, blend = np.cos(np.radians(30)), 0.4
    smooth = (1 - cos_half) * blend
    spot = only(scene_with([SpotLight((0, 0, 0), (0, 0, -1), I, cos_half, smooth)]))
    ang = np.radians([0.0, 20.0, 29.0, 31.0])
    p = np.stack([np.sin(ang), 0 * ang, -np.cos(ang)], 1) * 2.0
    _, _, L, _ = spot.sample(p, np.zeros_like(p), np.zeros((4, 2)))
    x = np.clip((np.cos(ang) - cos_half) / smooth, 0, 1)
    np.testing.assert_allclose(L[:, 0], I[0] / 4 * x * x * (3 - 2 * x), rtol=1e-12)
    assert L[0, 0] == pytest.approx(1.0) and L[3, 0] == 0
    hard = only(scene_with([SpotLight((0, 0, 0), (0, 0, -1), I, cos_half, 0.0)]))
    _, _, L, _ = hard.sample(p, np.zeros_like(p), np.zeros((4, 2)))
    np.testing.assert_allclose(L[:, 0], [1, 1, 1, 0])


def test_background_irradiance_and_fluence():
    bg = np.array([0.3, 0.4, 0.5])
    s = only(scene_with(background=bg))
    est, err = irradiance(s, np.zeros(3), np.array([0, 0.6, 0.8]))
    np.testing.assert_allclose(est, np.pi * bg, rtol=1e-9)   # cosine sampling: exact
    est, _ = irradiance(s, np.zeros(3), np.zeros(3), count=1000)
    np.testing.assert_allclose(est, 4 * np.pi * bg, rtol=1e-12)


# --------------------------------------------------------------------------- emissive mesh

def mesh_scene():
    tris = np.array([[[-1, -1, 2], [1, -1, 2], [1, 1, 2.5]],
                     [[-0.5, 0.5, 1.5], [0.5, 0.8, 1.5], [0.0, 1.2, 1.8]],
                     [[3, 3, 0], [4, 3, 0], [3, 4, 0]]])  # not emitting
    em = np.array([[1.0, 1.0, 1.0], [4.0, 2.0, 0.5], [0.0, 0.0, 0.0]])
    return scene_with(tris=tris, emission=em), tris, em


def test_mesh_light_irradiance_matches_lambert_formula():
    sc, tris, em = mesh_scene()
    s = only(sc)
    p, n = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    est, err = irradiance(s, p, n)
    exact = sum(em[i] * lambert_polygon(tris[i], p, n) for i in range(2))
    assert np.all(np.abs(est - exact) < 5 * err + 1e-12)
    # two-sided: from above the emitters shine too
    p2, n2 = np.array([0.0, 0.0, 4.0]), np.array([0.0, 0.0, -1.0])
    est, err = irradiance(s, p2, n2)
    exact = sum(em[i] * lambert_polygon(tris[i], p2, n2) for i in range(2))
    assert np.all(np.abs(est - exact) < 5 * err + 1e-12)


# --------------------------------------------------------------------------- MIS pdfs

def hit_pdf(light, o, d, n):
    """The pdf a light reports for a ray that found it (NaN-free), or 0."""
    t, _ = light.intersect(o, d, np.full(len(o), np.inf))
    ok = np.isfinite(t)
    pdf = np.zeros(len(o))
    pdf[ok] = light.pdf_hit(o[ok], d[ok], t[ok], n[ok])
    return pdf, t


@pytest.mark.parametrize("case", ["rect", "ellipse", "sphere_out", "sphere_in_surface",
                                  "sphere_in_medium", "soft_point", "soft_point_inside"])
def test_hittable_pdf_sampled_equals_evaluated(case):
    rng = np.random.default_rng(1)
    M = 5000
    if case in ("rect", "ellipse"):
        light = tilted_area("rectangle" if case == "rect" else "ellipse")[0]
        p, n = np.array([0.2, 0.1, 0.0]), np.array([0, 0, 1.0])
    elif case.startswith("soft_point"):
        light = SoftPointLight((0.3, -0.2, 2.0), 0.4, (1, 1, 1))
        p = np.array([0.0, 0.0, 1.8 if case == "soft_point_inside" else 0.0])
        n = np.zeros(3)
    else:
        light = SphereLight((0, 0, 2.0), 0.4 if case == "sphere_out" else 3.0, (1, 1, 1))
        p = np.zeros(3)
        n = np.zeros(3) if case == "sphere_in_medium" else np.array([0, 0, 1.0])
    s = only(scene_with([light]))
    P, Nn = np.tile(p, (M, 1)), np.tile(n, (M, 1))
    wi, dist, L, pdf = s.sample(P, Nn, rng.random((M, 2)))
    ok = pdf > 0
    assert ok.mean() > 0.4
    pe, t = hit_pdf(s, P[ok], wi[ok], Nn[ok])
    np.testing.assert_allclose(t, dist[ok], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pe, pdf[ok], rtol=1e-7)


@pytest.mark.parametrize("case", ["rect", "ellipse", "sphere_out", "soft_point"])
def test_hittable_pdf_integrates_to_one(case):
    """E over uniform directions of 4 pi pdf(d) 1(d hits the light) = 1."""
    rng = np.random.default_rng(2)
    M = 400_000
    if case == "sphere_out":
        light = SphereLight((0, 0, 1.0), 0.5, (1, 1, 1))
    elif case == "soft_point":
        light = SoftPointLight((0, 0, 1.0), 0.5, (1, 1, 1))
    else:
        light = tilted_area("rectangle" if case == "rect" else "ellipse")[0]
    s = only(scene_with([light]))
    P = np.zeros((M, 3))
    d = uniform_sphere(rng.random((M, 2)))
    pdf, _ = hit_pdf(s, P, d, np.zeros((M, 3)))
    f = 4 * np.pi * pdf
    assert abs(f.mean() - 1) < 5 * f.std() / np.sqrt(M)


def test_distant_pdfs_sampled_equal_evaluated():
    rng = np.random.default_rng(3)
    M = 4000
    for light, n in ((SunLight((0.1, 0.2, 1.0), (1, 1, 1), np.radians(12)), np.zeros(3)),
                     (None, np.array([0, 0, 1.0])), (None, np.zeros(3))):
        sc = scene_with([light] if light else [], background=(0, 0, 0) if light else (1, 1, 1))
        s = only(sc)
        Nn = np.tile(n, (M, 1))
        wi, _, L, pdf = s.sample(np.zeros((M, 3)), Nn, rng.random((M, 2)))
        np.testing.assert_allclose(s.pdf_dir(wi, Nn), pdf, rtol=1e-9)
        np.testing.assert_allclose(s.eval_dir(wi), L)
    sun = only(scene_with([SunLight((0, 0, 1.0), (1, 1, 1), np.radians(12))]))
    d = uniform_sphere(rng.random((400_000, 2)))
    f = 4 * np.pi * sun.pdf_dir(d, np.zeros_like(d))
    assert abs(f.mean() - 1) < 5 * f.std() / np.sqrt(len(d))


def test_mesh_pdf_sampled_equals_evaluated_from_hits():
    sc, tris, em = mesh_scene()
    s = only(sc)
    rng = np.random.default_rng(4)
    M = 4000
    P = np.tile([0.1, 0.0, 0.0], (M, 1))
    wi, dist, L, pdf = s.sample(P, np.tile([0, 0, 1.0], (M, 1)), rng.random((M, 2)))
    hits = RayCaster(sc).intersect(P, wi, np.inf)
    ok = hits.hit
    assert ok.mean() > 0.99
    pe = s.pdf_hit_tri(wi[ok], hits.t[ok], hits.tri[ok], hits.normal[ok])
    np.testing.assert_allclose(pe, pdf[ok], rtol=1e-4)   # embree float32 hit points
    assert (s.pdf_area_by_tri[2] == 0) and (s.pdf_area_by_tri[:2] > 0).all()


def test_light_selection_probabilities():
    sc = scene_with([AreaLight((0, 0, 2), (1, 0, 0), (0, 1, 0), (0, 0, -1), (5, 5, 5)),
                     PointLight((1, 0, 1), (1, 1, 1)), SunLight((0, 0, 1), (0, 0, 0), 0.0)],
                    background=(0.1, 0.1, 0.1))
    ls = LightSet(sc)
    assert len(ls) == 3                          # the black sun is dropped
    assert ls.select.sum() == pytest.approx(1.0) and (ls.select >= 0.5 / 3).all()
    k = ls.choose(np.random.default_rng(5).random(300_000))
    freq = np.bincount(k, minlength=3) / len(k)
    np.testing.assert_allclose(freq, ls.select, atol=0.005)


def test_equiangular_pdf_normalised_over_intervals():
    rng = np.random.default_rng(6)
    M = 200_000
    o = np.zeros((M, 3))
    d = np.tile([1.0, 0, 0], (M, 1))
    c = np.tile([2.0, 0.3, 0.0], (M, 1))
    starts = np.tile([0.5, 1.8, np.inf], (M, 1))
    ends = np.tile([1.2, 4.0, np.inf], (M, 1))
    setup = equiangular_setup(o, d, c, starts, ends)
    t, pdf = equiangular_sample(rng.random((M, 2)), setup)
    inside = ((t >= 0.5) & (t <= 1.2)) | ((t >= 1.8) & (t <= 4.0))
    assert inside.all()
    np.testing.assert_allclose(pdf, equiangular_pdf(t, setup))
    # the pdf integrates to 1 over the intervals (quadrature on one ray)
    x = np.concatenate([np.linspace(0.5, 1.2, 20001), np.linspace(1.8, 4.0, 20001)])
    K = len(x)
    one = equiangular_setup(o[:K], d[:K], c[:K], starts[:K], ends[:K])
    px = equiangular_pdf(x, one)
    integral = np.trapz(px[:20001], x[:20001]) + np.trapz(px[20001:], x[20001:])
    assert integral == pytest.approx(1.0, rel=1e-6)


def test_equiangular_invert_is_the_inverse_cdf_over_all_intervals():
    """One uniform through the whole CDF: monotone in u across the gap
    between two intervals, the pdf the one equiangular_pdf gives, and u the
    pdf's integral from the first start to t (quadrature)."""
    o, d = np.zeros((1, 3)), np.array([[1.0, 0, 0]])
    c = np.array([[2.0, 0.3, 0.0]])
    starts, ends = np.array([[0.5, 1.8, np.inf]]), np.array([[1.2, 4.0, np.inf]])
    u = np.linspace(0.0, 1.0, 401)
    n = len(u)
    setup = equiangular_setup(np.repeat(o, n, 0), np.repeat(d, n, 0), np.repeat(c, n, 0),
                              np.repeat(starts, n, 0), np.repeat(ends, n, 0))
    t, pdf = equiangular_invert(u, setup)
    assert (np.diff(t) >= 0).all() and t[0] == pytest.approx(0.5) and t[-1] == pytest.approx(4.0)
    e = 1e-9
    assert (((t >= 0.5 - e) & (t <= 1.2 + e)) | ((t >= 1.8 - e) & (t <= 4.0 + e))).all()
    np.testing.assert_allclose(pdf, equiangular_pdf(t, setup))
    for ui, ti in zip(u[1:-1:40], t[1:-1:40]):
        parts = [np.linspace(a, min(b, ti), 4001) for a, b in ((0.5, 1.2), (1.8, 4.0)) if ti > a]
        one = lambda x: equiangular_setup(np.repeat(o, len(x), 0), np.repeat(d, len(x), 0),
                                          np.repeat(c, len(x), 0), np.repeat(starts, len(x), 0),
                                          np.repeat(ends, len(x), 0))
        cdf = sum(np.trapz(equiangular_pdf(x, one(x)), x) for x in parts)
        assert cdf == pytest.approx(ui, abs=1e-6)
