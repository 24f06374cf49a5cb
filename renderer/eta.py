"""The one estimate of a job's remaining time, from what its finished work measured.

Every view of a job (the API's ``progress.eta`` and ``progress.eta_range``, the batches endpoint, ``tessera
submit --wait`` and the browser) shows this estimate; nothing else predicts.  The functions here are pure:
they take the measurements (service/etatrack.py gathers them from a job's tile events and its film) and
return an :class:`Estimate`.  It lives in the renderer, which imports neither the service nor its queue,
so that the renderer's own command line can take its estimate from it too.

The measurements are the job's worker *batches* (the tiles a worker leased together and traced as one
wavefront): when each was stored, the worker seconds it took, the pixels it gave their first pass and the
camera samples it traced in later passes.  A batch is the unit of measurement because the worker times the
batch, not its tiles.

Tile jobs.  Tiles are rendered in a stratified order (service/tileorder.py), so the finished batches are a
spread-out sample of the image and their seconds per pixel are a fair estimate for the pixels left: the
remaining work is ``pixels left * cost per pixel`` (the ratio estimator over batches).  Its range is the
ratio estimator's +-``Z`` standard errors, with the finite-population correction (it narrows to nothing as
the last batches land).

Progressive jobs (rendered by passes).  After its first pass a pixel doubles its samples while its error
estimate is above ``target_error``, up to ``max_spp``.  A pixel's error falls as ``n ** -a``, so the remaining
samples of each pixel on the film are the doublings that bring its estimate to the target (capped by
``max_spp``); ``a`` is ``PRIOR_DECAY`` unless the pixels the job's later passes refined measure a slower one
(each tile's median of ``log(e_before / e_after) / log(n_after / n_before)``, service/results.py records them;
:func:`refinement_decay` says why a faster one is not taken).  A tile awaiting its top-up (pass 1) holds one
sample a pixel, whose one-sample estimate says little of its refinement: it takes its top-up's exact samples
and after them, per top-up sample, what the job's tiles that have had theirs took and are predicted to take
(:func:`after_topup`; ``AFTER_TOPUP``'s wide prior before ``MIN_TOPPED`` of them).  The pixels still without
their first pass are assumed to need what those with it need on average.  The remaining work is those
samples times the measured seconds per refinement sample, plus the first passes left; the range combines the
spread of the exponent, of the samples after the top-up (the prior's ends, or the spread over the tiles that
measured them), of the costs over batches and the change of pace between the halves of the batches.  A
``time_limit`` caps it: once it has run out no refinement starts, and only the first passes still missing and
the passes in flight are left.

Work to wall time: the job's workers run its batches side by side, ``P`` of them on average; ``P`` is
measured as the batches' worker seconds over the wall time from the first batch's start to the last one's
end, and the job ends ``remaining work / P`` after its last stored batch (so work in flight since then is
counted as done at the same rate).  While it runs, each worker's batch in flight is still to end: the
estimate is never below what is left of it (:attr:`Estimate.pending`, which the countdown between estimates
keeps too), so it does not count down to zero while work is leased and not stored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

#: width of the reported range in standard errors (about 95% for a normal estimate)
Z = 2.0
#: batches measured before there is an estimate: one has no spread, so no range
MIN_BATCHES = 2
#: share of a tile job's pixels measured before there is an estimate (below it the range is mostly noise)
MIN_FRACTION = 0.05
#: the decay exponent the doublings still to come are predicted at (unless the job measures a slower one:
#: refinement_decay), and its standard error: a stratified estimator's error falls as n ** -0.75 across an edge and
#: up to n ** -1.5 on a smooth integrand, a translucent lobe's nearly as 1 / sqrt(n), and the pixels left to refine
#: are the slow ones.  Replayed offline on the seed scenes (every round's film kept, target_error 0.01-0.04), the
#: samples predicted after the top-up and after the round that follows it at 0.8 were 0.68-1.29 of those taken
#: (at 0.5: 1.27-2.49; at target_error 0.02 after that round, at the exponent measured then, 0.74-0.95)
PRIOR_DECAY = 0.8
PRIOR_DECAY_SE = 0.1
#: decay exponents are kept within this range (a pixel whose estimate went to zero measures an infinite one)
DECAY_BOUNDS = (0.05, 3.0)
#: most pixels a progressive job's refinement is simulated on: a larger film is read at a power-of-two stride
#: (a stratified sample of its pixels; the estimate is re-taken every second or so while the job runs, and the
#: API shares its cores with the workers)
ETA_PIXELS = 1 << 16
#: a job by passes before MIN_TOPPED of its tiles have had their top-up (pass 1): the samples a tile takes after its
#: top-up, per sample of the top-up, until it has met its target, and the low and high ends of its range: what the
#: seed scenes take (0.19 volume to 1.2-1.65 translucency at target_error 0.02, replayed offline).  A tile awaiting its
#: top-up holds one sample a pixel, whose one-sample estimate predicts its refinement poorly (a neighbourhood's
#: contrast: its share above the target, or its excess, did not order the seed scenes by what they took), so the
#: top-up's exact samples (its tile event's `next_samples`) stand in for it, and once tiles have had their top-up
#: their half-buffer estimates measure the job's own ratio (after_topup)
AFTER_TOPUP = (0.5, 0.15, 1.8)
#: tiles that have had their top-up before their ratio of samples after it stands in for AFTER_TOPUP
MIN_TOPPED = 3
#: a job by passes before any refinement batch is measured: a refinement sample costs this share of a first-pass
#: sample's render, and the low and high ends of its range: what the seed scenes' jobs in the service measured
#: (bench/eta.py; the refinement's render seconds per sample over pass 0's per pixel).  A pass-0 sample pays for
#: its pixel's whole state (set up, estimated, stored) while a refinement pass traces several samples a pixel for
#: the same state; taken as equal, the estimates at a third of a run came out well above the time left.
REFINE_SAMPLE = (0.75, 0.35, 1.5)
#: a batch that also gave tiles their first pass (at the turn from pass 0 to pass 1) measures the refinement by
#: taking its first passes out at their measured cost; when they are more than this share of it, what is left is
#: mostly the noise of that subtraction (it measured refinement samples at no cost, and the estimate fell to zero
#: with most of the job to go), so the batch is not a refinement measurement
MIXED_FIRST_SHARE = 0.5
#: a batch in flight longer than its worker's batches take still has this share of one to go: the estimate holds
#: above zero while work is leased and not stored, rather than counting down to nothing
OVERDUE_SHARE = 0.25


@dataclass(frozen=True)
class Batch:
    """One worker batch of a job, as its tile events report it."""

    end: float  # when its results were stored (seconds, the store's clock)
    seconds: float  # worker seconds the batch took
    pixels: int  # pixels it gave their first pass
    samples: int = 0  # camera samples it traced in later (refinement) passes
    first_samples: int = 0  # camera samples of its first passes
    tiles: int = 1  # tiles (tile passes) in it
    worker: str = ""  # the worker that rendered it


@dataclass(frozen=True)
class Estimate:
    """Seconds until a job is done: the estimate and a range [low, high] that holds the actual time with
    about 95% confidence when the job's work keeps its measured cost.  `pending`: the batches in flight when it
    was made, (seconds until each is predicted to end, the least it has left while it runs) each: the job is not
    done before they are (see :func:`floor_of`)."""

    eta: float
    low: float
    high: float
    pending: tuple[tuple[float, float], ...] = ()

    def shifted(self, seconds: float) -> "Estimate":
        """The estimate `seconds` later with nothing new measured: each bound counted down, not below zero, and the
        estimate not below what the batches in flight still take."""
        pending = tuple((end - seconds, least) for end, least in self.pending)
        eta = max(self.eta - seconds, floor_of(pending))
        return Estimate(eta, min(max(self.low - seconds, 0.0), eta), max(self.high - seconds, eta), pending)

    def public(self) -> dict:
        """``{"eta": seconds, "eta_range": [low, high]}`` as the API shows it."""
        return {"eta": round(self.eta, 3), "eta_range": [round(self.low, 3), round(self.high, 3)]}


DONE = Estimate(0.0, 0.0, 0.0)


def floor_of(pending: Sequence[tuple[float, float]]) -> float:
    """The least time a running job has left for its batches in flight, (seconds until each is predicted to end,
    the least it has left while it runs) each: the last of them to end, each at least its least."""
    return max((max(end, least) for end, least in pending), default=0.0)


def _floored(est: Estimate, pending: tuple[tuple[float, float], ...]) -> Estimate:
    eta = max(est.eta, floor_of(pending))
    return Estimate(eta, min(est.low, eta), max(est.high, eta), pending)


# two-sided 95% quantiles of Student's t by degrees of freedom: a spread measured on few batches is itself
# uncertain, and the range must widen for it
_T95 = (12.71, 4.30, 3.18, 2.78, 2.57, 2.45, 2.36, 2.31, 2.26, 2.23)


def t95(df: int) -> float:
    """The two-sided 95% quantile of Student's t with `df` degrees of freedom (at least 1)."""
    df = max(int(df), 1)
    return _T95[df - 1] if df <= len(_T95) else Z + 2.4 / df


def ratio(xs: Sequence[float], ys: Sequence[float], population: float | None = None) -> tuple[float, float]:
    """Return (sum(ys) / sum(xs), its standard error) for clusters (x_i, y_i) sampled from a population whose
    xs total `population` (finite-population correction; None: infinite).  One cluster has no spread to
    measure: its standard error is taken as the ratio itself."""
    x = np.asarray(xs, float)
    y = np.asarray(ys, float)
    total = x.sum()
    if len(x) == 0 or total <= 0:
        return math.nan, math.nan
    r = float(y.sum() / total)
    n = len(x)
    if n < 2:
        return r, abs(r)
    s2 = float(((y - r * x) ** 2).sum() / (n - 1))
    fpc = 1.0 if population is None or population <= 0 else max(0.0, 1.0 - total / population)
    se = math.sqrt(fpc * s2 / n) / (total / n)
    return r, se


def overhead_per_tile(batches: Sequence[Batch]) -> float:
    """Seconds a worker spends per tile outside the timed render (leasing, loading a pass's state, packing and
    storing the result): over each worker's consecutive batches, (time between their stores - the later ones'
    render seconds) / their tiles.  The mean, not a median: the occasional long gap (a checkpoint, a busy
    machine, another job's batch) is part of what the rest of the job will take too."""
    gaps = tiles = 0.0
    for ws in _by_worker(batches).values():
        for prev, b in zip(ws, ws[1:]):
            gaps += max(b.end - prev.end - b.seconds, 0.0)
            tiles += max(b.tiles, 1)
    return gaps / tiles if tiles else 0.0


def _by_worker(batches: Sequence[Batch]) -> dict[str, list[Batch]]:
    out: dict[str, list[Batch]] = {}
    for b in sorted(batches, key=lambda b: b.end):
        out.setdefault(b.worker, []).append(b)
    return out


@dataclass(frozen=True)
class Throughput:
    """How fast a job's workers get through its work: each worker that has stored a batch of the job works on
    it at the share of its time it measured (its batches' cost, render plus `overhead` per tile, over the wall
    time from its first batch's start to its last one's end; 1 for a lone batch)."""

    workers: dict[str, tuple[float, float, float]]  # worker -> (share of its time, last store, a batch's cost)
    overhead: float  # seconds per tile outside the timed render

    @classmethod
    def of(cls, batches: Sequence[Batch]) -> "Throughput":
        o = overhead_per_tile(batches)
        workers = {}
        for w, ws in _by_worker(batches).items():
            costs = [b.seconds + o * b.tiles for b in ws]
            span = ws[-1].end - (ws[0].end - costs[0])
            share = min(sum(costs) / span, 1.0) if span > 0 else 1.0
            # a batch's cost: the median of the worker's last three (a job by passes sizes its batches by the pass:
            # its first batch is a small one, and a later pass's may cost several of pass 0's)
            workers[w] = (max(share, 1e-3), ws[-1].end, float(np.median(costs[-3:])))
        return cls(workers, o)

    def cost(self, b: Batch) -> float:
        """The batch's whole cost to its worker: render seconds plus the overhead of its tiles."""
        return b.seconds + self.overhead * b.tiles

    @property
    def batch_cost(self) -> float:
        """A typical batch's cost (the median over the workers of each one's median)."""
        return float(np.median([cost for _, _, cost in self.workers.values()])) if self.workers else 0.0

    @property
    def rate(self) -> float:
        """Work seconds done per wall second."""
        return sum(share for share, _, _ in self.workers.values()) or 1.0

    def wall(self, now: float, work: float) -> float:
        """Seconds from `now` until `work` more seconds of work are done; what each worker has done since its
        last store (at most one batch's cost: a batch is in flight) counts as done."""
        credit = sum(share * min(max(now - last, 0.0), cost) for share, last, cost in self.workers.values())
        return max((work - credit) / self.rate, 0.0)

    def pending(self, now: float, work: float) -> tuple[tuple[float, float], ...]:
        """The batches in flight at `now` of a job with `work` seconds of work left, (seconds until it is predicted
        to end, the least it has left while it runs) each: every worker that has stored a batch of the job has
        leased its next one at its last store, which costs a batch's cost (no more than the work left) and has
        run since; one that has run longer than that is overdue and has at least OVERDUE_SHARE of it to go."""
        out = []
        for _, last, cost in self.workers.values():
            c = min(cost, work) if work > 0 else cost  # (nothing left by the estimate, yet the job runs: a batch)
            out.append((c - max(now - last, 0.0), OVERDUE_SHARE * c))
        return tuple(out)


def concurrency(batches: Sequence[Batch]) -> float:
    """Work seconds the job's workers do per wall second (Throughput.rate)."""
    return Throughput.of(batches).rate if batches else 1.0


def _wall(batches: Sequence[Batch], now: float, work: float) -> float:
    return Throughput.of(batches).wall(now, work)


def _spread(mid: float, *parts: tuple[float, float]) -> tuple[float, float]:
    # combine independent sources of uncertainty, each a (low, high) of `mid`, by their relative deviations
    if mid <= 0:
        return 0.0, max((hi for _, hi in parts), default=0.0)
    down = math.sqrt(sum(max(0.0, 1 - lo / mid) ** 2 for lo, _ in parts))
    up = math.sqrt(sum(max(0.0, hi / mid - 1) ** 2 for _, hi in parts))
    return mid * max(0.0, 1 - down), mid * (1 + up)


SPATIAL_POINTS = 1024  # most tiles (or pooled cells) on either side of spatial_share's distance table


def _pooled(d: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (done, todo) pooled into the cells of a square grid of at most SPATIAL_POINTS cells over their
    centres: each cell one row at its tiles' pixel-weighted centre, with their pixels (and costs) summed."""
    both = np.concatenate([d[:, :2], t[:, :2]])
    lo = both.min(axis=0)
    side = max(float((both.max(axis=0) - lo).max()), 1.0)
    n = int(np.sqrt(SPATIAL_POINTS))
    size = side / n * (1 + 1e-9)

    def pool(a: np.ndarray) -> np.ndarray:
        cell = np.minimum(((a[:, :2] - lo) // size).astype(np.int64), n - 1)
        ids, inv = np.unique(cell[:, 1] * n + cell[:, 0], return_inverse=True)
        px = np.bincount(inv, weights=a[:, 2], minlength=len(ids))
        out = np.empty((len(ids), a.shape[1]))
        w = np.maximum(px, 1e-12)
        out[:, 0] = np.bincount(inv, weights=a[:, 0] * a[:, 2], minlength=len(ids)) / w
        out[:, 1] = np.bincount(inv, weights=a[:, 1] * a[:, 2], minlength=len(ids)) / w
        out[:, 2] = px
        for c in range(3, a.shape[1]):
            out[:, c] = np.bincount(inv, weights=a[:, c], minlength=len(ids))
        return out

    return pool(d), pool(t)


def spatial_share(done: Sequence[tuple[float, float, float, float]], todo: Sequence[tuple[float, float, float]],
                  k: int = 4) -> float:
    """The cost of the tiles `todo` (centre x, y, pixels) relative to `done`'s (centre x, y, pixels, cost): each
    tile left costs per pixel the inverse-distance mean of its `k` nearest finished tiles', so the share
    follows where the expensive part of the image is when the finished tiles do not sample it evenly (the
    stratified order of a grid that is not a power of two visits its edges early).  The return value is
    (predicted cost of `todo`) / (cost of `done`) * (pixels of `done`) / (pixels of `todo`): 1 when cost is
    spread evenly."""
    if not done or not todo:
        return 1.0
    d = np.asarray(done, float)
    t = np.asarray(todo, float)
    if len(d) > SPATIAL_POINTS or len(t) > SPATIAL_POINTS:
        # a large job: the distance table would be (tiles left) x (tiles done), gigabytes for 65,536 tiles, so the
        # tiles are first pooled into cells of a grid of at most SPATIAL_POINTS, each a tile at its pixels' centre
        d, t = _pooled(d, t)
    cpp = d[:, 3] / np.maximum(d[:, 2], 1)
    dist = np.hypot(t[:, None, 0] - d[None, :, 0], t[:, None, 1] - d[None, :, 1])
    k = min(k, len(d))
    near = np.argsort(dist, axis=1)[:, :k]
    w = 1.0 / (np.take_along_axis(dist, near, axis=1) + 1e-9)
    pred = (cpp[near] * w).sum(axis=1) / w.sum(axis=1)
    mean = d[:, 3].sum() / max(d[:, 2].sum(), 1)
    if mean <= 0:
        return 1.0
    return float((pred * t[:, 2]).sum() / max(t[:, 2].sum(), 1) / mean)


def tile_job(batches: Sequence[Batch], total_pixels: int, done_pixels: int, now: float,
             tiles_left: int | None = None, layout: tuple[list, list] | None = None) -> Estimate | None:
    """The remaining time of a tile job that has stored `batches` (covering `done_pixels` of `total_pixels`),
    at time `now`, with `tiles_left` tiles to go (each with the measured overhead per tile; None: as many per
    pixel as so far); `layout` the finished tiles (centre x, y, pixels, cost) and those left (centre x, y,
    pixels), to follow where the cost is (:func:`spatial_share`); None before two batches."""
    batches = [b for b in batches if b.pixels > 0]
    if done_pixels >= total_pixels:
        return DONE
    if len(batches) < MIN_BATCHES or done_pixels < MIN_FRACTION * total_pixels:
        return None
    left = total_pixels - done_pixels
    tp = Throughput.of(batches)
    if tiles_left is None:
        tiles_left = left * sum(b.tiles for b in batches) / max(sum(b.pixels for b in batches), 1)
    # a batch costs its worker something whatever its size (its wavefront's set-up) and then per pixel: with
    # three batches of different sizes or more, render seconds = per_batch + c * pixels is fitted, and the
    # batches still to come are taken at the median size of those so far; the per-pixel cost over the
    # stratified sample is then the ratio estimator of what the fit leaves per pixel
    px = np.array([b.pixels for b in batches], float)
    sec = np.array([b.seconds for b in batches], float)
    per_batch = 0.0
    if len(batches) >= 3 and np.ptp(px) > 0.2 * px.mean():
        (k0, k1), *_ = np.linalg.lstsq(np.stack([np.ones_like(px), px], axis=1), sec, rcond=None)
        if 0 < k0 < sec.min() and k1 > 0:  # a batch's set-up is at most what the cheapest batch took
            per_batch = float(k0)
    c, se = ratio(px, sec - per_batch, total_pixels)
    if layout is not None:
        share = spatial_share(*layout)
        c, se = c * share, se * share
    fixed = tiles_left * tp.overhead + per_batch * left / float(np.median(px))
    at = lambda cost: tp.wall(now, left * max(cost, 0.0) + fixed)  # noqa: E731
    mid = at(c)
    k = t95(len(batches) - 1)
    # the pace changed by `d` between the halves of the batches: one draw of how much it may change again, so
    # the range takes Z of it
    d = Z * drift(batches)
    lo, hi = _spread(mid, (at(c - k * se), at(c + k * se)), (mid * (1 - d), mid * (1 + d)))
    # while the job runs its batches in flight are still to finish: the range reaches at least one batch, and the
    # estimate does not fall below what they still take
    est = Estimate(mid, min(lo, mid), max(hi, mid, tp.batch_cost))
    return _floored(est, tp.pending(now, left * max(c, 0.0) + fixed))


def drift(batches: Sequence[Batch], amount=lambda b: b.pixels) -> float:
    """How much the job's pace (pixels per wall second, or another `amount` of each batch's work) changed between
    the earlier and the later half of its batches, relative to its mean: the machine's load, or the image's
    content, may move it as much again before the end (0 with fewer than four batches)."""
    if len(batches) < 4:
        return 0.0
    bs = sorted(batches, key=lambda b: b.end)
    half = len(bs) // 2
    rates = []
    for part, before in ((bs[:half], None), (bs[half:], bs[half - 1])):
        start = before.end if before is not None else min(b.end - b.seconds for b in part)
        span = part[-1].end - start
        if span <= 0:
            return 0.0
        rates.append(sum(amount(b) for b in part) / span)
    mean = (rates[0] + rates[1]) / 2
    return abs(rates[1] - rates[0]) / mean if mean > 0 else 0.0


def decay_exponent(observations: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """(the exponent `a` of a pixel's error estimate ~ n ** -a, its standard error) from per-tile
    observations (weight: pixels observed, the tile's median exponent); the prior without any."""
    obs = [(w, min(max(a, DECAY_BOUNDS[0]), DECAY_BOUNDS[1])) for w, a in observations if w > 0 and math.isfinite(a)]
    if not obs:
        return PRIOR_DECAY, PRIOR_DECAY_SE
    w = np.array([o[0] for o in obs], float)
    a = np.array([o[1] for o in obs], float)
    mean = float((w * a).sum() / w.sum())
    if len(obs) < 3:  # too few tiles to measure a spread: the prior's
        return mean, PRIOR_DECAY_SE
    n_eff = w.sum() ** 2 / (w ** 2).sum()
    var = float((w * (a - mean) ** 2).sum() / w.sum()) * len(obs) / (len(obs) - 1)
    return mean, math.sqrt(var / n_eff)


def refinement_decay(observations: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """(the exponent the doublings still to come are predicted at, its standard error) from the per-tile exponents
    measured so far (:func:`decay_exponent`): the measured one where it is slower than ``PRIOR_DECAY``, else the
    prior's.

    A refined pixel's estimate falls at most as ``n ** -AGREE_RATE`` (renderer/progressive.py: the floor that holds
    up a lucky draw), so the pixels that keep refining measure that rate, not their error's, and an exponent that
    fast predicts too few doublings (the estimates above the target are the ones drawn high, and their later draws
    are new ones)."""
    a, se = decay_exponent(observations)
    if a >= PRIOR_DECAY or not any(w > 0 for w, _ in observations):
        return PRIOR_DECAY, PRIOR_DECAY_SE
    return a, se


def after_topup(tiles: Sequence[tuple[float, float]]) -> tuple[float, float, int]:
    """(samples a tile takes after its top-up per sample of the top-up, its standard error, the tiles it is measured
    on) from tiles that have had their top-up, (the samples of their top-up, the samples they took beyond their
    first since and are predicted still to take) each: the ratio estimator over them.  ``AFTER_TOPUP`` (standard
    error nan) with fewer than ``MIN_TOPPED``."""
    rows = [(s, max(beyond - s, 0.0)) for s, beyond in tiles if s > 0]
    if len(rows) < MIN_TOPPED:
        return AFTER_TOPUP[0], math.nan, 0
    r, se = ratio([s for s, _ in rows], [x for _, x in rows])
    return r, se, len(rows)


class _Doublings:
    """The doublings still to come of pixels with samples `n` and error estimates `error` (any shape), for any decay
    exponent (:meth:`at`): what does not depend on the exponent is computed once (an estimate asks for three)."""

    def __init__(self, n: np.ndarray, error: np.ndarray, target: float, max_spp: int):
        n = np.asarray(n, float)
        e = np.asarray(error, float)
        self.shape, self.max_spp = n.shape, max_spp
        # the pixels that refine, and per pixel the log2 of its distance to the target and the doublings to the cap
        self.want = np.flatnonzero((e > target) & (n < max_spp) & (n > 0))
        self.n = n.reshape(-1)[self.want]
        self.log_to_target = np.log2(e.reshape(-1)[self.want] / target)
        self.to_cap = np.ceil(np.log2(max_spp / self.n) - 1e-9)

    def at(self, decay: float) -> tuple[np.ndarray, np.ndarray]:
        """Return (the doublings per pixel (int32, the pixels' shape), the samples they add at the pixels that
        refine (float64, in the order of their flat indices ``want``))."""
        to_target = np.ceil(self.log_to_target / max(decay, DECAY_BOUNDS[0]) - 1e-9)
        dw = np.clip(np.minimum(to_target, self.to_cap), 1, 16)
        d = np.zeros(self.shape, np.int32)
        d.reshape(-1)[self.want] = dw
        return d, np.minimum(self.n * np.exp2(dw), self.max_spp) - self.n

    def film(self, decay: float, weight: float, tile_size: int | None) -> tuple[np.ndarray, np.ndarray, float, int]:
        """Return, for pixels that are a film read at a stride (each standing for `weight` pixels): (the doublings
        per pixel, the samples they add per pixel, the samples they add in all, the tile passes they take)."""
        d, added = self.at(decay)
        per_pixel = np.zeros(self.shape)
        per_pixel.reshape(-1)[self.want] = added
        return d, per_pixel, float(added.sum()) * weight, tile_passes(d, tile_size) if tile_size else 0


def doublings(n: np.ndarray, error: np.ndarray, target: float, max_spp: int, decay: float) -> np.ndarray:
    """Per pixel, the doublings of its samples still to come: until its estimate, falling as ``n ** -decay``,
    is at most `target`, or it has `max_spp` (0 for a pixel with no samples yet)."""
    return _Doublings(n, error, target, max_spp).at(decay)[0]


def remaining_samples(n: np.ndarray, error: np.ndarray, target: float, max_spp: int, decay: float) -> float:
    """Camera samples the pixels (samples so far `n`, error estimate `error`) still take (see :func:`doublings`)."""
    return float(_Doublings(n, error, target, max_spp).at(decay)[1].sum())


def film_stride(shape: tuple[int, int], tile_size: int | None) -> int:
    """Return the stride (a power of two) at which a film of `shape` (h, w) is read for its refinement: the
    smallest that leaves at most ``ETA_PIXELS`` pixels, and that divides `tile_size` (so that the strided tiles
    are the film's)."""
    step = 1
    while (shape[0] * shape[1]) / (step * step) > ETA_PIXELS and (not tile_size or tile_size % (2 * step) == 0):
        step *= 2
    return step


def tile_passes(d: np.ndarray, tile_size: int) -> int:
    """Passes the tiles of an image of per-pixel doublings `d` (h, w) still take: a tile takes another pass while
    any of its pixels does."""
    h, w = d.shape
    ty, tx = -(-h // tile_size), -(-w // tile_size)
    padded = np.zeros((ty * tile_size, tx * tile_size), d.dtype)
    padded[:h, :w] = d
    return int(padded.reshape(ty, tile_size, tx, tile_size).max(axis=(1, 3)).sum())


def _refine_costs(refine: Sequence[Batch]) -> tuple[float, float, float]:
    """(render seconds per refinement sample, its standard error, render seconds per tile pass) of the refinement
    batches: a pass also costs per tile whatever it samples (its state is read, shown and written whole), so
    with three batches or more the render seconds are fitted as ``a * samples + b * tiles`` (b kept when both
    come out positive)."""
    smp = np.array([b.samples for b in refine], float)
    tiles = np.array([b.tiles for b in refine], float)
    sec = np.array([b.seconds for b in refine], float)
    per_tile = 0.0
    if len(refine) >= 3 and np.ptp(smp / np.maximum(tiles, 1)) > 0:
        (a, b), *_ = np.linalg.lstsq(np.stack([smp, tiles], axis=1), sec, rcond=None)
        if a > 0 and b > 0:
            per_tile = float(b)
    cs, ses = ratio(smp, sec - per_tile * tiles)
    if per_tile and not cs > 0:  # the fitted per-tile cost took all of it: per sample only
        per_tile = 0.0
        cs, ses = ratio(smp, sec)
    if len(refine) < MIN_BATCHES:  # one batch has no spread to measure: give or take half
        ses = 0.5 * cs
    return cs, ses, per_tile


def _tile_slices(tiles, step: int):
    # each tile's rows and columns on a film read at `step` (which divides the tile size: whole tiles)
    return [(slice(y0 // step, -(-y1 // step)), slice(x0 // step, -(-x1 // step))) for x0, y0, x1, y1, _ in tiles]


def _tile_sums(a: np.ndarray, tile_size: int, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    # the sums of `a` (h, w) over the tiles whose first rows and columns are `ys` and `xs`
    h, w = a.shape
    ty, tx = -(-h // tile_size), -(-w // tile_size)
    padded = np.zeros((ty * tile_size, tx * tile_size), float)
    padded[:h, :w] = a
    return padded.reshape(ty, tile_size, tx, tile_size).sum(axis=(1, 3))[ys // tile_size, xs // tile_size]


class TopUps(NamedTuple):
    """The tiles of a job by passes around their top-up (pass 1), (x0, y0, x1, y1, samples) each: `awaiting` it, with
    the samples it takes (their tile events' ``next_samples``), and that `had` it, with the samples it took."""

    awaiting: Sequence[tuple[int, int, int, int, int]] = ()
    had: Sequence[tuple[int, int, int, int, int]] = ()


class _FilmView(NamedTuple):
    mask: np.ndarray | None  # (h, w) of the film as simulated: pixels modelled by their own estimates
    n: np.ndarray
    error: np.ndarray
    weight: float  # done pixels each simulated one stands for
    done_pixels: int
    tile_size: int | None  # on the film as simulated
    topup_samples: float  # the samples the tiles awaiting their top-up take in it
    awaiting: int  # those tiles
    had: tuple[np.ndarray, np.ndarray, np.ndarray] | None  # the tiles that had it: first rows, columns, its samples


def _film_view(done, n: np.ndarray, error: np.ndarray, tile_size: int | None, topups: TopUps | None) -> _FilmView:
    # the film read at its stride (film_stride), the tiles awaiting their top-up out of its mask
    if not isinstance(done, np.ndarray):
        return _FilmView(None, n, error, 1.0, int(done), tile_size, 0.0, 0, None)
    mask = done.astype(bool)
    done_pixels = int(mask.sum())
    step = film_stride(mask.shape, tile_size)
    if step > 1:
        mask, n, error = mask[::step, ::step], n[::step, ::step], error[::step, ::step]
        tile_size = tile_size // step if tile_size else tile_size
    weight = done_pixels / max(int(mask.sum()), 1)
    awaiting = list(topups.awaiting) if topups else []
    had = list(topups.had) if topups else []
    if awaiting:
        out = np.zeros(mask.shape, bool)
        for (ys, xs), t in zip(_tile_slices(awaiting, step), awaiting):
            out[ys, xs] = True
        mask = mask & ~out
    at = None
    if awaiting and had and tile_size:
        at = (np.array([t[1] // step for t in had]), np.array([t[0] // step for t in had]),
              np.array([t[4] for t in had], float))
    return _FilmView(mask, n, error, weight, done_pixels, tile_size, float(sum(t[4] for t in awaiting)),
                     len(awaiting), at)


def progressive_job(batches: Sequence[Batch], total_pixels: int, done, n: np.ndarray, error: np.ndarray,
                    target: float, max_spp: int, decay_obs: Sequence[tuple[float, float]], now: float,
                    limit_end: float | None = None, tile_size: int | None = None,
                    topups: TopUps | None = None) -> Estimate | None:
    """The remaining time of a progressive job rendered by passes, at time `now`.

    `batches` are its stored batches; `done` the mask (h, w) of the pixels that have had their first pass, or
    their count; `n` and `error` the pixels' samples and error estimates now (the film's (h, w), or those of
    the done pixels); `decay_obs` the per-tile decay exponents measured so far (see :func:`refinement_decay`);
    `limit_end` when its time limit runs out (None: none); `tile_size` the job's tiles (with a mask: the passes
    left per tile are counted, each with its fixed cost); `topups` the tiles around their top-up: a tile awaiting
    it is predicted from the samples it takes, not from its one-sample estimates, and after it to take per top-up
    sample what the tiles that had theirs took and are predicted still to take (:func:`after_topup`;
    ``AFTER_TOPUP`` until ``MIN_TOPPED`` of them are on the film).  None before two batches."""
    view = _film_view(done, n, error, tile_size, topups)
    mask, n, error, weight, done_pixels, tile_size, topup_samples = view[:7]
    first = [b for b in batches if b.pixels > 0 and b.samples == 0]
    left = max(total_pixels - done_pixels, 0)
    if len(batches) < MIN_BATCHES or (left and not first) or not batches:
        return None
    tp = Throughput.of(batches)
    if first:
        c0, se0 = ratio([b.pixels for b in first], [tp.cost(b) for b in first], total_pixels)
        render0 = sum(b.seconds for b in first) / max(sum(b.pixels for b in first), 1)
    else:  # a continued job: every pixel has its first pass
        c0 = se0 = render0 = 0.0
    # refinement batches; one that also gave tiles their first pass (at the turn from pass 0 to pass 1) counts
    # with its first passes' share of the render taken out at their measured cost, unless that is most of it
    # (MIXED_FIRST_SHARE)
    refine = [b if not b.pixels else Batch(b.end, b.seconds - render0 * b.pixels, 0, b.samples, 0, b.tiles, b.worker)
              for b in batches if b.samples > 0 and render0 * b.pixels <= MIXED_FIRST_SHARE * b.seconds]
    cs = ses = per_pass = 0.0
    if refine:
        cs, ses, per_pass = _refine_costs(refine)
    prior = not cs > 0
    per_first = sum(b.first_samples for b in first) / max(sum(b.pixels for b in first), 1) or 1.0
    if prior:
        # no refinement measured yet: a refinement sample costs REFINE_SAMPLE of a first-pass sample
        cs, ses, per_pass = REFINE_SAMPLE[0] * render0 / per_first, 0.0, 0.0
    per_pass += tp.overhead
    a, se_a = refinement_decay(decay_obs)
    scale = total_pixels / done_pixels if done_pixels > 0 and left > 0 else 1.0  # the rest refine as these do

    # what follows from a decay exponent, per exponent: the estimate asks for three exponents, some more than once
    cache: dict[float, tuple[np.ndarray, np.ndarray, float, float]] = {}
    afters: dict[float, tuple[float, float, int]] = {}

    film = _Doublings(np.where(mask, n, 0), np.where(mask, error, 0.0), target, max_spp) if mask is not None else None

    def to_come(decay: float) -> tuple[np.ndarray, np.ndarray, float, float]:
        # the doublings still to come on the simulated film, their samples per pixel and in all, their tile passes
        if decay not in cache:
            cache[decay] = film.film(decay, weight, tile_size)
        return cache[decay]

    def after(decay: float) -> tuple[float, float, int]:
        # (samples after the top-up per top-up sample, its standard error, tiles it was measured on)
        if mask is None or view.had is None:
            return AFTER_TOPUP[0], math.nan, 0
        if decay not in afters:
            ys, xs, s = view.had
            beyond = _tile_sums(np.where(mask, n - 1, 0) + to_come(decay)[1], tile_size, ys, xs) * weight
            afters[decay] = after_topup(list(zip(s, beyond)))
        return afters[decay]

    def refinement(decay: float, after_top: float | None = None) -> tuple[float, float]:
        # (samples, tile passes) still to come
        if mask is None:
            return remaining_samples(n, error, target, max_spp, decay) * scale, 0.0
        _, _, smp, passes = to_come(decay)
        if topup_samples:
            smp += topup_samples * (1.0 + (after(decay)[0] if after_top is None else after_top))
        passes += 2 * view.awaiting  # the top-up and (about) one pass after it
        return smp * scale, passes * scale

    def work_of(r: tuple[float, float], c: float) -> float:
        return left * c0 + r[0] * c + r[1] * per_pass

    r_mid = refinement(a)
    r_lo, r_hi = refinement(a + Z * se_a), refinement(max(a - Z * se_a, DECAY_BOUNDS[0]))
    work_first = left * c0
    work = work_of(r_mid, cs)
    # each source's low/high of the total work, the others at their estimates
    if prior:
        cost_lo, cost_hi = (REFINE_SAMPLE[i] * render0 / per_first for i in (1, 2))
    else:
        cost_lo, cost_hi = max(cs - Z * ses, 0.0), cs + Z * ses
    # the samples after the top-up: the prior's ends until the job has measured them, then the measurement's spread
    # over its tiles (the decay's share of their uncertainty is the decay's part above)
    r_after, se_after, k_after = after(a)
    if k_after:
        after_lo, after_hi = max(r_after - t95(k_after - 1) * se_after, 0.0), r_after + t95(k_after - 1) * se_after
    else:
        after_lo, after_hi = AFTER_TOPUP[1], AFTER_TOPUP[2]
    parts = [(work - left * Z * se0 if left else work, work + left * Z * se0), (work_of(r_lo, cs), work_of(r_hi, cs))]
    if prior and topup_samples and not k_after:
        # nothing of the refinement measured yet: what a refinement sample costs and how many follow the top-up are
        # one guess about the same unmeasured passes (a long refinement and a dear one came together on the seed
        # scenes' translucency), so the range takes both ends at once rather than as independent errors
        parts.append((work_of(refinement(a, after_lo), cost_lo), work_of(refinement(a, after_hi), cost_hi)))
    else:
        parts += [(work_of(refinement(a, after_lo), cs), work_of(refinement(a, after_hi), cs)),
                  (work_of(r_mid, cost_lo), work_of(r_mid, cost_hi))]
    # the pace changed by `d` between the halves of the first-pass batches (or of the refinement ones, whichever
    # changed more: the machine's load, or the image's content): it may change as much again before the end
    d = Z * max(drift(first), drift(refine, lambda b: b.samples) if len(refine) >= 4 else 0.0)
    parts.append((work * (1 - d), work * (1 + d)))
    w_lo, w_hi = _spread(work, *parts)
    est = Estimate(tp.wall(now, work), tp.wall(now, w_lo), tp.wall(now, w_hi))
    if limit_end is not None:
        # no refinement starts after the limit: the first passes left, then the passes in flight end
        # (each somewhere in its run: half the longest recent batch on average, at most all of it)
        in_flight = max(tp.cost(b) for b in batches[-4:])
        stop = max(limit_end - now, tp.wall(now, work_first))
        est = Estimate(min(est.eta, stop + in_flight / 2), min(est.low, stop), min(est.high, stop + in_flight))
        work = min(work, tp.rate * (stop + in_flight))
    est = Estimate(est.eta, min(est.low, est.eta), max(est.high, est.eta, tp.batch_cost))
    return _floored(est, tp.pending(now, work))


def batch_of_jobs(running: Sequence[Estimate | None], durations: Sequence[float], queued: int) -> Estimate | None:
    """The remaining time of a batch of jobs that share the workers (a job's tiles are leased before the next
    job's, so its jobs run one after another): the longest of the running jobs' estimates, plus for each
    queued job the mean run of the jobs that finished (`durations`, seconds; the range: their spread of
    +-``Z`` standard errors).  None while a running job has no estimate yet, or jobs are queued and none has
    finished."""
    if any(e is None for e in running) or (queued and not durations):
        return None
    eta = max((e.eta for e in running), default=0.0)
    low = max((e.low for e in running), default=0.0)
    high = max((e.high for e in running), default=0.0)
    if queued:
        d = np.asarray(durations, float)
        mean = float(d.mean())
        se = float(d.std(ddof=1)) / math.sqrt(len(d)) if len(d) > 1 else mean
        # the queued jobs' total is queued * mean; its standard error adds the jobs' own spread
        spread = float(d.std(ddof=1)) if len(d) > 1 else mean
        total_se = math.sqrt((queued * se) ** 2 + queued * spread ** 2)
        eta += queued * mean
        low += max(queued * mean - Z * total_se, 0.0)
        high += queued * mean + Z * total_se
    return Estimate(eta, min(low, eta), max(high, eta))


def duration(seconds: float) -> str:
    """A duration for people: "0.4 s", "12 s", "3 min 5 s", "2 h 10 min"."""
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        m, s = divmod(round(seconds), 60)
        return f"{m} min {s} s" if s else f"{m} min"
    h, m = divmod(round(seconds / 60), 60)
    return f"{h} h {m} min" if m else f"{h} h"


def words(progress: dict) -> str:
    """A job's (or batch's) public progress as "ETA 12 s" or, when its range is wide, "ETA 8 s-20 s" (the words
    web/js/eta.js shows); "" while there is no estimate."""
    mid, rng = progress.get("eta"), progress.get("eta_range")
    if mid is None:
        return ""
    lo, hi = rng if rng else (mid, mid)
    if hi - lo <= max(0.25 * mid, 1.0):
        return f"ETA {duration(mid)}"
    return f"ETA {duration(lo)}-{duration(hi)}"
