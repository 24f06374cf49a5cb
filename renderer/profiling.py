"""Per-stage wall-clock accounting of the wavefront loop, off unless a benchmark turns it on.

Usage::

    from renderer import profiling
    profiling.enable()
    ... render ...
    table = profiling.snapshot()   # {stage: (seconds, calls, items)}

Stages call ``t = profiling.clock()`` before and ``profiling.add(name, t, items)`` after
their work; disabled, both cost a global lookup and a branch.
"""

from __future__ import annotations

import time

_enabled = False
_now = time.perf_counter_ns
_times: dict[str, list[int]] = {}


def enable(on: bool = True, cpu: bool = False) -> None:
    """Turn stage accounting on (and clear it) or off; `cpu` charges this thread's CPU time instead of wall time
    (steadier on a loaded machine)."""
    global _enabled, _now
    _enabled = on
    _now = time.thread_time_ns if cpu else time.perf_counter_ns
    _times.clear()


def enabled() -> bool:
    """Return whether stage accounting is on."""
    return _enabled


def clock() -> int:
    """Return a start time for `add` (0 when accounting is off)."""
    return _now() if _enabled else 0


def add(stage: str, start: int, items: int = 0) -> None:
    """Charge the time since `start` to `stage`, with `items` rays or hits processed."""
    if not _enabled:
        return
    rec = _times.get(stage)
    if rec is None:
        rec = _times[stage] = [0, 0, 0]
    rec[0] += _now() - start
    rec[1] += 1
    rec[2] += int(items)


def snapshot() -> dict[str, tuple[float, int, int]]:
    """Return {stage: (seconds, calls, items)} accumulated since `enable`."""
    return {k: (v[0] * 1e-9, v[1], v[2]) for k, v in _times.items()}
