"""Cancelling a job while a worker renders one of its tiles is not a tile failure (issue 13 item 7): the
worker stops the tile without logging `tile ... failed: ` (with an empty reason) or recording an error."""

from __future__ import annotations

import time

from svc_helpers import tiny_scene, wait_busy


def test_cancel_mid_tile_logs_no_failure(server_factory):
    srv = server_factory(workers=1)
    scene = tiny_scene(256, 192)  # one tile of about 3.5 s of CPU: the cancel lands well inside it
    scene["sampling"] = {"mode": "adaptive", "max_depth": 3, "threshold": 0.01, "seed": 1}
    with srv.client() as c:
        job = c.post("/v1/jobs", json={"scene": scene, "tile_size": 256, "name": "cancel mid tile"}).json()
        assert job["progress"]["tiles_total"] == 1
        deadline = time.monotonic() + 60
        while not c.get(f"/v1/jobs/{job['id']}/tiles", params={"state": "leased"}).json():
            assert time.monotonic() < deadline, "the tile was never leased"
            time.sleep(0.02)
        (worker,) = srv.worker_pids()
        wait_busy(worker, 0.5)  # inside the render (the one tile takes several seconds of CPU)
        assert c.get(f"/v1/jobs/{job['id']}").json()["status"] == "running"
        assert c.post(f"/v1/jobs/{job['id']}/cancel").json()["status"] == "cancelled"
        tiles = c.get(f"/v1/jobs/{job['id']}/tiles").json()
        after = c.get(f"/v1/jobs/{job['id']}").json()
        # the worker is free again once it has noticed the lost lease (a heartbeat) and stopped the tile: a new
        # job renders, after which the log holds whatever the stop wrote
        small = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16)}).json()
    assert srv.wait_job(small["id"])["status"] == "done"
    log = srv.log.read_text()
    assert "failed" not in log, log[-2000:]
    assert after["status"] == "cancelled" and after["error"] is None
    assert [t["state"] for t in tiles] == ["cancelled"] and tiles[0]["attempts"] <= 1, tiles
