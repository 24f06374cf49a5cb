"""renderer/powers.py: whole-number powers by squaring agree with pow, and only whole exponents qualify."""

import math

import numpy as np
import pytest

from renderer.jit import njit
from renderer.powers import MAX_WHOLE_EXPONENT, pow_whole, power, whole_exponent


@njit(cache=True, nrt=True)  # it allocates its output
def _powers(s, n):
    out = np.empty(s.shape[0])
    for i in range(s.shape[0]):
        out[i] = pow_whole(s[i], n[i])
    return out


def test_squaring_agrees_with_pow_to_n_ulps():
    rng = np.random.default_rng(4)
    s = np.concatenate([rng.random(20_000), 1.0 - rng.random(2000) * 1e-9, [0.0, 1.0, 0.5]])
    n = np.concatenate([rng.integers(1, MAX_WHOLE_EXPONENT + 1, 22_000), [7, 9, 1024]])
    got, want = _powers(s, n), np.power(s, n.astype(np.float64))
    tiny = want < 1e-290  # where pow underflows to subnormals, compare absolutely
    np.testing.assert_allclose(got[tiny], want[tiny], rtol=0, atol=1e-300)
    # each squaring doubles the relative error it inherits: about n ulps in all (2e-13 at n = 1024)
    rel = np.abs(got[~tiny] - want[~tiny]) / want[~tiny]
    assert (rel <= n[~tiny] * 2.0 ** -52 + 2.0 ** -52).all()
    assert np.median(rel) < 1e-14
    assert _powers(np.array([0.3]), np.array([1]))[0] == 0.3  # n = 1 is s itself


@pytest.mark.parametrize("e,n", [(4.0, 4), (1.0, 1), (20.0, 20), (1024.0, 1024), (4.5, 0), (0.0, 0), (0.5, 0),
                                 (1025.0, 0), (-4.0, 0), (math.nan, 0), (math.inf, 0), (4.000000000000001, 0)])
def test_only_whole_exponents_in_range_multiply_out(e, n):
    assert whole_exponent(e) == n


@njit(cache=True)
def _power(s, e):
    return power(s, e, whole_exponent(e))


def test_power_squares_whole_exponents_and_calls_pow_otherwise():
    for s in (0.3, 0.97, 1e-3):
        assert _power(s, 1.0) == s  # exactly: the seed's step and a shininess of 1
        assert _power(s, 20.0) == _powers(np.array([s]), np.array([20]))[0]
        assert _power(s, 2.5) == s ** 2.5
        assert _power(s, 2000.0) == s ** 2000.0
