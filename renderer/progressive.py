"""Progressive pixel sampling: a cheap first pass, neighbour contrast, then error-driven refinement.

``sampling.mode = "progressive"`` spends rays where they reduce the error of what is displayed:

1. **First pass** (:func:`first_pass`): one sample per pixel (index 0 of the pixel's sequence);
   with ``min_spp`` > 1 every pixel then takes samples up to ``min_spp`` as well.
2. **Neighbour contrast**: a pixel whose first sample differs from any of its eight
   neighbours' by more than ``threshold`` (``contrast``: mitchell or sum, as in the
   quadrant mode) gets three more samples at once.  With Sobol film samples the first
   four points of a pixel are a (0, 2, 2)-net, one per quadrant: the quadrant already
   holding the first sample is reused and three new rays fill the other three.
3. **Dilation**: a pixel next to one whose one-sample estimate is above ``target_error`` takes two
   samples at least, as Cycles dilates its unconverged mask: an estimate that came out low by chance
   beside noisy pixels does not stop its pixel at one sample.
4. **Error-driven refinement** (:func:`refine_round`, repeated): in each round every pixel whose
   estimated error is above ``target_error`` doubles its samples (points n .. 2n-1 of its sequence, so
   every power-of-two prefix stays stratified), until the estimate is met or ``max_spp``.

The error estimate is of the pixel's *displayed* colour ``sRGB(clip(mean, 0, 1))``, in its worst
channel: the expected absolute difference between what is shown and what the pixel converges to.
Error in what a viewer (or FLIP) sees, so a dark pixel is not refined for noise that rounds away, nor
a bright one ignored, and an edge between two colours of equal luminance counts as the edge it is.

* With n >= 2 samples it is the **half-buffer** estimate (Dammertz et al. 2010, as Cycles' adaptive
  sampling uses it): the difference between the displayed mean of all n samples and of the first
  ``n_half`` (the samples before the last doubling, a prefix of the pixel's Sobol sequence and so
  itself a stratified net), scaled by ``sqrt(n_half / (n - n_half))`` and by ``HALF_SCALE``.  A
  stratified estimator's error falls faster than ``1 / sqrt(n)``, and the difference of two nested
  nets follows it; a sample variance, which treats the samples as independent, does not (it
  overstated the error several times over on the seed scenes).  ``HALF_SCALE`` is measured: the median ratio
  of actual to estimated error over the seed scenes (``python -m bench calibration``).
  A half-buffer estimate that follows another (the pixel had two samples or more before its latest
  doubling) is at least the previous one times ``(n_prev / n) ** AGREE_RATE``: two consecutive rounds must
  agree before a pixel stops.  The difference of two nets is one number per channel, so at a few samples
  it comes out far below the error now and then by chance (the two halves of a glossy or translucent
  lobe's samples agreeing by luck), and a pixel that stops on such a draw keeps an error several times its
  estimate: on the translucency scene the pixels that stopped at 4 and 8 samples did, at two and three
  times the ratio that the same estimate has at a fixed sample count.  A stratified estimator's error
  falls as ``n ** -0.75`` across an edge and up to ``n ** -1.5`` on a smooth integrand, so an estimate
  that falls faster than that since the last round is taken for a lucky draw, and one that falls as the
  error does is not held up; ``AGREE_RATE`` is measured between those (``python -m bench calibration``:
  faster, and the translucent pixels stop early again; slower, and the smooth pixels of `demo` refine
  past their target).  The first half-buffer estimate has no previous one to agree with: the one-sample
  estimate measures the neighbourhood's contrast, which the pixel's own samples resolve, and would hold
  up converged edges.
* With one sample it is the spread of the pixel's first sample about the midpoints of its four pairs
  of opposite neighbours (a second difference: a linear gradient across the neighbourhood is not
  error), scaled by ``ONE_SCALE``.

Tiling independence: a pixel's first pass depends on its own samples and on the first-pass samples of
the pixels within two of it (its neighbours' contrast and one-sample estimates decide the dilation),
which every batch traces for the pixels outside it (a two-pixel apron of one sample each); after the
first pass, a pixel's rounds depend on its own samples and nothing else.  So the image is
bit-identical for any tile size, batch or worker count, and for any order of the rounds: a scheduler
that stores each tile's state and runs its rounds whenever it likes (the service's passes), or a job
continued to a tighter target or a larger ``max_spp`` from its stored state, ends with exactly the
samples a one-shot render at those settings takes, because each pixel doubles while its own estimate
is above the target and a tighter target only adds doublings after the looser one's.  The pixel is the
plain mean of its samples.

The sampler is explicit per-pixel state (:class:`PixelState`, numpy arrays only) and functions of it
and the settings, :func:`first_pass` and :func:`refine_round`, that :func:`sample_progressive` loops
over; :func:`tile_pass` runs one pass of several tiles for a scheduler that stores their states
between passes (:func:`pack_state`, :func:`unpack_state`).  There the first pass is split in two, so
that the whole frame is seen at one sample a pixel before any pixel takes a second: pass 0 is
:func:`first_samples` (steps 1's first sample and 2's test), pass 1 :func:`first_topup` (the samples
steps 1-3 add) and the rounds that fit after it, and each later pass :func:`refine_round`'s rounds.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import Callable, NamedTuple

import numpy as np

from .adaptive import channel_contrast
from .bluenoise import uses_mask
from .compile import CompiledScene
from .errors import RenderAborted
from .jit import njit
from .sampling import Dim, camera_keys, uniform_pair
from .sobol import DimPair, film_2d_np, sample_2d_np
from .stats import apportion

# Calibration of the estimates (bench/suite_calibration.py measures the median ratio of actual to
# estimated display error on the seed scenes; `python -m bench calibration` writes its section of
# bench/RESULTS.md).
HALF_SCALE = 0.7  # half-buffer difference -> expected display error
ONE_SCALE = 0.62  # one-sample neighbourhood spread -> expected display error
AGREE_RATE = 1.1  # a refined pixel's estimate falls at most as (n_prev / n) ** AGREE_RATE from one round to the next
TEX_SCALE = 0.5  # one-sample texture spread -> expected display error
QUAD_SCALE = 0.7  # an adaptive pixel's diagonal half-buffer difference -> expected display error (quadrant_errors)
WAVEFRONT = 1 << 18  # most camera samples traced in one call of the integrator
# A refinement pass (tile_pass) takes more rounds while they fit in this many samples a pixel of its tiles.  Every
# pass of a tile costs the scheduler a fixed amount (its state read and stored, its result stored and streamed),
# so fewer, fuller passes cost less; a job continued to a tighter target starts each tile with a round that holds
# what the tighter job's top-up and first round would have, which left no room at one sample a pixel and took a
# second pass for most tiles.  Measured (bench/HISTORY.md, "Fuller refinement passes" and "Cheaper tile passes"):
# at two a continue stores about half the tile passes it stored at one; at four, on demo, the continue stores one
# pass a tile (112 -> 64 at 512x512) and the tight one-shot job fewer too (208 -> 176).  A pass does not run past
# a job's time limit by more for it: the worker's `more_rounds` ends it after the round in flight.
PASS_SAMPLES = 4
LUMA = np.array([0.2126, 0.7152, 0.0722])
# a pixel's eight neighbours, in the order of the (P, 9) slot tables after the pixel itself; opposite
# neighbours are slots (1, 8), (2, 7), (3, 6), (4, 5)
_NEIGHBOURS = np.array([(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)])


def display_srgb(x: np.ndarray) -> np.ndarray:
    """Return the sRGB encoding in [0, 1] (float64, same shape) of linear values `x` clipped to [0, 1]."""
    y = np.clip(x, 0.0, 1.0)
    return np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1.0 / 2.4) - 0.055)


def display_luminance(rgb: np.ndarray) -> np.ndarray:
    """Return (n,) float64 sRGB-encoded luminance in [0, 1] of linear colours (n, 3)."""
    return display_srgb(rgb @ LUMA)


class PixelState(NamedTuple):
    """What progressive sampling knows about a set of pixels between passes (numpy arrays only).

    Attributes
    ----------
    pix : (P,) int64 row-major pixel indices, ascending
    total : (P, 3) float64 sum of the pixel's samples (linear radiance)
    half : (P, 3) float64 sum of its first ``n_half`` samples (the half-buffer)
    n : (P,) int64 samples taken: points 0 .. n-1 of the pixel's sequences
    n_half : (P,) int64 samples in `half` (0 while n is 1)
    one : (P,) float64 the one-sample error estimate from the first pass (the estimate while n is 1)
    err : (P,) float64 the current error estimate of the displayed pixel (module docstring), at 32 bits; it is
        floored by the previous round's, so it is state of its own
    near : (P,) float64 the largest one-sample estimate among the pixel's eight neighbours: while it is above
        the target the pixel takes two samples at least (the dilation; kept so that a job continued to a
        tighter target dilates as a render at it does)
    albedo, normal : (P, 3) float64 sums of the samples' first-hit albedo and normal, or None (no AOVs)
    depth : (P,) float64 and obj : (P,) int64, the first sample's depth and object, or None
    hot : (P,) bool, where the contrast test fired, while the state awaits its top-up (after
        :func:`first_samples`); None after it
    """

    pix: np.ndarray
    total: np.ndarray
    half: np.ndarray
    n: np.ndarray
    n_half: np.ndarray
    one: np.ndarray
    err: np.ndarray
    near: np.ndarray
    albedo: np.ndarray | None = None
    normal: np.ndarray | None = None
    depth: np.ndarray | None = None
    obj: np.ndarray | None = None
    hot: np.ndarray | None = None

    def copy(self) -> "PixelState":
        """Return a deep copy (every array copied)."""
        return PixelState(*(None if a is None else a.copy() for a in self))

    def take(self, rows) -> "PixelState":
        """Return the state of rows `rows` (ascending indices, so `pix` stays sorted: a copy; or a slice: a view)."""
        return PixelState(*(None if a is None else a[rows] for a in self))


# --------------------------------------------------------------------------- bookkeeping kernels
# display_srgb above is the definition of _display (tests/renderer/test_progressive.py).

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
def one_sample_errors(first, albedo, detail, slots, scale, tex_scale, out):
    """Fill out (P,) with each pixel's one-sample error estimate from its neighbourhood's first samples.

    first, albedo : (m, 3) float64 linear first samples of the distinct pixels traced and their albedo feature;
    detail : (m,) the relative spread of their diffuse texture over the footprint; slots : (P, 9) int64 rows of
    `first` holding each pixel's own sample ([:, 0]) and its neighbours' (in ``_NEIGHBOURS`` order).

    out[p] = max(scale * sqrt(max over channels of min(s, s_a)), tex_scale * t) where, over the four pairs
    (a, b) of opposite neighbours and with y the displayed values, s = sum (y_p - (y_a + y_b) / 2)^2 / 6 (for
    independent noise of variance v each term has expectation 1.5 v, and a linear gradient cancels), s_a the
    same with the midpoint predicted from the neighbours' demodulated radiance, display(albedo_p (L_a / albedo_a
    + L_b / albedo_b) / 2) (texture detail that the albedo explains is not error), and t = display(L_p (1 +
    detail_p)) - display(L_p) in the worst channel (detail that one filtered lookup hides).
    """
    m = first.shape[0]
    y = np.empty((m, 3))  # each first sample displayed once, though up to 9 pixels read it
    lit = np.empty((m, 3))  # and demodulated once
    for i in range(m):
        for c in range(3):
            y[i, c] = _display(first[i, c])
            lit[i, c] = first[i, c] / max(albedo[i, c], 0.02)
    ss = np.empty(3)
    for p in range(slots.shape[0]):
        q = slots[p, 0]
        for c in range(3):
            y0 = y[q, c]
            s = 0.0
            for k in range(1, 5):
                d = y0 - 0.5 * (y[slots[p, k], c] + y[slots[p, 9 - k], c])
                s += d * d
            ss[c] = s
        # the worst channel of min(s, s_a): a channel whose s is no larger than the worst so far cannot raise it
        # (min(s, s_a) / 6 <= s / 6), so its s_a, four sRGB encodings, is not computed; taking the channels by
        # descending s skips the most, and the result is the same to the bit
        worst = 0.0
        for _ in range(3):
            c = 0
            for cc in range(1, 3):
                if ss[cc] > ss[c]:
                    c = cc
            if not (ss[c] / 6.0 > worst):
                break
            y0 = y[q, c]
            sa = 0.0
            for k in range(1, 5):
                d = y0 - _display(albedo[q, c] * 0.5 * (lit[slots[p, k], c] + lit[slots[p, 9 - k], c]))
                sa += d * d
            worst = max(worst, min(ss[c], sa) / 6.0)
            ss[c] = -1.0
        tex = 0.0
        if detail[q] != 0.0:  # with no detail the term is display(L) - display(L), exactly 0
            for c in range(3):
                tex = max(tex, _display(first[q, c] * (1.0 + detail[q])) - y[q, c])
        out[p] = max(scale * math.sqrt(worst), tex_scale * tex)


@njit(cache=True, nogil=True)
def contrast_rows(first, slots, threshold, use_sum, hot):
    """Fill hot (P,) bool: the contrast test of renderer.adaptive.contrast_kernel over the values first[slots[p]]
    ((9, 3): a pixel's first sample and its neighbours'), read in place instead of gathered into (P, 9, 3) first.

    first : (m, 3) float64; slots : (P, 9) int64 rows of `first`; threshold : (3,) float64.
    """
    for g in range(slots.shape[0]):
        total = 0.0
        h = False
        for c in range(3):
            vmax = first[slots[g, 0], c]
            vmin = vmax
            for j in range(1, slots.shape[1]):
                v = first[slots[g, j], c]
                vmax = max(vmax, v)
                vmin = min(vmin, v)
            total, h = channel_contrast(vmax, vmin, threshold[c], use_sum, total, h)
        hot[g] = total > threshold[0] if use_sum else h


@njit(cache=True, inline="always")
def _neighbour(q, k, width, height):
    # the pixel index of pixel q's neighbour k (``_NEIGHBOURS`` order), clamped at the image border
    x = min(max(q % width + _NEIGHBOURS[k, 0], 0), width - 1)
    y = min(max(q // width + _NEIGHBOURS[k, 1], 0), height - 1)
    return y * width + x


@njit(cache=True, nogil=True, nrt=True)
def first_pass_layout(pix, width, height):
    """Return the pixels a first pass over `pix` traces and how its neighbourhood tests read them.

    pix : (P,) int64 row-major pixel indices of a `width` x `height` image, distinct, in any order.  Returns

    - ids : (m,) int64 the pixels within two of a pixel of `pix` (every pixel of the 5x5 square about it, inside
      the image), ascending: the pixels traced;
    - ring : (R,) int64 those within one (the 3x3 square), ascending: the pixels whose estimate and contrast are
      computed;
    - slots : (R, 9) int64 rows of `ids` holding each ring pixel and its eight neighbours in ``_NEIGHBOURS``
      order, clamped at the image border (a pixel stands in for its missing neighbours);
    - at : (P,) int64 the row of `ring` of each pixel of `pix` (in its order); own : (P,) int64 its row of `ids`;
    - near : (P, 8) int64 rows of `ring` of each pixel's eight neighbours, clamped as `slots`.

    Work and memory in proportion to the pixels (and one byte an image pixel), where masks of the whole image
    grown twice cost a batch of a few tiles the whole image's size.
    """
    mark = np.zeros(width * height, np.uint8)  # bit 1: traced; bit 2: in the ring
    lo, hi = height, -1
    for i in range(pix.shape[0]):
        x, y = pix[i] % width, pix[i] // width
        lo, hi = min(lo, y), max(hi, y)
        for dy in range(-2, 3):
            yy = y + dy
            if yy < 0 or yy >= height:
                continue
            for dx in range(-2, 3):
                xx = x + dx
                if xx < 0 or xx >= width:
                    continue
                bit = 3 if -1 <= dx <= 1 and -1 <= dy <= 1 else 1
                mark[yy * width + xx] |= bit
    first_q, last_q = max(lo - 2, 0) * width, min(hi + 3, height) * width
    m = 0
    r = 0
    for q in range(first_q, last_q):
        m += mark[q] & 1
        r += mark[q] >> 1
    ids = np.empty(m, np.int64)
    ring = np.empty(r, np.int64)
    slot = np.empty(width * height, np.int64)  # read only where written
    ring_slot = np.empty(width * height, np.int64)
    m = 0
    r = 0
    for q in range(first_q, last_q):
        if mark[q] & 1:
            slot[q] = m
            ids[m] = q
            m += 1
            if mark[q] & 2:
                ring_slot[q] = r
                ring[r] = q
                r += 1
    slots = np.empty((r, 9), np.int64)
    for j in range(r):
        q = ring[j]
        slots[j, 0] = slot[q]
        for k in range(8):
            slots[j, 1 + k] = slot[_neighbour(q, k, width, height)]
    P = pix.shape[0]
    at = np.empty(P, np.int64)
    own = np.empty(P, np.int64)
    near = np.empty((P, 8), np.int64)
    for i in range(P):
        q = pix[i]
        at[i] = ring_slot[q]
        own[i] = slot[q]
        for k in range(8):
            near[i, k] = ring_slot[_neighbour(q, k, width, height)]
    return ids, ring, slots, at, own, near


@njit(cache=True, nogil=True)
def accumulate(r, idx, L, h, total, half, scratch):
    """Add samples L (k, 3) with in-pixel indices idx (k,) of rows r (k,) to `total`, and to `half` too
    where idx < h[row].

    total, half : (P, 3) sums; h : (P,) int64; scratch : (P, 6) float64 zeros, left zero.  Each pixel's
    new samples are summed in their order and then added to its sums, as
    ``total[:, c] += np.bincount(r, L[:, c], minlength=P)`` does.
    """
    for k in range(r.shape[0]):
        p = r[k]
        low = idx[k] < h[p]
        for c in range(3):
            v = L[k, c]
            scratch[p, c] += v
            if low:
                scratch[p, 3 + c] += v
    for k in range(r.shape[0]):  # a pixel's later occurrences add the zeros its first one left
        p = r[k]
        for c in range(3):
            total[p, c] += scratch[p, c]
            half[p, c] += scratch[p, 3 + c]
            scratch[p, c] = 0.0
            scratch[p, 3 + c] = 0.0


@njit(cache=True, nogil=True)
def estimate_rows(rows, n, n_half, total, half, one, scale, err):
    """err[p] = the display error estimate of pixel p for p in `rows` (see the module docstring), rounded to
    float32 (the stored state holds it so: pack_state).

    n, n_half : (P,) int64; total, half : (P, 3) float64 sums of all and of the first n_half samples;
    one : (P,) the one-sample estimates (used while n < 2); scale : HALF_SCALE.  err : (P,) on entry the
    pixel's previous estimate, made at n_half samples (0 where there is none to agree with: a uniform film, the
    first pass's top-up), which floors the new one at ``err * (n_half / n) ** AGREE_RATE`` where n_half >= 2 (a
    previous half-buffer estimate; the one-sample estimate does not floor it).
    """
    for i in range(rows.shape[0]):
        p = rows[i]
        a = n_half[p]
        b = n[p]
        if b < 2 or a < 1 or a >= b:
            err[p] = one[p]
            continue
        worst = 0.0
        for c in range(3):
            d = abs(_display(total[p, c] / b) - _display(half[p, c] / a))
            worst = max(worst, d)
        e = scale * worst * math.sqrt(a / (b - a))
        if a >= 2:
            e = max(e, err[p] * (a / b) ** AGREE_RATE)
        err[p] = np.float64(np.float32(e))


def half_buffer_errors(total: np.ndarray, half: np.ndarray, n: np.ndarray, n_half: int) -> np.ndarray:
    """Return (P,) float32: the half-buffer estimate (:func:`estimate_rows`, at ``HALF_SCALE``) of pixels that
    hold n (P,) samples summing to `total` (P, 3), `n_half` of them summing to `half` (P, 3): what a uniform
    film's ``error`` is (renderer.adaptive.half_samples says which samples its half-buffer holds)."""
    P = len(n)
    err = np.zeros(P)
    estimate_rows(np.arange(P), np.asarray(n, np.int64), np.full(P, int(n_half), np.int64),
                  np.ascontiguousarray(total, np.float64), np.ascontiguousarray(half, np.float64), np.zeros(P),
                  HALF_SCALE, err)
    return err.astype(np.float32)


def quadrant_errors(rgb: np.ndarray, half: np.ndarray, scale: float | None = None) -> np.ndarray:
    """Return (P,) float32: the error estimate of an adaptive film's displayed pixels (the quadrant scheme,
    renderer/adaptive.py), in the units and meaning of this module's: ``scale * max_c |sRGB(rgb) - sRGB(half)|``
    (scale None: ``QUAD_SCALE``).

    rgb : (P, 3) the pixels' values, each the area-weighted mean of its leaf cells' samples; half : (P, 3) their
    diagonal half-buffers (renderer.adaptive.sample_adaptive): the same sums with each leaf group's mean taken from
    the samples of its two diagonal cells, (0, 0) and (1, 1), alone.

    A leaf group's four samples are one in each cell of a 2x2 stratification of its cell, so its mean is a
    stratified estimator, and the mean of its diagonal pair, one sample in each of two opposite cells, a stratified
    estimator of the same with half the samples, as the half-buffer above is a net of half the pixel's samples.
    Their difference ``(v1 + v2 - v0 - v3) / 4`` has, for independent noise of variance s^2 a sample, the variance
    s^2 / 4 of the group's mean itself (the half-buffer's ``sqrt(n_half / (n - n_half))`` is 1); it cancels a
    linear gradient across the group, and it is 0 where a group's samples agree, so a pixel whose samples all agree
    stays raw through the denoiser's blend.  A sample variance of the group would count a gradient as error and take
    stratified samples for independent ones.  ``QUAD_SCALE`` is measured as ``HALF_SCALE`` is (``python -m bench
    calibration``, at the seed scenes' classic adaptive settings).
    """
    s = QUAD_SCALE if scale is None else float(scale)
    d = np.abs(display_srgb(np.asarray(rgb, np.float64)) - display_srgb(np.asarray(half, np.float64))).max(axis=1)
    return (s * d).astype(np.float32)


def image_one_sample_errors(rgb: np.ndarray, albedo: np.ndarray) -> np.ndarray:
    """Return (h, w) float64: the one-sample estimate (:func:`one_sample_errors`, at ``ONE_SCALE``) of every pixel of
    a whole image of one sample a pixel, `rgb` (h, w, 3) linear, from its pixels and their albedo feature (h, w, 3),
    neighbours clamped at the border as in the first pass.  Without the footprint's texture detail, which the image
    does not keep (that term is zero)."""
    h, w = rgb.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    xs, ys = xs.reshape(-1), ys.reshape(-1)
    nx = np.clip(xs[:, None] + _NEIGHBOURS[None, :, 0], 0, w - 1)
    ny = np.clip(ys[:, None] + _NEIGHBOURS[None, :, 1], 0, h - 1)
    slots = np.ascontiguousarray(np.concatenate([(ys * w + xs)[:, None], ny * w + nx], axis=1), np.int64)
    out = np.empty(h * w)
    one_sample_errors(np.ascontiguousarray(rgb.reshape(-1, 3), np.float64),
                      np.ascontiguousarray(albedo.reshape(-1, 3), np.float64), np.zeros(h * w), slots, ONE_SCALE,
                      TEX_SCALE, out)
    return out.reshape(h, w)


# --------------------------------------------------------------------------- tracing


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


def _add_samples(cs: CompiledScene, st: PixelState, rows: np.ndarray, upto: np.ndarray, stats: Counter,
                 should_abort) -> None:
    """Trace samples n[rows] .. upto-1 of pixels `rows` and add them to the state's sums, in place.

    The half-buffer becomes the first ``max(upto // 2, n)`` samples: the samples the pixel had (a
    doubling's first half), plus, when it jumps further (1 -> 4 after the contrast test), the new ones
    below upto // 2.
    """
    n_old = st.n[rows]
    count = upto - n_old
    r = np.repeat(rows, count)
    start = np.repeat(np.cumsum(count) - count, count)
    idx = np.repeat(n_old, count) + (np.arange(len(r)) - start)
    aovs = st.albedo is not None
    part = {} if aovs else None
    L = _trace(cs, st.pix[r], idx, stats, should_abort, part)
    # the sums of the rows refined, as rows 0 .. k-1 of arrays of their own: a late round refines a few pixels of a
    # batch of tens of thousands, whose whole arrays it would otherwise allocate, clear and scatter into
    k = len(rows)
    local = np.repeat(np.arange(k), count)
    h = np.maximum(upto // 2, n_old)
    total = st.total[rows]
    half = total.copy()
    accumulate(local, idx, np.ascontiguousarray(L, np.float64), h, total, half, np.zeros((k, 6)))
    st.total[rows] = total.astype(np.float32)  # rounded as every round rounds them (_round_stored)
    st.half[rows] = half.astype(np.float32)
    st.n[rows] = upto
    st.n_half[rows] = h
    if aovs:
        P = len(st.pix)
        for c in range(3):
            st.albedo[:, c] += np.bincount(r, weights=part["albedo"][:, c], minlength=P)
            st.normal[:, c] += np.bincount(r, weights=part["N"][:, c], minlength=P)
        _round_stored(st, rows)


def _round_stored(st: PixelState, rows) -> None:
    # Round the sums of rows `rows` to float32, in place: the stored state keeps them at 32 bits
    # (pack_state), and a render by passes must continue from exactly what a one-shot render holds, so
    # both round at the end of every pass.  (Each round's new samples are summed in float64 first; the
    # rounding costs about 1e-7 of a sum, far below a display step.)
    for a in (st.total, st.half, st.albedo, st.normal):
        if a is not None:
            a[rows] = a[rows].astype(np.float32)


# --------------------------------------------------------------------------- the passes


def first_samples(cs: CompiledScene, pix: np.ndarray, should_abort=None,
                  aovs: bool = False) -> tuple[PixelState, Counter]:
    """Return (state, stats) after the first samples of pixels `pix` ((P,) int64 row-major indices, distinct; the
    state's rows in their order, so ascending ones give a state as PixelState describes it): pass 0 of a
    scheduler's passes, one sample a pixel.

    Traces sample 0 of the pixels and of every pixel within two of them (a two-pixel apron: nothing is
    read from outside), estimates the one-sample error of the pixels and their neighbours, and marks in
    ``hot`` the pixels whose neighbourhood's first samples differ beyond the contrast threshold.  The
    state is awaiting its top-up (:func:`first_topup`).  With `aovs` it also sums the samples' albedo and
    normal.
    """
    s = cs.scene.sampling
    stats: Counter = Counter()
    pix = np.asarray(pix, np.int64)
    P = len(pix)
    # the pixels, the ring of neighbours whose contrast and estimate decide the dilation, and the ring
    # beyond whose first samples those need (first_pass_layout)
    ids, ring, slots9, at, own, near_rows = first_pass_layout(pix, cs.width, cs.height)
    first_aov: dict = {}  # the albedo and texture detail enter the one-sample estimate
    first = np.ascontiguousarray(_trace(cs, ids, np.zeros(len(ids), np.int64), stats, should_abort, first_aov),
                                 np.float64)
    one_r = np.empty(len(ring))
    one_sample_errors(first, np.ascontiguousarray(first_aov["albedo"], np.float64),
                      np.ascontiguousarray(first_aov["detail"], np.float64), slots9, ONE_SCALE, TEX_SCALE, one_r)
    one_r = one_r.astype(np.float32).astype(np.float64)  # stored at 32 bits (_round_stored says why)
    hot_r = np.empty(len(ring), bool)  # contrast against the whole 3x3 neighbourhood
    contrast_rows(first, slots9, np.array(s.threshold, np.float64), s.contrast == "sum", hot_r)
    one = one_r[at]
    # dilation: a neighbour whose one-sample estimate is above the target gives the pixel a second sample
    near = one_r[near_rows].max(axis=1)
    st = PixelState(pix=pix, total=first[own].copy(), half=np.zeros((P, 3)), n=np.ones(P, np.int64),
                    n_half=np.zeros(P, np.int64), one=one, err=one.copy(), near=near, hot=hot_r[at])
    if aovs:
        st = st._replace(albedo=first_aov["albedo"][own].astype(np.float64), normal=first_aov["N"][own].astype(np.float64),
                         depth=first_aov["Z"][own].astype(np.float32).astype(np.float64),
                         obj=first_aov["id"][own].astype(np.int64))
    _round_stored(st, slice(None))
    return st, stats


def first_upto(st: PixelState, min_spp: int, target: float, max_spp: int) -> np.ndarray:
    """Return (P,) int64: the samples each pixel of a state awaiting its top-up holds after it: ``min_spp``,
    two beside a neighbour whose one-sample estimate is above `target` (the dilation), four where the
    contrast test fired (one sample per quadrant where the first samples show an edge or noise), at most
    `max_spp`."""
    upto = np.full(len(st.pix), int(min_spp), np.int64)
    dilated = st.near > target
    upto[dilated] = np.maximum(upto[dilated], 2)
    upto[st.hot] = np.maximum(upto[st.hot], 4)
    return np.minimum(upto, int(max_spp))


def first_topup(cs: CompiledScene, st: PixelState, target: float, max_spp: int,
                should_abort=None, own: bool = False, split: "_Split | None" = None) -> tuple[PixelState, Counter]:
    """Return (state, stats) after the top-up of a state from :func:`first_samples` (not modified): every pixel
    takes samples up to :func:`first_upto`, and those that took more than one get their half-buffer estimate.
    The first refinement pass of a scheduler's passes; what the state needs of the target is read here, so a
    job continued before its top-up dilates as a render at the new target does.  With `own` the caller gives
    up `st`: its arrays are updated in place instead of copied.  With `split` (tile_pass's, a HandOff's) the
    top-up is traced in chunks of whole tiles, and the tiles it has not reached may be given away, awaiting theirs."""
    stats: Counter = Counter()
    upto = first_upto(st, cs.scene.sampling.min_spp, target, max_spp)
    hot = st.hot
    st = (st if own else st.copy())._replace(hot=None)
    rows = np.flatnonzero(upto > 1)
    if split is not None:
        split.hot = hot  # (a tile given before its top-up awaits it still; the top-up never writes `hot`)
        split.round(cs, st, rows, lambda r: upto[r], lambda r: _topup_rows(cs, st, r, upto[r], should_abort), stats,
                    first=True)
    else:
        stats.update(_topup_rows(cs, st, rows, upto[rows], should_abort))
    return st, stats


def _topup_rows(cs: CompiledScene, st: PixelState, rows: np.ndarray, upto: np.ndarray, should_abort) -> Counter:
    # the top-up of rows `rows` (ascending) of `st`, in place: samples up to `upto` (one per row), and their first
    # estimates; return its stats
    stats: Counter = Counter()
    if len(rows):
        _add_samples(cs, st, rows, upto, stats, should_abort)
        st.err[rows] = 0.0  # no previous estimate to agree with (the module docstring says why)
        estimate_rows(rows, st.n, st.n_half, st.total, st.half, st.one, HALF_SCALE, st.err)
    return stats


def first_pass(cs: CompiledScene, pix: np.ndarray, should_abort=None, aovs: bool = False) -> tuple[PixelState, Counter]:
    """Return (state, stats) after the whole first pass of pixels `pix` ((P,) int64 row-major indices, ascending,
    distinct): :func:`first_samples`, then :func:`first_topup` at the scene's target."""
    s = cs.scene.sampling
    st, stats = first_samples(cs, pix, should_abort, aovs)
    st, more = first_topup(cs, st, s.target_error, int(s.max_spp), should_abort, own=True)
    stats.update(more)
    return st, stats


def refining(st: PixelState, target: float, max_spp: int, min_spp: int) -> np.ndarray:
    """Return (P,) bool: the pixels that may still take samples and whose estimate is above `target`, or that
    hold one sample beside a neighbour whose first pass was unconverged at `target` (the dilation); for a
    state awaiting its top-up, the pixels the top-up adds samples to."""
    if st.hot is not None:
        return first_upto(st, min_spp, target, max_spp) > st.n
    return _refines(st.err, st.n, st.near, target, max_spp)


def _refines(err: np.ndarray, n: np.ndarray, near: np.ndarray, target: float, max_spp: int) -> np.ndarray:
    # refining's test of a state past its top-up, over any rows of its fields: the estimate above the target, or one
    # sample beside a neighbour whose first pass was (the dilation), and room left below max_spp
    return ((err > target) | ((n < 2) & (near > target))) & (n < max_spp)


def next_samples(st: PixelState, target: float, max_spp: int, min_spp: int) -> int:
    """Return the camera samples the next pass of a state traces first: its top-up's, or its next round's (0: no
    pixel refines, the tile is done)."""
    if st.hot is not None:
        return int(np.maximum(first_upto(st, min_spp, target, max_spp) - st.n, 0).sum())
    return _round_samples(st, refining(st, target, max_spp, min_spp), max_spp)


def _round_upto(st: PixelState, rows, max_spp: int) -> np.ndarray:
    # the sample count rows `rows` of `st` reach in a round: each doubles, up to max_spp
    return np.minimum(2 * st.n[rows], max_spp)


def _round_samples(st: PixelState, rows, max_spp: int) -> int:
    # the camera samples a round of rows `rows` (indices or a mask) of `st` traces
    return int((_round_upto(st, rows, max_spp) - st.n[rows]).sum())


def settled_at(st: PixelState, target: float, max_spp: int) -> float:
    """Return the loosest target_error below which continuing a state that no longer refines at `target` (the same
    `max_spp`) would change it, 0.0 if none would: the largest of the estimates of the pixels that may still take
    samples (and, for those holding one sample, of the neighbour estimate that dilates them: :func:`refining`), and
    of the pixels at `max_spp` not yet capped at `target` (a tighter target shows them capped: :func:`shown`).  At a
    target at or above it nothing refines and nothing shows otherwise, so a continued job can leave the tile as it
    is and still end with the render at the new target.  The same holds for a state awaiting a top-up that adds
    nothing (no pixel is hot or below ``min_spp`` then, and its one-sample pixels refine by the same estimates)."""
    open_ = st.n < max_spp
    parts = (st.err[open_], st.near[open_ & (st.n < 2)], st.err[~open_ & (st.err <= target)])
    return float(max((p.max() for p in parts if len(p)), default=0.0))


def refine_round(cs: CompiledScene, st: PixelState, target: float, max_spp: int,
                 should_abort=None, own: bool = False) -> tuple[PixelState, Counter]:
    """Return (state, stats) after one refinement round of the pixels of `st` (which is not modified unless
    `own`: the caller gives it up, and its arrays are updated in place instead of copied): every pixel that is
    refining (:func:`refining`) doubles its samples, up to `max_spp`.  Each pixel's round depends on its own
    state alone (the module docstring says why): after a first pass at the same target it is the doubling
    the first pass's dilation already made."""
    if st.hot is not None:
        raise ValueError("a state awaiting its top-up refines by first_topup")
    rows = np.flatnonzero(refining(st, target, max_spp, cs.scene.sampling.min_spp))
    if len(rows) and not own:
        st = st.copy()
    return st, _refine_rows(cs, st, rows, max_spp, should_abort)


def _refine_rows(cs: CompiledScene, st: PixelState, rows: np.ndarray, max_spp: int, should_abort) -> Counter:
    # one round over the refining rows `rows` (ascending) of `st`, in place: their samples doubled, up to max_spp,
    # and their estimates updated; return the round's stats (none when no row refines)
    stats: Counter = Counter()
    if not len(rows):
        return stats
    _add_samples(cs, st, rows, _round_upto(st, rows, max_spp), stats, should_abort)
    estimate_rows(rows, st.n, st.n_half, st.total, st.half, st.one, HALF_SCALE, st.err)
    stats["progressive_rounds"] += 1
    return stats


def _still_refining(st: PixelState, rows: np.ndarray, target: float, max_spp: int) -> np.ndarray:
    # the rows of `rows` (ascending, the last round's) that refine in the next round, in order.  A round changes
    # only the rows it refines, so a pixel that did not refine in it does not in the next: :func:`refining` over
    # these rows is :func:`refining` over the whole state, at the cost of the rows a late round still has
    return rows[_refines(st.err[rows], st.n[rows], st.near[rows], target, max_spp)]


def max_rounds(min_spp: int, max_spp: int) -> int:
    """Return the most refinement rounds a pixel can take: doublings from min_spp (at most max_spp) to max_spp."""
    n, r = max(1, min(min_spp, max_spp)), 0
    while n < max_spp:
        n, r = min(2 * n, max_spp), r + 1
    return r


def sample_progressive(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray, should_abort=None, aovs: bool = False):
    """Return (rgb (P, 3), samples (P,) int32, capped (P,) bool, stats, error (P,) float32, aov) for pixels (xs, ys).

    `error` is each pixel's final error estimate (of its displayed colour, worst channel); `capped` marks
    pixels that reached ``max_spp`` with the estimate still above ``target_error``.  `aov` is None, or
    with `aovs` a dict of per-pixel AOVs: ``albedo`` and ``N`` (P, 3) averaged over the pixel's samples,
    ``Z`` and ``id`` (P,) of its first sample.  :func:`first_pass`, then :func:`refine_round` until no
    pixel refines.
    """
    s = cs.scene.sampling
    xs = np.asarray(xs, np.int64)
    ys = np.asarray(ys, np.int64)
    pix = ys * cs.width + xs
    order = np.argsort(pix, kind="stable")
    st, stats = first_pass(cs, pix[order], should_abort, aovs)
    # rounds until no pixel refines, in place (the state is this call's own), each reading the rows the last one
    # refined (_still_refining): the same rounds as refine_round's
    rows = np.flatnonzero(refining(st, s.target_error, int(s.max_spp), s.min_spp))
    while len(rows):
        stats.update(_refine_rows(cs, st, rows, int(s.max_spp), should_abort))
        rows = _still_refining(st, rows, s.target_error, int(s.max_spp))
    rows = np.empty(len(pix), np.int64)
    rows[order] = np.arange(len(pix))
    rgb, n, capped, err, aov = shown(st, rows, s.target_error, int(s.max_spp))
    return rgb, n, capped, stats, err, aov


def shown(st: PixelState, rows: np.ndarray, target: float, max_spp: int):
    """Return what pixels `rows` of `st` show: (rgb (R, 3) float64 means, samples (R,) int32, capped (R,) bool, error
    (R,) float32, aov dict or None), as :func:`sample_progressive` returns them."""
    n = st.n[rows]
    err = st.err[rows]
    capped = (err > target) & (n >= max_spp)
    aov = None
    if st.albedo is not None:
        aov = {"albedo": st.albedo[rows] / n[:, None], "N": st.normal[rows] / n[:, None], "Z": st.depth[rows],
               "id": st.obj[rows]}
    return st.total[rows] / n[:, None], n.astype(np.int32), capped, err.astype(np.float32), aov


# --------------------------------------------------------------------------- passes over tiles


def _concat(states: list[PixelState], join: bool = False) -> PixelState:
    # one state of every pixel of `states`, in their order (a round's pixels need not be sorted).  With `join` the
    # caller gives the states up: a field whose arrays are consecutive slices of one array (unpack_states decodes a
    # batch so) is that array's slice, not a copy
    fields = []
    for values in zip(*states):
        if values[0] is None:
            fields.append(None)
            continue
        joined = _adjacent(values) if join else None
        fields.append(np.concatenate(values) if joined is None else joined)
    return PixelState(*fields)


def _adjacent(values) -> np.ndarray | None:
    # the slice of one C-contiguous array that `values` are consecutive row slices of, in order (None if they are not)
    if len(values) == 1:
        return values[0]
    base = values[0].base
    if base is None or not base.flags.c_contiguous or base.shape[1:] != values[0].shape[1:]:
        return None
    end = start = values[0].ctypes.data
    for v in values:
        if v.base is not base or not v.flags.c_contiguous or v.ctypes.data != end:
            return None
        end += v.nbytes
    row = base.strides[0]
    first = (start - base.ctypes.data) // row
    return base[first:first + (end - start) // row]


def tile_pixels(width: int, tile) -> np.ndarray:
    """Return (h * w,) int64: the row-major pixel indices of `tile` in an image `width` pixels wide, ascending."""
    return np.add.outer(np.arange(tile.y0, tile.y1, dtype=np.int64) * width,
                        np.arange(tile.x0, tile.x1, dtype=np.int64)).reshape(-1)


class HandOff(NamedTuple):
    """How a scheduler takes tiles away from a pass in flight (:func:`tile_pass`: a top-up or a refinement pass of
    several tiles) for an idle peer to go on with: work stealing.  A top-up or a round of a pass that may split is
    traced in chunks of whole tiles (``SPLIT_SECONDS`` or so), and after each chunk but the pass's first `wanted()`
    says whether to split; if so, the tiles not yet traced in the round (or, between rounds, every tile still
    refining; a tile given before its top-up awaits it still) are split in two of about equal work, and
    ``give(indices, states, stats, share)`` receives the second part: their indices into the pass's `tiles`, their
    states as the pass leaves them (views, read during the call only), each one's share of the pass's stats so far
    (a Counter), and their share of the samples the pass has traced so far for the tiles it held until now (what a
    scheduler that times the pass attributes to them).  The pass goes on with the rest.  Each pixel's rounds are its
    own whichever pass runs them, so a given tile's later passes reach the same image."""

    wanted: Callable[[], bool]
    give: Callable[[list[int], list[PixelState], list[Counter], float], None]


# A round that may be split (HandOff) is traced in chunks of about SPLIT_SECONDS each (sized by the samples a second
# the chunks before traced, the first SPLIT_CHUNK samples): a split waits at most for a chunk, where without chunks it
# waits for the whole round, and a batch's first round can hold most of its work.  A sample's cost varies by two
# orders of magnitude between scenes (a glass sphere's paths against a diffuse floor's), so a count of samples alone
# is no bound on the wait; each chunk costs the integrator's fixed cost of a wavefront.
SPLIT_SECONDS = 0.02
SPLIT_CHUNK = 8192
# A part of a pass worth less than this much tracing (at the rate the chunks before traced) is not given away: its
# store and the peer's lease, state read and store cost about as much as it.
SPLIT_LEAST_SECONDS = 0.005


class _Split:
    # tile_pass's side of a HandOff for one group of tiles traced as one state (their rows end to end, tile j's rows
    # bounds[j]:bounds[j + 1]): how many of them the pass still holds (a prefix), the samples each held before the
    # pass, and the stats given away with the others

    def __init__(self, hand_off: HandOff, positions: list[int], bounds: np.ndarray, st: PixelState):
        self.hand_off = hand_off
        self.positions = positions  # the group's tiles' indices in tile_pass's `tiles`
        self.bounds = bounds
        self.held = len(positions)
        self.n_before = np.add.reduceat(st.n, bounds[:-1])
        self.given: Counter = Counter()
        self.chunk = SPLIT_CHUNK  # the samples of the next chunk
        self.rate = 0.0  # the samples a second the last chunk traced (0: none timed yet)
        self.hot: np.ndarray | None = None  # for a top-up: the group's `hot`, which a tile given before its own keeps

    def round(self, cs: CompiledScene, st: PixelState, rows: np.ndarray, want, trace, stats: Counter,
              first: bool) -> np.ndarray:
        # trace one round over `rows` (ascending) in chunks of whole tiles, splitting between them when the scheduler
        # wants (not before the pass's first chunk): `want(rows)` is the sample count each row reaches in it,
        # `trace(rows)` traces them and returns the stats; add those to `stats` (one round however many chunks);
        # return the rows it traced
        done, rounds = 0, 0
        while done < len(rows):
            if not (first and done == 0):
                rows = self.split(st, rows, done, want, stats)
            upto = want(rows[done:]) - st.n[rows[done:]]
            end = done + int(np.searchsorted(np.cumsum(upto), self.chunk)) + 1
            if end < len(rows):  # the chunk ends with the last tile it reaches
                end = int(np.searchsorted(rows, self.bounds[np.searchsorted(self.bounds, rows[end - 1], "right")]))
            t0 = time.perf_counter()
            more = trace(rows[done:end])
            seconds = time.perf_counter() - t0
            if seconds > 0:
                self.rate = more["camera"] / seconds
                self.chunk = int(min(max(self.rate * SPLIT_SECONDS, SPLIT_CHUNK // 2), WAVEFRONT))
            rounds = max(rounds, more.pop("progressive_rounds", 0))  # (once below: the stats given away only grow)
            stats.update(more)
            done = end
        if rounds:
            stats["progressive_rounds"] += 1
        return rows

    def split(self, st: PixelState, rows: np.ndarray, done: int, want, stats: Counter) -> np.ndarray:
        # give away about half of the work left in this round (rows[done:], the rows of whole tiles not yet traced in
        # it) if the scheduler wants it; return the round's rows kept.  A part worth less than SPLIT_LEAST_SECONDS is
        # not given, and the scheduler's wish waits for a chunk that leaves more
        if self.held < 2:
            return rows
        left = rows[done:]
        tile = np.searchsorted(self.bounds, left, side="right") - 1
        work = np.bincount(tile, weights=want(left) - st.n[left], minlength=self.held)
        cum = np.cumsum(work)
        half = cum[-1] / 2
        keep = int(np.searchsorted(cum, half)) + 1  # the shortest prefix holding half the work, or ...
        if keep > 1 and half - cum[keep - 2] < cum[keep - 1] - half:
            keep -= 1  # ... one tile less, whichever is nearer half
        keep = min(max(keep, 1), self.held - 1)
        if cum[-1] - cum[keep - 1] < self.rate * SPLIT_LEAST_SECONDS or not self.hand_off.wanted():
            return rows
        added = np.add.reduceat(st.n, self.bounds[:-1])[:self.held] - self.n_before[:self.held]
        shares = {k: apportion(v - self.given[k], added) for k, v in stats.items()}
        out = [Counter({k: v[j] for k, v in shares.items()}) for j in range(keep, self.held)]
        for c in out:
            self.given.update(c)
        given = range(keep, self.held)
        share = float(added[keep:].sum() / added.sum()) if added.sum() else 0.0
        parts = [st.take(slice(self.bounds[j], self.bounds[j + 1])) for j in given]
        if self.hot is not None:  # a top-up's tiles not reached yet: awaiting theirs
            parts = [p._replace(hot=self.hot[self.bounds[j]:self.bounds[j + 1]]) for p, j in zip(parts, given)]
        self.hand_off.give([self.positions[j] for j in given], parts, out, share)
        self.held = keep
        return rows[rows < self.bounds[keep]]


def tile_pass(cs: CompiledScene, tiles, states: list[PixelState | None], should_abort=None,
              aovs: bool = False, more_rounds=None, own: bool = False,
              hand_off: HandOff | None = None) -> tuple[list[PixelState], Counter]:
    """Return (the tiles' states after one more pass each, the batch's stats), each group traced as one
    wavefront: pass 0 (:func:`first_samples`, one sample a pixel) for the tiles whose state is None, the
    top-up (:func:`first_topup`) for those awaiting it, then as many rounds as fit after it, and for the others
    :func:`refine_round`, one round and as many more as fit, in ``PASS_SAMPLES`` samples a pixel of their tiles,
    while `more_rounds` (a callable, or None: always) says so: a scheduler whose job has run out of time ends the
    pass after the round in flight (after a top-up, before any round).  Pass 0 is the whole frame at one sample a
    pixel, as soon as it can be.  Whatever the batches, a tile's state after its first pass, and once no pixel
    refines, is the same: every pixel's rounds are its own, whichever pass runs them (how many rounds a pass takes
    depends on the batch it is in).  With `own` the
    caller gives `states` up: their arrays may be updated in place, and a group of states decoded together
    (:func:`unpack_states`) is traced without being copied end to end first.  With `hand_off` (a
    :class:`HandOff`) the scheduler may take tiles of a top-up or of a refinement pass away between chunks of their
    work; their states in the list returned are as they were given away."""
    s = cs.scene.sampling
    target, cap = s.target_error, int(s.max_spp)
    out: list[PixelState | None] = [None] * len(tiles)
    stats: Counter = Counter()
    fresh = [i for i, st in enumerate(states) if st is None]
    if fresh:
        # the tiles' pixels end to end, each tile's ascending: its state is then a slice of the batch's (a view)
        pix = [tile_pixels(cs.width, tiles[i]) for i in fresh]
        st, more = first_samples(cs, np.concatenate(pix), should_abort, aovs)
        stats.update(more)
        start = 0
        for i, p in zip(fresh, pix):
            out[i] = st.take(slice(start, start + len(p)))
            start += len(p)
    awaiting = [i for i, st in enumerate(states) if st is not None and st.hot is not None]
    later = [i for i, st in enumerate(states) if st is not None and st.hot is None]

    def split_of(group, joined):
        # the group's side of `hand_off` (None: no hand-off, or one tile)
        if hand_off is None or len(group) < 2:
            return None
        return _Split(hand_off, group, np.cumsum([0] + [len(states[i].pix) for i in group]), joined)

    steps = ((awaiting, lambda joined: _topup_pass(cs, joined, target, cap, should_abort, more_rounds,
                                                   split_of(awaiting, joined))),
             (later, lambda joined: _refinement_pass(cs, joined, target, cap, should_abort, more_rounds,
                                                     split_of(later, joined))))
    for group, step in steps:
        if not group:
            continue
        # one wavefront for the group: their states end to end (a copy, the step's own to update), each tile's
        # new state a view of its rows
        st, more = step(_concat([states[i] for i in group], join=own))
        stats.update(more)
        start = 0
        for i in group:
            k = len(states[i].pix)
            out[i] = st.take(slice(start, start + k))
            start += k
    return out, stats


def _refinement_pass(cs: CompiledScene, st: PixelState, target: float, cap: int, should_abort, more_rounds,
                     split: _Split | None = None, stats: Counter | None = None) -> tuple[PixelState, Counter]:
    # (state, stats) after a refinement pass of `st` (the group's own, refined in place): one round, and more while
    # they fit in PASS_SAMPLES samples a pixel: the late rounds, which refine a few pixels each, share a pass (one
    # store, one stream update) instead of costing one each, and no pass grows past that (a pass is what a cancel
    # and the ETA wait on).  Each round after the first reads the rows the one before refined (_still_refining),
    # not the whole group: a late round of a large batch refines a few of its pixels.  With `split`, tiles may be
    # given away within and between rounds (HandOff): the rounds go on over the rows of the tiles kept.  With
    # `stats`, the rounds follow what the pass traced first (its top-up, those stats): the first one too must fit in
    # the pass, and may be stopped by `more_rounds`
    rows = np.flatnonzero(refining(st, target, cap, cs.scene.sampling.min_spp))
    if split is not None:
        rows = rows[rows < split.bounds[split.held]]  # (tiles given away are the scheduler's now)
    after = stats is not None
    stats = Counter() if stats is None else stats
    budget = PASS_SAMPLES * len(st.pix)
    if after and ((more_rounds is not None and not more_rounds())
                  or not 0 < _round_samples(st, rows, cap) <= budget - stats["camera"]):
        return st, stats
    first = not after
    while True:
        traced = stats["camera"]
        if split is None:
            stats.update(_refine_rows(cs, st, rows, cap, should_abort))
        else:
            rows = split.round(cs, st, rows, lambda r: _round_upto(st, r, cap),
                               lambda r: _refine_rows(cs, st, r, cap, should_abort), stats, first=first)
        first = False
        if stats["camera"] == traced or (more_rounds is not None and not more_rounds()):
            break
        rows = _still_refining(st, rows, target, cap)
        upcoming = _round_samples(st, rows, cap)
        if not 0 < upcoming <= budget - stats["camera"]:
            break
    return st, stats


def _topup_pass(cs: CompiledScene, st: PixelState, target: float, cap: int, should_abort, more_rounds,
                split: _Split | None) -> tuple[PixelState, Counter]:
    # (state, stats) after the pass of a group awaiting its top-up (the group's own): the top-up, then the refinement
    # rounds that fit in the pass after it.  Those are the rounds the tile's next pass would run first; run here they
    # save most refining tiles a pass (its lease, its state read and stored, its result stored and streamed): on the
    # seed scenes at max_spp 16 nearly every tile with a top-up refined once more, in a pass of its own
    st, stats = first_topup(cs, st, target, cap, should_abort, own=True, split=split)
    if split is not None:
        split.hot = None  # (a tile given from here on has had its top-up)
    return _refinement_pass(cs, st, target, cap, should_abort, more_rounds, split, stats)


def tile_view(st: PixelState, tile, target: float, max_spp: int) -> dict:
    """Return what a tile's state shows, shaped as the tile (the fields of a renderer.tiles.TileResult but its
    stats): rgb (h, w, 3) float32, samples (h, w) int32, capped (h, w) bool, error (h, w) float32, aovs."""
    h, w = tile.height, tile.width
    rgb, n, capped, err, aov = shown(st, np.arange(len(st.pix)), target, max_spp)
    if aov is not None:
        aov = {k: v.reshape((h, w) + v.shape[1:]).astype(np.int32 if k == "id" else np.float32) for k, v in aov.items()}
    return {"rgb": rgb.astype(np.float32).reshape(h, w, 3), "samples": n.reshape(h, w), "capped": capped.reshape(h, w),
            "error": err.reshape(h, w), "aovs": aov}


_STATE_MAGIC = b"TPS2"
# The stored form of each field.  Sums, estimates and depth are held at 32 bits (every pass rounds them:
# _round_stored), so they are stored so without loss; sample counts fit 16 bits (LIMITS["max_spp"]).  `half`
# and `err` are stored for the pixels whose half-buffer holds samples (n_half > 0) only: most pixels of a loose
# target hold one sample, and there `half` is zero and `err` the one-sample estimate.  (`err` depends on the
# pixel's previous rounds, not only on the sums; a state stored before it was kept has it recomputed from the
# sums, with no previous estimate to agree with.)
_STATE_TYPES = {"total": "<f4", "half": "<f4", "n": "<u2", "n_half": "<u2", "one": "<f4", "err": "<f4", "near": "<f4",
                "albedo": "<f4", "normal": "<f4", "depth": "<f4", "obj": "<i4", "hot": "u1"}
# states stored by the previous format, read so that a job accepted before an upgrade can still be continued
_STATE_MAGIC_V1 = b"TPS1"
_STATE_TYPES_V1 = {"total": "<f8", "half": "<f8", "n": "<u2", "n_half": "<u2", "one": "<f8", "err": "<f8",
                   "near": "<f8", "albedo": "<f8", "normal": "<f8", "depth": "<f8", "obj": "<i8"}


def pack_state(st: PixelState) -> bytes:
    """Return the stored bytes of a state (every field but `pix`, which the tile it belongs to gives)."""
    import json
    import struct

    fields, parts = [], []
    for name, dtype in _STATE_TYPES.items():
        a = getattr(st, name)
        if a is None:
            continue
        if name in ("half", "err"):
            a = a[st.n_half > 0]
        a = np.ascontiguousarray(a, dtype=dtype)
        fields.append([name, list(a.shape)])
        parts.append(a.tobytes())
    head = json.dumps(fields, separators=(",", ":")).encode()
    return b"".join([_STATE_MAGIC, struct.pack("<I", len(head)), head, *parts])


def unpack_state(blob: bytes, pix: np.ndarray) -> PixelState:
    """Return the state `pack_state` stored, for pixels `pix` (its tile's, :func:`tile_pixels`)."""
    return unpack_states([blob], [pix])[0]


def _parse_state(blob: bytes, P: int) -> tuple[bool, list[tuple[str, np.dtype, tuple, int]]]:
    # (whether it is the current format, [(field, stored dtype, shape, offset)]) of a stored state of P pixels;
    # ValueError if it is not one
    import json
    import struct

    magic = bytes(blob[:4])
    if magic not in (_STATE_MAGIC, _STATE_MAGIC_V1):
        raise ValueError("not a stored progressive state")
    types = _STATE_TYPES if magic == _STATE_MAGIC else _STATE_TYPES_V1
    try:
        (n,) = struct.unpack_from("<I", blob, 4)
        off, layout = 8 + n, []
        for name, shape in json.loads(bytes(blob[8:8 + n])):
            dtype, shape = np.dtype(types[name]), tuple(shape)
            layout.append((name, dtype, shape, off))
            off += math.prod(shape) * dtype.itemsize
    except (struct.error, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"a stored state with an unreadable header ({exc})") from None
    if off > len(blob):
        raise ValueError(f"a stored state cut short ({len(blob)} of {off} bytes)")
    sizes = {name: shape[0] for name, _, shape, _ in layout}
    if sizes.get("n") != P:
        raise ValueError(f"a stored state of {sizes.get('n')} pixels for {P}")
    return magic == _STATE_MAGIC, layout


def unpack_states(blobs: list[bytes], pixs: list[np.ndarray]) -> list[PixelState]:
    """Return the states `pack_state` stored of several tiles (pixels `pixs[i]` each), as :func:`unpack_state` would.

    The tiles that store the same fields are decoded into one array per field, each tile's state a slice of it,
    in their order: consecutive slices, which :func:`tile_pass` with ``own`` traces without copying them end to end
    (a batch's states would otherwise be converted once here and copied again there).  ValueError names the first
    blob that is not a stored state."""
    parsed = []
    for i, (blob, pix) in enumerate(zip(blobs, pixs)):
        try:
            parsed.append(_parse_state(blob, len(pix)))
        except ValueError as exc:
            raise ValueError(f"state {i}: {exc}") from None
    groups: dict[tuple, list[int]] = {}
    for i, (current, layout) in enumerate(parsed):
        groups.setdefault((current, tuple(name for name, *_ in layout)), []).append(i)
    out: list[PixelState | None] = [None] * len(blobs)
    for (current, names), members in groups.items():
        sizes = [len(pixs[i]) for i in members]
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        total = int(bounds[-1])
        fields: dict[str, np.ndarray] = {}
        for name, dtype, shape, _ in parsed[members[0]][1]:
            kind = bool if name == "hot" else (np.int64 if dtype.kind in "ui" else np.float64)
            init = np.zeros if name == "half" else np.empty
            fields[name] = init((total,) + shape[1:], kind)
        refined = {}
        for k, i in enumerate(members):
            a, b = int(bounds[k]), int(bounds[k + 1])
            blob = blobs[i]
            # `half` and `err` last: in the current format they hold the rows of the pixels whose half-buffer holds
            # samples (n_half > 0), and `err` the one-sample estimate elsewhere
            for name, dtype, shape, off in sorted(parsed[i][1], key=lambda f: current and f[0] in ("half", "err")):
                src = np.frombuffer(blob, dtype, math.prod(shape), off).reshape(shape)
                if current and name in ("half", "err"):
                    rows = refined.get(k)
                    if rows is None:
                        rows = refined[k] = a + np.flatnonzero(fields["n_half"][a:b] > 0)
                    if name == "half":
                        fields["half"][rows] = src
                    else:
                        fields["err"][a:b] = fields["one"][a:b]
                        fields["err"][rows] = src
                else:
                    fields[name][a:b] = src
        if current and "err" not in fields:  # stored before `err` was: recomputed, with no previous estimate
            err = fields["one"].copy()
            rows = np.flatnonzero(fields["n_half"] > 0)
            err[rows] = 0.0
            estimate_rows(rows, fields["n"], fields["n_half"], fields["total"], fields["half"], fields["one"],
                          HALF_SCALE, err)
            fields["err"] = err
        pix = np.concatenate([np.asarray(pixs[i], np.int64) for i in members])
        for k, i in enumerate(members):
            a, b = int(bounds[k]), int(bounds[k + 1])
            out[i] = PixelState(pix=pix[a:b], **{name: v[a:b] for name, v in fields.items()})
    return out
