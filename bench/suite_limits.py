"""Suite `limits`: what the service's limits cost, this checkout beside a baseline revision (bench/limits.py): the
API's peak RSS under ten concurrent partial reads of queued 4096x4096 jobs, the time from a cancel to the
worker's next lease, and a worker's memory with the largest texture and the largest OBJ fans the limits allow."""

from __future__ import annotations

from bench import limits


def run(args) -> str:
    return limits.measure(args.baseline or limits.DEFAULT_BASELINE, 3 if args.quick else 5)
