"""A job's progress as the API shows it (``progress`` of a job, and the ``progress`` frames of its stream).

A leaf module: the job record (``service.queue.base.JobRecord.progress``) and the event streams
(``service.events``) both read it.
"""

from __future__ import annotations

import time
from typing import Any

__all__ = ["progress_of"]


def progress_of(job, t: float | None = None) -> dict[str, Any]:
    """Return the progress of `job` (a ``service.queue.JobRecord``) at time `t` (default: now)."""
    t = t or time.time()
    elapsed = None
    if job.started_at is not None:
        elapsed = (job.finished_at or t) - job.started_at
    # a running job's estimate needs its measured batches: the API sets it (service/etatrack.py)
    eta = 0.0 if job.status == "done" else None
    return {
        "tiles_done": job.tiles_done,
        "tiles_total": job.tiles_total,
        "fraction": (job.tiles_done / job.tiles_total) if job.tiles_total else 1.0,
        "rays": job.rays,
        "samples": job.samples,
        "elapsed": None if elapsed is None else round(elapsed, 4),
        "eta": eta,
        "eta_range": None if eta is None else [eta, eta],
        "passes": job.passes if job.meta.get("passes") else None,
    }
