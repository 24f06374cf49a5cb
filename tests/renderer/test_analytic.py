"""Images and ray paths checked against closed forms."""

from collections import Counter

import numpy as np
import pytest

from renderer.interaction import interact
from renderer.spawn import spawn_secondary
from renderer.wavefront import RayQueue

from .helpers import compiled, film, scene_doc


def test_diffuse_sphere_under_inverse_square_point_light_matches_closed_form():
    light = np.array([2.0, 3.0, 4.0])
    power = 12.0
    doc = scene_doc(
        image={"width": 40, "height": 30},
        sampling={"mode": "uniform", "spp": 1, "jitter": False},
        lights=[{"type": "point", "position": light.tolist(), "color": [power] * 3, "falloff": "inverse_square"}],
        materials={"white": {"diffuse": [0.8, 0.6, 0.4], "specular": [0, 0, 0]}},
    )
    img = film(doc).rgb.astype(np.float64)

    # Independent camera: pinhole at z=5 looking down -z, vertical fov 40 degrees.
    h, w = 30, 40
    tan_half = np.tan(np.radians(20))
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    d = np.stack([(2 * xs / w - 1) * tan_half * w / h, (1 - 2 * ys / h) * tan_half, -np.ones_like(xs)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.array([0.0, 0.0, 5.0])
    b = d @ o
    disc = b * b - (o @ o - 1.0)
    t = -b - np.sqrt(np.maximum(disc, 0))
    p = o + d * t[..., None]
    n = p
    to = light - p
    dist2 = (to * to).sum(-1)
    cos = np.maximum((n * to).sum(-1) / np.sqrt(dist2), 0)
    expected = np.array([0.8, 0.6, 0.4]) * (power * cos / dist2)[..., None]
    expected[disc < 0] = 0.0
    # Silhouette pixels are where a 1e-12 change of the ray decides hit/miss; the closed form is everywhere else.
    interior = np.abs(disc) > 1e-6
    assert interior.sum() > 300
    np.testing.assert_allclose(img[interior], expected[interior], atol=1e-4)


def _glass(ior=1.5):
    return compiled(scene_doc(materials={"white": {"diffuse": 0, "transmit": 1.0, "ior": ior}}))


def _bounce(cs, o, d):
    rays = RayQueue(np.array([o], float), np.array([d], float) / np.linalg.norm(d), np.ones((1, 3)),
                    np.zeros(1, np.int64), np.zeros(1, np.uint64), np.zeros(1, np.int64), np.zeros(1))
    hit = cs.accel.intersect(rays.o, rays.d)
    idx = np.array([0])
    sf, sh = interact(cs, rays, hit, idx)
    stats = Counter()
    kids = spawn_secondary(cs, rays, idx, sf, sh, hit.t, stats)
    return sf, kids, stats


def test_ray_through_glass_sphere_exits_where_snell_predicts():
    cs = _glass(1.5)
    h = 0.6  # impact parameter: ray parallel to -z at height y = h
    sf, kids, stats = _bounce(cs, [0, h, 5], [0, 0, -1])
    assert stats["refraction"] == 1 and stats["reflection"] == 0
    inside = kids
    theta_i = np.arcsin(h)
    theta_t = np.arcsin(h / 1.5)
    # inside the sphere the ray is bent towards the normal by theta_i - theta_t
    dev = np.arccos(np.clip(inside.d[0] @ np.array([0, 0, -1.0]), -1, 1))
    assert dev == pytest.approx(theta_i - theta_t, abs=1e-9)
    sf2, kids2, _ = _bounce(cs, inside.o[0], inside.d[0])
    # exit point: the chord subtends pi - 2 theta_t at the centre
    entry = sf.p[0]
    exit_expected_angle = np.pi - 2 * theta_t
    cosang = entry @ sf2.p[0]
    assert np.arccos(np.clip(cosang, -1, 1)) == pytest.approx(exit_expected_angle, abs=1e-9)
    # total deviation of a ray through a sphere: 2 (theta_i - theta_t)
    out_dir = kids2.d[0]
    assert np.arccos(out_dir @ np.array([0, 0, -1.0])) == pytest.approx(2 * (theta_i - theta_t), abs=1e-9)


def test_total_internal_reflection_past_the_critical_angle():
    cs = _glass(1.5)
    critical = np.arcsin(1 / 1.5)
    for angle, expect_tir in ((critical - 0.05, False), (critical + 0.05, True)):
        # from the centre region, hit the surface point (0, 1, 0) at `angle` to the normal
        target = np.array([0.0, 1.0, 0.0])
        d = np.array([np.sin(angle), np.cos(angle), 0.0])
        o = target - d * 0.5
        sf, kids, stats = _bounce(cs, o, d)
        assert not sf.front[0]
        if expect_tir:
            assert stats["refraction"] == 0 and stats["reflection"] == 1
            np.testing.assert_allclose(kids.w[0], [1, 1, 1])  # all of transmit goes to reflection
        else:
            assert stats["refraction"] == 1
