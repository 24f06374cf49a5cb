"""Service benchmark: `python -m bench.bench_service [--workers 2] [--repeat 10]`.

Starts a real `tessera serve` (random port, temporary data dir) and measures

* latency of a trivial job end to end (POST -> status done, 8x8 pixels, one tile),
* time to first tile (POST -> first `tile` event on the SSE stream, 48x32 classic scene),
* jobs/min for small jobs (50 jobs of 16x16 submitted at once),
* service vs CLI on the same scene (scenes/classic.json at its full size): wall time of
  POST -> done versus `tessera render` in a subprocess with the same number of workers.

`--batching` measures instead what batching tiles into one wavefront buys: a 512x512 1-spp job of
scenes/classic.json and scenes/demo.json with TESSERA_BATCH_TILES=1 (one tile per render call) against
the default (tiles batched up to TESSERA_BATCH_SAMPLES first-pass samples), rendered by an in-process
worker in CPU time (`measure_batching_inprocess`: steady on a busy machine) and by a real one-worker
`tessera serve` in wall time (`measure_batching`): ns per camera sample, per-tile overhead, time to
the first tile.

Prints a markdown table (paste it into bench/RESULTS.md).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scene(w: int, h: int) -> dict:
    s = json.loads((ROOT / "scenes" / "classic.json").read_text())
    s["image"] = {"width": w, "height": h}
    return s


def _wait(c: httpx.Client, jid: str, poll: float = 0.002) -> dict:
    while True:
        j = c.get(f"/v1/jobs/{jid}").json()
        if j["status"] in ("done", "failed", "cancelled"):
            return j
        time.sleep(poll)


def _serve(data: Path, workers: int, env: dict) -> tuple[subprocess.Popen, str]:
    # start `tessera serve` on a free port; return (process, base URL) once its workers are up
    port = _port()
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers",
                             str(workers), "--data", str(data)], env=env, cwd=str(ROOT),
                            stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            if httpx.get(url + "/healthz", timeout=2).json()["workers"] >= workers:
                break
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.1)
    return proc, url


def _stop(proc: subprocess.Popen) -> None:
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)


def _one_spp(name: str, size: int, seed: int) -> tuple[dict, Path]:
    # return (scenes/<name>.json at size x size, 1 uniform sample per pixel, this seed; its directory)
    path = ROOT / "scenes" / f"{name}.json"
    s = json.loads(path.read_text())
    s["image"] = {"width": size, "height": size}
    s["sampling"] = {"mode": "uniform", "spp": 1, "max_depth": s["sampling"].get("max_depth", 2), "seed": seed}
    return s, path.parent


def _timed_job(c: httpx.Client, scene: dict, tile: int) -> tuple[float, float, dict]:
    # submit; return (seconds to the first tile event on the SSE stream, seconds to done, the done job)
    t0 = time.perf_counter()
    jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": tile}).json()["id"]
    first = None
    with c.stream("GET", f"/v1/jobs/{jid}/events") as r:
        for line in r.iter_lines():
            if first is None and line.startswith("event: tile"):
                first = time.perf_counter() - t0
            if line.startswith("event: final"):
                break
    job = _wait(c, jid)
    return first or float("nan"), time.perf_counter() - t0, job


def measure_batching(scenes=("classic", "demo"), size: int = 512, tile: int = 32,
                     batches=("1", None), repeat: int = 1) -> list[tuple[str, str, str]]:
    """Return table rows: a size x size 1-spp job of each scene on one worker, per TESSERA_BATCH_TILES value.

    Parameters
    ----------
    scenes : scene names under scenes/ (their `file` textures are uploaded as assets)
    size : image width and height (pixels)
    tile : the job's tile_size
    batches : TESSERA_BATCH_TILES values; None is the default (batches sized by TESSERA_BATCH_SAMPLES)
    repeat : jobs per scene and setting (a new seed each; the fastest counts)

    Per setting: wall time POST -> done, ns per camera sample (wall / the job's camera samples), the time
    to the first tile on the SSE stream, and the per-tile overhead: (wall - the sum of the tiles'
    render_seconds) / tiles, i.e. what the service spends per tile outside the render call.
    """
    from service.client import TesseraClient
    from service.queue.sqlite import SQLiteQueue

    rows = []
    walls: dict[tuple[str, str], float] = {}
    for batch in batches:
        label = f"BATCH_TILES={batch}" if batch else "default batching"
        env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
        env.update(PYTHONPATH=str(ROOT), TESSERA_POLL_SECONDS="0.005", NUMBA_NUM_THREADS="1")
        if batch:
            env["TESSERA_BATCH_TILES"] = batch
        data = Path(tempfile.mkdtemp(prefix="tessera-bench-batch-"))
        proc, url = _serve(data, 1, env)
        try:
            with TesseraClient(url, timeout=300) as tc, httpx.Client(base_url=url, timeout=300) as c:
                for name in scenes:
                    warm, base = _one_spp(name, 64, 1)
                    warm = tc.upload_scene_files(warm, base)
                    _timed_job(c, warm, tile)  # kernels, textures and Embree warmed in the worker
                    best = None
                    for i in range(repeat):
                        sc, _ = _one_spp(name, size, 11 + i)
                        sc = tc.upload_scene_files(sc, base)
                        ttft, wall, job = _timed_job(c, sc, tile)
                        if best is None or wall < best[1]:
                            best = (ttft, wall, job)
                    ttft, wall, job = best
                    q = SQLiteQueue(data / "tessera.db")
                    evs = [e.data for e in q.events(job["id"], 0, 100000) if e.kind == "tile"]
                    q.close()
                    render = sum(e.get("render_seconds", 0.0) for e in evs)
                    n, cam = len(evs), job["progress"]["samples"]
                    walls[(name, label)] = wall
                    rows.append((f"{name} {size}x{size} 1 spp, tiles {tile}px ({n}), 1 worker, {label}",
                                 f"{wall:.2f} s, {wall / cam * 1e9:.0f} ns/sample",
                                 f"first tile {ttft * 1000:.0f} ms; per-tile overhead "
                                 f"{(wall - render) / n * 1000:.2f} ms (render {render:.2f} s)"))
        finally:
            _stop(proc)
    labels = [f"BATCH_TILES={b}" if b else "default batching" for b in batches]
    if len(labels) == 2:
        for name in scenes:
            a, b = walls.get((name, labels[0])), walls.get((name, labels[1]))
            if a and b:
                rows.append((f"{name}: {labels[0]} / {labels[1]}", f"ratio {a / b:.2f}",
                             f"saved {(a - b) / (size * size / tile ** 2) * 1000:.2f} ms per tile"))
    return rows


def measure_batching_inprocess(scenes=("classic", "demo"), size: int = 512, tile: int = 32,
                               batches=(1, None)) -> list[tuple[str, str, str]]:
    """Return table rows: the same jobs as `measure_batching`, rendered by an in-process Worker on a SQLite
    store (no server, no HTTP), timed in CPU time of this process (steadier than wall time on a busy machine).

    Per TESSERA_BATCH_TILES value (None: the default batching): CPU ns per camera sample, the CPU the
    service spends per tile outside the render call (leases, heartbeats, blobs, stores), and the CPU
    time until the job's first tile is stored (the scene compiled and warmed beforehand).
    """
    from renderer.assets import AssetResolver
    from renderer.compile import get_compiled
    from renderer.scene import parse_scene
    from service.queue import NewJob
    from service.queue.sqlite import SQLiteQueue
    from service.rendering import make_resolver
    from service.settings import Settings
    from service.worker import Worker

    rows = []
    for name in scenes:
        for batch in batches:
            data = Path(tempfile.mkdtemp(prefix="tessera-bench-batch-"))
            kw = {"batch_tiles": batch} if batch else {}
            st = Settings(data_dir=data, **kw)
            sc, base = _one_spp(name, size, 11)
            scene = parse_scene(sc)
            q = SQLiteQueue(data / "tessera.db")
            w = Worker(st, queue=q)
            w.resolver = AssetResolver(base_dir=base)  # scene files from scenes/, as the CLI reads them
            from renderer.render import render_tile
            from renderer.tiles import Tile

            render_tile(get_compiled(scene, w.resolver), Tile(0, 0, 0, 8, 8))  # compile and load kernels first
            spent = [0.0]

            def timed(fn):
                def call(*a):
                    c0 = time.process_time()
                    try:
                        return fn(*a)
                    finally:
                        spent[0] += time.process_time() - c0
                return call

            w.render_fn, w._render_batch = timed(w.render_fn), timed(w._render_batch)
            tiles = [{"index": i, "x0": x, "y0": y, "x1": min(x + tile, size), "y1": min(y + tile, size)}
                     for i, (y, x) in enumerate((y, x) for y in range(0, size, tile) for x in range(0, size, tile))]
            q.create_job("j", NewJob(scene_json=json.dumps(sc), name=name, priority=0, width=size, height=size,
                                tile_size=tile, tiles=tiles))
            t0 = time.process_time()
            w.step()
            first = time.process_time() - t0
            while w.step():
                pass
            cpu = time.process_time() - t0
            evs = [e.data for e in q.events("j", 0, 100000) if e.kind == "tile"]
            render = spent[0]  # CPU time in the render calls
            job = q.get_job("j")
            q.close()
            label = f"BATCH_TILES={batch}" if batch else "default batching"
            rows.append((f"{name} {size}x{size} 1 spp, {len(evs)} tiles, in-process worker, {label}",
                         f"{cpu / job.samples * 1e9:.0f} CPU ns/sample",
                         f"first tile after {first * 1000:.0f} ms CPU; outside the render call (with the final images, "
                         f"written once) "
                         f"{(cpu - render) / len(evs) * 1000:.2f} ms CPU per tile; render calls: "
                         f"{w.batches_rendered}, {render / job.samples * 1e9:.0f} CPU ns/sample"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--batching", action="store_true", help="only the batching measurement (measure_batching)")
    args = ap.parse_args(argv)
    if args.batching:
        rows = measure_batching_inprocess() + measure_batching(repeat=max(1, min(args.repeat, 3)))
        print(f"\n### Service batching (1 worker, {os.cpu_count()} cores)\n")
        print("| measure | result | notes |")
        print("|---|---|---|")
        for r in rows:
            print(f"| {r[0]} | {r[1]} | {r[2]} |")
        return 0
    data = Path(tempfile.mkdtemp(prefix="tessera-bench-"))
    port = _port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), TESSERA_POLL_SECONDS="0.005")
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers",
                             str(args.workers), "--data", str(data)], env=env, cwd=str(ROOT),
                            stderr=subprocess.DEVNULL, start_new_session=True)
    rows = []
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            for _ in range(300):
                try:
                    if c.get("/healthz").json()["workers"] >= args.workers:
                        break
                except (httpx.HTTPError, ValueError):
                    pass
                time.sleep(0.1)
            trivial = _scene(8, 8)
            _wait(c, c.post("/v1/jobs", json={"scene": trivial}).json()["id"])  # warm every worker's kernels
            for _ in range(args.workers):
                _wait(c, c.post("/v1/jobs", json={"scene": _scene(48, 32), "tile_size": 16}).json()["id"])

            lat = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                _wait(c, c.post("/v1/jobs", json={"scene": trivial}).json()["id"])
                lat.append(time.perf_counter() - t0)
            rows.append(("trivial job end to end (8x8, 1 tile)", f"{statistics.median(lat) * 1000:.1f} ms median",
                         f"min {min(lat) * 1000:.1f} ms, n={len(lat)}"))

            ttft = []
            for i in range(args.repeat):
                sc = _scene(48, 32)
                sc["sampling"] = dict(sc["sampling"], seed=100 + i)  # a new scene each time
                t0 = time.perf_counter()
                jid = c.post("/v1/jobs", json={"scene": sc, "tile_size": 16}).json()["id"]
                with c.stream("GET", f"/v1/jobs/{jid}/events") as r:
                    for line in r.iter_lines():
                        if line.startswith("event: tile"):
                            ttft.append(time.perf_counter() - t0)
                            break
                _wait(c, jid)
            rows.append(("time to first tile (48x32, SSE)", f"{statistics.median(ttft) * 1000:.1f} ms median",
                         f"min {min(ttft) * 1000:.1f} ms, n={len(ttft)}"))

            n = 50
            small = _scene(16, 16)
            t0 = time.perf_counter()
            with ThreadPoolExecutor(8) as pool:
                ids = list(pool.map(lambda i: c.post("/v1/jobs", json={"scene": small, "name": f"s{i}"}).json()["id"],
                                    range(n)))
            for jid in ids:
                _wait(c, jid, 0.01)
            dt = time.perf_counter() - t0
            rows.append(("small jobs throughput (16x16, 50 at once)", f"{n / dt * 60:.0f} jobs/min",
                         f"{dt:.2f} s for {n}"))

            full = json.loads((ROOT / "scenes" / "classic.json").read_text())
            t0 = time.perf_counter()
            job = _wait(c, c.post("/v1/jobs", json={"scene": full, "tile_size": 64}).json()["id"], 0.005)
            svc = time.perf_counter() - t0
            out = data / "cli.png"
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "service.cli", "render", str(ROOT / "scenes" / "classic.json"),
                            "-o", str(out), "--workers", str(args.workers), "-q"], env=env, cwd=str(ROOT),
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            cli = time.perf_counter() - t0
            w, h = full["image"]["width"], full["image"]["height"]
            rows.append((f"service vs CLI, classic {w}x{h}, {args.workers} workers",
                         f"ratio {svc / cli:.2f}", f"service {svc:.2f} s ({job['status']}), CLI {cli:.2f} s "
                                                   "(CLI includes process start + compile)"))
            from renderer.assets import AssetResolver
            from renderer.render import render
            from renderer.scene import parse_scene

            sc = parse_scene(full)
            render(sc, AssetResolver(), tile_size=64, workers=1)  # warm this process
            t0 = time.perf_counter()
            render(sc, AssetResolver(), tile_size=64, workers=1)
            inproc = time.perf_counter() - t0
            rows.append((f"service ({args.workers} workers) vs warm in-process render (1 process)",
                         f"ratio {svc / inproc:.2f}", f"service {svc:.2f} s, in-process {inproc:.2f} s"))
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    print(f"\n### Service benchmark ({args.workers} workers, {os.cpu_count()} cores)\n")
    print("| measure | result | notes |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
