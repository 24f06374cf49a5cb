"""A blue-noise mask for the film samples: one sample per pixel whose error is high-frequency.

With one sample per pixel, the film position inside each pixel decides which edge and texture
detail the pixel sees.  Independent positions (white noise) give an error with as much energy at
low spatial frequencies as at high ones; positions read from a blue-noise mask, where neighbouring
pixels always differ, push that energy to the highest frequencies, where the eye (and FLIP's
contrast sensitivity filter) sees it least.  The mean error is unchanged: only its spectrum moves
(Georgiev and Fajardo 2016, "Blue-noise dithered sampling").

How the mask enters the samples (renderer/sobol.py, ``film_2d``): each pixel keeps its own
Owen-scrambled Sobol sequence for the film, and the whole sequence is XORed with one 32-bit
digital shift per axis chosen so that its first point lands on the mask value.  A digital shift of
a (0, m, 2)-net is a (0, m, 2)-net, so the pixel's first 2^m points stay stratified exactly as
before: at 4 or 16 samples the images are as good as without the mask, and at 1 sample the error
is blue (bench/RESULTS.md, ``bluenoise``).

The mask is two independent 128x128 void-and-cluster rank maps (Ulichney 1993), one per film axis,
made by :func:`generate` and stored in ``renderer/data/bluenoise128.npy`` (``python -m
renderer.bluenoise`` writes it again).  A render reads it toroidally, offset by a hash of the
sampling seed, so renders with different seeds see different masks.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from .sampling import combine, seed_key

SIZE = 128  # the mask's side in pixels; it repeats across the image
SIGMA = 1.9  # the void-and-cluster filter's standard deviation, in pixels (Ulichney's 1.5-2)
MASK_FILE = Path(__file__).with_name("data") / "bluenoise128.npy"
# film_noise "auto" is blue where pixels may keep at most this many samples (uniform spp, progressive min_spp):
# the settings where the mask lowers the seed scenes' FLIP; from 4 samples it raises it a little (the geometric
# means per setting in bench/RESULTS.md, section bluenoise)
BLUE_FILM_MAX_SPP = 2


def _energy_kernel(n: int, sigma: float) -> np.ndarray:
    # the toroidal Gaussian (n, n) centred on pixel (0, 0)
    d = np.minimum(np.arange(n), n - np.arange(n)).astype(np.float64)
    return np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2.0 * sigma * sigma))


def generate(n: int = SIZE, sigma: float = SIGMA, seed: int = 0) -> np.ndarray:
    """Return an (n, n) int64 void-and-cluster rank map: every rank 0 .. n*n - 1 exactly once.

    The first k ranks of the map are, for every k, points as evenly spread as the filter can tell:
    a threshold at any level gives a blue-noise dot pattern, so rank / (n * n) is a blue-noise mask.
    """
    rng = np.random.default_rng(seed)
    total = n * n
    g = _energy_kernel(n, sigma)

    def splat(energy: np.ndarray, i: int, sign: float) -> None:
        y, x = divmod(int(i), n)
        energy += sign * np.roll(np.roll(g, y, axis=0), x, axis=1)

    on = np.zeros(total, bool)
    on[rng.choice(total, total // 10, replace=False)] = True
    energy = np.zeros((n, n))
    for i in np.flatnonzero(on):
        splat(energy, i, 1.0)
    flat = energy.reshape(-1)
    for _ in range(total):  # relax: move the tightest cluster's point into the largest void until stable
        c = int(np.argmax(np.where(on, flat, -np.inf)))
        on[c] = False
        splat(energy, c, -1.0)
        v = int(np.argmin(np.where(on, np.inf, flat)))
        on[v] = True
        splat(energy, v, 1.0)
        if v == c:
            break
    rank = np.empty(total, np.int64)
    start = int(on.sum())
    # ranks below the initial pattern's size: remove the tightest clusters, last rank first
    kept, e = on.copy(), energy.copy()
    ef = e.reshape(-1)
    for r in range(start - 1, -1, -1):
        c = int(np.argmax(np.where(kept, ef, -np.inf)))
        kept[c] = False
        splat(e, c, -1.0)
        rank[c] = r
    # ranks from there up: fill the largest voids
    kept, e = on.copy(), energy.copy()
    ef = e.reshape(-1)
    for r in range(start, total):
        v = int(np.argmin(np.where(kept, np.inf, ef)))
        kept[v] = True
        splat(e, v, 1.0)
        rank[v] = r
    return rank.reshape(n, n)


@lru_cache(maxsize=1)
def mask_bits() -> np.ndarray:
    """Return the stored mask as (SIZE, SIZE, 2) uint32 fixed-point positions: (rank + 1/2) / SIZE² in 0.32 bits."""
    ranks = np.load(MASK_FILE)
    if ranks.shape != (SIZE, SIZE, 2):
        raise ValueError(f"{MASK_FILE}: shape {ranks.shape}, expected {(SIZE, SIZE, 2)}")
    scale = 2 ** 32 // (SIZE * SIZE)
    return np.ascontiguousarray(ranks.astype(np.uint64) * scale + scale // 2, np.uint32)


def uses_mask(sampling) -> bool:
    """Return whether a render with these `sampling` settings (a ``renderer.scene.Sampling``) shifts its film and
    lens samples to the mask: film_noise "blue", or "auto" where pixels may keep at most BLUE_FILM_MAX_SPP samples
    (uniform spp, progressive min_spp).  Never in adaptive mode (its quadrant jitter is hashed) or without Sobol."""
    if sampling.sequence != "sobol" or sampling.mode == "adaptive" or sampling.film_noise == "white":
        return False
    if sampling.film_noise == "blue":
        return True
    fewest = sampling.spp if sampling.mode == "uniform" else sampling.min_spp
    return fewest <= BLUE_FILM_MAX_SPP


@lru_cache(maxsize=256)
def seed_offset(seed: int, pair: int = 0) -> tuple[int, int]:
    """Return the (x, y) offset into the mask of decision pair `pair` (renderer.sobol.DimPair) in renders with
    sampling seed `seed` (a hash of both: seeds and pairs read different parts of the mask).

    Cached: every wavefront's film samples ask for it, and its hash of two scalars through numpy (its overflow
    guards) cost a small wavefront more than the film kernel itself."""
    h = int(combine(seed_key(seed), pair))
    return h % SIZE, (h >> 32) % SIZE


def main() -> None:
    """Write MASK_FILE: two independent rank maps (film x and film y)."""
    MASK_FILE.parent.mkdir(exist_ok=True)
    ranks = np.stack([generate(seed=1), generate(seed=2)], axis=-1).astype(np.uint16)
    np.save(MASK_FILE, ranks)
    print(f"wrote {MASK_FILE} ({ranks.shape[0]}x{ranks.shape[1]}, 2 channels)")


if __name__ == "__main__":
    main()
