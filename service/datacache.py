"""The files that scenes' ``data:`` URIs are decoded into (``<data>/cache``), and the space they take.

A job's scene keeps its ``data:`` URIs, and each worker decodes them into ``<data>/cache/<sha256><suffix>``
(``renderer.assets.AssetResolver``), content-addressed, when it renders the job.  The API decodes them only to
check the job (image headers, triangle counts) in a folder of its own that it removes straight after, so a
refused job leaves nothing; an accepted job lists the names its URIs decode to in its ``meta`` (``data_files``),
and :func:`collect` removes the decoded files that no queued or running job lists.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Iterator

from .errors import QueueUnavailable, disk_error
from .queue import QueueBackend

log = logging.getLogger("tessera.datacache")

#: how often the API collects decoded files no live job needs (and once at start-up)
COLLECT_SECONDS = 600.0
#: files younger than this are left alone: a worker may have just decoded one for a job being submitted
GRACE_SECONDS = 60.0


def cache_dir(data_dir: str | os.PathLike) -> Path:
    return Path(data_dir) / "cache"


@contextlib.contextmanager
def checking_dir(data_dir: str | os.PathLike) -> Iterator[Path]:
    """A private folder to decode a job's ``data:`` URIs into while it is checked; removed afterwards, whatever
    the outcome.  A full disk is a QueueUnavailable (full)."""
    base = cache_dir(data_dir)
    path = base / f".checking-{uuid.uuid4().hex[:12]}"
    try:
        path.mkdir(parents=True)
        yield path
    except OSError as exc:
        err = disk_error(exc, base)
        if err is exc:
            raise
        raise err from exc
    finally:
        shutil.rmtree(path, ignore_errors=True)


def data_files(found: list[tuple], checked_in: Path) -> list[str]:
    """Return the cache file names of the ``data:`` URIs among resolved assets (service.rendering.resolve_assets:
    (kind, JSON path, local file)) that were decoded into `checked_in`."""
    return sorted({file.name for _, _, file in found if Path(file).parent == checked_in})


def _live_files(queue: QueueBackend, page: int = 500) -> set[str]:
    keep: set[str] = set()
    for status in ("queued", "running"):
        offset = 0
        while True:
            jobs, total = queue.list_jobs(status, None, page, offset)
            for job in jobs:
                keep.update((job.meta or {}).get("data_files", ()))
            offset += len(jobs)
            if not jobs or offset >= total:
                break
    return keep


def collect(queue: QueueBackend, data_dir: str | os.PathLike, grace: float = GRACE_SECONDS) -> int:
    """Remove decoded ``data:`` files that no queued or running job lists (and older than `grace` seconds),
    and checking folders left by an API that was killed; return how many were removed."""
    base = cache_dir(data_dir)
    if not base.is_dir():
        return 0
    cutoff = time.time() - grace
    keep = _live_files(queue)  # listed after the cutoff: a job submitted since lists a file no older than it
    removed = 0
    for entry in base.iterdir():
        try:
            st = entry.lstat()
            if st.st_mtime > cutoff:
                continue
            if entry.name.startswith(".checking-"):
                shutil.rmtree(entry, ignore_errors=True)
                removed += 1
            elif entry.is_file() and not entry.name.endswith(".tmp") and entry.name not in keep:
                entry.unlink()
                removed += 1
        except FileNotFoundError:
            continue
    return removed


def collect_quietly(queue: QueueBackend, data_dir: str | os.PathLike, grace: float = GRACE_SECONDS) -> None:
    """:func:`collect`, logging what it removed; a store outage is logged in one line and left for next time."""
    try:
        n = collect(queue, data_dir, grace)
    except QueueUnavailable as exc:
        log.warning("decoded data: files not collected: %s", exc)
        return
    except OSError as exc:
        log.warning("decoded data: files not collected: %s", exc)
        return
    if n:
        log.info("removed %d decoded data: file(s) that no live job needs", n)
