"""Rendering tiles and whole images.

`render_tile` renders one tile (what a service worker calls); `render_tiles`
traces the pixels of several tiles as one wavefront and splits the result back
into tiles; `render` renders a whole image as a few large wavefronts (batches of
tiles of about `WAVEFRONT_SAMPLES` camera samples each), in this process or in
several processes.

With several workers, renderer/workers.py shares the batches out between this
process and worker processes forked from it after it has compiled the scene (or,
once this process has started Embree, started from a fork server).

Images are bit-identical whatever the tile size, batch size, tile order or
number of workers: every random number is keyed by (seed, pixel, sample), and
each pixel's samples are summed in a fixed order.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import replace
from typing import Callable, NamedTuple, Sequence

import numpy as np

from .adaptive import needs_tracing, sample_adaptive, sample_background, sample_uniform
from .assets import AssetResolver
from .compile import CompiledScene, get_compiled
from .errors import RenderAborted
from .film import Film
from .memory import keep_freed_memory
from .scene import Scene
from .stats import first_pass_samples
from .tiles import Tile, TileResult, split_tiles
from .wavefront import miss_aovs

__all__ = ["render_tile", "render_tiles", "render_pass", "PassResult", "render", "plan_batches", "apportion", "RenderAborted",
           "WAVEFRONT_SAMPLES"]

# First-pass camera samples `render` puts in one wavefront (one batch of tiles).  A smaller wavefront
# pays the per-call costs (numpy dispatch, Embree batch calls, kernel argument checks) more often, and
# one tile per call costs far more; past ~16k, cache misses on the wavefront's arrays cost more than the
# per-call costs saved.  Sizes from 8k to 64k measured within a few per cent of each other on
# scenes/classic.json (bench/HISTORY.md, section kernels, "C heap kept between wavefronts").
WAVEFRONT_SAMPLES = 1 << 14


def apportion(total: int, weights: Sequence[int]) -> list[int]:
    """Return integer shares of `total` proportional to `weights` that sum exactly to `total`.

    Largest remainder: each share is floor(total * w / W), and the units left over go to the
    largest remainders (ties to the first).  All-zero weights share equally.
    """
    w = [int(x) for x in weights]
    if not any(w):
        w = [1] * len(w)
    W = sum(w)
    shares = [total * x // W for x in w]
    left = total - sum(shares)
    if left:
        order = sorted(range(len(w)), key=lambda i: (-((total * w[i]) % W), i))
        for i in order[:left]:
            shares[i] += 1
    return shares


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
    elif mode == "progressive":
        from .progressive import sample_progressive

        rgb, samples, capped, stats, error, aov = sample_progressive(compiled, xs, ys, should_abort, aovs)
    elif mode == "uniform":
        rgb, samples, capped, stats, aov = sample_uniform(compiled, xs, ys, should_abort, aovs=aovs)
    else:
        aov = {} if aovs else None
        rgb, samples, capped, stats = sample_adaptive(compiled, xs, ys, should_abort, aov)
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


class PassResult(NamedTuple):
    """One tile after one more pass of progressive sampling (`render_pass`)."""

    result: TileResult  # what the tile shows now (stats: this pass's)
    state: object  # its renderer.progressive.PixelState, for its next pass
    more: bool  # whether some pixel still refines: the tile wants another pass
    new_samples: int  # camera samples this pass added to the tile's pixels


def render_pass(compiled: CompiledScene, tiles: Sequence[Tile], states: Sequence, should_abort=None,
                aovs: bool = False) -> list[PassResult]:
    """Return each tile's PassResult after one more pass: progressive sampling by passes
    (renderer/progressive.py ``tile_pass``), for a scheduler that stores each tile's state between its passes.
    `states` holds each tile's state from its previous pass, None for its first.

    A tile's result after its last pass is bit-identical to the tile's one-shot render (`render_tiles`); each
    result's stats are that pass's, apportioned over the batch's tiles by their new camera samples.
    """
    from .progressive import refining, tile_pass, tile_view

    if not tiles:
        return []
    keep_freed_memory()
    s = compiled.scene.sampling
    before = [0 if st is None else int(st.n.sum()) for st in states]
    builds_before = compiled.accel.embree_builds
    new, stats = tile_pass(compiled, tiles, states, should_abort, aovs)
    stats["embree_builds"] += compiled.accel.embree_builds - builds_before
    stats.pop("pixels", None)
    added = [int(st.n.sum()) - b for st, b in zip(new, before)]
    shares = {k: apportion(int(v), added) for k, v in stats.items()}
    out = []
    for i, (tile, st) in enumerate(zip(tiles, new)):
        view = tile_view(st, tile, s.target_error, int(s.max_spp))
        tile_stats = {k: v[i] for k, v in shares.items()}
        tile_stats["pixels"] = tile.width * tile.height
        result = TileResult(tile=tile, rgb=view["rgb"], samples=view["samples"], capped=view["capped"],
                            stats=tile_stats, error=view["error"], aovs=view["aovs"] if aovs else None)
        out.append(PassResult(result, st, bool(refining(st, s.target_error, int(s.max_spp)).any()), added[i]))
    return out


def render_tile(compiled: CompiledScene, tile: Tile, should_abort: Callable[[], bool] | None = None) -> TileResult:
    """Return the rendered pixels, sample counts and statistics of one tile."""
    return render_tiles(compiled, [tile], should_abort)[0]


def plan_batches(compiled: CompiledScene, tiles: Sequence[Tile], workers: int = 1,
                 batch_samples: int = WAVEFRONT_SAMPLES) -> list[list[Tile]]:
    """Return the tiles grouped into batches of about `batch_samples` first-pass camera samples.

    A pixel's first pass is `renderer.stats.first_pass_samples` (e.g. its four quadrant samples).  With
    several workers there are at least `workers` batches (when there are that many tiles).  Batch
    b holds every n-th tile from tile b, so each batch samples the whole image and the batches
    cost about the same.
    """
    if not tiles:
        return []
    total = sum(t.width * t.height for t in tiles) * first_pass_samples(compiled.scene.sampling)
    n = max(1, round(total / max(int(batch_samples), 1)))
    if workers > 1:
        n = max(n, workers)
    n = min(n, len(tiles))
    return [list(tiles[b::n]) for b in range(n)]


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


def render(
    scene: Scene,
    resolver: AssetResolver | None = None,
    tile_size: int = 64,
    workers: int = 1,
    progress: Callable[[TileResult, int, int], None] | None = None,
    batch_samples: int = WAVEFRONT_SAMPLES,
    aovs: bool = False,
) -> Film:
    """Return the Film of the whole scene, rendered in batches of tiles by `workers` processes.

    `progress(result, tiles_done, tiles_total)` is called after every tile (in bursts: a batch's
    tiles finish together).  `batch_samples` is the size of one wavefront in camera samples.
    `aovs` also fills ``film.aovs`` with first-hit AOVs (any sampling mode).  With several workers,
    this process renders too, and the worker processes it starts are kept for later renders
    (renderer/workers.py: they end with the process, after two idle minutes, or at
    ``renderer.workers.shutdown()``).
    """
    resolver = resolver or AssetResolver()
    compiled = get_compiled(scene, resolver)  # validates assets here, before any process starts
    tiles = split_tiles(compiled.width, compiled.height, tile_size)
    batches = plan_batches(compiled, tiles, workers, batch_samples)
    film = Film(compiled.width, compiled.height)
    t0 = time.perf_counter()
    done = 0

    def add(results: list[TileResult]) -> None:
        nonlocal done
        for result in results:
            film.add(result)
            done += 1
            if progress:
                progress(result, done, len(tiles))

    # A scene with nothing to trace is its background: no work worth a process.
    if workers <= 1 or len(batches) == 1 or not needs_tracing(compiled):
        for batch in batches:
            add(render_tiles(compiled, batch, aovs=aovs))
    else:
        from .workers import run_batches

        run_batches(compiled, scene, resolver, batches, min(workers, len(batches)), aovs, add)
    film.stats["wall_ms"] = int((time.perf_counter() - t0) * 1000)
    return film


def warm(compiled: CompiledScene | None = None) -> None:
    """Load the numba kernels (from cache when present) and, given a scene, its Embree scene."""
    from .accel import warm_kernels

    warm_kernels()
    if compiled is not None:
        warm_stages(compiled)
        if compiled.accel.has_triangles and not compiled.accel.small_mesh:
            compiled.accel.embree()


def stats_summary(stats: Counter | dict) -> str:
    """Return a one-line summary of ray counts by kind."""
    kinds = ["camera", "shadow", "reflection", "refraction", "glossy", "translucent", "volume_steps"]
    parts = [f"{k} {stats.get(k, 0):,}" for k in kinds if stats.get(k, 0)]
    return ", ".join(parts)
