"""Owen-scrambled Sobol points: low-discrepancy 2-D samples keyed by (pixel key, sample index, dimension pair).

The first two dimensions of the Sobol sequence form a (0, 2)-sequence in base 2: every
aligned block of 2^k consecutive points is a (0, k, 2)-net, i.e. each elementary
interval [a 2^-p, (a+1) 2^-p) x [b 2^-q, (b+1) 2^-q) with p + q = k holds exactly one
point.  A render draws each pair of decisions (film x/y, lens u/v, a light's u/v, a
lobe's u/v; :class:`DimPair`) from its own 2-D sequence:

* the sample index is shuffled by a nested uniform scramble of its bits, seeded by
  the pixel and the pair, so different pairs of one sample are decorrelated while any
  2^k prefix of a pixel's samples stays an aligned block, hence a net;
* each coordinate gets a nested uniform (Owen) scramble seeded by the pixel and the
  pair, which keeps the net property and makes the points uniformly distributed
  (unbiased) while removing the sequence's structure between pixels.

The scramble is the hash-based form: reverse the bits, apply a hash in which every
output bit depends only on itself and lower input bits (additions and
multiplications by even constants modulo 2^32), reverse back.  Everything is a pure
function of (pixel key, index, pair), so samples do not depend on tiling, batching
or worker count.  Scalar njit functions serve the kernels; the numpy functions with
the same names and a ``_np`` suffix serve vectorised code and the tests.
"""

from __future__ import annotations

import numpy as np

from .jit import njit

_MASK32 = np.uint64(0xFFFFFFFF)
_INV32 = 1.0 / 4294967296.0


def _byte_tables() -> tuple[np.ndarray, np.ndarray]:
    # returns (_REV8 (256,) uint64: each byte bit-reversed, _Y_REV (4, 256) uint64: for byte position p
    # and byte value b, the bit-reversed XOR of the second Sobol dimension's direction numbers
    # v_{8p + k} over the bits k set in b)
    bits = (np.arange(256)[:, None] >> np.arange(8)) & 1  # (256, 8): bit k of each byte
    rev8 = (bits * (1 << np.arange(7, -1, -1))).sum(axis=1).astype(np.uint64)
    v = [0x80000000]
    for _ in range(31):
        v.append(v[-1] ^ (v[-1] >> 1))
    # reversing a direction number is linear over XOR: reverse once, then combine
    v_rev = np.array([int(f"{x:032b}"[::-1], 2) for x in v], np.uint64).reshape(4, 8)
    y_rev = np.zeros((4, 256), np.uint64)
    for k in range(8):
        y_rev ^= np.where(bits[:, k].astype(bool)[None, :], v_rev[:, k:k + 1], np.uint64(0))
    return rev8, np.ascontiguousarray(y_rev)


_REV8, _Y_REV = _byte_tables()


class DimPair:
    """Decision pairs with their own 2-D sequence (a light or lobe adds its index to its base)."""

    FILM = 0
    LENS = 1
    LIGHT = 2  # + light index (area lights)
    LOBE_REFLECT = 64
    LOBE_REFRACT = 65
    DEPTH = 256  # the light and lobe pairs of a hit at depth d >= 1 are its base pairs + DEPTH * d


# --------------------------------------------------------------------------- scalar (numba) versions

# _reverse32, owen_scramble and sobol_pair are the definitions; sample_2d_seeded computes their
# composition from byte tables (tests/renderer/test_sobol.py holds the two to the same bits).

@njit(cache=True, inline="always")
def _reverse32(x):
    # reverse the low 32 bits of a uint64
    x = ((x >> np.uint64(1)) & np.uint64(0x55555555)) | ((x & np.uint64(0x55555555)) << np.uint64(1))
    x = ((x >> np.uint64(2)) & np.uint64(0x33333333)) | ((x & np.uint64(0x33333333)) << np.uint64(2))
    x = ((x >> np.uint64(4)) & np.uint64(0x0F0F0F0F)) | ((x & np.uint64(0x0F0F0F0F)) << np.uint64(4))
    x = ((x >> np.uint64(8)) & np.uint64(0x00FF00FF)) | ((x & np.uint64(0x00FF00FF)) << np.uint64(8))
    x = ((x >> np.uint64(16)) & np.uint64(0x0000FFFF)) | ((x & np.uint64(0x0000FFFF)) << np.uint64(16))
    return x & _MASK32


@njit(cache=True, inline="always")
def _lower_bit_hash(x, seed):
    # a 32-bit hash whose output bit k depends only on input bits 0..k (and the seed)
    x = (x + seed) & _MASK32
    x ^= (x * np.uint64(0x6C50B47C)) & _MASK32
    x ^= (x * np.uint64(0xB82F1E52)) & _MASK32
    x ^= (x * np.uint64(0xC7AFE638)) & _MASK32
    x ^= (x * np.uint64(0x8D22F6E6)) & _MASK32
    return x


@njit(cache=True, inline="always")
def owen_scramble(x, seed):
    # nested uniform scramble of a 32-bit value: returns the scrambled 32-bit value
    return _reverse32(_lower_bit_hash(_reverse32(x), seed))


@njit(cache=True, inline="always")
def sobol_pair(i):
    # returns the first two Sobol dimensions of index i as 32-bit integers
    x0 = _reverse32(i)
    v = np.uint64(0x80000000)
    x1 = np.uint64(0)
    while i:
        if i & np.uint64(1):
            x1 ^= v
        v ^= v >> np.uint64(1)
        i >>= np.uint64(1)
    return x0, x1


@njit(cache=True, inline="always")
def _seeds(pkey, pair):
    # three 32-bit scramble seeds of a pixel's dimension pair
    h = pkey ^ ((np.uint64(pair) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15))
    h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    g = (h ^ (h >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
    g ^= g >> np.uint64(32)
    return h & _MASK32, h >> np.uint64(32), g & _MASK32


@njit(cache=True, inline="always")
def seeds(pkey, pair):
    # returns the scramble seeds (index, x, y) of a pixel's sequence for `pair` (hoist out of sample loops)
    return _seeds(pkey, pair)


@njit(cache=True, inline="always")
def _reverse32_table(x):
    # reverse the low 32 bits of a uint64 with four byte lookups (the same value as _reverse32)
    return ((_REV8[x & np.uint64(255)] << np.uint64(24))
            | (_REV8[(x >> np.uint64(8)) & np.uint64(255)] << np.uint64(16))
            | (_REV8[(x >> np.uint64(16)) & np.uint64(255)] << np.uint64(8))
            | _REV8[(x >> np.uint64(24)) & np.uint64(255)])


@njit(cache=True, inline="always")
def sample_2d_bits(index, s_idx, s_x, s_y):
    # returns (u, v) as 0.32 fixed-point uint64: point `index` of the sequence with scramble seeds (s_idx, s_x, s_y)
    # The composition owen_scramble(sobol_pair(owen_scramble(index))) with the reversals that cancel
    # left out (reverse32 is an involution) and the second dimension's bit loop, whose branches
    # mispredict on a scrambled index, replaced by byte tables: several times faster, the same bits
    # (tests/renderer/test_sobol.py compares the two).
    h = _lower_bit_hash(_reverse32_table(np.uint64(index) & _MASK32), s_idx)  # the first dimension, x0
    j = _reverse32_table(h)  # the scrambled index
    y_rev = (_Y_REV[0, j & np.uint64(255)] ^ _Y_REV[1, (j >> np.uint64(8)) & np.uint64(255)]
             ^ _Y_REV[2, (j >> np.uint64(16)) & np.uint64(255)] ^ _Y_REV[3, (j >> np.uint64(24)) & np.uint64(255)])
    u = _reverse32_table(_lower_bit_hash(j, s_x))
    v = _reverse32_table(_lower_bit_hash(y_rev, s_y))
    return u, v


@njit(cache=True, inline="always")
def sample_2d_seeded(index, s_idx, s_x, s_y):
    # returns (u, v) in [0, 1)^2: point `index` of the sequence with scramble seeds (s_idx, s_x, s_y)
    u, v = sample_2d_bits(index, s_idx, s_x, s_y)
    return float(u) * _INV32, float(v) * _INV32


@njit(cache=True, inline="always")
def sample_2d(pkey, index, pair):
    # returns (u, v) in [0, 1)^2: point `index` of the pixel's scrambled Sobol sequence for `pair`
    s_idx, s_x, s_y = _seeds(pkey, pair)
    return sample_2d_seeded(index, s_idx, s_x, s_y)


@njit(cache=True)
def _sample_2d_loop(pkey, index, pair, out):
    for k in range(pkey.shape[0]):
        out[k, 0], out[k, 1] = sample_2d(pkey[k], index[k], pair)


# --------------------------------------------------------------------------- vectorised


@njit(cache=True)
def _film_2d_loop(pkey, index, px, py, mask, ox, oy, pair, out):
    # film points: each pixel's sequence for `pair`, digitally shifted so that its point 0 is mask[py, px]
    n = mask.shape[0]
    for k in range(pkey.shape[0]):
        s_idx, s_x, s_y = _seeds(pkey[k], pair)
        u, v = sample_2d_bits(index[k], s_idx, s_x, s_y)
        u0, v0 = sample_2d_bits(0, s_idx, s_x, s_y)
        my = (py[k] + oy) % n
        mx = (px[k] + ox) % n
        out[k, 0] = float(u ^ u0 ^ np.uint64(mask[my, mx, 0])) * _INV32
        out[k, 1] = float(v ^ v0 ^ np.uint64(mask[my, mx, 1])) * _INV32


def film_2d_np(pkey: np.ndarray, index: np.ndarray, px: np.ndarray, py: np.ndarray,
               seed: int, pair: int = DimPair.FILM) -> tuple[np.ndarray, np.ndarray]:
    """Return (u, v), (n,) float64 each: points `index` (n,) of the `pair` sequences of pixels (px, py), keys `pkey`.

    Each pixel's Owen-scrambled Sobol sequence for `pair` (the film, or the lens), XORed with one
    digital shift per axis that puts its point 0 on the pixel's value of the blue-noise mask
    (renderer/bluenoise.py, read at an offset hashed from the sampling `seed` and the pair).  A digital
    shift keeps every 2^k prefix a (0, k, 2)-net, so a pixel's samples are as stratified as
    :func:`sample_2d_np`'s, while one sample per pixel gives an error with blue-noise (high-frequency)
    structure across the image.
    """
    from .bluenoise import mask_bits, seed_offset

    pkey = np.ascontiguousarray(pkey, np.uint64)
    index = np.ascontiguousarray(np.broadcast_to(index, pkey.shape), np.int64)
    px = np.ascontiguousarray(np.broadcast_to(px, pkey.shape), np.int64)
    py = np.ascontiguousarray(np.broadcast_to(py, pkey.shape), np.int64)
    ox, oy = seed_offset(seed, pair)
    out = np.empty((len(pkey), 2))
    _film_2d_loop(pkey, index, px, py, mask_bits(), ox, oy, int(pair), out)
    return out[:, 0], out[:, 1]


def sample_2d_np(pkey: np.ndarray, index: np.ndarray, pair: int) -> tuple[np.ndarray, np.ndarray]:
    """Return (u, v), (n,) float64 each: points `index` (n,) of the scrambled sequences of pixel keys `pkey` (n,)."""
    pkey = np.ascontiguousarray(pkey, np.uint64)
    index = np.ascontiguousarray(np.broadcast_to(index, pkey.shape), np.int64)
    out = np.empty((len(pkey), 2))
    _sample_2d_loop(pkey, index, int(pair), out)
    return out[:, 0], out[:, 1]
