"""Progressive jobs by passes (service/queue/base.py, service/worker.py): the whole frame first, then refinement,
a time limit, continuing a done job; always the one-shot render's bits."""

from __future__ import annotations

import copy
import hashlib

import numpy as np
import pytest
from fastapi.testclient import TestClient

from renderer.assets import AssetResolver
from renderer.render import render
from renderer.scene import parse_scene
from service import results
from service.app import create_app
from service.settings import Settings
from service.worker import Worker
from svc_helpers import tiny_scene


def _progressive(target=0.02, max_spp=16, w=64, h=48) -> dict:
    return tiny_scene(w, h, sampling={"mode": "progressive", "target_error": target, "max_spp": max_spp, "seed": 3})


def _one_shot(scene: dict):
    return render(parse_scene(scene), AssetResolver())


def _service(tmp_path, backend="sqlite", **settings):
    s = Settings(data_dir=tmp_path, queue_backend=backend, allowed_hosts="testserver", **settings)
    app = create_app(s)
    return s, app


def _render_all(s, app, workers=1):
    # render every leased batch with `workers` in-process workers taking turns
    ws = [Worker(s, queue=app.state.queue) for _ in range(workers)]
    while sum(w.step() for w in ws):
        pass


def _film(app, job_id):
    q = app.state.queue
    return results.assemble(q, q.get_job(job_id))[0]


def _same(film, ref) -> bool:
    return (np.array_equal(film.rgb, ref.rgb) and np.array_equal(film.samples, ref.samples)
            and np.array_equal(film.error, ref.error))


@pytest.mark.parametrize("backend, tile, batch, workers", [("memory", 16, 16384, 1), ("sqlite", 8, 512, 2),
                                                           ("sqlite", 24, 4096, 1)])
def test_passes_cover_the_frame_then_refine_and_end_with_the_one_shot_image(tmp_path, backend, tile, batch, workers):
    scene = _progressive(target=0.004, max_spp=64)  # (refinement past what pass 1 folds in after its top-up)
    s, app = _service(tmp_path, backend, batch_samples=batch)
    with TestClient(app) as c:
        r = c.post("/v1/jobs", json={"scene": scene, "tile_size": tile})
        assert r.status_code == 202 and r.json()["meta"]["passes"], r.text
        jid = r.json()["id"]
        _render_all(s, app, workers)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "done" and job["progress"]["passes"] >= 3
        err = job["progress"]["error"]
        assert 0 < err["mean"] <= err["p95"] and 0.5 < err["at_target"] <= 1
        tiles = [e.data for e in app.state.queue.events(jid, 0, 10000) if e.kind == "tile"]
        n = job["progress"]["tiles_total"]
        assert [t["pass"] for t in tiles[:n]] == [0] * n  # pass 0 of every tile before any refinement
        # a tile that wants its top-up says what it takes (the ETA predicts from it); one done says nothing
        assert all((t.get("next_samples", 0) > 0) == t["more"] for t in tiles[:n]) and any(t["more"] for t in tiles[:n])
        assert {t["pass"] for t in tiles} >= {0, 1, 2}
        assert job["progress"]["samples"] == int(_film(app, jid).samples.sum())  # each sample counted once
    assert _same(_film(app, jid), _one_shot(scene))


def test_refinement_passes_are_batched_by_the_samples_they_take(tmp_path):
    # pass 0 samples every pixel once; later passes sample a share of each tile: a worker that has measured a
    # refinement pass leases as many tiles as that work fills a batch with (up to half the job), so a late pass
    # is a few stores and wavefronts, not one per few tiles; the image stays the one-shot render's
    scene = _progressive(target=0.001, max_spp=256, w=128, h=128)  # (refining past pass 1's rounds)
    scene["sampling"]["min_spp"] = 2  # pass 0 is still one sample a pixel: batched as such
    s, app = _service(tmp_path, "memory", batch_samples=1024)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8}).json()["id"]
        w = Worker(s, queue=app.state.queue)
        seen = []
        inner = w.process_batch
        w.process_batch = lambda leases: (seen.append(sorted({x.pass_no for x in leases}) + [len(leases)]), inner(leases))
        while w.step():
            pass
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "done"
    first = [b[-1] for b in seen if b[:-1] == [0]]
    assert first[1:4] == [16, 16, 16]  # 1024 samples = 16 tiles of 64 pixels at one sample each
    late = [b[-1] for b in seen if min(b[:-1]) >= 2]
    assert late and max(late) > 16 and max(late) <= 128 // 2, seen
    assert _same(_film(app, jid), _one_shot(scene))


def test_a_time_limit_ends_the_job_with_a_full_image_and_continue_reaches_the_tighter_render(tmp_path, monkeypatch):
    scene = _progressive(target=0.01, max_spp=32)
    s, app = _service(tmp_path)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16, "time_limit": 1e-6}).json()["id"]
        _render_all(s, app)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "done" and job["progress"]["tiles_done"] == job["progress"]["tiles_total"]
        assert job["progress"]["passes"] <= 2  # it stopped at the end of the pass in progress
        png = c.get(f"/v1/jobs/{jid}/image.png")
        assert png.status_code == 200 and _film(app, jid).done.all()  # a full image
        stopped = job["progress"]["error"]
        # continue without a limit (and a tighter target): the image a new job with the tighter target renders
        tighter = copy.deepcopy(scene)
        tighter["sampling"]["target_error"] = 0.005
        r = c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.005})
        assert r.status_code == 202 and r.json()["revision"] == 1 and r.json()["status"] == "running", r.text
        assert not (app.state.settings.results_dir / jid / "image.png").exists()  # the stale image is gone
        _render_all(s, app)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "done" and job["progress"]["error"]["mean"] < stopped["mean"]
        continued = c.get(f"/v1/jobs/{jid}/image.exr").content
        fresh = c.post("/v1/jobs", json={"scene": tighter, "tile_size": 16}).json()["id"]
        _render_all(s, app)
        assert hashlib.sha256(c.get(f"/v1/jobs/{fresh}/image.exr").content).hexdigest() == \
            hashlib.sha256(continued).hexdigest()
    assert _same(_film(app, jid), _one_shot(tighter))


def test_once_a_jobs_time_is_up_its_passes_in_flight_take_no_more_rounds(tmp_path, monkeypatch):
    # a worker stops folding rounds into a pass once the job's time limit has run out, so the pass in flight ends
    # after its round instead of running on: here the worker's clock is past the limit while the queue's is not
    # (the queue would stop the refinement), so the job refines to its target by more, shorter passes and still
    # ends with the one-shot image
    import service.worker as worker_mod

    scene = _progressive(target=0.01, max_spp=16, w=48, h=32)
    passes = {}
    for limit in (None, 3600.0):
        s, app = _service(tmp_path / str(limit))
        if limit:
            monkeypatch.setattr(worker_mod, "now", lambda: 1e12)
        with TestClient(app) as c:
            extra = {"time_limit": limit} if limit else {}
            jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 48, **extra}).json()["id"]
            _render_all(s, app)
            job = c.get(f"/v1/jobs/{jid}").json()
            assert job["status"] == "done"
            passes[limit] = job["progress"]["passes"]
            assert _same(_film(app, jid), _one_shot(scene))
    assert passes[3600.0] > passes[None]


@pytest.mark.parametrize("backend", ["memory", "sqlite"])
def test_a_pass_in_flight_gives_tiles_to_an_idle_peer_and_the_job_ends_with_the_one_shot_image(tmp_path, backend,
                                                                                              monkeypatch):
    # a worker whose peer is idle (here: at every round) stores part of its refinement pass's tiles after a round,
    # their next pass queued for the peer, and goes on with the rest; the stored tiles count each sample once and
    # the job ends with the one-shot render's bits
    import renderer.progressive as progressive

    monkeypatch.setattr(progressive, "SPLIT_LEAST_SECONDS", 0.0)  # a tiny scene's parts are worth giving here,
    monkeypatch.setattr(progressive, "SPLIT_CHUNK", 256)  # and its top-ups and rounds take several chunks
    monkeypatch.setattr(progressive, "SPLIT_SECONDS", 0.0)
    scene = _progressive(target=0.01, max_spp=32, w=96, h=64)
    s, app = _service(tmp_path, backend)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
        busy, peer = Worker(s, queue=app.state.queue), Worker(s, queue=app.state.queue)
        busy._peer_idle = lambda: True
        given, inner = [], busy._hand_off
        busy._hand_off = lambda leases, *a: (given.append(len(leases)), inner(leases, *a))
        stores, complete = [], app.state.queue.complete_many
        app.state.queue.complete_many = lambda items: (stores.append(len(items)), complete(items))[1]
        while busy.step() + peer.step():
            pass
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "done" and given and min(given) >= 1, given
        assert job["progress"]["samples"] == int(_film(app, jid).samples.sum())
        tiles = [e.data for e in app.state.queue.events(jid, 0, 100000) if e.kind == "tile"]
        assert job["progress"]["rays"] == sum(t["rays"] for t in tiles) > 0
        # each store is a batch of its own to the ETA (it measures batches by their key): a part given away too; a
        # tile given away before its top-up says so (the ETA counts that top-up as still to come)
        assert len({t["batch"] for t in tiles}) == len(stores) and all(t["render_seconds"] >= 0 for t in tiles)
        assert any(t.get("topup") for t in tiles) and all(t["pass"] > 0 and t["more"] for t in tiles if t.get("topup"))
    assert _same(_film(app, jid), _one_shot(scene))


def test_a_worker_stopped_after_giving_tiles_away_gives_back_the_rest_uncounted_and_the_image_is_the_one_shot(
        tmp_path, monkeypatch):
    # SIGTERM in the middle of a pass that has given tiles away: those are stored, the rest go back to the queue with
    # their attempts as they were (no failure counted), and another worker ends the job with the one-shot bits
    import renderer.progressive as progressive

    monkeypatch.setattr(progressive, "SPLIT_LEAST_SECONDS", 0.0)
    monkeypatch.setattr(progressive, "SPLIT_CHUNK", 256)
    monkeypatch.setattr(progressive, "SPLIT_SECONDS", 0.0)
    scene = _progressive(target=0.01, max_spp=32, w=96, h=64)
    s, app = _service(tmp_path)
    q = app.state.queue
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
        busy, peer = Worker(s, queue=q), Worker(s, queue=q)
        while busy.step() and not any(t.passes > 1 for t in q.tiles(jid)):  # into its refinement passes
            pass
        busy._peer_idle = lambda: True
        inner, stopped = busy._hand_off, []

        def hand_off_then_stop(leases, *a):
            inner(leases, *a)
            stopped.append(len(leases))
            busy.stop.set()  # the SIGTERM handler's flag: the pass ends at its next wavefront

        busy._hand_off = hand_off_then_stop
        busy.step()
        assert stopped and all(t.state != "leased" for t in q.tiles(jid))
        assert all(t.attempts <= 1 for t in q.tiles(jid))
        while peer.step():
            pass
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "done"
    assert _same(_film(app, jid), _one_shot(scene))


def test_a_worker_that_runs_out_of_work_rings_its_busy_peers(tmp_path):
    # the hand-off above waits for this ring: a worker that has just finished a batch and finds nothing to lease
    # says so to the other workers (the "idle" doorbell)
    import threading

    s, app = _service(tmp_path, "memory")
    q = app.state.queue
    heard = q.doorbell("idle")
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": _progressive(), "tile_size": 16}).json()["id"]
        w = Worker(s, queue=q)
        t = threading.Thread(target=w.run, daemon=True)
        t.start()
        try:
            assert heard.wait(60)
            assert c.get(f"/v1/jobs/{jid}").json()["status"] == "done"
        finally:
            w.stop.set()
            t.join(30)
    heard.close()


def test_continue_and_time_limit_refuse_what_they_cannot_do(tmp_path):
    s, app = _service(tmp_path)
    with TestClient(app) as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "time_limit": 5})
        assert r.status_code == 422 and "time_limit: only progressive sampling" in r.text, r.text
        for bad in (0, -1, "10", True, 1e9):
            r = c.post("/v1/jobs", json={"scene": _progressive(), "time_limit": bad})
            assert r.status_code == 422 and "time_limit" in r.text, (bad, r.text)
        plain = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()["id"]
        jid = c.post("/v1/jobs", json={"scene": _progressive()}).json()["id"]
        r = c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.01})
        assert r.status_code == 409 and "once it is done" in r.text  # still queued
        _render_all(s, app)
        r = c.post(f"/v1/jobs/{plain}/continue", json={"target_error": 0.01})
        assert r.status_code == 409 and "only a progressive job" in r.text
        for body, field in (({"target_error": 0.05}, "target_error: 0.05 is looser"),
                            ({"max_spp": 8}, "max_spp: 8 is below"), ({}, "give target_error, max_spp or time_limit"),
                            ({"time_limit": 0}, "time_limit"), ({"max_spp": 100000}, "max_spp"),
                            ({"target": 0.01}, "target")):
            r = c.post(f"/v1/jobs/{jid}/continue", json=body)
            assert r.status_code == 422 and field in r.text, (body, r.text)
        assert c.post("/v1/jobs/nope/continue", json={"target_error": 0.01}).status_code == 404
        assert c.get(f"/v1/jobs/{jid}").json()["links"]["continue"] == f"/v1/jobs/{jid}/continue"


# ------------------------------------------------------------------ real processes: faults mid-pass


def _assert_one_shot_exr(srv, job_id, ref):
    from imgutil import decode_exr

    with srv.client() as c:
        exr = c.get(f"/v1/jobs/{job_id}/image.exr")
        assert exr.status_code == 200, exr.text
    px, names = decode_exr(exr.content)
    assert sorted(names) == ["B", "G", "R", "error", "samples"]
    ch = {n: px[..., i] for i, n in enumerate(names)}
    assert np.array_equal(np.stack([ch["R"], ch["G"], ch["B"]], axis=-1), ref.rgb)
    assert np.array_equal(ch["samples"].astype(np.int32), ref.samples) and np.array_equal(ch["error"], ref.error)


def _wait_pass(srv, job_id, pass_no: int, timeout: float = 120):
    # wait until a tile of the job has finished pass `pass_no` (its event is in the log)
    import sqlite3
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        db = sqlite3.connect(srv.data_dir / "tessera.db")
        try:
            rows = db.execute("SELECT data FROM events WHERE job_id = ? AND kind = 'tile'", (job_id,)).fetchall()
        finally:
            db.close()
        if any(f'"pass":{pass_no}' in r[0] for r in rows):
            return
        time.sleep(0.05)
    raise TimeoutError(f"job {job_id} did not reach pass {pass_no}")


def test_a_worker_killed_mid_pass_and_a_server_stopped_mid_pass_end_with_the_one_shot_image(server_factory, tmp_path):
    import os
    import signal

    scene = _progressive(target=0.01, max_spp=16)
    ref = _one_shot(scene)
    env = {"TESSERA_TEST_TILE_DELAY": "0.2", "TESSERA_BATCH_SAMPLES": "256"}
    srv = server_factory(workers=2, env=env)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    _wait_pass(srv, jid, 1)
    os.kill(srv.worker_pids()[0], signal.SIGKILL)  # its batch of later passes is lost; their states are not
    assert srv.wait_job(jid)["status"] == "done"
    _assert_one_shot_exr(srv, jid, ref)

    data = tmp_path / "stopped"
    srv = server_factory(workers=1, env=env, data_dir=data)
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    _wait_pass(srv, jid, 1)
    srv.stop()  # SIGTERM: the worker gives its batch back uncounted
    # the restarted server needs no slow tiles (they were there to stop it mid-pass)
    srv = server_factory(workers=1, env={**env, "TESSERA_TEST_TILE_DELAY": "0"}, data_dir=data)
    assert srv.wait_job(jid)["status"] == "done"
    _assert_one_shot_exr(srv, jid, ref)


def test_the_cli_submits_with_a_time_limit_and_continues_a_job(server_factory, tmp_path):
    import json
    import re
    import subprocess
    import sys

    from svc_helpers import ROOT

    srv = server_factory(workers=1)
    scene = _progressive(target=0.01, max_spp=32, w=48, h=32)
    path = tmp_path / "prog.json"
    path.write_text(json.dumps(scene))
    base = [sys.executable, "-m", "service.cli", "submit", "--server", srv.url]

    def run(*args):
        return subprocess.run(base + list(args), env=srv.env, cwd=str(ROOT), capture_output=True, text=True,
                              timeout=300)

    r = run(str(path), "--time-limit", "0.000001", "--wait")
    assert r.returncode == 0, r.stderr
    jid = re.search(r"job ([0-9a-f]{16})", r.stdout).group(1)
    assert "pass" in r.stderr  # the progress line names the pass
    out = tmp_path / "out"
    r = run("--continue", jid, "--target-error", "0.005", "--out", str(out))
    assert r.returncode == 0 and f"job {jid}: refining (revision 1)" in r.stdout, r.stderr
    tighter = copy.deepcopy(scene)
    tighter["sampling"]["target_error"] = 0.005
    from imgutil import decode_exr

    px, names = decode_exr((out / "prog.exr").read_bytes())
    ref = _one_shot(tighter)
    assert np.array_equal(px[..., [names.index(c) for c in "RGB"]], ref.rgb)
    # what cannot be done: one line each, exit 2
    for args, said in (((str(path), "--continue", jid), "not both"), ((), "not both"),
                       ((str(path), "--target-error", "0.01"), "go with --continue"),
                       (("--continue", jid, "--target-error", "0.5"), "looser than the job's"),
                       (("--continue", "0123456789abcdef", "--max-spp", "64"), "no job")):
        r = run(*args)
        assert r.returncode == 2 and said in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)


# ------------------------------------------------------------------ streams of a job by passes


def _sse(c, url: str) -> list[dict]:
    import json

    r = c.get(url)
    assert r.status_code == 200, r.text
    out = []
    for block in r.text.split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line and not line.startswith(":"))
        if "data" in lines:
            out.append(json.loads(lines["data"]))
    return out


def _ws(c, url: str) -> list[tuple[dict, dict]]:
    from service.events import parse_ws_frame

    frames = []
    with c.websocket_connect(url) as ws:
        while True:
            h, sec = parse_ws_frame(ws.receive_bytes())
            frames.append((h, sec))
            if h["kind"] in ("final", "error"):
                return frames


def test_tile_events_carry_their_pass_and_error_estimate_and_a_continued_job_streams_on_after_its_final(tmp_path):
    import base64

    scene = _progressive(target=0.004, max_spp=64)
    s, app = _service(tmp_path)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
        plain = c.post("/v1/jobs", json={"scene": tiny_scene(32, 16), "tile_size": 16}).json()["id"]
        _render_all(s, app)
        film = _film(app, jid)
        n = c.get(f"/v1/jobs/{jid}").json()["progress"]["tiles_total"]
        sse = _sse(c, f"/v1/jobs/{jid}/events")
        ws = _ws(c, f"/v1/jobs/{jid}/stream")
        sse_tiles = [e for e in sse if e["kind"] == "tile"]
        ws_tiles = [(h, sec) for h, sec in ws if h["kind"] == "tile"]
        assert len(sse_tiles) == len(ws_tiles) > n  # one event per (tile, pass)
        assert {e["index"] for e in sse_tiles if e["pass"] == 0} == set(range(n))
        assert max(e["pass"] for e in sse_tiles) >= 2 and all(isinstance(e["more"], bool) for e in sse_tiles)
        for e, (h, sec) in zip(sse_tiles, ws_tiles):
            assert (e["seq"], e["pass"]) == (h["seq"], h["pass"])
            assert [name for name, _ in h["sections"]] == ["rgba8", "samples_i32", "capped_u8", "error_f32"]
            want = film.error[h["y0"]:h["y1"], h["x0"]:h["x1"]]
            assert np.array_equal(np.frombuffer(sec["error_f32"], "<f4").reshape(want.shape), want)
            assert base64.b64decode(e["error_f32"]) == sec["error_f32"]
        # a tile without an error estimate has the three sections it always had
        for h, _ in _ws(c, f"/v1/jobs/{plain}/stream"):
            if h["kind"] == "tile":
                assert [name for name, _ in h["sections"]] == ["rgba8", "samples_i32", "capped_u8"]
        assert all("error_f32" not in e for e in _sse(c, f"/v1/jobs/{plain}/events"))

        # continued: the log goes on after the first final; a stream resumed there follows the refinement
        first_final = [e["seq"] for e in sse if e["kind"] == "final"]
        assert len(first_final) == 1
        last_pass = {e["index"]: e["pass"] for e in sse_tiles}
        assert c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.002}).status_code == 202
        _render_all(s, app)
        more = _sse(c, f"/v1/jobs/{jid}/events?after={first_final[0]}")
        assert more[0]["kind"] == "state" and more[0]["revision"] == 1 and more[0]["status"] == "running"
        assert [e["kind"] for e in more if e["seq"] is not None][-1] == "final"
        assert all(e["pass"] > last_pass[e["index"]] for e in more if e["kind"] == "tile")
        # from the start, a stream ends at the first final (a client reconnects from there)
        assert [h["kind"] for h, _ in _ws(c, f"/v1/jobs/{jid}/stream") if h["seq"] is not None][-1] == "final"
        assert _ws(c, f"/v1/jobs/{jid}/stream")[-1][0]["seq"] == first_final[0]


@pytest.mark.parametrize("damage", [b"junk", None], ids=["unreadable", "missing"])
def test_a_batch_with_a_damaged_stored_state_renders_that_tile_again_and_ends_with_the_one_shot_image(tmp_path,
                                                                                                       damage):
    # a worker decodes a batch's stored states together; one that cannot be read (or is gone) starts its own tile
    # again from its first pass, and the batch's other tiles go on from theirs: the image is the one-shot render's
    scene = _progressive()
    s, app = _service(tmp_path, "memory", batch_samples=16384)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
        q = app.state.queue
        w = Worker(s, queue=q)
        while any(x.tile_state is None for x in q._tiles[jid]):  # every tile's pass 0 stored, no refinement yet
            assert w.step()
        waiting = [x for x in q._tiles[jid] if x.state == "queued"]
        assert len(waiting) > 1  # a batch of several awaits its next pass
        waiting[0].tile_state = damage
        _render_all(s, app)
        assert q.get_job(jid).status == "done"
        assert _same(_film(app, jid), _one_shot(scene))
