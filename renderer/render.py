"""Rendering whole images.

`render` renders a whole image as a few large wavefronts (batches of tiles of about
`WAVEFRONT_SAMPLES` camera samples each), in this process or in several processes.
Each batch is `render_tiles` (renderer/tilerender.py, re-exported here with
`render_tile` and `render_pass`): it traces the pixels of several tiles as one
wavefront and splits the result back into tiles.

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
from typing import Callable, Sequence

import numpy as np

from .adaptive import needs_tracing
from .assets import AssetResolver
from .compile import CompiledScene, get_compiled
from .errors import RenderAborted
from .eta import Batch
from .film import Film
from .scene import Scene
from .stats import RAY_KINDS, first_pass_samples
from .tilerender import PassResult, apportion, render_pass, render_tile, render_tiles, render_timed, warm_stages
from .tiles import Tile, TileResult, split_tiles

__all__ = ["render_tile", "render_tiles", "render_pass", "PassResult", "render", "plan_batches", "apportion", "RenderAborted",
           "WAVEFRONT_SAMPLES"]

# First-pass camera samples `render` puts in one wavefront (one batch of tiles).  A smaller wavefront
# pays the per-call costs (numpy dispatch, Embree batch calls, kernel argument checks) more often, and
# one tile per call costs far more; past ~16k, cache misses on the wavefront's arrays cost more than the
# per-call costs saved.  Sizes from 8k to 64k measured within a few per cent of each other on
# scenes/classic.json (bench/HISTORY.md, section kernels, "C heap kept between wavefronts").
WAVEFRONT_SAMPLES = 1 << 14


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


def render(
    scene: Scene,
    resolver: AssetResolver | None = None,
    tile_size: int = 64,
    workers: int = 1,
    progress: Callable[[TileResult, int, int], None] | None = None,
    batch_samples: int = WAVEFRONT_SAMPLES,
    aovs: bool = False,
    on_batch: Callable[[Batch, list[TileResult]], None] | None = None,
) -> Film:
    """Return the Film of the whole scene, rendered in batches of tiles by `workers` processes.

    `progress(result, tiles_done, tiles_total)` is called after every tile (in bursts: a batch's
    tiles finish together).  `on_batch(batch, results)` is called once per batch, before `progress` for
    its tiles, with what renderer/eta.py estimates a render's remaining time from: a
    :class:`renderer.eta.Batch` (the seconds its render took in the process that rendered it, when it
    ended on ``time.monotonic()``'s clock, its pixels and camera samples, that process's pid) and the
    batch's tiles.
    `batch_samples` is the size of one wavefront in camera samples.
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

    first = first_pass_samples(scene.sampling)

    def add(results: list[TileResult], seconds: float, end: float, worker: str) -> None:
        nonlocal done
        if on_batch:
            on_batch(batch_record(results, seconds, end, worker, first), results)
        for result in results:
            film.add(result)
            done += 1
            if progress:
                progress(result, done, len(tiles))

    # A scene with nothing to trace is its background: no work worth a process.
    if workers <= 1 or len(batches) == 1 or not needs_tracing(compiled):
        for batch in batches:
            add(*render_timed(compiled, batch, aovs))
    else:
        from .workers import run_batches

        run_batches(compiled, scene, resolver, batches, min(workers, len(batches)), aovs, add)
    film.stats["wall_ms"] = int((time.perf_counter() - t0) * 1000)
    return film


def batch_record(results: Sequence[TileResult], seconds: float, end: float, worker: str, first: int) -> Batch:
    """The renderer.eta.Batch of one rendered batch: its tiles' pixels, their first-pass samples (up to `first`
    a pixel) and the samples past them (a progressive tile's refinement, rendered in the same batch)."""
    pixels = sum(r.tile.width * r.tile.height for r in results)
    samples = sum(int(r.samples.sum()) for r in results)
    first_samples = sum(int(np.minimum(r.samples, first).sum()) for r in results)
    return Batch(end=end, seconds=seconds, pixels=pixels, samples=samples - first_samples,
                 first_samples=first_samples, tiles=len(results), worker=worker)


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
    kinds = [*RAY_KINDS, "volume_steps"]  # volume steps are work, not rays, but worth seeing
    parts = [f"{k} {stats.get(k, 0):,}" for k in kinds if stats.get(k, 0)]
    return ", ".join(parts)
