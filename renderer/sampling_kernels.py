"""Scalar numba twins of :mod:`renderer.sampling`, for use inside per-hit kernels.

Each function computes exactly what its numpy namesake computes for one element
(the same splitmix64 hash, the same warps), so a kernel's random decisions match
the vectorised code and stay keyed by (seed, pixel, sample, dimension).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_INV53 = 1.0 / float(1 << 53)


@njit(cache=True, inline="always")
def mix64(x):
    # == sampling.mix64 (splitmix64's finaliser)
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


@njit(cache=True, inline="always")
def combine(key, value):
    # == sampling.combine(key, value): the key of a child decision
    return mix64(key ^ mix64(np.uint64(value) * _GOLDEN + _GOLDEN))


@njit(cache=True, inline="always")
def uniform(key, dim):
    # == sampling.uniform(key, dim): a float64 in [0, 1)
    return float(combine(key, dim) >> np.uint64(11)) * _INV53


@njit(cache=True)
def camera_keys_loop(base, pixel, sample, pkey, key):
    """Fill pkey (n,) uint64 with combine(base, pixel) and key (n,) with combine(pkey, sample); returns nothing.

    base : uint64 key of the scene seed (sampling.seed_key); pixel, sample : (n,) int64 row-major pixel
    indices and sample ids.  pkey == sampling.pixel_keys(seed, pixel), key == sampling.ray_keys(...).
    """
    for i in range(pixel.shape[0]):
        pk = combine(base, pixel[i])
        pkey[i] = pk
        key[i] = combine(pk, sample[i])


@njit(cache=True)
def uniform_pair_loop(key, dim_u, dim_v, u, v):
    """Fill u, v (n,) float64 with uniform(key, dim_u) and uniform(key, dim_v) of keys (n,) uint64; returns nothing."""
    for i in range(key.shape[0]):
        u[i] = uniform(key[i], dim_u)
        v[i] = uniform(key[i], dim_v)


@njit(cache=True, inline="always")
def basis(nx, ny, nz):
    # == sampling.orthonormal_basis (Duff et al. 2017): returns (tx, ty, tz, bx, by, bz)
    sign = 1.0 if nz >= 0.0 else -1.0
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    return (1.0 + sign * nx * nx * a, sign * b, -sign * nx, b, sign + ny * ny * a, -ny)


# Taylor coefficients of sin x / x and cos x in x^2: on |x| <= pi/4 the next terms are below 1e-16
_SIN1, _SIN3, _SIN5, _SIN7 = 1.0, -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0
_SIN9, _SIN11, _SIN13, _SIN15 = 1.0 / 362880.0, -1.0 / 39916800.0, 1.0 / 6227020800.0, -1.0 / 1307674368000.0
_COS2, _COS4, _COS6, _COS8 = -0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0
_COS10, _COS12, _COS14, _COS16 = -1.0 / 3628800.0, 1.0 / 479001600.0, -1.0 / 87178291200.0, 1.0 / 20922789888000.0
_QUARTER_PI = math.pi / 4


def cos_sin_poly(x):
    # returns (cos x, sin x) for |x| <= pi/4 to about 1 ulp, without libm's range reduction: two short
    # polynomials in Estrin's order, whose terms do not wait on each other.  Plain arithmetic, so the same
    # function serves numpy arrays (sampling.cos_sin_small) and, compiled as cos_sin_small, the kernels.
    x2 = x * x
    x4 = x2 * x2
    x8 = x4 * x4
    s = x * ((_SIN1 + x2 * _SIN3) + x4 * (_SIN5 + x2 * _SIN7)
             + x8 * ((_SIN9 + x2 * _SIN11) + x4 * (_SIN13 + x2 * _SIN15)))
    c = ((1.0 + x2 * _COS2) + x4 * (_COS4 + x2 * _COS6)
         + x8 * ((_COS8 + x2 * _COS10) + x4 * (_COS12 + x2 * _COS14)) + x8 * x8 * _COS16)
    return c, s


cos_sin_small = njit(cache=True, inline="always")(cos_sin_poly)  # == sampling.cos_sin_small, for the kernels


@njit(cache=True, inline="always")
def cos_sin_2pi(u):
    # == sampling.cos_sin_2pi: returns (cos 2 pi u, sin 2 pi u) for u in [0, 1]; the octant of u (exact: 8u is
    # exact) picks a symmetry of cos_sin_small, branch-free: no libm call (bench/HISTORY.md, section kernels).
    t = 8.0 * u
    k = int(t)
    odd = float(k & 1)
    c, s = cos_sin_small(_QUARTER_PI * (odd + (1.0 - 2.0 * odd) * (t - k)))
    swap = float(((k + 1) >> 1) & 1)
    cos_sign = 1.0 - 2.0 * float(((k + 2) >> 2) & 1)
    sin_sign = 1.0 - 2.0 * float((k >> 2) & 1)
    return cos_sign * ((1.0 - swap) * c + swap * s), sin_sign * ((1.0 - swap) * s + swap * c)


@njit(cache=True, inline="always")
def concentric_disk(u1, u2):
    # == sampling.concentric_disk: returns (x, y) on the unit disk
    a = 2.0 * u1 - 1.0
    b = 2.0 * u2 - 1.0
    if a == 0.0 and b == 0.0:
        return 0.0, 0.0
    if abs(a) > abs(b):  # the angle (pi/4) b/a from the x axis
        c, s = cos_sin_small(_QUARTER_PI * (b / a))
        return a * c, a * s
    c, s = cos_sin_small(_QUARTER_PI * (a / b))  # the angle pi/2 - (pi/4) a/b: cos and sin trade places
    return b * s, b * c


@njit(cache=True, inline="always")
def phong_lobe(ax, ay, az, exponent, u1, u2):
    # == sampling.sample_phong_lobe: returns a unit direction with pdf (n+1)/(2 pi) cos^n about the axis
    cos_t = max(u1, 1e-300) ** (1.0 / (exponent + 1.0))
    sin_t = math.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    c, s = cos_sin_2pi(u2)
    tx, ty, tz, bx, by, bz = basis(ax, ay, az)
    cp, sp = sin_t * c, sin_t * s
    return tx * cp + bx * sp + ax * cos_t, ty * cp + by * sp + ay * cos_t, tz * cp + bz * sp + az * cos_t


@njit(cache=True, inline="always")
def seed_lobe(ax, ay, az, scale, exponent, u1, u2):
    # == sampling.seed_lobe_jitter: returns (dx, dy, dz, log weight) of the disk-jittered (cone_jitter) lobe ray
    tx, ty, tz, bx, by, bz = basis(ax, ay, az)
    jx, jy = concentric_disk(u1, u2)
    jx /= scale
    jy /= scale
    dx = ax + tx * jx + bx * jy
    dy = ay + ty * jx + by * jy
    dz = az + tz * jx + bz * jy
    ln = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx /= ln
    dy /= ln
    dz /= ln
    cos_t = min(max(dx * ax + dy * ay + dz * az, 0.0), 1.0)
    logw = exponent * math.log(cos_t) if cos_t > 0.0 else -np.inf
    return dx, dy, dz, logw
