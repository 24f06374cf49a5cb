"""Progressive pixel sampling: a cheap first pass, neighbour contrast, then error-driven refinement.

``sampling.mode = "progressive"`` spends rays where they reduce the error of what is displayed:

1. **First pass**: one sample per pixel (index 0 of the pixel's sequence); with ``min_spp`` > 1
   every pixel then takes samples up to ``min_spp`` as well.
2. **Neighbour contrast**: a pixel whose first sample differs from any of its eight
   neighbours' by more than ``threshold`` (``contrast``: mitchell or sum, as in the
   quadrant mode) gets three more samples at once.  With Sobol film samples the first
   four points of a pixel are a (0, 2, 2)-net, one per quadrant: the quadrant already
   holding the first sample is reused and three new rays fill the other three.
3. **Error-driven refinement**: rounds in which every pixel whose estimated error is
   above ``target_error`` doubles its samples (points n .. 2n-1 of its sequence, so every
   power-of-two prefix stays stratified), until the estimate is met or ``max_spp``.

The error estimate is the standard error of the mean of the pixel's *displayed*
colour ``y_c = sRGB(clip(L_c, 0, 1))``, in its worst channel -- error in what a viewer
(or FLIP) sees, so a dark pixel is not refined for noise that rounds away, nor a bright
one ignored, and an edge between two colours of equal luminance (a grey floor against a
blue sky) counts as the edge it is.  Each channel's variance is the sample variance
regularised by a prior: the variance of that channel's first-pass values over the
pixel's 3 x 3 neighbourhood, weighted as ``PRIOR_WEIGHT`` samples.  A pixel whose first
samples agree by chance in a noisy neighbourhood therefore keeps refining; a pixel in a
flat neighbourhood stops at one sample.

Tiling independence: a pixel's decisions depend only on its own samples and on the
first-pass samples of its neighbours, which every batch traces for the neighbours
outside it (a one-pixel apron); so the image is bit-identical for any tile size,
batch or worker count.  The pixel is the plain mean of its samples.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from .bluenoise import uses_mask
from .compile import CompiledScene
from .errors import RenderAborted
from .jit import njit
from .sampling import Dim, camera_keys, uniform_pair
from .sobol import DimPair, film_2d_np, sample_2d_np

PRIOR_WEIGHT = 2.0  # pseudo-samples of the neighbourhood's variance in each pixel's variance estimate
WAVEFRONT = 1 << 18  # most camera samples traced in one call of the integrator
LUMA = np.array([0.2126, 0.7152, 0.0722])
_NEIGHBOURS = np.array([(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)])


def display_srgb(x: np.ndarray) -> np.ndarray:
    """Return the sRGB encoding in [0, 1] (float64, same shape) of linear values `x` clipped to [0, 1]."""
    y = np.clip(x, 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1.0 / 2.4) - 0.055)


def display_luminance(rgb: np.ndarray) -> np.ndarray:
    """Return (n,) float64 sRGB-encoded luminance in [0, 1] of linear colours (n, 3)."""
    return display_srgb(rgb @ LUMA)


# --------------------------------------------------------------------------- bookkeeping kernels
# The per-sample bookkeeping in compiled loops: in numpy it took about half of a progressive render
# (display_srgb's clip / where / power passes, a bincount per channel and sum, the 3 x 3 variances).
# display_srgb, np.bincount and np.var above are their definitions (tests/renderer/test_progressive.py).

@njit(cache=True, inline="always")
def _display(x):
    # display_srgb of one value: the sRGB encoding of x clipped to [0, 1] (NaN as 0)
    y = x if x < 1.0 else 1.0
    if not (y > 0.0):
        y = 0.0
    if y <= 0.0031308:
        return 12.92 * y
    return 1.055 * y ** (1.0 / 2.4) - 0.055


@njit(cache=True, nogil=True, nrt=True)
def first_pass_stats(first, slots, prior, sum_y, sum_y2):
    """From the first-pass values of each pixel and its 8 neighbours, fill its prior and first sums.

    first : (m, 3) float64 linear first samples of the distinct pixels traced; slots : (P, 9) int64 rows
    of `first` holding each pixel's own sample ([:, 0]) and its neighbours'; prior : (P, 3) out, the
    variance (ddof 1) of the 9 displayed values per channel; sum_y, sum_y2 : (P, 3) out, the pixel's
    own displayed value and its square.
    """
    y = np.empty((first.shape[0], 3))  # each first sample displayed once, though up to 9 pixels read it
    for i in range(first.shape[0]):
        for c in range(3):
            y[i, c] = _display(first[i, c])
    for p in range(slots.shape[0]):
        for c in range(3):
            m = 0.0
            for j in range(9):
                m += y[slots[p, j], c]
            m /= 9.0
            ss = 0.0
            for j in range(9):
                dv = y[slots[p, j], c] - m
                ss += dv * dv
            prior[p, c] = ss / 8.0
            y0 = y[slots[p, 0], c]
            sum_y[p, c] = y0
            sum_y2[p, c] = y0 * y0


@njit(cache=True, nogil=True)
def accumulate(r, L, total, sum_y, sum_y2, scratch):
    """Add samples L (k, 3) of pixels r (k,) to the running sums of those pixels.

    total : (P, 3) linear sums; sum_y, sum_y2 : (P, 3) sums of the displayed values and their squares;
    scratch : (P, 9) float64 zeros, left zero.  Each pixel's new samples are summed in their order
    and then added to its sums, as ``total[:, c] += np.bincount(r, L[:, c], minlength=P)`` does.
    """
    for k in range(r.shape[0]):
        p = r[k]
        for c in range(3):
            v = L[k, c]
            y = _display(v)
            scratch[p, c] += v
            scratch[p, 3 + c] += y
            scratch[p, 6 + c] += y * y
    for k in range(r.shape[0]):  # a pixel's later occurrences add the zeros its first one left
        p = r[k]
        for c in range(3):
            total[p, c] += scratch[p, c]
            sum_y[p, c] += scratch[p, 3 + c]
            sum_y2[p, c] += scratch[p, 6 + c]
            scratch[p, c] = 0.0
            scratch[p, 3 + c] = 0.0
            scratch[p, 6 + c] = 0.0


@njit(cache=True, nogil=True)
def estimate_rows(rows, n, sum_y, sum_y2, prior, prior_weight, err):
    """err[p] = the standard error of pixel p's displayed colour (worst channel) for p in `rows`.

    n : (P,) samples so far; the variance per channel is the sample variance regularised by `prior`
    weighted as `prior_weight` samples (see the module docstring).
    """
    for i in range(rows.shape[0]):
        p = rows[i]
        nn = float(n[p])
        worst = 0.0
        for c in range(3):
            mean = sum_y[p, c] / nn
            dev2 = max(sum_y2[p, c] - nn * mean * mean, 0.0)
            var = (dev2 + prior_weight * prior[p, c]) / (nn - 1.0 + prior_weight)
            worst = max(worst, var)
        err[p] = math.sqrt(worst / nn)


def _trace(cs: CompiledScene, ids: np.ndarray, index: np.ndarray, stats: Counter, should_abort,
           aov: dict | None = None) -> np.ndarray:
    """Return (k, 3) radiance of sample `index` (k,) of pixels `ids` (k,) (row-major pixel indices).

    With a dict `aov`, fill it with the samples' first-hit AOVs (renderer.integrator.AOV_CHANNELS).
    """
    from .integrator import camera_rays, radiance

    s = cs.scene.sampling
    out = np.empty((len(ids), 3))
    for a in range(0, len(ids), WAVEFRONT):
        if should_abort is not None and should_abort():
            raise RenderAborted()
        pid, idx = ids[a:a + WAVEFRONT], index[a:a + WAVEFRONT]
        pk, key = camera_keys(s.seed, pid, idx)
        if uses_mask(s):
            u, v = film_2d_np(pk, idx, pid % cs.width, pid // cs.width, s.seed)
        elif s.sequence == "sobol":
            u, v = sample_2d_np(pk, idx, DimPair.FILM)
        else:
            u, v = uniform_pair(key, Dim.FILM_X, Dim.FILM_Y)
        o, d = camera_rays(cs, (pid % cs.width) + u, (pid // cs.width) + v, key, pk, idx)
        part = None if aov is None else {}
        out[a:a + WAVEFRONT] = radiance(cs, o, d, key, stats, pk, idx, part)
        if aov is not None:
            for name, arr in part.items():
                aov.setdefault(name, np.empty((len(ids),) + arr.shape[1:], arr.dtype))[a:a + WAVEFRONT] = arr
    return out


def _neighbours(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Return (P, 8) pixel indices of each pixel's neighbours (clamped at the image border)."""
    nx = np.clip(xs[:, None] + _NEIGHBOURS[None, :, 0], 0, cs.width - 1)
    ny = np.clip(ys[:, None] + _NEIGHBOURS[None, :, 1], 0, cs.height - 1)
    return ny.astype(np.int64) * cs.width + nx


def sample_progressive(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray, should_abort=None, aovs: bool = False):
    """Return (rgb (P, 3), samples (P,) int32, capped (P,) bool, stats, error (P,) float32, aov) for pixels (xs, ys).

    `error` is each pixel's final error estimate (standard error of its displayed colour, worst channel);
    `capped` marks pixels that reached ``max_spp`` with the estimate still above ``target_error``.
    `aov` is None, or with `aovs` a dict of per-pixel AOVs: ``albedo`` and ``N`` (P, 3) averaged over the
    pixel's samples, ``Z`` and ``id`` (P,) of its first sample.
    """
    from .adaptive import contrast_kernel

    s = cs.scene.sampling
    stats: Counter = Counter()
    xs = np.asarray(xs, np.int64)
    ys = np.asarray(ys, np.int64)
    P = len(xs)
    pix = ys * cs.width + xs
    nb = _neighbours(cs, xs, ys)

    # 1. first pass over the pixels and their apron: the distinct pixels in index order, from a mask of
    # the image (cheaper than np.unique), and where each pixel and neighbour sits among them
    mask = np.zeros(cs.width * cs.height, bool)
    mask[pix] = True
    mask[nb.ravel()] = True
    ids = np.flatnonzero(mask)
    slot = np.empty(len(mask), np.int64)
    slot[ids] = np.arange(len(ids))
    first_aov = {} if aovs else None
    first = _trace(cs, ids, np.zeros(len(ids), np.int64), stats, should_abort, first_aov)
    own = slot[pix]
    v0 = first[own]
    aov = None if not aovs else {"albedo": first_aov["albedo"][own], "N": first_aov["N"][own],
                                 "Z": first_aov["Z"][own], "id": first_aov["id"][own]}
    slots9 = np.ascontiguousarray(np.concatenate([own[:, None], slot[nb]], axis=1))  # (P, 9): self, neighbours
    prior = np.empty((P, 3))
    sum_y = np.empty((P, 3))  # running sums of the displayed channels and their squares
    sum_y2 = np.empty((P, 3))
    first_pass_stats(np.ascontiguousarray(first, np.float64), slots9, prior, sum_y, sum_y2)
    total = v0.copy()
    n = np.ones(P, np.int64)
    scratch = np.zeros((P, 9))

    def add_samples(rows: np.ndarray, upto: np.ndarray) -> None:
        # trace samples n[rows] .. upto-1 of pixels `rows` and add them to the running sums
        count = upto - n[rows]
        r = np.repeat(rows, count)
        start = np.repeat(np.cumsum(count) - count, count)
        idx = np.repeat(n[rows], count) + (np.arange(len(r)) - start)
        part = {} if aovs else None
        L = _trace(cs, pix[r], idx, stats, should_abort, part)
        accumulate(r, np.ascontiguousarray(L, np.float64), total, sum_y, sum_y2, scratch)
        if aovs:
            for c in range(3):
                aov["albedo"][:, c] += np.bincount(r, weights=part["albedo"][:, c], minlength=P)
                aov["N"][:, c] += np.bincount(r, weights=part["N"][:, c], minlength=P)
        n[rows] = upto

    # 2. neighbour contrast: one sample per quadrant where the first pass shows an edge or noise, and
    # min_spp everywhere
    hot = np.empty(P, bool)  # against the whole 3x3 neighbourhood
    contrast_kernel(np.ascontiguousarray(first[slots9], np.float64), np.array(s.threshold, np.float64),
                    s.contrast == "sum", hot)
    cap = int(s.max_spp)
    upto = np.where(hot, min(max(4, s.min_spp), cap), s.min_spp)
    if (upto > 1).any():
        rows = np.flatnonzero(upto > 1)
        add_samples(rows, upto[rows].astype(np.int64))

    # 3. error-driven doubling (only the pixels that took samples get a new estimate)
    err = np.empty(P)
    estimate_rows(np.arange(P), n, sum_y, sum_y2, prior, PRIOR_WEIGHT, err)
    while True:
        rows = np.flatnonzero((err > s.target_error) & (n < cap))
        if not len(rows):
            break
        add_samples(rows, np.minimum(2 * n[rows], cap))
        stats["progressive_rounds"] += 1
        estimate_rows(rows, n, sum_y, sum_y2, prior, PRIOR_WEIGHT, err)
    capped = (err > s.target_error) & (n >= cap)
    if aovs:
        aov["albedo"] /= n[:, None]
        aov["N"] /= n[:, None]
    return total / n[:, None], n.astype(np.int32), capped, stats, err.astype(np.float32), aov
