"""The storage failures every layer of the service raises and the API maps to statuses.

`QueueFull` and `QueueUnavailable` belong to the queue interface (``service.queue`` re-exports them); they
live in this leaf module so that what the queue uses (the asset store, the decoded-data cache) can raise
them without importing the queue and its backends.
"""

from __future__ import annotations

import errno
from pathlib import Path

__all__ = ["QueueFull", "QueueUnavailable", "disk_error"]


class QueueFull(Exception):
    """The queue refuses a job because a total limit is reached; `limit` names it."""

    def __init__(self, limit: str, message: str):
        self.limit = limit
        super().__init__(message)


class QueueUnavailable(Exception):
    """The store cannot serve the call now (database busy or corrupt, disk full, broker unreachable).

    Every backend raises this, and only this, for failures of its storage (its own exception is the
    ``__cause__``); the API answers 503 (507 when `full`), workers retry later.  `full` is True when the store
    has no space left."""

    def __init__(self, message: str, *, full: bool = False):
        self.full = full
        super().__init__(message)


def disk_error(exc: OSError, where: Path) -> QueueUnavailable | OSError:
    """Return the QueueUnavailable (full: a 507) for a write that failed for want of space, else `exc`."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return QueueUnavailable(f"the disk of {where} is full: new jobs and uploads are refused until space is "
                                "freed; finished jobs stay readable", full=True)
    return exc
