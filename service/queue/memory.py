"""An in-process queue backend (dicts under one lock): for tests and single-process embedding.

It implements exactly the semantics of :mod:`service.queue.base` (the conformance
suite runs against it too) but nothing is durable and other processes cannot see it.
"""

from __future__ import annotations

import copy
import itertools
import threading
import uuid
from typing import Any

from .base import (SILENCE_SHARE, Completion, Event, JobRecord, Lease, NewJob, QueueBackend, QueueFull, TileEvent,
                   TileInfo, final_event, new_job, now, queued_event, running_event)


class _Tile:
    __slots__ = ("job_id", "idx", "x0", "y0", "x1", "y1", "state", "priority", "job_seq", "lease_id",
                 "lease_owner", "lease_expires", "attempts", "error", "result", "pass_no", "tile_state", "settled")

    def __init__(self, job_id, d, priority, job_seq):
        self.job_id, self.idx = job_id, d["index"]
        self.x0, self.y0, self.x1, self.y1 = d["x0"], d["y0"], d["x1"], d["y1"]
        self.state, self.priority, self.job_seq = "queued", priority, job_seq
        self.lease_id = self.lease_owner = self.lease_expires = None
        self.attempts, self.error, self.result = 0, None, None
        self.pass_no, self.tile_state = 0, None  # the pass it is queued (leased) for; the state its last stored
        self.settled = None  # what its last pass said it is settled at (base.py, "Passes")

    def clear_lease(self):
        self.lease_id = self.lease_owner = self.lease_expires = None


class MemoryQueue(QueueBackend):
    def __init__(self, max_attempts: int = 3):
        self.max_attempts = max_attempts
        self._lock = threading.RLock()
        self._jobs: dict[str, JobRecord] = {}
        self._scenes: dict[str, str] = {}  # each job's scene JSON (not part of its record)
        self._tiles: dict[str, list[_Tile]] = {}
        self._leases: dict[str, _Tile] = {}
        self._events: dict[str, list[Event]] = {}
        self._batches: dict[str, dict] = {}
        self._seq = itertools.count(1)
        self._gid = 0
        self._bells: dict[str, set] = {}  # role -> ThreadDoorbells waiting (service/doorbell.py)
        self._heard: float | None = None  # the last lease, lease_more or heartbeat call (base.py, "Outages")
        self._bell_lock = threading.Lock()

    def doorbell(self, role: str | None = None):
        from ..doorbell import ThreadDoorbell

        return ThreadDoorbell(self._bells, self._bell_lock, role)

    # ------------------------------------------------------------ helpers
    def _event(self, job_id: str, kind: str, data: dict[str, Any], t: float) -> None:
        self._gid += 1
        log = self._events[job_id]
        log.append(Event(job_id, len(log) + 1, kind, copy.deepcopy(data), t, self._gid))

    def _finish(self, job_id: str, status: str, error: str | None, t: float) -> bool:
        job = self._jobs.get(job_id)
        if job is None or job.terminal:
            return False
        job.status, job.error, job.finished_at = status, error, t
        for tile in self._tiles[job_id]:
            if tile.state in ("queued", "leased"):
                if tile.lease_id:
                    self._leases.pop(tile.lease_id, None)
                tile.state = "cancelled"
                tile.clear_lease()
        self._event(job_id, "final", final_event(status, error, job.tiles_done, job.tiles_total, job.rays,
                                                 job.samples), t)
        return True

    def _poison(self, tile: _Tile, why: str, t: float) -> None:
        self._finish(tile.job_id, "failed", f"poison tile {tile.idx}: {why} ({tile.attempts} attempts)", t)

    def _hear(self, t: float, lease_seconds: float) -> None:
        # a worker's call at t: a silence before it longer than its share of the lease does not count against
        # the leases held (base.py, "Outages")
        if self._heard is not None:
            lost = t - self._heard - lease_seconds / SILENCE_SHARE
            if lost > 0:
                for x in self._leases.values():
                    if x.state == "leased":
                        x.lease_expires += lost
        self._heard = t if self._heard is None else max(self._heard, t)

    def _held(self, lease_id: str) -> _Tile | None:
        tile = self._leases.get(lease_id)
        if tile is None or tile.state != "leased" or tile.lease_id != lease_id:
            return None
        return tile

    # ------------------------------------------------------------ jobs
    def create_job(self, job_id: str, job: NewJob, limits=None) -> JobRecord:
        t = now()
        with self._lock:
            if limits:
                live = [j for j in self._jobs.values() if not j.terminal]
                px = sum(j.width * j.height for j in live)
                if "max_queued_jobs" in limits and len(live) + 1 > limits["max_queued_jobs"]:
                    raise QueueFull("max_queued_jobs", f"the queue is full: {len(live)} jobs queued or running "
                                    f"(limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
                if "max_queued_pixels" in limits and px + job.pixels > limits["max_queued_pixels"]:
                    raise QueueFull("max_queued_pixels", f"the queue is full: {px} pixels queued or running, this job "
                                    f"adds {job.pixels} (limit max_queued_pixels={limits['max_queued_pixels']}); retry later")
            seq = next(self._seq)
            record = new_job(job_id, job, seq, t)
            self._jobs[job_id] = record
            self._scenes[job_id] = job.scene_json
            self._tiles[job_id] = [_Tile(job_id, d, job.priority, seq) for d in job.tiles]
            self._events[job_id] = []
            self._event(job_id, "state", queued_event(record.tiles_total), t)
            if not record.tiles_total:
                self._finish(job_id, "done", None, t)
            return copy.deepcopy(record)

    def get_job(self, job_id):
        with self._lock:
            job = self._jobs.get(job_id)
            return copy.deepcopy(job) if job else None

    def get_scene_json(self, job_id):
        with self._lock:
            return self._scenes.get(job_id)

    def list_jobs(self, status=None, batch_id=None, limit=50, offset=0):
        with self._lock:
            jobs = [j for j in self._jobs.values()
                    if (status is None or j.status == status) and (batch_id is None or j.batch_id == batch_id)]
            jobs.sort(key=lambda j: -j.seq)
            return [copy.deepcopy(j) for j in jobs[offset:offset + limit]], len(jobs)

    def cancel_job(self, job_id):
        with self._lock:
            self._finish(job_id, "cancelled", None, now())
            return self.get_job(job_id)

    def fail_job(self, job_id, error):
        with self._lock:
            self._finish(job_id, "failed", error, now())

    def delete_job(self, job_id):
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or not job.terminal:
                return False
            del self._jobs[job_id], self._tiles[job_id], self._events[job_id], self._scenes[job_id]
            return True

    def set_job_meta(self, job_id, key, value):
        with self._lock:
            if job_id in self._jobs:
                self._jobs[job_id].meta[key] = copy.deepcopy(value)

    def status_counts(self):
        with self._lock:
            out: dict[str, int] = {}
            for j in self._jobs.values():
                out[j.status] = out.get(j.status, 0) + 1
            return out

    def tiles_done_since(self, t):
        with self._lock:
            return sum(1 for log in self._events.values() for e in log if e.kind == "tile" and e.created_at >= t)

    def queued_tiles(self):
        t = now()
        with self._lock:
            return sum(1 for ts in self._tiles.values() for x in ts
                       if x.state == "queued" or (x.state == "leased" and x.lease_expires < t))

    # ------------------------------------------------------------ tiles
    def lease(self, worker_id, lease_seconds):
        t = now()
        with self._lock:
            self._hear(t, lease_seconds)
            for ts in list(self._tiles.values()):
                for x in ts:
                    if x.state == "leased" and x.lease_expires < t and x.attempts >= self.max_attempts:
                        self._poison(x, f"lease expired, last error: {x.error or 'worker lost'}", t)
            cands = [x for ts in self._tiles.values() for x in ts
                     if x.state == "queued" or (x.state == "leased" and x.lease_expires < t)]
            if not cands:
                return None
            x = min(cands, key=lambda c: (-c.priority, c.job_seq, c.pass_no, c.idx))
            job = self._jobs[x.job_id]
            lease = self._take(x, job, worker_id, lease_seconds, t)
            if job.status == "queued":
                job.status, job.started_at = "running", t
                job.limit_from = job.limit_from or t
                self._event(job.id, "state", running_event(), t)
            return lease

    def _take(self, x: _Tile, job: JobRecord, worker_id: str, lease_seconds: float, t: float) -> Lease:
        # lease tile x to worker_id until t + lease_seconds; return the Lease
        if x.lease_id:
            self._leases.pop(x.lease_id, None)
        x.state, x.lease_id, x.lease_owner = "leased", uuid.uuid4().hex, worker_id
        x.lease_expires, x.attempts = t + lease_seconds, x.attempts + 1
        self._leases[x.lease_id] = x
        return Lease(x.lease_id, x.job_id, x.idx, x.x0, x.y0, x.x1, x.y1, x.attempts, x.lease_expires, job.name,
                     self.get_scene_json, pass_no=x.pass_no, revision=job.revision, read_state=self.tile_state)

    def lease_more(self, worker_id, lease_seconds, job_id, n):
        # this job's leasable tiles in index order (an expired one out of attempts is left for `lease` to
        # poison), as the SQLite backend takes them: other jobs are never touched
        t = now()
        with self._lock:
            self._hear(t, lease_seconds)
            job = self._jobs.get(job_id)
            if job is None or job.terminal or n <= 0:
                return []
            cands = [x for x in self._tiles[job_id] if x.state == "queued" or (
                x.state == "leased" and x.lease_expires < t and x.attempts < self.max_attempts)]
            out = [self._take(x, job, worker_id, lease_seconds, t)
                   for x in sorted(cands, key=lambda c: (c.pass_no, c.idx))[:n]]
            if out and job.status == "queued":
                job.status, job.started_at = "running", t
                job.limit_from = job.limit_from or t
                self._event(job.id, "state", running_event(), t)
            return out

    def heartbeat(self, lease_id, lease_seconds):
        t = now()
        with self._lock:
            self._hear(t, lease_seconds)
            x = self._held(lease_id)
            if x is None:
                return False
            x.lease_expires = t + lease_seconds
            return True

    def complete(self, lease_id, result, *, rays, samples, data=None, state=None, more=False, settled=None):
        t = now()
        with self._lock:
            x = self._held(lease_id)
            if x is None:
                return Completion(False)
            self._leases.pop(lease_id, None)
            job = self._jobs[x.job_id]
            done_pass, attempts = x.pass_no, x.attempts
            x.result, x.error = bytes(result), None
            if state is not None:
                x.tile_state = bytes(state)
            x.settled = None if more else settled
            x.clear_lease()
            job.rays += rays
            job.samples += samples
            job.passes = max(job.passes, done_pass + 1)
            limit = (job.meta or {}).get("time_limit")
            if limit and job.stop_pass is None and t - (job.limit_from or job.started_at or t) >= limit:
                # the time is up: no refinement pass starts any more (base.py, "Passes"); tiles waiting for one keep
                # what they have
                job.stop_pass = 0
                for y in self._tiles[job.id]:
                    if y.state == "queued" and y.pass_no > job.stop_pass:
                        y.state, y.pass_no = "done", y.pass_no - 1
                        job.tiles_done += 1
            again = more and (job.stop_pass is None or done_pass < job.stop_pass)
            if again:  # its next pass: a new tile lease from the queue, with fresh attempts
                x.state, x.pass_no, x.attempts = "queued", done_pass + 1, 0
            else:
                x.state = "done"
                job.tiles_done += 1
            ev = TileEvent(index=x.idx, x0=x.x0, y0=x.y0, x1=x.x1, y1=x.y1, attempts=attempts, rays=rays,
                           samples=samples, tiles_done=job.tiles_done, tiles_total=job.tiles_total, job_rays=job.rays,
                           job_samples=job.samples, elapsed=t - (job.started_at or t), pass_no=done_pass, more=again,
                           max_samples=job.max_samples)
            self._event(job.id, "tile", ev.data(data), t)
            finished = job.tiles_done >= job.tiles_total
            if finished:
                self._finish(job.id, "done", None, t)
            return Completion(True, finished)

    def continue_job(self, job_id, scene_json, meta, limits=None, max_samples=None, target=None):
        t = now()
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None or job.status != "done" or not (job.meta or {}).get("passes"):
                return None
            if limits:
                live = [j for j in self._jobs.values() if not j.terminal]
                if "max_queued_jobs" in limits and len(live) + 1 > limits["max_queued_jobs"]:
                    raise QueueFull("max_queued_jobs", f"the queue is full: {len(live)} jobs queued or running "
                                    f"(limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
            self._scenes[job_id] = scene_json
            job.meta = dict(meta)
            if max_samples is not None:
                job.max_samples = int(max_samples)
            job.revision += 1
            job.status, job.finished_at, job.error = "running", None, None
            job.tiles_done, job.stop_pass, job.limit_from = 0, None, t
            for x in self._tiles[job_id]:
                if target is not None and x.settled is not None and x.settled <= target:
                    job.tiles_done += 1  # settled at the new target: its pass would trace nothing
                    continue
                x.state, x.pass_no, x.attempts = "queued", x.pass_no + 1, 0
                x.clear_lease()
            self._event(job_id, "state", running_event(job.revision), t)
            if job.tiles_done >= job.tiles_total:
                self._finish(job_id, "done", None, t)
            return copy.deepcopy(job)

    def tile_state(self, job_id, index):
        with self._lock:
            for x in self._tiles.get(job_id, []):
                if x.idx == index:
                    return x.tile_state
            return None

    def fail(self, lease_id, error):
        t = now()
        with self._lock:
            x = self._held(lease_id)
            if x is None:
                return
            if x.attempts >= self.max_attempts:
                x.error = error
                self._poison(x, f"failed: {error}", t)
            else:
                self._leases.pop(lease_id, None)
                x.state, x.error = "queued", error
                x.clear_lease()

    def release(self, lease_id):
        with self._lock:
            x = self._held(lease_id)
            if x is None:
                return
            self._leases.pop(lease_id, None)
            x.state, x.attempts = "queued", max(x.attempts - 1, 0)
            x.clear_lease()

    def release_worker(self, worker_id, reason="worker died"):
        t = now()
        with self._lock:
            held = [x for x in self._leases.values() if x.lease_owner == worker_id and x.state == "leased"]
            for x in held:
                if x.attempts >= self.max_attempts:
                    self._poison(x, reason, t)
                else:
                    self._leases.pop(x.lease_id, None)
                    x.state, x.error = "queued", reason
                    x.clear_lease()
            return len(held)

    def lease_owners(self):
        with self._lock:
            return sorted({x.lease_owner for x in self._leases.values() if x.state == "leased" and x.lease_owner})

    def tiles(self, job_id):
        with self._lock:
            return [TileInfo(x.idx, x.state, x.attempts, x.x0, x.y0, x.x1, x.y1, x.error,
                             x.pass_no + (x.state == "done") if x.result is not None else 0)
                    for x in self._tiles.get(job_id, [])]

    def tile_results(self, job_id):
        with self._lock:
            return [(x.idx, x.result) for x in self._tiles.get(job_id, []) if x.result is not None]

    def tile_result(self, job_id, index):
        with self._lock:
            for x in self._tiles.get(job_id, []):
                if x.idx == index:
                    return x.result
            return None

    # ------------------------------------------------------------ events
    def events(self, job_id, after_seq=0, limit=100):
        with self._lock:
            return list(self._events.get(job_id, [])[after_seq:after_seq + limit])

    def last_gid(self):
        with self._lock:
            return self._gid

    def changed_jobs(self, after_gid, limit=1000):
        with self._lock:
            hits = [(e.gid, e.job_id) for log in self._events.values() for e in log if e.gid > after_gid]
            hits.sort()
            hits = hits[:limit]
            if not hits:
                return [], after_gid
            return sorted({j for _, j in hits}), hits[-1][0]

    # ------------------------------------------------------------ batches
    def create_batch_jobs(self, batch_id, jobs, meta=None, limits=None):
        with self._lock:  # every method takes this lock: no one sees part of the batch
            return super().create_batch_jobs(batch_id, jobs, meta, limits)

    def create_batch(self, batch_id, job_ids, meta=None):
        with self._lock:
            self._batches[batch_id] = {"id": batch_id, "created_at": now(), "job_ids": list(job_ids),
                                       "meta": dict(meta or {})}

    def get_batch(self, batch_id):
        with self._lock:
            b = self._batches.get(batch_id)
            return copy.deepcopy(b) if b else None
