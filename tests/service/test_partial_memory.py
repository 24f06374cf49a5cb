"""Partial-image reads of large jobs take bounded memory: an 8-bit image is converted and compressed a band of
rows at a time, concurrent reads of one job at one state share one encode, and EXR partials are written one at a
time."""

from __future__ import annotations

import threading
import tracemalloc

import numpy as np

from renderer.film import Film, heatmap_gray, heatmap_palette
from renderer.imageio import to_srgb8
from renderer.tiles import Tile, TileResult
from service import results, tileblob
from service.queue import NewJob
from service.queue.memory import MemoryQueue

SIZE, TILE = 4096, 512


def _big_job(q: MemoryQueue, jid: str) -> None:
    n = SIZE // TILE
    tiles = [{"index": i, "x0": (i % n) * TILE, "y0": (i // n) * TILE, "x1": (i % n + 1) * TILE,
              "y1": (i // n + 1) * TILE} for i in range(n * n)]
    q.create_job(jid, NewJob(scene_json="{}", name=None, priority=0, width=SIZE, height=SIZE, tile_size=TILE,
                             tiles=tiles))


def _store_tile(q: MemoryQueue, rng) -> None:
    lease = q.lease("w", 30)
    tile = Tile(lease.index, lease.x0, lease.y0, lease.x1, lease.y1)
    h, w = tile.height, tile.width
    result = TileResult(tile, rng.random((h, w, 3), dtype=np.float32), rng.integers(1, 17, (h, w)).astype(np.int32),
                        rng.random((h, w)) < 0.1, {"camera": h * w})
    assert q.complete(lease.lease_id, tileblob.pack(result), rays=h * w, samples=h * w).accepted


def _decoded(data: bytes, suffix: str) -> np.ndarray:
    import os
    import tempfile

    import OpenImageIO as oiio

    fd, path = tempfile.mkstemp(suffix=suffix)
    try:
        os.write(fd, data)
        os.close(fd)
        inp = oiio.ImageInput.open(path)
        try:
            return inp.read_image(format=oiio.UINT8)
        finally:
            inp.close()
    finally:
        os.unlink(path)


def test_a_partial_read_of_a_4096_square_job_takes_a_few_mb_beyond_its_film():
    q, films = MemoryQueue(), results.Films(max_pixels=2 * SIZE * SIZE)
    rng = np.random.default_rng(7)
    _big_job(q, "big")
    _store_tile(q, rng)
    for kind in ("image.png", "heatmap.png"):
        films.get(q, q.get_job("big"), kind)  # the film is built (a cache's own, kept between reads)
    _store_tile(q, rng)  # a new state: every kind is encoded again
    peaks = {}
    for kind in ("image.png", "heatmap.png", "heatmap-gray.png", "image.ppm"):
        tracemalloc.start()
        data, tiles, hit = films.get(q, q.get_job("big"), kind)
        peaks[kind] = tracemalloc.get_traced_memory()[1] - len(data)  # beyond the image itself
        tracemalloc.stop()
        assert tiles == 2 and not hit
    # one 8-bit copy of the image alone is 48 MiB (the palette heatmap's float64 one 384 MiB): a PNG read now takes
    # a band of rows and the tile just added; a PPM is its own size (the bands, then joined)
    ppm = peaks.pop("image.ppm")
    assert max(peaks.values()) < 24 << 20, peaks
    assert ppm < SIZE * SIZE * 3 + (8 << 20), ppm


def test_banded_images_are_the_films_pixels():
    rng = np.random.default_rng(3)
    film = Film(300, 517)
    film.rgb[:] = rng.random((517, 300, 3), dtype=np.float32) * 1.2
    film.samples[:] = rng.integers(0, 64, (517, 300))
    film.capped[:] = rng.random((517, 300)) < 0.1
    want = {"image.png": to_srgb8(film.rgb), "image.ppm": to_srgb8(film.rgb),
            "heatmap.png": heatmap_palette(film.samples, film.capped, 64),
            "heatmap-gray.png": heatmap_gray(film.samples, 255 / 64)[..., None]}
    for kind, pixels in want.items():
        assert np.array_equal(_decoded(results.render_kind(film, 64, kind), "." + kind.rsplit(".", 1)[1]), pixels)


def test_concurrent_partial_reads_of_one_state_share_one_encode():
    q, films = MemoryQueue(), results.Films(max_pixels=2 * SIZE * SIZE)
    rng = np.random.default_rng(11)
    _big_job(q, "big")
    for _ in range(3):
        _store_tile(q, rng)
    job = q.get_job("big")
    start = threading.Barrier(8)
    got: list[bytes] = []

    def read():
        start.wait()
        got.append(films.get(q, job, "image.png")[0])

    threads = [threading.Thread(target=read) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(got) == 8 and len(set(got)) == 1
    assert films.encodes == 1
    _store_tile(q, rng)
    films.get(q, q.get_job("big"), "image.png")
    assert films.encodes == 2  # the next state is encoded once more
