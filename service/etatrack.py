"""Gathers what renderer/eta.py estimates from: each job's worker batches, read incrementally from its tile events
(an API process keeps one :class:`Etas`), and for a progressive job its film (service/results.py ``Films``).

Reading a job's events once from the start and then only the new ones keeps a status poll cheap: one
indexed read of the events since the last poll."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import Any

from renderer import eta
from .queue import JobRecord, QueueBackend

# A running job's estimate is made again at most this often (seconds) while only more measurements arrive: a
# progressive job's reads every pixel of its film, and every long poll and stream update asks for it (it was
# the API's largest CPU cost during a progressive job); in between, the last estimate is counted down.
ETA_EVERY = 1.0
# ... except while the measurements are few: once the job's stored batches have grown by this factor since the
# last estimate, it is made again at once.  The first estimate comes from a job's first two or three batches
# (a worker's first batch of a job is a small one), and counted down for ETA_EVERY it was all a job of a few
# seconds showed for its first third (often down to zero with most of the job to go; bench/RESULTS.md, `eta`);
# growth by a factor re-estimates a few times more early on, and no more often than ETA_EVERY later.
ETA_GROWTH = 1.25


class _Measures:
    def __init__(self) -> None:
        self.after = 0  # the last event seq read
        self.revision = 0
        # batch key -> [end, seconds per tile, tiles, first-pass pixels, refinement samples, first-pass samples]
        self.batches: dict[Any, list] = {}
        self.first_pixels = 0  # pixels that have had their first pass
        # first-pass tiles: (x0, y0) -> [x1, y1, rays, batch key]; what the job's cost per pixel is, where
        self.tiles: dict[tuple[int, int], list] = {}
        # the tiles of a job by passes awaiting their second pass (the first pass's top-up): (x0, y0) -> (x1, y1,
        # the samples it will take, which their tile events tell exactly)
        self.topup: dict[tuple[int, int], tuple[int, int, int]] = {}
        # ... and those that have had it, with the samples it took: what the job's tiles take after their top-up is
        # measured on these
        self.topped: dict[tuple[int, int], tuple[int, int, int]] = {}
        # the last estimate, (what it was made from, when, the estimate): while nothing new is measured the
        # estimate only moves with the clock (renderer/eta.py's are linear in `now` down to zero), so it is
        # shifted rather than made again (a progressive one reads the whole film)
        self.last: tuple[Any, float, eta.Estimate | None] | None = None
        self.lock = threading.Lock()

    def add(self, ev) -> None:
        d = ev.data
        if ev.kind == "state" and d.get("revision", 0) != self.revision:  # continued: measure the new run only
            self.revision = d.get("revision", 0)
            self.batches.clear()
            self.tiles.clear()
            self.topup.clear()
            self.topped.clear()
            return
        if ev.kind != "tile":
            return
        seconds = d.get("render_seconds")
        if seconds is None:
            return
        pixels = (d["x1"] - d["x0"]) * (d["y1"] - d["y0"])
        first = d.get("pass", 0) == 0
        # a tile awaiting its top-up: after its pass 0, or a later pass given away before it (service/worker.py)
        if (first or d.get("topup")) and d.get("more") and "next_samples" in d:
            self.topup[(d["x0"], d["y0"])] = (d["x1"], d["y1"], int(d["next_samples"]))
        else:
            had = self.topup.pop((d["x0"], d["y0"]), None)
            if had is not None:
                self.topped[(d["x0"], d["y0"])] = had
        # a worker's batch is stored in one transaction; older workers sent no batch key: the time and cost
        # it shares with its other tiles tell it
        key = d.get("batch") or (round(ev.created_at, 3), seconds)
        b = self.batches.setdefault(key, [ev.created_at, float(seconds), 0, 0, 0, 0])
        b[0] = max(b[0], ev.created_at)
        b[2] += 1
        if first:
            b[3] += pixels
            b[5] += int(d.get("samples", 0))
            self.first_pixels += pixels
            self.tiles[(d["x0"], d["y0"])] = [d["x1"], d["y1"], int(d.get("rays", 0)), key]
        else:
            b[4] += int(d.get("samples", 0))

    def layout(self, width: int, height: int, tile_size: int) -> tuple[list, list]:
        """(finished tiles (centre x, y, pixels, cost), tiles left (centre x, y, pixels)) of a job of first passes:
        a tile's cost is its batch's render seconds shared out by the tiles' rays (by pixels without rays)."""
        rays: dict[Any, float] = {}
        for x1, y1, r, key in self.tiles.values():
            rays[key] = rays.get(key, 0) + r
        done = []
        for (x0, y0), (x1, y1, r, key) in self.tiles.items():
            end, per_tile, n, px, _, _ = self.batches[key]
            px_tile = (x1 - x0) * (y1 - y0)
            share = r / rays[key] if rays[key] > 0 else px_tile / max(px, 1)
            done.append(((x0 + x1) / 2, (y0 + y1) / 2, px_tile, per_tile * n * share))
        todo = []
        for y0 in range(0, height, tile_size):
            for x0 in range(0, width, tile_size):
                if (x0, y0) not in self.tiles:
                    x1, y1 = min(x0 + tile_size, width), min(y0 + tile_size, height)
                    todo.append(((x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) * (y1 - y0)))
        return done, todo

    def batch_list(self) -> list[eta.Batch]:
        out = []
        for key, (end, per_tile, tiles, px, smp, fs) in self.batches.items():
            worker = key.rpartition(":")[0] if isinstance(key, str) else ""
            out.append(eta.Batch(end, per_tile * tiles, px, smp, fs, tiles, worker))
        return sorted(out, key=lambda b: b.end)


class Etas:
    """Remaining-time estimates of recent jobs (at most `max_jobs` followed, the least recently asked dropped)."""

    def __init__(self, max_jobs: int = 1024):
        self.max_jobs = max_jobs
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, _Measures] = OrderedDict()

    def _measures(self, job_id: str) -> _Measures:
        with self._lock:
            m = self._jobs.get(job_id)
            if m is None:
                m = self._jobs[job_id] = _Measures()
            self._jobs.move_to_end(job_id)
            while len(self._jobs) > self.max_jobs:
                self._jobs.popitem(last=False)
            return m

    def forget(self, job_id: str) -> None:
        with self._lock:
            self._jobs.pop(job_id, None)

    def estimate(self, queue: QueueBackend, job: JobRecord, films=None, now: float | None = None) -> eta.Estimate | None:
        """The job's remaining-time estimate now (None: not yet measurable, or the job will not finish: failed,
        cancelled).  `films` (the API's service.results.Films) gives a progressive job's pixels."""
        if job.status == "done":
            return eta.DONE
        if job.status != "running":
            return None
        now = time.time() if now is None else now
        m = self._measures(job.id)
        with m.lock:
            while True:
                evs = queue.events(job.id, m.after, 1000)
                for ev in evs:
                    m.add(ev)
                    m.after = ev.seq
                if len(evs) < 1000:
                    break
            passes = bool(job.meta.get("passes"))
            if passes and films is None:
                return None
            key = (len(m.batches), m.first_pixels, job.stop_pass, m.revision,
                   films.film_version(queue, job) if passes else None)
            if m.last is not None:
                last_key, then, est = m.last
                # unchanged, or changed only by a few more measurements within ETA_EVERY: the last estimate counted
                # down (a time limit reached, a continue or the first estimate are taken at once)
                if last_key == key or (est is not None and last_key[2:4] == key[2:4] and now - then < ETA_EVERY
                                       and key[0] < ETA_GROWTH * last_key[0]):
                    return None if est is None else est.shifted(now - then)
            layout = None if passes else m.layout(job.width, job.height, job.tile_size)
            topups = eta.TopUps([(x0, y0, x1, y1, s) for (x0, y0), (x1, y1, s) in m.topup.items()],
                                [(x0, y0, x1, y1, s) for (x0, y0), (x1, y1, s) in m.topped.items()]) if passes else None
            est = self._estimate(queue, job, films, m.batch_list(), m.first_pixels, now, layout, topups)
            m.last = (key, now, est)
            return est

    @staticmethod
    def _estimate(queue: QueueBackend, job: JobRecord, films, batches: list, first_pixels: int,
                  now: float, layout=None, topups=None) -> eta.Estimate | None:
        total = job.width * job.height
        if not job.meta.get("passes"):
            return eta.tile_job(batches, total, min(first_pixels, total), now,
                                tiles_left=max(job.tiles_total - job.tiles_done, 0), layout=layout)
        n, err, done, decay = films.eta_inputs(queue, job)
        limit_end = job.limit_end(now)
        if limit_end is not None and job.stop_pass == 0:
            limit_end = min(limit_end, now)
        # (a job stored before jobs kept max_samples has it in its meta as max_spp)
        max_samples = job.max_samples or int(job.meta.get("max_spp") or 1 << 16)
        return eta.progressive_job(batches, total, done, n, err, float(job.meta.get("target_error", 0.0)),
                                   max_samples, decay, now, limit_end, tile_size=job.tile_size, topups=topups)

    def progress(self, queue: QueueBackend, job: JobRecord, out: dict, films=None) -> dict:
        """Set `out`'s eta and eta_range (a job's public progress) from the estimate; return `out`."""
        est = self.estimate(queue, job, films)
        if est is None:
            out.update(eta=None, eta_range=None)
        else:
            out.update(est.public())
        return out
