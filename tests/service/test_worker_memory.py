"""A worker whose resident memory grew past TESSERA_WORKER_MAX_RSS is recycled after its batch: it exits between
batches and its supervisor starts a fresh one at once, without counting a failure or costing the tile an
attempt."""

from __future__ import annotations

import time

from service.queue import NewJob
from service.queue.memory import MemoryQueue
from service.rendering import fake_render
from service.settings import Settings
from service.worker import Worker, resident_bytes
from svc_helpers import tiny_scene


def test_the_budget_is_read_as_bytes_or_with_a_suffix_and_compared_with_the_resident_memory(tmp_path):
    assert Settings(worker_max_rss="1500M").worker_max_rss == 1500 << 20
    assert Settings(worker_max_rss="2G").worker_max_rss == 2 << 30
    assert resident_bytes() > 1 << 20
    roomy = Worker(Settings(data_dir=tmp_path, worker_max_rss=resident_bytes() * 64), queue=MemoryQueue(),
                   render_fn=fake_render)
    tight = Worker(Settings(data_dir=tmp_path, worker_max_rss="1M"), queue=MemoryQueue(), render_fn=fake_render)
    off = Worker(Settings(data_dir=tmp_path), queue=MemoryQueue(), render_fn=fake_render)
    assert not roomy.over_budget() and tight.over_budget() and not off.over_budget()


def test_a_worker_past_its_memory_budget_is_recycled_after_each_batch(server_factory):
    # a budget of 1 MiB: every worker is past it after its first batch (one tile here), so each tile is rendered by
    # a fresh worker process
    env = {"TESSERA_RENDERER": "fake", "TESSERA_WORKER_MAX_RSS": "1M", "TESSERA_BATCH_TILES": "1"}
    srv = server_factory(workers=1, env=env)
    first = set(srv.worker_pids())
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(48, 16), "tile_size": 16}).json()["id"]  # 3 tiles
        job = srv.wait_job(jid)
        tiles = c.get(f"/v1/jobs/{jid}/tiles").json()
        deadline = time.monotonic() + 60
        while srv.log.read_text().count("is recycled: its resident memory") < 3:
            assert time.monotonic() < deadline, srv.log.read_text()[-3000:]
            time.sleep(0.05)
        srv.wait_workers(1)  # the supervisor started the next one at once
        health = c.get("/healthz").json()
    assert job["status"] == "done", job
    assert [t["attempts"] for t in tiles] == [1, 1, 1], tiles  # between batches: no tile lost or retried
    assert first.isdisjoint(srv.worker_pids())
    assert health["status"] == "ok", health  # recycling is not "workers keep dying"
    assert "exited with code" not in srv.log.read_text()


# ------------------------------------------------------------------ a store outage while a batch is rendered


def test_a_batch_the_store_cannot_take_is_kept_and_stored_once_it_is_back(tmp_path):
    # the store refuses the batch's results (a broker down, a full disk): the worker keeps them and its leases,
    # and stores them when the store is back, so the tile is stored once with attempts 1 instead of being given
    # back to render again
    import json
    import threading

    from service.queue import QueueUnavailable

    class Outage(MemoryQueue):
        def __init__(self):
            super().__init__()
            self.down = threading.Event()
            self.refused = 0

        def complete_many(self, items):
            if self.down.is_set():
                self.refused += 1
                raise QueueUnavailable("the job store is unavailable (test)")
            return super().complete_many(items)

    q = Outage()
    q.create_job("a", NewJob(scene_json=json.dumps(tiny_scene(16, 16)), name="a", priority=0, width=16, height=16,
                        tile_size=8, tiles=[{"index": i, "x0": i % 2 * 8, "y0": i // 2 * 8, "x1": i % 2 * 8 + 8,
                                             "y1": i // 2 * 8 + 8} for i in range(4)]))
    w = Worker(Settings(data_dir=tmp_path, renderer="fake"), queue=q, render_fn=fake_render)
    q.down.set()
    t = threading.Thread(target=w.step)
    t.start()
    deadline = time.monotonic() + 60
    while q.refused < 2:  # refused, and tried again
        assert time.monotonic() < deadline and t.is_alive()
        time.sleep(0.01)
    q.down.clear()
    t.join(60)
    stored = [x for x in q.tiles("a") if x.state == "done"]
    assert stored and all(x.attempts == 1 for x in stored)
    assert q.get_job("a").tiles_done == len(stored)
    assert not [x for x in q.tiles("a") if x.state != "done" and x.attempts]  # none given back counted


def test_an_idle_worker_drops_its_large_compiled_scenes(tmp_path, monkeypatch):
    # past IDLE_RELEASE_SECONDS without work, the compiled scenes whose arrays exceed IDLE_KEEP_BYTES leave the
    # process's cache (a million-triangle mesh's tables and BVH would otherwise stay resident); 0 here: every one
    import json
    import threading

    import renderer.compile as rc
    from service import worker as worker_module
    from service.rendering import real_render

    monkeypatch.setattr(rc, "IDLE_KEEP_BYTES", 0)
    monkeypatch.setattr(worker_module, "IDLE_RELEASE_SECONDS", 0.2)
    rc._CACHE.clear()
    q = MemoryQueue()
    q.create_job("a", NewJob(scene_json=json.dumps(tiny_scene(8, 8)), name="a", priority=0, width=8, height=8,
                             tile_size=8, tiles=[{"index": 0, "x0": 0, "y0": 0, "x1": 8, "y1": 8}]))
    w = Worker(Settings(data_dir=tmp_path), queue=q, render_fn=real_render)
    t = threading.Thread(target=w.run)
    t.start()
    try:
        deadline = time.monotonic() + 120
        while q.get_job("a").tiles_done < 1:
            assert time.monotonic() < deadline and t.is_alive()
            time.sleep(0.01)
        while rc._CACHE:  # compiled for the job, then dropped once the worker has been idle a while
            assert time.monotonic() < deadline and t.is_alive()
            time.sleep(0.01)
    finally:
        w.stop.set()
        w._interrupt()
        t.join(30)
