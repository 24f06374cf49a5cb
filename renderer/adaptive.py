"""Pixel sampling: uniform stratified jitter, and adaptive supersampling that reuses rays.

Adaptive: the classic scheme (docs/origins.md), quadrants reusing the ray in each.  A pixel starts as one *group* of four cells
(its quadrants, level 1), each with one jittered sample.  A group whose four
samples differ by more than the contrast threshold has each of its cells split
into four sub-cells: the sample already inside a cell is kept for the sub-cell
it falls in and three new samples are traced for the other three (so every split
adds exactly three camera rays); each split cell becomes a group one level down.
Refinement stops at level ``1 + sampling.max_depth``; a group that still shows
contrast there marks its pixel *capped*.  The pixel is the area-weighted mean
of its leaf cells (a level-L cell covers 4**-L of the pixel).

Every level is one wavefront over all the groups that need it, of every pixel
passed in (the pixels of one tile, or of a batch of tiles: see
``renderer.render.render_tiles``).  Samples are identified by their cell
(level, ix, iy), so each random number, and the image, is independent of tiling
and batching; a pixel's samples are summed in a fixed order (sample index, or
level then group) whatever the batch.

The integrator (and with it numba) is imported on the first wavefront that has
something to intersect: a scene without objects or volumes sees only its
background, and never enters a stage.

With AOVs asked for (a denoised render), each pixel also gets an error estimate of its displayed colour, in
progressive sampling's units: its value against a diagonal half-buffer of its own samples
(renderer.progressive.quadrant_errors), for the denoiser's blend (renderer/denoise.py).  It adds sums, never samples.

Contrast measures: ``mitchell`` (per channel (max - min) / (max + min) against
the per-channel threshold, Mitchell 1987) and ``sum`` (the sum over channels of
max - min against threshold[0], like POV-Ray's adaptive anti-aliasing).
"""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import numpy as np

from .compile import CompiledScene
from .errors import RenderAborted
from .jit import njit
from .sampling import Dim, camera_keys, stratified_2d, uniform_pair
from .wavefront import miss_aovs


def accumulate(L: np.ndarray, idx: np.ndarray, values: np.ndarray) -> None:
    """L[idx] += values for (n,3) L with repeated indices (one bincount per channel, in index order)."""
    n = len(L)
    for c in range(L.shape[1]):
        L[:, c] += np.bincount(idx, weights=values[:, c], minlength=n)


def needs_tracing(cs: CompiledScene) -> bool:
    """Return whether a camera ray can meet anything but the background (objects or volumes)."""
    f = cs.features
    return f.triangles or f.analytic or f.volumes


def _background(cs: CompiledScene, n: int, stats: Counter) -> np.ndarray:
    # Return (n,3) radiance of n camera rays that all miss: what the integrator's miss stage adds
    # (0 + 1 * background, bit for bit), counted as one wavefront of n camera rays.
    stats["camera"] += n
    stats["wavefronts"] += 1
    return np.zeros((n, 3)) + np.array(cs.scene.background, np.float64)


def cell_id(level: np.ndarray, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
    """Return the sample id of cell (ix, iy) at `level`: unique over all levels of a pixel."""
    level = np.asarray(level, np.int64)
    base = (4 ** level - 1) // 3
    return base + np.asarray(iy, np.int64) * (1 << level) + np.asarray(ix, np.int64)


def contrast_exceeds(values: np.ndarray, threshold: np.ndarray, mode: str) -> np.ndarray:
    """Return (m,) bool: do the k samples of each group (values (m,k,3)) differ beyond the threshold?

    The numpy definition (and the path of scenes with nothing to trace); `contrast_kernel` is the
    compiled one the samplers use.
    """
    vmax = values.max(axis=1)
    vmin = values.min(axis=1)
    if mode == "sum":
        return (vmax - vmin).sum(axis=1) > threshold[0]
    denom = vmax + vmin
    c = np.where(denom > 1e-12, (vmax - vmin) / np.where(denom > 1e-12, denom, 1.0), 0.0)
    return (c > threshold[None, :]).any(axis=1)


def _group_sum(values: np.ndarray) -> np.ndarray:
    # Return (m,3) sums of each group's four samples (values (m,4,3)), added in slot order.
    return ((values[:, 0] + values[:, 1]) + values[:, 2]) + values[:, 3]


# --------------------------------------------------------------------------- compiled bookkeeping
# The refinement's per-level bookkeeping, one pass each: the same bits as contrast_exceeds, accumulate
# with _group_sum, and the numpy indexing that built the sub-groups (tests/renderer/test_adaptive.py
# holds them to it).

_SLOT_X = np.array([0, 1, 0, 1], np.int64)  # a group's four cells, in slot order: (0,0) (1,0) (0,1) (1,1)
_SLOT_Y = np.array([0, 0, 1, 1], np.int64)


@njit(cache=True, inline="always")
def channel_contrast(vmax, vmin, threshold_c, use_sum, total, hot):
    """Return (total, hot) after one channel whose values span [vmin, vmax]: the sum measure adds the range to
    `total`; the mitchell one makes `hot` true where (vmax - vmin) / (vmax + vmin) exceeds `threshold_c`."""
    if use_sum:
        return total + (vmax - vmin), hot  # numpy's sum over the 3 channels: left to right from 0
    denom = vmax + vmin
    cc = (vmax - vmin) / denom if denom > 1e-12 else 0.0
    return total, hot or cc > threshold_c


@njit(cache=True, nogil=True)
def contrast_kernel(values, threshold, use_sum, hot):
    """Fill hot (m,) bool: contrast_exceeds(values (m, k, 3), threshold (3,), "sum" if use_sum else "mitchell")."""
    m, k = values.shape[0], values.shape[1]
    for g in range(m):
        total = 0.0
        h = False
        for c in range(3):
            vmax = values[g, 0, c]
            vmin = vmax
            for j in range(1, k):
                v = values[g, j, c]
                vmax = max(vmax, v)
                vmin = min(vmin, v)
            total, h = channel_contrast(vmax, vmin, threshold[c], use_sum, total, h)
        hot[g] = total > threshold[0] if use_sum else h


@njit(cache=True, nogil=True)
def accumulate_groups(acc, pix, values, take, weight, scratch):
    """acc[pix[g]] += (((v0 + v1) + v2) + v3) * weight for the groups g with take[g]; returns nothing.

    values (m, 4, 3) float64; pix (m,) int64 rows of acc (P, 3); scratch (P, 3) float64.  Summed as
    `accumulate` does with bincount: per row in group order from 0, then added to every row of acc.
    """
    scratch[:] = 0.0
    for g in range(values.shape[0]):
        if take[g]:
            r = pix[g]
            for c in range(3):
                scratch[r, c] += (((values[g, 0, c] + values[g, 1, c]) + values[g, 2, c]) + values[g, 3, c]) * weight
    for r in range(acc.shape[0]):
        for c in range(3):
            acc[r, c] += scratch[r, c]


class SampleGroups(NamedTuple):
    """Sample groups of one level, g of them: pix (g,) int64 their pixels; ix, iy (g,) int64 the cell (at the
    group's level) of its first sample; vals (g, 4, 3) float64 the radiance of its four samples and pos
    (g, 4, 2) float64 their pixel-relative positions."""

    pix: np.ndarray
    ix: np.ndarray
    iy: np.ndarray
    vals: np.ndarray
    pos: np.ndarray


@njit(cache=True, nogil=True)
def split_groups(split, groups, res, children, grp, slot):
    """Make each cell of every split group a group one level down; returns nothing.

    split (m,) bool: which of the m SampleGroups `groups` split; res = 2**(new level).  Fills the SampleGroups
    `children`, the 4s child groups of the s split groups in order: pix, ix, iy (4s,) their pixel and cell,
    and vals (4s, 4, 3), pos (4s, 4, 2) with the parent cell's sample in the sub-cell it falls in; and grp,
    slot (3 * 4s,) the (child group, sub-cell) of every sample still to trace.
    """
    g_pix, g_ix0, g_iy0, values, pos = groups
    c_pix, c_ix, c_iy, new_vals, new_pos = children
    r = 0
    k = 0
    for g in range(split.shape[0]):
        if not split[g]:
            continue
        for q in range(4):
            cx = g_ix0[g] + _SLOT_X[q]
            cy = g_iy0[g] + _SLOT_Y[q]
            c_pix[r] = g_pix[g]
            c_ix[r] = cx
            c_iy[r] = cy
            sub_x = min(max(np.int64(np.floor(pos[g, q, 0] * res)) - 2 * cx, 0), 1)
            sub_y = min(max(np.int64(np.floor(pos[g, q, 1] * res)) - 2 * cy, 0), 1)
            old = sub_y * 2 + sub_x
            for c in range(3):
                new_vals[r, old, c] = values[g, q, c]
            new_pos[r, old, 0] = pos[g, q, 0]
            new_pos[r, old, 1] = pos[g, q, 1]
            for t in range(4):
                if t != old:
                    grp[k] = r
                    slot[k] = t
                    k += 1
            r += 1


def _trace(cs: CompiledScene, pix_x: np.ndarray, pix_y: np.ndarray, pos: np.ndarray, sample: np.ndarray,
           stats: Counter, aov: dict | None = None, keys: tuple | None = None) -> np.ndarray:
    """Return (n,3) radiance of samples at pixel-relative positions pos (n,2) of pixels (pix_x, pix_y).

    A dict `aov` is filled with the samples' first-hit AOVs (renderer.integrator.radiance); `keys` is
    the samples' (pixel keys, sample keys) (`_keys`) when the caller has them already.
    """
    if not needs_tracing(cs):
        return _background(cs, len(pix_x), stats)
    from .integrator import camera_rays, radiance

    sample = np.asarray(sample, np.int64)
    pkey, key = keys if keys is not None else _keys(cs, pix_x, pix_y, sample)
    o, d = camera_rays(cs, pix_x + pos[:, 0], pix_y + pos[:, 1], key, pkey, sample)
    return radiance(cs, o, d, key, stats, pkey, sample, aov)


def _keys(cs: CompiledScene, pix_x: np.ndarray, pix_y: np.ndarray, sample: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # the (pixel keys, sample keys), (n,) uint64 each, of samples `sample` of pixels (pix_x, pix_y)
    return camera_keys(cs.scene.sampling.seed, pix_y.astype(np.int64) * cs.width + pix_x, sample)


def _jitter(cs: CompiledScene, keys: tuple) -> tuple[np.ndarray, np.ndarray]:
    # the film jitter (jx, jy), (n,) float64 each, of samples with `keys` (`_keys`); 0.5 without jitter
    if not cs.scene.sampling.jitter:
        half = np.full(len(keys[1]), 0.5)
        return half, half
    return uniform_pair(keys[1], Dim.FILM_X, Dim.FILM_Y)


def _film_uniform(cs: CompiledScene, px, py, sample, spp: int, keys: tuple) -> tuple[np.ndarray, np.ndarray]:
    # Film positions in the pixel of uniform mode's samples `sample` of pixels (px, py): the pixel's Sobol points
    # (already stratified over all its samples; blue-noise shifted with film_noise "blue") with sequence
    # "sobol", else a jittered stratum of an spp-cell grid.
    s = cs.scene.sampling
    if s.sequence == "sobol" and s.jitter:
        from .bluenoise import uses_mask
        from .sobol import DimPair, film_2d_np, sample_2d_np

        if uses_mask(s):
            return film_2d_np(keys[0], sample, px, py, s.seed)
        return sample_2d_np(keys[0], sample, DimPair.FILM)
    jx, jy = _jitter(cs, keys)
    return stratified_2d(sample, spp, jx, jy)


# Most camera samples `sample_uniform` traces in one wavefront (it splits a pixel's spp into chunks);
# the size renderer.render.WAVEFRONT_SAMPLES gives its batches.
SAMPLE_WAVEFRONT = 1 << 14


def half_samples(sampling) -> tuple[int, bool]:
    """Return (how many, interleaved) of a uniform pixel's `spp` samples its half-buffer holds (0: no estimate).

    With Sobol film samples (``sequence`` sobol, jittered) it is the longest power-of-two prefix short of all
    of them (samples 0 .. h-1): a prefix of a pixel's Sobol sequence, itself a stratified net, as progressive
    sampling's half-buffer is the samples before its last doubling (renderer/progressive.py), so the estimate
    and its calibration (``HALF_SCALE``) are the same.  The even-indexed samples of a Sobol sequence are not
    a net (they share the first point's half of the pixel), which is why it is not those.  On the jittered
    grid (``sequence`` random, or no jitter) a prefix is the top of the pixel, so there it is the
    even-indexed strata (interleaved), which cover the pixel.
    """
    spp = int(sampling.spp)
    if spp < 2:
        return 0, False
    if sampling.sequence == "sobol" and sampling.jitter:
        return 1 << ((spp - 1).bit_length() - 1), False
    return (spp + 1) // 2, True


def sample_uniform(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray, should_abort=None, aovs: bool = False):
    """Return (rgb (P,3), samples (P,), capped (P,), stats, aov, half) for pixels (xs, ys) with `spp` samples each.

    `aov` is None, or with `aovs` a dict of per-pixel first-hit AOVs: ``albedo`` and ``N`` (P, 3) averaged
    over the pixel's samples, ``Z`` and ``id`` (P,) of its first sample.  `half` is None, or with `aovs` and
    at least two samples a pixel (P, 3) float64, the sums of each pixel's half-buffer (:func:`half_samples`),
    from which renderer.progressive.half_buffer_errors makes the per-pixel error estimate that the denoiser's
    blend needs (renderer.denoise.denoise_film).  It is kept only when AOVs are asked for (a denoised render
    asks for them), so a plain uniform render sums nothing more.
    """
    spp = cs.scene.sampling.spp
    stats: Counter = Counter()
    P = len(xs)
    acc = np.zeros((P, 3))
    aov = None
    n_half, interleaved = half_samples(cs.scene.sampling) if aovs else (0, False)
    half = np.zeros((P, 3)) if n_half else None
    if aovs:
        aov = {"albedo": np.zeros((P, 3)), "N": np.zeros((P, 3)), "Z": np.full(P, np.inf), "id": np.full(P, -1, np.int64)}
    # Chunk the samples so a wavefront stays around SAMPLE_WAVEFRONT rays.
    per = max(1, min(spp, SAMPLE_WAVEFRONT // max(P, 1)))
    for s0 in range(0, spp, per):
        if should_abort is not None and should_abort():
            raise RenderAborted()
        ids = np.arange(s0, min(spp, s0 + per))
        px = np.repeat(xs, len(ids))
        py = np.repeat(ys, len(ids))
        sid = np.tile(ids, P)
        part = {} if aovs else None
        if needs_tracing(cs):
            keys = _keys(cs, px, py, sid)
            fx, fy = _film_uniform(cs, px, py, sid, spp, keys)
            L = _trace(cs, px, py, np.stack([fx, fy], axis=1), sid, stats, part, keys)
        else:  # no film positions needed: every ray sees the background
            L = _background(cs, len(px), stats)
            if aovs:
                part.update(miss_aovs(cs.scene.background, len(px)))
        L = L.reshape(P, len(ids), 3)
        for j in range(len(ids)):  # one sample at a time: the same sum whatever the batching of samples
            acc += L[:, j]
            if half is not None and ((ids[j] % 2 == 0) if interleaved else (ids[j] < n_half)):
                half += L[:, j]
            if aovs:
                aov["albedo"] += part["albedo"].reshape(P, len(ids), 3)[:, j]
                aov["N"] += part["N"].reshape(P, len(ids), 3)[:, j]
        if aovs and s0 == 0:
            aov["Z"] = part["Z"].reshape(P, len(ids))[:, 0].copy()
            aov["id"] = part["id"].reshape(P, len(ids))[:, 0].copy()
    if aovs:
        aov["albedo"] /= spp
        aov["N"] /= spp
    return acc / spp, np.full(P, spp, np.int32), np.zeros(P, bool), stats, aov, half


def sample_background(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray, should_abort=None):
    """Return (rgb (P,3), samples (P,), capped (P,), stats) for pixels (xs, ys) of a scene with nothing to trace.

    Every camera ray sees the same background, so every pixel's samples, and sums, are those of the
    first pixel: it is sampled (uniformly or adaptively, as the scene says) and copied.
    """
    mode = cs.scene.sampling.mode
    if mode == "uniform":
        rgb, samples, capped, stats, _, _ = sample_uniform(cs, xs[:1], ys[:1], should_abort)
    elif mode == "progressive":  # one sample: no neighbour differs, and its error estimate is zero
        stats = Counter()
        rgb, samples, capped = _background(cs, 1, stats), np.ones(1, np.int32), np.zeros(1, bool)
    else:
        rgb, samples, capped, stats = sample_adaptive(cs, xs[:1], ys[:1], should_abort)
    P = len(xs)
    for k in ("camera", "splits"):
        if k in stats:
            stats[k] *= P
    return np.repeat(rgb, P, axis=0), np.repeat(samples, P), np.repeat(capped, P), stats


def sample_adaptive(cs: CompiledScene, xs: np.ndarray, ys: np.ndarray, should_abort=None, aov: dict | None = None,
                    half: np.ndarray | None = None):
    """Return (rgb (P,3), samples (P,), capped (P,), stats) for pixels (xs, ys), adaptively supersampled.

    A dict `aov` is filled with per-pixel first-hit AOVs from the four level-1 samples (the quadrants every
    pixel traces): ``albedo`` and ``N`` (P, 3) their mean, ``Z`` and ``id`` (P,) those of the first quadrant.
    Refinement samples do not enter them: the AOVs guide a denoiser, and the quadrants already cover the pixel.
    An array `half` ((P, 3) float64 zeros) is filled with each pixel's diagonal half-buffer, from which
    renderer.progressive.quadrant_errors makes its error estimate: the same area-weighted sum as the pixel's, but
    with each leaf group's mean taken from the two samples on its diagonal (cells (0, 0) and (1, 1)) alone.  It
    only adds sums: the pixel's samples and value are the same with it or without.
    """
    s = cs.scene.sampling
    thr = np.array(s.threshold, np.float64)
    max_level = 1 + s.max_depth
    stats: Counter = Counter()
    P = len(xs)
    acc = np.zeros((P, 3))
    count = np.full(P, 4, np.int64)
    capped = np.zeros(P, bool)

    # level 1: the four quadrants of every pixel
    g_pix = np.arange(P)
    pix4 = np.repeat(g_pix, 4)
    ix = np.tile(_SLOT_X, P)
    iy = np.tile(_SLOT_Y, P)
    sid = cell_id(1, ix, iy)

    def level1_pos(keys: tuple) -> np.ndarray:
        # Return (P, 4, 2) pixel-relative positions of the level-1 samples, whose keys are `keys`.
        jx, jy = _jitter(cs, keys)
        return np.stack([(ix + jx) / 2.0, (iy + jy) / 2.0], axis=1).reshape(P, 4, 2)

    part = {} if aov is not None else None
    # the bookkeeping is compiled where there is something to trace (numpy's forms otherwise: a scene
    # that is only background never loads a kernel)
    compiled = needs_tracing(cs)
    if compiled:
        keys1 = _keys(cs, xs[pix4], ys[pix4], sid)
        g_pos = level1_pos(keys1)
        vals = _trace(cs, xs[pix4], ys[pix4], g_pos.reshape(-1, 2), sid, stats, part, keys1).reshape(P, 4, 3)
    else:  # every ray sees the background: positions are only needed if a group splits
        g_pos = None
        vals = _background(cs, 4 * P, stats).reshape(P, 4, 3)
        if part is not None:
            part.update(miss_aovs(cs.scene.background, 4 * P))
    if aov is not None:
        for k in ("albedo", "N"):
            q = part[k].reshape(P, 4, 3)
            aov[k] = ((q[:, 0] + q[:, 1]) + (q[:, 2] + q[:, 3])) * 0.25
        for k in ("Z", "id"):
            aov[k] = part[k].reshape(P, 4)[:, 0].copy()
    g_ix0 = np.zeros(P, np.int64)
    g_iy0 = np.zeros(P, np.int64)
    level = 1
    use_sum = s.contrast == "sum"
    scratch = np.empty((P, 3)) if compiled else None
    while len(g_pix):
        if should_abort is not None and should_abort():
            raise RenderAborted()
        if compiled:
            vals = np.ascontiguousarray(vals, np.float64)  # a no-op: the kernels' compiled signature
            hot = np.empty(len(g_pix), bool)
            contrast_kernel(vals, thr, use_sum, hot)
        else:
            hot = contrast_exceeds(vals, thr, s.contrast)
        split = hot if level < max_level else np.zeros(len(g_pix), bool)
        if level >= max_level:
            capped[g_pix[hot]] = True
        keep = ~split
        if compiled:
            accumulate_groups(acc, g_pix, vals, keep, 0.25 ** level, scratch)
            if half is not None:  # the diagonal pair of each leaf group (slots 0 and 3), at twice a cell's weight
                diag = vals.copy()
                diag[:, 1:3] = 0.0
                accumulate_groups(half, g_pix, diag, keep, 2.0 * 0.25 ** level, scratch)
        elif keep.any():
            accumulate(acc, g_pix[keep], _group_sum(vals[keep]) * (0.25 ** level))
            if half is not None:
                accumulate(half, g_pix[keep], (vals[keep, 0] + vals[keep, 3]) * (2.0 * 0.25 ** level))
        if not split.any():  # every group is a leaf
            break
        # every cell of a split group becomes a group one level down
        if g_pos is None:
            g_pos = level1_pos(_keys(cs, xs[pix4], ys[pix4], sid))
        m = int(np.count_nonzero(split)) * 4
        nl = level + 1
        res = 1 << nl
        c_pix = np.empty(m, np.int64)
        c_ix = np.empty(m, np.int64)
        c_iy = np.empty(m, np.int64)
        new_vals = np.empty((m, 4, 3))
        new_pos = np.empty((m, 4, 2))
        grp = np.empty(3 * m, np.int64)
        slot = np.empty(3 * m, np.int64)
        split_groups(split, SampleGroups(g_pix, g_ix0, g_iy0, vals, np.ascontiguousarray(g_pos, np.float64)),
                     float(res), SampleGroups(c_pix, c_ix, c_iy, new_vals, new_pos), grp, slot)
        # the three other sub-cells of each new group get fresh samples
        nix = 2 * c_ix[grp] + _SLOT_X[slot]
        niy = 2 * c_iy[grp] + _SLOT_Y[slot]
        px, py = xs[c_pix[grp]], ys[c_pix[grp]]
        nsid = cell_id(nl, nix, niy)
        keys = _keys(cs, px, py, nsid)
        jx, jy = _jitter(cs, keys)
        npos = np.stack([(nix + jx) / res, (niy + jy) / res], axis=1)
        new_vals[grp, slot] = _trace(cs, px, py, npos, nsid, stats, keys=keys)
        new_pos[grp, slot] = npos
        count += 3 * np.bincount(c_pix, minlength=P)
        g_pix, vals, g_pos = c_pix, new_vals, new_pos
        g_ix0, g_iy0 = 2 * c_ix, 2 * c_iy
        level = nl
    stats["splits"] += int((count.sum() - 4 * P) // 3)
    return acc, count.astype(np.int32), capped, stats
