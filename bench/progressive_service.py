"""Progressive jobs by passes through the service: `python -m bench.progressive_service [--quick] [--baseline REV]`.

On a warm `tessera serve --workers 2` (embedded SQLite), side by side in one run:

* **whole frame**: a 512x512 progressive job of each of two seed scenes; the time from the POST's answer until
  every tile's pass 0 is stored (the frame complete in the browser), and until the job is done;
* **time limit**: translucency at its own size (640x480) with `"time_limit": 10`: POST -> done, and the error
  it reached (`progress.error`);
* **continue**: a job at target_error 0.02 continued to 0.005, against two new jobs at 0.02 and 0.005: the
  continue's cost over the difference of the two, in wall and in CPU seconds of the service's processes (the
  same image to the bit: the suite checks it).  At 512x512 the difference is a fraction of a second, against
  which what a continue costs beyond its samples (a pass for every tile it refines, each leased, read and
  stored) weighs most; at 1024x1024 and on translucency at its own size (640x480) the samples weigh more.

With ``--baseline REV`` it also serves revision REV from a worktree (bench/out/baseline-SHA, its kernels compiled
ahead of time) and the two services take turns within every round, so a change is read as ratios measured side by
side in one run: this machine's speed moves within minutes, which rounds minutes apart do not cancel.

Prints markdown tables (the suite `service` puts them in bench/RESULTS.md).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import os
import sys
import time
from pathlib import Path

from bench.service_paths import ROOT, Service, _med, _table


def _scene(name: str, size: tuple[int, int] | None, target: float, max_spp: int, seed: int = 7) -> dict:
    doc = json.loads((ROOT / "scenes" / f"{name}.json").read_text())
    if size:
        doc["image"] = {"width": size[0], "height": size[1]}
    doc["sampling"] = {"mode": "progressive", "target_error": target, "max_spp": max_spp, "seed": seed}
    return doc


def _done(svc: Service, jid: str) -> dict:
    while True:
        job = svc.http.get(f"/v1/jobs/{jid}", params={"wait": 30}).json()
        if job["status"] in ("done", "failed", "cancelled"):
            return job


def _post(svc: Service, doc: dict, **extra) -> tuple[str, float]:
    t0 = time.time()
    # raw: what is measured is the render (an example may ask to be denoised, which follows its done)
    r = svc.http.post("/v1/jobs", json={"scene": svc.upload(doc), "denoise": False, **extra})
    r.raise_for_status()
    return r.json()["id"], t0


def _named(job: str, label: str) -> str:
    # a row's job, with the tree it ran on when the run compares two (label "" for a run of this checkout alone)
    return f"{job} ({label})" if label else job


def whole_frame(svcs: list[tuple[str, Service]], scenes, size: int, repeat: int) -> list[list]:
    """Rows: per scene and service, seconds from the POST's answer to every tile's pass 0 stored, and to done;
    the services (label, Service) take turns within each repetition."""
    rows = []
    for name in scenes:
        for _, svc in svcs:
            _done(svc, _post(svc, _scene(name, (64, 64), 0.02, 16, 1))[0])  # warm: kernels, textures
        frame = {label: [] for label, _ in svcs}
        done = {label: [] for label, _ in svcs}
        for rep in range(repeat):
            for label, svc in svcs:
                t0 = time.time()
                r = svc.http.post("/v1/jobs", json={"scene": svc.upload(_scene(name, (size, size), 0.02, 16, 20 + rep)),
                                                    "denoise": False})
                t_ret = time.time()
                jid = r.json()["id"]
                job = _done(svc, jid)
                events = svc.http.get(f"/v1/jobs/{jid}/events").text
                stamps = [json.loads(line[5:]) for line in events.splitlines() if line.startswith("data:")]
                first = [e["time"] for e in stamps if e.get("kind") == "tile" and e.get("pass") == 0]
                whole = len(first) == job["progress"]["tiles_total"]
                frame[label].append(max(first) - t_ret if whole else float("nan"))
                done[label].append(job["finished_at"] - t0)
        rows += [[_named(f"{name} {size}x{size}", label), _med(frame[label]) * 1000, _med(done[label])]
                 for label, _ in svcs]
    return rows


def time_limit(svc: Service, limit: float, label: str = "") -> list[list]:
    """Rows: translucency at its own size with a time limit: POST -> done, passes, the error reached."""
    _done(svc, _post(svc, _scene("translucency", (64, 48), 0.02, 16, 1))[0])  # warm: a warm service is what it measures
    doc = _scene("translucency", None, 0.005, 256)
    jid, t0 = _post(svc, doc, time_limit=limit)
    job = _done(svc, jid)
    wall = time.time() - t0
    err = job["progress"].get("error") or {}
    png = svc.http.get(f"/v1/jobs/{jid}/image.png")
    w, h = job["width"], job["height"]
    return [[_named(f"translucency {w}x{h}, time_limit {limit:g} s", label), f"{wall:.2f}", job["progress"]["passes"],
             err.get("mean", float("nan")), err.get("p95", float("nan")), err.get("at_target", float("nan")),
             "full" if png.status_code == 200 and job["progress"]["tiles_done"] == job["progress"]["tiles_total"]
             else "INCOMPLETE"]]


def continue_cost(svcs: list[tuple[str, Service]], name: str, size: tuple[int, int], loose: float, tight: float,
                  repeat: int) -> list[list]:
    """Rows, one per service (label, Service), which take turns within each round: a job of `size` (width,
    height) continued from `loose` to `tight` against new jobs at each, `repeat` rounds alternating the three:
    the medians of the seconds POST -> done and of the CPU seconds of the service's processes for each, the
    continue over the difference of the medians, the same ratio's spread over the rounds (each round's continue
    over its own difference: the difference of two one-shot jobs is a fraction of a second at 512x512, whose
    noise a single round's ratio carries whole), and the CPU the continue spends beyond that difference (its
    fixed cost: a pass of every tile it refines, the job leased and finished again)."""
    def timed(svc, post):
        c0, t0 = svc.cpu_reading(), time.time()
        jid = post()
        _done(svc, jid)
        return jid, time.time() - t0, svc.cpu_since(c0)

    def new(svc, target, seed):
        return lambda: _post(svc, _scene(name, size, target, 64, seed))[0]

    for _, svc in svcs:
        timed(svc, new(svc, loose, 2))  # warm
    runs = {label: [] for label, _ in svcs}
    same = {label: True for label, _ in svcs}
    for rep in range(repeat):
        for label, svc in svcs:
            a, wl, cl = timed(svc, new(svc, loose, 3 + rep))
            b, wt, ct = timed(svc, new(svc, tight, 3 + rep))

            def cont(svc=svc, a=a):
                svc.http.post(f"/v1/jobs/{a}/continue", json={"target_error": tight}).raise_for_status()
                return a

            _, wc, cc = timed(svc, cont)
            runs[label].append((wl, wt, wc, cl, ct, cc))
            same[label] &= (hashlib.sha256(svc.http.get(f"/v1/jobs/{a}/image.exr").content).digest()
                            == hashlib.sha256(svc.http.get(f"/v1/jobs/{b}/image.exr").content).digest())
    rows = []
    for label, _ in svcs:
        wl, wt, wc, cl, ct, cc = (_med([r[i] for r in runs[label]]) for i in range(6))
        per_round = sorted(r[5] / (r[4] - r[3]) for r in runs[label] if r[4] > r[3])
        spread = f"{per_round[0]:.2f}-{per_round[-1]:.2f}" if per_round else "-"
        rows.append([_named(f"{name} {size[0]}x{size[1]}: {loose} -> {tight}", label), wl, wt, wc,
                     wc / (wt - wl) if wt > wl else float("nan"), cl, ct, cc,
                     cc / (ct - cl) if ct > cl else float("nan"), spread, (cc - (ct - cl)) * 1000,
                     "yes" if same[label] else "NO"])
    return rows


def _services(workers: int, baseline: str | None) -> list[tuple[str, Service]]:
    # (label, Service) of this checkout, and first of the baseline revision's worktree (its kernels compiled ahead
    # of time as this checkout's are) when one is given
    if baseline is None:
        return [("", Service(workers))]
    from bench.limits import ensure_kernels
    from bench.suite_speed import baseline_tree, current_label

    tree, short = baseline_tree(baseline)
    ensure_kernels(tree)
    svcs = [(f"baseline {short}", Service(workers, tree=tree))]
    try:
        svcs.append((current_label(), Service(workers)))
    except BaseException:
        svcs[0][1].stop()
        raise
    return svcs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.progressive_service")
    ap.add_argument("--quick", action="store_true", help="256x256, one repetition, a 4 s limit")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="also serve git revision REV from a worktree (bench/out/baseline-SHA) and measure both, "
                         "taking turns within each round: their ratios side by side in one run")
    args = ap.parse_args(argv)
    size, repeat, limit = (256, 1, 4.0) if args.quick else (512, 3, 10.0)
    # the difference of two one-shot jobs is a fraction of a second at 512x512 and 1024x1024: nine rounds; the
    # translucency row's difference is tens of seconds (its noise a small share) and a round takes a minute: three
    rounds, slow_rounds = (1, 1) if args.quick else (9, 3)
    svcs = _services(args.workers, args.baseline)
    try:
        frame = whole_frame(svcs, ("classic", "demo"), size, repeat)
        limited = [row for label, svc in svcs for row in time_limit(svc, limit, label)]
        jobs = [("demo", (size, size)), ("classic", (size, size))]
        if not args.quick:  # four times the pixels, and translucency at its own size: where samples outweigh passes
            jobs += [("demo", (2 * size, 2 * size)), ("classic", (2 * size, 2 * size)), ("translucency", (640, 480))]
        cont = [row for name, wh in jobs for row in
                continue_cost(svcs, name, wh, 0.02, 0.005, slow_rounds if name == "translucency" else rounds)]
    finally:
        for _, svc in svcs:
            svc.stop()
    print(f"\n### Progressive jobs by passes ({args.workers} workers, SQLite, {os.cpu_count()} cores)\n")
    print(_table(["job", "whole frame (every tile's pass 0) after the POST, ms", "POST -> done s"], frame))
    print()
    print(_table(["job", "POST -> done s", "passes", "error mean", "error p95", "at target", "image"], limited))
    print()
    print(_table(["continue", "new job at the loose target s", "new job at the tight target s", "continue s",
                  "continue / difference", "CPU: loose s", "CPU: tight s", "CPU: continue s", "CPU: continue / difference",
                  "CPU: per round, lowest-highest", "CPU: continue - difference ms", "same image"], cont))
    print("\nCPU: the seconds of every thread of the service's processes (server, API, workers), counted by the"
          " scheduler to the nanosecond, which other work on the machine inflates less than wall time; medians of"
          f" {rounds} rounds ({slow_rounds} for translucency), each a new loose job, a new tight job and the loose one"
          " continued, and the ratios of those medians; per round: the lowest and highest of the rounds' own ratios."
          " continue - difference: what a continue costs beyond its samples, a pass of every tile it refines and the"
          " job leased and finished again")
    return 0


if __name__ == "__main__":
    sys.exit(main())
