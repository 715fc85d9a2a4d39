"""The automatic near-light shell (core/light_shell.py): the lamps' solid
angles and their derivatives against independent closed forms and finite
differences, the shell radius against the point-light limit worked by hand,
and the shell against the records the light clip sizes in a placement."""

import numpy as np
import pytest

from volcache.core.light_shell import (disk_solid_angle, polygon_corners, polygon_solid_angle,
                                       sphere_solid_angle)
from volcache.core.placement import (LIGHT_CLIP_FLOOR, Placer, auto_shell, light_distances,
                                     resolve_params)
from volcache.core.render import RenderSettings
from volcache.core.scene import AreaLight, PointLight, SphereLight, SoftPointLight
from volcache.tests.test_placement import lamp_box, medium_points, placer_for


def fd(fn, x, h=1e-5):
    """Central differences of fn (n,) over points x (n, 3): gradient, Hessian."""
    n = len(x)
    g, H = np.zeros((n, 3)), np.zeros((n, 3, 3))
    e = np.eye(3) * h
    for i in range(3):
        g[:, i] = (fn(x + e[i]) - fn(x - e[i])) / (2 * h)
        for j in range(3):
            H[:, i, j] = (fn(x + e[i] + e[j]) - fn(x + e[i] - e[j]) - fn(x - e[i] + e[j])
                          + fn(x - e[i] - e[j])) / (4 * h * h)
    return g, H


def radial_at(fn, radius):
    def omega(x):
        d = np.linalg.norm(x, axis=1)
        return fn(d, x / d[:, None], radius)[0]
    return omega


@pytest.mark.parametrize("fn", [sphere_solid_angle, disk_solid_angle])
def test_round_lamps_solid_angle_derivatives_are_the_finite_differences(fn):
    x = np.random.default_rng(1).normal(size=(20, 3))
    x *= (0.35 + 2.0 * np.random.default_rng(2).random(20) / np.linalg.norm(x, axis=1))[:, None]
    d = np.linalg.norm(x, axis=1)
    om, g, H = fn(d, x / d[:, None], 0.3)
    g_fd, H_fd = fd(radial_at(fn, 0.3), x, h=1e-4)
    np.testing.assert_allclose(g, g_fd, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(H, H_fd, rtol=1e-4, atol=1e-5)


def test_round_lamps_solid_angles_are_the_textbook_ones():
    # a sphere of radius r at distance d: the cap 2π(1 − cos θ), sin θ = r / d;
    # far away both lamps are the disk's π r² / d²
    d = np.array([0.5, 1.0, 50.0])
    u = np.tile([0.0, 0.0, 1.0], (3, 1))
    cap = 2 * np.pi * (1 - np.cos(np.arcsin(0.3 / d)))
    np.testing.assert_allclose(sphere_solid_angle(d, u, 0.3)[0], cap, rtol=1e-12)
    disk = 2 * np.pi * (1 - np.cos(np.arctan(0.3 / d)))
    np.testing.assert_allclose(disk_solid_angle(d, u, 0.3)[0], disk, rtol=1e-12)
    far = np.pi * 0.09 / d[-1] ** 2
    assert sphere_solid_angle(d, u, 0.3)[0][-1] == pytest.approx(far, rel=1e-4)
    assert disk_solid_angle(d, u, 0.3)[0][-1] == pytest.approx(far, rel=1e-4)


def test_a_rectangles_solid_angle_on_its_axis_and_its_derivatives():
    # on the axis of an a x b rectangle at height h:
    # Ω = 4 atan(a b / (2 h √(4h² + a² + b²)))
    light = AreaLight(position=(0.1, -0.2, 1.0), u_axis=(1.6, 0, 0), v_axis=(0, 0.8, 0),
                      normal=(0, 0, -1), radiance=(1, 1, 1))
    corners = polygon_corners(light)
    h = np.array([0.05, 0.4, 2.0, 9.0])
    x = light.position + h[:, None] * np.array([0.0, 0.0, -1.0])
    om, g, H = polygon_solid_angle(x, corners, light.position)
    a, b = 1.6, 0.8
    np.testing.assert_allclose(om, 4 * np.arctan(a * b / (2 * h * np.sqrt(4 * h * h + a * a + b * b))),
                               rtol=1e-10)
    y = light.position + np.random.default_rng(4).uniform(-1, 1, (12, 3)) * [1.5, 1.0, 0.0] \
        - np.random.default_rng(5).uniform(0.1, 2.0, (12, 1)) * [0, 0, 1]
    _, g, H = polygon_solid_angle(y, corners, light.position)
    g_fd, H_fd = fd(lambda p: polygon_solid_angle(p, corners, light.position)[0], y, h=1e-4)
    np.testing.assert_allclose(g, g_fd, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(H, H_fd, rtol=1e-3, atol=1e-4)


def test_an_elliptic_lamp_is_close_to_its_disk():
    light = AreaLight(position=(0, 0, 0), u_axis=(0.6, 0, 0), v_axis=(0, 0.6, 0),
                      normal=(0, 0, 1), radiance=(1, 1, 1), shape="ellipse")
    h = np.array([0.1, 1.0])
    om = polygon_solid_angle(h[:, None] * [0, 0, 1.0], polygon_corners(light), light.position)[0]
    np.testing.assert_allclose(om, 2 * np.pi * (1 - h / np.hypot(h, 0.3)), rtol=1e-2)


def tiny_lamp_scene(kind="sphere", radius=1e-3):
    sc = lamp_box(occluder=False, floor=False)
    cls = SphereLight if kind == "sphere" else SoftPointLight
    sc.lights = [cls(position=(0, 0, 1.0), radius=radius, radiance=(1e5, 1e5, 1e5), name="Bulb"),
                 PointLight(position=(0.5, 0, 1.0), intensity=(1.0, 1.0, 1.0), name="Point")]
    return sc


@pytest.mark.parametrize("method, aniso", [("cache2-aniso", True), ("cache2-iso", False)])
@pytest.mark.parametrize("clip", [1.0, 0.5])
def test_the_shell_of_a_small_bulb_is_the_point_lights_by_hand(method, aniso, clip):
    # a point-like lamp: Ω ∝ 1/d², its Hessian's eigenvalues 6Ω/d² (radial)
    # and −2Ω/d² (twice, across), so R_i = (15 ε d² / (4π |λ_i|))^(1/5) and
    # the region's longest axis (the across one; the radial one for a sphere)
    # reaches κ d at d³ = 15 ε / (4π c κ⁵), c = 2 (aniso) or 6 (iso)
    sc = tiny_lamp_scene()
    p = resolve_params(sc, RenderSettings(method=method, near_light=None, light_clip=clip,
                                          eps_single=0.05, radius_max=100.0), 400, 300)
    eps = p.eps["single"]
    c = 2.0 if aniso else 6.0
    want = (15 * eps / (4 * np.pi * c * clip ** 5)) ** (1 / 3)
    assert want < p.r_cap["single"] / clip   # the cap does not decide it
    got = p.near_light
    assert got[1] == 0.0                      # a point light has no surface
    assert got[0] == pytest.approx(want, rel=0.05)


def test_the_shell_shrinks_with_eps_and_grows_with_a_tighter_clip():
    sc = lamp_box()
    shell = {}
    for m in ("cache2-aniso", "cache1"):
        for e in (0.05, 0.25):
            for clip in (0.5, 1.0):
                shell[m, e, clip] = resolve_params(
                    sc, RenderSettings(method=m, near_light=None, eps_single=e,
                                       light_clip=clip), 64, 48).shell
    for m in ("cache2-aniso", "cache1"):
        assert 0 < shell[m, 0.05, 1.0] < shell[m, 0.25, 1.0] < shell[m, 0.25, 0.5]
    # a first-order region is about tol x its distance / 2: its shell is thin
    assert shell["cache1", 0.25, 1.0] < 0.3 * shell["cache2-aniso", 0.25, 1.0]
    fixed = resolve_params(sc, RenderSettings(method="cache2-aniso", near_light=0.07), 64, 48)
    assert fixed.near_light == (0.07,)


def test_lights_without_a_surface_get_no_shell():
    sc = tiny_lamp_scene()
    sc.lights = sc.lights[1:]
    p = resolve_params(sc, RenderSettings(method="cache2-aniso", near_light=None), 64, 48)
    assert p.near_light == (0.0,) and p.shell == 0.0


@pytest.mark.parametrize("method", ["cache2-aniso", "cache1"])
def test_the_shell_holds_the_records_the_clip_would_size(method):
    """Without a shell, the single records whose longest axis the clip set
    (equal to the distance to the lamp) lie inside the automatic shell, and
    the records outside it are sized by the metric (shorter than their
    distance). With the automatic shell no record is placed inside it."""
    sc = lamp_box(occluder=False)
    x = medium_points(sc, 4000)
    off = placer_for(sc, method=method, near_light=0.0)
    off.cover(x)
    rec = off.records()["single"]
    dist = light_distances(sc, rec.position)
    floor = off.params.r_min / LIGHT_CLIP_FLOOR
    clipped = np.isclose(rec.radii[:, 2], np.maximum(dist, floor), rtol=1e-6)
    shell = auto_shell(sc, off.params)[0]
    assert shell > 0 and clipped.sum() >= 5
    inside = dist < shell
    assert clipped[inside].mean() > 0.5          # the shell is the clip's zone
    # and little beyond it (cache2-aniso: 4 of 78 records, all within 1.2x
    # the shell: the estimate's own Hessian is not quite the lamp's Ω's)
    assert clipped[~inside].mean() < 0.1
    assert (clipped & ~inside).sum() < 0.1 * clipped.sum()
    on = placer_for(sc, method=method, near_light=None)
    assert on.params.near_light == pytest.approx((shell,))
    on.cover(x)
    got = on.records()["single"]
    assert len(got) < len(rec)
    assert (light_distances(sc, got.position) >= shell).all()
