"""Counter-based random numbers, stratification and direction warps.

Every random number in a render is a pure function of (scene seed, pixel,
sample id, dimension): a ray carries a 64-bit key derived by hashing the seed,
its pixel and its sample id, and every decision along its path hashes that key
with a small integer naming the decision (`Dim`).  Children of a ray (a
reflection, the j-th lobe ray) get keys hashed from the parent's, so the whole
ray tree is reproducible whatever the tile order, tile size or process count.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_INV53 = 1.0 / float(1 << 53)


class Dim:
    """Named dimensions (decision ids) hashed with a ray key."""

    FILM_X, FILM_Y, LENS_U, LENS_V = 1, 2, 3, 4
    LIGHT_U, LIGHT_V = 5, 6  # + 16 * light index
    LOBE_U, LOBE_V = 7, 8
    VOLUME = 9
    CHILD_REFLECT, CHILD_REFRACT = 10, 11  # + 16 * lobe index
    STRATUM = 12


def mix64(x: np.ndarray) -> np.ndarray:
    """Return splitmix64's finaliser of uint64 values (a bijective avalanche hash)."""
    x = np.asarray(x, dtype=np.uint64)
    with np.errstate(over="ignore"):
        x = (x ^ (x >> _S30)) * _M1
        x = (x ^ (x >> _S27)) * _M2
    return x ^ (x >> _S31)


def combine(key: np.ndarray, value) -> np.ndarray:
    """Return hash(key, value) for uint64 keys and integer values (broadcast)."""
    v = np.asarray(value).astype(np.uint64)
    with np.errstate(over="ignore"):
        return mix64(np.asarray(key, dtype=np.uint64) ^ mix64(v * _GOLDEN + _GOLDEN))


@lru_cache(maxsize=256)
def seed_key(seed: int) -> np.uint64:
    """Return the uint64 key a scene seed's pixel keys are hashed from (cached: every wavefront asks for it)."""
    return mix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) ^ np.uint64(0x5EED5EED5EED5EED))


def pixel_keys(seed: int, pixel: np.ndarray) -> np.ndarray:
    """Return the (n,) uint64 keys of pixels (row-major indices): the seeds of their Sobol scrambles."""
    return combine(seed_key(seed), pixel)


def ray_keys(seed: int, pixel: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """Return the (n,) uint64 root keys for camera samples identified by (pixel, sample id)."""
    return combine(pixel_keys(seed, pixel), sample)


def uniform(key: np.ndarray, dim) -> np.ndarray:
    """Return (n,) float64 uniforms in [0, 1) for decision `dim` of rays with keys `key`."""
    return (combine(key, dim) >> _S11).astype(np.float64) * _INV53


# Compiled forms of the definitions above for the camera samples of every wavefront, where numpy's
# passes over the arrays, one per operation, cost several times the one compiled loop
# (renderer/sampling_kernels.py; the same bits; bench/HISTORY.md, section kernels).


def camera_keys(seed: int, pixel: np.ndarray, sample: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (pixel_keys(seed, pixel), ray_keys(seed, pixel, sample)), (n,) uint64 each, in one compiled pass."""
    from .sampling_kernels import camera_keys_loop

    pixel = np.ascontiguousarray(pixel, np.int64)
    sample = np.ascontiguousarray(np.broadcast_to(np.asarray(sample, np.int64), pixel.shape))
    pkey = np.empty(pixel.shape[0], np.uint64)
    key = np.empty(pixel.shape[0], np.uint64)
    camera_keys_loop(seed_key(seed), pixel, sample, pkey, key)
    return pkey, key


def uniform_pair(key: np.ndarray, dim_u: int, dim_v: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (uniform(key, dim_u), uniform(key, dim_v)), (n,) float64 each, in one compiled pass."""
    from .sampling_kernels import uniform_pair_loop

    key = np.ascontiguousarray(key, np.uint64)
    u = np.empty(key.shape[0])
    v = np.empty(key.shape[0])
    uniform_pair_loop(key, int(dim_u), int(dim_v), u, v)
    return u, v


# --------------------------------------------------------------------------- stratification


def grid_shape(n: int) -> tuple[int, int]:
    """Return (nx, ny) with nx * ny == n and nx the largest divisor of n not above sqrt(n)."""
    nx = int(np.floor(np.sqrt(n)))
    while n % nx:
        nx -= 1
    return n // nx, nx


def stratified_2d(index: np.ndarray, count: int, u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return jittered points in [0,1)^2: stratum `index` of a count-cell grid, jittered by (u1, u2)."""
    nx, ny = grid_shape(count)
    index = np.asarray(index)
    sx, sy = index % nx, index // nx
    return (sx + u1) / nx, (sy + u2) / ny


# --------------------------------------------------------------------------- frames and warps


def orthonormal_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (t, b), (n,3) unit vectors with (t, b, n) right-handed orthonormal (Duff et al. 2017)."""
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] * n[:, 0] * a, sign * b, -sign * n[:, 0]], axis=1)
    bb = np.stack([b, sign + n[:, 1] * n[:, 1] * a, -n[:, 1]], axis=1)
    return t, bb


def cos_sin_small(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (cos x, sin x) for |x| <= pi/4, to about 1 ulp: Taylor polynomials in Estrin's order.

    It is the kernels' function (sampling_kernels.cos_sin_poly) run on arrays, so both give the same
    bits; it is what makes the warps below cheaper than libm's cos and sin in the kernels.
    """
    from .sampling_kernels import cos_sin_poly

    return cos_sin_poly(np.asarray(x, np.float64))


def cos_sin_2pi(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (cos 2 pi u, sin 2 pi u) for u in [0, 1]: u's octant (8u is exact) picks a symmetry of
    `cos_sin_small` on the rest."""
    t = 8.0 * np.asarray(u, np.float64)
    k = t.astype(np.int64)
    odd = (k & 1).astype(np.float64)
    c, s = cos_sin_small((np.pi / 4) * (odd + (1.0 - 2.0 * odd) * (t - k)))
    swap = (((k + 1) >> 1) & 1).astype(np.float64)
    cos_sign = 1.0 - 2.0 * (((k + 2) >> 2) & 1).astype(np.float64)
    sin_sign = 1.0 - 2.0 * ((k >> 2) & 1).astype(np.float64)
    return cos_sign * ((1.0 - swap) * c + swap * s), sin_sign * ((1.0 - swap) * s + swap * c)


def phong_lobe_cos(exponent: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Return cos(theta) distributed with density proportional to cos^n (theta) on the hemisphere."""
    return np.power(np.maximum(u, 1e-300), 1.0 / (np.asarray(exponent, np.float64) + 1.0))


def sample_phong_lobe(axis: np.ndarray, exponent: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Return (n,3) unit directions with pdf (n+1)/(2 pi) cos^n(theta) about unit `axis`."""
    cos_t = phong_lobe_cos(exponent, u1)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    c, s = cos_sin_2pi(u2)
    t, b = orthonormal_basis(axis)
    return (t * (sin_t * c)[:, None] + b * (sin_t * s)[:, None] + axis * cos_t[:, None])


def seed_lobe_jitter(
    axis: np.ndarray, scale: float, exponent: np.ndarray, u1: np.ndarray, u2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Return (directions (n,3), log weights (n,)) of the ``cone_jitter`` lobe scheme (docs/origins.md).

    The classic scheme jitters the ideal direction by a random offset perpendicular to it,
    scaled by 1/scale, and weights each ray by cos^n of its angle to the ideal
    direction; the caller normalises the weights of a node's rays to sum to one
    (in log space, so a huge n keeps the ray nearest the ideal direction instead of
    underflowing every weight to zero).
    The jitter square [-1, 1]^2 is mapped onto the unit disk by Shirley's
    concentric map (area-preserving, so stratification survives), so the offset
    never exceeds 1/scale and a jittered ray never leaves the cone of half-angle
    atan(1/scale) (about 17 degrees for scale 3.25).
    """
    t, b = orthonormal_basis(axis)
    jx, jy = concentric_disk(u1, u2)
    d = axis + t * (jx / scale)[:, None] + b * (jy / scale)[:, None]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cos_t = np.clip(np.einsum("ij,ij->i", d, axis), 0.0, 1.0)
    return d, seed_log_weight(cos_t, exponent)


def seed_log_weight(cos_t: np.ndarray, exponent: np.ndarray) -> np.ndarray:
    """Return log(cos^n theta), the ``cone_jitter`` lobe weight in log space (exact for huge n, -inf at cos 0)."""
    with np.errstate(divide="ignore"):
        return np.asarray(exponent, np.float64) * np.log(np.maximum(cos_t, 0.0))


def concentric_disk(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return points (x, y) on the unit disk, area-uniform, by Shirley's concentric map."""
    a = 2.0 * u1 - 1.0
    b = 2.0 * u2 - 1.0
    use_a = np.abs(a) > np.abs(b)
    safe_a = np.where(a == 0.0, 1.0, a)
    safe_b = np.where(b == 0.0, 1.0, b)
    # the angle (pi/4) b/a from the x axis, or pi/2 - (pi/4) a/b, whose cos and sin trade places
    c, s = cos_sin_small(np.where(use_a, (np.pi / 4) * (b / safe_a), (np.pi / 4) * (a / safe_b)))
    return np.where(use_a, a * c, b * s), np.where(use_a, a * s, b * c)
