"""Images of a job: partial images assembled from stored tiles, final images assembled once and kept.

Final files live in ``<data>/jobs/<job id>/``: image.png, image.exr (RGB + exact
'samples' channel, and 'error' where the tiles carry it: progressive sampling, and uniform
sampling at 2 spp or more in a job with AOVs or denoising), image.ppm, heatmap.png (false colour),
heatmap-gray.png (the classic grayscale supersampling image, docs/origins.md), heatmap.exr (sample
counts as float).  A job with AOVs adds image-aovs.exr (the image.exr channels plus albedo.R/G/B,
N.X/Y/Z, Z and id, named as renderer.wavefront.AOV_CHANNELS); a denoised job's image.* files hold the
denoised image and image.raw.png, image.raw.exr, image.raw.ppm the render as traced (served as
``image.<fmt>?raw=1``; its image-aovs.exr also carries the raw render as raw.R/G/B).  What each image
holds and the raw files' names are renderer/outputs.py's, as ``tessera render`` writes them.

Each file is written when it is first asked for (the API encodes only the image a request wants, from
the job's film, which it keeps as tiles land: see `Films`), atomically (temp file + rename), under an
exclusive lock on the job's folder.  The one costly step, denoising, runs once, eagerly, in the worker
that finished the last tile (or on the first request, so a restart between the last tile and the
denoise still gives the denoised image): the denoised float image is image.exr's RGB, written first
and read back by any later writer.  Without denoising, tiles are deterministic and any two writers
produce the same bytes.
"""

from __future__ import annotations

import fcntl
import math
import os
import shutil
import struct
import tempfile
import threading
import time
import uuid
import zlib
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from renderer import outputs
from renderer.film import Film
from renderer.imageio import read_exr_channels, to_srgb8, write_exr

from . import tileblob
from .queue import JobRecord, QueueBackend
from .rendering import job_options

KINDS = {"image.png", "image.exr", "image.ppm", "heatmap.png", "heatmap-gray.png", "heatmap.exr"}
AOV_KINDS = {"image-aovs.exr"}
RAW_KINDS = {outputs.raw_path(f"image.{fmt}") for fmt in ("png", "exr", "ppm")}
# the raw files' names before they followed renderer.outputs.raw_path: a job folder written then still serves them
LEGACY_RAW = {f"raw.{fmt}": outputs.raw_path(f"image.{fmt}") for fmt in ("png", "exr", "ppm")}


class ResultsGone(LookupError):
    """A done job's tile results are no longer stored (expired from the broker), so its images cannot be built."""


class ResultsStale(ResultsGone):
    """The job was continued (or deleted) while its final images were being written from the film read before:
    those images are no longer the job's, so none was written."""


MEDIA = {"png": "image/png", "exr": "image/x-exr", "ppm": "image/x-portable-pixmap"}
# A running job's progress.error is recomputed at most this often (seconds): a long poll wakes at every stored
# batch, and the percentile over a large frame cost the API more CPU than the rest of the answer; a finished job's
# is always exact.
ERROR_STATS_EVERY = 0.5


def final_kinds(job: JobRecord) -> set[str]:
    """Return the names of the final files of `job` (by its options: AOVs, denoising)."""
    opts = job_options(job.meta)
    return KINDS | (AOV_KINDS if opts["aovs"] else set()) | (RAW_KINDS if opts["denoise"] else set())


def max_samples_of(job: JobRecord, film: Film, legacy: int = 0) -> int:
    """Return the heatmap scale of `job`: its max_samples; for a job stored before jobs kept it, the scale its
    tiles carry (`legacy`, tileblob.legacy_max_samples), else the most samples a pixel of `film` took."""
    return job.max_samples or legacy or int(film.samples.max(initial=1))


def assemble(queue: QueueBackend, job: JobRecord) -> tuple[Film, int]:
    """Return (film of the finished tiles, heatmap scale)."""
    film = Film(job.width, job.height)
    legacy = 0
    for _, blob in queue.tile_results(job.id):
        film.add(tileblob.unpack(blob))
        legacy = max(legacy, tileblob.legacy_max_samples(blob))
    return film, max_samples_of(job, film, legacy)


def exr_bytes(rgb: np.ndarray, channels: dict[str, np.ndarray]) -> bytes:
    """Return an OpenEXR file of float (h, w, 3) `rgb` as R, G, B plus the (h, w) `channels` by name, in order."""
    with tempfile.TemporaryDirectory(prefix="tessera-img-") as tmp:
        path = Path(tmp) / "image.exr"
        write_exr(path, rgb, channels=channels)
        return path.read_bytes()


# Rows of an 8-bit image converted and compressed at a time (png_bytes, ppm_bytes): about this many pixels, so
# encoding a 4096x4096 image takes a few MB besides its output, not the 50 MB of its 8-bit copy and the encoder's
# own buffers (ten partial reads at once of such jobs took the API past 1.2 GB).
BAND_PIXELS = 1 << 18
# zlib level 1, as renderer.imageio writes PNGs: a 512x384 render in 22 ms instead of 55 ms, 10% larger
PNG_LEVEL = 1


def _bands(height: int, width: int):
    step = max(1, BAND_PIXELS // max(width, 1))
    for y0 in range(0, height, step):
        yield y0, min(height, y0 + step)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(width: int, height: int, channels: int, band) -> bytes:
    """Return an 8-bit PNG (`channels` 1: grey, 3: RGB) whose rows [y0, y1) are ``band(y0, y1)`` (uint8 (y1 - y0,
    width, channels)), converted and compressed a band at a time.  Every row is stored with the "up" filter
    (its difference from the row above), which compresses renders about as well as libpng's choice."""
    z = zlib.compressobj(PNG_LEVEL)
    out = [b"\x89PNG\r\n\x1a\n",
           _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2 if channels == 3 else 0, 0, 0, 0))]
    above = np.zeros((1, width * channels), np.uint8)
    for y0, y1 in _bands(height, width):
        rows = np.ascontiguousarray(band(y0, y1), np.uint8).reshape(y1 - y0, width * channels)
        filtered = np.empty((y1 - y0, 1 + width * channels), np.uint8)
        filtered[:, 0] = 2  # "up"
        np.subtract(rows, np.concatenate([above, rows[:-1]]), out=filtered[:, 1:])
        above = rows[-1:].copy()
        data = z.compress(filtered.tobytes())
        if data:
            out.append(_chunk(b"IDAT", data))
    out.append(_chunk(b"IDAT", z.flush()))
    out.append(_chunk(b"IEND", b""))
    return b"".join(out)


def ppm_bytes(width: int, height: int, band) -> bytes:
    """Return a binary PPM (P6) whose rows [y0, y1) are ``band(y0, y1)`` (uint8 (y1 - y0, width, 3))."""
    out = [b"P6\n%d %d\n255\n" % (width, height)]
    for y0, y1 in _bands(height, width):
        out.append(np.ascontiguousarray(band(y0, y1), np.uint8).tobytes())
    return b"".join(out)


def raw_kind(fmt: str) -> str:
    """Return the file name of a denoised job's raw render in format `fmt` (png, exr, ppm)."""
    return outputs.raw_path(f"image.{fmt}")


def render_kind(film: Film, max_samples: int, kind: str, denoised: np.ndarray | None = None) -> bytes:
    """Return the encoded image `kind` of `film`; image.* show `denoised` (h, w, 3) instead of the raw render
    when given (the raw files and the raw.R/G/B channels of image-aovs.exr keep the raw one).  8-bit images are
    encoded a band of rows at a time (png_bytes): what one image takes besides the film is a few MB at any size."""
    w, h = film.width, film.height
    if kind in RAW_KINDS:
        kind, denoised = outputs.raw_source(kind), None
    image = outputs.beauty(film, denoised)
    if kind in ("image.png", "image.ppm"):
        band = lambda y0, y1: to_srgb8(image[y0:y1])  # noqa: E731
        return png_bytes(w, h, 3, band) if kind.endswith(".png") else ppm_bytes(w, h, band)
    if kind == "image.exr":
        return exr_bytes(image, outputs.exr_channels(film, aovs=False))
    if kind == "image-aovs.exr":
        return exr_bytes(image, outputs.exr_channels(film, denoised))
    if kind == "heatmap.png":
        return png_bytes(w, h, 3, lambda y0, y1: outputs.heatmap_image(film, max_samples, "palette", rows=slice(y0, y1)))
    if kind == "heatmap-gray.png":
        return png_bytes(w, h, 1, lambda y0, y1: outputs.heatmap_image(film, max_samples, "gray", rows=slice(y0, y1)))
    if kind == "heatmap.exr":
        return exr_bytes(*outputs.heatmap_exr(film))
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
    try:
        tmp.write_bytes(data)
        os.replace(tmp, d / kind)
    except BaseException:  # e.g. a full disk: leave no partial file behind
        tmp.unlink(missing_ok=True)
        raise


def ensure_final(queue: QueueBackend, job: JobRecord, results_dir: Path, kinds=None,
                 films: "Films | None" = None) -> Path:
    """Write those of the final images `kinds` (default: every one, `final_kinds`) of a done job that are not
    there yet, denoising a denoise job's image once; return their folder.

    The film comes from `films` (the API's, already holding the tiles that have landed) or is assembled from
    the store.  Raises ResultsGone when the tiles needed are no longer stored, or the job was deleted (its folder
    removed) while the images were written."""
    d = job_dir(results_dir, job.id)
    kinds = final_kinds(job) if kinds is None else set(kinds)
    _adopt_legacy_raw(d, kinds)
    if all((d / k).is_file() for k in kinds):
        return d
    film, max_samples = _final_film(queue, job, films)
    try:
        return _write_finals(d, job, film, max_samples, kinds, lambda: _unchanged(queue, job))
    except FileNotFoundError:
        if queue.get_job(job.id) is None:  # deleted meanwhile: its folder went with it
            raise ResultsGone(f"job {job.id} was deleted while its final images were written") from None
        if not _unchanged(queue, job):  # continued meanwhile: delete_files took the folder
            raise ResultsStale(f"job {job.id} was continued while its final images were written") from None
        raise


def _unchanged(queue: QueueBackend, job: JobRecord) -> bool:
    # whether `job` is still done at the revision its film was read at (a continue makes the images stale)
    now = queue.get_job(job.id)
    return now is not None and now.status == "done" and now.revision == job.revision


def _shows_denoised(kind: str) -> bool:
    # whether the file `kind` of a denoised job holds the denoised image (the image files but the raw ones)
    return kind.startswith("image") and kind not in RAW_KINDS


def _adopt_legacy_raw(d: Path, kinds: set[str]) -> None:
    # a raw file of `kinds` that a job folder holds under its former name is renamed to its current one
    for old, new in LEGACY_RAW.items():
        if new in kinds and (d / old).is_file() and not (d / new).is_file():
            try:
                os.replace(d / old, d / new)
            except FileNotFoundError:  # another request renamed it first
                pass


def _write_finals(d: Path, job: JobRecord, film: Film, max_samples: int, kinds: set[str], unchanged) -> Path:
    # ensure_final's writing, under the job folder's lock.  A continue moves the job on (a new revision) before it
    # deletes the folder under the same lock (delete_files), so `unchanged()` asked under the lock tells a film read
    # before the continue: its images, written now, would outlive the delete and be served as the continued job's
    d.mkdir(parents=True, exist_ok=True)
    with _locked(d):
        missing = sorted(k for k in kinds if not (d / k).is_file())
        if not missing:  # another writer finished them while we waited
            return d
        if not unchanged():
            raise ResultsStale(f"job {job.id} was continued or deleted while its final images were written")
        denoised = None
        if job_options(job.meta)["denoise"] and any(_shows_denoised(k) for k in missing):
            denoised = _denoised(d, film)
            if denoised is None:
                denoised = outputs.denoise(film)
                _write(d, "image.exr", render_kind(film, max_samples, "image.exr", denoised))
                if "image.exr" in missing:
                    missing.remove("image.exr")
        for kind in missing:
            _write(d, kind, render_kind(film, max_samples, kind, denoised))
    return d


def final_bytes(queue: QueueBackend, job: JobRecord, results_dir: Path, kind: str, films: "Films | None" = None) -> bytes:
    """Return the final image `kind` of a done job without writing it (what is served when the disk has no room
    for the file): read from its file when it was written before, else encoded now."""
    d = job_dir(results_dir, job.id)
    for name in (kind, *(old for old, new in LEGACY_RAW.items() if new == kind)):
        if (d / name).is_file():
            return (d / name).read_bytes()
    film, max_samples = _final_film(queue, job, films)
    denoised = None
    if job_options(job.meta)["denoise"] and _shows_denoised(kind):
        denoised = _denoised(d, film)
        if denoised is None:
            denoised = outputs.denoise(film)
    return render_kind(film, max_samples, kind, denoised)


def _final_film(queue: QueueBackend, job: JobRecord, films: "Films | None") -> tuple[Film, int]:
    # the complete film of a done job, or ResultsGone
    film, max_samples = films.film(queue, job) if films is not None else assemble(queue, job)
    if not film.done.all():
        raise ResultsGone(f"the tile results of job {job.id} are no longer stored; its images cannot be rebuilt")
    return film, max_samples


def _denoised(d: Path, film: Film) -> np.ndarray | None:
    # the job's denoised image if it was denoised before (the float image is image.exr's RGB), else None
    if (d / "image.exr").is_file():
        return np.ascontiguousarray(read_exr_channels(d / "image.exr")[0][..., :3])
    return None


def delete_files(results_dir: Path, job_id: str) -> None:
    """Remove a job's folder of final images, under its lock: a writer holding it finishes first (and a continued
    job's writer that has not taken it yet finds the job changed, _write_finals)."""
    d = job_dir(results_dir, job_id)
    try:
        with _locked(d):
            shutil.rmtree(d, ignore_errors=True)
    except FileNotFoundError:  # no folder (no image written yet, or removed by another request)
        pass


class Films:
    """The films of recent jobs, built incrementally from their stored tiles (an API process keeps one of these).

    A partial image (``?partial=1``) or a final one adds only the tiles finished since the film was last read,
    and an encoded partial image is reused until another tile finishes; so polling costs one encode per
    finished tile at most, and a done job's final images are encoded from the film the partial reads built,
    without reading its tiles again.  Films are kept for the most recently used jobs up to `max_pixels` in
    total (18 bytes a pixel).
    """

    def __init__(self, max_pixels: int):
        self.max_pixels = max_pixels
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, _PartialEntry] = OrderedDict()
        self.encodes = 0  # images encoded (not served from the cache): what concurrent reads of one state share
        # EXR files are written whole (every channel as float in one buffer, several times the film): one at a time
        self._exr = threading.Lock()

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

    @staticmethod
    def _update(queue: QueueBackend, job: JobRecord, entry: "_PartialEntry") -> None:
        # put on the film the job's tiles finished, or refined by a pass, since the last update (the caller holds
        # entry.lock)
        if entry.complete:
            return
        # what the job's record says of its stored tiles: a record read since the last update that says the same has
        # had no tile stored in between (every stored tile adds to its samples), so the tiles need not be read again
        # (a poll reads the film three times: its error statistics, its version and the ETA's inputs)
        seen = (job.revision, job.status, job.tiles_done, job.samples, job.rays, job.passes)
        if entry.seen == seen:
            return
        if job.status == "done" and not entry.added:  # every tile at once: one read instead of one per tile
            for index, blob in queue.tile_results(job.id):
                entry.add(index, blob, 1 << 30)
            entry.complete = True
            return
        for t in queue.tiles(job.id):
            if t.passes > entry.added.get(t.index, 0):
                blob = queue.tile_result(job.id, t.index)
                if blob is not None:
                    entry.add(t.index, blob, t.passes)
        entry.complete = job.status == "done" and len(entry.added) >= job.tiles_total
        entry.seen = seen

    def film(self, queue: QueueBackend, job: JobRecord) -> tuple[Film, int]:
        """Return (the film of `job`'s finished tiles, heatmap scale), as `assemble` does; the film is this
        cache's own: read it, never change it."""
        entry = self._entry(job)
        with entry.lock:
            self._update(queue, job, entry)
            return entry.film, max_samples_of(job, entry.film, entry.legacy)

    def error_stats(self, queue: QueueBackend, job: JobRecord) -> dict[str, float] | None:
        """Return a progressive job's per-pixel error estimate over its rendered pixels: {mean, p95, at_target (the
        fraction at or below meta target_error)}, or None before its first tile, and for a job not by passes (a
        uniform or adaptive job's tiles carry an estimate when rendered with AOVs, but it has no target to be at).
        Cached until a tile changes, and while the job runs, for up to ERROR_STATS_EVERY seconds."""
        if not job.meta.get("passes"):
            return None
        entry = self._entry(job)
        with entry.lock:
            self._update(queue, job, entry)
            film = entry.film
            if film.error is None or not film.done.any():
                return None
            cached = entry.encoded.get("error-stats")
            t = time.monotonic()
            if cached is not None and (cached[0] == entry.version or
                                       (not job.terminal and t - cached[2] < ERROR_STATS_EVERY)):
                return cached[1]
            err = film.error[film.done]
            target = float(job.meta.get("target_error", 0.0))
            stats = {"mean": round(float(err.mean()), 6), "p95": round(_percentile(err, 95), 6),
                     "at_target": round(float(np.count_nonzero(err <= target) / len(err)), 4)}
            entry.encoded["error-stats"] = (entry.version, stats, t)
            return stats

    def film_version(self, queue: QueueBackend, job: JobRecord) -> int:
        """How often `job`'s film has changed (after putting on it the tiles stored since it was last read)."""
        entry = self._entry(job)
        with entry.lock:
            self._update(queue, job, entry)
            return entry.version

    def eta_inputs(self, queue: QueueBackend, job: JobRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
        """What renderer/eta.py predicts a progressive job from: the film's samples, error estimate and mask of
        the pixels that had their first pass (copies, (h, w)), and the tiles' (pixels, decay exponent) measured
        so far."""
        entry = self._entry(job)
        with entry.lock:
            self._update(queue, job, entry)
            film = entry.film
            err = film.error if film.error is not None else np.zeros_like(film.samples, np.float32)
            return film.samples.copy(), err.copy(), film.done.copy(), list(entry.decay.values())

    def get(self, queue: QueueBackend, job: JobRecord, kind: str) -> tuple[bytes, int, bool]:
        """Return (encoded image `kind` of the finished tiles, tiles in it, True if served from the cache)."""
        entry = self._entry(job)
        with entry.lock:
            self._update(queue, job, entry)
            n = len(entry.added)
            cached = entry.encoded.get(kind)
            if cached is not None and cached[0] == entry.version:
                return cached[1], n, True
            max_samples = max_samples_of(job, entry.film, entry.legacy)
            if kind.endswith(".exr"):
                with self._exr:
                    data = render_kind(entry.film, max_samples, kind)
            else:
                data = render_kind(entry.film, max_samples, kind)
            self.encodes += 1
            entry.encoded[kind] = (entry.version, data)
            return data, n, False

    def forget(self, job_id: str) -> None:
        with self._lock:
            self._jobs.pop(job_id, None)

    def reopen(self, job_id: str, passes: dict[int, int]) -> None:
        """Keep a done job's film for its continue: the tiles it shows stay, and from now on a tile is read again
        only once it has more than `passes[index]` passes stored (what its tile said before the continue), so a
        continue re-reads the tiles it refines and no other.  What was encoded from it is dropped: the job's
        target (the error statistics' at_target) and heatmap scale may have changed, and so do the measured
        decays (the ETA measures the continued passes afresh)."""
        with self._lock:
            entry = self._jobs.get(job_id)
        if entry is None:
            return
        with entry.lock:
            entry.added = {i: n for i, n in passes.items() if i in entry.added}
            entry.complete = False
            entry.seen = None
            entry.encoded = {}
            entry.decay = {}


def _median(a: np.ndarray) -> float:
    # np.median of a 1-d array (np.median's checks cost more than the work on a tile's pixels)
    return _percentile(a, 50)


def _percentile(a: np.ndarray, q: float) -> float:
    # np.percentile(a, q) (linear interpolation) of a non-empty 1-d array, by one partition instead of a sort
    at = (len(a) - 1) * q / 100.0
    lo = int(math.floor(at))
    hi = min(lo + 1, len(a) - 1)
    part = np.partition(a, (lo, hi))
    return float(part[lo] + (part[hi] - part[lo]) * (at - lo))


class _PartialEntry:
    def __init__(self, width: int, height: int):
        self.film = Film(width, height)
        self.pixels = width * height
        self.legacy = 0  # the heatmap scale tiles stored by an older version carry (max_samples_of)
        self.added: dict[int, int] = {}  # tile index -> the passes it had when put on the film
        self.version = 0  # how often the film changed (what the encodings are cached by)
        self.complete = False  # a done job's every tile is on the film: nothing more to read
        self.seen: tuple | None = None  # the job record's tile counts at the last update (Films._update)
        self.encoded: dict[str, tuple[int, bytes]] = {}
        self.lock = threading.Lock()
        # per tile refined since the film last showed it: (pixels refined, median decay exponent of their error
        # estimates), what renderer/eta.py predicts a progressive job's remaining samples from
        self.decay: dict[int, tuple[int, float]] = {}

    def add(self, index: int, blob: bytes, passes: int) -> None:
        # put one stored tile (after `passes` passes) on the film, over what it showed before
        result = tileblob.unpack(blob)
        t = result.tile
        if result.error is not None and self.film.error is not None and index in self.added:
            self._decay(index, self.film.samples[t.y0:t.y1, t.x0:t.x1], self.film.error[t.y0:t.y1, t.x0:t.x1],
                        result.samples, result.error)
        self.film.add(result)
        self.legacy = max(self.legacy, tileblob.legacy_max_samples(blob))
        self.added[index] = passes
        self.version += 1
        # images encoded from the film as it was are dropped: one per kind of the current state is kept (the error
        # statistics stay, reused for a while across states: Films.error_stats)
        self.encoded = {k: v for k, v in self.encoded.items() if k == "error-stats"}

    def _decay(self, index: int, n0, e0, n1, e1) -> None:
        # the pixels that took more samples since: how fast their estimate fell, log(e0 / e1) / log(n1 / n0).
        # One-sample estimates are another estimator (a neighbourhood spread), so the pixels start at 2 samples
        refined = np.flatnonzero((n1 > n0) & (n0 >= 2) & (e0 > 0))
        if len(refined) < 4:
            return
        e0, n0 = e0.ravel()[refined], n0.ravel()[refined]
        a = np.log(e0 / np.maximum(e1.ravel()[refined], e0 * 1e-3)) / np.log(n1.ravel()[refined] / n0)
        self.decay[index] = (len(refined), _median(a))
