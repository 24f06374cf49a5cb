"""Glossy reflection and translucency: lobe samplers (chi-square), the cone_jitter cone, convergence."""

import math  # noqa: F401
from collections import Counter

import numpy as np
import pytest

from renderer.sampling import sample_phong_lobe, seed_lobe_jitter
from renderer.scene import parse_scene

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


# --------------------------------------------------------------------------- below the first hit


def _lobe_bins(d, axis, exponent, k_t=10, k_p=8):
    # chi-square statistic of directions d (n, 3) against the cos^n lobe about unit `axis` (3,): equal-probability
    # bins in cos (P(cos <= c) = c^(n+1)) times uniform azimuth bins
    cos = np.clip(d @ axis, -1, 1)
    t = np.cross(axis, [1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.cross(axis, [0, 1.0, 0])
    t /= np.linalg.norm(t)
    b = np.cross(axis, t)
    phi = np.arctan2(d @ b, d @ t) % (2 * np.pi)
    edges = (np.arange(k_t + 1) / k_t) ** (1.0 / (exponent + 1))
    edges[0], edges[-1] = -1.0, 1.0 + 1e-12
    ti = np.clip(np.searchsorted(edges, cos, side="right") - 1, 0, k_t - 1)
    pi = np.minimum((phi / (2 * np.pi) * k_p).astype(int), k_p - 1)
    counts = np.bincount(ti * k_p + pi, minlength=k_t * k_p)
    expected = len(d) / (k_t * k_p)
    return float(((counts - expected) ** 2 / expected).sum()), k_t * k_p - 1


@pytest.mark.parametrize("indexed", [True, False])
def test_lobe_rays_below_the_first_hit_follow_the_lobe_density(indexed):
    # rays at depth 1 straight down onto a frosted slab (ior 1: the refracted axis is the ray's own direction); with
    # an index in their pixels' sequences (li >= 0) the lobe rays are points of the pixel's Sobol sequence for the
    # depth, without one (li = -1) hashes of the ray key: either way distributed as the cos^n lobe
    from renderer.interaction import interact
    from renderer.sampling import pixel_keys, ray_keys
    from renderer.spawn import spawn_secondary
    from renderer.wavefront import RayQueue

    from .helpers import compiled

    exponent = 10.0
    cs = compiled(scene_doc(
        materials={"frosted": {"diffuse": 0, "transmit": 1.0, "ior": 1.0, "translucent": {"exponent": exponent}}},
        objects=[{"type": "box", "min": [-50, -50, -1], "max": [50, 50, 0], "material": "frosted"}],
        sampling={"mode": "uniform", "spp": 1, "seed": 5}))
    pixels, per = 2048, 16
    n = pixels * per
    rng = np.random.default_rng(3)
    o = np.column_stack([rng.uniform(-10, 10, n), rng.uniform(-10, 10, n), np.full(n, 2.0)])
    d = np.tile([0.0, 0.0, -1.0], (n, 1))
    out = np.repeat(np.arange(pixels), per)
    li = np.tile(np.arange(per), pixels) if indexed else np.full(n, -1)
    rays = RayQueue(o, d, np.ones((n, 3)), out, ray_keys(5, out, np.tile(np.arange(per), pixels)), np.ones(n, np.int64),
                    np.zeros(n), li)
    hit = cs.accel.intersect(rays.o, rays.d)
    idx = np.flatnonzero(hit.kind >= 0)
    assert len(idx) == n
    sf, sh = interact(cs, rays, hit, idx)
    lds = (pixel_keys(5, np.arange(pixels)), np.zeros(pixels, np.int64), True)
    kids, src, kind = spawn_secondary(cs, rays, idx, sf, sh, hit.t, Counter(), lds, sources=True)
    assert (kind == 3).all() and len(kids) == n  # one lobe ray each: a hit from outside below the first
    stat, dof = _lobe_bins(kids.d, np.array([0.0, 0.0, -1.0]), exponent)
    assert chi2_pvalue(stat, dof) > 1e-3, stat
    # the same bins against a wider lobe are far off: the test can tell a wrong density
    stat_wrong, _ = _lobe_bins(kids.d, np.array([0.0, 0.0, -1.0]), exponent / 2)
    assert chi2_pvalue(stat_wrong, dof) < 1e-6
    # the pixel's sequence index passes on to the children (the heavier branch, here the only one)
    np.testing.assert_array_equal(kids.li, li if indexed else np.full(n, -1))


def _frosted_slab(samples, sequence, spp):
    # a frosted pane (reflect and transmit, a lobe on each interface) in front of a lit checker floor and an
    # emissive bar, under an area light and a point light: every lobe, light and depth the changes touch
    return scene_doc(
        image={"width": 24, "height": 18},
        camera={"position": [0, 1.2, 4], "look_at": [0, 0.6, 0], "fov": 45},
        background=[0.05, 0.05, 0.08], ambient=[0.05, 0.05, 0.05], max_depth=5,
        sampling={"mode": "uniform", "spp": spp, "seed": 21, "sequence": sequence},
        textures={"check": {"type": "checker", "frequency": 2.0, "colors": [[0.9, 0.9, 0.85], [0.1, 0.1, 0.12]]}},
        materials={"pane": {"diffuse": 0.01, "specular": 0.4, "shininess": 60, "transmit": 0.85, "reflect": 0.1,
                            "ior": 1.5, "translucent": {"exponent": 60, "samples": samples}},
                   "floor": {"diffuse": "check"},
                   "lamp": {"diffuse": 0, "emissive": [2.0, 1.6, 1.2]}},
        lights=[{"type": "area", "shape": {"type": "sphere", "center": [-2, 4, 3], "radius": 0.5}, "color": [0.9, 0.9, 0.9],
                 "samples": 4},
                {"type": "point", "position": [3, 3, 2], "color": [0.3, 0.3, 0.3]}],
        objects=[{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                 {"type": "box", "min": [-1.2, 0.0, 0.5], "max": [1.2, 1.6, 0.65], "material": "pane"},
                 {"type": "box", "min": [-0.15, 0.0, -1.0], "max": [0.15, 1.4, -0.8], "material": "lamp"}])


def test_fanned_out_and_sequence_indexed_lobes_converge_to_the_independent_single_ray_estimate():
    # samples 4 fans each translucent lobe out at the pane's both interfaces and draws every level from the pixel's
    # Sobol sequences; samples 1 with sequence "random" is one independent ray a level: the same expectation
    split = film(_frosted_slab(4, "sobol", 64))
    plain = film(_frosted_slab(1, "random", 1024))
    assert split.stats["nonfinite"] == 0 and plain.stats["nonfinite"] == 0
    a, b = split.rgb.astype(np.float64), plain.rgb.astype(np.float64)
    assert abs(a.mean() - b.mean()) < 0.01 * b.mean()
    # 3x3-pixel blocks agree to within the noise (two seeds of the plain estimate differ by up to 5% at this count;
    # a lobe weighted wrongly, or a fan-out that double-counted, would be off by its share everywhere)
    blocks = lambda x: x.reshape(6, 3, 8, 3, 3).mean(axis=(1, 3))  # noqa: E731
    np.testing.assert_allclose(blocks(a), blocks(b), rtol=0.07, atol=0.004)


def test_a_translucent_lobe_fans_out_where_the_ray_that_entered_leaves():
    one = film(_frosted_slab(1, "sobol", 2))
    four = film(_frosted_slab(4, "sobol", 2))
    # with one sample a hit the pane's lobe rays are about one entering and one leaving per camera ray on the pane;
    # with four, four entering and four again where each of those leaves (twenty, where a fan-out at the first hit
    # alone would make eight: four times the one-sample count)
    assert four.stats["translucent"] > 6 * one.stats["translucent"]


def test_hits_inside_a_closed_object_no_light_is_in_take_no_light_samples(monkeypatch):
    import renderer.compile as RC

    doc = _frosted_slab(2, "sobol", 2)
    assert RC.dark_inside(parse_scene(doc)).tolist() == [False, True, True]  # the plane is not closed
    with_cut = film(doc)
    # the same scene under another name (another compiled scene), every object's inside taken as lit
    monkeypatch.setattr(RC, "dark_inside", lambda scene: np.zeros(len(scene.objects), bool))
    doc["objects"][1]["name"] = "pane"
    without = film(doc)
    np.testing.assert_array_equal(with_cut.rgb, without.rgb)  # every skipped shadow ray was occluded
    assert with_cut.stats["shadow"] < without.stats["shadow"]


@pytest.mark.parametrize("light, dark", [
    ({"type": "point", "position": [0, 0, 0]}, False),  # inside the sphere
    ({"type": "point", "position": [0, 0, 1.0]}, False),  # on it
    ({"type": "area", "shape": {"type": "sphere", "center": [0, 0, 1.2], "radius": 0.3}}, False),  # overlapping it
    ({"type": "area", "shape": {"type": "sphere", "center": [0, 0, 3], "radius": 0.3}}, True),
    ({"type": "directional", "direction": [0, -1, 0]}, True),
])
def test_a_light_in_or_touching_a_closed_object_keeps_its_inside_lit(light, dark):
    from renderer.compile import dark_inside

    doc = scene_doc(lights=[light, {"type": "point", "position": [5, 5, 5]}],
                    objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "white"},
                             {"type": "box", "min": [3, -1, -1], "max": [4, 1, 1], "material": "white"},
                             {"type": "plane", "point": [0, -2, 0], "normal": [0, 1, 0], "material": "white"}])
    assert dark_inside(parse_scene(doc)).tolist() == [dark, True, False]  # the box is clear of every light
