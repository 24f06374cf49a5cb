"""The scrambled Sobol sampler: nets in every prefix, uniform marginals, reproducible and decorrelated."""

import numpy as np
import pytest

from renderer.sampling import mix64
from renderer.sobol import DimPair, owen_scramble, sample_2d_np, seeds, sobol_pair

from .helpers import chi2_pvalue


def _points(pkey: int, n: int, pair: int, start: int = 0):
    keys = np.full(n, pkey, np.uint64)
    return sample_2d_np(keys, np.arange(start, start + n), pair)


def _is_net(u, v, k):
    # every elementary interval of area 2^-k (shapes 2^-p x 2^-q, p + q = k) holds exactly one point
    for p in range(k + 1):
        q = k - p
        cell = np.floor(u * 2 ** p).astype(np.int64) * (2 ** q) + np.floor(v * 2 ** q).astype(np.int64)
        if len(np.unique(cell)) != 2 ** k:
            return False
    return True


@pytest.mark.parametrize("k", [2, 4, 6, 8])
def test_every_power_of_two_prefix_of_a_pixel_is_a_net(k):
    for pkey in (1, 12345, 2 ** 63 + 7):
        for pair in (DimPair.FILM, DimPair.LIGHT + 3, DimPair.LOBE_REFLECT):
            u, v = _points(pkey, 2 ** k, pair)
            assert _is_net(u, v, k), (pkey, pair)
            # the next aligned block is a net too (progressive rendering doubles the sample count)
            u2, v2 = _points(pkey, 2 ** k, pair, start=2 ** k)
            assert _is_net(u2, v2, k)


def test_an_unaligned_or_non_power_prefix_is_not_claimed_but_stays_stratified_on_a_coarse_grid():
    u, v = _points(99, 12, DimPair.FILM)
    # 12 points: the first 8 form a net, so each half of the square holds 4 of them
    assert _is_net(u[:8], v[:8], 3)
    assert np.bincount((u[:8] >= 0.5).astype(int)).tolist() == [4, 4]


def test_the_plain_sequence_is_sobol():
    # unscrambled: dimension 0 is the van der Corput sequence, dimension 1 the Pascal-matrix one
    x0 = [int(sobol_pair(np.uint64(i))[0]) / 2 ** 32 for i in range(8)]
    x1 = [int(sobol_pair(np.uint64(i))[1]) / 2 ** 32 for i in range(8)]
    assert x0 == [0, 0.5, 0.25, 0.75, 0.125, 0.625, 0.375, 0.875]
    assert x1 == [0, 0.5, 0.75, 0.25, 0.625, 0.125, 0.375, 0.875]


def test_the_table_driven_sampler_gives_the_bits_of_the_reference_composition():
    # sample_2d_seeded skips the reversals that cancel and reads the second dimension from byte tables;
    # its points must be exactly owen_scramble(sobol_pair(owen_scramble(index))) with the loop definition
    rng = np.random.default_rng(7)
    keys = rng.integers(0, 2 ** 63, 300, dtype=np.uint64)
    index = np.concatenate([rng.integers(0, 64, 150), rng.integers(0, 2 ** 34, 150)])
    for pair in (DimPair.FILM, DimPair.LIGHT + 1, DimPair.LOBE_REFRACT):
        u, v = sample_2d_np(keys, index, pair)
        for k in range(len(keys)):
            s_idx, s_x, s_y = seeds(keys[k], pair)
            j = owen_scramble(np.uint64(int(index[k]) & 0xFFFFFFFF), s_idx)
            x0, x1 = sobol_pair(j)
            assert u[k] == int(owen_scramble(x0, s_x)) / 2 ** 32
            assert v[k] == int(owen_scramble(x1, s_y)) / 2 ** 32


def test_owen_scramble_is_a_nested_bijection_on_the_high_bits():
    # the top 8 bits of the scrambled value depend only on the top 8 bits of the input: a permutation of 256 cells
    seed = np.uint64(0xDEADBEEF)
    tops = [int(owen_scramble(np.uint64(c << 24), seed)) >> 24 for c in range(256)]
    assert sorted(tops) == list(range(256))
    for c in (0, 17, 255):
        lo = int(owen_scramble(np.uint64((c << 24) | 0x123456), seed)) >> 24
        assert lo == tops[c]


def test_first_points_of_many_pixels_are_uniform_chi_square():
    n = 20000
    keys = mix64(np.arange(n, dtype=np.uint64) + np.uint64(5))
    for pair in (DimPair.FILM, DimPair.LENS, DimPair.LIGHT):
        u, v = sample_2d_np(keys, np.zeros(n, np.int64), pair)
        counts = np.histogram2d(u, v, bins=10, range=[[0, 1], [0, 1]])[0].ravel()
        stat = ((counts - n / 100) ** 2 / (n / 100)).sum()
        assert chi2_pvalue(stat, 99) > 1e-3
        assert (u >= 0).all() and (u < 1).all() and (v >= 0).all() and (v < 1).all()


def test_pairs_of_one_sample_are_decorrelated():
    # film and lens points of the same samples: no correlation across pixels
    n = 20000
    keys = mix64(np.arange(n, dtype=np.uint64))
    fu, _ = sample_2d_np(keys, np.full(n, 3), DimPair.FILM)
    lu, _ = sample_2d_np(keys, np.full(n, 3), DimPair.LENS)
    assert abs(np.corrcoef(fu, lu)[0, 1]) < 0.03


def test_samples_are_a_pure_function_of_pixel_index_and_pair():
    keys = mix64(np.arange(50, dtype=np.uint64))
    idx = np.arange(50) % 7
    a = sample_2d_np(keys, idx, DimPair.FILM)
    b = sample_2d_np(keys[::-1].copy(), idx[::-1].copy(), DimPair.FILM)
    np.testing.assert_array_equal(a[0], b[0][::-1])
    np.testing.assert_array_equal(a[1], b[1][::-1])


def test_scrambled_nets_integrate_a_smooth_function_with_far_less_error_than_random_points():
    # the reason to use them: at 64 spp, relative RMS error of a smooth integrand over many pixels
    f = lambda u, v: np.exp(-3 * ((u - 0.3) ** 2 + (v - 0.6) ** 2))  # noqa: E731
    g = (np.arange(2000) + 0.5) / 2000
    ref = f(g[:, None], g[None, :]).mean()  # its integral over [0,1]^2 (midpoint rule, error ~1e-8)
    rng = np.random.default_rng(1)
    err_sobol, err_rand = [], []
    for p in range(200):
        u, v = _points(int(mix64(np.uint64(p))), 64, DimPair.FILM)
        err_sobol.append(f(u, v).mean() - ref)
        err_rand.append(f(rng.random(64), rng.random(64)).mean() - ref)
    assert np.sqrt(np.mean(np.square(err_sobol))) < 0.25 * np.sqrt(np.mean(np.square(err_rand)))
    assert abs(np.mean(err_sobol)) < 3 * np.std(err_sobol) / np.sqrt(200) + 1e-9  # unbiased
