"""Progressive sampling: first pass, neighbour contrast, error-driven doubling; tiling-independent and unbiased."""

import numpy as np
import pytest

from renderer.adaptive import sample_uniform
from renderer.progressive import (PRIOR_WEIGHT, accumulate, display_luminance, display_srgb, estimate_rows,
                                  first_pass_stats, sample_progressive)
from renderer.scene import SceneError, parse_scene

from .helpers import compiled, scene_doc

SOFT = {  # a soft shadow (area light) and a glossy sphere on a diffuse floor: noise that needs samples
    "image": {"width": 40, "height": 30},
    "camera": {"position": [0, 1.5, 5], "look_at": [0, 0.5, 0], "fov": 45},
    "ambient": [0.05, 0.05, 0.05],
    "materials": {"floor": {"diffuse": [0.7, 0.7, 0.7]},
                  "gloss": {"diffuse": 0.2, "reflect": 0.6, "glossy": {"exponent": 30, "samples": 2}}},
    "lights": [{"type": "area", "shape": {"type": "sphere", "center": [1, 3, 1], "radius": 0.8},
                "color": [1, 1, 1], "samples": 1}],
    "objects": [{"type": "plane", "point": [0, 0, 0], "normal": [0, 1, 0], "material": "floor"},
                {"type": "sphere", "center": [0, 0.6, 0], "radius": 0.6, "material": "gloss"}],
}


def _cs(**sampling):
    return compiled(scene_doc(**{**SOFT, "sampling": {"mode": "progressive", "seed": 3, **sampling}}))


def _pixels(cs):
    ys, xs = np.mgrid[0:cs.height, 0:cs.width]
    return xs.ravel(), ys.ravel()


def test_flat_regions_stay_at_one_sample_and_noisy_ones_refine():
    cs = _cs(target_error=0.01, max_spp=32)
    xs, ys = _pixels(cs)
    rgb, n, capped, stats, err, _ = sample_progressive(cs, xs, ys)
    n = n.reshape(cs.height, cs.width)
    assert n.min() == 1 and n.max() >= 16  # the sky (black) stays at one sample
    assert (n[:3] == 1).all()  # top rows: background only
    assert stats["progressive_rounds"] >= 3
    # every pixel ends with its estimate met or at the cap
    assert ((err <= 0.01) | (n.ravel() == 32)).all()
    assert np.array_equal(capped, (err > 0.01) & (n.ravel() == 32))
    assert int(stats["camera"]) == n.sum()  # the whole image: the neighbours' first pass is the pixels' own
    # a tile traces the first pass of its one-pixel apron too
    tile = (xs >= 10) & (xs < 20) & (ys >= 10) & (ys < 20)
    t = sample_progressive(cs, xs[tile], ys[tile])
    assert int(t[3]["camera"]) == t[1].sum() + 4 * 10 + 4
    assert set(np.unique(n)) <= {1, 2, 4, 8, 16, 32}


def test_images_are_bit_identical_for_any_tiling_of_the_pixels():
    cs = _cs(target_error=0.01, max_spp=16)
    xs, ys = _pixels(cs)
    whole = sample_progressive(cs, xs, ys)
    parts = [np.zeros_like(whole[0]), np.zeros_like(whole[1]), np.zeros_like(whole[4])]
    order = np.random.default_rng(0).permutation(len(xs))
    for chunk in np.array_split(order, 7):  # scattered, uneven batches (tiles are a special case)
        rgb, n, _, _, err, _ = sample_progressive(cs, xs[chunk], ys[chunk])
        parts[0][chunk], parts[1][chunk], parts[2][chunk] = rgb, n, err
    assert np.array_equal(parts[0], whole[0])
    assert np.array_equal(parts[1], whole[1])
    assert np.array_equal(parts[2], whole[4])


def test_converges_to_the_uniform_reference():
    ref_cs = compiled(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 256, "seed": 9}}))
    xs, ys = _pixels(ref_cs)
    ref = sample_uniform(ref_cs, xs, ys)[0]
    cs = _cs(target_error=0.002, max_spp=256)
    rgb, n, _, _, _, _ = sample_progressive(cs, xs, ys)
    # the mean over the image (no bias from stopping early) and the per-pixel error
    assert abs(rgb.mean() - ref.mean()) < 0.01 * ref.mean()
    lit = ref.mean(axis=1) > 0.02
    rel = np.abs(display_luminance(rgb) - display_luminance(ref))[lit]
    assert np.median(rel) < 0.01 and np.percentile(rel, 95) < 0.04
    assert n.mean() < 256 * 0.7  # and it did not simply take every sample


def test_sobol_lowers_error_at_equal_samples():
    ref_cs = compiled(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 512, "seed": 1}}))
    xs, ys = _pixels(ref_cs)
    ref = display_luminance(sample_uniform(ref_cs, xs, ys)[0])
    imgs, full = {}, np.ones(len(xs), bool)
    for seq in ("sobol", "random"):
        cs = _cs(target_error=1e-6, max_spp=16, sequence=seq)  # every pixel with any variation takes 16
        rgb, n, *_ = sample_progressive(cs, xs, ys)
        imgs[seq], full = display_luminance(rgb), full & (n == 16)
    assert full.mean() > 0.5
    errs = {seq: np.sqrt(np.mean((img[full] - ref[full]) ** 2)) for seq, img in imgs.items()}
    assert errs["sobol"] < 0.8 * errs["random"], errs


@pytest.mark.parametrize("field,value", [("target_error", 0), ("target_error", -0.1), ("max_spp", 0)])
def test_bad_options_name_the_field(field, value):
    with pytest.raises(SceneError) as e:
        parse_scene(scene_doc(**{**SOFT, "sampling": {"mode": "progressive", field: value}}))
    assert f"sampling.{field}" in str(e.value)


def test_min_spp_gives_every_pixel_that_many_samples_and_reuses_the_first_pass():
    cs = _cs(target_error=0.01, max_spp=32, min_spp=4)
    xs, ys = _pixels(cs)
    rgb, n, _, stats, err, _ = sample_progressive(cs, xs, ys)
    assert n.min() == 4 and n.max() >= 16 and int(stats["camera"]) == n.sum()
    # the first four samples of every pixel are those uniform 4 spp traces: a flat (sky) pixel equals it exactly
    u = sample_uniform(compiled(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 4, "seed": 3}})), xs, ys)[0]
    four = n == 4
    np.testing.assert_allclose(rgb[four], u[four], rtol=1e-12, atol=1e-12)
    with pytest.raises(SceneError, match="min_spp"):
        _cs(min_spp=8, max_spp=4)


def test_an_edge_between_colours_of_equal_luminance_is_refined():
    # a green half-plane and a red background of the same displayed luminance: a chroma edge only
    lum = np.array([0.2126, 0.7152, 0.0722])
    green = [0.0, 0.3, 0.0]
    red = [float(np.dot(green, lum) / lum[0]), 0.0, 0.0]
    doc = scene_doc(image={"width": 24, "height": 16}, background=red, ambient=[1, 1, 1], lights=[],
                    camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
                    materials={"g": {"diffuse": green}},
                    objects=[{"type": "box", "min": [-0.013, -5, -1], "max": [5, 5, 0], "material": "g"}],
                    sampling={"mode": "progressive", "target_error": 0.01, "max_spp": 16, "seed": 1,
                              "threshold": 1000.0})
    cs = compiled(doc)
    xs, ys = _pixels(cs)
    rgb, n, *_ = sample_progressive(cs, xs, ys)
    y = display_luminance(rgb)
    assert np.ptp(y) < 0.02  # the two sides look equally bright
    n = n.reshape(cs.height, cs.width)
    mixed = np.flatnonzero(((rgb[:, 0] > 0.01) & (rgb[:, 1] > 0.01)).reshape(cs.height, cs.width).any(axis=0))
    refined = np.flatnonzero((n > 1).any(axis=0))
    assert len(mixed) == 1  # the edge crosses one column of pixels
    assert len(refined) and set(refined) <= set(range(mixed[0] - 1, mixed[0] + 2))  # it, and its neighbours
    assert (n[:, mixed[0]] > 1).all()


def test_a_horizontal_edge_refines_the_rows_on_both_sides():
    # the neighbour contrast compares a pixel with all eight neighbours: the row above a horizontal edge
    # sees it in the row below as surely as the row below sees it above (contrast only: target_error 1).  The
    # edge runs through the middle of pixel row 12 (rows are 0.152 high at z = 0), so first-pass samples fall on
    # both sides of it whatever their arrangement (blue-noise or independent film samples)
    doc = scene_doc(image={"width": 16, "height": 24}, background=[0.6, 0.0, 0.0], ambient=[1, 1, 1], lights=[],
                    camera={"position": [0, 0, 5], "look_at": [0, 0, 0], "fov": 40},
                    materials={"g": {"diffuse": [0.0, 0.5, 0.0]}},
                    objects=[{"type": "box", "min": [-5, -5, -1], "max": [5, -0.076, 0], "material": "g"}],
                    sampling={"mode": "progressive", "target_error": 1.0, "max_spp": 4, "seed": 1})
    cs = compiled(doc)
    xs, ys = _pixels(cs)
    rgb, n, *_ = sample_progressive(cs, xs, ys)
    n = n.reshape(cs.height, cs.width)
    mixed = np.flatnonzero(((rgb[:, 0] > 0.01) & (rgb[:, 1] > 0.01)).reshape(cs.height, cs.width).any(axis=1))
    assert len(mixed) == 1  # the edge crosses one row of pixels
    refined = np.flatnonzero((n > 1).any(axis=1))
    assert set(refined) <= {mixed[0] - 1, mixed[0], mixed[0] + 1}
    assert {mixed[0] - 1, mixed[0] + 1} <= set(refined)


# --------------------------------------------------------------------------- the bookkeeping kernels

def _radiance(rng, shape):
    # linear values below 0, in [0, 1], above 1 and exactly 0, where the display clip and power branch
    v = rng.uniform(-0.2, 1.5, shape)
    v[rng.random(shape) < 0.1] = 0.0
    v[rng.random(shape) < 0.05] = 1e-4  # under the sRGB curve's linear toe
    return v


def test_the_first_pass_kernel_gives_the_numpy_prior_and_sums():
    rng = np.random.default_rng(11)
    first = _radiance(rng, (500, 3))
    slots = rng.integers(0, 500, (300, 9))
    prior, sum_y, sum_y2 = np.empty((300, 3)), np.empty((300, 3)), np.empty((300, 3))
    first_pass_stats(first, slots, prior, sum_y, sum_y2)
    y9 = display_srgb(first[slots])  # (300, 9, 3): the definitions
    np.testing.assert_allclose(prior, y9.var(axis=1, ddof=1), rtol=1e-12, atol=1e-15)
    # numpy's power may run a SIMD loop (AVX-512) that rounds differently from libm's pow, which the kernel
    # calls: the same values to within an ulp or two, not always to the bit
    np.testing.assert_array_max_ulp(sum_y, y9[:, 0], maxulp=2)
    np.testing.assert_array_max_ulp(sum_y2, y9[:, 0] ** 2, maxulp=4)


def test_the_accumulation_kernel_sums_like_bincount():
    rng = np.random.default_rng(12)
    P = 200
    total, sum_y, sum_y2 = rng.random((P, 3)), rng.random((P, 3)), rng.random((P, 3))
    want = [total.copy(), sum_y.copy(), sum_y2.copy()]
    r = np.sort(rng.integers(0, P, 1500))  # pixels repeat, as a round's samples do
    L = _radiance(rng, (1500, 3))
    y = display_srgb(L)
    for c in range(3):  # what the kernel replaced, to the bit
        want[0][:, c] += np.bincount(r, weights=L[:, c], minlength=P)
        want[1][:, c] += np.bincount(r, weights=y[:, c], minlength=P)
        want[2][:, c] += np.bincount(r, weights=y[:, c] * y[:, c], minlength=P)
    scratch = np.zeros((P, 9))
    accumulate(r, L, total, sum_y, sum_y2, scratch)
    np.testing.assert_array_equal(total, want[0])  # the radiance sums: the same order of additions, to the bit
    for got, exp in zip((sum_y, sum_y2), want[1:]):  # through pow, which numpy may round differently (see above)
        np.testing.assert_allclose(got, exp, rtol=1e-14, atol=0)
    assert not scratch.any()  # left zero for the next round


def test_the_estimate_kernel_updates_only_its_rows():
    rng = np.random.default_rng(13)
    P = 100
    n = rng.integers(1, 64, P)
    y = rng.random((P, 3))
    sum_y = y * n[:, None]
    sum_y2 = sum_y * y + rng.random((P, 3)) * n[:, None] * 0.01
    prior = rng.random((P, 3)) * 0.01
    err = np.full(P, -1.0)
    rows = np.flatnonzero(rng.random(P) < 0.5)
    estimate_rows(rows, n, sum_y, sum_y2, prior, PRIOR_WEIGHT, err)
    nn = n[:, None]
    mean = sum_y / nn
    var = (np.maximum(sum_y2 - nn * mean * mean, 0.0) + PRIOR_WEIGHT * prior) / (nn - 1 + PRIOR_WEIGHT)
    np.testing.assert_allclose(err[rows], np.sqrt(var.max(axis=1) / n)[rows], rtol=1e-13)
    assert (np.delete(err, rows) == -1.0).all()
