"""Suite `faults`: each fault during a job on real `tessera serve` processes (SIGKILL of a worker, of the server;
three SIGTERMs mid-tile; Redis killed 3 x 20 s during a one-tile and a multi-tile job; a full disk; 64 KiB of noise
in tessera.db) and whether the job still ends `done` with image.png and image.exr bit-identical to the same job on an
undisturbed service (bench/faults.py)."""

from __future__ import annotations

from bench import faults


def run(args) -> str:
    text, failed = faults.measure(quick=args.quick)
    if failed:
        text += f"\n\n**{failed} fault(s) did not end as they must** (the rows whose pass column says no)."
    return text
