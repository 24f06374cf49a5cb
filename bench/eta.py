"""The remaining-time estimate (renderer/eta.py) against the truth: `python -m bench.eta [--quick]`.

On a warm `tessera serve` with one worker and another with two (embedded SQLite, default settings), a mix
of 30 jobs of the seed scenes (16-pixel tiles for tile jobs, 32 for progressive ones, so that a job of a few
seconds has dozens of tiles): per server, every scene once as a tile job and once progressive (target_error 0.02,
max_spp 64), and three progressive jobs with a time_limit. A tile job samples the way a user who submits one
would: every seed scene's own sampling is progressive (it would run by passes), so its tile job takes the
classic quadrant scheme `tessera demo` draws the examples with (`adaptive`, two levels, the scene's classic
threshold: renderer/cli.py `demo_document`), each tile straight to its final quality. Each scene is
sized first by a small pilot job so that a job runs a few seconds with one worker. Every job is polled
(GET /v1/jobs/{id}, about 10 times a second) and its estimate read at 30% of its run (the first poll at or
after started_at + 0.3 * (finished_at - started_at)) is compared with the time it actually had left
(finished_at minus the poll's time; one machine, one clock):

* the median of |predicted - actual| / actual (goal <= 25%),
* the share of jobs whose actual remaining time lies inside the reported eta_range (goal >= 80%).

The progressive jobs are read at 10% and 60% of their run too (`AT_MORE`), translucency's apart: its refinement
after the top-up is most of its job, and at 10-30% only its first pass is measured.  `--json PATH` keeps every
job's reads, to put several runs (or two trees' runs) side by side.

Prints markdown tables (the suite `eta` puts them in bench/RESULTS.md) and plots predicted against actual
into bench/out/eta.png.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

from bench.service_paths import ROOT, Service, _table
from renderer.cli import demo_document

SCENES = ("classic", "demo", "dist1", "translucency", "object", "volume")
PROGRESSIVE = {"mode": "progressive", "target_error": 0.02, "max_spp": 64}
# tiles small enough that a job of a few seconds has dozens of them (the estimate samples tiles)
TILE_SIZE = {"tile": 16, "progressive": 32}
OUT = ROOT / "bench" / "out"
AT = 0.3
# the progressive jobs' reads besides AT: early (pass 0 under way) and late (the refinement measured)
AT_MORE = (0.1, 0.6)


def scene(name: str, side: int, mode: str, seed: int) -> dict:
    doc = json.loads((ROOT / "scenes" / f"{name}.json").read_text())
    w, h = doc["image"]["width"], doc["image"]["height"]
    doc["image"] = {"width": side, "height": max(8, round(side * h / w))}
    if mode == "progressive":
        doc["sampling"] = dict(PROGRESSIVE, seed=seed)
    else:  # not the scene's own (progressive) sampling: that would be a job by passes, not a tile job
        doc = demo_document(name, doc)
        doc["sampling"]["seed"] = seed
    return doc


def follow(svc: Service, doc: dict, poll: float = 0.1, **extra) -> dict:
    """Run one job, polling it; return its record when done and the polls [(time, eta, low, high)]."""
    mode = "progressive" if doc["sampling"].get("mode", "progressive") == "progressive" else "tile"
    # raw: what is estimated is the render (an example may ask to be denoised, which follows its done)
    r = svc.http.post("/v1/jobs", json={"scene": svc.upload(doc), "tile_size": TILE_SIZE[mode], "denoise": False,
                                        **extra})
    r.raise_for_status()
    jid = r.json()["id"]
    polls = []
    while True:
        t_ask = time.time()
        job = svc.http.get(f"/v1/jobs/{jid}").json()
        t = (t_ask + time.time()) / 2
        p = job["progress"]
        if job["status"] == "running":
            rng = p.get("eta_range") or [None, None]
            polls.append((t, p.get("eta"), rng[0], rng[1]))
        if job["status"] in ("done", "failed", "cancelled"):
            break
        time.sleep(poll)
    if job["status"] != "done":
        raise RuntimeError(f"job {jid} {job['status']}: {job.get('error')}")
    return {"job": job, "polls": polls}


def judge(run: dict, point: float = AT) -> dict:
    """The estimate at `point` (a share) of the job's run against what it actually had left."""
    job = run["job"]
    start, end = job["started_at"], job["finished_at"]
    t30 = start + point * (end - start)
    at = next((p for p in run["polls"] if p[0] >= t30), None)
    out = {"run": end - start, "at": None, "eta": None, "low": None, "high": None, "actual": None,
           "error": None, "inside": False}
    if at is None:
        return out
    actual = end - at[0]
    out.update(at=(at[0] - start) / (end - start), actual=actual, eta=at[1], low=at[2], high=at[3])
    if at[1] is not None and actual > 0:
        out["error"] = abs(at[1] - actual) / actual
        out["inside"] = at[2] <= actual <= at[3]
    return out


def sizes(svc: Service, target: float, quick: bool) -> dict[tuple[str, str], int]:
    """Per (scene, mode): the image width at which a job takes about `target` seconds on `svc` (from a pilot)."""
    out = {}
    pilot = 96
    for name in SCENES:
        for mode in ("tile", "progressive"):
            follow(svc, scene(name, 64, mode, 1), poll=0.05)  # warm: kernels, textures, the scene's compile
            run = follow(svc, scene(name, pilot, mode, 2), poll=0.05)["job"]
            t = max(run["finished_at"] - run["started_at"], 1e-3)
            side = int(pilot * (target / t) ** 0.5)
            out[(name, mode)] = max(96, min(side, 480 if quick else 800))
            print(f"  pilot {name} {mode}: {t:.2f} s at {pilot} px -> {out[(name, mode)]} px", file=sys.stderr)
    return out


def plan(widths: dict, target: float) -> list[dict]:
    jobs = []
    for i, name in enumerate(SCENES):
        jobs.append({"scene": name, "mode": "tile", "side": widths[(name, "tile")], "extra": {}})
        jobs.append({"scene": name, "mode": "progressive", "side": widths[(name, "progressive")], "extra": {}})
    for name in ("classic", "dist1", "translucency"):  # stopped by a limit at about half their run
        jobs.append({"scene": name, "mode": "progressive+limit", "side": widths[(name, "progressive")],
                     "extra": {"time_limit": round(0.5 * target, 2)}})
    return jobs


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5))
    marks = {"tile": "o", "progressive": "s", "progressive+limit": "^"}
    colours = {1: "tab:blue", 2: "tab:orange"}
    hi = 0.0
    for r in rows:
        if r["eta"] is None:
            continue
        yerr = [[r["eta"] - r["low"]], [r["high"] - r["eta"]]]
        ax.errorbar(r["actual"], r["eta"], yerr=yerr, fmt=marks[r["mode"]], color=colours[r["workers"]],
                    ms=5, capsize=2, alpha=0.8)
        hi = max(hi, r["actual"], r["high"])
    ax.plot([0, hi], [0, hi], "k--", lw=0.8)
    for m, k in marks.items():
        ax.plot([], [], k, color="gray", label=m)
    for w, c in colours.items():
        ax.plot([], [], "s", color=c, label=f"{w} worker{'s' if w > 1 else ''}")
    ax.set_xlabel("actual remaining time at 30% of the run (s)")
    ax.set_ylabel("predicted (eta, bars: eta_range) (s)")
    ax.set_title("progress.eta at 30% of the run, 30 jobs")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(x, nd=2) -> str:
    return "—" if x is None else f"{x:.{nd}f}"


def summary(rows: list[dict]) -> str:
    groups = {"all": rows}
    for mode in ("tile", "progressive", "progressive+limit"):
        for w in (1, 2):
            groups[f"{mode}, {w} worker{'s' if w > 1 else ''}"] = [r for r in rows if r["mode"] == mode and r["workers"] == w]
    out = []
    for label, rs in groups.items():
        if not rs:
            continue
        errs = [r["error"] if r["error"] is not None else 1.0 for r in rs]  # no estimate at 30%: counted as 100%
        inside = sum(r["inside"] for r in rs)
        out.append([label, len(rs), f"{100 * statistics.median(errs):.0f}%", f"{100 * inside / len(rs):.0f}%",
                    sum(r["eta"] is None for r in rs)])
    return _table(["jobs", "n", "median abs(predicted - actual) / actual", "actual inside eta_range",
                   "no estimate at 30%"], out)


def by_point(rows: list[dict]) -> str:
    """The progressive jobs' median error and share inside the range at each read (AT_MORE and AT), translucency's
    apart from the other scenes', and translucency's predicted / actual at each."""
    points = sorted((AT,) + AT_MORE)
    prog = [r for r in rows if r["mode"].startswith("progressive")]
    out = []
    for label, rs in (("translucency", [r for r in prog if r["scene"] == "translucency"]),
                      ("other scenes", [r for r in prog if r["scene"] != "translucency"]), ("all", prog)):
        if not rs:
            continue
        cells = [label, len(rs)]
        for p in points:
            js = [r["reads"][str(p)] for r in rs]
            errs = [j["error"] if j["error"] is not None else 1.0 for j in js]
            cells += [f"{100 * statistics.median(errs):.0f}%", f"{100 * sum(j['inside'] for j in js) / len(js):.0f}%"]
        out.append(cells)
    head = ["progressive jobs", "n"]
    for p in points:
        head += [f"error at {100 * p:.0f}%", f"inside at {100 * p:.0f}%"]
    ratios = []
    for r in prog:
        if r["scene"] == "translucency":
            cells = [r["mode"], r["workers"]]
            for p in points:
                j = r["reads"][str(p)]
                a = j["actual"]
                cells.append("—" if j["eta"] is None or not a else
                             f"{j['eta'] / a:.2f} [{j['low'] / a:.2f}, {j['high'] / a:.2f}]")
            ratios.append(cells)
    detail = _table(["translucency", "workers"] + [f"predicted / actual at {100 * p:.0f}% [range]" for p in points],
                    ratios)
    return _table(head, out) + "\n\n" + detail


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.eta", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter jobs (about 2 s with one worker)")
    ap.add_argument("--seconds", type=float, default=None, help="a job's run with one worker (default 5, quick 2)")
    ap.add_argument("--json", type=Path, default=None, help="write every job's reads here")
    args = ap.parse_args(argv)
    target = args.seconds or (2.0 if args.quick else 5.0)
    rows = []
    t_all = time.monotonic()
    load0 = os.getloadavg()[0]
    widths = None
    for workers in (1, 2):
        svc = Service(workers)
        try:
            if widths is None:
                widths = sizes(svc, target, args.quick)
            else:  # warm this server's workers the same way (kernels, textures), not timed
                for name in SCENES:
                    follow(svc, scene(name, 64, "progressive", 1), poll=0.05)
            for k, spec in enumerate(plan(widths, target)):
                doc = scene(spec["scene"], spec["side"], spec["mode"].split("+")[0], 100 + k)
                run = follow(svc, doc, **spec["extra"])
                j = judge(run)
                j.update(scene=spec["scene"], mode=spec["mode"], workers=workers,
                         size=f"{doc['image']['width']}x{doc['image']['height']}",
                         tiles=run["job"]["progress"]["tiles_total"], id=run["job"]["id"],
                         started_at=run["job"]["started_at"], finished_at=run["job"]["finished_at"],
                         reads={str(p): judge(run, p) for p in sorted((AT,) + AT_MORE)})
                rows.append(j)
                print(f"  {workers}w {spec['scene']:12s} {spec['mode']:18s} run {j['run']:.2f} s  eta {_f(j['eta'])} "
                      f"[{_f(j['low'])}, {_f(j['high'])}]  actual {_f(j['actual'])}", file=sys.stderr)
        finally:
            svc.stop()
    OUT.mkdir(parents=True, exist_ok=True)
    plot(rows, OUT / "eta.png")
    from bench import common

    fig = common.publish_figure(OUT / "eta.png", "eta.png")
    detail = _table(["scene", "mode", "workers", "size", "run (s)", "read at", "eta (s)", "eta_range (s)",
                     "actual (s)", "error", "inside"],
                    [[r["scene"], r["mode"], r["workers"], r["size"], _f(r["run"]),
                      "—" if r["at"] is None else f"{100 * r['at']:.0f}%", _f(r["eta"]),
                      "—" if r["low"] is None else f"{r['low']:.2f}-{r['high']:.2f}", _f(r["actual"]),
                      "—" if r["error"] is None else f"{100 * r['error']:.0f}%", "yes" if r["inside"] else "no"]
                     for r in rows])
    print(f"Estimates read at {AT:.0%} of each job's run (goals: median error <= 25%, >= 80% inside the range); "
          f"{len(rows)} jobs, {time.monotonic() - t_all:.0f} s in all; load average (1 min) {load0:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end.\n")
    print(summary(rows))
    reads = ", ".join(f"{100 * p:.0f}%" for p in sorted((AT,) + AT_MORE))
    print(f"\nThe progressive jobs read at {reads} of their run:\n")
    print(by_point(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"\n![predicted against actual remaining time](out/{Path(fig).name})\n")
    print(detail)
    return 0


if __name__ == "__main__":
    sys.exit(main())
