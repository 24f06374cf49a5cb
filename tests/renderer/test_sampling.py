"""The counter-based RNG: uniform, deterministic, and identical in numpy and in the numba light kernel."""

import numpy as np
from renderer.jit import njit

from renderer.lights import _uniform
from renderer.sampling import combine, grid_shape, ray_keys, stratified_2d, uniform


@njit(cache=True)
def _many(keys, dim):
    out = np.empty(keys.shape[0])
    for i in range(keys.shape[0]):
        out[i] = _uniform(keys[i], dim)
    return out


def test_numba_and_numpy_hashes_agree_bit_for_bit():
    keys = ray_keys(7, np.arange(10_000), np.arange(10_000) % 17)
    for dim in (1, 5, 37, 1000):
        assert np.array_equal(_many(keys, dim), uniform(keys, dim))


def test_uniforms_are_uniform_and_independent_across_dimensions():
    keys = ray_keys(1, np.arange(200_000), np.zeros(200_000, np.int64))
    a, b = uniform(keys, 1), uniform(keys, 2)
    assert 0.0 <= a.min() and a.max() < 1.0
    hist = np.histogram(a, bins=20, range=(0, 1))[0]
    assert np.abs(hist - 10_000).max() < 5 * np.sqrt(10_000)
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.01


def test_keys_depend_on_every_part():
    base = ray_keys(3, np.array([5]), np.array([2]))
    assert ray_keys(4, np.array([5]), np.array([2])) != base
    assert ray_keys(3, np.array([6]), np.array([2])) != base
    assert ray_keys(3, np.array([5]), np.array([3])) != base
    assert combine(base, 1) != combine(base, 2)


def test_stratified_points_cover_every_stratum_once():
    for n in (1, 4, 6, 7, 16):
        nx, ny = grid_shape(n)
        assert nx * ny == n
        x, y = stratified_2d(np.arange(n), n, np.full(n, 0.5), np.full(n, 0.5))
        cells = set(zip((x * nx).astype(int), (y * ny).astype(int)))
        assert len(cells) == n
