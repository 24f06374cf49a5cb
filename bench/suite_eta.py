"""Suite `eta`: the remaining-time estimate (renderer/eta.py) at 30% of the run of 30 jobs against the time they
actually had left (bench/eta.py: seed scenes, tile and progressive jobs, one and two workers; a tile job samples with
the classic quadrant scheme, `adaptive` at the scene's classic threshold, as `tessera demo` draws the examples,
since every seed scene's own sampling is progressive and would run by passes)."""

from __future__ import annotations

from bench import eta
from bench.common import run_main


def run(args) -> str:
    return run_main(eta, ["--quick"] if args.quick else [], "eta")
