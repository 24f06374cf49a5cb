"""In-process API tests (TestClient + the fake renderer) for the logic that needs no real processes."""

from __future__ import annotations

import threading

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.worker import Worker
from svc_helpers import tiny_scene


@pytest.fixture
def app_and_worker(tmp_path):
    def make(**kw):
        s = Settings(data_dir=tmp_path / "d", renderer="fake", default_tile_size=16, allowed_hosts="testserver", **kw)
        app = create_app(s)
        return app, Worker(s, queue=app.state.queue)

    return make


def run_worker(w):
    t = threading.Thread(target=w.run, daemon=True)
    t.start()
    return t


def test_auth_on_mutating_endpoints(app_and_worker):
    app, _ = app_and_worker(api_token="s3cret")
    with TestClient(app) as c:
        body = {"scene": tiny_scene(16, 16)}
        assert c.post("/v1/jobs", json=body).status_code == 401
        assert c.post("/v1/jobs", json=body, headers={"Authorization": "Bearer wrong"}).status_code == 401
        r = c.post("/v1/jobs", json=body, headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 202
        jid = r.json()["id"]
        assert c.get(f"/v1/jobs/{jid}").status_code == 401  # reads need the token too (public_reads is off)
        assert c.get(f"/v1/jobs/{jid}", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.post(f"/v1/jobs/{jid}/cancel").status_code == 401
        assert c.delete(f"/v1/jobs/{jid}").status_code == 401
        assert c.post("/v1/assets", content=b"v 0 0 0\nf 1 1 1\n").status_code == 401
        assert c.post("/v1/batches", json={"jobs": [body]}).status_code == 401


def test_sweep_batch_cross_product(app_and_worker):
    app, w = app_and_worker()
    with TestClient(app) as c:
        r = c.post("/v1/batches", json={"scene": tiny_scene(16, 16), "name": "fovs",
                                        "sweep": {"camera.fov": [30, 40, 50], "sampling.threshold": [0.1, 0.2]}})
        assert r.status_code == 202, r.text
        b = r.json()
        assert len(b["jobs"]) == 6 and b["status"] == "queued"
        combos = {(j["meta"]["sweep"]["camera.fov"], j["meta"]["sweep"]["sampling.threshold"]) for j in b["jobs"]}
        assert combos == {(f, t) for f in (30, 40, 50) for t in (0.1, 0.2)}
        q = app.state.queue
        import json

        fovs = sorted(json.loads(q.get_scene_json(j["id"]))["camera"]["fov"] for j in b["jobs"])
        assert fovs == [30, 30, 40, 40, 50, 50]
        t = run_worker(w)
        import time

        deadline = time.time() + 120  # generous: the loop ends as soon as the batch is done
        while c.get(f"/v1/batches/{b['id']}").json()["status"] != "done" and time.time() < deadline:
            time.sleep(0.05)
        agg = c.get(f"/v1/batches/{b['id']}").json()
        assert agg["status"] == "done" and agg["counts"] == {"done": 6} and agg["progress"]["fraction"] == 1.0
        w.stop.set()
        t.join(5)
        # a bad sweep value names the sweep and the field
        r = c.post("/v1/batches", json={"scene": tiny_scene(16, 16), "sweep": {"camera.fov": [30, 500]}})
        assert r.status_code == 422 and "scene.camera.fov" in r.text and "500" in r.text
        r = c.post("/v1/batches", json={"scene": tiny_scene(16, 16), "sweep": {"camera/fov": [1]}})
        assert r.status_code == 422 and "sweep" in r.text
        r = c.post("/v1/batches", json={"jobs": [{"scene": tiny_scene(16, 16)}, {"scene": {"bogus": 1}}]})
        assert r.status_code == 422 and "jobs[1].scene.bogus" in r.text
        assert c.get("/v1/batches/nope").status_code == 404


def test_worker_survives_render_exceptions(tmp_path):
    s = Settings(data_dir=tmp_path / "d", renderer="fake", default_tile_size=16, allowed_hosts="testserver")
    app = create_app(s)
    calls = []

    def boom(scene, tile, should_abort, resolver):
        calls.append(tile.index)
        raise RuntimeError("kaboom")

    w = Worker(s, queue=app.state.queue, render_fn=boom)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()["id"]
        t = run_worker(w)
        import time

        deadline = time.time() + 120  # generous: the loop ends as soon as the job has failed
        while c.get(f"/v1/jobs/{jid}").json()["status"] != "failed" and time.time() < deadline:
            time.sleep(0.02)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "failed" and "kaboom" in job["error"] and "poison tile 0" in job["error"]
        assert calls == [0, 0, 0]
        assert t.is_alive()  # the loop is still running
        w.stop.set()
        t.join(5)


def test_partial_images_examples_schema_and_errors(app_and_worker):
    app, w = app_and_worker()
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(32, 32)}).json()["id"]
        assert c.get(f"/v1/jobs/{jid}/image.png").status_code == 409
        r = c.get(f"/v1/jobs/{jid}/image.png?partial=1")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert c.get(f"/v1/jobs/{jid}/heatmap.exr?partial=1").status_code == 200
        assert c.get(f"/v1/jobs/{jid}/image.gif").status_code == 404
        assert c.delete(f"/v1/jobs/{jid}").status_code == 409
        assert c.get("/v1/jobs/nope").status_code == 404
        assert c.get("/v1/jobs?status=weird").status_code == 422
        schema = c.get("/v1/schema/scene").json()
        assert "properties" in schema and "objects" in schema["properties"]
        ex = c.get("/v1/examples").json()
        assert any(e["name"] == "classic" for e in ex)
        assert c.get("/v1/examples/classic").json()["image"]
        assert c.get("/healthz").json()["status"] == "ok"
        assert "tessera_queue_depth 4" in c.get("/metrics").text
        assert c.get("/docs").status_code == 200 and c.get("/openapi.json").status_code == 200


def test_web_front_end_is_mounted(tmp_path):
    web = tmp_path / "web"
    web.mkdir()
    (web / "index.html").write_text("<html>viewer</html>")
    app = create_app(Settings(data_dir=tmp_path / "d", renderer="fake", web_dir=web, allowed_hosts="testserver"))
    with TestClient(app) as c:
        assert "viewer" in c.get("/").text
        assert "viewer" in c.get("/jobs/abc123").text
        assert c.get("/healthz").status_code == 200 and c.get("/v1/examples").status_code == 200


def test_partial_images_add_only_new_tiles_and_match_a_full_assembly(app_and_worker):
    from service import results

    app, w = app_and_worker()
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(48, 48)}).json()["id"]  # 9 tiles
        q = app.state.queue
        seen = []
        for _ in range(3):  # render two tiles at a time, comparing with a from-scratch assembly each time
            for _ in range(2):
                w.process(q.lease("t", 30))
            r = c.get(f"/v1/jobs/{jid}/image.png?partial=1")
            job = q.get_job(jid)
            film, top = results.assemble(q, job)
            assert r.content == results.render_kind(film, top, "image.png")
            assert r.headers["x-tessera-tiles-done"] == str(job.tiles_done)
            seen.append(r.headers["x-tessera-cache"])
            assert c.get(f"/v1/jobs/{jid}/image.png?partial=1").headers["x-tessera-cache"] == "hit"
        assert seen == ["miss"] * 3


def test_store_failures_are_the_queues_own_exception(tmp_path):
    # callers never catch sqlite3 / redis errors: a locked database is QueueUnavailable, and the API says 503
    import sqlite3

    from service.queue import NewJob, QueueUnavailable
    from service.queue.sqlite import SQLiteQueue

    q = SQLiteQueue(tmp_path / "q.db", busy_timeout_ms=100)
    other = sqlite3.connect(tmp_path / "q.db", isolation_level=None)
    other.execute("BEGIN EXCLUSIVE")
    try:
        with pytest.raises(QueueUnavailable) as info:
            q.create_job("a", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8,
                                tiles=[{"index": 0, "x0": 0, "y0": 0, "x1": 8, "y1": 8}]))
        assert "busy" in str(info.value) and isinstance(info.value.__cause__, sqlite3.OperationalError)
        s = Settings(data_dir=tmp_path / "d", renderer="fake", allowed_hosts="testserver")
        app = create_app(s, queue=q)
        with TestClient(app) as c:
            r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)})
            assert r.status_code == 503 and r.headers["retry-after"] and "busy" in r.json()["detail"]
    finally:
        other.execute("ROLLBACK")
        other.close()
    assert q.create_job("a", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8,
                               tiles=[])).status == "done"


def test_tiles_per_job_are_limited(app_and_worker):
    app, _ = app_and_worker(max_job_tiles=100)
    with TestClient(app) as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(256, 256), "tile_size": 8})  # 1024 tiles
        assert r.status_code == 422
        assert "max_job_tiles=100" in r.text and "tile_size 32 or more" in r.text, r.text
        assert c.post("/v1/jobs", json={"scene": tiny_scene(256, 256), "tile_size": 32}).status_code == 202


def test_a_done_jobs_images_are_written_when_asked_for_and_equal_a_full_assembly(app_and_worker):
    from service import results

    app, w = app_and_worker()
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(48, 48)}).json()["id"]
        while w.step():
            pass
        q = app.state.queue
        job = q.get_job(jid)
        assert job.status == "done"
        folder = app.state.settings.results_dir / jid
        assert not folder.exists() or not any(folder.glob("*.png"))  # the worker encoded nothing
        png = c.get(f"/v1/jobs/{jid}/image.png")
        assert png.status_code == 200
        assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == ["image.png"]
        film, top = results.assemble(q, job)
        assert png.content == results.render_kind(film, top, "image.png")
        heat = c.get(f"/v1/jobs/{jid}/heatmap.png")
        assert heat.content == results.render_kind(film, top, "heatmap.png")
        assert {"image.png", "heatmap.png"} <= {p.name for p in folder.iterdir()}


def test_a_tiles_stream_frame_is_encoded_once_for_every_client(app_and_worker):
    app, w = app_and_worker()
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(32, 32)}).json()["id"]  # 4 tiles
        while w.step():
            pass
        hub = app.state.hub
        first = c.get(f"/v1/jobs/{jid}/events").text
        misses = hub.frames.misses
        logged = sum(line.startswith("id: ") for line in first.splitlines())  # state, tile and final events
        assert logged >= 6 and misses == logged  # every event of the log encoded once
        second = c.get(f"/v1/jobs/{jid}/events").text
        assert second == first and hub.frames.misses == misses and hub.frames.hits >= misses


def test_openapi_documents_the_422_body_the_api_sends(app_and_worker):
    # a client that validates answers against /openapi.json (Schemathesis does) must accept the API's own 422s
    app, _ = app_and_worker()
    with TestClient(app) as c:
        body = c.get("/v1/jobs?status=weird").json()
        doc = c.get("/openapi.json").json()
    ref = doc["paths"]["/v1/jobs"]["get"]["responses"]["422"]["content"]["application/json"]["schema"]["$ref"]
    schema = doc["components"]["schemas"][ref.rsplit("/", 1)[1]]
    kinds = {"string": str, "array": list, "object": dict}
    assert set(schema.get("required", [])) <= set(body)
    for key, value in body.items():
        assert key in schema["properties"], key
        assert isinstance(value, kinds[schema["properties"][key]["type"]]), (key, value, schema["properties"][key])
    assert all(isinstance(p, str) for p in body["problems"]) and body["errors"][0]["path"] == "status"
