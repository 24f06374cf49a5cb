"""Images of a job: partial images assembled from stored tiles, final images assembled once and kept.

Final files live in ``<data>/jobs/<job id>/``: image.png, image.exr (RGB + exact
'samples' channel, and 'error' for progressive sampling), image.ppm, heatmap.png (false colour),
heatmap-gray.png (the classic grayscale supersampling image, docs/origins.md), heatmap.exr (sample
counts as float).  A job with AOVs adds image-aovs.exr (the image.exr channels plus albedo.R/G/B,
N.X/Y/Z, Z and id, named as renderer.wavefront.AOV_CHANNELS); a denoised job's image.* files hold the
denoised image and raw.png, raw.exr, raw.ppm the render as traced (its image-aovs.exr also carries
the raw render as raw.R/G/B, as ``tessera render --denoise`` writes it).

They are written atomically (temp file + rename) by whoever needs them first — the worker that
finished the last tile, or the API on the first request (so a restart between the last tile and the
denoise still gives the denoised image) — under an exclusive lock on the job's folder, so the
denoiser runs once: the denoised float image is image.exr's RGB, written first and read back by any
later writer.  Without denoising, tiles are deterministic and any two writers produce the same bytes.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
import threading
import uuid
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from renderer.film import Film, heatmap_gray, heatmap_palette
from renderer.imageio import encode, read_exr_channels, write_exr
from renderer.wavefront import AOV_CHANNELS

from . import tileblob
from .queue import JobRecord, QueueBackend
from .rendering import job_options

KINDS = {"image.png", "image.exr", "image.ppm", "heatmap.png", "heatmap-gray.png", "heatmap.exr"}
AOV_KINDS = {"image-aovs.exr"}
RAW_KINDS = {"raw.png", "raw.exr", "raw.ppm"}
AOV_NAMES = {c for chans in AOV_CHANNELS.values() for c in chans}


class ResultsGone(LookupError):
    """A done job's tile results are no longer stored (expired from the broker), so its images cannot be built."""


MEDIA = {"png": "image/png", "exr": "image/x-exr", "ppm": "image/x-portable-pixmap"}


def final_kinds(job: JobRecord) -> set[str]:
    """Return the names of the final files of `job` (by its options: AOVs, denoising)."""
    opts = job_options(job.meta)
    return KINDS | (AOV_KINDS if opts["aovs"] else set()) | (RAW_KINDS if opts["denoise"] else set())


def assemble(queue: QueueBackend, job: JobRecord) -> tuple[Film, int]:
    """Return (film of the finished tiles, heatmap scale)."""
    film = Film(job.width, job.height)
    top = 0
    for _, blob in queue.tile_results(job.id):
        result, max_samples = tileblob.unpack(blob)
        film.add(result)
        top = max(top, max_samples)
    return film, top or int(film.samples.max(initial=1))


def exr_bytes(rgb: np.ndarray, channels: dict[str, np.ndarray]) -> bytes:
    """Return an OpenEXR file of float (h, w, 3) `rgb` as R, G, B plus the (h, w) `channels` by name, in order."""
    with tempfile.TemporaryDirectory(prefix="tessera-img-") as tmp:
        path = Path(tmp) / "image.exr"
        write_exr(path, rgb, channels=channels)
        return path.read_bytes()


def render_kind(film: Film, max_samples: int, kind: str, denoised: np.ndarray | None = None) -> bytes:
    """Return the encoded image `kind` of `film`; image.* show `denoised` (h, w, 3) instead of the raw render
    when given (raw.* and the raw.R/G/B channels of image-aovs.exr keep the raw one)."""
    beauty = film.rgb if denoised is None else denoised
    if kind in ("image.png", "raw.png"):
        return encode("png", beauty if kind == "image.png" else film.rgb)
    if kind in ("image.ppm", "raw.ppm"):
        return encode("ppm", beauty if kind == "image.ppm" else film.rgb)
    if kind in ("image.exr", "raw.exr"):
        plain = {k: v for k, v in film.exr_channels().items() if k not in AOV_NAMES}
        return exr_bytes(beauty if kind == "image.exr" else film.rgb, plain)
    if kind == "image-aovs.exr":
        channels = film.exr_channels()
        if denoised is not None:
            channels.update({"raw.R": film.rgb[..., 0], "raw.G": film.rgb[..., 1], "raw.B": film.rgb[..., 2]})
        return exr_bytes(beauty, channels)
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


@contextmanager
def _locked(d: Path):
    # hold an exclusive lock on the job's folder (between processes and between threads: one open file each)
    with open(d / ".lock", "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _write(d: Path, kind: str, data: bytes) -> None:
    tmp = d / f".{kind}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.write_bytes(data)
    os.replace(tmp, d / kind)


def denoise_film(film: Film) -> np.ndarray:
    """Return the denoised (h, w, 3) float32 image of the whole `film`, guided by its albedo and N when it has them."""
    from renderer.denoise import denoise

    if film.aovs and "albedo" in film.aovs and "N" in film.aovs:
        return denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
    return denoise(film.rgb)


def ensure_final(queue: QueueBackend, job: JobRecord, results_dir: Path) -> Path:
    """Write the final images of a done job if not there yet (denoising a denoise job's image once); return
    their folder.  Raises ResultsGone when the tiles needed are no longer stored."""
    d = job_dir(results_dir, job.id)
    kinds = final_kinds(job)
    if all((d / k).is_file() for k in kinds):
        return d
    film, top = assemble(queue, job)
    if not film.done.all():
        raise ResultsGone(f"the tile results of job {job.id} are no longer stored; its images cannot be rebuilt")
    d.mkdir(parents=True, exist_ok=True)
    with _locked(d):
        missing = sorted(k for k in kinds if not (d / k).is_file())
        if not missing:  # another writer finished them while we waited
            return d
        denoised = None
        if job_options(job.meta)["denoise"]:
            if (d / "image.exr").is_file():  # denoised before (the float image is image.exr's RGB)
                denoised = np.ascontiguousarray(read_exr_channels(d / "image.exr")[0][..., :3])
            else:
                denoised = denoise_film(film)
                _write(d, "image.exr", render_kind(film, top, "image.exr", denoised))
                missing.remove("image.exr")
        for kind in missing:
            _write(d, kind, render_kind(film, top, kind, denoised))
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
