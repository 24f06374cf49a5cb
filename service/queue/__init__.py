"""The job queue behind one interface (:class:`QueueBackend`); see base.py for the semantics."""

from __future__ import annotations

from .base import (TERMINAL, Completion, Event, JobRecord, Lease, NewJob, QueueBackend, QueueFull, QueueUnavailable,
                   TileDone, TileInfo)

__all__ = ["TERMINAL", "Completion", "Event", "JobRecord", "Lease", "NewJob", "QueueBackend", "QueueFull",
           "QueueUnavailable", "TileDone", "TileInfo", "open_queue"]


def open_queue(settings) -> QueueBackend:
    """Return the backend `settings.queue_backend` names, on `settings.data_dir` (redis: on `settings.broker`).

    A Redis broker that cannot be reached within `settings.broker_wait` seconds raises
    ``service.queue.redis.BrokerUnavailable``."""
    if settings.queue_backend == "sqlite":
        from .sqlite import SQLiteQueue

        settings.ensure_dirs()
        return SQLiteQueue(settings.db_path, max_attempts=settings.max_attempts,
                           busy_timeout_ms=int(settings.store_busy_seconds * 1000))
    if settings.queue_backend == "redis":
        from .redis import RedisQueue

        return RedisQueue(settings.broker, max_attempts=settings.max_attempts, ttl=settings.redis_ttl,
                          connect_timeout=settings.broker_wait)
    if settings.queue_backend == "memory":
        from .memory import MemoryQueue

        return MemoryQueue(max_attempts=settings.max_attempts)
    raise ValueError(f"unknown queue backend {settings.queue_backend!r} (sqlite, redis, memory)")
