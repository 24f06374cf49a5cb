"""The `denoise` bench suite's noise guard (bench/suite_denoise.py): it keeps a change the pixels' noise
explains, refuses one far beyond it, and its two-buffer variance estimate is unbiased."""

import numpy as np

from bench import suite_denoise as D


def test_box3_keeps_a_constant_and_averages_a_spike():
    flat = np.full((5, 6, 3), 2.0)
    assert np.allclose(D.box3(flat), 2.0)
    spike = np.zeros((5, 5))
    spike[2, 2] = 9.0
    out = D.box3(spike)
    assert np.isclose(out[2, 2], 1.0) and np.isclose(out[1, 1], 1.0) and out[0, 0] == 0.0


def test_guard_takes_a_change_within_the_noise_and_refuses_one_beyond_it():
    rng = np.random.default_rng(5)
    raw = rng.uniform(0.2, 0.8, (16, 16, 3))
    small = raw + 0.01  # the denoiser moved every pixel by one noise standard deviation
    big = raw + 1.0  # a hundred standard deviations: not noise
    var = np.full_like(raw, 0.01 ** 2)
    assert np.allclose(D.guarded(raw, small, var), raw + 0.005)  # w = v / (v + v) = 1/2
    kept = D.guarded(raw, big, var) - raw
    assert np.all(kept < 1e-3) and np.all(kept > 0)


def test_guard_keeps_a_noiseless_image_and_takes_a_pure_denoise_of_noise():
    raw = np.full((8, 8, 3), 0.5)
    assert np.array_equal(D.guarded(raw, raw + 0.1, np.zeros_like(raw)), raw)  # no noise: nothing to remove
    assert np.array_equal(D.guarded(raw, raw, np.zeros_like(raw)), raw)  # nothing changed, nothing to weigh
    # noisy pixels that the "denoiser" takes back to their true mean: the change is as large as the noise,
    # so the guard takes about k / (k + 1) of it (half at k = 1, four fifths at k = 4)
    rng = np.random.default_rng(11)
    truth = np.full((64, 64, 3), 0.5)
    a = truth + rng.normal(0, 0.05, truth.shape)
    b = truth + rng.normal(0, 0.05, truth.shape)
    mean = 0.5 * (a + b)
    left = [np.abs(D.guarded(mean, truth, ((a - b) / 2) ** 2, k) - truth).mean() / np.abs(mean - truth).mean()
            for k in (1.0, 4.0)]
    assert 0.4 < left[0] < 0.6 and 0.15 < left[1] < 0.3


def test_two_buffer_variance_is_the_variance_of_the_mean():
    rng = np.random.default_rng(2)
    a = rng.normal(0, 1.0, 200_000)
    b = rng.normal(0, 1.0, 200_000)
    assert abs(np.mean(((a - b) / 2) ** 2) - np.var(0.5 * (a + b))) < 0.01
