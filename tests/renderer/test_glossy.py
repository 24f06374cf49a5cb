"""Glossy reflection and translucency: lobe samplers (chi-square), the cone_jitter cone, convergence."""

import math  # noqa: F401

import numpy as np
import pytest

from renderer.sampling import sample_phong_lobe, seed_lobe_jitter

from .helpers import chi2_pvalue, film, scene_doc


@pytest.mark.parametrize("exponent", [1, 10, 128, 10000])
def test_importance_sampler_matches_the_phong_lobe_density(exponent):
    rng = np.random.default_rng(exponent)
    n = 200_000
    axis = np.tile(np.array([0.3, -0.4, 0.866]) / np.linalg.norm([0.3, -0.4, 0.866]), (n, 1))
    d = sample_phong_lobe(axis, np.full(n, float(exponent)), rng.random(n), rng.random(n))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    cos = np.clip(np.einsum("ij,ij->i", d, axis), -1, 1)
    # azimuth about the axis in the sampler's own frame-independent way: project on two fixed perpendiculars
    t = np.cross(axis[0], [1.0, 0, 0])
    t /= np.linalg.norm(t)
    b = np.cross(axis[0], t)
    phi = np.arctan2(d @ b, d @ t) % (2 * np.pi)
    # equal-probability bins of the analytic lobe: P(cos <= c) = c^(n+1) on [0, 1]; phi uniform
    k_t, k_p = 10, 8
    edges = (np.arange(k_t + 1) / k_t) ** (1.0 / (exponent + 1))
    edges[0], edges[-1] = -1.0, 1.0 + 1e-12
    ti = np.clip(np.searchsorted(edges, cos, side="right") - 1, 0, k_t - 1)
    pi = np.minimum((phi / (2 * np.pi) * k_p).astype(int), k_p - 1)
    counts = np.bincount(ti * k_p + pi, minlength=k_t * k_p)
    expected = n / (k_t * k_p)
    stat = float(((counts - expected) ** 2 / expected).sum())
    assert chi2_pvalue(stat, k_t * k_p - 1) > 1e-3, (stat, counts.reshape(k_t, k_p))
    assert (cos >= 0).all()


@pytest.mark.parametrize("scale", [1.0, 3.25, 10.0])
def test_seed_jitter_never_leaves_its_cone(scale):
    rng = np.random.default_rng(0)
    n = 100_000
    axis = np.tile([0.0, 0.0, 1.0], (n, 1))
    u1, u2 = rng.random(n), rng.random(n)
    u1[:4], u2[:4] = [0, 0, 1, 1], [0, 1, 0, 1]  # the square's corners
    d, logw = seed_lobe_jitter(axis, scale, np.full(n, 128.0), u1, u2)
    angle = np.arccos(np.clip(d[:, 2], -1, 1))
    assert angle.max() <= math.atan(1 / scale) + 1e-12
    # the cone is filled: some rays come close to its edge
    assert angle.max() > 0.95 * math.atan(1 / scale)
    np.testing.assert_allclose(np.exp(logw), np.cos(angle) ** 128, rtol=1e-9)


def _glossy_floor(mode, exponent=128.0, spp=16, glossy=True):
    mat = {"diffuse": 0, "reflect": 1.0}
    if glossy:
        mat["glossy"] = {"exponent": exponent, "samples": 4}
    return scene_doc(
        image={"width": 32, "height": 24},
        camera={"position": [0, 1.0, 4], "look_at": [0, 0, 0], "fov": 50},
        background=[0.05, 0.05, 0.05],
        sampling={"mode": "uniform", "spp": spp, "lobe_sampling": mode, "seed": 11},
        materials={"floor": mat, "lamp": {"diffuse": 0, "emissive": [2, 1.5, 1]}},
        lights=[],
        objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                 {"type": "sphere", "center": [0, 0.7, -1.5], "radius": 0.6, "material": "lamp"}],
    )


def test_seed_and_importance_modes_converge_to_the_same_mean():
    a = film(_glossy_floor("importance")).rgb.astype(np.float64)
    b = film(_glossy_floor("seed")).rgb.astype(np.float64)
    mean_a, mean_b = a.mean(), b.mean()
    assert abs(mean_a - mean_b) < 0.03 * mean_a
    # and glossy reflection blurs the mirror image: it is not the mirror image
    m = film(_glossy_floor("importance", glossy=False)).rgb.astype(np.float64)
    assert np.abs(a - m).max() > 0.1


def test_very_large_exponent_converges_to_the_mirror_image():
    sharp = film(_glossy_floor("importance", exponent=1e6, spp=4)).rgb.astype(np.float64)
    mirror = film(_glossy_floor("importance", glossy=False, spp=4)).rgb.astype(np.float64)
    diff = np.abs(sharp - mirror)
    assert diff.mean() < 1e-3
    assert (diff > 0.01).mean() < 0.02  # only pixels on the lamp's reflected silhouette may differ


def test_seed_mode_with_huge_exponent_and_scale_converges_to_the_mirror_image():
    # the cone_jitter cone is fixed by its scale: a narrow cone plus a huge exponent is a mirror, without underflow
    doc = _glossy_floor("seed", exponent=1e7, spp=4)
    doc["sampling"]["lobe_scale"] = 1e3
    sharp = film(doc).rgb.astype(np.float64)
    mirror = film(_glossy_floor("seed", glossy=False, spp=4)).rgb.astype(np.float64)
    diff = np.abs(sharp - mirror)
    assert np.isfinite(sharp).all()
    assert diff.mean() < 1e-3 and (diff > 0.01).mean() < 0.02


def test_translucency_blurs_what_is_seen_through_glass():
    def doc(translucent):
        glass = {"diffuse": 0, "transmit": 1.0, "ior": 1.3}
        if translucent:
            glass["translucent"] = {"exponent": 30, "samples": 4}
        return scene_doc(
            image={"width": 24, "height": 24}, lights=[], background=[0, 0, 0],
            sampling={"mode": "uniform", "spp": 8},
            materials={"glass": glass, "lamp": {"diffuse": 0, "emissive": [1, 1, 1]}},
            objects=[{"type": "box", "min": [-1, -1, 0], "max": [1, 1, 0.2], "material": "glass"},
                     {"type": "box", "min": [-0.2, -3, -2], "max": [0.2, 3, -1.9], "material": "lamp"}])
    clear = film(doc(False))
    frosted = film(doc(True))
    assert frosted.stats["translucent"] > 0 and clear.stats["translucent"] == 0
    # a blurred bright bar: lower peak, wider spread, about the same total
    c = clear.rgb[8:16, :, 0].astype(np.float64)  # rows that see the bar through the glass
    f = frosted.rgb[8:16, :, 0].astype(np.float64)
    assert f.max() < c.max()
    assert (f > 0.05).sum() > (c > 0.05).sum()


@pytest.mark.parametrize("samples", [2, 5, 6])
def test_stratified_lobe_rays_do_not_bias_the_mean(samples):
    # strata must partition the lobe's sample square for any count, primes included
    def mean(n):
        doc = _glossy_floor("importance", exponent=8.0, spp=8)
        doc["materials"]["floor"]["glossy"]["samples"] = n
        return film(doc).rgb.astype(np.float64).mean()

    one, many = mean(1), mean(samples)
    assert abs(many - one) < 0.02 * one
