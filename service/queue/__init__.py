"""The job queue behind one interface (:class:`QueueBackend`); see base.py for the semantics."""

from __future__ import annotations

from .base import TERMINAL, Completion, Event, JobRecord, Lease, QueueBackend, QueueFull, TileInfo

__all__ = ["TERMINAL", "Completion", "Event", "JobRecord", "Lease", "QueueBackend", "QueueFull", "TileInfo",
           "open_queue"]


def open_queue(settings) -> QueueBackend:
    """Return the backend `settings.queue_backend` names, on `settings.data_dir`."""
    if settings.queue_backend == "sqlite":
        from .sqlite import SQLiteQueue

        settings.ensure_dirs()
        return SQLiteQueue(settings.db_path, max_attempts=settings.max_attempts)
    if settings.queue_backend == "memory":
        from .memory import MemoryQueue

        return MemoryQueue(max_attempts=settings.max_attempts)
    raise ValueError(f"unknown queue backend {settings.queue_backend!r} (sqlite, memory)")
