"""Service benchmark: `python -m bench.bench_service [--workers 2] [--repeat 10]`.

Starts a real `tessera serve` (random port, temporary data dir) and measures

* latency of a trivial job end to end (POST -> status done, 8x8 pixels, one tile),
* time to first tile (POST -> first `tile` event on the SSE stream, 48x32 classic scene),
* jobs/min for small jobs (50 jobs of 16x16 submitted at once),
* service vs CLI on the same scene (scenes/classic.json at its full size): wall time of
  POST -> done versus `tessera render` in a subprocess with the same number of workers.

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=10)
    args = ap.parse_args(argv)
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
