"""Real `tessera serve` processes against what an attacker or a bad deployment throws at them (issue 13, items
15 and 17-22): every answer is a 4xx/5xx that names the parameter or the setting, never a 500 or a cut stream."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from svc_helpers import PY, ROOT, free_port, tiny_scene

HUGE = "99999999999999999999"  # > 2^64: overflowed SQLite before


def _problems(r: httpx.Response) -> str:
    body = r.json()
    return " ".join(body.get("problems") or [body.get("detail", "")])


# ------------------------------------------------------------------ item 15: no 500s, no cut streams


def test_out_of_range_numbers_and_deep_bodies_are_4xx(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        r = c.get("/v1/jobs", params={"offset": HUGE})
        assert r.status_code == 422 and "offset" in _problems(r), r.text
        r = c.post("/v1/jobs", content=b"[" * 100_000, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and "nested too deeply" in _problems(r), r.text
        body = '{"scene": {}, "priority": ' + "7" * 5000 + "}"
        r = c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and "priority" in _problems(r), r.text
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).json()["id"]
        r = c.get(f"/v1/jobs/{jid}/events", params={"after": HUGE})
        assert r.status_code == 422 and "after" in _problems(r), r.text
        r = c.get(f"/v1/jobs/{jid}/events", headers={"Last-Event-ID": HUGE})
        assert r.status_code == 422 and "Last-Event-ID" in _problems(r), r.text
        assert c.get("/healthz").status_code == 200  # the server is still fine
    with pytest.raises(InvalidStatus) as info:
        with ws_connect(srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream?after={HUGE}"):
            pass
    assert info.value.response.status_code == 422
    assert b"after" in info.value.response.body


# ------------------------------------------------------------------ item 21: cross-site requests


def test_cross_site_requests_are_refused(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    own = f"http://127.0.0.1:{srv.port}"
    body = httpx.Request("POST", "/", json={"scene": tiny_scene(8, 8)}).content
    with srv.client() as c:
        # a <form> or fetch(no-cors) from any page can send text/plain without a preflight
        r = c.post("/v1/jobs", content=body, headers={"Content-Type": "text/plain"})
        assert r.status_code == 415 and "Content-Type" in _problems(r), r.text
        r = c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json",
                                                      "Origin": "http://evil.example"})
        assert r.status_code == 403 and "Origin" in r.json()["detail"], r.text
        r = c.post("/v1/assets", content=b"v 0 0 0\nf 1 1 1\n", headers={"Origin": "http://evil.example"})
        assert r.status_code == 403
        # DNS rebinding: evil.example resolving to 127.0.0.1 sends its own name as Host
        r = c.get("/v1/jobs", headers={"Host": "evil.example"})
        assert r.status_code == 400 and "TESSERA_ALLOWED_HOSTS" in r.json()["detail"], r.text
        assert c.get("/v1/jobs").status_code == 200
        assert c.get("/v1/jobs", headers={"Host": f"localhost:{srv.port}"}).status_code == 200
        r = c.post("/v1/jobs", content=body, headers={"Content-Type": "application/json", "Origin": own})
        assert r.status_code == 202, r.text  # the service's own page
        jid = r.json()["id"]
        assert c.get("/v1/jobs").json()["total"] == 1
    ws = srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream"
    with pytest.raises(InvalidStatus) as info:
        with ws_connect(ws, origin="http://evil.example"):
            pass
    assert info.value.response.status_code == 403
    with ws_connect(ws, origin=own) as conn:  # same origin: served
        assert conn.recv(timeout=10)[:4] == b"TSF1"


def test_allowed_hosts_setting_serves_other_names(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_ALLOWED_HOSTS": "render-box.lan"})
    with srv.client() as c:
        assert c.get("/v1/jobs", headers={"Host": "render-box.lan:8000"}).status_code == 200
        assert c.get("/v1/jobs", headers={"Host": "localhost"}).status_code == 400  # the list replaces the default
        assert c.get("/v1/jobs").status_code == 200  # 127.0.0.1 is the --host address, always allowed


# ------------------------------------------------------------------ item 22: reads need the token when one is set

PUBLIC = {"/healthz", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/v1/schema/scene",
          "/v1/examples", "/v1/examples/{name}", "/jobs/{job_id}"}


def test_reads_need_the_token_when_one_is_set(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_API_TOKEN": "s3cret"})
    auth = {"Authorization": "Bearer s3cret"}
    with srv.client() as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}, headers=auth)
        jid = r.json()["id"]
        bid = c.post("/v1/batches", json={"jobs": [{"scene": tiny_scene(8, 8)}]}, headers=auth).json()["id"]
        aid = c.post("/v1/assets", content=b"v 0 0 0\nf 1 1 1\n", headers=auth).json()["id"]
        values = {"job_id": jid, "batch_id": bid, "asset_id": aid, "fmt": "png", "name": "classic"}
        gets = [p for p, ops in c.get("/openapi.json").json()["paths"].items() if "get" in ops]
        gets += ["/jobs/{job_id}", "/", "/docs"]
        open_without_token = []
        for path in gets:
            url = path.format(**values)
            r = c.get(url, params={"partial": 1} if "image" in url or "heatmap" in url else None)
            if r.status_code != 401:
                open_without_token.append(path)
                continue
            if path.endswith("/events"):
                continue  # a live stream (checked with ?token= below)
            ok = c.get(url, headers=auth, params={"partial": 1} if "image" in url or "heatmap" in url else None)
            assert ok.status_code != 401, (path, ok.text)
        assert set(open_without_token) <= PUBLIC | {"/"}, open_without_token
        assert {"/healthz", "/v1/schema/scene"} <= set(open_without_token)
        assert "/metrics" not in open_without_token
        # streams take ?token= (EventSource and WebSocket cannot send headers)
        assert c.get(f"/v1/jobs/{jid}/events").status_code == 401
        with httpx.stream("GET", srv.url + f"/v1/jobs/{jid}/events?token=s3cret", timeout=10) as s:
            assert s.status_code == 200
    ws = srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream"
    with pytest.raises(InvalidStatus) as info:
        with ws_connect(ws):
            pass
    assert info.value.response.status_code == 401
    with ws_connect(ws + "?token=s3cret") as conn:
        assert conn.recv(timeout=10)[:4] == b"TSF1"


def test_public_reads_setting(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_API_TOKEN": "s3cret",
                                         "TESSERA_PUBLIC_READS": "1"})
    with srv.client() as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}, headers={"Authorization": "Bearer s3cret"})
        assert c.get(f"/v1/jobs/{r.json()['id']}").status_code == 200
        assert c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).status_code == 401  # writes still need it


# ------------------------------------------------------------------ items 18-20: settings and the store at start-up


def _start_serve(args: list[str], env: dict | None = None) -> subprocess.Popen:
    # output to files, not pipes: several of these run at once (_finished), and none may stall on a full pipe
    e = dict(os.environ, PYTHONPATH=str(ROOT), **(env or {}))
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    proc = subprocess.Popen([PY, "-m", "service.cli", "serve", *args], env=e, cwd=str(ROOT), stdout=out,
                            stderr=err, text=True)
    proc.outputs = (out, err)
    return proc


def _finished(procs: list[subprocess.Popen], timeout: float = 60) -> list[subprocess.CompletedProcess]:
    """Wait for start-ups begun with _start_serve: each that is refused is a second or so of Python starting,
    so several are started at once, on whichever core is free, instead of one after the other."""
    done = []
    deadline = time.monotonic() + timeout
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            for p in procs:
                p.kill()
            raise
        out, err = proc.outputs
        out.seek(0)
        err.seek(0)
        done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read()))
        out.close()
        err.close()
    return done


def _start_bad_serve(data_dir, env: dict) -> subprocess.Popen:
    return _start_serve(["--port", str(free_port()), "--workers", "0", "--data", str(data_dir)], env)


def test_lowercase_log_level_works_and_bad_settings_stop_start_up(server_factory, tmp_path):
    refused = {"TESSERA_LOG_LEVEL": ({"TESSERA_LOG_LEVEL": "loud"},),
               "heartbeat_seconds": ({"TESSERA_HEARTBEAT_SECONDS": "15"},),
               "lease_seconds": ({"TESSERA_LEASE_SECONDS": "4", "TESSERA_HEARTBEAT_SECONDS": "3"},),
               "TESSERA_BATCH_TILES": ({"TESSERA_BATCH_TILES": "0"}, {"TESSERA_BATCH_TILES": "1000"}),
               "TESSERA_BATCH_SAMPLES": ({"TESSERA_BATCH_SAMPLES": "0"},)}
    runs = [(name, env) for name, envs in refused.items() for env in envs]
    # the refused start-ups run while the server below serves (each in a data folder of its own)
    procs = [_start_bad_serve(tmp_path / f"bad{i}", env) for i, (_, env) in enumerate(runs)]
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake", "TESSERA_LOG_LEVEL": "info"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()["id"]
    assert srv.wait_job(jid, timeout=60)["status"] == "done"  # workers crash-looped on "Unknown level: 'info'"
    assert "Unknown level" not in srv.log.read_text()
    for (name, env), out in zip(runs, _finished(procs)):
        assert out.returncode == 2, out
        assert name in out.stderr and "Traceback" not in out.stderr, out.stderr
        if env == {"TESSERA_BATCH_TILES": "1000"}:
            assert "less than or equal to 256" in out.stderr, out.stderr  # the limit, named


def test_store_busy_timeout_is_shorter_than_the_lease(tmp_path):
    from service.queue import open_queue
    from service.settings import Settings

    for lease in (4.0, 15.0, 300.0):
        q = open_queue(Settings(data_dir=tmp_path, lease_seconds=lease, heartbeat_seconds=1))
        (ms,) = q._db().execute("PRAGMA busy_timeout").fetchone()
        assert 0 < ms / 1000 < lease / 2, (lease, ms)
        q.close()


def test_a_burst_of_writers_in_one_process_waits_its_turn_instead_of_failing_busy(tmp_path):
    # 16 threads storing jobs at once in one process (the API under a burst of POSTs).  SQLite's busy handler
    # serves its waiters in no order, so one thread could wait out the whole busy timeout while the others kept
    # committing and answer 503 "database is locked"; a busy timeout far below the burst's length shows it.
    from concurrent.futures import ThreadPoolExecutor

    from service.queue.base import NewJob, QueueUnavailable
    from service.queue.sqlite import SQLiteQueue

    q = SQLiteQueue(tmp_path / "q.db", busy_timeout_ms=20)
    tiles = [{"index": i, "x0": 0, "y0": 0, "x1": 8, "y1": 8} for i in range(64)]

    def store(i):
        try:
            q.create_job(f"j{i}", NewJob(scene_json="{}" * 500, name=None, priority=i % 4, width=64, height=64,
                                         tile_size=8, tiles=tiles))
        except QueueUnavailable as exc:
            return str(exc)

    with ThreadPoolExecutor(16) as pool:
        failed = [e for e in pool.map(store, range(400)) if e]
    assert failed == []
    assert q.list_jobs(limit=1)[1] == 400


def test_healthz_reports_workers_that_keep_dying(server_factory):
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake", "TESSERA_TEST_CRASH_ON_SCENE_NAME": "boom",
                                         "TESSERA_MAX_ATTEMPTS": "1000"})
    with srv.client() as c:
        assert c.get("/healthz").json()["status"] == "ok"
        c.post("/v1/jobs", json={"scene": tiny_scene(8, 8), "name": "boom"})
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            r = c.get("/healthz")
            if r.json()["status"] != "ok":
                break
            time.sleep(0.2)
        body = r.json()
        assert body["status"] == "degraded" and any(p.startswith("workers:") for p in body["problems"]), body
        assert r.status_code == 200  # still serving: reads work


def test_empty_or_corrupt_store_refuses_to_start(tmp_path):
    cases = ((b"", "empty (0 bytes)"), (b"this is not a database" * 100, "not a usable"))
    for content, _ in cases:
        d = tmp_path / f"d{len(content)}"
        d.mkdir()
        (d / "tessera.db").write_bytes(content)
    outs = _finished([_start_bad_serve(tmp_path / f"d{len(content)}", {}) for content, _ in cases])
    for (content, words), out in zip(cases, outs):
        d = tmp_path / f"d{len(content)}"
        assert out.returncode == 2, out
        assert words in out.stderr and "Traceback" not in out.stderr, out.stderr
        assert "backup" in out.stderr
        assert (d / "tessera.db").read_bytes() == content  # nothing was changed


# ------------------------------------------------------------------ item 17: disk full


@pytest.fixture
def small_disk(tmp_path):
    """A 24 MiB tmpfs (needs root and mount); skip where it cannot be mounted."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.decode().strip()})")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(path):
    """Fill the disk holding `path` to the last byte (a file of everything that is free)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for size in (1 << 20, 1 << 12, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError:
                pass
    finally:
        os.close(fd)


def test_disk_full_refuses_work_keeps_results_and_recovers(small_disk, server_factory):
    data = small_disk / "data"
    # the running job's first batch is one tile and its next ones four (a first batch of half the job, 32
    # tiles, held 0.3 s each, was waited out before the disk was filled): its tiles stay slow, so it is still
    # running when the disk fills and until the server stops
    env = {"TESSERA_RENDERER": "fake", "TESSERA_TEST_TILE_DELAY": "0.3", "TESSERA_BATCH_SAMPLES": "1024"}
    srv = server_factory(workers=1, env=env, data_dir=data)
    with srv.client() as c:
        done = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "tile_size": 16}).json()["id"]
        assert srv.wait_job(done)["status"] == "done"
        running = c.post("/v1/jobs", json={"scene": tiny_scene(64, 64), "tile_size": 8}).json()["id"]
        srv.wait_tiles(running, 2)
        filler = small_disk / "filler"
        _fill(filler)
        r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)})
        assert r.status_code == 507 and "disk is full" in r.json()["detail"], r.text
        assert c.get(f"/v1/jobs/{done}/image.png").status_code == 200  # finished jobs stay readable
        job = c.get(f"/v1/jobs/{running}").json()
        assert job["status"] == "running" and "disk is full" in (job["notice"] or ""), job
        h = c.get("/healthz").json()
        assert h["status"] == "degraded" and "disk is full" in " ".join(h["problems"])
    srv.stop()
    # restart on the full disk: serves reads (degraded), does not crash; the rest of the job needs no slow tiles
    srv2 = server_factory(workers=1, env={**env, "TESSERA_TEST_TILE_DELAY": "0"}, data_dir=data)
    with srv2.client() as c:
        assert c.get("/healthz").json()["status"] == "degraded"
        assert c.get(f"/v1/jobs/{done}/image.png").status_code == 200
        assert c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).status_code == 507
        filler.unlink()
        assert srv2.wait_job(running, timeout=120)["status"] == "done"  # resumes once space is freed
        assert c.get("/healthz").json()["status"] == "ok"
    log = srv2.log.read_text()
    assert log.count("cannot lease tiles") <= 3, log[-3000:]  # said once, not twice a second


# ------------------------------------------------------------------ item 24: partial images are cached


def test_partial_image_is_cached_between_tiles(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(4096, 4096, sampling={"mode": "uniform", "spp": 1}),
                                       "tile_size": 1024}).json()["id"]
        # the API process's CPU time per request (a loaded machine stretches wall time, not this)
        from svc_helpers import cpu_seconds

        t0 = cpu_seconds(srv.proc.pid)
        first = c.get(f"/v1/jobs/{jid}/image.png?partial=1")
        t1 = cpu_seconds(srv.proc.pid)
        second = c.get(f"/v1/jobs/{jid}/image.png?partial=1")
        t2 = cpu_seconds(srv.proc.pid)
    assert first.status_code == second.status_code == 200
    assert first.headers["x-tessera-cache"] == "miss" and second.headers["x-tessera-cache"] == "hit"
    assert first.content == second.content
    assert (t2 - t1) < 0.5 * (t1 - t0), (t1 - t0, t2 - t1)  # was a full assembly + encode per request


# ------------------------------------------------------------------ item 23: the EXR is byte-reproducible


def test_image_exr_is_byte_reproducible(server_factory):
    import hashlib

    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake"})
    digests = []
    with srv.client() as c:
        for _ in range(2):
            if digests:
                time.sleep(1.1)  # OpenImageIO's DateTime has one-second resolution: the second a second later
            jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()["id"]
            assert srv.wait_job(jid)["status"] == "done"
            digests.append(hashlib.sha256(c.get(f"/v1/jobs/{jid}/image.exr").content).hexdigest())
    assert digests[0] == digests[1]


# ------------------------------------------------------------------ item 16: memory amplification (service side)


def _grey_png(side: int) -> bytes:
    import tempfile

    import numpy as np
    import OpenImageIO as oiio

    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "g.png")
        out = oiio.ImageOutput.create(p)
        out.open(p, oiio.ImageSpec(side, side, 1, oiio.UINT8))
        out.write_image(np.full((side, side, 1), 128, np.uint8))
        out.close()
        return open(p, "rb").read()


def _rss_kib(pid: int, field: str = "VmHWM") -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field):
            return int(line.split()[1])
    raise KeyError(field)


def test_asset_costs_are_bounded_from_headers_at_submit(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        big = _grey_png(8192)
        assert len(big) < 1_000_000  # a small upload that declares 67 million texels
        aid = c.post("/v1/assets", content=big, headers={"Content-Type": "image/png"}).json()["id"]
        small = c.post("/v1/assets", content=_grey_png(1024), headers={"Content-Type": "image/png"}).json()["id"]
        before = _rss_kib(srv.proc.pid)
        scene = tiny_scene(16, 16, textures={"t": {"type": "image", "asset": aid}})
        scene["materials"]["white"]["diffuse"] = "t"
        r = c.post("/v1/jobs", json={"scene": scene})
        assert r.status_code == 422 and "max_scene_texels" in _problems(r) and "8192x8192" in _problems(r), r.text
        assert _rss_kib(srv.proc.pid) - before < 64 * 1024  # the pixels were never decoded (they take 3 GB)
        # every texture name counts: 17 names of one 1024x1024 image pass 16 M texels
        scene = tiny_scene(16, 16, textures={f"t{i}": {"type": "image", "asset": small} for i in range(17)})
        r = c.post("/v1/jobs", json={"scene": scene})
        assert r.status_code == 422 and "max_scene_texels" in _problems(r), r.text
        scene["textures"] = {f"t{i}": {"type": "image", "asset": small} for i in range(4)}
        assert c.post("/v1/jobs", json={"scene": scene}).status_code == 202
        # a one-line OBJ fan of 1.5 million triangles (10 MB), with a 1 million triangle limit
    srv.stop()
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_MAX_SCENE_TRIANGLES": "1000000"})
    with srv.client() as c:
        fan = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf " + b" ".join(b"%d" % (i % 3 + 1) for i in range(1_500_000)) + b"\n"
        mesh = c.post("/v1/assets", content=fan, headers={"Content-Type": "text/plain"}).json()["id"]
        before = _rss_kib(srv.proc.pid)
        scene = tiny_scene(16, 16)
        scene["objects"].append({"type": "mesh", "asset": mesh, "material": "red"})
        r = c.post("/v1/jobs", json={"scene": scene})
        assert r.status_code == 422 and "max_scene_triangles=1000000" in _problems(r), r.text
        assert _rss_kib(srv.proc.pid) - before < 64 * 1024


def test_sweep_is_expanded_one_job_at_a_time(server_factory):
    import json

    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    scene = tiny_scene(64, 64)
    scene["objects"].append({"type": "mesh", "material": "red",
                             "vertices": [[(i % 100) * 0.01, (i // 100) * 0.01, -3.0] for i in range(12000)],
                             "triangles": [[i, i + 1, i + 2] for i in range(0, 11997, 3)]})
    size = len(json.dumps(scene))  # ~356 KB
    n = 48
    with srv.client() as c:
        before = _rss_kib(srv.proc.pid)
        r = c.post("/v1/batches", json={"scene": scene, "sweep": {"camera.fov": list(range(20, 20 + n))}},
                   timeout=300)
        assert r.status_code == 202 and len(r.json()["jobs"]) == n, r.text[:500]
        grew = (_rss_kib(srv.proc.pid) - before) * 1024
    # the stored scene texts (n x size) are the floor; holding every expanded scene cost ~7x that; a fresh
    # process's allocator keeps 3-4.5x of it resident (measured 2.8x and 4.2x on two machines)
    assert grew < 5 * n * size + 16 * 2**20, (grew / 2**20, n * size / 2**20)


def test_store_opens_read_only_on_a_full_disk(small_disk):
    # a cleanly closed store has no -wal/-shm files; SQLite must create them to open it, which a full disk
    # refused ("disk I/O error", reported as a damaged store): the reserve next to the store makes room
    from service.queue import NewJob, QueueUnavailable
    from service.queue.sqlite import SQLiteQueue

    path = small_disk / "data" / "tessera.db"
    q = SQLiteQueue(path)
    q.create_job("a", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8, tiles=[]))
    q.close()
    assert sorted(p.name for p in path.parent.iterdir()) == ["tessera.db", "tessera.db.reserve"]
    _fill(small_disk / "filler")
    q = SQLiteQueue(path)
    assert q.get_job("a").status == "done" and "disk is full" in q.writable()
    with pytest.raises(QueueUnavailable) as info:
        q.create_job("b", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8, tiles=[]))
    assert info.value.full
    q.close()
    (small_disk / "filler").unlink()
    q = SQLiteQueue(path)
    assert q.writable() is None and q.reserve.exists()  # the reserve is back once there is room
    q.close()


# ------------------------------------------------------------------ batches: workers killed, stopped or cancelled mid-batch

def _db_rows(data_dir, sql, args=()):
    import sqlite3

    db = sqlite3.connect(data_dir / "tessera.db")
    try:
        return db.execute(sql, args).fetchall()
    finally:
        db.close()


def _batch_holder(srv, jid, at_least: int = 2, timeout: float = 60):
    """Wait until some worker holds `at_least` leases of job `jid` (a batch) after a first tile was stored;
    return (its worker id, the tile indices it holds)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        done = _db_rows(srv.data_dir, "SELECT tiles_done FROM jobs WHERE id = ?", (jid,))[0][0]  # then leases:
        rows = _db_rows(srv.data_dir, "SELECT lease_owner, idx FROM tiles WHERE job_id = ? AND state = 'leased'",
                        (jid,))  # (the other order could see a batch that was stored meanwhile)
        held: dict[str, list[int]] = {}
        for owner, idx in rows:
            held.setdefault(owner, []).append(idx)
        big = [(o, sorted(ix)) for o, ix in held.items() if len(ix) >= at_least]
        if done >= 1 and big:
            return big[0]
        time.sleep(0.03)
    raise AssertionError("no worker held a batch")


def _assert_each_tile_once(srv, jid, n):
    # every tile stored exactly once: one result, one tile event, tiles_done == n
    events = _db_rows(srv.data_dir, "SELECT data FROM events WHERE job_id = ? AND kind = 'tile'", (jid,))
    import json

    assert sorted(json.loads(d)["index"] for (d,) in events) == list(range(n))
    assert [i for (i,) in _db_rows(srv.data_dir, "SELECT idx FROM results WHERE job_id = ? ORDER BY idx",
                                   (jid,))] == list(range(n))


def _batch_runs(srv, jid) -> list[int]:
    # the sizes of the batches job `jid` was stored in, in order: a batch's tiles are stored in one
    # transaction, so they are a run of tile events with one time stamp
    stamps = [t for (t,) in _db_rows(srv.data_dir, "SELECT created_at FROM events WHERE job_id = ? AND "
                                     "kind = 'tile' ORDER BY seq", (jid,))]
    runs = [1]
    for a, b in zip(stamps, stamps[1:]):
        runs[-1:] = [runs[-1] + 1] if a == b else [runs[-1], 1]
    return runs


def test_batching_is_on_by_default_and_sized_by_work(server_factory, reference_cache):
    # 1 spp, 64 samples a tile: a worker's first batch of a job with more work than a batch is 1/16 of
    # BATCH_SAMPLES (its first tile soon), later ones all of it, but never more than half the job's tiles (two
    # workers share a small job)
    from test_e2e import assert_bit_identical

    srv = server_factory(workers=1, env={"TESSERA_BATCH_SAMPLES": "1024"})
    expect = {(128, 64): [1] + [16] * 7 + [15],  # 128 tiles: a first tile, then batches of 1024 samples
              (64, 64): [1] + [16] * 3 + [15],  # 64 tiles: the same
              (32, 24): [6, 6]}  # 12 tiles, less work than one batch: two halves
    for (w, h), runs in expect.items():
        scene = tiny_scene(w, h, sampling={"mode": "uniform", "spp": 1, "seed": 5})
        with srv.client() as c:
            jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
        assert srv.wait_job(jid, timeout=120)["status"] == "done"
        assert_bit_identical(srv, jid, reference_cache(scene))
        _assert_each_tile_once(srv, jid, w * h // 64)
        assert _batch_runs(srv, jid) == runs, (w, h)


def test_sigkill_worker_mid_batch_every_tile_once(server_factory, reference_cache):
    # a worker killed while it holds a batch: the batch's tiles are re-queued (attempts counted) and rendered
    # again by the other worker; every other tile ran once, and the image is the renderer's
    from test_e2e import assert_bit_identical

    scene = tiny_scene(64, 64)  # adaptive: 4 first-pass samples a pixel, 256 per 8x8 tile, 64 tiles
    # batches of 2, then 8 tiles; a 2-tile batch is held 0.5 s, so the kill (a few ms after the lease is seen)
    # lands while it is held, even on a loaded machine
    env = {"TESSERA_TEST_TILE_DELAY": "0.25", "TESSERA_BATCH_SAMPLES": "2048"}
    srv = server_factory(workers=2, env=env)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
    owner, held = _batch_holder(srv, jid)
    victim = int(owner.split(":")[1])
    os.kill(victim, 9)
    job = srv.wait_job(jid, timeout=120)
    assert job["status"] == "done", job
    assert_bit_identical(srv, jid, reference_cache(scene))
    _assert_each_tile_once(srv, jid, 64)
    attempts = dict(_db_rows(srv.data_dir, "SELECT idx, attempts FROM tiles WHERE job_id = ?", (jid,)))
    assert {i for i, a in attempts.items() if a == 2} == set(held), (held, attempts)  # the batch, and only it
    assert all(a in (1, 2) for a in attempts.values()), attempts
    with srv.client() as c:
        assert "tessera_worker_restarts_total 1" in c.get("/metrics").text
    assert victim not in srv.worker_pids()


def test_sigterm_mid_batch_gives_the_batch_back_uncounted(server_factory, reference_cache, tmp_path):
    # a graceful stop while a batch renders (the real renderer): its tiles go back to the queue with no attempt
    # counted and no error; a restarted server renders each of them once, to the same bits
    from test_e2e import assert_bit_identical

    data = tmp_path / "sigterm-batch"
    scene = tiny_scene(64, 32, sampling={"mode": "uniform", "spp": 256, "seed": 9})
    env = {"TESSERA_BATCH_SAMPLES": "65536"}  # 64 px x 256 per 8x8 tile, 32 tiles: batches of 1, then 4 tiles
    srv = server_factory(workers=1, data_dir=data, env=env)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
    srv.wait_tiles(jid, 1, timeout=120)
    deadline = time.monotonic() + 60
    while len(_db_rows(data, "SELECT idx FROM tiles WHERE job_id = ? AND state = 'leased'", (jid,))) < 4:
        assert time.monotonic() < deadline, "the second batch was never leased"
        time.sleep(0.005)  # the second batch (4 tiles, about 4x the first) is held: it is being rendered
    assert srv.stop() == 0  # (within stop()'s 20 s, else it kills: not 0)
    rows = _db_rows(data, "SELECT idx, state, attempts, error FROM tiles WHERE job_id = ?", (jid,))
    assert sum(state == "queued" for _, state, _, _ in rows) >= 4, rows  # the batch was given back
    for idx, state, attempts, error in rows:
        assert error is None, f"tile {idx}: a graceful stop was recorded as an error: {error}"
        assert (state, attempts) in (("done", 1), ("queued", 0)), rows
    srv2 = server_factory(workers=1, data_dir=data, env=env)
    assert srv2.wait_job(jid, timeout=180)["status"] == "done"
    assert [a for (a,) in _db_rows(data, "SELECT attempts FROM tiles WHERE job_id = ?", (jid,))] == [1] * 32
    _assert_each_tile_once(srv2, jid, 32)
    assert_bit_identical(srv2, jid, reference_cache(scene))


def test_cancel_stops_a_batch_promptly(server_factory):
    # a cancelled job's batch stops at the next heartbeat, not when the batch would have finished: measured in
    # the worker's CPU time, which a loaded machine does not stretch as it does the wall clock
    from svc_helpers import cpu_seconds

    # 128 tiles of 8x8 at 256 spp: the first batch is 4 tiles (1/16 of BATCH_SAMPLES), the next 64 (half the job)
    scene = tiny_scene(128, 64, sampling={"mode": "uniform", "spp": 256, "seed": 4})
    srv = server_factory(workers=1, env={"TESSERA_BATCH_SAMPLES": "1048576", "TESSERA_HEARTBEAT_SECONDS": "0.2"})
    (worker,) = srv.worker_pids()
    with srv.client() as c:
        before = cpu_seconds(worker)
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
        srv.wait_tiles(jid, 1, timeout=120)
        at_cancel = cpu_seconds(worker)
        first_batch = at_cancel - before  # 4 tiles (and the scene's set-up): 1/16 of the next batch
        assert c.post(f"/v1/jobs/{jid}/cancel").json()["status"] == "cancelled"
        nxt = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8), "tile_size": 8}).json()["id"]
        assert srv.wait_job(nxt, timeout=60)["status"] == "done"
        spent = cpu_seconds(worker) - at_cancel  # the cancelled batch's rest, then the next job's one tile
    # stopped at a heartbeat (0.2 s): far less than half the batch it was in (8x the first one) would cost
    assert spent < 2 * first_batch, (spent, first_batch)
    assert _db_rows(srv.data_dir, "SELECT tiles_done FROM jobs WHERE id = ?", (jid,))[0][0] == 4


def test_cancel_reaches_a_running_render_at_once_not_at_the_next_heartbeat(server_factory):
    # heartbeats 20 s apart: a worker that learnt of the cancel only from its next heartbeat would render on for
    # up to 20 s; the API's ring makes it heartbeat now, and it stops at the next wavefront and leases the job
    # queued behind (the time from the cancel to that lease is bench/limits.py's figure, at the defaults)
    from svc_helpers import wait_busy

    scene = tiny_scene(128, 128, sampling={"mode": "uniform", "spp": 256, "seed": 2})  # one tile, 256 wavefronts
    srv = server_factory(workers=1, env={"TESSERA_LEASE_SECONDS": "60", "TESSERA_HEARTBEAT_SECONDS": "20"})
    (worker,) = srv.worker_pids()
    with srv.client() as c:
        big = c.post("/v1/jobs", json={"scene": scene, "tile_size": 128}).json()["id"]
        deadline = time.monotonic() + 60
        while not c.get(f"/v1/jobs/{big}/tiles", params={"state": "leased"}).json():
            assert time.monotonic() < deadline, "the tile was never leased"
            time.sleep(0.02)
        wait_busy(worker, 1.0)  # inside the render
        small = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8), "tile_size": 8}).json()["id"]
        assert c.get(f"/v1/jobs/{small}").json()["status"] == "queued"  # behind the big one
        assert c.post(f"/v1/jobs/{big}/cancel").json()["status"] == "cancelled"
        done = srv.wait_job(small, timeout=60)
        cancelled = c.get(f"/v1/jobs/{big}").json()
    assert done["status"] == "done"
    waited = done["started_at"] - cancelled["finished_at"]  # the store's clock, both
    assert 0 <= waited < 5, waited


# ------------------------------------------------------------------ a store damaged in the middle of the file


def _sse_ending(url: str) -> str:
    """The kind of a stream's last event ('final', 'error'), 'error' too for a stream refused with the store's
    error before its first event, or 'cut' when the connection broke mid-stream."""
    last = None
    try:
        with httpx.stream("GET", url, timeout=30) as s:
            if s.status_code == 503:  # the job's own row sits in a damaged page: refused, naming the store
                s.read()
                assert "job store" in s.json()["detail"], s.text
                return "error"
            assert s.status_code == 200, s.read()
            for line in s.iter_lines():
                if line.startswith("event:"):
                    last = line.split(":", 1)[1].strip()
    except httpx.RemoteProtocolError:
        return "cut"
    return last


def test_store_damaged_mid_file_is_reported_and_streams_end_with_an_error(server_factory, tmp_path):
    import random

    data = tmp_path / "damaged"
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake"}, data_dir=data)
    with srv.client() as c:
        ids = [c.post("/v1/jobs", json={"scene": tiny_scene(64, 64), "tile_size": 8}).json()["id"]
               for _ in range(12)]
    for jid in ids:
        assert srv.wait_job(jid)["status"] == "done"
    srv.stop()
    db = data / "tessera.db"
    size = db.stat().st_size
    assert size > 4 * 65536
    with open(db, "r+b") as f:  # 64 KiB of noise in the middle of the file (a bad sector, a torn copy)
        f.seek(size // 2)
        f.write(random.Random(4).randbytes(65536))
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"}, data_dir=data)
    with srv.client() as c:
        health = c.get("/healthz").json()
        assert health["status"] == "degraded", health
        assert any(p.startswith("store:") and "damaged" in p for p in health["problems"]), health
    assert "damaged" in srv.log.read_text()  # said at start-up too
    endings = {jid: _sse_ending(f"{srv.url}/v1/jobs/{jid}/events") for jid in ids}
    assert "cut" not in endings.values(), endings
    assert "error" in endings.values(), endings  # some jobs' rows sit in the damaged pages


# ------------------------------------------------------------------ text that is not Unicode, digits that are not ASCII


def _scene_text(**extra) -> str:
    import json

    return json.dumps(tiny_scene(8, 8))[:-1] + "".join(f', "{k}": {v}' for k, v in extra.items()) + "}"


LONE = r"\ud800"  # a JSON escape of half a surrogate pair: valid JSON, but no Unicode character
SURROGATE_BODIES = [
    ("/v1/jobs", '{"scene": {"materials": {"%s": {"diffuse": [1, 1, 1]}}}}' % LONE, "scene.materials"),
    ("/v1/jobs", '{"scene": %s}' % _scene_text(textures='{"%s": {"type": "checker"}}' % LONE), "scene.textures"),
    ("/v1/jobs", '{"scene": %s}' % _scene_text(textures='{"t": {"type": "image", "data": "data:,%s"}}' % LONE),
     "scene.textures.t.data"),
    ("/v1/jobs", '{"scene": %s, "name": "a%s"}' % (_scene_text(), LONE), "name"),
    ("/v1/batches", '{"scene": %s, "sweep": {"%s": [1, 2]}}' % (_scene_text(), LONE), "sweep"),
    ("/v1/batches", '{"jobs": [{"scene": {"materials": {"%s": {"diffuse": [1, 1, 1]}}}}]}' % LONE,
     "jobs[0].scene.materials"),
]


def test_lone_surrogates_are_422_naming_the_field(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        for path, body, field in SURROGATE_BODIES:
            r = c.post(path, content=body.encode(), headers={"Content-Type": "application/json"})
            assert r.status_code == 422, (path, body[:80], r.status_code, r.text[:300])
            problems = r.json()["problems"]
            assert any(p.startswith(field) and "surrogate" in p for p in problems), (field, problems)
        # the connection was kept (a 500 reset it), and a surrogate *pair* is a character like any other
        ok = c.post("/v1/jobs", content='{"scene": %s, "name": "ok"}' % _scene_text(
            materials='{"\\ud83d\\ude00": {"diffuse": [1, 1, 1]}, "white": {"diffuse": [1, 1, 1]}, '
                      '"red": {"diffuse": [1, 0, 0]}}'), headers={"Content-Type": "application/json"})
        assert ok.status_code in (202, 422) and "surrogate" not in ok.text, ok.text


def test_non_ascii_digits_in_stream_positions_are_422(server_factory):
    import socket

    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).json()["id"]
    for raw in (b"\xb2", b"\xb9", b"1\xb2", "\u0663".encode()):  # superscripts (latin-1) and an Arabic-Indic 3
        with socket.create_connection(("127.0.0.1", srv.port), timeout=30) as s:
            s.sendall(b"GET /v1/jobs/%s/events HTTP/1.1\r\nHost: 127.0.0.1\r\nLast-Event-ID: %s\r\n"
                      b"Connection: close\r\n\r\n" % (jid.encode(), raw))
            reply = b""
            while chunk := s.recv(65536):
                reply += chunk
        assert reply.startswith(b"HTTP/1.1 422"), (raw, reply[:300])
        assert b"Last-Event-ID" in reply
    for after in ("%C2%B2", "%C2%B9", "1%C2%B2", "%D9%A3"):
        with srv.client() as c:
            r = c.get(f"/v1/jobs/{jid}/events?after={after}")
            assert r.status_code == 422 and "after" in _problems(r), (after, r.text)
        with pytest.raises(InvalidStatus) as info:
            with ws_connect(srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream?after={after}"):
                pass
        assert info.value.response.status_code == 422 and b"after" in info.value.response.body, after


def test_a_stream_resumed_at_its_final_event_ends(server_factory):
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "tile_size": 8}).json()["id"]
    srv.wait_job(jid)
    from svc_helpers import sse_read

    events = sse_read(f"{srv.url}/v1/jobs/{jid}/events")
    final = events[-1]
    assert final[1] == "final"
    # an EventSource reconnects after `final` with Last-Event-ID = its id: the stream must end, not idle forever
    # (the read timeout is below the 15 s keep-alive, so a stream that idles fails here)
    for headers, params in (({"Last-Event-ID": str(final[0])}, None), ({}, {"after": final[0]}),
                            ({}, {"after": final[0] + 5})):
        with httpx.stream("GET", f"{srv.url}/v1/jobs/{jid}/events", headers=headers, params=params,
                          timeout=10) as s:
            body = s.read().decode()
        assert s.status_code == 204 and body == "", (s.status_code, body[:300])  # 204: EventSource stops
    with ws_connect(srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream?after={final[0]}",
                    open_timeout=10, close_timeout=10) as conn:
        frames = []
        try:
            while True:
                frames.append(conn.recv(timeout=10))
        except Exception as exc:  # ConnectionClosedOK when the server closes; TimeoutError if it idles
            assert type(exc).__name__ == "ConnectionClosedOK", (type(exc), frames)


# ------------------------------------------------------------------ start-up: one line and exit 2, or a service that works


def _refused(out: subprocess.CompletedProcess, *words: str) -> None:
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("tessera: error: "), out.stderr[-2000:]
    assert "serving" not in out.stderr and "Traceback" not in out.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


def test_bad_start_up_settings_are_one_line_and_exit_2(tmp_path):
    import socket

    def data(i):  # each run's own folder: they run at once
        return ["--data", str(tmp_path / f"d{i}"), "--workers", "0"]

    (tmp_path / "a-file").write_text("not a folder")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        # (arguments, environment, words the one line names), all started at once (_finished)
        cases = [(["--port", "99999", *data(0)], None, ("port", "65535")),
                 (data(1), {"TESSERA_PORT": "70000"}, ("TESSERA_PORT",)),
                 (["--port", str(port), *data(2)], None, (f"127.0.0.1:{port}", "in use")),
                 (["--port", str(free_port()), *data(3)], {"TESSERA_QUEUE_BACKEND": "bogus"},
                  ("TESSERA_QUEUE_BACKEND", "sqlite")),
                 (["--port", str(free_port()), *data(4)], {"TESSERA_QUEUE_BACKEND": "memory"}, ("memory", "sqlite")),
                 (["--port", str(free_port()), "--workers", "0", "--data", str(tmp_path / "a-file")], None,
                  ("data", str(tmp_path / "a-file"))),
                 (["--port", str(free_port()), "--workers", "0", "--data", "/proc/tessera-data"], None,
                  ("data", "/proc/tessera-data"))]
        outs = _finished([_start_serve(args, env) for args, env, _ in cases])
    for (_, _, words), out in zip(cases, outs):
        _refused(out, *words)


def test_settings_hidden_by_flags_do_not_kill_the_workers(server_factory):
    # the flags (--port, --workers) win over the environment; the workers must not read the hidden values
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake", "TESSERA_WORKERS": "-1",
                                         "TESSERA_PORT": "abc"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()["id"]
        assert srv.wait_job(jid, timeout=60)["status"] == "done"
        assert c.get("/metrics").text.count("tessera_worker_restarts_total 0") == 1
    assert "validation error" not in srv.log.read_text()


# ------------------------------------------------------------------ data: URIs leave nothing behind; a full disk is a 507


def _data_uri_png(side: int, seed: int = 0) -> str:
    import base64

    import numpy as np
    import OpenImageIO as oiio
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "n.png")
        out = oiio.ImageOutput.create(p)
        out.open(p, oiio.ImageSpec(side, side, 3, oiio.UINT8))
        out.write_image(np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8))
        out.close()
        return "data:image/png;base64," + base64.b64encode(open(p, "rb").read()).decode()


def _textured(uri: str, **image) -> dict:
    scene = tiny_scene(16, 16, textures={"t": {"type": "image", "data": uri}})
    scene["materials"]["white"]["diffuse"] = "t"
    scene["image"].update(image)
    return scene


def _cache_files(data) -> list[str]:
    cache = data / "cache"
    return sorted(p.name for p in cache.rglob("*") if p.is_file()) if cache.is_dir() else []


def test_data_uris_are_checked_first_and_collected(server_factory, tmp_path):
    data = tmp_path / "d"
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_MAX_BODY_BYTES": "4000000",
                                         "TESSERA_MAX_SCENE_TEXELS": "250000"}, data_dir=data)
    big = _data_uri_png(600, seed=1)  # ~1 MB of noise, 360,000 texels: over the texel limit
    assert len(big) > 1_000_000
    with srv.client() as c:
        for i in range(5):  # refused by the scene's own limits, and by the texture's header
            r = c.post("/v1/jobs", json={"scene": _textured(big, width=100000)})
            assert r.status_code == 422, r.text[:300]
            r = c.post("/v1/jobs", json={"scene": _textured(big)})
            assert r.status_code == 422 and "max_scene_texels" in r.text, r.text[:300]
        assert _cache_files(data) == []  # refused jobs left nothing (10 x 1 MB before)
        small = _data_uri_png(8, seed=2)
        live = c.post("/v1/jobs", json={"scene": _textured(small)})
        assert live.status_code == 202, live.text
    assert _cache_files(data) == []  # the API does not keep its copy: a worker decodes the URI itself
    srv.stop()
    # a worker's decoded files: those of live jobs stay, the others are collected when the service starts
    import hashlib
    from renderer.assets import decode_data_uri

    cache = data / "cache"
    cache.mkdir(exist_ok=True)
    kept = hashlib.sha256(decode_data_uri(small)).hexdigest()
    gone = hashlib.sha256(decode_data_uri(big)).hexdigest()
    old = time.time() - 3600  # decoded an hour ago (a file a worker wrote moments ago is left alone)
    for name in (kept, gone, gone + ".obj"):
        (cache / name).write_bytes(b"decoded")
        os.utime(cache / name, (old, old))
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"}, data_dir=data)
    with srv.client() as c:
        assert c.get("/healthz").status_code == 200
    deadline = time.monotonic() + 30
    while _cache_files(data) != [kept] and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _cache_files(data) == [kept]


def test_disk_full_is_507_for_assets_and_data_uris(small_disk, server_factory):
    data = small_disk / "data"
    # a first batch of one tile, then batches of four, held 0.5 s a tile: the job's first tile is soon stored, and
    # its next batch is leased when the power is cut (a first batch of half the job took 16 s)
    env = {"TESSERA_RENDERER": "fake", "TESSERA_TEST_TILE_DELAY": "0.5", "TESSERA_BATCH_SAMPLES": "1024"}
    srv = server_factory(workers=1, env=env, data_dir=data)
    uri = _data_uri_png(64, seed=3)
    with srv.client() as c:
        running = c.post("/v1/jobs", json={"scene": tiny_scene(64, 64), "tile_size": 8}).json()["id"]
        srv.wait_tiles(running, 1)
        _fill(small_disk / "filler")
        r = c.post("/v1/assets", content=b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n" * 20000)
        assert r.status_code == 507 and "full" in r.json()["detail"] and r.headers["retry-after"], r.text
        r = c.post("/v1/jobs", json={"scene": _textured(uri)})
        assert r.status_code == 507 and "full" in r.json()["detail"], r.text
        assert c.get("/healthz").json()["status"] == "degraded"
    srv.kill_all()  # a power cut: the dead worker's leases stay in the store, to be reclaimed on restart
    srv = server_factory(workers=1, env=env, data_dir=data)  # restart on the full disk
    with srv.client() as c:
        assert c.get("/healthz").json()["status"] == "degraded"
        time.sleep(3)  # the supervisor's loop runs ten times a second: it must not log a traceback each time
    log = srv.log.read_text()
    assert "Traceback" not in log, log[-3000:]


# ------------------------------------------------------------------ tokens in URLs, odd Host headers, strict numbers, retries


def test_query_token_only_for_streams_and_images(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_API_TOKEN": "s3cret"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}, headers={"Authorization": "Bearer s3cret"}).json()["id"]
        for url in ("/v1/jobs", f"/v1/jobs/{jid}", f"/v1/jobs/{jid}/scene", f"/v1/jobs/{jid}/tiles", "/metrics"):
            assert c.get(url, params={"token": "s3cret"}).status_code == 401, url  # URLs end up in logs
        for url in (f"/v1/jobs/{jid}/image.png", f"/v1/jobs/{jid}/heatmap.png"):  # <img> cannot send headers
            assert c.get(url, params={"token": "s3cret", "partial": 1}).status_code == 200, url


def test_malformed_or_repeated_host_headers_are_refused(server_factory):
    import socket

    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        for host in ("127.0.0.1:1@evil.example", "127.0.0.1:80:80", "127.0.0.1:abc", "evil.example#127.0.0.1"):
            r = c.get("/v1/jobs", headers={"Host": host})
            assert r.status_code == 400 and "Host" in r.json()["detail"], (host, r.text)
        assert c.get("/v1/jobs", headers={"Host": "[::1]:8000"}).status_code == 200
    with socket.create_connection(("127.0.0.1", srv.port), timeout=30) as s:
        s.sendall(b"GET /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n")
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 400"), reply[:300]  # h11 refuses it; the middleware too, behind httptools


def test_job_options_are_strict_integers(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        for body, field in (({"priority": 1.0}, "priority"), ({"priority": "1"}, "priority"),
                            ({"tile_size": 16.0}, "tile_size"), ({"priority": True}, "priority")):
            r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8), **body})
            assert r.status_code == 422 and field in _problems(r), (body, r.text)
            r = c.post("/v1/batches", json={"scene": tiny_scene(8, 8), **body})
            assert r.status_code == 422 and field in _problems(r), (body, r.text)


def test_idempotency_key_makes_a_retried_post_create_one_batch(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    body = {"scene": tiny_scene(8, 8), "sweep": {"camera.fov": [30, 40]}}
    with srv.client() as c:
        first = c.post("/v1/batches", json=body, headers={"Idempotency-Key": "retry-1"})
        again = c.post("/v1/batches", json=body, headers={"Idempotency-Key": "retry-1"})
        assert first.status_code == 202 and again.status_code == 202, (first.text, again.text)
        assert again.json()["id"] == first.json()["id"] and again.headers["location"] == first.headers["location"]
        other = c.post("/v1/batches", json=dict(body, name="other"), headers={"Idempotency-Key": "retry-1"})
        assert other.status_code == 422 and "Idempotency-Key" in _problems(other), other.text
        fresh = c.post("/v1/batches", json=body, headers={"Idempotency-Key": "retry-2"})
        assert fresh.json()["id"] != first.json()["id"]
        job = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}, headers={"Idempotency-Key": "job-1"})
        assert c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)},
                      headers={"Idempotency-Key": "job-1"}).json()["id"] == job.json()["id"]
        assert c.get("/v1/jobs").json()["total"] == 5  # 2 + 2 sweep jobs and 1 job: no duplicates
    srv.stop()
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"}, data_dir=srv.data_dir)  # kept over a restart
    with srv.client() as c:
        assert c.post("/v1/batches", json=body, headers={"Idempotency-Key": "retry-1"}).json()["id"] == first.json()["id"]


def test_repeated_host_headers_are_refused_by_the_middleware_too(tmp_path):
    # h11 refuses two Host headers itself; other HTTP servers (httptools) pass them on to the application
    import asyncio

    from service.security import HostAndOrigin
    from service.settings import Settings

    sent = []

    async def app(scope, receive, send):
        sent.append("served")

    async def send(message):
        sent.append(message)

    async def receive():
        return {"type": "http.request"}

    guard = HostAndOrigin(app, Settings(data_dir=tmp_path))
    asyncio.run(guard({"type": "http", "method": "GET", "headers": [(b"host", b"evil"), (b"host", b"127.0.0.1")]},
                      receive, send))
    assert sent[0]["status"] == 400 and b"more than one Host" in sent[1]["body"], sent


def test_unknown_keys_get_a_suggestion_and_a_bare_scene_a_hint(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8), "priorty": 1})
        assert r.status_code == 422 and "priorty: unknown key (did you mean 'priority'?)" in _problems(r), r.text
        r = c.post("/v1/batches", json={"jobs": [{"scene": tiny_scene(8, 8), "tile_szie": 16}]})
        assert "jobs[0].tile_szie: unknown key (did you mean 'tile_size'?)" in _problems(r), r.text
        scene = tiny_scene(8, 8)
        scene["camrea"] = scene.pop("camera")
        r = c.post("/v1/jobs", json={"scene": scene})
        assert "scene.camrea: unknown key" in _problems(r) and "did you mean 'camera'" in _problems(r), r.text
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).json()["id"]
        again = c.get(f"/v1/jobs/{jid}/scene").json()
        r = c.post("/v1/jobs", json=again)  # the scene itself re-posted as the body
        assert r.status_code == 422 and len(r.json()["problems"]) == 1, r.text
        assert '{"scene": ' in _problems(r), r.text
        assert c.post("/v1/jobs", json={"scene": again}).status_code == 202


def test_leases_and_their_bookkeeping_do_not_read_a_long_lived_stores_finished_tiles(tmp_path):
    # A store that has served thousands of jobs keeps their tiles; a lease, a heartbeat and the supervisor's
    # look at who holds leases (each second) must not read them all: counted in SQLite's own VM steps
    # (a progress handler), which do not depend on the machine's speed, on an empty store and on one with
    # 4,000 finished jobs of 64 tiles.
    import sqlite3

    from service.queue.base import NewJob
    from service.queue.sqlite import SQLiteQueue

    tiles = [{"index": i, "x0": 0, "y0": 0, "x1": 8, "y1": 8} for i in range(64)]

    def steps(history: int) -> list[int]:
        path = tmp_path / f"q{history}.db"
        q = SQLiteQueue(path)
        q.create_job("live", NewJob("{}", None, 0, 64, 64, 8, tiles))
        with sqlite3.connect(path) as db:  # the finished jobs' tiles, as many jobs would leave them
            db.executemany("INSERT INTO tiles (job_id, idx, x0, y0, x1, y1, state, priority, job_seq) "
                           "VALUES (?, ?, 0, 0, 8, 8, 'done', 0, ?)",
                           [(f"old{j}", i, -j) for j in range(history) for i in range(64)])
        count = [0]

        def tick():
            count[0] += 1
            return 0

        q._db().set_progress_handler(tick, 100)
        out = []
        for call in (lambda: q.lease("w", 30), lambda: q.lease_owners(), lambda: q.queued_tiles()):
            count[0] = 0
            call()
            out.append(count[0])
        return out

    empty, long_lived = steps(0), steps(4000)
    assert all(b <= 2 * a + 20 for a, b in zip(empty, long_lived)), (empty, long_lived)
