"""Suite `service`: a job through the service against the renderer's own time (bench/service_paths.py: the seed
scenes at 512x512 in process, as a fresh CLI, POST -> done on SQLite and Redis, the first tile, where the job's
time goes by stage, one worker against two, a sweep of small jobs), bench/progressive_service.py (progressive
jobs by passes: the whole frame, a time limit, continue), then bench/bench_service.py (latency of a
trivial job, time to first tile, jobs/min) and, without --quick, what batching tiles buys (`--batching`)."""

from __future__ import annotations

from bench import bench_service, progressive_service, service_paths
from bench.common import run_main as _run


def run(args) -> str:
    paths = ["--workers", str(args.workers)] + (["--quick"] if args.quick else [])
    progressive = list(paths)
    if getattr(args, "repeat", None):  # the seed-scene jobs' repetitions (bench/service_paths.py)
        paths += ["--repeat", str(args.repeat)]
    if getattr(args, "baseline", None):  # the jobs side by side with the revision given
        paths += ["--baseline", args.baseline]
        progressive += ["--baseline", args.baseline]
    text = _run(service_paths, paths, "service_paths")
    text += "\n\n" + _run(progressive_service, progressive, "progressive_service")
    text += "\n\n" + _run(bench_service, ["--workers", str(args.workers), "--repeat", "3" if args.quick else "10"],
                          "bench_service")
    if not args.quick:
        text += "\n\n" + _run(bench_service, ["--batching", "--repeat", "2"], "bench_service")
    return text
