"""Suite `service`: bench/bench_service.py (a real `tessera serve`: latency, time to first tile,
jobs/min, service vs CLI; then, without --quick, what batching tiles buys: `--batching`)."""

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
    text = f"`python -m bench.bench_service {' '.join(argv)}`\n\n{out}"
    if not args.quick:
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = bench_service.main(["--batching", "--repeat", "2"])
        text += f"\n\n`python -m bench.bench_service --batching --repeat 2`\n\n{buf.getvalue().strip()}"
        if rc:
            text += f"\n\n(bench_service --batching exited with status {rc})"
    return text
