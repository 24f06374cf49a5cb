"""Every queue backend must pass this suite (see service/queue/base.py for the semantics)."""

from __future__ import annotations

import sys
import threading
import time
import uuid

import pytest

from service.queue import NewJob, QueueFull
from service.queue.memory import MemoryQueue
from service.queue.sqlite import SQLiteQueue


def _tiles(n):
    return [{"index": i, "x0": i * 8, "y0": 0, "x1": i * 8 + 8, "y1": 8} for i in range(n)]


class FrozenClock:
    """The memory and SQLite backends' time (they read service.queue.base.now): it moves only when a test
    advances it, so a lease expires exactly when the test says and never because the machine was slow."""

    lease = 1.0  # a lease that must stay held until the test advances past it

    def __init__(self, backend: str, monkeypatch):
        from service.queue import base

        self.backend = backend
        self.t = time.time()
        real = base.now
        for name, module in list(sys.modules.items()):  # base and the backends that imported its now
            if name.startswith("service.queue") and getattr(module, "now", None) is real:
                monkeypatch.setattr(module, "now", lambda: self.t)

    def advance(self, seconds: float) -> None:
        self.t += seconds


class RedisClock:
    """Redis' time is its server's TIME: `advance` waits for real (never shorter than asked: a lease
    given a shorter time has then expired), and a lease that must stay held is long enough that no stall
    of this machine between two calls outlasts it."""

    lease = 2.5

    def __init__(self):
        self.backend = "redis"

    def advance(self, seconds: float) -> None:
        time.sleep(seconds)


@pytest.fixture(params=["memory", "sqlite", "redis"])
def clock(request, monkeypatch):
    return RedisClock() if request.param == "redis" else FrozenClock(request.param, monkeypatch)


@pytest.fixture
def q(clock, request, tmp_path):
    if clock.backend == "memory":
        backend = MemoryQueue(max_attempts=3)
    elif clock.backend == "redis":
        from service.queue.redis import RedisQueue

        server = request.getfixturevalue("redis_server")
        backend = RedisQueue(server.url, max_attempts=3, prefix=f"t{uuid.uuid4().hex[:12]}")
    else:
        backend = SQLiteQueue(tmp_path / "q.db", max_attempts=3)
    yield backend
    backend.close()


def make(q, job_id, n=2, priority=0, limits=None, **kw):
    return q.create_job(job_id, NewJob(scene_json="{}", name=kw.pop("name", job_id), priority=priority, width=8 * n,
                                       height=8, tile_size=8, tiles=_tiles(n), **kw), limits)


def test_create_and_get(q):
    job = make(q, "a", 3)
    assert job.status == "queued" and job.tiles_total == 3 and job.tiles_done == 0
    assert q.get_job("a").id == "a"
    assert q.get_job("nope") is None
    ev = q.events("a")
    assert [e.kind for e in ev] == ["state"] and ev[0].seq == 1 and ev[0].data["status"] == "queued"


def test_priority_then_fifo(q):
    make(q, "low1", 1, priority=0)
    make(q, "high", 1, priority=5)
    make(q, "low2", 1, priority=0)
    make(q, "mid", 1, priority=1)
    order = [q.lease("w", 30).job_id for _ in range(4)]
    assert order == ["high", "mid", "low1", "low2"]
    assert q.lease("w", 30) is None


def test_tiles_in_index_order_and_running_state(q):
    make(q, "a", 3)
    leases = [q.lease("w", 30) for _ in range(3)]
    assert [l.index for l in leases] == [0, 1, 2]
    assert q.get_job("a").status == "running"
    assert [e.data.get("status") for e in q.events("a")] == ["queued", "running"]


def test_complete_all_tiles_finishes_job(q):
    make(q, "a", 2)
    for _ in range(2):
        l = q.lease("w", 30)
        c = q.complete(l.lease_id, b"r%d" % l.index, rays=10, samples=4)
        assert c.accepted
    assert c.job_done
    job = q.get_job("a")
    assert job.status == "done" and job.tiles_done == 2 and job.rays == 20 and job.samples == 8
    assert job.finished_at is not None
    assert q.tile_results("a") == [(0, b"r0"), (1, b"r1")]
    assert q.tile_result("a", 1) == b"r1"
    kinds = [e.kind for e in q.events("a")]
    assert kinds == ["state", "state", "tile", "tile", "final"]
    assert [e.seq for e in q.events("a")] == [1, 2, 3, 4, 5]
    assert q.events("a", after_seq=3)[0].seq == 4
    assert q.events("a")[-1].data["status"] == "done"


def test_complete_twice_is_rejected(q):
    make(q, "a", 2)
    l = q.lease("w", 30)
    assert q.complete(l.lease_id, b"x", rays=1, samples=1).accepted
    assert not q.complete(l.lease_id, b"y", rays=1, samples=1).accepted
    assert q.get_job("a").tiles_done == 1


def test_expired_lease_is_requeued_and_old_lease_lost(q, clock):
    make(q, "a", 1)
    l1 = q.lease("w1", clock.lease)
    assert q.lease("w2", 30) is None
    clock.advance(clock.lease * 1.5)
    l2 = q.lease("w2", 30)
    assert l2 is not None and l2.index == l1.index and l2.attempts == 2
    assert not q.heartbeat(l1.lease_id, 30)
    assert not q.complete(l1.lease_id, b"late", rays=1, samples=1).accepted
    assert q.complete(l2.lease_id, b"ok", rays=1, samples=1).accepted
    assert q.tile_results("a") == [(0, b"ok")]


def test_heartbeat_extends(q, clock):
    make(q, "a", 1)
    l = q.lease("w1", clock.lease)
    for _ in range(4):  # twice the lease in all
        clock.advance(clock.lease / 2)
        assert q.heartbeat(l.lease_id, clock.lease)
    assert q.lease("w2", 30) is None
    assert q.queued_tiles() == 0


def test_heartbeat_many_extends_a_batch_and_reports_each_lease(q, clock):
    # a worker's batch: one call keeps every lease alive, and names the ones it no longer holds
    make(q, "a", 3)
    make(q, "b", 1)
    la = [q.lease("w1", clock.lease) for _ in range(3)]
    lb = q.lease("w1", clock.lease)
    assert q.complete(la[1].lease_id, b"x", rays=1, samples=1).accepted
    q.cancel_job("b")
    for _ in range(4):  # twice the lease in all
        clock.advance(clock.lease / 2)
        assert q.heartbeat_many([x.lease_id for x in la] + [lb.lease_id], clock.lease) == [True, False, True, False]
    assert q.lease("w2", 30) is None  # the live leases did not expire
    assert q.heartbeat_many([], 30) == []
    assert q.heartbeat_many(["no-such-lease"], 30) == [False]


def test_the_scene_is_read_apart_from_the_job_record(q):
    # status polls and job lists read records; the scene (megabytes with inline meshes) only when asked for
    big = '{"objects": [' + ", ".join(['{"type": "sphere"}'] * 2000) + "]}"
    q.create_job("s", NewJob(scene_json=big, name="s", priority=0, width=8, height=8, tile_size=8,
                        tiles=[{"index": 0, "x0": 0, "y0": 0, "x1": 8, "y1": 8}]))
    assert not hasattr(q.get_job("s"), "scene_json")
    assert q.get_scene_json("s") == big and q.get_scene_json("no-such-job") is None
    reads = []
    real = q.get_scene_json
    q.get_scene_json = lambda job_id: reads.append(job_id) or real(job_id)
    lease = q.lease("w", 30)
    assert reads == []  # leasing does not read the scene: a worker that has the job's scene never asks
    assert lease.scene_json == big and lease.scene_json == big and reads == ["s"]
    assert [j.id for j in q.list_jobs()[0]] == ["s"]


def test_sqlite_keeps_scenes_off_the_job_row_and_reads_a_store_made_before(tmp_path):
    # each tile completion updates the job's row, which SQLite rewrites whole: the scene lives in its own table
    import sqlite3

    q = SQLiteQueue(tmp_path / "q.db")
    big = '{"pad": "' + "x" * 4_000_000 + '"}'
    for job_id in ("new", "old"):
        q.create_job(job_id, NewJob(scene_json=big, name=job_id, priority=0, width=16, height=8, tile_size=8,
                            tiles=_tiles(2)))
    db = sqlite3.connect(tmp_path / "q.db")
    assert db.execute("SELECT length(scene_json) FROM jobs WHERE id = 'new'").fetchone() == (0,)
    # a job as a store made before the scenes table holds it: the scene in its row
    db.execute("UPDATE jobs SET scene_json = (SELECT scene_json FROM scenes WHERE job_id = 'old') WHERE id = 'old'")
    db.execute("DELETE FROM scenes WHERE job_id = 'old'")
    db.commit()
    assert q.get_scene_json("new") == q.get_scene_json("old") == big
    leases = [q.lease("w", 30) for _ in range(4)]
    assert [x.job_id for x in leases] == ["new", "new", "old", "old"] and all(x.scene_json == big for x in leases)
    for x in leases:
        assert q.complete(x.lease_id, b"tile", rays=1, samples=1).accepted
    assert q.delete_job("new") and q.delete_job("old")
    assert db.execute("SELECT count(*) FROM scenes").fetchone() == (0,) and q.get_scene_json("new") is None
    db.close()


def test_lease_more_takes_only_that_jobs_next_tiles(q):
    make(q, "a", 4)
    make(q, "b", 2)
    first = q.lease("w", 30)
    more = q.lease_more("w", 30, "a", 5)
    assert (first.job_id, first.index) == ("a", 0)
    assert [(x.job_id, x.index, x.attempts) for x in more] == [("a", 1, 1), ("a", 2, 1), ("a", 3, 1)]
    assert more[0].scene_json == "{}" and more[0].job_name == "a" and (more[0].x0, more[0].x1) == (8, 16)
    assert len({x.lease_id for x in [first] + more}) == 4
    assert q.lease_more("w", 30, "a", 5) == []  # nothing left of a; b's tiles are not taken
    assert q.get_job("b").status == "queued" and [e.kind for e in q.events("b")] == ["state"]  # nor b touched
    assert [x.job_id for x in q.lease_more("w", 30, "b", 1)] == ["b"]
    assert q.lease("w2", 30).job_id == "b" and q.lease("w2", 30) is None
    assert q.lease_more("w", 30, "no-such-job", 3) == []
    assert sorted(q.lease_owners()) == ["w", "w2"]
    q.cancel_job("a")
    for x in [first] + more:
        assert not q.heartbeat(x.lease_id, 30)


def test_lease_more_retakes_expired_tiles(q, clock):
    make(q, "a", 3)
    old = [q.lease("w1", clock.lease)] + q.lease_more("w1", clock.lease, "a", 2)
    clock.advance(clock.lease * 1.5)
    again = q.lease_more("w2", 30, "a", 3)
    assert [(x.index, x.attempts) for x in again] == [(0, 2), (1, 2), (2, 2)]
    assert q.heartbeat_many([x.lease_id for x in old], 30) == [False] * 3
    assert all(q.complete(x.lease_id, b"r", rays=1, samples=1).accepted for x in again)
    assert q.get_job("a").status == "done"


def test_complete_many_stores_a_batch_like_complete(q):
    make(q, "a", 3)
    ls = [q.lease("w", 30)] + q.lease_more("w", 30, "a", 2)
    gone = q.lease("w", 0.01)
    assert gone is None
    done = q.complete_many([(ls[0].lease_id, b"r0", 5, 2, {"render_seconds": 0.5}),
                            ("no-such-lease", b"x", 1, 1, None),
                            (ls[2].lease_id, b"r2", 7, 3, None)])
    assert [(c.accepted, c.job_done) for c in done] == [(True, False), (False, False), (True, False)]
    assert q.complete_many([(ls[1].lease_id, b"r1", 1, 1, None)])[0].job_done
    job = q.get_job("a")
    assert job.status == "done" and job.rays == 13 and job.samples == 6
    assert q.tile_results("a") == [(0, b"r0"), (1, b"r1"), (2, b"r2")]
    tiles = [e.data for e in q.events("a") if e.kind == "tile"]
    assert [t["index"] for t in tiles] == [0, 2, 1] and tiles[0]["render_seconds"] == 0.5
    assert [t["tiles_done"] for t in tiles] == [1, 2, 3]
    assert q.events("a")[-1].kind == "final" and q.complete_many([]) == []


def _heard_from_others(q):
    # another worker's call reaches the store, as an idle worker's poll does (its lease of 30 s makes a silence
    # before it of 10 s its own share, base.py "Outages": the store was up, and lease time ran)
    q.heartbeat("no-such-lease", 30)


def test_expired_poison_tile_fails_job(q, clock):
    make(q, "a", 2)
    for attempt in range(3):
        l = q.lease("w", 0.01)  # nothing here needs it held: it may expire as soon as it likes
        assert l.index == 0 and l.attempts == attempt + 1
        clock.advance(0.03)
        _heard_from_others(q)
    assert q.lease("w", 30) is None  # poisoned instead of leased a 4th time; tile 1 dropped with the job
    job = q.get_job("a")
    assert job.status == "failed" and "poison tile 0" in job.error and "3 attempts" in job.error
    assert q.events("a")[-1].kind == "final"


def test_an_outage_longer_than_the_lease_costs_no_attempt(q, clock):
    # no worker's call reached the store (the broker was down, the disk full) for longer than the lease, twice:
    # the lease is still held each time the store is back, its holder keeps it, and the tile's attempts count
    # only failures of the tile itself
    make(q, "a", 1)
    l1 = q.lease("w1", clock.lease)
    for _ in range(2):
        clock.advance(clock.lease * 1.5)  # silence: no lease, lease_more or heartbeat went through
        assert q.lease("w2", clock.lease) is None  # the first call after it: the silence did not expire the lease
        assert q.lease_more("w2", clock.lease, "a", 1) == []
        assert q.heartbeat(l1.lease_id, clock.lease)
    c = q.complete(l1.lease_id, b"ok", rays=1, samples=1)
    assert c.accepted and c.job_done
    assert [t.attempts for t in q.tiles("a")] == [1]
    assert [e.data["attempts"] for e in q.events("a") if e.kind == "tile"] == [1]


def test_a_silent_holders_lease_expires_while_other_workers_are_heard(q, clock):
    # the holder is silent (it died on another machine) while an idle worker polls: the lease expires as ever,
    # and the retake counts the attempt
    make(q, "a", 1)
    l1 = q.lease("w1", clock.lease)
    l2 = None
    for _ in range(18):  # polls a sixth of the lease apart, for up to three leases
        clock.advance(clock.lease / 6)
        l2 = q.lease("w2", clock.lease)
        if l2 is not None:
            break
    assert l2 is not None and l2.index == l1.index and l2.attempts == 2
    assert not q.heartbeat(l1.lease_id, clock.lease)


def test_fail_retries_then_poisons(q):
    make(q, "a", 1)
    for i in range(3):
        l = q.lease("w", 30)
        assert l is not None
        q.fail(l.lease_id, f"boom {i}")
    job = q.get_job("a")
    assert job.status == "failed" and "boom 2" in job.error and "poison tile 0" in job.error
    assert q.lease("w", 30) is None


def test_release_does_not_count(q):
    make(q, "a", 1)
    for _ in range(5):
        l = q.lease("w", 30)
        q.release(l.lease_id)
    l = q.lease("w", 30)
    assert l.attempts == 1


def test_release_worker_counts_and_poisons(q):
    make(q, "a", 1)
    make(q, "b", 1)
    for _ in range(3):
        l = q.lease("dead", 30)
        assert l.job_id == "a"
        assert "dead" in q.lease_owners()
        assert q.release_worker("dead", "worker exited with -9") == 1
    job = q.get_job("a")
    assert job.status == "failed" and "worker exited with -9" in job.error
    assert q.lease("w", 30).job_id == "b"


def test_cancel(q):
    make(q, "a", 3)
    l = q.lease("w", 30)
    job = q.cancel_job("a")
    assert job.status == "cancelled"
    assert not q.heartbeat(l.lease_id, 30)
    assert not q.complete(l.lease_id, b"x", rays=1, samples=1).accepted
    assert q.lease("w", 30) is None
    assert q.events("a")[-1].kind == "final" and q.events("a")[-1].data["status"] == "cancelled"
    n = len(q.events("a"))
    q.cancel_job("a")  # idempotent
    assert len(q.events("a")) == n


def test_delete_only_terminal(q):
    make(q, "a", 1)
    assert not q.delete_job("a")
    q.cancel_job("a")
    assert q.delete_job("a")
    assert q.get_job("a") is None and q.events("a") == []
    assert not q.delete_job("a")


def test_list_filter_paginate(q):
    for i in range(5):
        make(q, f"j{i}", 1)
    q.cancel_job("j1")
    jobs, total = q.list_jobs()
    assert total == 5 and [j.id for j in jobs] == ["j4", "j3", "j2", "j1", "j0"]
    jobs, total = q.list_jobs(limit=2, offset=1)
    assert total == 5 and [j.id for j in jobs] == ["j3", "j2"]
    jobs, total = q.list_jobs(status="cancelled")
    assert total == 1 and jobs[0].id == "j1"
    assert q.status_counts() == {"queued": 4, "cancelled": 1}


def test_limits(q):
    lim = {"max_queued_jobs": 2, "max_queued_pixels": 10_000}
    make(q, "a", 1, limits=lim)
    make(q, "b", 1, limits=lim)
    with pytest.raises(QueueFull) as e:
        make(q, "c", 1, limits=lim)
    assert e.value.limit == "max_queued_jobs"
    q.cancel_job("a")
    make(q, "c", 1, limits=lim)
    q.cancel_job("b")
    with pytest.raises(QueueFull) as e:
        q.create_job("big", NewJob(scene_json="{}", name=None, priority=0, width=200, height=200, tile_size=8,
                            tiles=_tiles(1)), limits=lim)
    assert e.value.limit == "max_queued_pixels" and "max_queued_pixels" in str(e.value)


def test_events_follow_and_changed_jobs(q):
    g0 = q.last_gid()
    make(q, "a", 1, max_samples=4)
    make(q, "b", 1)
    jobs, g1 = q.changed_jobs(g0)
    assert jobs == ["a", "b"] and g1 > g0 and q.last_gid() == g1
    assert q.changed_jobs(g1) == ([], g1)
    l = q.lease("w", 30)
    q.complete(l.lease_id, b"x", rays=1, samples=1, data={"render_seconds": 0.5})
    jobs, g2 = q.changed_jobs(g1)
    assert jobs == ["a"]
    tile_ev = [e for e in q.events("a") if e.kind == "tile"][0]
    # the heatmap scale is the job's, stored once with it, and every tile event carries it
    assert tile_ev.data["max_samples"] == 4 and tile_ev.data["render_seconds"] == 0.5 and tile_ev.data["index"] == 0
    assert q.get_job("a").max_samples == 4 and q.get_job("b").max_samples == 0
    assert q.tiles_done_since(time.time() - 60) == 1 and q.tiles_done_since(time.time() + 1) == 0


def test_meta_and_batches(q):
    make(q, "a", 1, batch_id="B", meta={"k": 1})
    q.set_job_meta("a", "time_limit", 16)
    assert q.get_job("a").meta == {"k": 1, "time_limit": 16}
    q.create_batch("B", ["a"], {"sweep": {"camera.fov": [30]}})
    b = q.get_batch("B")
    assert b["job_ids"] == ["a"] and b["meta"]["sweep"] == {"camera.fov": [30]}
    assert q.get_batch("nope") is None
    assert q.list_jobs(batch_id="B")[1] == 1


def test_concurrent_workers_each_tile_once(q):
    make(q, "a", 40)
    got, lock = [], threading.Lock()

    def work(name):
        while True:
            l = q.lease(name, 30)
            if l is None:
                return
            assert q.complete(l.lease_id, b"%d" % l.index, rays=1, samples=1).accepted
            with lock:
                got.append(l.index)

    threads = [threading.Thread(target=work, args=(f"w{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == list(range(40))
    assert q.get_job("a").status == "done"


def test_zero_tile_job_is_done(q):
    q.create_job("z", NewJob(scene_json="{}", name=None, priority=0, width=0, height=0, tile_size=8, tiles=[]))
    assert q.get_job("z").status == "done"


def _kw(n=2, meta=None):
    return NewJob(scene_json="{}", name=None, priority=0, width=8 * n, height=8, tile_size=8, tiles=_tiles(n),
                  meta=meta)


def test_batch_is_created_whole_or_not_at_all(q):
    make(q, "before", 1)
    ids = q.create_batch_jobs("b1", [("j1", _kw()), ("j2", _kw(3, meta={"sweep": {"x": 1}}))], {"k": 1},
                              limits={"max_queued_jobs": 3})
    assert ids == ["j1", "j2"]
    b = q.get_batch("b1")
    assert b["job_ids"] == ["j1", "j2"] and b["meta"] == {"k": 1}
    assert q.get_job("j2").batch_id == "b1" and q.get_job("j2").meta == {"sweep": {"x": 1}}
    assert q.get_job("j2").tiles_total == 3 and len(q.tiles("j2")) == 3
    # one more job would pass the limit, two do not: nothing of the batch is stored
    with pytest.raises(QueueFull) as info:
        q.create_batch_jobs("b2", [("j3", _kw()), ("j4", _kw())], limits={"max_queued_jobs": 4})
    assert info.value.limit == "max_queued_jobs"
    assert q.get_batch("b2") is None and q.get_job("j3") is None and q.get_job("j4") is None
    assert q.list_jobs()[1] == 3


# ------------------------------------------------------------------ passes (progressive jobs)


def _pass(q, lease, more: bool, state: bytes | None = None):
    # complete one (tile, pass) with a result naming it, the given state (default: one naming it) and `more`
    tag = f"{lease.job_id}:{lease.index}:{lease.pass_no}".encode()
    return q.complete(lease.lease_id, b"r" + tag, rays=1, samples=1, state=b"s" + tag if state is None else state,
                      more=more)


def test_passes_cover_the_whole_frame_in_order_and_carry_each_tiles_state(q):
    make(q, "a", 3, meta={"passes": True})
    first = [q.lease("w", 30) for _ in range(3)]
    assert [(l.index, l.pass_no, l.state) for l in first] == [(0, 0, None), (1, 0, None), (2, 0, None)]
    assert _pass(q, first[0], more=True).accepted and _pass(q, first[1], more=False).accepted
    again = q.lease("w", 30)  # tile 0's second pass: its first pass's state comes with it
    assert (again.index, again.pass_no, again.state, again.attempts) == (0, 1, b"sa:0:0", 1)
    assert q.lease("w", 30) is None  # tile 2 is still leased for its first pass, tile 1 is done
    assert not _pass(q, again, more=True).job_done
    assert _pass(q, first[2], more=True).accepted
    leases = [q.lease("w", 30), q.lease("w", 30)]
    assert [(l.index, l.pass_no) for l in leases] == [(2, 1), (0, 2)]  # the lower pass first
    assert _pass(q, leases[1], more=False).accepted and _pass(q, leases[0], more=False).job_done
    job = q.get_job("a")
    assert job.status == "done" and job.tiles_done == 3 and job.passes == 3 and job.rays == 6
    assert {i: r for i, r in q.tile_results("a")} == {0: b"ra:0:2", 1: b"ra:1:0", 2: b"ra:2:1"}
    assert q.tile_state("a", 0) == b"sa:0:2" and q.tile_state("a", 5) is None
    assert [t.passes for t in q.tiles("a")] == [3, 1, 2]
    tiles = [e.data for e in q.events("a", 0, 100) if e.kind == "tile"]
    assert [(d["index"], d["pass"], d["more"]) for d in tiles] == [
        (0, 0, True), (1, 0, False), (0, 1, True), (2, 0, True), (0, 2, False), (2, 1, False)]
    from service.queue.base import TILE_EVENT_FIELDS

    keys = set(TILE_EVENT_FIELDS)
    assert all(set(d) == keys for d in tiles)  # every backend writes the one tile event


def _batch_of_passes(q, job_id, rounds, one_by_one: bool):
    # run `rounds` batches of every leasable (tile, pass) of `job_id`, each stored in one complete_many call or tile by
    # tile with complete; round r's tile i asks for another pass while i + r < 3, and a tile done says it is
    # settled at 0.01 * (i + 1).  A batch names its first lease twice.  Returns what the store holds of the job.
    from service.queue.base import TileDone

    for r in range(rounds):
        ls = q.lease_more("w", 30, job_id, 10)  # (lease would take the other job's tiles as well)
        items = [TileDone(x.lease_id, f"r{x.index}:{x.pass_no}".encode(), 10 + x.index, 1 + x.pass_no,
                          {"render_seconds": 0.25}, f"s{x.index}:{x.pass_no}".encode(), x.index + r < 3,
                          0.01 * (x.index + 1)) for x in ls]
        items.insert(2, items[0])
        if one_by_one:
            got = [q.complete(it.lease_id, it.result, rays=it.rays, samples=it.samples, data=it.data, state=it.state,
                              more=it.more, settled=it.settled) for it in items]
        else:
            got = q.complete_many(items)
        assert [c.accepted for c in got] == [True, True, False] + [True] * (len(items) - 3)
    job = q.get_job(job_id)
    record = (job.status, job.tiles_done, job.tiles_total, job.rays, job.samples, job.passes, job.stop_pass)
    tiles = [(t.index, t.state, t.attempts, t.passes) for t in q.tiles(job_id)]
    blobs = (q.tile_results(job_id), [q.tile_state(job_id, i) for i in range(4)])
    events = [(e.seq, e.kind, {k: v for k, v in e.data.items() if k != "elapsed"}) for e in q.events(job_id, 0, 100)]
    return record, tiles, blobs, events


def test_a_batch_stored_in_one_call_leaves_what_storing_its_tiles_one_by_one_does(q, clock):
    # the worker stores each batch with complete_many: in one transaction, and the same rows, counts and events as
    # completing its (tile, pass)es one after another, in order (what a tile's event says of the job after it)
    for job_id in ("a", "b"):
        make(q, job_id, 4, meta={"passes": True})
    assert _batch_of_passes(q, "a", 2, one_by_one=False) == _batch_of_passes(q, "b", 2, one_by_one=True)
    for job_id in ("a", "b"):  # the time is up for both: the next batch ends their refinement
        q.set_job_meta(job_id, "time_limit", 0.001)
    clock.advance(0.01)
    one_call, by_tile = _batch_of_passes(q, "a", 1, one_by_one=False), _batch_of_passes(q, "b", 1, one_by_one=True)
    assert one_call == by_tile
    record, tiles, _, events = one_call
    assert record[:3] == ("done", 4, 4) and record[6] == 0 and events[-1][1] == "final"


def test_a_jobs_later_passes_come_before_a_later_jobs_first(q):
    make(q, "a", 2, meta={"passes": True})
    make(q, "b", 2, meta={"passes": True})
    a = [q.lease("w", 30), q.lease("w", 30)]
    for x in a:
        _pass(q, x, more=True)
    order = [(x.job_id, x.index, x.pass_no) for x in (q.lease("w", 30) for _ in range(4))]
    assert order == [("a", 0, 1), ("a", 1, 1), ("b", 0, 0), ("b", 1, 0)]


def test_lease_more_takes_a_jobs_tiles_in_pass_order(q):
    make(q, "a", 4, meta={"passes": True})
    make(q, "b", 1, meta={"passes": True})
    first = [q.lease("w", 30)] + q.lease_more("w", 30, "a", 1)
    for x in first:
        _pass(q, x, more=True)
    more = q.lease_more("w", 30, "a", 10)
    assert [(x.index, x.pass_no) for x in more] == [(2, 0), (3, 0), (0, 1), (1, 1)]
    assert q.get_job("b").status == "queued"


def test_a_failed_later_pass_is_retried_at_that_pass(q):
    make(q, "a", 1, meta={"passes": True})
    _pass(q, q.lease("w", 30), more=True)
    x = q.lease("w", 30)
    q.fail(x.lease_id, "boom")
    y = q.lease("w", 30)
    assert (y.index, y.pass_no, y.attempts, y.state) == (0, 1, 2, b"sa:0:0")
    q.release(y.lease_id)
    z = q.lease("w", 30)
    assert (z.pass_no, z.attempts) == (1, 2)
    assert _pass(q, z, more=False).job_done


def test_a_time_limit_starts_no_more_refinement_but_completes_the_first_pass(q, clock):
    make(q, "a", 4, meta={"passes": True})
    leases = [q.lease("w", 30) for _ in range(3)]  # tile 3 has not been leased for its first pass yet
    _pass(q, leases[0], more=True)  # tile 0 waits for its second pass
    last = q.lease("w", 30)
    assert (last.index, last.pass_no) == (3, 0)
    q.set_job_meta("a", "time_limit", 0.001)
    clock.advance(0.01)  # the time is up
    assert _pass(q, leases[1], more=True).accepted  # no refinement any more: tile 1 ends with its first pass
    job = q.get_job("a")
    assert job.stop_pass == 0 and job.status == "running" and job.tiles_done == 2  # tile 0 keeps its first pass
    assert q.lease("w", 30) is None
    assert not _pass(q, leases[2], more=True).job_done  # tile 3's first pass is still in flight: the image is full
    assert [t.state for t in q.tiles("a")] == ["done", "done", "done", "leased"]
    assert _pass(q, last, more=True).job_done
    job = q.get_job("a")
    assert job.status == "done" and job.tiles_done == 4 and [t.passes for t in q.tiles("a")] == [1, 1, 1, 1]
    final = q.events("a", 0, 100)[-1]
    assert final.kind == "final" and final.data["status"] == "done"


def test_continuing_a_done_job_queues_every_tile_for_its_next_pass(q):
    make(q, "a", 2, meta={"passes": True})
    make(q, "plain", 1)
    for x in [q.lease("w", 30), q.lease("w", 30)]:
        _pass(q, x, more=False)
    _pass(q, q.lease("w", 30), more=False)
    assert q.continue_job("plain", "{}", {}) is None  # not a job of passes
    job = q.continue_job("a", '{"tighter": 1}', {"passes": True, "time_limit": 5})
    assert job.status == "running" and job.revision == 1 and job.tiles_done == 0 and job.meta["time_limit"] == 5
    assert q.get_scene_json("a") == '{"tighter": 1}'
    assert q.continue_job("a", "{}", {"passes": True}) is None  # running: nothing to continue yet
    leases = [q.lease("w", 30), q.lease("w", 30)]
    assert [(x.index, x.pass_no, x.revision, x.state) for x in leases] == [(0, 1, 1, b"sa:0:0"), (1, 1, 1, b"sa:1:0")]
    assert not _pass(q, leases[0], more=False).job_done and _pass(q, leases[1], more=False).job_done
    kinds = [(e.kind, e.data.get("status")) for e in q.events("a", 0, 100) if e.kind != "tile"]
    assert kinds == [("state", "queued"), ("state", "running"), ("final", "done"), ("state", "running"),
                     ("final", "done")]


def _settle(q, lease, settled, more=False):
    # complete one (tile, pass) as a worker does: `settled` says the target the tile is settled at
    tag = f"{lease.job_id}:{lease.index}:{lease.pass_no}".encode()
    return q.complete(lease.lease_id, b"r" + tag, rays=1, samples=1, state=b"s" + tag, more=more, settled=settled)


def test_a_continue_leaves_the_tiles_settled_at_its_target_done(q):
    make(q, "a", 4, meta={"passes": True})
    # 0.1 + 0.2 is the double just above 0.3: the comparison with the target is exact on every backend
    settled = {0: 0.02, 1: 0.1 + 0.2, 2: None, 3: 0.3}
    for x in [q.lease("w", 30) for _ in range(4)]:
        _settle(q, x, settled[x.index])
    job = q.continue_job("a", '{"tighter": 1}', {"passes": True}, target=0.3)
    assert job.status == "running" and job.revision == 1 and job.tiles_done == 2
    leases = [q.lease("w", 30), q.lease("w", 30)]
    assert [(x.index, x.pass_no, x.revision, x.state) for x in leases] == [(1, 1, 1, b"sa:1:0"), (2, 1, 1, b"sa:2:0")]
    assert q.lease("w", 30) is None  # tiles 0 and 3 stay done: no pass of theirs is leased
    assert [(t.state, t.passes) for t in q.tiles("a")] == [("done", 1), ("leased", 1), ("leased", 1), ("done", 1)]
    assert q.tile_result("a", 0) == b"ra:0:0" and q.tile_state("a", 3) == b"sa:3:0"  # untouched
    assert not _settle(q, leases[0], 0.01).job_done and _settle(q, leases[1], 0.01).job_done
    assert q.get_job("a").tiles_done == 4 and [t.passes for t in q.tiles("a")] == [1, 2, 2, 1]
    # the same target again: every tile is settled at it, so the job is done with what it has, at once
    seq = q.events("a", 0, 1000)[-1].seq
    job = q.continue_job("a", '{"tighter": 1}', {"passes": True}, target=0.3)
    assert job.status == "done" and job.revision == 2 and job.tiles_done == 4 and job.finished_at is not None
    assert [(e.kind, e.data.get("status")) for e in q.events("a", seq, 100)] == [("state", "running"),
                                                                                 ("final", "done")]
    assert q.lease("w", 30) is None and q.tile_results("a")[0] == (0, b"ra:0:0")
    # no target (a larger max_spp): every tile is passed again
    job = q.continue_job("a", "{}", {"passes": True}, max_samples=64)
    assert job.status == "running" and job.tiles_done == 0
    assert sorted((x.index, x.pass_no) for x in [q.lease("w", 30) for _ in range(4)]) == [(0, 1), (1, 2), (2, 2),
                                                                                          (3, 1)]


def test_only_a_tiles_last_completion_says_it_is_settled(q, clock):
    # a tile that wanted more after saying it was settled, and that a time limit then ended, is no longer settled
    # at what it said before: a continue passes it again
    make(q, "a", 2, meta={"passes": True})
    for x in [q.lease("w", 30), q.lease("w", 30)]:
        _settle(q, x, 0.5)
    q.continue_job("a", "{}", {"passes": True}, target=0.1)
    first, second = q.lease("w", 30), q.lease("w", 30)
    assert _settle(q, first, None, more=True).accepted  # tile 0 waits for its next pass
    q.set_job_meta("a", "time_limit", 0.001)
    clock.advance(0.01)  # the time is up: tile 0 ends with the pass it has
    assert _settle(q, second, None, more=True).job_done
    job = q.continue_job("a", "{}", {"passes": True}, target=0.5)
    assert job.status == "running" and job.tiles_done == 0
    assert sorted(x.index for x in [q.lease("w", 30), q.lease("w", 30)]) == [0, 1]


def test_cancelling_a_job_of_passes_drops_its_waiting_passes(q):
    make(q, "a", 2, meta={"passes": True})
    for x in [q.lease("w", 30), q.lease("w", 30)]:
        _pass(q, x, more=True)
    q.cancel_job("a")
    assert q.lease("w", 30) is None and q.get_job("a").status == "cancelled"
    assert q.delete_job("a") and q.tile_state("a", 0) is None


def test_a_store_made_before_passes_opens_with_them(tmp_path):
    # the columns passes added, taken away again as a store from before them lacks them: opening it adds them
    import sqlite3

    path = tmp_path / "old.db"
    q = SQLiteQueue(path)
    make(q, "a", 2)
    q.close()
    db = sqlite3.connect(path)
    db.execute("DROP INDEX tiles_next")
    db.execute("CREATE INDEX tiles_pick ON tiles(priority DESC, job_seq, idx) WHERE state IN ('queued', 'leased')")
    for table, column in (("jobs", "revision"), ("jobs", "passes"), ("jobs", "stop_pass"), ("jobs", "limit_from"),
                          ("tiles", "pass")):
        db.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
    db.commit()
    db.close()
    q = SQLiteQueue(path)
    job = q.get_job("a")
    assert (job.revision, job.passes, job.stop_pass) == (0, 0, None)
    x = q.lease("w", 30)
    assert (x.index, x.pass_no) == (0, 0) and q.complete(x.lease_id, b"r", rays=1, samples=1).accepted
    names = {r[1] for r in q._db().execute("PRAGMA index_list(tiles)")}
    assert "tiles_next" in names and "tiles_pick" not in names


# ------------------------------------------------------------------ one record, one event of each kind

def _trace(q) -> dict:
    """Run one script of every job life (done, refined by passes and continued, failed by a worker's tile errors,
    failed by the API, cancelled) on `q`; return every job record and every event, with the values that are times
    replaced by their type (what the backends may differ in)."""
    import dataclasses

    make(q, "done", 2, name="done", batch_id="B", meta={"k": 1}, max_samples=64)
    make(q, "passes", 1, name=None, meta={"passes": True}, max_samples=16)
    make(q, "poison", 1, priority=-1)
    make(q, "failed", 1, priority=-2)
    make(q, "cancelled", 1, priority=-3)
    records = {"queued": dataclasses.asdict(q.get_job("done"))}
    a = q.lease("w", 30)
    records["running"] = dataclasses.asdict(q.get_job("done"))
    q.complete(a.lease_id, b"a", rays=7, samples=3, data={"render_seconds": 0.5, "batch": "w:1"})
    b = q.lease("w", 30)
    q.fail(b.lease_id, "ValueError: once")
    b = q.lease("w", 30)
    q.complete(b.lease_id, b"b", rays=5, samples=2)
    p = q.lease("w", 30)
    assert p.job_id == "passes"
    _pass(q, p, more=True)
    _pass(q, q.lease("w", 30), more=False)
    records["continued"] = dataclasses.asdict(q.continue_job("passes", "{}", {"passes": True, "time_limit": 9},
                                                             max_samples=32))
    _pass(q, q.lease("w", 30), more=False)
    for _ in range(3):
        q.fail(q.lease("w", 30).lease_id, "RuntimeError: always")
    q.fail_job("failed", "the API gave up")
    q.cancel_job("cancelled")
    for job_id in ("done", "passes", "poison", "failed", "cancelled"):
        records[job_id] = dataclasses.asdict(q.get_job(job_id))
    timed = {"created_at", "started_at", "finished_at", "limit_from", "elapsed"}

    def untimed(d: dict) -> dict:
        return {k: type(v).__name__ if k in timed else v for k, v in d.items()}

    events = {j: [(e.seq, e.kind, untimed(e.data)) for e in q.events(j, 0, 100)]
              for j in ("done", "passes", "poison", "failed", "cancelled")}
    return {"records": {k: untimed(v) for k, v in records.items()}, "events": events}


@pytest.fixture
def all_backends(request, tmp_path):
    from service.queue.redis import RedisQueue

    server = request.getfixturevalue("redis_server")
    qs = {"memory": MemoryQueue(max_attempts=3), "sqlite": SQLiteQueue(tmp_path / "q.db", max_attempts=3),
          "redis": RedisQueue(server.url, max_attempts=3, prefix=f"t{uuid.uuid4().hex[:12]}")}
    yield qs
    for q in qs.values():
        q.close()


def test_every_backend_writes_the_same_job_records_and_events(all_backends):
    from service.queue import base

    traces = {name: _trace(q) for name, q in all_backends.items()}
    memory = traces["memory"]
    for name in ("sqlite", "redis"):  # every key, every value but the times (and the times' types)
        assert traces[name]["records"] == memory["records"], name
        assert traces[name]["events"] == memory["events"], name
    # ... and they are base.py's definitions: the record's fields, and each event kind's keys
    for record in memory["records"].values():
        assert tuple(record) == base.JOB_FIELDS
    kinds = set()
    for events in memory["events"].values():
        for _, kind, data in events:
            if kind == "tile":
                expect = set(base.TILE_EVENT_FIELDS) | ({"render_seconds", "batch"} if data["index"] == 0 and
                                                        data["rays"] == 7 else set())
            elif kind == "final":
                expect = set(base.final_event("done", None, 0, 0, 0, 0))
            elif data["status"] == "queued":
                expect = set(base.queued_event(1))
            else:
                expect = set(base.running_event(*(() if "revision" not in data else (1,))))
            assert set(data) == expect, (kind, data)
            kinds.add((kind, data.get("status"), "revision" in data))
    assert kinds == {("state", "queued", False), ("state", "running", False), ("state", "running", True),
                     ("tile", None, False), ("final", "done", False), ("final", "failed", False),
                     ("final", "cancelled", False)}
    done = {e[1]: e[2] for e in memory["events"]["done"]}
    assert done["final"] == {"status": "done", "error": None, "tiles_done": 2, "tiles_total": 2, "rays": 12,
                             "samples": 5}
    assert memory["records"]["done"]["meta"] == {"k": 1} and memory["records"]["done"]["batch_id"] == "B"
    assert memory["records"]["continued"]["revision"] == 1 and memory["records"]["continued"]["limit_from"] == "float"
    assert memory["records"]["done"]["max_samples"] == 64 and memory["records"]["continued"]["max_samples"] == 32
    scales = [(d["pass"], d["max_samples"]) for _, kind, d in memory["events"]["passes"] if kind == "tile"]
    assert scales == [(0, 16), (1, 16), (2, 32)]  # a continue with a larger max_spp rescales the later tiles


def test_a_store_made_before_jobs_kept_max_samples_gives_each_job_its_scenes(tmp_path):
    # a store of the previous version: no max_samples column, the scale in the tile blobs.  Opening it keeps every
    # job (the queued one is still leased and rendered) and gives each the max_samples of its scene's sampling
    import json
    import sqlite3

    from renderer.scene import canonical_json, parse_scene

    def scene(sampling):
        return canonical_json(parse_scene({"objects": [], "sampling": sampling}))

    path = tmp_path / "old.db"
    q = SQLiteQueue(path)
    scenes = {"uniform": scene({"mode": "uniform", "spp": 9}), "adaptive": scene({"mode": "adaptive", "max_depth": 2}),
              "progressive": scene({"mode": "progressive", "max_spp": 128}), "odd": '{"sampling": {"mode": "x"}}'}
    for job_id, scene_json in scenes.items():
        q.create_job(job_id, NewJob(scene_json=scene_json, name=None, priority=0, width=8, height=8, tile_size=8,
                            tiles=_tiles(1), max_samples=0))
    x = q.lease("w", 30)
    assert q.complete(x.lease_id, b"r", rays=1, samples=1).accepted
    q.close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE jobs DROP COLUMN max_samples")
    # the oldest stores kept the scene in the job's row
    db.execute("UPDATE jobs SET scene_json = (SELECT scene_json FROM scenes WHERE job_id = 'adaptive') "
               "WHERE id = 'adaptive'")
    db.execute("DELETE FROM scenes WHERE job_id = 'adaptive'")
    db.commit()
    db.close()
    q = SQLiteQueue(path)
    assert {j: q.get_job(j).max_samples for j in scenes} == {"uniform": 9, "adaptive": 64, "progressive": 128,
                                                             "odd": 0}
    assert q.get_job("uniform").status == "done" and q.tile_results("uniform") == [(0, b"r")]
    leased = []
    while (x := q.lease("w", 30)) is not None:
        leased.append(x.job_id)
        assert q.complete(x.lease_id, b"r", rays=1, samples=1).accepted
    assert sorted(leased) == ["adaptive", "odd", "progressive"]
    tile = [e for e in q.events("progressive") if e.kind == "tile"][0]
    assert tile.data["max_samples"] == 128 and json.loads(q.get_scene_json("progressive"))["sampling"]["max_spp"] == 128
    q.close()


# ------------------------------------------------------------------ the service on each backend: continue


def _app(q, clock, request, tmp_path):
    # the API and an in-process worker on the backend `q` (their settings name it; the app takes the one given)
    from service.app import create_app
    from service.settings import Settings

    backend = {"broker": request.getfixturevalue("redis_server").url} if clock.backend == "redis" else \
        {"queue_backend": clock.backend}
    s = Settings(data_dir=tmp_path / "data", allowed_hosts="testserver", **backend)
    return s, create_app(s, queue=q)


def _progressive_scene(target, max_spp, w, h) -> dict:
    from svc_helpers import tiny_scene

    return tiny_scene(w, h, sampling={"mode": "progressive", "target_error": target, "max_spp": max_spp, "seed": 3})


def _render_all(s, q, leased=None) -> None:
    # render every tile the queue leases with one in-process worker; `leased` collects the indices it leased
    from service.worker import Worker

    w = Worker(s, queue=q)
    if leased is not None:
        inner = w.process_batch
        w.process_batch = lambda leases: (leased.extend(x.index for x in leases), inner(leases))
    while w.step():
        pass


def _rendered(c, s, q, scene) -> str:
    # a new job of `scene` (16-pixel tiles) posted through the API client `c` and rendered to the end; its id
    jid = c.post("/v1/jobs", json={"scene": scene, "tile_size": 16}).json()["id"]
    _render_all(s, q)
    return jid


def _exr_digest(c, job_id) -> str:
    # the SHA-256 of the job's image.exr as the API serves it
    import hashlib

    return hashlib.sha256(c.get(f"/v1/jobs/{job_id}/image.exr").content).hexdigest()


def _finals_written(q, job_id) -> None:
    # a shared backend's API writes a done job's final images in the background (service/app.py write_finals): a
    # continue waits until they are, or the stale images of the job before it could land after the continue
    # deleted them
    deadline = time.monotonic() + 60
    while job_id in q.pending_finals():
        assert time.monotonic() < deadline, "the API did not write the final images"
        time.sleep(0.01)


def _exact_film(q, job_id, scene):
    # the job's film is the one-shot render of `scene`, bit for bit
    import numpy as np

    from renderer.assets import AssetResolver
    from renderer.render import render
    from renderer.scene import parse_scene
    from service import results

    film, ref = results.assemble(q, q.get_job(job_id))[0], render(parse_scene(scene), AssetResolver())
    return all(np.array_equal(getattr(film, k), getattr(ref, k)) for k in ("rgb", "samples", "error"))


def test_a_continue_leases_only_the_tiles_it_changes_and_ends_with_the_tighter_render(q, clock, request, tmp_path):
    # a tile that no pixel of refines at the new target, and that shows no pixel capped anew, is settled at it: the
    # continue leaves it done (no pass that traces nothing, no result rewritten) and the image is still the render
    # at the tighter target; a continue that changes no tile is done at once
    import copy
    import hashlib

    from fastapi.testclient import TestClient

    from renderer.progressive import settled_at, tile_pixels, unpack_state

    scene = _progressive_scene(0.02, 16, 96, 64)
    tighter = copy.deepcopy(scene)
    tighter["sampling"]["target_error"] = 0.01
    s, app = _app(q, clock, request, tmp_path)
    with TestClient(app) as c:
        jid = _rendered(c, s, q, scene)
        tiles = q.tiles(jid)
        settled = {t.index: settled_at(unpack_state(q.tile_state(jid, t.index), tile_pixels(96, t)), 0.02, 16)
                   for t in tiles}
        before = {t.index: q.tile_result(jid, t.index) for t in tiles}
        stay = {i for i, v in settled.items() if v <= 0.01}
        assert 0 < len(stay) < len(tiles), settled  # the scene has both kinds of tile
        _finals_written(q, jid)
        r = c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.01})
        assert r.status_code == 202 and r.json()["progress"]["tiles_done"] == len(stay), r.text
        leased = []
        _render_all(s, q, leased)
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "done" and job["progress"]["tiles_done"] == len(tiles)
        assert stay.isdisjoint(leased) and set(leased) == set(settled) - stay  # every tile that changes, no other
        assert all(q.tile_result(jid, i) == before[i] for i in stay)
        continued = c.get(f"/v1/jobs/{jid}/image.exr").content
        assert _exr_digest(c, _rendered(c, s, q, tighter)) == hashlib.sha256(continued).hexdigest()
        # the same target again: every tile is settled at it, so the job is done with what it has, at once
        _finals_written(q, jid)
        seq = q.events(jid, 0, 100000)[-1].seq
        r = c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.01})
        assert r.status_code == 202 and r.json()["status"] == "done", r.text
        assert [e.kind for e in q.events(jid, seq, 100)] == ["state", "final"]
        assert q.lease("w", 30) is None
        assert _exr_digest(c, jid) == hashlib.sha256(continued).hexdigest()
    assert _exact_film(q, jid, tighter)


def test_a_continue_to_more_samples_passes_every_tile_again(q, clock, request, tmp_path):
    # a larger max_spp may refine any pixel that had reached the old one: no tile is left as it is
    import copy

    from fastapi.testclient import TestClient

    scene = _progressive_scene(0.01, 4, 64, 48)
    more = copy.deepcopy(scene)
    more["sampling"]["max_spp"] = 16
    s, app = _app(q, clock, request, tmp_path)
    with TestClient(app) as c:
        jid = _rendered(c, s, q, scene)
        _finals_written(q, jid)
        r = c.post(f"/v1/jobs/{jid}/continue", json={"max_spp": 16})
        assert r.status_code == 202 and r.json()["progress"]["tiles_done"] == 0, r.text
        leased = []
        _render_all(s, q, leased)
        assert c.get(f"/v1/jobs/{jid}").json()["status"] == "done"
        assert sorted(set(leased)) == [t.index for t in q.tiles(jid)]
    assert _exact_film(q, jid, more)


def test_final_images_of_a_job_read_before_a_continue_are_not_written_and_done_images_revalidate(q, clock, request,
                                                                                                  tmp_path):
    # a writer of the final images (the API's background writer, a worker denoising, a GET) that read the job done
    # before a continue must not put the old images back after the continue deleted them: they would be served as
    # the continued job's.  And a continuable job's done image is revalidated by caches, not kept as immutable
    import copy
    import hashlib

    from fastapi.testclient import TestClient

    from service import results

    scene = _progressive_scene(0.02, 16, 64, 48)
    tighter = copy.deepcopy(scene)
    tighter["sampling"]["target_error"] = 0.005
    s, app = _app(q, clock, request, tmp_path)
    with TestClient(app) as c:
        jid = _rendered(c, s, q, scene)
        _finals_written(q, jid)
        loose = c.get(f"/v1/jobs/{jid}/image.exr")
        assert loose.headers["cache-control"] == "no-cache"
        again = c.get(f"/v1/jobs/{jid}/image.exr", headers={"If-None-Match": loose.headers["etag"]})
        assert again.status_code == 304 and again.content == b""  # revalidated: still the image, not sent again
        read_before = q.get_job(jid)
        assert c.post(f"/v1/jobs/{jid}/continue", json={"target_error": 0.005}).status_code == 202
        with pytest.raises(results.ResultsStale):
            results.ensure_final(q, read_before, s.results_dir)
        assert not (results.job_dir(s.results_dir, jid) / "image.exr").exists()
        _render_all(s, q)
        revalidated = c.get(f"/v1/jobs/{jid}/image.exr", headers={"If-None-Match": loose.headers["etag"]})
        assert revalidated.status_code == 200  # the continued image is a new one to a cache
        continued = c.get(f"/v1/jobs/{jid}/image.exr").content
        assert continued != loose.content and revalidated.content == continued
        assert _exr_digest(c, _rendered(c, s, q, tighter)) == hashlib.sha256(continued).hexdigest()
        uniform = c.post("/v1/jobs", json={"scene": {**scene, "sampling": {"mode": "uniform", "spp": 1}},
                                           "tile_size": 16}).json()["id"]
        _render_all(s, q)
        assert c.get(f"/v1/jobs/{uniform}/image.png").headers["cache-control"] == "max-age=31536000, immutable"


def test_idle_workers_polling_an_idle_redis_store_write_nothing(redis_server):
    # as the SQLite store: with persistence on, each idle poll's write would reach the disk
    from service.queue.redis import RedisQueue

    q = RedisQueue(redis_server.url, max_attempts=3, prefix=f"t{uuid.uuid4().hex[:12]}")
    try:
        make(q, "a", 1)
        l = q.lease("w", 30)
        assert q.complete(l.lease_id, b"r", rays=1, samples=1).job_done
        assert q.lease("w", 30) is None  # (the first poll drops the priority band the job emptied)
        before = {k: q.r.dump(k) for k in q.r.scan_iter(match=q.prefix + "*")}
        for _ in range(20):
            assert q.lease("w", 30) is None and q.lease_more("w", 30, "a", 2) == []
        assert {k: q.r.dump(k) for k in q.r.scan_iter(match=q.prefix + "*")} == before
        heard = float(q.r.get(q._k("heard")))
        make(q, "b", 1)  # work again: a lease taken now is heard from as before
        assert q.lease("w", 30) is not None and float(q.r.get(q._k("heard"))) > heard
    finally:
        q.close()


def test_idle_workers_polling_an_idle_sqlite_store_write_nothing(tmp_path):
    # a service left running with nothing to do: its workers poll for leases day and night, and none of those polls
    # may commit a change (each used to write a page to the log, which a checkpoint then copied again)
    import sqlite3

    q = SQLiteQueue(tmp_path / "q.db", max_attempts=3)
    make(q, "a", 1)
    l = q.lease("w", 30)
    assert q.complete(l.lease_id, b"r", rays=1, samples=1).job_done
    watcher = sqlite3.connect(tmp_path / "q.db")
    version = watcher.execute("PRAGMA data_version").fetchone()[0]
    for _ in range(20):
        assert q.lease("w", 30) is None and q.lease_more("w", 30, "a", 2) == []
    assert watcher.execute("PRAGMA data_version").fetchone()[0] == version
    make(q, "b", 1)  # work again: the store changes, and a lease taken now is heard from as before
    assert watcher.execute("PRAGMA data_version").fetchone()[0] != version
    assert q.lease("w", 30) is not None
