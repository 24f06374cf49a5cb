"""Where a job's time goes: every process of the service can log the stages of a job's path to one file.

With ``TESSERA_STAGE_LOG=/path/stages.jsonl`` (``Settings.stage_log``) the API and every worker append one
JSON line per stage they run for a job::

    {"job": "<id>", "stage": "trace", "t0": 12.5, "t1": 12.9, "pid": 4242, "n": 16}

``t0`` and ``t1`` are ``time.monotonic()`` seconds (one clock for every process on a host), ``n`` what the
stage handled (tiles, bytes) where that means something.  Lines are written with one ``write`` on a file
opened for appending, so processes never interleave within a line.  `bench/bench_service.py` reads the
file to build the per-stage table and the job's critical path.  Off (the default), :func:`stage` costs
one attribute test.

Stages: ``admit.body``, ``admit.validate``, ``admit.store`` (API, per POST); ``wake`` (worker, from its
wake-up to its lease), ``lease``, ``scene`` (parse + assets), ``compile``, ``trace``, ``pack``, ``store``,
``final`` (worker, per batch or job); ``stream.encode`` (API, per event and format).
"""

from __future__ import annotations

import json
import os
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

_lock = threading.Lock()
_fd: int | None = None
_path: str | None = None
_current = threading.local()  # the job this thread works for (see `working_on`)


def configure(path: str | os.PathLike | None) -> None:
    """Log stages to `path` from now on in this process (None: stop logging)."""
    global _fd, _path
    with _lock:
        if _fd is not None:
            os.close(_fd)
            _fd = None
        _path = None if path is None else str(path)
        if _path is not None:
            Path(_path).parent.mkdir(parents=True, exist_ok=True)
            _fd = os.open(_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)


def enabled() -> bool:
    """Return whether this process logs stages."""
    return _fd is not None


def record(job: str | None, stage: str, t0: float, t1: float, n: int | None = None) -> None:
    """Log one stage of `job` that ran from monotonic time `t0` to `t1` (a no-op unless configured)."""
    fd = _fd
    if fd is None:
        return
    row = {"job": job, "stage": stage, "t0": round(t0, 6), "t1": round(t1, 6), "pid": os.getpid()}
    if n is not None:
        row["n"] = int(n)
    try:
        os.write(fd, (json.dumps(row, separators=(",", ":")) + "\n").encode())
    except OSError:  # a full disk must not stop a render for a measurement
        pass


@contextmanager
def stage(job: str | None, name: str, n: int | None = None) -> Iterator[None]:
    """Time the block as stage `name` of `job` (logged when the block ends, also when it raises)."""
    if _fd is None:
        yield
        return
    t0 = time.monotonic()
    try:
        yield
    finally:
        record(job, name, t0, time.monotonic(), n)


@contextmanager
def working_on(job: str | None) -> Iterator[None]:
    """Within the block, :func:`current_job` returns `job` in this thread (so code that is not told the job id,
    such as a render function, can log its stages under it)."""
    before = getattr(_current, "job", None)
    _current.job = job
    try:
        yield
    finally:
        _current.job = before


def current_job() -> str | None:
    """Return the job this thread works for (see `working_on`), or None."""
    return getattr(_current, "job", None)


def read(path: str | os.PathLike) -> list[dict]:
    """Return every stage row logged to `path` (for the bench)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rows.append(json.loads(line))
    return rows
