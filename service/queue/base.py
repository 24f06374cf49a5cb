"""The queue interface: the one seam between the API / workers and a storage backend.

A backend stores jobs, their tiles (with leases and results) and a per-job event
log.  Every backend must pass ``tests/service/test_queue_conformance.py``.

Semantics (all backends):

* ``create_job`` stores a job (a ``NewJob``) in state ``queued`` with one queued
  tile per entry of its ``tiles`` and appends a ``state`` event (seq 1).
* ``lease`` hands out the next tile: highest job priority first, FIFO (job
  submission order) within a priority, then tile index.  A tile is leasable when
  it is ``queued``, or ``leased`` with an expired lease.  Leasing increments the
  tile's ``attempts``; an expired tile that already used ``max_attempts`` fails its
  job ("poison tile") instead of being leased again.  The first lease of a job
  moves it to ``running`` (event ``state``).
* ``heartbeat`` extends a lease; it returns False when the lease is no longer
  held (expired and taken by someone else, job cancelled/failed/deleted) — the
  worker must then abandon the tile.  ``heartbeat_many`` does it for several
  leases at once (a worker's batch of tiles); ``lease_more`` leases more tiles of
  one job and ``complete_many`` stores several results, each as the one-tile
  call would.
* ``complete`` stores the result if the lease is still held, appends a ``tile``
  event, and when it was the last tile marks the job ``done`` and appends the
  ``final`` event, all atomically.  A result for a lost lease is discarded.
* **Passes.**  A tile is leased for a *pass* (``Lease.pass_no``, 0 first).  A
  completion that says ``more`` (a progressive tile whose pixels still refine)
  stores the tile's state (``Lease.state``, read by the next pass's worker) and
  re-queues the tile for the next pass, attempts reset; without ``more`` the tile is
  done.  Within a job, lower passes are leased first: the whole frame gets pass 0,
  then pass 1, and so on.  A job whose ``meta["time_limit"]`` (seconds) has run out
  since it started (or was continued) starts no more refinement: ``stop_pass``
  becomes 0, the tiles that still need their first pass get it (the image is always
  full), tiles waiting for a later pass are done with what they have, and a pass in
  flight ends its tile.  (Finishing the whole pass in progress instead would overshoot
  the limit by up to that pass's length, and a later pass costs about as much as all
  before it together: each doubles the samples of the pixels still refining.)
  ``continue_job`` re-queues every tile of a done job for its next pass (a new scene
  revision, e.g. a tighter target), but for the tiles settled at the new target: a
  completion without ``more`` may say ``settled``, the loosest target below which the
  tile's next pass would change it (renderer/progressive.py ``settled_at``), and a
  continue to a target at or above it (``max_spp`` unchanged) leaves the tile done, its
  result and state as they are, instead of leasing a pass that traces nothing.  Only the
  tile's last completion counts: one with ``more`` (or without ``settled``) clears it.
  A continue that leaves every tile done ends the job at once.
* ``fail`` records an error; the tile is re-queued, or after ``max_attempts``
  attempts the job fails with the reason.
* ``release`` gives a lease back without counting the attempt (clean shutdown);
  ``release_worker`` gives back every lease of a worker that died, counting it.
* **Outages.**  Lease time runs only while the store is heard from.  ``lease``, ``lease_more`` and
  ``heartbeat`` are the calls workers make all the time (an idle worker polls, a busy one heartbeats); when
  one of them finds the previous such call longer ago than a third of its own ``lease_seconds``
  (``SILENCE_SHARE``), every lease held is extended by the silence beyond that third, before anything
  else.  A broker that nobody could reach for longer than a lease, or a disk so full that no call went
  through, therefore expires no lease: its holder heartbeats again when the store is back, and the tile's
  attempts count only failures of the tile itself (an exception in rendering, a worker that died holding
  it, a lease that expired while other calls were heard).  The price: when no worker at all talks to the
  store, the lease of a worker that died meanwhile expires that much later (a supervisor releases the
  leases of the workers it sees die at once, ``release_worker``).
* Terminal states are ``done``, ``failed``, ``cancelled``; the ``final`` event is
  the last event of a job.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Collection, NamedTuple

from ..errors import QueueFull, QueueUnavailable  # part of this interface; defined apart so the asset store can raise them
from ..progress import progress_of

TERMINAL = ("done", "failed", "cancelled")
# A silence of the workers' calls longer than lease_seconds / SILENCE_SHARE does not count against leases
# (module docstring, "Outages"): workers heartbeat at least twice a lease (Settings), so in normal work the
# calls are never that far apart, and a lease has at least half of itself left when an outage begins.
SILENCE_SHARE = 3
STATUSES = ("queued", "running", "done", "failed", "cancelled")


@dataclass(frozen=True)
class NewJob:
    """What a job is when it is submitted, as ``create_job`` stores it (service.rendering.prepare_job makes it from
    a job body): its scene, name, priority, image and tiling, options and the heatmap's scale.  The job id and the
    queue limits it is admitted under are not part of it: a batch pairs ids with its jobs, and the limits are the
    server's."""

    scene_json: str
    name: str | None
    priority: int
    width: int
    height: int
    tile_size: int
    tiles: Collection[dict]  # {"index", "x0", "y0", "x1", "y1"} per tile, in render order (a list or a TileGrid)
    batch_id: str | None = None
    meta: dict | None = None  # job options (service.rendering.job_options), passes, time_limit, data_files, sweep
    max_samples: int = 0  # JobRecord.max_samples

    @property
    def pixels(self) -> int:
        """The pixels the job adds to the queue (what max_queued_pixels counts)."""
        return self.width * self.height


@dataclass
class JobRecord:
    id: str
    name: str | None
    status: str
    priority: int
    seq: int  # submission order
    created_at: float
    started_at: float | None
    finished_at: float | None
    width: int
    height: int
    tile_size: int
    tiles_total: int
    tiles_done: int
    rays: int
    samples: int
    error: str | None
    batch_id: str | None
    meta: dict[str, Any] = field(default_factory=dict)
    revision: int = 0  # the scene's revision: 0 as submitted, +1 at each continue_job
    passes: int = 0  # passes started over the frame: 1 + the highest pass any tile has completed
    stop_pass: int | None = None  # 0 once its time limit has run out: no refinement pass starts after that
    limit_from: float | None = None  # when the time limit started counting (the start, or the last continue)
    # the most camera samples a pixel of the job can take (renderer.stats.max_samples_per_pixel of its scene's
    # sampling; the heatmap's scale): set at create_job and continue_job, 0 for a job stored without it
    max_samples: int = 0
    # The scene is not part of the record: every status poll and job list reads records, and a scene with
    # large inline meshes is megabytes of JSON.  QueueBackend.get_scene_json reads it, as Lease.scene_json does.

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

    def limit_end(self, t: float) -> float | None:
        """When the job's time limit runs out on the queue's clock (now()): its meta's time_limit counted from its
        start, or from its last continue (from `t`, now, before it has started); None for a job without one."""
        limit = (self.meta or {}).get("time_limit")
        return None if not limit else (self.limit_from or self.started_at or t) + float(limit)

    @property
    def progress(self) -> dict[str, Any]:
        """The job's progress (tiles, rays, samples, elapsed; eta 0 when done) as the record alone gives it
        (service.progress.progress_of); the API adds a running job's estimate (service/etatrack.py)."""
        return progress_of(self)


@dataclass
class Lease:
    lease_id: str
    job_id: str
    index: int
    x0: int
    y0: int
    x1: int
    y1: int
    attempts: int
    expires_at: float
    job_name: str | None
    read_scene: Callable[[str], str | None] | None = field(default=None, repr=False, compare=False)
    _scene_json: str | None = field(default=None, repr=False, compare=False)
    pass_no: int = 0  # the pass this lease is for (0: the tile's first)
    revision: int = 0  # the job's scene revision when leased (JobRecord.revision)
    read_state: Callable[[str, int], bytes | None] | None = field(default=None, repr=False, compare=False)

    @property
    def scene_json(self) -> str | None:
        """The job's scene JSON (None if the job is gone), read from the store when first asked for: a worker that
        has parsed the job's scene already never reads it again (megabytes for a scene with large inline meshes)."""
        if self._scene_json is None and self.read_scene is not None:
            self._scene_json = self.read_scene(self.job_id)
        return self._scene_json

    @property
    def state(self) -> bytes | None:
        """The tile's state stored by its previous pass (None at pass 0), read from the store when asked for."""
        if self.pass_no == 0 or self.read_state is None:
            return None
        return self.read_state(self.job_id, self.index)


@dataclass
class Event:
    job_id: str
    seq: int
    kind: str  # state | tile | final
    data: dict[str, Any]
    created_at: float
    gid: int = 0  # backend-wide order (for followers)


@dataclass
class TileInfo:
    index: int
    state: str  # queued | leased | done | cancelled
    attempts: int
    x0: int
    y0: int
    x1: int
    y1: int
    error: str | None = None
    passes: int = 0  # passes the tile has completed (its result is that of the last)


@dataclass
class TileDone:
    """A finished (tile, pass) for ``complete_many``: its result blob, rays and camera samples traced in this pass,
    extra fields for its ``tile`` event, and for passes its state and whether it wants another pass."""

    lease_id: str
    result: bytes
    rays: int
    samples: int
    data: dict | None = None
    state: bytes | None = None
    more: bool = False
    settled: float | None = None  # without `more`: the loosest target a continue would change it at (None: any)


def in_batch(batch_id: str, jobs: list[tuple[str, NewJob]]) -> list[tuple[str, NewJob]]:
    """Return the (job id, NewJob) pairs of a batch with each job's batch_id set to `batch_id`."""
    return [(job_id, dataclasses.replace(job, batch_id=batch_id)) for job_id, job in jobs]


def as_done(item) -> TileDone:
    """Return `item` as a TileDone (it may be one, or a tuple of its fields)."""
    return item if isinstance(item, TileDone) else TileDone(*item)


# ---------------------------------------------------------------- the job record and the events, as stored
# One definition for every backend.  A job record is stored as JOB_FIELDS (SQLite columns, Redis hash fields) and
# read back with `job_record`; the memory backend makes a new one with `new_job`.  The data of each event kind is
# built by `queued_event`, `running_event`, `TileEvent.data` and `final_event`; the Redis backend's Lua writes the
# same JSON (the tile event from TILE_EVENT_FIELDS, service/queue/redis.py), and
# tests/service/test_queue_conformance.py compares every key of the records and of every event kind across the
# backends.

# how each field of a JobRecord is read from its stored value (bytes from Redis, SQLite's own types, or None)
_READ: dict[str, Callable[[Any], Any]] = {}


def _text(v):
    return None if v is None else v.decode() if isinstance(v, bytes) else str(v)


def _number(kind, default=None):
    def read(v):
        if isinstance(v, bytes):
            v = v.decode()
        return default if v is None or v == "" else kind(v)
    return read


def _meta(v):
    if isinstance(v, dict):
        return dict(v)
    return json.loads(v or "{}")


_READ.update(id=_text, name=_text, status=_text, priority=_number(int), seq=_number(int),
             created_at=_number(float), started_at=_number(float), finished_at=_number(float), width=_number(int),
             height=_number(int), tile_size=_number(int), tiles_total=_number(int), tiles_done=_number(int, 0),
             rays=_number(int, 0), samples=_number(int, 0), error=_text, batch_id=_text, meta=_meta,
             revision=_number(int, 0), passes=_number(int, 0), stop_pass=_number(int), limit_from=_number(float),
             max_samples=_number(int, 0))
JOB_FIELDS = tuple(f.name for f in dataclasses.fields(JobRecord))
assert set(_READ) == set(JOB_FIELDS), "every JobRecord field needs its reader in _READ"


def job_record(values) -> JobRecord | None:
    """Return the JobRecord of a job's stored values in JOB_FIELDS order (None if there is no such job: its id
    is None)."""
    if values is None or values[0] is None:
        return None
    return JobRecord(**{name: _READ[name](v) for name, v in zip(JOB_FIELDS, values, strict=True)})


def new_job(job_id: str, job: NewJob, seq: int, created_at: float) -> JobRecord:
    """Return the record of `job` just created as `job_id` (queued, nothing done)."""
    return JobRecord(job_id, job.name, "queued", job.priority, seq, created_at, None, None, job.width, job.height,
                     job.tile_size, len(job.tiles), 0, 0, 0, None, job.batch_id, dict(job.meta or {}),
                     max_samples=int(job.max_samples))


def queued_event(tiles_total: int) -> dict[str, Any]:
    """Return the data of the ``state`` event a job starts with."""
    return {"status": "queued", "tiles_total": tiles_total}


def running_event(revision: int | None = None) -> dict[str, Any]:
    """Return the data of the ``state`` event of a job that starts running: at its first lease (no `revision`), or
    continued (`revision`: its new scene revision)."""
    return {"status": "running"} if revision is None else {"status": "running", "revision": revision}


def final_event(status: str, error: str | None, tiles_done: int, tiles_total: int, rays: int,
                samples: int) -> dict[str, Any]:
    """Return the data of a job's ``final`` event (its last)."""
    return {"status": status, "error": error, "tiles_done": tiles_done, "tiles_total": tiles_total, "rays": rays,
            "samples": samples}


class TileEvent(NamedTuple):
    """A ``tile`` event: a (tile, pass) completed.  Its fields in order are the event's keys (TILE_EVENT_FIELDS: the
    Redis script formats them in this order), then come the worker's extra fields (TileDone.data)."""

    index: int  # the tile: its index, rectangle and the attempts its pass took
    x0: int
    y0: int
    x1: int
    y1: int
    attempts: int
    rays: int  # the pass's work
    samples: int
    tiles_done: int  # the job after it: tiles done of total, its rays and samples, seconds since it started
    tiles_total: int
    job_rays: int
    job_samples: int
    elapsed: float
    pass_no: int  # the pass completed (key "pass"), and whether the tile is queued for another
    more: bool
    max_samples: int  # the job's (JobRecord.max_samples): what a stream client scales the tile's heatmap by

    def data(self, extra: dict | None = None) -> dict[str, Any]:
        """Return the event's data: TILE_EVENT_FIELDS (`elapsed` to 0.1 ms), then `extra`."""
        ev = dict(zip(TILE_EVENT_FIELDS, self._replace(elapsed=round(self.elapsed, 4), more=bool(self.more),
                                                       max_samples=int(self.max_samples)), strict=True))
        ev.update(extra or {})
        return ev


# the keys of a tile event's data in order: TileEvent's fields ("pass" is a Python keyword, the field pass_no)
TILE_EVENT_FIELDS = tuple("pass" if f == "pass_no" else f for f in TileEvent._fields)


@dataclass
class Completion:
    accepted: bool
    job_done: bool = False


def _wrap_store_errors(fn):
    @functools.wraps(fn)
    def call(self, *args, **kw):
        try:
            return fn(self, *args, **kw)
        except QueueUnavailable:
            raise
        except self.backend_errors as exc:
            err = self.storage_error(exc)
            if err is None:
                raise
            raise err from exc

    call._wraps_store_errors = True
    return call


def now() -> float:
    return time.time()


class QueueBackend(ABC):
    """Storage for jobs, tiles, leases, results and events (see module docstring).

    A subclass lists its storage's exception types in `backend_errors`; every public method then re-raises
    them as :class:`QueueUnavailable` (with `storage_error` deciding the message and whether the store is full),
    so callers never import a backend's driver to catch its errors."""

    max_attempts: int = 3
    #: True when workers may run on other machines than the API (then the API writes the final images).
    shared: ClassVar[bool] = False
    #: exception types of the storage driver that mean "the store cannot be used now"
    backend_errors: ClassVar[tuple[type[BaseException], ...]] = ()

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if not cls.backend_errors:
            return
        for name, fn in list(vars(cls).items()):
            if name.startswith("_") or not callable(fn) or getattr(fn, "_wraps_store_errors", False):
                continue
            setattr(cls, name, _wrap_store_errors(fn))

    def storage_error(self, exc: BaseException) -> QueueUnavailable | None:
        """Return the QueueUnavailable for a storage failure `exc` (backends refine the message); None re-raises
        `exc` unchanged (it is not an outage)."""
        return QueueUnavailable(f"the job store is unavailable ({exc})")

    # ---------------------------------------------------------------- optional behaviour (defaults)
    def pending_finals(self) -> list[str]:
        """Done jobs whose final images the API must still write (shared backends only; else none)."""
        return []

    def finalized(self, job_id: str) -> None:
        """The API wrote the final images of `job_id` (shared backends may now expire its tile results)."""

    def asset_store(self, assets_dir):
        """Return the AssetStore that carries uploaded assets to this queue's workers (service/assetstore.py)."""
        from ..assetstore import AssetStore

        return AssetStore(assets_dir)

    def check(self) -> str | None:
        """None if the stored data reads back intact, else what is damaged (run once at start-up: it may read the
        whole store)."""
        return None

    def housekeeping(self) -> None:
        """Store maintenance the API runs in the background about twice a second, off the workers' path (SQLite:
        checkpoint its write-ahead log); a no-op by default."""

    def doorbell(self, role: str | None = None):
        """Return a Doorbell (service/doorbell.py) on this queue: `role` "workers", "api", "leases" or "idle" to wait
        as that audience, None to ring only.  This default never rings (waiters poll); backends override it."""
        from ..doorbell import Doorbell

        return Doorbell(role)

    def writable(self) -> str | None:
        """None if the store accepts writes, else why not (e.g. the disk is full); cheap, may be cached."""
        return None

    # ---------------------------------------------------------------- jobs
    @abstractmethod
    def create_job(self, job_id: str, job: NewJob, limits: dict[str, int] | None = None) -> JobRecord:
        """Store `job` as the queued job `job_id`; raise QueueFull if `limits` (max_queued_jobs, max_queued_pixels)
        would be exceeded."""

    @abstractmethod
    def get_job(self, job_id: str) -> JobRecord | None: ...

    @abstractmethod
    def get_scene_json(self, job_id: str) -> str | None:
        """Return the scene JSON a job was created with (None for an unknown job)."""

    @abstractmethod
    def list_jobs(
        self, status: str | None = None, batch_id: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[JobRecord], int]:
        """Return (jobs newest first, total matching)."""

    @abstractmethod
    def cancel_job(self, job_id: str) -> JobRecord | None:
        """Cancel a queued/running job (queued tiles dropped, leases invalidated); no-op on terminal jobs."""

    @abstractmethod
    def delete_job(self, job_id: str) -> bool:
        """Remove a terminal job with its tiles and events; return False if missing or not terminal."""

    @abstractmethod
    def fail_job(self, job_id: str, error: str) -> None: ...

    @abstractmethod
    def set_job_meta(self, job_id: str, key: str, value: Any) -> None: ...

    @abstractmethod
    def status_counts(self) -> dict[str, int]: ...

    @abstractmethod
    def tiles_done_since(self, t: float) -> int:
        """Tiles completed at or after time `t` (for the tiles/s metric)."""

    @abstractmethod
    def queued_tiles(self) -> int:
        """Tiles waiting (queued, or leased with an expired lease) in live jobs."""

    # ---------------------------------------------------------------- tiles
    @abstractmethod
    def lease(self, worker_id: str, lease_seconds: float) -> Lease | None: ...

    @abstractmethod
    def heartbeat(self, lease_id: str, lease_seconds: float) -> bool: ...

    @abstractmethod
    def lease_more(self, worker_id: str, lease_seconds: float, job_id: str, n: int) -> list[Lease]:
        """Lease up to `n` more leasable tiles of job `job_id` (a worker filling a batch) in one transaction;
        return them in order.

        Each is leased as by `lease` (attempts counted; an expired tile out of attempts is left for `lease` to
        poison).  No other job is touched: not leased, not started."""

    def complete_many(self, items: list) -> list[Completion]:
        """Complete several leases at once (a worker's batch): `items` are TileDone (or tuples of its fields);
        return one Completion per item, as `complete` would in that order.

        This default calls `complete` per item; backends override it to store the batch in one transaction."""
        out = []
        for it in map(as_done, items):
            out.append(self.complete(it.lease_id, it.result, rays=it.rays, samples=it.samples, data=it.data,
                                     state=it.state, more=it.more, settled=it.settled))
        return out

    def heartbeat_many(self, lease_ids: list[str], lease_seconds: float) -> list[bool]:
        """Extend several leases (a worker's batch); return, per lease id in order, what `heartbeat` would.

        This default calls `heartbeat` per lease; backends override it to do it in one round trip."""
        return [self.heartbeat(i, lease_seconds) for i in lease_ids]

    @abstractmethod
    def complete(self, lease_id: str, result: bytes, *, rays: int, samples: int, data: dict | None = None,
                 state: bytes | None = None, more: bool = False, settled: float | None = None) -> Completion: ...

    @abstractmethod
    def continue_job(self, job_id: str, scene_json: str, meta: dict, limits: dict[str, int] | None = None,
                     max_samples: int | None = None, target: float | None = None) -> JobRecord | None:
        """Refine a done job further: store its new scene (revision + 1), `meta` and (given) its new `max_samples`,
        and re-queue every tile for its next pass from its stored state, but (given `target`, the new target_error
        of a continue whose max_spp stays) those settled at it ("Passes" above); return the record, or None when
        the job is not a done job of passes.  Raises QueueFull as create_job does."""

    @abstractmethod
    def tile_state(self, job_id: str, index: int) -> bytes | None:
        """Return the state a tile's last pass stored (None if none)."""

    @abstractmethod
    def fail(self, lease_id: str, error: str) -> None: ...

    @abstractmethod
    def release(self, lease_id: str) -> None: ...

    @abstractmethod
    def release_worker(self, worker_id: str, reason: str = "worker died") -> int:
        """Re-queue every tile `worker_id` holds (attempts count); return how many."""

    @abstractmethod
    def lease_owners(self) -> list[str]:
        """Worker ids currently holding a lease."""

    @abstractmethod
    def tiles(self, job_id: str) -> list[TileInfo]: ...

    @abstractmethod
    def tile_results(self, job_id: str) -> list[tuple[int, bytes]]:
        """(index, result) of every finished tile, by index."""

    @abstractmethod
    def tile_result(self, job_id: str, index: int) -> bytes | None: ...

    # ---------------------------------------------------------------- events
    @abstractmethod
    def events(self, job_id: str, after_seq: int = 0, limit: int = 100) -> list[Event]: ...

    @abstractmethod
    def last_gid(self) -> int:
        """The backend-wide id of the newest event (0 if none)."""

    @abstractmethod
    def changed_jobs(self, after_gid: int, limit: int = 1000) -> tuple[list[str], int]:
        """Job ids with events after `after_gid`, and the new high-water mark."""

    # ---------------------------------------------------------------- batches
    @abstractmethod
    def create_batch(self, batch_id: str, job_ids: list[str], meta: dict | None = None) -> None: ...

    def create_batch_jobs(self, batch_id: str, jobs: list[tuple[str, NewJob]], meta: dict | None = None,
                          limits: dict[str, int] | None = None) -> list[str]:
        """Store every job of a batch (`jobs`: (job id, NewJob); each is stored with `batch_id`) and the batch, all or
        nothing; raise QueueFull (storing none) if the batch as a whole exceeds `limits`.  Returns the ids.

        This default creates the jobs one by one and removes them again on QueueFull (a reader may briefly see
        part of the batch); backends with transactions override it to store the batch in one."""
        limits = limits or {}
        live = sum(n for s, n in self.status_counts().items() if s in ("queued", "running"))
        if "max_queued_jobs" in limits and live + len(jobs) > limits["max_queued_jobs"]:
            raise QueueFull("max_queued_jobs", f"the queue is full: {live} jobs queued or running, the batch adds "
                            f"{len(jobs)} (limit max_queued_jobs={limits['max_queued_jobs']}); retry later")
        ids: list[str] = []
        try:
            for job_id, job in in_batch(batch_id, jobs):
                self.create_job(job_id, job, limits)
                ids.append(job_id)
        except BaseException:
            for jid in ids:
                self.cancel_job(jid)
                self.delete_job(jid)
            raise
        self.create_batch(batch_id, ids, meta)
        return ids

    @abstractmethod
    def get_batch(self, batch_id: str) -> dict | None:
        """{'id', 'created_at', 'job_ids', 'meta'} or None."""

    def close(self) -> None:  # pragma: no cover - optional
        pass
