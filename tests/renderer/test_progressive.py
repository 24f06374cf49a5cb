"""Progressive sampling: first pass, neighbour contrast, error-driven doubling; tiling-independent and unbiased."""

import numpy as np
import pytest

from renderer.adaptive import contrast_kernel, sample_uniform
from renderer.progressive import (AGREE_RATE, HALF_SCALE, ONE_SCALE, TEX_SCALE, PixelState, accumulate, display_luminance, display_srgb,
                                  contrast_rows, estimate_rows, first_pass, first_pass_layout, max_rounds, one_sample_errors, pack_state, refine_round,
                                  next_samples, refining, sample_progressive, tile_pass, tile_pixels, tile_view,
                                  unpack_state, unpack_states)
from renderer.tiles import Tile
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
    # a tile also takes one sample of each pixel within two of it (the apron its first pass reads), no more
    tile = (xs >= 10) & (xs < 20) & (ys >= 10) & (ys < 20)
    t = sample_progressive(cs, xs[tile], ys[tile])
    assert int(t[3]["camera"]) == t[1].sum() + 14 * 14 - 10 * 10
    assert np.array_equal(t[1], n.ravel()[tile])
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
    # the first four samples of every pixel are those uniform 4 spp traces: a pixel of four samples equals it, to
    # the 32 bits a progressive pixel's sum is held at (renderer/progressive.py _round_stored)
    u = sample_uniform(compiled(scene_doc(**{**SOFT, "sampling": {"mode": "uniform", "spp": 4, "seed": 3}})), xs, ys)[0]
    four = n == 4
    np.testing.assert_allclose(rgb[four], u[four], rtol=2 ** -23, atol=1e-12)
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
    # it, its neighbours (their first samples differ from its), and theirs (refinement dilates by a pixel)
    assert len(refined) and set(refined) <= set(range(mixed[0] - 2, mixed[0] + 3))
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
    assert set(refined) <= set(range(mixed[0] - 2, mixed[0] + 3))  # contrast, then one pixel of dilation
    assert {mixed[0] - 1, mixed[0] + 1} <= set(refined)


# --------------------------------------------------------------------------- the error estimate


def _disc_estimates(n, pixels=4096, seed=5):
    # (actual, estimated) display error of `pixels` n-sample Owen-scrambled Sobol estimates, one per pixel, of a
    # known integral: a lit disc (random centre and radius, inside the pixel) with a linear shading gradient on
    # a dark ground -- an edge, whose net error falls as n^-0.75, and a smooth part, the mix a pixel on a
    # silhouette sees.  The estimates are the half-buffer's, from each pixel's first n / 2 samples.
    from renderer.sobol import DimPair, sample_2d_np

    rng = np.random.default_rng(seed)
    r = rng.uniform(0.15, 0.4, pixels)
    cx, cy = rng.uniform(r, 1 - r), rng.uniform(r, 1 - r)
    a, b, c = rng.uniform(0.1, 0.6, pixels), rng.uniform(-0.3, 0.3, pixels), rng.uniform(-0.3, 0.3, pixels)
    keys = np.repeat(np.arange(pixels, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(seed), n)
    u, v = (x.reshape(pixels, n) for x in sample_2d_np(keys, np.tile(np.arange(n), pixels), DimPair.FILM))
    inside = (u - cx[:, None]) ** 2 + (v - cy[:, None]) ** 2 < (r * r)[:, None]
    f = 0.05 + inside * (a[:, None] + b[:, None] * (u - 0.5) + c[:, None] * (v - 0.5))
    true_value = 0.05 + np.pi * r * r * (a + b * (cx - 0.5) + c * (cy - 0.5))  # a linear function: its centre value
    vals = np.repeat(f[..., None], 3, axis=2)  # a grey integrand
    total, half = vals.sum(axis=1), vals[:, :n // 2].sum(axis=1)
    err = np.zeros(pixels)  # no previous estimate: the half-buffer alone
    estimate_rows(np.arange(pixels), np.full(pixels, n), np.full(pixels, n // 2), total, half, np.zeros(pixels),
                  HALF_SCALE, err)
    stderr = np.sqrt(display_srgb(f).var(axis=1, ddof=1) / n)  # what a variance-based estimate would say
    return np.abs(display_srgb(total[:, 0] / n) - display_srgb(true_value)), err, stderr


@pytest.mark.parametrize("n", [8, 16, 64])
def test_the_half_buffer_estimate_is_calibrated_on_a_stratified_estimator_of_a_known_integral(n):
    actual, est, stderr = _disc_estimates(n)
    assert (est > 0).all()
    ratio = np.median(actual / est)
    assert 0.67 <= ratio <= 1.5, ratio
    # the standard error of the samples, which takes them as independent, overstates a net's error more and more
    # as n grows (the test tells the two apart)
    if n == 64:
        assert np.median(actual / stderr) < 0.5


def test_the_estimate_kernel_updates_only_its_rows_and_uses_the_one_sample_estimate_below_two():
    rng = np.random.default_rng(13)
    P = 100
    n = rng.integers(1, 64, P)
    n_half = n // 2
    total = rng.random((P, 3)) * n[:, None]
    half = rng.random((P, 3)) * n_half[:, None]
    one = rng.random(P)
    err = np.full(P, -1.0)
    rows = np.flatnonzero(rng.random(P) < 0.5)
    estimate_rows(rows, n, n_half, total, half, one, HALF_SCALE, err)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.abs(display_srgb(total / n[:, None]) - display_srgb(half / n_half[:, None])).max(axis=1)
        want = np.where(n >= 2, HALF_SCALE * d * np.sqrt(n_half / (n - n_half)), one)
    np.testing.assert_allclose(err[rows], want[rows], rtol=1e-7)  # rounded to float32, as it is stored
    assert (np.delete(err, rows) == -1.0).all()


def test_a_half_buffer_estimate_after_another_is_floored_by_it_and_the_first_is_not():
    rng = np.random.default_rng(17)
    P = 200
    n_half = rng.choice([1, 2, 4, 8, 16], P)
    n = 2 * n_half
    total = rng.random((P, 3)) * n[:, None]
    half = total * (n_half / n)[:, None] * (1 + rng.normal(0, 1e-3, (P, 1)))  # halves that nearly agree
    prior = rng.uniform(0.0, 0.2, P)
    alone, err = np.zeros(P), prior.copy()
    estimate_rows(np.arange(P), n, n_half, total, half, np.zeros(P), HALF_SCALE, alone)
    estimate_rows(np.arange(P), n, n_half, total, half, np.zeros(P), HALF_SCALE, err)
    floor = prior * (n_half / n) ** AGREE_RATE
    want = np.where(n_half >= 2, np.maximum(alone, floor), alone)
    np.testing.assert_allclose(err, want, rtol=1e-7)
    assert (err[n_half >= 2] > alone[n_half >= 2]).mean() > 0.9  # the near agreement alone would have stopped them
    assert np.array_equal(err, err.astype(np.float32))


def _stopped(target, floored, pixels=4000, seed=11, max_spp=64):
    # (median actual / estimated display error, mean samples) of pixels refined by doubling until their estimate
    # meets `target`, from 4 samples (a first half-buffer estimate, nothing to agree with), as rounds refine them.
    # The samples are independent (a glossy lobe's: no stratification to speed them up) and skewed, so the
    # halves agree by chance now and then; without the previous estimate every round starts afresh.
    rng = np.random.default_rng(seed)
    mu = rng.uniform(0.05, 0.4, pixels)
    L = np.repeat((rng.gamma(1.5, 1.0, (pixels, max_spp)) * (mu / 1.5)[:, None])[..., None], 3, axis=2)
    cum = np.cumsum(L, axis=1)
    n, n_half, err = np.full(pixels, 4), np.full(pixels, 2), np.zeros(pixels)
    rows = np.arange(pixels)
    while len(rows):
        if not floored:
            err[rows] = 0.0
        estimate_rows(rows, n, n_half, cum[np.arange(pixels), n - 1], cum[np.arange(pixels), n_half - 1],
                      np.zeros(pixels), HALF_SCALE, err)
        rows = np.flatnonzero((err > target) & (n < max_spp))
        n_half[rows] = n[rows]
        n[rows] *= 2
    actual = np.abs(display_srgb(cum[np.arange(pixels), n - 1, 0] / n) - display_srgb(mu))
    return float(np.median(actual / err)), float(n.mean())


@pytest.mark.parametrize("target", [0.04, 0.02, 0.01])
def test_a_pixel_does_not_stop_on_halves_that_agree_by_chance(target):
    # at a fixed sample count the estimate of these samples has a median ratio near 1.45 (HALF_SCALE is set for
    # stratified ones); a pixel that stops on it must not keep an error several times that
    fixed = _stopped(1e9, True)[0]  # 4 samples each, no stopping decision
    floored, spp = _stopped(target, True)
    alone, spp_alone = _stopped(target, False)
    assert alone > 1.8 * fixed  # the test can tell: stopping on one difference keeps the lucky pixels
    assert floored < 1.3 * fixed, (floored, fixed)
    assert spp > spp_alone


def test_the_one_sample_estimate_ignores_a_gradient_and_sees_noise():
    # pixel 0 in the middle of a linear ramp (no error in one sample), pixel 1 an outlier among its neighbours
    order = [4, 0, 1, 2, 3, 5, 6, 7, 8]  # self, then the neighbours in (-1,-1), (0,-1), ... order of a 3x3 ramp
    grid = np.array([[0.10, 0.15, 0.20], [0.15, 0.20, 0.25], [0.20, 0.25, 0.30]])
    first = np.concatenate([display_inv(grid.ravel()[order]), display_inv(np.array([0.8, 0.2, 0.3, 0.25, 0.35,
                                                                                   0.3, 0.2, 0.4, 0.3]))])
    first = np.repeat(first[:, None], 3, axis=1)
    slots = np.array([np.arange(9), 9 + np.arange(9)])
    out = np.empty(2)
    one_sample_errors(first, np.full((18, 3), 0.5), np.zeros(18), slots, ONE_SCALE, TEX_SCALE, out)
    assert out[0] < 1e-9 and out[1] > 0.1
    # a texture that the albedo explains is not error: the same outlier with an albedo that follows it
    one_sample_errors(first, first.copy(), np.zeros(18), slots, ONE_SCALE, TEX_SCALE, out)
    assert out[1] < 1e-9
    # and detail hidden under the footprint of a filtered texture lookup is
    detail = np.zeros(18)
    detail[0] = 0.5
    one_sample_errors(first, np.full((18, 3), 0.5), detail, slots, ONE_SCALE, TEX_SCALE, out)
    want = TEX_SCALE * (display_srgb(first[0, 0] * 1.5) - display_srgb(first[0, 0]))
    assert want > 0.01 and abs(out[0] - want) < 1e-12


def _layout_by_masks(pix, w, h):
    # the first pass's layout from image masks grown twice: what first_pass_layout must return
    grow = lambda m: np.pad(m, 1)[:-2, :-2] | np.pad(m, 1)[:-2, 1:-1] | np.pad(m, 1)[:-2, 2:] | np.pad(m, 1)[1:-1, :-2] \
        | m | np.pad(m, 1)[1:-1, 2:] | np.pad(m, 1)[2:, :-2] | np.pad(m, 1)[2:, 1:-1] | np.pad(m, 1)[2:, 2:]
    inner = np.zeros((h, w), bool)
    inner.flat[pix] = True
    near = grow(inner)
    ids, ring = np.flatnonzero(grow(near)), np.flatnonzero(near)

    def neighbours(q):
        nx = np.clip(q[:, None] % w + np.array([-1, 0, 1, -1, 1, -1, 0, 1]), 0, w - 1)
        ny = np.clip(q[:, None] // w + np.array([-1, -1, -1, 0, 0, 1, 1, 1]), 0, h - 1)
        return ny * w + nx

    slots = np.searchsorted(ids, np.concatenate([ring[:, None], neighbours(ring)], axis=1))
    return ids, ring, slots, np.searchsorted(ring, pix), np.searchsorted(ids, pix), np.searchsorted(ring, neighbours(pix))


@pytest.mark.parametrize("w,h", [(1, 1), (1, 7), (9, 1), (2, 2), (23, 17), (64, 40)])
def test_the_first_pass_layout_is_the_image_masks_grown_twice(w, h):
    rng = np.random.default_rng(w * 100 + h)
    for share in (0.05, 0.5, 1.0):
        pix = np.flatnonzero(rng.random(w * h) < share).astype(np.int64)
        if not len(pix):
            pix = np.array([w * h - 1], np.int64)
        got = first_pass_layout(pix, w, h)
        for name, a, b in zip(("ids", "ring", "slots", "at", "own", "near"), got, _layout_by_masks(pix, w, h)):
            assert np.array_equal(a, b), (name, w, h, share)


@pytest.mark.parametrize("use_sum", [False, True])
def test_contrast_rows_reads_in_place_what_the_contrast_kernel_reads_gathered(use_sum):
    rng = np.random.default_rng(5)
    first = rng.random((50, 3)) ** 3
    first[:10] = 0.25  # flat rows: no contrast
    slots = rng.integers(0, 50, (200, 9))
    slots[:20] = rng.integers(0, 10, (20, 9))
    thr = np.array([0.4, 0.3, 0.6]) if not use_sum else np.array([0.5, 0.5, 0.5])
    want, got = np.empty(200, bool), np.empty(200, bool)
    contrast_kernel(np.ascontiguousarray(first[slots]), thr, use_sum, want)
    contrast_rows(first, slots, thr, use_sum, got)
    assert np.array_equal(got, want) and 0 < got.sum() < 200


def _one_sample_reference(first, albedo, detail, slots, scale, tex_scale):
    # the one-sample estimate's formula over every channel (one_sample_errors skips what cannot change it)
    y, lit = display_srgb(first), first / np.maximum(albedo, 0.02)
    out = np.empty(len(slots))
    for p, row in enumerate(slots):
        q, a, b = row[0], row[1:5], row[8:4:-1]
        ss = ((y[q] - 0.5 * (y[a] + y[b])) ** 2).sum(axis=0)
        sa = ((y[q] - display_srgb(albedo[q] * 0.5 * (lit[a] + lit[b]))) ** 2).sum(axis=0)
        tex = max(0.0, (display_srgb(first[q] * (1.0 + detail[q])) - y[q]).max())
        out[p] = max(scale * np.sqrt((np.minimum(ss, sa) / 6.0).max()), tex_scale * tex)
    return out


def test_the_one_sample_estimate_is_its_formula_in_every_channel():
    rng = np.random.default_rng(11)
    m = 60
    first = rng.random((m, 3)) ** 2 * 1.2
    albedo = np.where(rng.random((m, 1)) < 0.5, first, rng.random((m, 3)))  # some rows explained by their albedo
    detail = np.where(rng.random(m) < 0.3, rng.random(m), 0.0)
    slots = rng.integers(0, m, (300, 9))
    out = np.empty(300)
    one_sample_errors(first, albedo, detail, slots, ONE_SCALE, TEX_SCALE, out)
    np.testing.assert_allclose(out, _one_sample_reference(first, albedo, detail, slots, ONE_SCALE, TEX_SCALE),
                               rtol=1e-12, atol=1e-15)


def display_inv(y):
    # linear values whose displayed value is y (the inverse of display_srgb in (0, 1))
    y = np.asarray(y, np.float64)
    return np.where(y <= 0.04045, y / 12.92, ((y + 0.055) / 1.055) ** 2.4)


def test_the_accumulation_kernel_sums_like_bincount_and_fills_the_half_buffer_below_h():
    rng = np.random.default_rng(12)
    P = 200
    total, half = rng.random((P, 3)), rng.random((P, 3))
    want_t, want_h = total.copy(), half.copy()
    r = np.sort(rng.integers(0, P, 1500))  # pixels repeat, as a round's samples do
    idx = rng.integers(0, 16, 1500)
    h = rng.integers(0, 16, P)
    L = rng.uniform(-0.2, 1.5, (1500, 3))
    low = idx < h[r]
    for c in range(3):  # what the kernel replaced, to the bit
        want_t[:, c] += np.bincount(r, weights=L[:, c], minlength=P)
        want_h[:, c] += np.bincount(r[low], weights=L[low, c], minlength=P)
    scratch = np.zeros((P, 6))
    accumulate(r, idx, L, h, total, half, scratch)
    np.testing.assert_array_equal(total, want_t)
    np.testing.assert_array_equal(half, want_h)
    assert not scratch.any()  # left zero for the next round


def test_the_half_buffer_is_the_prefix_before_the_last_doubling():
    cs = _cs(target_error=1e-6, max_spp=16)
    xs, ys = _pixels(cs)
    pix = ys * cs.width + xs
    st, _ = first_pass(cs, pix)
    for _ in range(max_rounds(1, 16)):
        before = st
        st, more = refine_round(cs, st, 1e-6, 16)
        grew = st.n > before.n
        # a pixel that doubled keeps its old sum as its half-buffer (a stratified prefix of its sequence)
        np.testing.assert_array_equal(st.half[grew], before.total[grew])
        assert (st.n_half[grew] == before.n[grew]).all()
    assert (st.n == 16).all() or (st.n[st.err > 1e-6] == 16).all()
    # the first pass's jump to four samples takes the first two as its half
    st0, _ = first_pass(cs, pix)
    four = st0.n == 4
    assert four.any() and (st0.n_half[four] == 2).all()


# --------------------------------------------------------------------------- the passes


def test_the_first_pass_dilates_to_the_neighbours_of_unconverged_pixels():
    # a pixel next to one whose one-sample estimate is above the target takes two samples at least, even where its
    # own estimate is met; rounds then go pixel by pixel
    cs = _cs(target_error=0.05, max_spp=16)
    xs, ys = _pixels(cs)
    pix = ys * cs.width + xs
    st, _ = first_pass(cs, pix)
    base = first_pass(cs.__class__(**{**cs.__dict__, "scene": cs.scene.model_copy(update={"sampling": cs.scene.sampling.model_copy(
        update={"target_error": 1.0, "threshold": (10.0, 10.0, 10.0)})})}), pix)[0]
    assert (base.n == 1).all()  # nothing unconverged, nothing dilated
    grid = st.n.reshape(cs.height, cs.width)
    unconverged = (st.one > 0.05).reshape(cs.height, cs.width)
    near = np.zeros_like(unconverged)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(unconverged, dy, 0), dx, 1)
    inside = np.zeros_like(near)
    inside[1:-1, 1:-1] = True  # (np.roll wraps at the border; the image clamps there)
    assert (grid[near & inside] >= 2).all() and (~near & inside).any()
    assert set(np.unique(grid[~near & inside])) <= {1, 4}  # far from it: one sample, or the contrast test's four


def test_a_round_refines_each_pixel_on_its_own_estimate():
    # one pixel far from converged, every other converged: a round doubles that pixel alone
    cs = _cs(target_error=0.01, max_spp=16)
    xs, ys = _pixels(cs)
    pix = ys * cs.width + xs
    st, _ = first_pass(cs, pix)
    st = st._replace(err=np.zeros(len(pix)), one=np.zeros(len(pix)), n=np.full(len(pix), 2),
                     n_half=np.ones(len(pix), np.int64), half=st.total / 1, total=st.total * 2,
                     near=np.full(len(pix), np.inf))
    centre = 12 * cs.width + 20
    st.err[np.searchsorted(st.pix, centre)] = 1.0
    out, stats = refine_round(cs, st, 0.01, 16)
    assert out.pix[out.n > st.n].tolist() == [centre] and stats["progressive_rounds"] == 1
    assert (st.n == 2).all()  # the input state is not modified


def _tiles(cs, w=16, h=8):
    return [Tile(i, x0, y0, min(x0 + w, cs.width), min(y0 + h, cs.height))
            for i, (y0, x0) in enumerate((y0, x0) for y0 in range(0, cs.height, h) for x0 in range(0, cs.width, w))]


def _assemble(cs, tiles, states, target, max_spp):
    rgb = np.zeros((cs.height, cs.width, 3), np.float32)
    n = np.zeros((cs.height, cs.width), np.int32)
    err = np.zeros((cs.height, cs.width), np.float32)
    for t, st in zip(tiles, states):
        v = tile_view(st, t, target, max_spp)
        rgb[t.y0:t.y1, t.x0:t.x1], n[t.y0:t.y1, t.x0:t.x1], err[t.y0:t.y1, t.x0:t.x1] = v["rgb"], v["samples"], v["error"]
    return rgb, n, err


@pytest.mark.parametrize("together", [False, True], ids=["decoded-one-by-one", "decoded-together-and-given-up"])
def test_passes_over_tiles_in_any_order_give_the_one_shot_image(together):
    # what the service does: pass 0 of every tile, then rounds of whichever tiles are leased, in batches of
    # any composition, each tile's state stored (as bytes) between its passes; the worker decodes a batch's states
    # together and gives them up to the pass (traced in place, not copied end to end first)
    cs = _cs(target_error=0.01, max_spp=16)
    xs, ys = _pixels(cs)
    whole = sample_progressive(cs, xs, ys)
    tiles = _tiles(cs)
    rng = np.random.default_rng(5)
    stored = [None] * len(tiles)
    todo = set(range(len(tiles)))
    while todo:
        batch = sorted(rng.choice(sorted(todo), size=min(len(todo), int(rng.integers(1, 4))), replace=False))
        if together:
            have = [i for i in batch if stored[i] is not None]
            got = dict(zip(have, unpack_states([stored[i] for i in have], [tile_pixels(cs.width, tiles[i]) for i in have])))
            states = [got.get(i) for i in batch]
        else:
            states = [None if stored[i] is None else unpack_state(stored[i], tile_pixels(cs.width, tiles[i])) for i in batch]
        began = [st is not None for st in states]
        new, _ = tile_pass(cs, [tiles[i] for i in batch], states, own=together)
        for i, st, b in zip(batch, new, began):
            stored[i] = pack_state(st)
            if b and not refining(st, 0.01, 16, 1).any():
                todo.discard(i)
    final = [unpack_state(b, tile_pixels(cs.width, t)) for b, t in zip(stored, tiles)]
    rgb, n, err = _assemble(cs, tiles, final, 0.01, 16)
    assert np.array_equal(rgb.reshape(-1, 3), whole[0].astype(np.float32)) and np.array_equal(n.ravel(), whole[1])
    assert np.array_equal(err.ravel(), whole[4])


def test_pass_0_is_one_sample_a_pixel_and_pass_1_the_rest_of_the_first_pass_then_the_rounds_that_fit():
    # the service shows the whole frame after pass 0: it must be cheap (one sample a pixel, the contrast test
    # marked, not acted on); pass 1 takes exactly the samples the one-shot first pass takes, then the refinement
    # rounds that fit in the pass (a time limit's `more_rounds` stops it after the top-up), each the pixel's own
    from renderer.progressive import PASS_SAMPLES

    cs = _cs(target_error=0.01, max_spp=16)
    tiles = _tiles(cs)
    states, _ = tile_pass(cs, tiles, [None] * len(tiles))
    assert all((st.n == 1).all() and st.hot is not None for st in states)
    assert any(st.hot.any() for st in states) and all(refining(st, 0.01, 16, 1).any() for st in states)
    with pytest.raises(ValueError, match="top-up"):
        refine_round(cs, states[0], 0.01, 16)
    topped, _ = tile_pass(cs, tiles, [st.copy() for st in states], more_rounds=lambda: False)
    further, stats = tile_pass(cs, tiles, states)
    assert stats["progressive_rounds"] >= 1 and any((more.n > st.n).any() for st, more in zip(topped, further))
    for t, st, more in zip(tiles, topped, further):
        one_shot, _ = first_pass(cs, tile_pixels(cs.width, t))
        assert st.hot is None and more.hot is None
        for name, a, b in zip(PixelState._fields, st, one_shot):
            assert (a is None and b is None) or np.array_equal(a, b), name
        # the rounds after it: only pixels that refine take samples
        grew = more.n > st.n
        assert (more.n >= st.n).all() and not (grew & ~refining(st, 0.01, 16, 1)).any()
    # ... and the pass (a batch of all the tiles here) keeps to its budget
    assert sum(int((more.n - 1).sum()) for more in further) <= PASS_SAMPLES * sum(len(st.n) for st in further)


def test_continuing_to_a_tighter_target_equals_the_one_shot_render_at_it():
    cs_loose, cs_tight = _cs(target_error=0.03, max_spp=8), _cs(target_error=0.01, max_spp=32)
    xs, ys = _pixels(cs_loose)
    tiles = _tiles(cs_loose)
    states, _ = tile_pass(cs_loose, tiles, [None] * len(tiles))
    while any(refining(st, 0.03, 8, 1).any() for st in states):
        states, _ = tile_pass(cs_loose, tiles, states)
    loose = _assemble(cs_loose, tiles, states, 0.03, 8)
    assert np.array_equal(loose[1].ravel(), sample_progressive(cs_loose, xs, ys)[1])
    while any(refining(st, 0.01, 32, 1).any() for st in states):  # continued: only the new samples are traced
        states, _ = tile_pass(cs_tight, tiles, states)
    tight = _assemble(cs_tight, tiles, states, 0.01, 32)
    whole = sample_progressive(cs_tight, xs, ys)
    assert np.array_equal(tight[0].reshape(-1, 3), whole[0].astype(np.float32))
    assert np.array_equal(tight[1].ravel(), whole[1]) and np.array_equal(tight[2].ravel(), whole[4])
    assert (tight[1] >= loose[1]).all() and (tight[1] > loose[1]).any()


def test_a_state_settled_at_a_target_is_left_as_it_is_there_and_changed_just_below():
    # what a continued job leaves done (service/queue/base.py, "Passes"): at settled_at's target or looser nothing
    # is traced and the tile shows the same (capped pixels too); just below it the tile changes
    from renderer.progressive import settled_at

    loose, cap = 0.03, 8
    cs = _cs(target_error=loose, max_spp=cap)
    tiles = _tiles(cs)
    states, _ = tile_pass(cs, tiles, [None] * len(tiles))  # pass 0: a tile done here awaits a top-up of nothing
    for _ in range(12):
        if not any(next_samples(st, loose, cap, 1) for st in states):
            break
        states, _ = tile_pass(cs, tiles, states)
    levels = [settled_at(st, loose, cap) for st in states]
    assert all(0 <= v <= loose for v in levels) and len({round(v, 6) for v in levels}) > 1
    changed_below = 0
    for tile, st, v in zip(tiles, states, levels):
        view = tile_view(st, tile, loose, cap)
        for t in (v, v * 0.999):
            if t <= 0:
                continue
            (new,), _ = tile_pass(_cs(target_error=t, max_spp=cap), [tile], [st])
            after = tile_view(new, tile, t, cap)
            same = int(new.n.sum()) == int(st.n.sum()) and np.array_equal(after["capped"], view["capped"])
            if t == v:
                assert same and np.array_equal(after["rgb"], view["rgb"]), (tile, v)
            else:
                assert not same, (tile, v)
                changed_below += 1
    assert changed_below


def test_the_state_round_trips_through_its_stored_bytes():
    # after pass 0 (awaiting its top-up), the top-up and a round: what a worker reads back is what it stored
    cs = _cs(target_error=0.01, max_spp=8)
    tile = Tile(0, 3, 2, 19, 10)
    st = None
    for _ in range(3):
        (st,), _ = tile_pass(cs, [tile], [st], aovs=True)
        assert isinstance(st, PixelState)
        again = unpack_state(pack_state(st), tile_pixels(cs.width, tile))
        for name, a, b in zip(PixelState._fields, st, again):
            assert (a is None and b is None) or (np.array_equal(a, b) and a.dtype == b.dtype), name
    assert st.hot is None and (st.n > 1).any()
    with pytest.raises(ValueError, match="not a stored progressive state"):
        unpack_state(b"junk", tile_pixels(cs.width, tile))


def test_states_decoded_together_are_each_what_it_stored_and_a_bad_one_is_named():
    # a worker's batch: tiles awaiting their top-up (pass 0 stored) beside tiles past it, decoded in one call
    cs = _cs(target_error=0.01, max_spp=8)
    tiles = _tiles(cs)[:4]
    states, _ = tile_pass(cs, tiles, [None] * 4)
    states[2:], _ = tile_pass(cs, tiles[2:], states[2:])
    blobs, pixs = [pack_state(st) for st in states], [tile_pixels(cs.width, t) for t in tiles]
    for st, back in zip(states, unpack_states(blobs, pixs)):
        for name, a, b in zip(PixelState._fields, st, back):
            assert (a is None and b is None) or (np.array_equal(a, b) and a.dtype == b.dtype), name
    with pytest.raises(ValueError, match="state 1: not a stored progressive state"):
        unpack_states([blobs[0], b"junk"], pixs[:2])
    with pytest.raises(ValueError, match="state 0: a stored state of"):
        unpack_states([blobs[0]], [pixs[1][:-1]])


def test_a_stored_state_is_compact_and_the_previous_format_still_reads():
    # the store writes every tile's state after every pass: a pixel of one sample costs 24 bytes and one more
    # for the contrast mark (the first format took 76), and a state stored before an upgrade still continues
    import json
    import struct

    cs = _cs(target_error=0.2, max_spp=8)
    tile = Tile(0, 0, 0, 40, 30)
    (st0,), _ = tile_pass(cs, [tile], [None])
    assert len(pack_state(st0)) <= 25 * 1200 + 256
    (st,), _ = tile_pass(cs, [tile], [st0])
    ones = int((st.n_half == 0).sum())
    assert ones > 0 and len(pack_state(st)) <= 24 * 1200 + 24 * (1200 - ones) + 256
    old = {"total": "<f8", "half": "<f8", "n": "<u2", "n_half": "<u2", "one": "<f8", "err": "<f8", "near": "<f8"}
    head = json.dumps([[k, list(getattr(st, k).shape)] for k in old], separators=(",", ":")).encode()
    v1 = b"".join([b"TPS1", struct.pack("<I", len(head)), head]
                  + [np.ascontiguousarray(getattr(st, k), t).tobytes() for k, t in old.items()])
    back = unpack_state(v1, tile_pixels(cs.width, tile))
    for k in old:
        assert np.array_equal(getattr(back, k), getattr(st, k)), k
    # a state stored before the estimate was kept (no `err` field): it reads, the estimate recomputed from the
    # sums with no previous one to agree with, and continues
    head_len = struct.unpack_from("<I", pack_state(st), 4)[0]
    fields = json.loads(pack_state(st)[8:8 + head_len])
    kept = [(k, shape) for k, shape in fields if k != "err"]
    from renderer.progressive import _STATE_TYPES
    parts = [np.ascontiguousarray(getattr(st, k)[st.n_half > 0] if k == "half" else getattr(st, k),
                                  _STATE_TYPES[k]).tobytes() for k, _ in kept]
    head = json.dumps(kept, separators=(",", ":")).encode()
    back = unpack_state(b"".join([b"TPS2", struct.pack("<I", len(head)), head, *parts]), tile_pixels(cs.width, tile))
    alone = st.one.copy()
    refined = np.flatnonzero(st.n_half > 0)
    alone[refined] = 0.0
    estimate_rows(refined, st.n, st.n_half, st.total, st.half, st.one, HALF_SCALE, alone)
    assert np.array_equal(back.err, alone) and np.array_equal(back.total, st.total)
    (more,), _ = tile_pass(cs, [tile], [back])
    assert (more.n >= st.n).all()




def test_next_samples_is_what_the_next_pass_traces_first():
    # the service's ETA reads it from the tile events: the top-up's samples exactly after pass 0, and the next
    # round's after it (a pass may take more rounds: at least those)
    from renderer.progressive import next_samples

    cs = _cs(target_error=0.01, max_spp=16)
    tiles = _tiles(cs)
    states = [None] * len(tiles)
    for k in range(4):
        new, _ = tile_pass(cs, tiles, states)
        if k:
            for st, old in zip(new, states):
                added = int(st.n.sum() - old.n.sum())
                want = next_samples(old, 0.01, 16, 1)
                assert added >= want
        if k == 1:  # the top-up alone (no rounds after it) takes exactly what pass 0 said
            topped, _ = tile_pass(cs, tiles, [st.copy() for st in states], more_rounds=lambda: False)
            assert [int(st.n.sum() - old.n.sum()) for st, old in zip(topped, states)] == \
                [next_samples(old, 0.01, 16, 1) for old in states]
        states = new
    assert any(next_samples(st, 0.01, 16, 1) for st in states) or not any(refining(st, 0.01, 16, 1).any() for st in states)


def test_a_pass_told_to_take_no_more_rounds_ends_after_its_first_and_the_passes_still_reach_the_one_shot_image():
    # a job whose time is up ends each refinement pass in flight after one round (more_rounds says no); told
    # nothing, a pass folds in the late rounds, which refine a few pixels each; either way the rounds are the
    # pixels' own, so the passes end with the one-shot image
    cs = _cs(target_error=0.01, max_spp=16)
    xs, ys = _pixels(cs)
    whole = sample_progressive(cs, xs, ys)
    tiles = _tiles(cs)

    def passes(more_rounds):
        states = [None] * len(tiles)
        rounds = []
        while states[0] is None or any(refining(st, 0.01, 16, 1).any() for st in states):
            started = states[0] is not None  # this pass refines by rounds (pass 1: after the top-up)
            topup = started and states[0].hot is not None
            states, stats = tile_pass(cs, tiles, states, more_rounds=more_rounds)
            if started:
                rounds.append((topup, stats["progressive_rounds"]))
        return states, rounds

    asked = []
    one_each, short = passes(lambda: asked.append(1) is not None and False)
    folded, long = passes(None)
    # told no: no round after the top-up, one in each later pass; told nothing: pass 1 folds rounds in after its top-up
    assert asked and {r for topup, r in short} == {0, 1} and all((r == 0) == topup for topup, r in short)
    assert max(r for _, r in long) > 1 and len(long) < len(short)
    for states in (one_each, folded):
        rgb, n, err = _assemble(cs, tiles, states, 0.01, 16)
        assert np.array_equal(rgb.reshape(-1, 3), whole[0].astype(np.float32)) and np.array_equal(n.ravel(), whole[1])
        assert np.array_equal(err.ravel(), whole[4])


@pytest.mark.parametrize("chunk", [1 << 40, 16], ids=["between-rounds", "within-rounds"])
def test_tiles_given_away_from_a_pass_in_flight_reach_the_one_shot_image_with_every_sample_counted_once(chunk,
                                                                                                     monkeypatch):
    # work stealing (renderer.progressive.HandOff): a scheduler whose peer is idle takes about half of a refinement
    # pass's tiles away after a chunk of a round and queues them for the peer; asked at every chunk, a pass keeps
    # splitting until it holds one tile.  The given tiles' next passes go on from the states they were given with,
    # so the frame ends as the one-shot render, and the results given and kept count each traced sample once.  With
    # chunks of a few samples a round splits before it has traced some tiles at all (their first round is to come)
    import renderer.progressive as progressive
    from renderer.tilerender import render_pass

    monkeypatch.setattr(progressive, "SPLIT_CHUNK", chunk)  # the first chunk, and half of it the least of any
    monkeypatch.setattr(progressive, "SPLIT_SECONDS", 0.0)
    monkeypatch.setattr(progressive, "SPLIT_LEAST_SECONDS", 0.0)  # any part is worth giving

    cs = _cs(target_error=0.01, max_spp=16)
    xs, ys = _pixels(cs)
    whole = sample_progressive(cs, xs, ys)
    tiles = _tiles(cs)
    stored = [None] * len(tiles)
    queue = list(range(len(tiles)))
    splits, topups, passes = [], [], 0
    while queue:
        batch, queue = queue, []
        states = [None if stored[i] is None else unpack_state(stored[i], tile_pixels(cs.width, tiles[i])) for i in batch]
        done = {}

        def give(idx, results, share, batch=batch, first=states[0] is not None and states[0].hot is None,
                 topup=states[0] is not None and states[0].hot is not None):
            assert 0 <= share <= 1
            if topup:  # given before their top-up, they await it still; or after it, in its pass's rounds
                assert all(r.state.hot is None or r.new_samples == 0 for r in results)
                topups.extend(r for r in results if r.state.hot is not None)
            splits.append((len(results), len(batch), first and min(r.new_samples for r in results) == 0))
            for j, got in zip(idx, results):
                done[j] = got

        kept = render_pass(cs, [tiles[i] for i in batch], states, hand_off=lambda: True, give=give)
        passes += 1
        assert all((got is None) == (j in done) for j, got in enumerate(kept))
        results = [done.get(j, got) for j, got in enumerate(kept)]
        assert sum(r.result.stats["camera"] for r in results) == sum(r.new_samples for r in results)
        for i, got in zip(batch, results):
            stored[i] = pack_state(got.state)
            if got.more:
                queue.append(i)
    # every split leaves the pass at least one tile and gives at least one, and at its first most of the batch splits
    assert splits and all(0 < given < of for given, of, _ in splits)
    assert max(given for given, _, _ in splits) >= len(tiles) // 4
    assert any(untraced for _, _, untraced in splits) == (chunk < 1 << 20) == bool(topups)
    final = [unpack_state(b, tile_pixels(cs.width, t)) for b, t in zip(stored, tiles)]
    rgb, n, err = _assemble(cs, tiles, final, 0.01, 16)
    assert np.array_equal(rgb.reshape(-1, 3), whole[0].astype(np.float32)) and np.array_equal(n.ravel(), whole[1])
    assert np.array_equal(err.ravel(), whole[4])
