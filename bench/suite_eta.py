"""Suite `eta`: the remaining-time estimate (service/eta.py) at 30% of the run of 30 jobs against the time they
actually had left (bench/eta.py: seed scenes, tile and progressive jobs, one and two workers)."""

from __future__ import annotations

import contextlib
import io

from bench import eta


def run(args) -> str:
    argv = ["--quick"] if args.quick else []
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = eta.main(argv)
    out = buf.getvalue().strip()
    if rc:
        out += f"\n\n(bench.eta exited with status {rc})"
    return f"`python -m bench.eta {' '.join(argv)}`\n\n{out}"
