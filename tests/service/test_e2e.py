"""Real `tessera serve` processes: round trip with both streams, faults, cancel, poison tiles."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time

import numpy as np
from websockets.sync.client import connect as ws_connect

from renderer.imageio import to_srgb8
from service.events import parse_ws_frame

from svc_helpers import sse_read, tiny_scene
from imgutil import decode8, decode_exr


def assert_bit_identical(srv, job_id, ref):
    with srv.client() as c:
        exr = c.get(f"/v1/jobs/{job_id}/image.exr")
        assert exr.status_code == 200, exr.text
        px, names = decode_exr(exr.content)
        assert names == ["R", "G", "B", "samples"]
        assert np.array_equal(px[..., :3], ref.rgb), "EXR radiance differs from renderer.render"
        assert np.array_equal(px[..., 3].astype(np.int32), ref.samples)
        png = c.get(f"/v1/jobs/{job_id}/image.png")
        assert png.headers["content-type"] == "image/png"
        assert np.array_equal(decode8(png.content, ".png"), to_srgb8(ref.rgb))
        ppm = c.get(f"/v1/jobs/{job_id}/image.ppm")
        assert ppm.content[:2] == b"P6"
        assert np.array_equal(decode8(ppm.content, ".ppm"), to_srgb8(ref.rgb))
        heat = c.get(f"/v1/jobs/{job_id}/heatmap.png")
        assert heat.status_code == 200
        # ?style=gray is the classic grey supersampling image: rays * 255 / (the most rays a pixel may take: 4^k or spp)
        g = decode8(c.get(f"/v1/jobs/{job_id}/heatmap.png?style=gray").content, ".png")[..., 0]
        caps = [m for m in (1, 2, 4, 8, 16, 32, 64, 256, 1024) if m >= ref.samples.max()]
        assert any(np.array_equal(g, np.clip(np.round(ref.samples * (255.0 / m)), 0, 255).astype(np.uint8))
                   for m in caps)
        hexr = c.get(f"/v1/jobs/{job_id}/heatmap.exr")
        hpx, _ = decode_exr(hexr.content)
        assert np.array_equal(hpx[..., 0].astype(np.int32), ref.samples)


def test_round_trip_streams_bit_identical(server_factory, reference_cache):
    srv = server_factory(workers=2, env={"TESSERA_TEST_TILE_DELAY": "0.05"})
    scene = tiny_scene()
    ref = reference_cache(scene)
    with srv.client() as c:
        r = c.post("/v1/jobs", json={"scene": scene, "name": "round trip", "tile_size": 16})
        assert r.status_code == 202, r.text
        job = r.json()
        assert job["status"] == "queued" and job["links"]["events"].endswith("/events")
        assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    jid = job["id"]
    ws_frames = []

    def follow_ws():
        with ws_connect(srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream", max_size=None) as ws:
            while True:
                h, sec = parse_ws_frame(ws.recv(timeout=60))
                ws_frames.append((h, sec))
                if h["kind"] == "final":
                    return

    t = threading.Thread(target=follow_ws)
    t.start()
    events = sse_read(srv.url + f"/v1/jobs/{jid}/events")
    t.join(60)
    tiles = [e for e in events if e[1] == "tile"]
    assert sorted(d["index"] for _, _, d in tiles) == list(range(6))
    assert events[-1][1] == "final" and events[-1][2]["status"] == "done"
    assert any(k == "progress" for _, k, _ in events)
    ids = [i for i, _, _ in events if i is not None]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    expected8 = to_srgb8(ref.rgb)
    for _, _, d in tiles:
        import base64

        rgba = np.frombuffer(base64.b64decode(d["rgba"]), np.uint8).reshape(d["height"], d["width"], 4)
        assert np.array_equal(rgba[..., :3], expected8[d["y0"]:d["y1"], d["x0"]:d["x1"]])
        s = np.frombuffer(base64.b64decode(d["samples_i32"]), "<i4").reshape(d["height"], d["width"])
        assert np.array_equal(s, ref.samples[d["y0"]:d["y1"], d["x0"]:d["x1"]])
    # the WebSocket saw the same tiles, as binary sections
    wtiles = [(h, s) for h, s in ws_frames if h["kind"] == "tile"]
    assert sorted(h["index"] for h, _ in wtiles) == list(range(6))
    for h, s in wtiles:
        rgba = np.frombuffer(s["rgba8"], np.uint8).reshape(h["height"], h["width"], 4)
        assert np.array_equal(rgba[..., :3], expected8[h["y0"]:h["y1"], h["x0"]:h["x1"]])
        assert (rgba[..., 3] == 255).all()
        cnt = np.frombuffer(s["samples_i32"], "<i4").reshape(h["height"], h["width"])
        assert np.array_equal(cnt, ref.samples[h["y0"]:h["y1"], h["x0"]:h["x1"]])
    assert ws_frames[-1][0]["kind"] == "final"
    # resume: Last-Event-ID (SSE) and ?after= (WebSocket) continue right after that event
    k = tiles[2][0]
    resumed = sse_read(srv.url + f"/v1/jobs/{jid}/events", last_id=k)
    assert [i for i, _, _ in resumed if i is not None] == [i for i in ids if i > k]
    with ws_connect(srv.url.replace("http", "ws") + f"/v1/jobs/{jid}/stream?after={k}", max_size=None) as ws:
        seqs = []
        while True:
            h, _ = parse_ws_frame(ws.recv(timeout=30))
            if h["seq"] is not None:
                seqs.append(h["seq"])
            if h["kind"] == "final":
                break
    assert seqs == [i for i in ids if i > k]
    assert_bit_identical(srv, jid, ref)
    with srv.client() as c:
        done = c.get(f"/v1/jobs/{jid}").json()
        assert done["status"] == "done" and done["progress"]["tiles_done"] == 6 and done["progress"]["rays"] > 0
        assert done["progress"]["samples"] == int(ref.samples.sum())
        heat = decode8(c.get(f"/v1/jobs/{jid}/heatmap.png").content, ".png")
        assert heat.shape == (32, 48, 3)
        metrics = c.get("/metrics").text
        assert 'tessera_jobs{status="done"} 1' in metrics and "tessera_workers 2" in metrics
        assert (srv.data_dir / "jobs" / jid / "image.png").is_file()  # assembled once and kept
        assert c.delete(f"/v1/jobs/{jid}").status_code == 204
        assert c.get(f"/v1/jobs/{jid}").status_code == 404
        assert not (srv.data_dir / "jobs" / jid).exists()


def test_sigkill_worker_mid_job(server_factory, reference_cache):
    srv = server_factory(workers=2, env={"TESSERA_TEST_TILE_DELAY": "0.3"})
    scene = tiny_scene()
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    srv.wait_tiles(jid, 1)
    victim = srv.worker_pids()[0]
    os.kill(victim, signal.SIGKILL)
    job = srv.wait_job(jid)
    assert job["status"] == "done", job
    assert_bit_identical(srv, jid, reference_cache(scene))
    # the other worker may finish the job before the supervisor has noticed the death: wait for the restart
    deadline = time.monotonic() + 60
    with srv.client() as c:
        while "tessera_worker_restarts_total 1" not in (text := c.get("/metrics").text):
            assert time.monotonic() < deadline, text
            time.sleep(0.05)
    assert victim not in srv.worker_pids()


def test_sigkill_server_and_resume(server_factory, reference_cache, tmp_path):
    data = tmp_path / "resume"
    env = {"TESSERA_TEST_TILE_DELAY": "0.25"}
    srv = server_factory(workers=1, env=env, data_dir=data)
    scene = tiny_scene()
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    srv.wait_tiles(jid, 2)
    srv.kill_all()
    db = sqlite3.connect(data / "tessera.db")
    before = dict(db.execute("SELECT idx, attempts FROM tiles WHERE job_id = ? AND state = 'done'", (jid,)).fetchall())
    db.close()
    assert 2 <= len(before) < 6
    srv2 = server_factory(workers=1, env=env, data_dir=data)
    job = srv2.wait_job(jid)
    assert job["status"] == "done", job
    assert_bit_identical(srv2, jid, reference_cache(scene))
    db = sqlite3.connect(data / "tessera.db")
    after = dict(db.execute("SELECT idx, attempts FROM tiles WHERE job_id = ?", (jid,)).fetchall())
    tile_events = [r[0] for r in db.execute("SELECT data FROM events WHERE job_id = ? AND kind = 'tile'", (jid,))]
    db.close()
    for idx, attempts in before.items():
        assert after[idx] == attempts, f"finished tile {idx} was rendered again"
    assert len(tile_events) == 6  # every tile exactly once in the log: nothing lost, nothing duplicated


def test_crashing_scene_is_a_poison_tile(server_factory):
    srv = server_factory(workers=1, env={"TESSERA_TEST_CRASH_ON_SCENE_NAME": "crashme"})
    with srv.client() as c:
        bad = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "name": "crashme", "priority": 5}).json()["id"]
        good = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "name": "fine"}).json()["id"]
    job = srv.wait_job(bad, timeout=60)
    assert job["status"] == "failed"
    assert "poison tile 0" in job["error"] and "3 attempts" in job["error"] and "exited with code 99" in job["error"]
    assert srv.wait_job(good)["status"] == "done"  # the pool survived
    with srv.client() as c:
        assert "tessera_worker_restarts_total 3" in c.get("/metrics").text


def test_cancel_running_job_stops_tiles(server_factory):
    # 48 tiles held 0.3 s each by 2 workers in batches of at most 4 (a batch's tiles land together when it
    # ends): the first lands after 1.2 s, and at least four more rounds of batches, 3.6 s, are left when the
    # cancel is sent, so the job cannot end before it lands
    srv = server_factory(workers=2, env={"TESSERA_TEST_TILE_DELAY": "0.3", "TESSERA_BATCH_TILES": "4"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(64, 48), "tile_size": 8}).json()["id"]
        srv.wait_tiles(jid, 1)
        r = c.post(f"/v1/jobs/{jid}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        n = r.json()["progress"]["tiles_done"]
        # both workers are done with the cancelled job (whatever they were rendering of it has been stored or
        # refused) once each has leased a tile of a job queued after the cancel
        after = c.post("/v1/jobs", json={"scene": tiny_scene(64, 16), "tile_size": 8}).json()["id"]
        owners: set[str] = set()
        deadline = time.monotonic() + 60
        while len(owners) < 2:  # each lease is held 0.3 s at least: polled every 20 ms, none is missed
            assert time.monotonic() < deadline, f"workers that leased tiles of the next job: {owners}"
            db = sqlite3.connect(srv.data_dir / "tessera.db")
            owners |= {o for (o,) in db.execute("SELECT lease_owner FROM tiles WHERE job_id = ? AND state = 'leased'",
                                                 (after,))}
            db.close()
            time.sleep(0.02)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "cancelled" and job["progress"]["tiles_done"] == n < 48
        assert c.get(f"/v1/jobs/{jid}/image.png").status_code == 409
        assert c.get(f"/v1/jobs/{jid}/image.png?partial=1").status_code == 200
    db = sqlite3.connect(srv.data_dir / "tessera.db")
    kinds = [k for (k,) in db.execute("SELECT kind FROM events WHERE job_id = ? ORDER BY seq", (jid,))]
    db.close()
    assert kinds[-1] == "final" and kinds.count("final") == 1


def test_sigterm_releases_leases(server_factory):
    # tiles held 600 s: stop() (which gives the server 20 s before it kills) returns 0 only if the workers
    # gave their tiles up at once
    srv = server_factory(workers=2, env={"TESSERA_TEST_TILE_DELAY": "600"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(32, 16), "tile_size": 16}).json()["id"]
    deadline = time.monotonic() + 60
    while len(_leased(srv.data_dir, jid)) < 2:  # both tiles, one per worker
        assert time.monotonic() < deadline, "the workers did not lease both tiles"
        time.sleep(0.02)
    assert srv.stop() == 0
    db = sqlite3.connect(srv.data_dir / "tessera.db")
    states = db.execute("SELECT state, attempts, lease_id FROM tiles WHERE job_id = ?", (jid,)).fetchall()
    db.close()
    assert all(s == "queued" and a == 0 and lease is None for s, a, lease in states), states


def _leased(data_dir, job_id: str) -> list[int]:
    db = sqlite3.connect(data_dir / "tessera.db")
    try:
        return [i for (i,) in db.execute("SELECT idx FROM tiles WHERE job_id = ? AND state = 'leased'", (job_id,))]
    finally:
        db.close()


def test_sigterm_mid_real_tile_is_no_failed_attempt(server_factory, reference_cache, tmp_path):
    # The real renderer, not the test delay: SIGTERM while a tile renders makes the renderer raise
    # RenderAborted; the worker must give the tile back uncounted (three rolling restarts poisoned it before).
    data = tmp_path / "sigterm"
    scene = tiny_scene(32, 32, sampling={"mode": "uniform", "spp": 1024, "seed": 7})
    one = {"TESSERA_BATCH_TILES": "1"}  # one tile at a time, so the stop lands between tiles of the job
    srv = server_factory(workers=1, data_dir=data, env=one)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    srv.wait_tiles(jid, 1, timeout=120)
    # stop as soon as the next tile is leased: it is then being rendered (each tile is 16 wavefronts, a few
    # hundred ms at least), whatever this machine's speed
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        db = sqlite3.connect(data / "tessera.db")
        leased = db.execute("SELECT count(*) FROM tiles WHERE job_id = ? AND state = 'leased'", (jid,)).fetchone()[0]
        db.close()
        if leased:
            break
        time.sleep(0.005)
    assert leased, "no second tile was leased"
    assert srv.stop() == 0
    db = sqlite3.connect(data / "tessera.db")
    rows = db.execute("SELECT idx, state, attempts, error FROM tiles WHERE job_id = ?", (jid,)).fetchall()
    db.close()
    assert any(state == "queued" for _, state, _, _ in rows)
    for idx, state, attempts, error in rows:
        assert error is None, f"tile {idx}: a graceful stop was recorded as an error: {error}"
        assert attempts == (1 if state == "done" else 0), rows
    srv2 = server_factory(workers=1, data_dir=data, env=one)
    assert srv2.wait_job(jid, timeout=180)["status"] == "done"
    db = sqlite3.connect(data / "tessera.db")
    attempts = [a for (a,) in db.execute("SELECT attempts FROM tiles WHERE job_id = ?", (jid,))]
    db.close()
    assert attempts == [1, 1, 1, 1]
    assert_bit_identical(srv2, jid, reference_cache(scene))


def test_a_worker_traces_several_tiles_of_a_job_as_one_wavefront(server_factory, reference_cache):
    # batches of tiles give the same bits as tiles one by one, and every tile is stored once
    scene = tiny_scene(128, 96, sampling={"mode": "uniform", "spp": 2, "seed": 3})  # 48 tiles: batches of 6
    srv = server_factory(workers=1, env={"TESSERA_BATCH_TILES": "6"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    assert srv.wait_job(jid, timeout=120)["status"] == "done"
    assert_bit_identical(srv, jid, reference_cache(scene))
    db = sqlite3.connect(srv.data_dir / "tessera.db")
    attempts = [a for (a,) in db.execute("SELECT attempts FROM tiles WHERE job_id = ?", (jid,))]
    payloads = [json.loads(p) for (p,) in db.execute(
        "SELECT data FROM events WHERE job_id = ? AND kind = 'tile' ORDER BY seq", (jid,))]
    db.close()
    assert attempts == [1] * 48 and len(payloads) == 48
    # tiles rendered together share their batch's time per tile: at most 48 / 6 batches, plus stragglers
    assert len({p["render_seconds"] for p in payloads}) <= 10, payloads


def test_job_rays_are_the_renderers_ray_count(server_factory):
    # progress.rays counted pixels, wavefronts, texture lookups and splits, and volume shadow rays twice
    from renderer.stats import RAY_KINDS, ray_count
    from service import tileblob

    srv = server_factory(workers=1)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(32, 16), "tile_size": 16}).json()["id"]
    job = srv.wait_job(jid, timeout=120)
    assert job["status"] == "done"
    db = sqlite3.connect(srv.data_dir / "tessera.db")
    blobs = [bytes(b) for (b,) in db.execute("SELECT data FROM results WHERE job_id = ?", (jid,))]
    db.close()
    stats = [tileblob.unpack(b).stats for b in blobs]
    assert any(set(s) - set(RAY_KINDS) for s in stats)  # the tiles do carry counters that are not rays
    assert job["progress"]["rays"] == sum(ray_count(s) for s in stats) > 0
