"""The `allocation` bench suite's oracle bound (bench/suite_allocation.py): its bisection agrees with the
closed forms, and the noise map it starts from is zero where nothing is noisy."""

import numpy as np

from bench import common as C
from bench import suite_allocation as A


def test_two_noise_levels_match_the_closed_form():
    # half the pixels noiseless (one sample each), half of noise 1: uniform 16's MSE is 0.5 / 16, which the
    # noisy half meets at 16 samples, so the mean is (1 + 16) / 2 samples
    sigma = np.r_[np.zeros(500), np.ones(500)]
    assert abs(A.ratio_for(sigma, 1.0, 2.0) - 8.5 / 16) < 1e-6
    assert abs(A.ratio_for(sigma, 2.0, 2.0) - 8.5 / 16) < 1e-6  # with two levels every exponent allocates alike


def test_mse_oracle_is_samples_in_proportion_to_noise():
    # no pixel at the one-sample floor: the optimum n ∝ σ saves mean(σ)² / mean(σ²) against uniform
    sigma = np.random.default_rng(3).uniform(1.0, 4.0, 20000)
    ratio, a = A.oracle(sigma, 2.0)
    assert a == 1.0
    assert abs(ratio - np.mean(sigma) ** 2 / np.mean(sigma ** 2)) < 1e-6
    # the equal-error rule (n ∝ σ²) gives every pixel uniform's mean error: no saving at all
    assert abs(A.ratio_for(sigma, 2.0, 2.0) - 1.0) < 1e-6
    # under the compressed error the best exponent is flatter, and the saving smaller
    soft, soft_a = A.oracle(sigma, 0.7)
    assert soft_a < 1.0 and ratio < soft < 1.0


def test_noise_map_of_a_noiseless_scene_is_zero_and_of_an_area_light_is_not():
    empty = C.SceneDoc({"image": {"width": 8, "height": 6}}, C.SCENES, "empty")
    assert A.noise_map(empty, workers=1, spp=4).shape == (6, 8)
    assert not A.noise_map(empty, workers=1, spp=4).any()
    classic = A.noise_map(C.demo_scene("classic").scaled(24), workers=1, spp=4)
    assert np.isfinite(classic).all() and (classic >= 0).all() and classic.max() > 0
