"""Tessera benchmarks: `python -m bench [SUITE ...] [--quick] [--no-write]` (also `tessera bench ...`).

Suites: core, textures, distribution, povray, scaling, profile, volumes, sampling, calibration, allocation, denoise,
bluenoise, defaults, startup, speed, service, broker, blend, eta, limits (default: all but sampling (about 12 minutes of its own), calibration
(progressive sampling's error estimate against the actual error, and the baseline's), allocation (an oracle
bound on what sampling can save), denoise (what denoising does to FLIP), bluenoise (blue-noise film samples
against independent ones), defaults (candidate default sampling settings: which reaches FLIP 0.02 soonest), startup
(the start-up by import layer), speed, which compares against a baseline git
revision, service/broker, which start a real server, eta (the remaining-time estimate at 30% of 30 jobs' runs, on
two real servers), blend (the per-pixel blend of raw and denoised progressive renders), limits (the API's memory under partial reads, cancel to next lease, on real servers) and faults (SIGKILLs,
SIGTERMs, Redis outages, a full disk and a damaged store during jobs on real servers: about 15 minutes); `all`
runs every suite).  Each suite prints markdown
tables, writes log-log plots into bench/out/ and replaces its own section of bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

SUITES = ["core", "textures", "distribution", "povray", "scaling", "profile", "volumes", "sampling", "calibration",
          "allocation", "denoise", "bluenoise", "defaults", "startup", "speed", "service", "broker", "blend", "eta",
          "limits", "faults"]
DEFAULT = ["core", "textures", "distribution", "povray", "scaling", "profile", "volumes"]


def main(argv: list[str] | None = None, prog: str = "python -m bench") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(prog=prog, description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("suites", nargs="*", help=f"suites to run: {', '.join(SUITES)}, all (default: {' '.join(DEFAULT)})")
    ap.add_argument("--quick", action="store_true", help="small images, short ladders (about 2 minutes in all)")
    ap.add_argument("--no-write", action="store_true", help="do not update bench/RESULTS.md or bench/figures/")
    ap.add_argument("--write", action="store_true", help="update bench/RESULTS.md (the default)")
    ap.add_argument("--workers", type=int, default=2, help="processes for references and peer comparisons")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="git revision the `speed`, `sampling` and `calibration` suites compare the checkout against "
                    "(defaults: a510b84 for speed, 7dbde75 for the other two); `defaults` renders the translucency "
                    "example from the command line in it too, and `service` serves its jobs beside this checkout's "
                    "(none by default)")
    ap.add_argument("--repeat", type=int, default=None, metavar="N",
                    help="repetitions of the `service` suite's seed-scene jobs (default 3; a change read side by "
                    "side with --baseline needs more at this machine's noise)")
    args = ap.parse_args(argv)
    suites = args.suites or DEFAULT
    if "all" in suites:
        suites = SUITES
    bad = [s for s in suites if s not in SUITES]
    if bad:
        ap.error(f"unknown suite(s) {', '.join(bad)}; choose from {', '.join(SUITES)}")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from bench import common

    common.PUBLISH = not args.no_write  # a --no-write run touches no committed file, figures included

    status = 0
    t_all = time.perf_counter()
    for name in suites:
        cmd = "python -m bench " + name + (" --quick" if args.quick else "")
        if name in ("speed", "sampling", "calibration", "limits", "defaults", "service") and args.baseline:
            cmd += f" --baseline {args.baseline}"
        if name == "service" and args.repeat:
            cmd += f" --repeat {args.repeat}"
        print(f"\n# suite: {name}\n", flush=True)
        t0 = time.perf_counter()
        mod = importlib.import_module(f"bench.suite_{name}")
        try:
            body = mod.run(args)
        except Exception as exc:  # one suite failing must not lose the others' results
            import traceback

            traceback.print_exc()
            print(f"suite {name} failed: {exc!r}")
            status = 1
            continue
        dt = time.perf_counter() - t0
        if body is None:
            continue
        body = body.rstrip() + f"\n\n_Suite wall time: {dt:.0f} s._"
        print(body, flush=True)
        if not args.no_write:
            common.write_section(name, body, cmd)
    print(f"\n(all suites: {time.perf_counter() - t_all:.0f} s)", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
