"""A job through the service against the renderer's own time: `python -m bench.service_paths [--quick]`.

For the seed scenes at 512x512 (progressive sampling, `target_error` 0.02, `max_spp` 64), side by side
in one run, each repetition with a new sampling seed so that every path compiles the same new scene:

* **in-process**: ``renderer.render.render(scene, workers=2)`` in this warm process (its worker pool kept),
* **CLI**: a fresh ``tessera render scene.json --workers 2`` (start-up included),
* **service**: POST ``/v1/jobs`` to a warm ``tessera serve --workers 2`` and long-poll the job
  (``?wait=``) until it is done, on the embedded SQLite store and on Redis; then GET its image.png.
  The server logs every stage of the job's path (``TESSERA_STAGE_LOG``, service/stagelog.py): the
  first tile's store time, and the breakdown table (what the API and the workers spent per stage).

With ``--baseline REV`` the services of revision REV (its worktree, bench/out/baseline-SHA, as
bench/progressive_service.py serves it; on Redis under a key prefix of its own) take turns with this checkout's
within every repetition, each tree a row: the in-process and CLI columns are this checkout's renderer in both.

Then the same service with one worker against two (POST -> done), and a sweep of 100 small jobs
(160x120, uniform 1 spp) through ``POST /v1/batches`` (every image fetched) against one
``tessera render`` of the same 100 scene files.

Prints markdown tables (the suite `service` puts them in bench/RESULTS.md).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
SEEDS = ("classic", "demo", "dist1", "translucency", "object", "volume")
SAMPLING = {"mode": "progressive", "target_error": 0.02, "max_spp": 16}
WORKER_STAGES = ("lease", "scene", "compile", "trace", "pack", "store")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scene_doc(name: str, size: int, seed: int) -> dict:
    """Return scenes/<name>.json at size x size pixels with the bench's progressive sampling and `seed`."""
    doc = json.loads((ROOT / "scenes" / f"{name}.json").read_text())
    doc["image"] = {"width": size, "height": size}
    doc["sampling"] = dict(SAMPLING, seed=seed)
    return doc


class Service:
    """A real ``tessera serve`` on a free port with its own data directory and stage log (SQLite or a broker)."""

    def __init__(self, workers: int, broker: str | None = None, tree: Path | None = None):
        """Start it with `workers` workers, on SQLite or the Redis `broker`, from the checkout `tree` (default this
        one: a baseline revision's worktree serves the same scenes with its own code)."""
        tree = ROOT if tree is None else Path(tree)
        self.workers = workers
        self.data = Path(tempfile.mkdtemp(prefix="tessera-bench-svc-"))
        self.stage_log = self.data / "stages.jsonl"
        port = _port()
        self.url = f"http://127.0.0.1:{port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
        env.update(PYTHONPATH=str(tree), TESSERA_STAGE_LOG=str(self.stage_log))
        if tree != ROOT:  # another tree's JIT cache beside its own sources, not mixed with this checkout's
            env["NUMBA_CACHE_DIR"] = str(tree / ".cache" / "numba")
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", str(workers),
               "--data", str(self.data)] + (["--broker", broker] if broker else [])
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(tree), stderr=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(self.url + "/healthz", timeout=2).json()["workers"] >= workers:
                    break
            except (httpx.HTTPError, ValueError, KeyError):
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.stop()
                raise RuntimeError(f"tessera serve did not start ({' '.join(cmd)})")
            time.sleep(0.1)
        from service.client import TesseraClient

        self.client = TesseraClient(self.url, timeout=600)
        self.http = httpx.Client(base_url=self.url, timeout=600)

    def upload(self, doc: dict) -> dict:
        """Return `doc` with its `file` textures uploaded as assets (once per file and server)."""
        return self.client.upload_scene_files(copy.deepcopy(doc), ROOT / "scenes")

    def run(self, doc: dict) -> dict:
        """Submit `doc` (assets uploaded); return timings: post (POST -> 202), done (POST -> done seen by a long
        poll), image (POST -> image.png read), first (POST's 202 -> first tile stored), and the job id."""
        t0 = time.monotonic()
        r = self.http.post("/v1/jobs", json={"scene": doc})
        t_ret = time.monotonic()
        r.raise_for_status()
        jid = r.json()["id"]
        while True:
            job = self.http.get(f"/v1/jobs/{jid}", params={"wait": 30}).json()
            if job["status"] in ("done", "failed", "cancelled"):
                break
            time.sleep(0.002)  # (a server without long polls answers at once: poll it every 2 ms)
        t_done = time.monotonic()
        if job["status"] != "done":
            raise RuntimeError(f"job {jid} {job['status']}: {job.get('error')}")
        self.http.get(f"/v1/jobs/{jid}/image.png").raise_for_status()
        t_img = time.monotonic()
        stores = [r["t1"] for r in self.stages(jid) if r["stage"] == "store"]
        return {"id": jid, "post": t_ret - t0, "done": t_done - t0, "image": t_img - t0,
                "first": (min(stores) - t_ret) if stores else float("nan")}

    def cpu_reading(self) -> dict:
        """Return a reading of the CPU time of the service's threads (the server, its API and workers: one session)
        for `cpu_since` (nanoseconds, bench/procs.py); on a machine shared with other work it measures what wall
        time cannot."""
        from bench.procs import session_thread_ns

        return session_thread_ns(self.proc.pid)  # start_new_session made the server its session's leader

    def cpu_since(self, reading: dict) -> float:
        """Return the CPU seconds the service's processes used since `reading` (`cpu_reading`), to the nanosecond:
        for a job of a few hundred milliseconds the 10 ms ticks of /proc/PID/stat, one per process, are noise."""
        from bench.procs import cpu_ns_between, session_thread_ns

        return cpu_ns_between(reading, session_thread_ns(self.proc.pid)) / 1e9

    def stages(self, job_id: str) -> list[dict]:
        from service import stagelog

        return [r for r in stagelog.read(self.stage_log) if r["job"] == job_id] if self.stage_log.exists() else []

    def stop(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        shutil.rmtree(self.data, ignore_errors=True)


def _cli(scene_files: list[Path], out: str, workers: int, cwd: Path) -> float:
    # wall seconds of one fresh `tessera render` of the scene files
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-m", "service.cli", "render", *map(str, scene_files), "-o", out, "--workers",
                    str(workers), "-q"], cwd=str(ROOT), check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return time.monotonic() - t0


def _med(xs) -> float:
    xs = [x for x in xs if x == x]
    return statistics.median(xs) if xs else float("nan")


def breakdown(rows: list[dict], t_post: float) -> dict[str, float]:
    """Return a job's stage totals in ms from its stage-log rows: admission, each worker stage summed over the
    job's batches, the critical path's marks (first lease, last store), and the workers' idle time (`idle`:
    summed over the workers that worked on the job, the time between its first lease and its last store that each
    spent in none of its stages, i.e. waiting while another worker held the job's work)."""
    total: dict[str, float] = defaultdict(float)
    for r in rows:
        total[r["stage"]] += (r["t1"] - r["t0"]) * 1000
    leases = [r["t0"] for r in rows if r["stage"] == "lease"]
    stores = [r["t1"] for r in rows if r["stage"] == "store"]
    total["batches"] = sum(1 for r in rows if r["stage"] == "trace")
    total["first lease"] = (min(leases) - t_post) * 1000 if leases else float("nan")
    total["last store"] = (max(stores) - t_post) * 1000 if stores else float("nan")
    total["idle"] = _idle(rows, min(leases), max(stores)) * 1000 if leases and stores else float("nan")
    return total


def _idle(rows: list[dict], t0: float, t1: float) -> float:
    # seconds of [t0, t1] each worker process that has a stage row spent outside all of them (a stage may hold
    # another: a pass that gives tiles away stores them while it traces), summed over the workers
    idle = 0.0
    for pid in {r["pid"] for r in rows if r["stage"] in WORKER_STAGES}:
        spans = sorted((max(r["t0"], t0), min(r["t1"], t1)) for r in rows
                       if r["pid"] == pid and r["stage"] in WORKER_STAGES)
        covered, end = 0.0, t0
        for a, b in spans:
            if b > end:
                covered += b - max(a, end)
                end = b
        idle += (t1 - t0) - covered
    return idle


def _services(workers: int, redis_url: str | None, baseline: tuple[Path, str] | None) -> dict:
    # {tree label: {backend: Service}}: this checkout's ("") and, with `baseline` (its worktree, its label), the
    # revision's, whose Redis service keeps its keys under a prefix of its own on the same server
    from bench.suite_speed import current_label

    trees = [(current_label() if baseline else "", None, "")]
    trees += [(f"baseline {baseline[1]}", baseline[0], "baseline")] if baseline else []
    out: dict[str, dict[str, Service]] = {}
    try:
        for label, tree, prefix in trees:
            out[label] = {"sqlite": Service(workers, tree=tree)}
            if redis_url:
                url = f"{redis_url}?prefix={prefix}" if prefix else redis_url
                out[label]["redis"] = Service(workers, broker=url, tree=tree)
    except BaseException:
        _stop_all(out)
        raise
    return out


def _stop_all(trees: dict) -> None:
    # stop every service of _services' {tree label: {backend: Service}}
    for svcs in trees.values():
        for svc in svcs.values():
            svc.stop()


def measure_paths(scenes=SEEDS, size: int = 512, workers: int = 2, repeat: int = 3, redis_url: str | None = None,
                  baseline: tuple[Path, str] | None = None) -> tuple[list[list], list[list]]:
    """Return (the paths table's rows, the breakdown table's rows) for `scenes` (see the module docstring), a row
    per scene and tree: this checkout's and, with `baseline` (worktree, label), the revision's beside it."""
    from renderer.assets import AssetResolver
    from renderer.render import render
    from renderer.scene import parse_scene

    work = Path(tempfile.mkdtemp(prefix="tessera-bench-paths-"))
    shutil.copytree(ROOT / "scenes" / "assets", work / "assets")
    resolver = AssetResolver(base_dir=work)
    trees = _services(workers, redis_url, baseline)
    labels = list(trees)[::-1]  # the baseline's rows first, as bench/progressive_service.py prints them
    paths_rows, stage_rows = [], []
    try:
        for name in scenes:
            res: dict[tuple[str, str], list] = defaultdict(list)
            breakdowns: dict[str, list] = defaultdict(list)
            warm = scene_doc(name, 64, 1)
            render(parse_scene(warm), resolver, workers=workers)
            for svcs in trees.values():
                for svc in svcs.values():
                    svc.run(svc.upload(warm))
            for rep in range(repeat):
                doc = scene_doc(name, size, 100 + rep)
                t0 = time.monotonic()
                render(parse_scene(doc), resolver, workers=workers)
                res[("", "inproc")].append(time.monotonic() - t0)
                f = work / f"{name}.json"
                f.write_text(json.dumps(doc))
                res[("", "cli")].append(_cli([f], str(work / f"{name}.png"), workers, work))
                # the trees take turns, in a new order each repetition (a slow minute weighs on both)
                for label in (labels if rep % 2 == 0 else labels[::-1]):
                    for key, svc in trees[label].items():
                        t_post = time.monotonic()
                        got = svc.run(svc.upload(doc))
                        for k in ("done", "image", "first"):
                            res[(label, f"{key}.{k}")].append(got[k])
                        if key == "sqlite":
                            breakdowns[label].append(breakdown(svc.stages(got["id"]), t_post))
            inproc = _med(res[("", "inproc")])
            for label in labels:
                row = [f"{name} ({label})" if label else name, inproc, _med(res[("", "cli")])]
                for key in trees[label]:
                    done = _med(res[(label, f"{key}.done")])
                    row += [done, done / inproc, _med(res[(label, f"{key}.first")]) * 1000,
                            _med(res[(label, f"{key}.image")])]
                paths_rows.append(row)
                got = breakdowns[label]
                med = {k: _med([b.get(k, 0.0) for b in got]) for k in got[0]} if got else {}
                stage_rows.append([row[0]] + [med.get(k, float("nan")) for k in
                                              ("admit.body", "admit.validate", "admit.store", "first lease",
                                               *WORKER_STAGES, "batches", "last store", "idle")])
    finally:
        _stop_all(trees)
        shutil.rmtree(work, ignore_errors=True)
    return paths_rows, stage_rows


def measure_workers(scenes=("classic", "demo"), size: int = 512, repeat: int = 3) -> list[list]:
    """Return rows: POST -> done through a SQLite service with one worker and with two, per scene."""
    out = {}
    for n in (1, 2):
        svc = Service(n)
        try:
            for name in scenes:
                svc.run(svc.upload(scene_doc(name, 64, 1)))
                out[(name, n)] = _med([svc.run(svc.upload(scene_doc(name, size, 200 + r)))["done"]
                                       for r in range(repeat)])
        finally:
            svc.stop()
    return [[name, out[(name, 1)], out[(name, 2)], out[(name, 1)] / out[(name, 2)]] for name in scenes]


def measure_sweep(count: int = 100, workers: int = 2) -> list[list]:
    """Return rows: `count` small variants of classic (160x120, uniform 1 spp) through POST /v1/batches (every
    image fetched) and through one `tessera render` of all of them; seconds per scene and the ratio."""
    base = json.loads((ROOT / "scenes" / "classic.json").read_text())
    docs = []
    for i in range(count):
        d = copy.deepcopy(base)
        d["image"] = {"width": 160, "height": 120}
        d["sampling"] = {"mode": "uniform", "spp": 1, "seed": 1000 + i}
        d["camera"]["fov"] = 30 + (i % 20)
        docs.append(d)
    work = Path(tempfile.mkdtemp(prefix="tessera-bench-sweep-"))
    files = []
    for i, d in enumerate(docs):
        files.append(work / f"v{i:03d}.json")
        files[-1].write_text(json.dumps(d))
    cli = _cli(files, str(work / "{stem}.png"), workers, work)
    svc = Service(workers)
    try:
        svc.run(docs[0])  # warm
        t0 = time.monotonic()
        r = svc.http.post("/v1/batches", json={"jobs": [{"scene": d} for d in docs]})
        r.raise_for_status()
        ids = [j["id"] for j in r.json()["jobs"]]
        for jid in ids:
            while svc.http.get(f"/v1/jobs/{jid}", params={"wait": 30}).json()["status"] not in (
                    "done", "failed", "cancelled"):
                time.sleep(0.002)
            svc.http.get(f"/v1/jobs/{jid}/image.png").raise_for_status()
        service = time.monotonic() - t0
    finally:
        svc.stop()
        shutil.rmtree(work, ignore_errors=True)
    return [[f"{count} jobs of 160x120, 1 spp", cli / count, service / count, (service / count) / (cli / count)]]


def _table(headers: list[str], rows: list[list]) -> str:
    def cell(x):
        if isinstance(x, float):
            return "–" if x != x else (f"{x:.3f}" if abs(x) < 10 else f"{x:.0f}")
        return str(x)

    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    out += ["| " + " | ".join(cell(x) for x in r) + " |" for r in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.service_paths")
    ap.add_argument("--quick", action="store_true", help="two scenes at 256x256, one repetition, a 20-job sweep")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-redis", action="store_true", help="skip the Redis service")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="also serve git revision REV from a worktree (bench/out/baseline-SHA), its services taking "
                         "turns with this checkout's in every repetition: each tree a row")
    args = ap.parse_args(argv)
    baseline = None
    if args.baseline:
        from bench.limits import ensure_kernels
        from bench.suite_speed import baseline_tree

        tree, short = baseline_tree(args.baseline)
        ensure_kernels(tree)
        baseline = (tree, short)
    scenes, size, repeat, sweep = (SEEDS, 512, args.repeat, 100) if not args.quick else (("classic", "demo"), 256, 1, 20)
    server = None
    redis_url = None
    if not args.no_redis and shutil.which("redis-server"):
        sys.path.insert(0, str(ROOT / "tests" / "service"))
        from redisproc import RedisProc

        server = RedisProc(Path(tempfile.mkdtemp(prefix="tessera-bench-redis-")), appendfsync="everysec").start()
        redis_url = server.url
    try:
        paths, stages = measure_paths(scenes, size, args.workers, repeat, redis_url, baseline)
    finally:
        if server is not None:
            server.stop()
    workers = measure_workers(scenes[:2], size, repeat)
    sweep_rows = measure_sweep(sweep, args.workers)
    backends = ["sqlite"] + (["redis"] if redis_url else [])
    head = ["scene", "in-process s", "CLI s"]
    for b in backends:
        head += [f"{b}: POST->done s", f"{b} / in-process", f"{b}: first tile ms", f"{b}: POST->image s"]
    print(f"\n### A job through the service ({size}x{size}, progressive e={SAMPLING['target_error']}, "
          f"{args.workers} workers, medians of {repeat}, {os.cpu_count()} cores)\n")
    print(_table(head, paths))
    print("\nfirst tile: from the POST's answer to the first tile stored (stage log); POST->image: until "
          "image.png is read" + ("; in-process and CLI: this checkout's renderer, in the baseline's rows too"
                                 if baseline else ""))
    print(f"\n### Where the job's time goes (SQLite service, ms, summed over the job's batches and workers)\n")
    print(_table(["scene", "admit body", "admit validate", "admit store", "first lease", *WORKER_STAGES, "batches",
                  "last store", "workers idle"], stages))
    print("\nfirst lease / last store: from the POST to the first lease / the last tile stored (the critical path); "
          "workers idle: between those two, the time the workers spent in none of the job's stages, summed over them")
    print(f"\n### One worker against two (SQLite service, POST -> done s)\n")
    print(_table(["scene", "1 worker", "2 workers", "speed-up"], workers))
    print(f"\n### A sweep of small jobs: seconds per scene\n")
    print(_table(["sweep", "one `tessera render` of all", "service (POST /v1/batches, images fetched)",
                  "service / CLI"], sweep_rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
