"""Redis backend specifics beyond the conformance suite: stream bookkeeping, ordering of re-queued tiles, TTLs,
assets through the broker, and survival of a Redis restart (AOF)."""

from __future__ import annotations

import time
import uuid

import pytest

from service.queue import NewJob
from service.queue.redis import BrokerUnavailable, RedisQueue
from service.settings import Settings


def _tiles(n):
    return [{"index": i, "x0": i * 8, "y0": 0, "x1": i * 8 + 8, "y1": 8} for i in range(n)]


@pytest.fixture
def q(redis_server, tmp_path):
    backend = RedisQueue(redis_server.url, max_attempts=3, prefix=f"t{uuid.uuid4().hex[:12]}", ttl=100)
    yield backend
    backend.close()


def make(q, job_id, n=2, priority=0, scene_json="{}"):
    return q.create_job(job_id, NewJob(scene_json=scene_json, name=job_id, priority=priority, width=8 * n, height=8,
                               tile_size=8, tiles=_tiles(n)))


def test_requeued_tiles_keep_their_place(q):
    make(q, "a", 2)
    make(q, "b", 2)
    la0 = q.lease("w", 30)
    la1 = q.lease("w", 30)
    q.release(la1.lease_id)      # a/1 goes back: it must come before b/0 and b/1 (job order, then index)
    q.fail(la0.lease_id, "boom")  # a/0 too, and before a/1
    order = [(l.job_id, l.index, l.attempts) for l in (q.lease("w", 30) for _ in range(4))]
    assert order == [("a", 0, 2), ("a", 1, 1), ("b", 0, 1), ("b", 1, 1)]
    make(q, "hi", 1, priority=3)
    assert q.lease("w", 30).job_id == "hi"


def test_expired_higher_priority_tile_beats_new_lower_tiles(q):
    make(q, "hi", 1, priority=2)
    make(q, "lo", 3, priority=0)
    q.lease("w1", 0.05)
    time.sleep(0.1)
    l = q.lease("w2", 30)
    assert (l.job_id, l.index, l.attempts) == ("hi", 0, 2)


def test_stream_bookkeeping(q):
    make(q, "a", 3)
    l = q.lease("w1", 30)
    key = q._k("q", "0")
    pend = q.r.xpending_range(key, "tessera", "-", "+", 10)
    assert [(p["consumer"], p["times_delivered"]) for p in pend] == [(b"w1", 1)]
    q.complete(l.lease_id, b"x", rays=1, samples=1)
    assert q.r.xlen(key) == 2 and q.r.xpending(key, "tessera")["pending"] == 0  # acked and deleted
    l = q.lease("w1", 0.01)
    time.sleep(0.03)
    l2 = q.lease("w2", 30)  # the expired entry is claimed by w2, delivery count = attempts
    pend = q.r.xpending_range(key, "tessera", "-", "+", 10)
    assert l2.index == l.index and [(p["consumer"], p["times_delivered"]) for p in pend] == [(b"w2", 2)]
    q.cancel_job("a")
    assert q.r.xlen(key) == 0 and q.r.xpending(key, "tessera")["pending"] == 0
    assert q.lease("w", 30) is None and q.r.zcard(q._k("prios")) == 0  # the empty priority level is dropped
    assert 0 < q.r.ttl(q._k("tiles", "a")) <= 100  # a cancelled job's intermediate data expires
    assert q.queued_tiles() == 0 and q.lease_owners() == []


def test_event_log_is_a_stream_with_seq_ids(q):
    make(q, "a", 1)
    l = q.lease("w", 30)
    q.complete(l.lease_id, b"x", rays=3, samples=2, data={"render_seconds": 0.5})
    ids = [eid for eid, _ in q.r.xrange(q._k("ev", "a"))]
    assert ids == [b"1-0", b"2-0", b"3-0", b"4-0"]
    assert [e.kind for e in q.events("a", 2)] == ["tile", "final"]
    assert q.pending_finals() == ["a"]
    q.finalized("a")
    assert q.pending_finals() == [] and 0 < q.r.ttl(q._k("result", "a", "0")) <= 100 and q.r.ttl(q._k("ev", "a")) == -1


def test_a_done_progressive_jobs_tile_states_expire_with_its_tiles(q):
    # the states a continue refines from are as large as the tiles' results: kept past the tile records (which a
    # continue needs too) they would only fill the broker
    q.create_job("p", NewJob(scene_json="{}", name="p", priority=0, width=8, height=8, tile_size=8, tiles=_tiles(1),
                             meta={"passes": True}))
    x = q.lease("w", 30)
    q.complete(x.lease_id, b"r", rays=1, samples=1, state=b"state")
    assert q.get_job("p").status == "done" and q.r.ttl(q._k("state", "p", "0")) == -1  # kept until the images are written
    q.finalized("p")
    assert 0 < q.r.ttl(q._k("state", "p", "0")) <= 100 and 0 < q.r.ttl(q._k("tiles", "p")) <= 100


def test_a_lost_leases_completion_leaves_nothing_staged_and_the_tile_as_its_new_holder_stored_it(q):
    # a completion SETs its blobs under its lease's stage keys for the script to move into place: a refused one
    # must not leave them behind, nor touch the tile
    q.create_job("p", NewJob(scene_json="{}", name="p", priority=0, width=8, height=8, tile_size=8, tiles=_tiles(1),
                             meta={"passes": True}))
    stale = q.lease("w1", 0.05)
    deadline = time.monotonic() + 10
    while (fresh := q.lease("w2", 30)) is None:  # the first lease expires (Redis' clock): w2 takes the tile
        assert time.monotonic() < deadline
    assert fresh.index == stale.index
    assert q.complete(fresh.lease_id, b"new", rays=1, samples=1, state=b"new state", more=True).accepted
    assert not q.complete(stale.lease_id, b"old", rays=1, samples=1, state=b"old state").accepted
    assert q.tile_result("p", 0) == b"new" and q.tile_state("p", 0) == b"new state"
    assert not list(q.r.scan_iter(q._k("stage", "*")))


def test_a_job_whose_tiles_an_earlier_version_stored_in_hashes_reads_continues_and_expires(q):
    # an earlier version kept a job's tile results and states in one hash each (res:<id>, st:<id>): a job it
    # accepted reads back, continues and expires after an upgrade as one stored in the current layout does
    q.create_job("p", NewJob(scene_json="{}", name="p", priority=0, width=16, height=8, tile_size=8, tiles=_tiles(2),
                             meta={"passes": True}))
    first = q.lease("w", 30)
    q.complete(first.lease_id, b"r0", rays=1, samples=1, state=b"s0")
    for kind, old in (("result", "res"), ("state", "st")):  # tile 0 as the earlier version stored it
        key = q._k(kind, "p", "0")
        q.r.hset(q._k(old, "p"), 0, q.r.get(key))
        q.r.delete(key)
    second = q.lease("w", 30)
    assert q.complete(second.lease_id, b"r1", rays=1, samples=1, state=b"s1").job_done
    assert q.tile_results("p") == [(0, b"r0"), (1, b"r1")]
    assert (q.tile_result("p", 0), q.tile_state("p", 0), q.tile_state("p", 1)) == (b"r0", b"s0", b"s1")
    q.finalized("p")  # its images written: the tile data expires, unless the job is continued
    kept = (q._k("res", "p"), q._k("st", "p"), q._k("result", "p", "1"), q._k("state", "p", "1"))
    assert all(0 < q.r.ttl(key) <= 100 for key in kept)
    assert q.continue_job("p", "{}", {"passes": True}) is not None  # every tile's state found, in either layout
    assert [q.r.ttl(key) for key in kept] == [-1] * 4  # running again: none of it expires
    for x in (q.lease("w", 30), q.lease("w", 30)):
        q.complete(x.lease_id, b"r%d again" % x.index, rays=1, samples=1, state=b"s")
    assert q.tile_results("p") == [(0, b"r0 again"), (1, b"r1 again")]  # the pass stored since wins
    q.finalized("p")
    for key in (q._k("res", "p"), q._k("st", "p"), q._k("result", "p", "1"), q._k("state", "p", "0")):
        assert 0 < q.r.ttl(key) <= 100, key
    q.r.delete(q._k("state", "p", "1"))
    assert q.continue_job("p", "{}", {"passes": True}) is None  # a tile's state expired: it cannot continue


def test_assets_travel_through_the_broker(q, tmp_path, redis_server):
    data = b"\x89PNG\r\n\x1a\n fake texture bytes"
    api_side = q.asset_store(tmp_path / "assets")
    aid = api_side.put(data)
    api_side.publish([aid])  # what the API does when it queues a job using the asset
    other = RedisQueue(redis_server.url, prefix=q.prefix)
    worker_side = other.asset_store(tmp_path / "elsewhere")
    assert worker_side.path(aid) is None
    assert worker_side.fetch([aid, "sha256:" + "0" * 64]) == ["sha256:" + "0" * 64]
    assert worker_side.path(aid).read_bytes() == data
    other.close()


def test_survives_a_redis_restart(q, redis_server):
    make(q, "a", 3)
    l = q.lease("w", 30)
    redis_server.restart()  # SIGKILL + restart: AOF with fsync always keeps everything
    assert q.complete(l.lease_id, b"x", rays=1, samples=1).accepted  # the client reconnects by itself
    assert q.get_job("a").tiles_done == 1 and q.lease("w", 30).index == 1


def test_broker_url_selects_backend_and_unreachable_is_clear(tmp_path):
    s = Settings(broker="redis://127.0.0.1:1/0", data_dir=tmp_path)
    assert s.queue_backend == "redis"
    assert Settings(data_dir=tmp_path).queue_backend == "sqlite"
    with pytest.raises(ValueError):
        Settings(broker="amqp://x")
    t0 = time.monotonic()
    with pytest.raises(BrokerUnavailable, match="cannot reach the Redis broker at redis://127.0.0.1:1/0"):
        RedisQueue("redis://127.0.0.1:1/0?prefix=x", connect_timeout=0.5)
    assert time.monotonic() - t0 < 60  # it gives up (a hang guard with room for a loaded machine)
    try:
        RedisQueue("redis://:secret@127.0.0.1:1/0", connect_timeout=0)
    except BrokerUnavailable as exc:
        assert "secret" not in str(exc)
