"""Images of a job: partial images assembled from stored tiles, final images assembled once and kept.

Final files live in ``<data>/jobs/<job id>/``: image.png, image.exr (RGB + exact
'samples' channel), image.ppm, heatmap.png (false colour), heatmap-gray.png (the
classic grayscale supersampling image, docs/origins.md), heatmap.exr (sample counts as float).  They are written atomically (temp file + rename) by whoever
needs them first — the worker that finished the last tile, or the API — and,
because tiles are deterministic, any two writers produce the same bytes.
"""

from __future__ import annotations

import os
import shutil
import threading
import uuid
from collections import OrderedDict
from pathlib import Path

import numpy as np

from renderer.film import Film, heatmap_gray, heatmap_palette
from renderer.imageio import encode

from . import tileblob
from .queue import JobRecord, QueueBackend

KINDS = {"image.png", "image.exr", "image.ppm", "heatmap.png", "heatmap-gray.png", "heatmap.exr"}


class ResultsGone(LookupError):
    """A done job's tile results are no longer stored (expired from the broker), so its images cannot be built."""
MEDIA = {"png": "image/png", "exr": "image/x-exr", "ppm": "image/x-portable-pixmap"}


def assemble(queue: QueueBackend, job: JobRecord) -> tuple[Film, int]:
    """Return (film of the finished tiles, heatmap scale)."""
    film = Film(job.width, job.height)
    top = 0
    for _, blob in queue.tile_results(job.id):
        result, max_samples = tileblob.unpack(blob)
        film.add(result)
        top = max(top, max_samples)
    return film, top or int(film.samples.max(initial=1))


def render_kind(film: Film, max_samples: int, kind: str) -> bytes:
    if kind == "image.png":
        return encode("png", film.rgb)
    if kind == "image.ppm":
        return encode("ppm", film.rgb)
    if kind == "image.exr":
        return encode("exr", film.rgb, film.samples)
    if kind == "heatmap.png":
        return encode("gray.png", heatmap_palette(film.samples, film.capped, max_samples))
    if kind == "heatmap-gray.png":  # the classic supersampling image: rays * 255 / max rays, clamped
        return encode("gray.png", heatmap_gray(film.samples, 255.0 / max(max_samples, 1)))
    if kind == "heatmap.exr":
        s = film.samples.astype(np.float32)
        return encode("exr", np.repeat(s[..., None], 3, axis=2))
    raise ValueError(f"unknown image {kind!r}")


def job_dir(results_dir: Path, job_id: str) -> Path:
    return Path(results_dir) / job_id


def ensure_final(queue: QueueBackend, job: JobRecord, results_dir: Path) -> Path:
    """Write the final images of a done job if not there yet; return their folder."""
    d = job_dir(results_dir, job.id)
    if all((d / k).is_file() for k in KINDS):
        return d
    film, top = assemble(queue, job)
    if not film.done.all():
        raise ResultsGone(f"the tile results of job {job.id} are no longer stored; its images cannot be rebuilt")
    d.mkdir(parents=True, exist_ok=True)
    for kind in sorted(KINDS):
        target = d / kind
        if target.is_file():
            continue
        tmp = d / f".{kind}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        tmp.write_bytes(render_kind(film, top, kind))
        os.replace(tmp, target)
    return d


def delete_files(results_dir: Path, job_id: str) -> None:
    shutil.rmtree(job_dir(results_dir, job_id), ignore_errors=True)


class PartialImages:
    """Partial images of live jobs, built incrementally and cached (an API process keeps one of these).

    A request adds only the tiles finished since the previous one to the job's cached film, and an encoded
    image is reused until another tile finishes; so polling ``?partial=1`` costs one encode per finished tile
    at most, not an assembly and an encode per request.  Films are kept for the most recently used jobs up to
    `max_pixels` in total (18 bytes a pixel).
    """

    def __init__(self, max_pixels: int):
        self.max_pixels = max_pixels
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, _PartialEntry] = OrderedDict()

    def _entry(self, job: JobRecord) -> _PartialEntry:
        with self._lock:
            entry = self._jobs.get(job.id)
            if entry is None:
                entry = self._jobs[job.id] = _PartialEntry(job.width, job.height)
            self._jobs.move_to_end(job.id)
            total = sum(e.pixels for e in self._jobs.values())
            while total > self.max_pixels and len(self._jobs) > 1:
                _, old = self._jobs.popitem(last=False)
                total -= old.pixels
            return entry

    def get(self, queue: QueueBackend, job: JobRecord, kind: str) -> tuple[bytes, int, bool]:
        """Return (encoded image `kind` of the finished tiles, tiles in it, True if served from the cache)."""
        entry = self._entry(job)
        with entry.lock:
            done = [t.index for t in queue.tiles(job.id) if t.state == "done" and t.index not in entry.added]
            for index in done:
                blob = queue.tile_result(job.id, index)
                if blob is None:
                    continue
                result, max_samples = tileblob.unpack(blob)
                entry.film.add(result)
                entry.top = max(entry.top, max_samples)
                entry.added.add(index)
            n = len(entry.added)
            cached = entry.encoded.get(kind)
            if cached is not None and cached[0] == n:
                return cached[1], n, True
            top = entry.top or int(entry.film.samples.max(initial=1))
            data = render_kind(entry.film, top, kind)
            entry.encoded[kind] = (n, data)
            return data, n, False

    def forget(self, job_id: str) -> None:
        with self._lock:
            self._jobs.pop(job_id, None)


class _PartialEntry:
    def __init__(self, width: int, height: int):
        self.film = Film(width, height)
        self.pixels = width * height
        self.top = 0
        self.added: set[int] = set()
        self.encoded: dict[str, tuple[int, bytes]] = {}
        self.lock = threading.Lock()
