"""What the benchmarks read of other processes from Linux's /proc: their parent, session and CPU time.

The suites that run real `tessera serve` processes (bench/service_paths.py, bench/limits.py, bench/faults.py)
find the server's workers and measure what the service's processes spend through these, one reading of
``/proc/PID/stat`` each (fields after the command name, see proc(5)).
"""

from __future__ import annotations

import os

_TICK = os.sysconf("SC_CLK_TCK")


def stat_fields(pid: int | str) -> list[str] | None:
    """Return the fields of /proc/PID/stat after the command name (state first), or None for a process gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()


def cpu_of(fields: list[str]) -> float:
    """Return the CPU seconds (user + system) in a process's stat fields."""
    return (int(fields[11]) + int(fields[12])) / _TICK


def cpu_seconds(pid: int) -> float:
    """Return the CPU seconds process `pid` has used (0 for a process gone)."""
    fields = stat_fields(pid)
    return 0.0 if fields is None else cpu_of(fields)


def _all() -> list[tuple[int, list[str]]]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit() and (fields := stat_fields(name)) is not None:
            out.append((int(name), fields))
    return out


def children(parent: int) -> list[int]:
    """Return the pids of the processes whose parent is `parent`."""
    return [pid for pid, fields in _all() if int(fields[1]) == parent]


def session_thread_ns(session: int) -> dict[tuple[int, int], int]:
    """Return {(pid, tid): nanoseconds on a CPU} for every thread of the processes of session `session` (the first
    field of /proc/PID/task/TID/schedstat: the scheduler's own count, where /proc/PID/stat has 10 ms ticks)."""
    out = {}
    for pid, fields in _all():
        if int(fields[3]) != session:
            continue
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                    out[(pid, int(tid))] = int(f.read().split()[0])
            except (OSError, ValueError, IndexError):
                pass
    return out


def cpu_ns_between(before: dict[tuple[int, int], int], after: dict[tuple[int, int], int]) -> int:
    """Return the CPU nanoseconds the threads of two `session_thread_ns` readings used between them: each thread
    seen in both by its growth, a thread new since `before` by all it used.  A thread that ended in between is not
    counted (its time before `before` must not be subtracted either: a thread pool drops its idle threads)."""
    return sum(ns - before.get(key, 0) for key, ns in after.items())
