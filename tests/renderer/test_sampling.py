"""The counter-based RNG: uniform, deterministic, and identical in numpy and in the numba light kernel."""

import numpy as np
from renderer.jit import njit

from renderer import sampling_kernels
from renderer.lights import _uniform
from renderer.sampling import (camera_keys, combine, concentric_disk, cos_sin_2pi, cos_sin_small, grid_shape,
                               pixel_keys, ray_keys, stratified_2d, uniform, uniform_pair)


@njit(cache=True, nrt=True)  # it allocates its output
def _many(keys, dim):
    out = np.empty(keys.shape[0])
    for i in range(keys.shape[0]):
        out[i] = _uniform(keys[i], dim)
    return out


@njit(cache=True)
def _warps(u, v, out):
    for i in range(u.shape[0]):
        out[i, 0], out[i, 1] = sampling_kernels.cos_sin_2pi(u[i])
        out[i, 2], out[i, 3] = sampling_kernels.concentric_disk(u[i], v[i])


def test_the_warps_cos_and_sin_are_libms_to_an_ulp_and_the_same_bits_in_the_kernels():
    # the light cone, the Phong lobe and the concentric disk take cos and sin from two polynomials
    rng = np.random.default_rng(21)
    octants = np.arange(9) / 8
    ulp = np.spacing(octants[1:])
    u = np.concatenate([rng.random(200_000), octants, octants[1:] - ulp, octants[1:-1] + ulp[:-1], [2.0 ** -60]])
    c, s = cos_sin_2pi(u)
    assert np.abs(c - np.cos(2 * np.pi * u)).max() < 1e-15 and np.abs(s - np.sin(2 * np.pi * u)).max() < 1e-15
    assert np.abs(c * c + s * s - 1.0).max() < 1e-15
    # the octants meet without a step: the value just below each boundary is the value at it
    below, at = cos_sin_2pi(octants[1:] - ulp), cos_sin_2pi(octants[1:])
    assert np.abs(below[0] - at[0]).max() < 1e-14 and np.abs(below[1] - at[1]).max() < 1e-14
    x = (rng.random(100_000) * 2 - 1) * np.pi / 4
    cx, sx = cos_sin_small(x)
    assert np.abs(cx - np.cos(x)).max() <= 2.3e-16 and np.abs(sx - np.sin(x)).max() <= 2.3e-16
    v = rng.random(len(u))
    out = np.empty((len(u), 4))
    _warps(np.minimum(u, 1.0 - 2 ** -53), v, out)
    cu, su = cos_sin_2pi(np.minimum(u, 1.0 - 2 ** -53))
    dx, dy = concentric_disk(np.minimum(u, 1.0 - 2 ** -53), v)
    assert np.array_equal(out[:, 0], cu) and np.array_equal(out[:, 1], su)
    assert np.array_equal(out[:, 2], dx) and np.array_equal(out[:, 3], dy)
    assert np.hypot(dx, dy).max() <= 1.0 + 1e-15
    x0, y0 = concentric_disk(np.array([0.5, 0.5]), np.array([0.5, 0.75]))  # the centre, and a point on the y axis
    assert x0[0] == y0[0] == 0.0 and abs(x0[1]) < 1e-16 and y0[1] == 0.5


def test_numba_and_numpy_hashes_agree_bit_for_bit():
    keys = ray_keys(7, np.arange(10_000), np.arange(10_000) % 17)
    for dim in (1, 5, 37, 1000):
        assert np.array_equal(_many(keys, dim), uniform(keys, dim))


def test_compiled_camera_keys_and_jitter_are_the_numpy_definitions_to_the_bit():
    # the compiled passes every wavefront's camera samples go through, against sampling's numpy forms
    rng = np.random.default_rng(11)
    pixel = np.concatenate([np.arange(5000), rng.integers(0, 2**40, 5000)])
    sample = np.concatenate([rng.integers(0, 64, 5000), rng.integers(0, 2**31, 5000)])
    for seed in (0, 7, 2**63 + 5, -3):
        pkey, key = camera_keys(seed, pixel, sample)
        assert pkey.dtype == key.dtype == np.uint64
        assert np.array_equal(pkey, pixel_keys(seed, pixel))
        assert np.array_equal(key, ray_keys(seed, pixel, sample))
    u, v = uniform_pair(key, 1, 2)
    assert np.array_equal(u, uniform(key, 1)) and np.array_equal(v, uniform(key, 2))
    # one sample id for every pixel broadcasts, as ray_keys does
    assert np.array_equal(camera_keys(3, pixel, 9)[1], ray_keys(3, pixel, np.full(len(pixel), 9)))
    assert camera_keys(3, pixel[:0], sample[:0])[0].shape == (0,)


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
