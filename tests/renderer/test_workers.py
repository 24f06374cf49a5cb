"""renderer/workers.py: batches shared between the calling process and its worker processes."""

import os
import time

import numpy as np
import pytest

import renderer.accel as accel
import renderer.render as R
import renderer.tilerender as T
import renderer.workers as W
from renderer.render import render
from renderer.scene import parse_scene

from .helpers import scene_doc

DOC = scene_doc(image={"width": 48, "height": 36}, sampling={"mode": "uniform", "spp": 2, "seed": 3})


@pytest.fixture
def forking(monkeypatch):
    # Fresh workers forked from this process whatever it has done before (the scene here has no
    # mesh, so no worker touches an inherited Embree); they inherit the test's patches.
    W.shutdown()
    monkeypatch.setattr(accel, "embree_started", lambda: False)
    yield monkeypatch
    W.shutdown()


@pytest.fixture(scope="module")
def alone():
    return render(parse_scene(DOC), tile_size=8)


def patch_render_tiles(monkeypatch, before):
    # Replace render_tiles (which the children inherit) where renderer/workers.py and renderer.render.render
    # take it from: `before(pid, parent_pid)` runs first in every call.
    parent = os.getpid()
    real = T.render_tiles

    def wrapped(compiled, tiles, *args, **kwargs):
        before(os.getpid(), parent)
        return real(compiled, tiles, *args, **kwargs)

    monkeypatch.setattr(T, "render_tiles", wrapped)
    monkeypatch.setattr(R, "render_tiles", wrapped)


class Claims:
    """Who renders the batches: every process appends its pid to a file before each batch (the parent
    only when `parent_too`), and the parent holds its batches until `workers` different worker pids have
    written since `expect` was last called, however late the workers start: so each render's workers are
    seen to take some of its batches, with no sleep racing their start-up."""

    def __init__(self, path, parent_too: bool = False):
        self.path = path
        self.parent_too = parent_too
        self.seen = 0  # worker lines in the file when `expect` was called
        self.want = 1
        self.worker_idle_seconds = None  # set: workers forked from now on take it as their IDLE_SECONDS

    def worker_pids(self, parent: int | None = None) -> list[int]:
        text = self.path.read_text() if self.path.exists() else ""
        pids = [int(line) for line in text.splitlines(keepends=True) if line.endswith("\n")]  # whole lines
        return [p for p in pids if p != (parent or os.getpid())]

    def expect(self, workers: int = 1) -> None:
        # (in the parent) the next render must see `workers` distinct worker pids write
        self.seen, self.want = len(self.worker_pids()), workers

    def __call__(self, pid: int, parent: int) -> None:
        if pid != parent and self.worker_idle_seconds is not None:
            W.IDLE_SECONDS = self.worker_idle_seconds  # in the worker: from its next wait for a render on
        if pid != parent or self.parent_too:
            with open(self.path, "a") as f:
                f.write(f"{pid}\n")
        if pid == parent:
            deadline = time.monotonic() + 120
            while len(set(self.worker_pids(parent)[self.seen:])) < self.want and time.monotonic() < deadline:
                time.sleep(0.005)


def test_the_parent_renders_beside_its_child(forking, alone, tmp_path):
    log = tmp_path / "pids"
    patch_render_tiles(forking, Claims(log, parent_too=True))
    f = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(f.rgb, alone.rgb) and np.array_equal(f.samples, alone.samples)
    assert f.done.all() and f.stats["camera"] == alone.stats["camera"]
    pids = [int(p) for p in log.read_text().split()]
    counts = {pid: pids.count(pid) for pid in pids}
    assert len(counts) == 2 and os.getpid() in counts  # two workers in all: this process and one child
    cs = R.get_compiled(parse_scene(DOC), R.AssetResolver())
    assert len(pids) == len(R.plan_batches(cs, R.split_tiles(48, 36, 8), 2, 200))  # every batch once


def test_children_that_die_lose_no_batch(forking, alone):
    patch_render_tiles(forking, lambda pid, parent: pid != parent and os._exit(3))  # children die on their first claim
    done = []
    f = render(parse_scene(DOC), tile_size=8, workers=3, batch_samples=200,
               progress=lambda result, n, total: done.append(result.tile.index))
    assert np.array_equal(f.rgb, alone.rgb) and np.array_equal(f.samples, alone.samples)
    assert sorted(done) == list(range(len(done))) and f.done.all()  # every tile exactly once


def test_a_child_exception_reaches_the_caller(forking):
    def fail(pid, parent):
        if pid != parent:
            raise ValueError(f"batch failed in {pid}")

    patch_render_tiles(forking, fail)
    with pytest.raises(ValueError, match="batch failed in"):
        render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)


def test_workers_outlive_a_render_and_end_when_idle(forking, alone, tmp_path):
    claims = Claims(tmp_path / "pids")
    patch_render_tiles(forking, claims)
    # (the default IDLE_SECONDS: however slow this machine is between the two renders, the worker waits)
    first = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    claims.expect()
    second = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(first.rgb, second.rgb) and np.array_equal(second.rgb, alone.rgb)
    assert len(set(claims.worker_pids())) == 1  # the same worker rendered for both
    W.shutdown()
    # a worker given a short idle time once it has rendered (so it cannot end before its first render
    # reaches it) ends by itself after a render, when no other comes
    claims.worker_idle_seconds = 1.0
    claims.expect()
    third = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    (worker, _), = W._POOL.workers
    assert worker.pid == claims.worker_pids()[-1]
    worker.join(60)
    assert not worker.is_alive()  # it ended, idle
    claims.expect()
    fourth = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(third.rgb, alone.rgb) and np.array_equal(fourth.rgb, alone.rgb)
    assert claims.worker_pids()[-1] not in (worker.pid, claims.worker_pids()[0])  # a new one took its place


def test_renders_in_two_threads_at_once_each_get_workers(forking, alone, tmp_path):
    import threading

    # each render's caller holds its batches until two workers have rendered some: the two renders overlap,
    # so the second finds the shared pool busy and starts a worker of its own
    claims = Claims(tmp_path / "pids")
    claims.expect(workers=2)
    patch_render_tiles(forking, claims)
    films, errors = [None, None], []

    def run(slot):
        try:
            films[slot] = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(slot,)) for slot in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and all(f is not None for f in films)
    for f in films:
        assert np.array_equal(f.rgb, alone.rgb) and np.array_equal(f.samples, alone.samples)
    assert len(set(claims.worker_pids())) == 2  # the shared pool's worker and the other render's own


def test_a_forked_process_neither_uses_nor_ends_its_parents_workers(forking, alone):
    render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    (worker, _), = W._POOL.workers
    pid = os.fork()
    if pid == 0:  # the child: render with workers of its own, end them, exit without pytest's cleanup
        code = 3
        try:
            f = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
            own = [p.pid for p, _ in W._POOL.workers]
            W.shutdown()
            code = 0 if (np.array_equal(f.rgb, alone.rgb) and own and worker.pid not in own) else 4
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    assert worker.is_alive()  # the child's shutdown ended only its own workers
    f = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(f.rgb, alone.rgb) and W._POOL.workers[0][0].pid == worker.pid


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_each_batch_reports_what_the_estimator_measures(forking, alone, tmp_path, workers):
    # render(on_batch=...) gets one renderer.eta.Batch per batch: its own pixels and samples, timed where it ran,
    # named by the process that rendered it
    claims = Claims(tmp_path / "pids")
    patch_render_tiles(forking, claims)
    claims.expect(workers - 1)  # every worker process takes a batch (the parent waits for them)
    records, given = [], []
    start = time.monotonic()
    f = render(parse_scene(DOC), tile_size=8, workers=workers, batch_samples=200,
               on_batch=lambda b, results: records.append(b) or given.append(results))
    end = time.monotonic()
    assert np.array_equal(f.rgb, alone.rgb)
    cs = R.get_compiled(parse_scene(DOC), R.AssetResolver())
    tiles = R.split_tiles(48, 36, 8)
    assert len(records) == len(R.plan_batches(cs, tiles, workers, 200))  # one per batch
    assert sum(b.pixels for b in records) == 48 * 36 and sum(b.tiles for b in records) == len(tiles)
    assert [b.tiles for b in records] == [len(rs) for rs in given]  # each with its own tiles
    assert [b.pixels for b in records] == [sum(r.tile.width * r.tile.height for r in rs) for rs in given]
    assert sorted(r.tile.index for rs in given for r in rs) == list(range(len(tiles)))
    assert all(b.seconds > 0 and start <= b.end <= end for b in records)
    assert sum(b.first_samples for b in records) == 48 * 36 * 2 and all(b.samples == 0 for b in records)  # uniform
    ids = {b.worker for b in records}
    assert str(os.getpid()) in ids and ids - {str(os.getpid())} == {str(p) for p in claims.worker_pids()}
    assert len(ids) == workers


def test_a_progressive_batch_counts_its_refinement_samples(alone):
    doc = dict(DOC, sampling={"mode": "progressive", "min_spp": 2, "max_spp": 16, "target_error": 0.01, "seed": 3})
    records = []
    f = render(parse_scene(doc), tile_size=8, batch_samples=400, on_batch=lambda b, results: records.append(b))
    assert sum(b.first_samples for b in records) == 48 * 36 * 2
    assert sum(b.first_samples + b.samples for b in records) == int(f.samples.sum())
    assert sum(b.samples for b in records) > 0  # some pixels were refined
