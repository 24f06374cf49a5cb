"""Suite `broker`: runs bench/bench_broker.py when it exists (queue backend benchmark)."""

from __future__ import annotations

import contextlib
import importlib
import io
import inspect


def run(args) -> str:
    try:
        mod = importlib.import_module("bench.bench_broker")
    except ImportError:
        msg = "bench/bench_broker.py does not exist yet: suite `broker` skipped."
        print(msg)
        return msg
    argv = ["--tiles", "300", "--jobs", "2"] if args.quick else []
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = mod.main(argv) if inspect.signature(mod.main).parameters else mod.main()
    out = buf.getvalue().strip()
    return f"`python -m bench.bench_broker {' '.join(argv)}`\n\n{out}" + (f"\n\n(exit status {rc})" if rc else "")
