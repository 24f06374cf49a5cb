"""The queue interface: the one seam between the API / workers and a storage backend.

A backend stores jobs, their tiles (with leases and results) and a per-job event
log.  Every backend must pass ``tests/service/test_queue_conformance.py``.

Semantics (all backends):

* ``create_job`` stores a job in state ``queued`` with one queued tile per entry
  of ``tiles`` and appends a ``state`` event (seq 1).
* ``lease`` hands out the next tile: highest job priority first, FIFO (job
  submission order) within a priority, then tile index.  A tile is leasable when
  it is ``queued``, or ``leased`` with an expired lease.  Leasing increments the
  tile's ``attempts``; an expired tile that already used ``max_attempts`` fails its
  job ("poison tile") instead of being leased again.  The first lease of a job
  moves it to ``running`` (event ``state``).
* ``heartbeat`` extends a lease; it returns False when the lease is no longer
  held (expired and taken by someone else, job cancelled/failed/deleted) — the
  worker must then abandon the tile.
* ``complete`` stores the result if the lease is still held, appends a ``tile``
  event, and when it was the last tile marks the job ``done`` and appends the
  ``final`` event, all atomically.  A result for a lost lease is discarded.
* ``fail`` records an error; the tile is re-queued, or after ``max_attempts``
  attempts the job fails with the reason.
* ``release`` gives a lease back without counting the attempt (clean shutdown);
  ``release_worker`` gives back every lease of a worker that died, counting it.
* Terminal states are ``done``, ``failed``, ``cancelled``; the ``final`` event is
  the last event of a job.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

TERMINAL = ("done", "failed", "cancelled")
STATUSES = ("queued", "running", "done", "failed", "cancelled")


class QueueFull(Exception):
    """The queue refuses a job because a total limit is reached; `limit` names it."""

    def __init__(self, limit: str, message: str):
        self.limit = limit
        super().__init__(message)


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
    scene_json: str
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL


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
    scene_json: str
    job_name: str | None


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


@dataclass
class Completion:
    accepted: bool
    job_done: bool = False


def now() -> float:
    return time.time()


class QueueBackend(ABC):
    """Storage for jobs, tiles, leases, results and events (see module docstring)."""

    max_attempts: int = 3

    # ---------------------------------------------------------------- jobs
    @abstractmethod
    def create_job(
        self,
        job_id: str,
        *,
        scene_json: str,
        name: str | None,
        priority: int,
        width: int,
        height: int,
        tile_size: int,
        tiles: list[dict],
        batch_id: str | None = None,
        meta: dict | None = None,
        limits: dict[str, int] | None = None,
    ) -> JobRecord:
        """Store a queued job; raise QueueFull if `limits` (max_queued_jobs, max_queued_pixels) would be exceeded."""

    @abstractmethod
    def get_job(self, job_id: str) -> JobRecord | None: ...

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
    def complete(self, lease_id: str, result: bytes, *, rays: int, samples: int, data: dict | None = None) -> Completion: ...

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

    @abstractmethod
    def get_batch(self, batch_id: str) -> dict | None:
        """{'id', 'created_at', 'job_ids', 'meta'} or None."""

    def close(self) -> None:  # pragma: no cover - optional
        pass
