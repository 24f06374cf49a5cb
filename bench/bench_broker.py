"""Broker benchmark: `python -m bench.bench_broker [--tiles 2000] [--jobs 6] [--size 160x120] [--fsync always|everysec] [--redis URL]`.

Compares the embedded SQLite store with the Redis broker (a private `redis-server` on a
free loopback port is started unless --redis is given):

1. Broker overhead per tile (no rendering): one client leases and completes every tile
   of a job with a realistic 32x32 result blob (about 17 KB); also heartbeats. Median
   microseconds per call.
2. Throughput with 1 and 2 worker processes on the same job set (`--jobs` jobs of the
   classic scene at 160x120, 16x16 tiles): SQLite = `tessera serve --workers N`; Redis =
   `tessera serve --workers 0 --broker URL` plus N separate `tessera worker --broker URL`
   processes, each with its own data directory. Wall time from the first POST to the
   last job done (kernels warmed first), tiles/s, and the Redis/SQLite ratio.

Prints a markdown table (paste it into bench/RESULTS.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "service"))

from bench.bench_service import _port, _scene  # noqa: E402  (one free-port and scene helper for both benches)


def _blob() -> bytes:
    from renderer.tiles import Tile, TileResult
    from service import tileblob

    t = Tile(0, 0, 0, 32, 32)
    rng = np.random.default_rng(1)
    res = TileResult(t, rng.random((32, 32, 3), dtype=np.float32), np.full((32, 32), 4, np.int32),
                     np.zeros((32, 32), bool), {"camera": 4096, "shadow": 4096})
    return tileblob.pack(res)


def overhead(queue, n: int, scene_mb: float = 0.0) -> dict[str, float]:
    # median seconds of lease, heartbeat and complete over n one-tile leases of a job whose scene JSON is
    # `scene_mb` MB (0: "{}"; a scene with large inline meshes is megabytes)
    from service.queue import NewJob

    tiles = [{"index": i, "x0": 0, "y0": 0, "x1": 32, "y1": 32} for i in range(n)]
    scene = '{"pad": "' + "x" * int(scene_mb * 1e6) + '"}' if scene_mb else "{}"
    queue.create_job(f"bench-overhead-{scene_mb:g}", NewJob(scene_json=scene, name=None, priority=0, width=32,
                                                                   height=32 * n, tile_size=32, tiles=tiles))
    blob = _blob()
    lease_t, hb_t, done_t = [], [], []
    while True:
        t0 = time.perf_counter()
        lease = queue.lease("bench", 30)
        t1 = time.perf_counter()
        if lease is None:
            break
        queue.heartbeat(lease.lease_id, 30)
        t2 = time.perf_counter()
        queue.complete(lease.lease_id, blob, rays=8192, samples=4096, data={"render_seconds": 0.0123, "batch": "bench:1"})
        t3 = time.perf_counter()
        lease_t.append(t1 - t0)
        hb_t.append(t2 - t1)
        done_t.append(t3 - t2)
    us = lambda xs: statistics.median(xs) * 1e6  # noqa: E731
    return {"lease": us(lease_t), "heartbeat": us(hb_t), "complete": us(done_t),
            "per_tile": us([a + b for a, b in zip(lease_t, done_t)]), "tiles": len(lease_t)}


class Farm:
    def __init__(self, backend: str, workers: int, redis_url: str | None):
        self.backend, self.n, self.redis_url = backend, workers, redis_url
        self.tmp = Path(tempfile.mkdtemp(prefix=f"tessera-bench-{backend}-"))
        self.port = _port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
        self.env.update({"PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
                         "TESSERA_POLL_SECONDS": "0.01"})
        self.procs: list[subprocess.Popen] = []

    def _spawn(self, args: list[str], data: Path) -> None:
        data.mkdir(parents=True, exist_ok=True)
        log = open(data / "log", "ab")
        self.procs.append(subprocess.Popen([sys.executable, "-m", "service.cli", *args, "--data", str(data)],
                                           env=self.env, cwd=str(ROOT), stdout=log, stderr=subprocess.STDOUT))

    def start(self) -> "Farm":
        serve = ["serve", "--host", "127.0.0.1", "--port", str(self.port)]
        if self.backend == "sqlite":
            self._spawn(serve + ["--workers", str(self.n)], self.tmp / "api")
        else:
            self._spawn(serve + ["--workers", "0", "--broker", self.redis_url], self.tmp / "api")
            for i in range(self.n):
                self._spawn(["worker", "--broker", self.redis_url], self.tmp / f"worker{i}")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("server did not come up")

    def stop(self) -> None:
        for p in reversed(self.procs):
            p.terminate()
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()

    def run(self, jobs: int, w: int, h: int) -> tuple[float, int]:
        with httpx.Client(base_url=self.url, timeout=60) as c:
            # warm every worker (kernels, compiled scene): one job of the same scene first
            warm = [c.post("/v1/jobs", json={"scene": _scene(w, h), "tile_size": 16}).json()["id"]]
            self._wait(c, warm)
            t0 = time.perf_counter()
            ids = [c.post("/v1/jobs", json={"scene": _scene(w, h), "tile_size": 16, "name": f"b{i}"}).json()["id"]
                   for i in range(jobs)]
            done = self._wait(c, ids)
            wall = time.perf_counter() - t0
        return wall, sum(j["progress"]["tiles_done"] for j in done)

    @staticmethod
    def _wait(c: httpx.Client, ids: list[str]) -> list[dict]:
        out = []
        for jid in ids:
            while True:
                j = c.get(f"/v1/jobs/{jid}").json()
                if j["status"] in ("done", "failed", "cancelled"):
                    assert j["status"] == "done", j
                    out.append(j)
                    break
                time.sleep(0.01)
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiles", type=int, default=2000, help="tiles for the overhead measurement")
    ap.add_argument("--jobs", type=int, default=6, help="jobs in the throughput job set")
    ap.add_argument("--size", default="160x120", help="image size of the job set's scene")
    ap.add_argument("--fsync", default="always", choices=["always", "everysec"],
                    help="appendfsync of the private redis-server (always ~ SQLite synchronous=FULL)")
    ap.add_argument("--redis", default=None, help="use this Redis (default: start a private redis-server)")
    ap.add_argument("--big-scene-mb", type=float, default=16.0, help="scene JSON size of the big-scene rows")
    ap.add_argument("--big-scene-tiles", type=int, default=100, help="tiles for the big-scene rows")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    from service.queue.redis import RedisQueue
    from service.queue.sqlite import SQLiteQueue

    server = None
    url = args.redis
    if url is None:
        from redisproc import RedisProc

        server = RedisProc(Path(tempfile.mkdtemp(prefix="tessera-bench-redis-")), appendfsync=args.fsync).start()
        url = server.url
    try:
        rows = []
        with tempfile.TemporaryDirectory() as d:
            sq = SQLiteQueue(Path(d) / "q.db")
            rows.append(("sqlite", overhead(sq, args.tiles)))
            rows.append((f"sqlite, {args.big_scene_mb:g} MB scene", overhead(sq, args.big_scene_tiles, args.big_scene_mb)))
            sq.close()
        rq = RedisQueue(url, prefix=f"bench{os.getpid()}")
        rows.append(("redis", overhead(rq, args.tiles)))
        rows.append((f"redis, {args.big_scene_mb:g} MB scene", overhead(rq, args.big_scene_tiles, args.big_scene_mb)))
        rq.close()
        print(f"\nBroker overhead per tile ({args.tiles} tiles, {args.big_scene_tiles} in the big-scene rows, 32x32 "
              f"result blob of {len(_blob())} bytes, one client, median us; redis appendfsync "
              f"{args.fsync if server else 'as configured'}, sqlite synchronous=FULL):\n")
        print("| backend | lease | heartbeat | complete | lease+complete |")
        print("|---|---:|---:|---:|---:|")
        for name, r in rows:
            print(f"| {name} | {r['lease']:.0f} | {r['heartbeat']:.0f} | {r['complete']:.0f} | {r['per_tile']:.0f} |")

        w, h = (int(v) for v in args.size.split("x"))
        results = {}
        for n in (1, 2):
            for backend in ("sqlite", "redis"):
                if server is not None:
                    server.flush()
                farm = Farm(backend, n, url).start()
                try:
                    results[(backend, n)] = farm.run(args.jobs, w, h)
                finally:
                    farm.stop()
        print(f"\nThroughput, {args.jobs} jobs x {w}x{h} classic scene, 16x16 tiles (real renderer, "
              f"{os.cpu_count()} cores):\n")
        print("| workers | backend | wall s | tiles/s | redis / sqlite time |")
        print("|---:|---|---:|---:|---:|")
        for n in (1, 2):
            for backend in ("sqlite", "redis"):
                wall, tiles = results[(backend, n)]
                ratio = wall / results[("sqlite", n)][0]
                print(f"| {n} | {backend} | {wall:.2f} | {tiles / wall:.1f} | {ratio:.2f} |")
    finally:
        if server is not None:
            server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
