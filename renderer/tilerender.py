"""Rendering a group of tiles as one wavefront: what a render's batch, a worker process and a service
worker's leased tiles all call.

`render_tiles` traces the pixels of several tiles together and splits the result back into tiles;
`render_tile` is one tile; `render_pass` is one more pass of progressive sampling over tiles whose state
the caller keeps.  Whole images (`renderer.render.render`) are batches of these, in this process or in
worker processes (renderer/workers.py), which is why this module imports neither of those.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace
from typing import Callable, NamedTuple, Sequence

import numpy as np

from .adaptive import half_samples, needs_tracing, sample_adaptive, sample_background, sample_uniform
from .compile import CompiledScene
from .memory import keep_freed_memory
from .stats import apportion
from .tiles import Tile, TileResult
from .wavefront import miss_aovs

__all__ = ["render_tile", "render_tiles", "render_pass", "PassResult", "apportion", "warm_stages"]


def render_tiles(compiled: CompiledScene, tiles: Sequence[Tile],
                 should_abort: Callable[[], bool] | None = None, aovs: bool = False) -> list[TileResult]:
    """Return the TileResults of `tiles`, their pixels traced together as one wavefront.

    Parameters
    ----------
    compiled : the compiled scene
    tiles : the tiles, in any order (the results come back in the same order)
    should_abort : polled between wavefronts; returning True raises RenderAborted
    aovs : also return first-hit AOVs per pixel (every sampling mode; see renderer.wavefront.AOV_CHANNELS)

    Each result's ``rgb`` (h, w, 3) float32, ``samples`` (h, w) int32 and ``capped`` (h, w) bool
    are bit-identical to rendering its tile alone.  The batch's statistics are apportioned over
    the tiles by their camera samples (``camera`` and ``pixels`` are then exact per tile), so
    their sums over the tiles equal the batch's counts exactly.
    """
    if not tiles:
        return []
    keep_freed_memory()  # the next wavefront reuses this one's pages (renderer/memory.py)
    xs_parts, ys_parts = [], []
    for tile in tiles:
        ys, xs = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1]
        xs_parts.append(xs.reshape(-1))
        ys_parts.append(ys.reshape(-1))
    xs = np.concatenate(xs_parts)
    ys = np.concatenate(ys_parts)
    builds_before = compiled.accel.embree_builds
    error = aov = None
    mode = compiled.scene.sampling.mode
    if not needs_tracing(compiled):
        rgb, samples, capped, stats = sample_background(compiled, xs, ys, should_abort)
        if aovs:
            aov = miss_aovs(compiled.scene.background, len(xs))
            s = compiled.scene.sampling
            if mode == "adaptive" or (mode == "uniform" and half_samples(s)[0]):
                error = np.zeros(len(xs), np.float32)  # every sample sees the background: they all agree
    elif mode == "progressive":
        from .progressive import sample_progressive

        rgb, samples, capped, stats, error, aov = sample_progressive(compiled, xs, ys, should_abort, aovs)
    elif mode == "uniform":
        rgb, samples, capped, stats, aov, half = sample_uniform(compiled, xs, ys, should_abort, aovs=aovs)
        if half is not None:  # AOVs asked for: the error estimate too, for the denoiser's blend
            from .progressive import half_buffer_errors

            error = half_buffer_errors(rgb * samples[:, None], half, samples, half_samples(compiled.scene.sampling)[0])
    else:
        aov = {} if aovs else None
        half = np.zeros((len(xs), 3)) if aovs else None  # AOVs asked for: the error estimate too, as for uniform
        rgb, samples, capped, stats = sample_adaptive(compiled, xs, ys, should_abort, aov, half)
        if half is not None:
            from .progressive import quadrant_errors

            error = quadrant_errors(rgb, half)
    stats["embree_builds"] += compiled.accel.embree_builds - builds_before
    stats.pop("pixels", None)
    rgb = rgb.astype(np.float32)
    bounds = np.cumsum([0] + [len(p) for p in xs_parts])
    cams = [int(samples[a:b].sum()) for a, b in zip(bounds[:-1], bounds[1:])]
    shares = {k: apportion(int(v), cams) for k, v in stats.items()}
    results = []
    for i, tile in enumerate(tiles):
        a, b = bounds[i], bounds[i + 1]
        h, w = tile.height, tile.width
        tile_stats = {k: s[i] for k, s in shares.items()}
        tile_stats["pixels"] = int(b - a)
        results.append(TileResult(
            tile=tile,
            rgb=rgb[a:b].reshape(h, w, 3),
            samples=samples[a:b].reshape(h, w),
            capped=capped[a:b].reshape(h, w),
            stats=tile_stats,
            error=None if error is None else error[a:b].reshape(h, w),
            aovs=None if aov is None else {k: v[a:b].reshape((h, w) + v.shape[1:]) for k, v in aov.items()},
        ))
    return results


def render_timed(compiled: CompiledScene, tiles: Sequence[Tile],
                 aovs: bool = False) -> tuple[list[TileResult], float, float, str]:
    """Return (`render_tiles`' results, the seconds the render took, when it ended on ``time.monotonic()``'s clock
    (one clock for every process of the machine), this process's pid): a batch as renderer/eta.py measures it,
    timed in the process that rendered it, so a wait in a queue afterwards is not counted."""
    t0 = time.perf_counter()
    results = render_tiles(compiled, tiles, aovs=aovs)
    return results, time.perf_counter() - t0, time.monotonic(), str(os.getpid())


class PassResult(NamedTuple):
    """One tile after one more pass of progressive sampling (`render_pass`)."""

    result: TileResult  # what the tile shows now (stats: this pass's)
    state: object  # its renderer.progressive.PixelState, for its next pass
    more: bool  # whether some pixel still refines: the tile wants another pass
    new_samples: int  # camera samples this pass added to the tile's pixels
    next_samples: int = 0  # camera samples the next pass traces first (its top-up, or its next round)
    # for a tile that does not want another pass: the loosest target below which a continue would change it
    # (renderer/progressive.py settled_at); inf: a continue passes it again
    settled: float = math.inf


def render_pass(compiled: CompiledScene, tiles: Sequence[Tile], states: Sequence, should_abort=None,
                aovs: bool = False, more_rounds: Callable[[], bool] | None = None,
                own: bool = False, hand_off: Callable[[], bool] | None = None,
                give: Callable[[list[int], list[PassResult], float], None] | None = None) -> list[PassResult | None]:
    """Return each tile's PassResult after one more pass: progressive sampling by passes
    (renderer/progressive.py ``tile_pass``), for a scheduler that stores each tile's state between its passes.
    `states` holds each tile's state from its previous pass, None for its first.  `more_rounds` (None: always)
    says whether a refinement pass may take another round after its first (a job whose time is up: no).  With
    `own` the caller gives `states` up (tile_pass: updated in place, a batch decoded together not copied).

    With `hand_off` and `give`, the scheduler may take tiles away from a top-up or refinement pass in flight (an
    idle peer renders their next pass): between chunks of its work, when ``hand_off()`` says so, about half of the
    work left is given to ``give(indices, results, share)`` (their indices in `tiles`, their PassResults as the pass leaves
    them, a state there read during the call only; their share of the samples traced so far for the tiles held until
    then, by which a scheduler times them), and their places in the list returned are None.

    A tile's result after its last pass is bit-identical to the tile's one-shot render (`render_tiles`); each
    result's stats are that pass's, apportioned over the batch's tiles by their new camera samples.
    """
    from collections import Counter

    from .progressive import HandOff, tile_pass

    if not tiles:
        return []
    keep_freed_memory()
    before = [0 if st is None else int(st.n.sum()) for st in states]
    builds_before = compiled.accel.embree_builds
    gone: set[int] = set()  # the tiles given away
    given: Counter = Counter()  # ... and their stats
    split = None
    if hand_off is not None and give is not None:
        def give_states(idx, sts, shares, share):
            gone.update(idx)
            for c in shares:
                given.update(c)
            give(idx, [_pass_result(compiled, tiles[i], st, dict(c), int(st.n.sum()) - before[i], aovs)
                       for i, st, c in zip(idx, sts, shares)], share)

        split = HandOff(hand_off, give_states)
    new, stats = tile_pass(compiled, tiles, states, should_abort, aovs, more_rounds, own=own, hand_off=split)
    stats["embree_builds"] += compiled.accel.embree_builds - builds_before
    stats.pop("pixels", None)
    kept = [i for i in range(len(tiles)) if i not in gone]
    added = [int(new[i].n.sum()) - before[i] for i in kept]
    shares = {k: apportion(int(v) - given[k], added) for k, v in stats.items()}
    out: list[PassResult | None] = [None] * len(tiles)
    for j, i in enumerate(kept):
        out[i] = _pass_result(compiled, tiles[i], new[i], {k: v[j] for k, v in shares.items()}, added[j], aovs)
    return out


def _pass_result(compiled: CompiledScene, tile: Tile, st, tile_stats: dict, added: int, aovs: bool) -> PassResult:
    # a tile's PassResult from its state after a pass: what it shows, its share of the pass's stats, what it wants next
    from .progressive import next_samples, settled_at, tile_view

    s = compiled.scene.sampling
    view = tile_view(st, tile, s.target_error, int(s.max_spp))
    tile_stats["pixels"] = tile.width * tile.height
    result = TileResult(tile=tile, rgb=view["rgb"], samples=view["samples"], capped=view["capped"],
                        stats=tile_stats, error=view["error"], aovs=view["aovs"] if aovs else None)
    upcoming = next_samples(st, s.target_error, int(s.max_spp), int(s.min_spp))  # none: no pixel refines
    settled = math.inf if upcoming else settled_at(st, s.target_error, int(s.max_spp))
    return PassResult(result, st, upcoming > 0, added, upcoming, settled)


def render_tile(compiled: CompiledScene, tile: Tile, should_abort: Callable[[], bool] | None = None) -> TileResult:
    """Return the rendered pixels, sample counts and statistics of one tile."""
    return render_tiles(compiled, [tile], should_abort)[0]


def warm_stages(compiled: CompiledScene) -> None:
    """Load the numba kernels of the stages `compiled` uses (from the on-disk cache), without Embree.

    Traces a few probe pixels through the scene with triangles switched off, so the analytic,
    lighting, texture and volume kernels that those rays reach are loaded (a forked worker then
    inherits them); the probe's results are discarded.
    """
    if not needs_tracing(compiled):
        return
    accel = compiled.accel.without_triangles()
    o, d = np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])
    accel.intersect(o, d)  # the analytic kernels, if the scene has analytic primitives
    accel.occluded(o, d, np.ones(1))
    probe = replace(compiled, accel=accel)
    gx = np.linspace(0, compiled.width - 1, 4).astype(np.int64)
    gy = np.linspace(0, compiled.height - 1, 4).astype(np.int64)
    xs, ys = np.repeat(gx, 4), np.tile(gy, 4)
    mode = compiled.scene.sampling.mode
    if mode == "progressive":
        from .progressive import sample_progressive

        sample_progressive(probe, xs, ys)
    elif mode == "uniform":
        sample_uniform(probe, xs, ys)
    else:
        sample_adaptive(probe, xs, ys)
