"""A render farm on a real redis-server: one API process and separate `tessera worker` processes that share
nothing but the broker URL (different data directories, as if on different machines), and its faults."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from svc_helpers import PY, ROOT, ServerProc, free_port, sse_read, tiny_scene
from test_e2e import assert_bit_identical

TEXTURE = ROOT / "scenes" / "assets" / "checker_fine.png"
FAST = {"TESSERA_LEASE_SECONDS": "3", "TESSERA_HEARTBEAT_SECONDS": "0.3", "TESSERA_POLL_SECONDS": "0.02"}


class Farm:
    def __init__(self, tmp_path: Path, redis_server):
        self.tmp = tmp_path
        self.redis = redis_server
        self.url = redis_server.url
        self.api: ServerProc | None = None
        self.workers: list[subprocess.Popen] = []
        self.env = dict(os.environ)
        for k in [k for k in self.env if k.startswith("TESSERA_")]:
            del self.env[k]
        self.env.update({"PYTHONPATH": str(ROOT), "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", **FAST,
                         "TESSERA_LOG_LEVEL": "INFO"})  # the workers say when they start leasing (wait_ready)

    def start_api(self, env: dict | None = None) -> ServerProc:
        """`tessera serve --workers 0` with the broker given by environment variable (TESSERA_BROKER)."""
        if self.api is None:
            self.api = ServerProc(self.tmp / "api", workers=0, env={**FAST, "TESSERA_BROKER": self.url, **(env or {})})
        return self.api.start()

    def start_worker(self, name: str, env: dict | None = None) -> subprocess.Popen:
        """`tessera worker --broker URL --data <own dir>`: nothing in common with the API but the URL."""
        d = self.tmp / name
        d.mkdir(parents=True, exist_ok=True)
        log = open(d / "worker.log", "ab")
        p = subprocess.Popen([PY, "-m", "service.cli", "worker", "--broker", self.url, "--data", str(d)],
                             env={**self.env, **(env or {})}, cwd=str(d), stdout=log, stderr=subprocess.STDOUT)
        self.workers.append(p)
        return p

    def wait_ready(self, *names: str, timeout: float = 60) -> None:
        """Wait until these workers are leasing: each has logged "worker ... started", which it does right
        before its first lease (then every TESSERA_POLL_SECONDS while idle)."""
        deadline = time.monotonic() + timeout

        def started(name: str) -> bool:
            log = self.tmp / name / "worker.log"
            return log.exists() and any(" started" in line and "worker " in line
                                        for line in log.read_text(errors="replace").splitlines())

        while not all(started(n) for n in names):
            assert time.monotonic() < deadline, "workers did not start"
            time.sleep(0.05)

    def queue(self):
        from service.queue.redis import RedisQueue

        return RedisQueue(self.url)

    def stop(self) -> None:
        # killed, not stopped: the end of a test, where nothing is asserted on a graceful stop (half a second each)
        for p in self.workers:
            if p.poll() is None:
                p.kill()
        for p in self.workers:
            p.wait(15)
        if self.api is not None and self.api.proc is not None:
            self.api.kill_all()


@pytest.fixture
def farm(tmp_path, redis_server):
    redis_server.flush()
    f = Farm(tmp_path, redis_server)
    yield f
    f.stop()


def textured_scene(client: httpx.Client) -> tuple[dict, str]:
    aid = client.post("/v1/assets", content=TEXTURE.read_bytes()).json()["id"]
    scene = tiny_scene()
    scene["textures"] = {"checker": {"type": "image", "asset": aid}}
    scene["materials"]["white"] = dict(scene["materials"]["white"], diffuse="checker")
    return scene, aid


def reference(scene: dict):
    from renderer.assets import AssetResolver
    from renderer.render import render
    from renderer.scene import parse_scene

    return render(parse_scene(scene), AssetResolver(store=lambda aid: TEXTURE), tile_size=64)


def submit(api: ServerProc, scene: dict, **kw) -> str:
    with api.client() as c:
        r = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16, **kw})
        assert r.status_code == 202, r.text
        return r.json()["id"]


def test_two_workers_on_two_machines_bit_identical(farm):
    api = farm.start_api()
    with api.client() as c:
        scene, aid = textured_scene(c)
        health = c.get("/healthz").json()
        assert health["backend"] == "redis"
    farm.start_worker("machine-b", {"TESSERA_TEST_TILE_DELAY": "0.3"})
    farm.start_worker("machine-c", {"TESSERA_TEST_TILE_DELAY": "0.3"})
    farm.wait_ready("machine-b", "machine-c")
    jid = submit(api, scene)
    job = api.wait_job(jid, timeout=90)
    assert job["status"] == "done", job
    assert_bit_identical(api, jid, reference(scene))
    q = farm.queue()
    consumers = q.r.xinfo_consumers(q._k("q", "0"), "tessera")
    assert len(consumers) == 2, consumers  # both workers read tiles from the stream
    hexd = aid.split(":", 1)[1]
    for m in ("machine-b", "machine-c"):  # the texture reached each "machine" through the broker
        assert (farm.tmp / m / "assets" / hexd).read_bytes() == TEXTURE.read_bytes()
        assert not (farm.tmp / m / "jobs").exists() or not any((farm.tmp / m / "jobs").iterdir())
    deadline = time.monotonic() + 60
    while q.pending_finals() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (api.data_dir / "jobs" / jid / "image.exr").is_file()  # the API keeps the final images
    assert 0 < q.r.ttl(q._k("result", jid, "0")) <= 86400  # intermediate tile data expires
    assert q.r.ttl(q._k("job", jid)) == -1
    q.close()


def _held_by(q, jid: str) -> dict[str, list[int]]:
    # worker id -> the tile indices of job `jid` it holds leases on (the broker's lease records)
    tiles = {k.decode(): v.decode() for k, v in q.r.hgetall(q._k("lid")).items()}
    out: dict[str, list[int]] = {}
    for lid, owner in q.r.hgetall(q._k("lowner")).items():
        job, _, idx = tiles.get(lid.decode(), "|").rpartition("|")
        if job == jid:
            out.setdefault(owner.decode(), []).append(int(idx))
    return {o: sorted(ix) for o, ix in out.items()}


@pytest.mark.parametrize("batch", [
    # adaptive, 256 first-pass samples per 8x8 tile, 32 tiles: batches of 1, then 4 tiles (an eighth of the job)
    ({"TESSERA_BATCH_SAMPLES": "1024", "TESSERA_TEST_TILE_DELAY": "0.2"}, (64, 32), 8),
    ({"TESSERA_BATCH_TILES": "1", "TESSERA_TEST_TILE_DELAY": "0.6"}, (48, 32), 16)], ids=["batch", "one-tile"])
def test_sigkill_worker_mid_batch_is_reclaimed(farm, batch):
    # a worker on another machine killed while it holds its leases: they expire, the other worker re-renders
    # exactly those tiles (attempts 2), every tile is stored once, and the image is the renderer's
    slow, (w, h), tile = batch
    api = farm.start_api()
    scene = tiny_scene(w, h)
    jid = submit(api, scene, tile_size=tile)
    n = (w // tile) * (h // tile)
    victim = farm.start_worker("machine-b", slow)
    farm.start_worker("machine-c", slow)
    farm.wait_ready("machine-b", "machine-c")
    q = farm.queue()
    at_least = 1 if slow.get("TESSERA_BATCH_TILES") == "1" else 2
    deadline = time.monotonic() + 60
    api.wait_tiles(jid, 1)
    while time.monotonic() < deadline:  # kill the victim while it holds a batch, after a first tile is done
        mine = [ix for o, ix in _held_by(q, jid).items() if f":{victim.pid}:" in o]
        if mine and len(mine[0]) >= at_least:
            break
        time.sleep(0.02)
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait(5)
    # its leases stay on record until they expire (no supervisor on "machine-b"): exactly what it held
    held = [ix for o, ix in _held_by(q, jid).items() if f":{victim.pid}:" in o]
    assert held and held[0], "the victim held no tile when it was killed"
    held = held[0]
    job = api.wait_job(jid, timeout=90)
    assert job["status"] == "done", job
    assert_bit_identical(api, jid, reference(scene))
    attempts = {t.index: t.attempts for t in q.tiles(jid)}
    assert {i for i, a in attempts.items() if a == 2} == set(held), (held, attempts)  # the victim's, only
    assert set(attempts.values()) <= {1, 2}, attempts
    assert sorted(e.data["index"] for e in q.events(jid, 0, 1000) if e.kind == "tile") == list(range(n))
    assert [i for i, _ in q.tile_results(jid)] == list(range(n))
    q.close()


def test_restart_api_mid_job_streams_resume(farm):
    api = farm.start_api()
    scene = tiny_scene()
    jid = submit(api, scene)
    farm.start_worker("machine-b", {"TESSERA_TEST_TILE_DELAY": "0.4"})
    first = sse_read(api.url + f"/v1/jobs/{jid}/events", stop_after_tiles=2)
    api.kill_all()  # the API only: workers are separate processes on "other machines"
    api.start()
    last = [i for i, _, _ in first if i is not None][-1]
    rest = sse_read(api.url + f"/v1/jobs/{jid}/events", last_id=last)
    ids = [i for i, _, _ in first + rest if i is not None]
    assert ids == list(range(1, len(ids) + 1)), ids  # every event once, in order, across the restart
    tiles = sorted(d["index"] for _, k, d in first + rest if k == "tile")
    assert tiles == list(range(6)) and rest[-1][1] == "final" and rest[-1][2]["status"] == "done"
    assert_bit_identical(api, jid, reference(scene))


def test_restart_redis_mid_job(farm):
    api = farm.start_api()
    scene = tiny_scene()
    jid = submit(api, scene)
    farm.start_worker("machine-b", {"TESSERA_TEST_TILE_DELAY": "0.3"})
    api.wait_tiles(jid, 2)
    farm.redis.restart()  # SIGKILL + start on the same port: the AOF (fsync always) brings everything back
    job = api.wait_job(jid, timeout=90)
    assert job["status"] == "done", job
    assert_bit_identical(api, jid, reference(scene))
    q = farm.queue()
    assert len([e for e in q.events(jid, 0, 100) if e.kind == "tile"]) == 6
    q.close()


def test_a_broker_outage_longer_than_the_lease_costs_no_attempt(farm):
    # Redis down twice for longer than the lease (3 s) while a worker holds a one-tile job's tile: when the broker
    # is back the lease is still the holder's (another worker's lease call, made first, takes nothing), the tile
    # is rendered and stored once with attempts 1, and the image is the renderer's
    api = farm.start_api()
    scene = tiny_scene(48, 32)
    jid = submit(api, scene, tile_size=64)
    slow = {"TESSERA_TEST_TILE_DELAY": "5"}  # holds the lease across the outages (or stores it after them)
    farm.start_worker("machine-b", slow)
    farm.start_worker("machine-c", slow)
    farm.wait_ready("machine-b", "machine-c")
    q = farm.queue()
    deadline = time.monotonic() + 60
    while not _held_by(q, jid):
        assert time.monotonic() < deadline, "the tile was never leased"
        time.sleep(0.02)
    lease_seconds = float(FAST["TESSERA_LEASE_SECONDS"])
    for _ in range(2):
        farm.redis.kill()
        time.sleep(lease_seconds * 1.5)  # the outage itself: no worker reaches the broker for longer than a lease
        farm.redis.start()
        sec, usec = q.r.time()
        back = sec + usec / 1e6
        assert q.lease("machine-d", lease_seconds) is None  # the first lease call after it: nothing expired
        while True:  # the holder's heartbeat goes through again (its lease runs from then), or the tile is stored
            exp = q.r.zscore(q._k("lz"), f"{jid}|0")
            if exp is None or exp >= back + lease_seconds:
                break
            assert time.monotonic() < deadline + 60, "the holder never heartbeat again"
            time.sleep(0.02)
    job = api.wait_job(jid, timeout=90)
    assert job["status"] == "done", job
    assert [t.attempts for t in q.tiles(jid)] == [1]
    assert [e.data["attempts"] for e in q.events(jid, 0, 100) if e.kind == "tile"] == [1]
    assert_bit_identical(api, jid, reference(scene))
    q.close()


@pytest.mark.parametrize("command", ["serve", "worker"])
def test_unreachable_broker_is_a_clear_error(tmp_path, command):
    url = f"redis://127.0.0.1:{free_port()}/0"  # nothing listens there
    env = {k: v for k, v in os.environ.items() if not k.startswith("TESSERA_")}
    env.update({"PYTHONPATH": str(ROOT), "TESSERA_BROKER_WAIT": "1"})
    # `serve` on a free port of its own: a service the developer runs on the default one must not fail the test
    args = ["--workers", "0", "--port", str(free_port())] if command == "serve" else ["--workers", "1"]
    p = subprocess.run([sys.executable, "-m", "service.cli", command, "--broker", url, "--data", str(tmp_path), *args],
                       env=env, cwd=str(ROOT), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "cannot reach the Redis broker at " + url in p.stderr, p.stderr[-2000:]
    assert "Traceback" not in p.stderr  # (and within the run's 60 s: it gives up, it does not hang)


def test_a_progressive_job_by_passes_on_two_machines_is_the_one_shot_image_and_continues(farm):
    # passes on the farm: tiles waiting for a later pass on the broker's ready set, their states in Redis
    from test_passes import _assert_one_shot_exr

    api = farm.start_api()
    farm.start_worker("machine-b", {"TESSERA_TEST_TILE_DELAY": "0.05", "TESSERA_BATCH_SAMPLES": "512"})
    farm.start_worker("machine-c", {"TESSERA_TEST_TILE_DELAY": "0.05", "TESSERA_BATCH_SAMPLES": "512"})
    farm.wait_ready("machine-b", "machine-c")
    scene = tiny_scene(48, 32, sampling={"mode": "progressive", "target_error": 0.02, "max_spp": 16, "seed": 3})
    jid = submit(api, scene, tile_size=16)
    job = api.wait_job(jid, timeout=120)
    assert job["status"] == "done" and job["progress"]["passes"] >= 2, job
    _assert_one_shot_exr(api, jid, reference(scene))
    tighter = {**scene, "sampling": {**scene["sampling"], "target_error": 0.005}}
    with api.client() as c:
        r = c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.005})
        assert r.status_code == 202, r.text
    assert api.wait_job(jid, timeout=120)["status"] == "done"
    _assert_one_shot_exr(api, jid, reference(tighter))
