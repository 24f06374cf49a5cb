"""Suite `service`: bench/bench_service.py (a real `tessera serve`: latency, time to first tile,
jobs/min, service vs CLI)."""

from __future__ import annotations

import contextlib
import io

from bench import bench_service


def run(args) -> str:
    buf = io.StringIO()
    argv = ["--workers", str(args.workers), "--repeat", "3" if args.quick else "10"]
    with contextlib.redirect_stdout(buf):
        rc = bench_service.main(argv)
    out = buf.getvalue().strip()
    if rc:
        out += f"\n\n(bench_service exited with status {rc})"
    return f"`python -m bench.bench_service {' '.join(argv)}`\n\n{out}"
