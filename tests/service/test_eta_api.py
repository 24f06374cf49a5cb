"""The API's remaining-time estimate (progress.eta, progress.eta_range: renderer/eta.py) on running jobs rendered
by in-process workers, so the test decides when each batch runs and reads the estimate at a known state."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.worker import Worker
from svc_helpers import tiny_scene


def _service(tmp_path, **settings):
    s = Settings(data_dir=tmp_path, queue_backend="sqlite", allowed_hosts="testserver", **settings)
    return s, create_app(s)


def _run(worker, c, jid, until_tiles=None):
    # step the worker until the job has `until_tiles` tiles stored (None: until nothing is left to lease)
    while until_tiles is None or c.get(f"/v1/jobs/{jid}").json()["progress"]["tiles_done"] < until_tiles:
        if not worker.step():
            break


def test_a_running_tile_job_reports_an_eta_whose_range_holds_the_remaining_time(tmp_path):
    # one tile per batch: every tile is a measurement (a batch is what a worker times); each tile also holds
    # its worker 150 ms (outside the timed render: what the estimate counts as per-tile overhead), most of a
    # tile's time, so that the other processes of a busy machine cannot move the remaining time beyond the range
    s, app = _service(tmp_path, batch_tiles=1, test_tile_delay=0.15)
    scene = tiny_scene(192, 128, sampling={"mode": "uniform", "spp": 2, "seed": 1})
    with TestClient(app) as c:
        w = Worker(s, queue=app.state.queue)
        warm = c.post("/v1/jobs", json={"scene": tiny_scene(32, 32)}).json()["id"]  # compiled kernels, warm caches
        _run(w, c, warm)
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 32}).json()["id"]
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["progress"]["eta"] is None and job["progress"]["eta_range"] is None  # queued: nothing measured
        total = job["progress"]["tiles_total"]
        _run(w, c, jid, until_tiles=round(0.3 * total))
        t0 = time.time()  # the store's clock, which finished_at is on
        p = c.get(f"/v1/jobs/{jid}").json()["progress"]
        assert p["eta"] is not None and p["eta"] > 0, p
        low, high = p["eta_range"]
        assert 0 <= low <= p["eta"] <= high
        _run(w, c, jid, until_tiles=total)  # as before: a status read after each batch
        done = c.get(f"/v1/jobs/{jid}").json()
        actual = done["finished_at"] - t0  # until the last tile was stored (the final images are written after)
        assert done["status"] == "done" and done["progress"]["eta"] == 0 and done["progress"]["eta_range"] == [0, 0]
    # The range is built to hold the remaining time for most jobs, not all (`python -m bench eta` measures how
    # often, over thirty jobs); on one job the test asks for the estimate a user can plan with: the truth within
    # a factor of 1.5 of the range's ends, whatever else the machine runs meanwhile.
    assert low / 1.5 <= actual <= high * 1.5, f"remaining {actual:.2f} s far outside the reported [{low:.2f}, {high:.2f}] s"


def test_a_running_progressive_job_reports_an_eta_to_its_target(tmp_path):
    s, app = _service(tmp_path, batch_tiles=4)
    scene = tiny_scene(96, 64, sampling={"mode": "progressive", "target_error": 0.01, "max_spp": 64, "seed": 3})
    with TestClient(app) as c:
        w = Worker(s, queue=app.state.queue)
        jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
        total = c.get(f"/v1/jobs/{jid}").json()["progress"]["tiles_total"]
        # the whole first pass and some refinement: tiles_done counts tiles whose refinement has ended
        seen = None
        while w.step():
            p = c.get(f"/v1/jobs/{jid}").json()["progress"]
            if p["passes"] and p["passes"] >= 2 and p["eta"] is not None:
                seen = p
                break
        assert seen is not None, "no estimate while the job refined"
        low, high = seen["eta_range"]
        assert 0 <= low <= seen["eta"] <= high
        _run(w, c, jid)
        assert c.get(f"/v1/jobs/{jid}").json()["progress"]["tiles_done"] == total


def test_a_batch_reports_the_eta_of_its_jobs(tmp_path):
    s, app = _service(tmp_path, batch_tiles=1)
    with TestClient(app) as c:
        w = Worker(s, queue=app.state.queue)
        b = c.post("/v1/batches", json={"scene": tiny_scene(64, 48), "sweep": {"camera.fov": [30, 40, 50]},
                                        "tile_size": 16}).json()
        assert b["progress"]["eta"] is None
        first = b["jobs"][0]["id"]
        _run(w, c, first, until_tiles=1)
        while c.get(f"/v1/jobs/{first}").json()["status"] != "done":
            w.step()
        w.step()
        w.step()  # the second job running (two batches measured), the third queued
        p = c.get(f"/v1/batches/{b['id']}").json()["progress"]
        assert p["eta"] is not None and p["eta_range"][0] <= p["eta"] <= p["eta_range"][1]
        _run(w, c, first)
        assert c.get(f"/v1/batches/{b['id']}").json()["progress"]["eta"] == 0


def test_a_tile_given_away_before_its_top_up_still_awaits_it_in_the_eta():
    # a worker that gives tiles of a top-up away (service/worker.py, work stealing) stores them as pass 1 with their
    # top-up still to come: the ETA keeps counting that top-up (its exact samples) and does not take the tile's
    # film for one that has had it, where the samples after the top-up are measured
    from types import SimpleNamespace

    from service.etatrack import _Measures

    def tile(x0, pass_no, more, next_samples=None, topup=False):
        d = {"x0": x0, "y0": 0, "x1": x0 + 16, "y1": 16, "pass": pass_no, "more": more, "render_seconds": 0.01,
             "batch": f"w:{x0}:{pass_no}", "samples": 256, "rays": 512}
        if next_samples is not None:
            d["next_samples"] = next_samples
        if topup:
            d["topup"] = True
        return SimpleNamespace(kind="tile", data=d, created_at=1.0)

    m = _Measures()
    for x0 in (0, 16):
        m.add(tile(x0, 0, True, 700))
    m.add(tile(0, 1, True, 300))  # topped up: its refinement is next
    m.add(tile(16, 1, True, 650, topup=True))  # given away before its top-up
    assert m.topup == {(16, 0): (32, 16, 650)} and m.topped == {(0, 0): (16, 16, 700)}
