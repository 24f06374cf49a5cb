"""Suite `broker`: runs bench/bench_broker.py when it exists (queue backend benchmark)."""

from __future__ import annotations

import importlib

from bench.common import run_main


def run(args) -> str:
    try:
        mod = importlib.import_module("bench.bench_broker")
    except ImportError:
        msg = "bench/bench_broker.py does not exist yet: suite `broker` skipped."
        print(msg)
        return msg
    argv = ["--tiles", "300", "--jobs", "2"] if args.quick else []
    return run_main(mod, argv, "bench_broker")
