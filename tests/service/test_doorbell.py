"""Doorbells (service/doorbell.py): idle workers and the API's stream follower are woken at once, not at a poll."""

from __future__ import annotations

import multiprocessing as mp
import threading

import pytest

from service.doorbell import Doorbell, LocalDoorbell, RedisDoorbell
from service.queue import NewJob
from service.queue.memory import MemoryQueue
from svc_helpers import tiny_scene


def _wait_then_report(store: str, ready, out) -> None:
    # in another process: wait as a worker for up to 60 s and report whether the ring came
    bell = LocalDoorbell(store, "workers")
    ready.set()
    out.put(bell.wait(60))
    bell.close()


def test_a_ring_reaches_a_waiter_in_another_process_and_leaves_no_marker(tmp_path):
    store = tmp_path / "tessera.db"
    ctx = mp.get_context("spawn")
    ready, out = ctx.Event(), ctx.Queue()
    p = ctx.Process(target=_wait_then_report, args=(str(store), ready, out))
    p.start()
    try:
        assert ready.wait(60)
        LocalDoorbell(store).ring("workers")
        assert out.get(timeout=60) is True  # woken by the ring, long before its 60 s timeout
    finally:
        p.join(30)
    assert list((tmp_path / "tessera.db.doorbells").iterdir()) == []  # the waiter removed its marker


def test_rings_go_to_their_audience_only_and_a_dead_waiters_marker_is_removed(tmp_path):
    store = tmp_path / "tessera.db"
    worker, api = LocalDoorbell(store, "workers"), LocalDoorbell(store, "api")
    try:
        LocalDoorbell(store).ring("api")
        assert api.wait(10) is True
        assert worker.wait(0) is False  # not its audience
        # a marker whose process is gone (no socket bound under its name): the next ring removes it
        stale = store.with_name("tessera.db.doorbells") / f"workers-{worker._host}-999999999-0"
        stale.touch()
        LocalDoorbell(store).ring("workers")
        assert worker.wait(10) is True and not stale.exists()
    finally:
        worker.close()
        api.close()


def test_interrupt_ends_a_wait_and_a_plain_doorbell_only_sleeps(tmp_path):
    bell = LocalDoorbell(tmp_path / "tessera.db", "workers")
    threading.Timer(0.2, bell.interrupt).start()
    assert bell.wait(60) is True  # ended by the interrupt, not the timeout
    bell.close()
    plain = Doorbell("workers")
    assert plain.rings is False and plain.wait(0.01) is False
    plain.ring("workers")  # rings nobody
    assert plain.wait(0.01) is False


def test_the_memory_queue_rings_threads():
    q = MemoryQueue()
    waiter = q.doorbell("workers")
    threading.Timer(0.2, lambda: q.doorbell().ring("workers")).start()
    assert waiter.wait(60) is True
    waiter.close()


def test_redis_rings_reach_subscribers(redis_server):
    from service.queue.redis import RedisQueue

    q = RedisQueue(redis_server.url + "?prefix=bell-test")
    bell = q.doorbell("workers")
    try:
        threading.Timer(0.2, lambda: q.doorbell().ring("workers")).start()
        assert bell.wait(60) is True
        assert isinstance(bell, RedisDoorbell) and bell.wait(0.05) is False
    finally:
        bell.close()
        q.close()


def test_an_idle_worker_takes_a_new_job_at_once_not_at_its_next_poll(server_factory):
    # workers that poll only every 30 s: without the API's ring a job would wait for the next poll
    srv = server_factory(workers=1, env={"TESSERA_POLL_SECONDS": "30", "TESSERA_RENDERER": "fake"})
    with srv.client() as c:
        first = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).json()["id"]
        assert srv.wait_job(first, timeout=25)["status"] == "done"  # the worker now sleeps in its long poll
        again = c.post("/v1/jobs", json={"scene": tiny_scene(16, 8)}).json()["id"]
        job = c.get(f"/v1/jobs/{again}", params={"wait": 20}).json()  # answers at the job's first change
        while job["status"] != "done":
            job = c.get(f"/v1/jobs/{again}", params={"wait": 20}).json()
            assert job["status"] in ("queued", "running", "done"), job
        assert job["status"] == "done"


def test_long_poll_answers_when_the_job_changes(server_factory):
    srv = server_factory(workers=1, env={"TESSERA_RENDERER": "fake", "TESSERA_TEST_TILE_DELAY": "0.3"})
    with srv.client() as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(16, 16), "tile_size": 8}).json()["id"]
        seen = [c.get(f"/v1/jobs/{jid}").json()]
        while seen[-1]["status"] != "done":
            job = c.get(f"/v1/jobs/{jid}", params={"wait": 20}).json()
            # every answer before the end carries news: a new state or more tiles than the one before
            if job["status"] != "done":
                assert (job["status"], job["progress"]["tiles_done"]) != (
                    seen[-1]["status"], seen[-1]["progress"]["tiles_done"]), (seen[-1], job)
            seen.append(job)
        assert len(seen) > 2  # it reported progress on the way
        # a done job answers at once (the client's 30 s timeout would fail a 60 s hold)
        assert c.get(f"/v1/jobs/{jid}", params={"wait": 60}).json()["status"] == "done"
        r = c.get(f"/v1/jobs/{jid}", params={"wait": 61})
        assert r.status_code == 422 and "wait" in r.text


@pytest.mark.parametrize("sync, mode", [(True, 2), (False, 1)])
def test_jobs_commit_durably_and_the_tile_path_without_fsync(tmp_path, sync, mode):
    # synchronous=FULL (2) for what a user did, NORMAL (1) for leases and results (service/queue/sqlite.py _tx)
    from service.queue.sqlite import SQLiteQueue

    q = SQLiteQueue(tmp_path / "tessera.db")
    q.create_job("j", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8,
                        tiles=[{"index": 0, "x0": 0, "y0": 0, "x1": 8, "y1": 8}]))
    if not sync:
        assert q.lease("w", 30) is not None
    assert q._db().execute("PRAGMA synchronous").fetchone()[0] == mode
    q.housekeeping()  # the API's background checkpoint: every committed page copied into the database
    busy, log, done = q._db().execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
    assert busy == 0 and log == done


def test_a_long_poll_answers_a_running_jobs_change_after_answer_every_and_its_end_at_once(tmp_path, monkeypatch):
    # a client that long-polls for its result is told of progress a few times a second, not at every batch (each
    # answer costs the API CPU the workers render with), and of the job's end as soon as it comes
    import threading
    import time

    from fastapi.testclient import TestClient

    from service.api import jobs as jobs_api
    from service.app import create_app
    from service.settings import Settings
    from service.worker import Worker

    monkeypatch.setattr(jobs_api, "ANSWER_EVERY", 2.0)
    s = Settings(data_dir=tmp_path, allowed_hosts="testserver", renderer="fake", batch_tiles=1)
    app = create_app(s)
    with TestClient(app) as c:
        jid = c.post("/v1/jobs", json={"scene": tiny_scene(24, 8), "tile_size": 8}).json()["id"]
        w = Worker(s, queue=app.state.queue)
        assert w.step() == 1  # one of three tiles: the job runs

        def poll_while(step):
            got = {}

            def poll():
                t0 = time.monotonic()
                got["job"] = c.get(f"/v1/jobs/{jid}", params={"wait": 20}).json()
                got["seconds"] = time.monotonic() - t0

            t = threading.Thread(target=poll)
            t.start()
            while jid not in app.state.hub._watch:  # the poll has read the job and waits for a change
                pass
            step()
            t.join()
            return got["job"], got["seconds"]

        job, seconds = poll_while(lambda: w.step())  # a second tile: still running
        assert job["status"] == "running" and job["progress"]["tiles_done"] == 2 and seconds >= 2.0
        job, seconds = poll_while(lambda: w.step())  # the last one: done
        assert job["status"] == "done" and seconds < 2.0


def test_a_watch_begun_while_the_hub_skips_the_log_is_woken_not_left_to_time_out():
    # with nobody watching, the API's event follower skips the change log to its end; a long poll that begins
    # watching during that skip, for a job that changes during it, must still be woken (else it waits out its
    # ?wait=, as a sweep's poll of a job done at that moment once did for 30 s)
    import asyncio

    from service.events import EventHub
    from service.queue import NewJob
    from service.queue.memory import MemoryQueue

    q = MemoryQueue()
    q.create_job("a", NewJob(scene_json="{}", name=None, priority=0, width=8, height=8, tile_size=8,
                             tiles=[{"index": 0, "x0": 0, "y0": 0, "x1": 8, "y1": 8}]))
    inside, leave = threading.Event(), threading.Event()
    real, calls = q.last_gid, []

    def last_gid():
        calls.append(1)
        if len(calls) == 2:  # the follower's first skip (its first call is at start-up)
            inside.set()
            leave.wait(10)
        return real()

    q.last_gid = last_gid

    async def scenario():
        hub = EventHub(q, interval=0.05)
        follower = asyncio.create_task(hub.run())
        try:
            await asyncio.to_thread(inside.wait, 10)
            woken = hub.watch("a")  # a poll begins watching job a, which is queued...
            assert q.lease("w", 30) is not None  # ...and starts running: an event the skip then passes over
            leave.set()
            await asyncio.wait_for(woken.wait(), 5)  # no other event comes: only the follower can wake it
        finally:
            follower.cancel()
            hub.close()

    asyncio.run(scenario())
