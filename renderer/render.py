"""Rendering tiles and whole images.

`render_tile` is what a worker calls; `render` splits an image into tiles and
renders them in this process or in a pool of processes (one per core by default;
each process compiles the scene once).  Results are bit-identical whatever the
tile size, tile order or number of processes.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections import Counter
from typing import Callable

import numpy as np

from .adaptive import sample_adaptive, sample_uniform
from .assets import AssetResolver
from .compile import CompiledScene, get_compiled
from .errors import RenderAborted
from .film import Film
from .scene import Scene, canonical_json, parse_scene
from .tiles import Tile, TileResult, split_tiles

__all__ = ["render_tile", "render", "RenderAborted"]


def render_tile(compiled: CompiledScene, tile: Tile, should_abort: Callable[[], bool] | None = None) -> TileResult:
    """Return the rendered pixels, sample counts and statistics of one tile."""
    h, w = tile.height, tile.width
    ys, xs = np.mgrid[tile.y0:tile.y1, tile.x0:tile.x1]
    xs, ys = xs.reshape(-1), ys.reshape(-1)
    builds_before = compiled.accel.embree_builds
    if compiled.scene.sampling.mode == "uniform":
        rgb, samples, capped, stats = sample_uniform(compiled, xs, ys, should_abort)
    else:
        rgb, samples, capped, stats = sample_adaptive(compiled, xs, ys, should_abort)
    stats["embree_builds"] += compiled.accel.embree_builds - builds_before
    stats["pixels"] += len(xs)
    return TileResult(
        tile=tile,
        rgb=rgb.reshape(h, w, 3).astype(np.float32),
        samples=samples.reshape(h, w),
        capped=capped.reshape(h, w),
        stats={k: int(v) for k, v in stats.items()},
    )


# --------------------------------------------------------------------------- process pool

_WORKER: dict = {}
IN_PROCESS_PIXELS = 96 * 1024  # below this many pixels `render` never starts a process pool


def _init_worker(scene_json: str, base_dir: str | None) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    scene = parse_scene(scene_json)
    resolver = AssetResolver(base_dir=base_dir)
    _WORKER["compiled"] = get_compiled(scene, resolver)


def _worker_tile(tile: Tile) -> TileResult:
    return render_tile(_WORKER["compiled"], tile)


def render(
    scene: Scene,
    resolver: AssetResolver | None = None,
    tile_size: int = 64,
    workers: int = 1,
    progress: Callable[[TileResult, int, int], None] | None = None,
) -> Film:
    """Return the Film of the whole scene, rendered tile by tile with `workers` processes.

    `progress(result, tiles_done, tiles_total)` is called after every tile.
    """
    resolver = resolver or AssetResolver()
    compiled = get_compiled(scene, resolver)  # validates assets here, before any process starts
    tiles = split_tiles(compiled.width, compiled.height, tile_size)
    film = Film(compiled.width, compiled.height)
    t0 = time.perf_counter()
    # Starting a pool costs about a second (process spawn + kernel loading): small images render here.
    if workers <= 1 or len(tiles) == 1 or compiled.width * compiled.height < IN_PROCESS_PIXELS:
        for i, tile in enumerate(tiles):
            result = render_tile(compiled, tile)
            film.add(result)
            if progress:
                progress(result, i + 1, len(tiles))
    else:
        base = str(resolver.base_dir) if resolver.base_dir is not None else None
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(canonical_json(scene), base)) as pool:
            for i, result in enumerate(pool.imap_unordered(_worker_tile, tiles)):
                film.add(result)
                if progress:
                    progress(result, i + 1, len(tiles))
    film.stats["wall_ms"] = int((time.perf_counter() - t0) * 1000)
    return film


def warm(compiled: CompiledScene | None = None) -> None:
    """Compile the numba kernels (from cache when present) and, given a scene, its Embree scene."""
    from .accel import warm_kernels

    warm_kernels()
    if compiled is not None and compiled.accel.has_triangles:
        compiled.accel.embree()


def stats_summary(stats: Counter | dict) -> str:
    """Return a one-line summary of ray counts by kind."""
    kinds = ["camera", "shadow", "reflection", "refraction", "glossy", "translucent", "volume_steps"]
    parts = [f"{k} {stats.get(k, 0):,}" for k in kinds if stats.get(k, 0)]
    return ", ".join(parts)
