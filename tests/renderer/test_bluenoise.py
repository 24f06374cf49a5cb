"""Blue-noise film samples (renderer/bluenoise.py, renderer/sobol.py ``film_2d_np``): the stored mask is a
blue-noise rank map, the shifted sequences keep every pixel's nets, one sample per pixel is blue across the
image, and images stay unbiased and independent of tiling."""

import numpy as np
import pytest

from renderer import bluenoise as B
from renderer.render import render
from renderer.sampling import camera_keys
from renderer.scene import SceneError, parse_scene
from renderer.sobol import DimPair, film_2d_np, sample_2d_np

from .helpers import scene_doc
from .test_sobol import _is_net


def _low_frequency_share(img: np.ndarray, r: int = 8) -> float:
    # share of the (mean-free) spectrum's energy within r frequency bins of zero on both axes
    f = np.abs(np.fft.fft2(img - img.mean())) ** 2
    low = f[:r, :r].sum() + f[-r:, :r].sum() + f[:r, -r:].sum() + f[-r:, -r:].sum()
    return float(low / f.sum())


def test_the_stored_mask_is_two_uncorrelated_blue_noise_rank_maps():
    ranks = np.load(B.MASK_FILE)
    assert ranks.shape == (B.SIZE, B.SIZE, 2)
    white = _low_frequency_share(np.random.default_rng(0).random((B.SIZE, B.SIZE)))
    for c in range(2):
        assert np.array_equal(np.sort(ranks[..., c].ravel()), np.arange(B.SIZE * B.SIZE))  # every rank once
        assert _low_frequency_share(ranks[..., c].astype(float)) < 0.01 * white
    assert abs(np.corrcoef(ranks[..., 0].ravel(), ranks[..., 1].ravel())[0, 1]) < 0.05
    bits = B.mask_bits()
    assert bits.dtype == np.uint32 and bits.shape == ranks.shape
    np.testing.assert_allclose(bits / 2 ** 32, (ranks + 0.5) / B.SIZE ** 2)


def test_generate_gives_a_blue_permutation_at_any_size():
    ranks = B.generate(n=32, seed=3)
    assert np.array_equal(np.sort(ranks.ravel()), np.arange(32 * 32))
    white = _low_frequency_share(np.random.default_rng(1).random((32, 32)), r=3)
    assert _low_frequency_share(ranks.astype(float), r=3) < 0.05 * white
    # a threshold of the map is evenly spread: the first 10% of ranks have no 4-neighbour among them, and
    # their mean nearest-neighbour distance is about 1.5x that of as many random pixels
    def nearest(mask):
        pts = np.c_[np.nonzero(mask)]
        gaps = np.abs(pts[:, None, :] - pts[None, :, :])
        gaps = np.minimum(gaps, 32 - gaps)  # toroidal
        return (np.hypot(gaps[..., 0], gaps[..., 1]) + np.eye(len(pts)) * 99).min(axis=1)

    blue = nearest(ranks < 102)
    rand = nearest(np.random.default_rng(2).permutation(32 * 32).reshape(32, 32) < 102)
    assert blue.min() > 1.0 and blue.mean() > 2.2 and blue.mean() > 1.3 * rand.mean()


@pytest.mark.parametrize("k", [1, 2, 4, 6])
def test_a_shifted_pixel_sequence_keeps_every_net_and_starts_on_its_mask_value(k):
    ox, oy = B.seed_offset(5)
    bits = B.mask_bits()
    for px, py in ((0, 0), (17, 90), (300, 7)):
        pkey = camera_keys(5, np.array([py * 1000 + px]), np.zeros(1, np.int64))[0][0]
        keys = np.full(2 ** k, pkey, np.uint64)
        u, v = film_2d_np(keys, np.arange(2 ** k), px, py, seed=5)
        assert ((u >= 0) & (u < 1) & (v >= 0) & (v < 1)).all()
        assert _is_net(u, v, k)
        u2, v2 = film_2d_np(keys, np.arange(2 ** k, 2 ** (k + 1)), px, py, seed=5)
        assert _is_net(u2, v2, k)  # the next aligned block too (progressive doubling)
        m = bits[(py + oy) % B.SIZE, (px + ox) % B.SIZE]
        assert u[0] == m[0] / 2 ** 32 and v[0] == m[1] / 2 ** 32


def test_one_sample_per_pixel_is_blue_across_the_image_and_white_without_the_mask():
    n = B.SIZE
    ys, xs = np.mgrid[0:n, 0:n]
    px, py = xs.ravel(), ys.ravel()
    pkey, _ = camera_keys(9, py * n + px, np.zeros(n * n, np.int64))
    blue_u, _ = film_2d_np(pkey, np.zeros(n * n, np.int64), px, py, seed=9)
    white_u, _ = sample_2d_np(pkey, np.zeros(n * n, np.int64), DimPair.FILM)
    assert _low_frequency_share(blue_u.reshape(n, n)) < 0.01 * _low_frequency_share(white_u.reshape(n, n))
    # different seeds read the mask at different offsets
    other, _ = film_2d_np(pkey, np.zeros(n * n, np.int64), px, py, seed=10)
    assert B.seed_offset(9) != B.seed_offset(10) and not np.array_equal(blue_u, other)


EDGE = {  # a red sphere against a grey wall: edges at every angle, no other source of noise
    "image": {"width": 48, "height": 36},
    "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov": 40},
    "ambient": [1, 1, 1],
    "materials": {"wall": {"diffuse": [0, 0, 0], "emissive": [0.5, 0.5, 0.5]},
                  "red": {"diffuse": [0, 0, 0], "emissive": [0.9, 0.1, 0.1]}},
    "objects": [{"type": "plane", "point": [0, 0, -1], "normal": [0, 0, 1], "material": "wall"},
                {"type": "sphere", "center": [0, 0, 0], "radius": 0.8, "material": "red"}],
}


def _edge_film(spp, film_noise="auto", seed=3, **kw):
    doc = scene_doc(**{**EDGE, "sampling": {"mode": "uniform", "spp": spp, "seed": seed, "film_noise": film_noise}})
    return render(parse_scene(doc), **kw)


def test_blue_film_samples_are_unbiased_over_the_image_and_independent_of_tiling():
    ref = _edge_film(256, "white").rgb.astype(np.float64)
    blue = [_edge_film(1, "blue", seed=s).rgb.astype(np.float64) for s in range(8)]
    # the image's mean is the converged one (only where the error sits moved)
    assert abs(np.mean(blue) - ref.mean()) < 2e-3
    # the edge pixels are what one sample gets wrong; averaged over seeds they converge like white samples
    assert np.abs(np.mean(blue, axis=0) - ref).mean() < 0.02
    a = _edge_film(1, "blue", tile_size=8, workers=1)
    b = _edge_film(1, "blue", tile_size=32, workers=2)
    assert np.array_equal(a.rgb, b.rgb)
    assert not np.array_equal(a.rgb, _edge_film(1, "white").rgb)  # the option is read


def test_auto_is_blue_up_to_two_samples_and_white_from_four():
    assert np.array_equal(_edge_film(1).rgb, _edge_film(1, "blue").rgb)
    assert np.array_equal(_edge_film(2).rgb, _edge_film(2, "blue").rgb)
    assert np.array_equal(_edge_film(4).rgb, _edge_film(4, "white").rgb)

    def progressive(min_spp, film_noise="auto"):
        sampling = {"mode": "progressive", "min_spp": min_spp, "max_spp": 8, "seed": 3, "film_noise": film_noise}
        return render(parse_scene(scene_doc(**{**EDGE, "sampling": sampling}))).rgb

    # progressive: blue while flat pixels keep their one first-pass sample, white once every pixel takes four
    assert np.array_equal(progressive(1), progressive(1, "blue"))
    assert not np.array_equal(progressive(1), progressive(1, "white"))
    assert np.array_equal(progressive(4), progressive(4, "white"))


def test_a_bad_film_noise_names_the_field():
    with pytest.raises(SceneError) as err:
        parse_scene(scene_doc(**{**EDGE, "sampling": {"film_noise": "pink"}}))
    assert "sampling.film_noise" in str(err.value)


def test_depth_of_field_lens_samples_follow_the_mask_too_and_stay_unbiased():
    # the lens pair gets its own shifted sequences (another part of the mask): a defocused edge at one sample
    # per pixel differs from the white one, converges to the same image over seeds, and ignores the tiling
    assert B.seed_offset(3, DimPair.FILM) != B.seed_offset(3, DimPair.LENS)
    dof = {**EDGE, "camera": {**EDGE["camera"], "aperture": 0.15, "focus_distance": 2.0}}

    def film(spp, film_noise, seed=3, **kw):
        sampling = {"mode": "uniform", "spp": spp, "seed": seed, "film_noise": film_noise}
        return render(parse_scene(scene_doc(**{**dof, "sampling": sampling})), **kw)

    ref = film(256, "white").rgb.astype(np.float64)
    blue = [film(1, "blue", seed=s).rgb.astype(np.float64) for s in range(8)]
    assert abs(np.mean(blue) - ref.mean()) < 2e-3
    assert np.abs(np.mean(blue, axis=0) - ref).mean() < 0.02
    one = film(1, "blue")
    assert np.array_equal(one.rgb, film(1, "blue", tile_size=8, workers=2).rgb)
    # the lens samples are shifted as well as the film ones: against blue film samples with white lens samples
    # (the same film positions), the image changes
    from renderer import integrator

    original = integrator.uses_mask
    try:
        integrator.uses_mask = lambda sampling: False
        film_only = film(1, "blue")
    finally:
        integrator.uses_mask = original
    assert not np.array_equal(one.rgb, film_only.rgb)
