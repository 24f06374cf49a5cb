"""renderer/workers.py: batches shared between the calling process and its worker processes."""

import os
import time

import numpy as np
import pytest

import renderer.accel as accel
import renderer.render as R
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
    # Replace renderer.render.render_tiles (which the children inherit): `before(pid, parent_pid)`
    # runs first in every call.
    parent = os.getpid()
    real = R.render_tiles

    def wrapped(compiled, tiles, *args, **kwargs):
        before(os.getpid(), parent)
        return real(compiled, tiles, *args, **kwargs)

    monkeypatch.setattr(R, "render_tiles", wrapped)


def test_the_parent_renders_beside_its_child(forking, alone, tmp_path):
    log = tmp_path / "pids"

    def note(pid, parent):
        time.sleep(0.01)  # batches long enough that the child, however late it starts, gets some
        with open(log, "a") as f:
            f.write(f"{pid}\n")

    patch_render_tiles(forking, note)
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
    log = tmp_path / "pids"

    def note(pid, parent):
        time.sleep(0.01)  # batches long enough that the worker, however late it starts, gets some
        if pid != parent:
            with open(log, "a") as f:
                f.write(f"{pid}\n")

    patch_render_tiles(forking, note)
    forking.setattr(W, "IDLE_SECONDS", 1.0)
    first = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    second = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(first.rgb, second.rgb) and np.array_equal(second.rgb, alone.rgb)
    assert len(set(log.read_text().split())) == 1  # the same worker rendered for both
    (worker, _), = W._POOL.workers
    worker.join(10)
    assert not worker.is_alive()  # it ended, idle
    log.unlink()
    third = render(parse_scene(DOC), tile_size=8, workers=2, batch_samples=200)
    assert np.array_equal(third.rgb, alone.rgb)
    assert int(log.read_text().split()[0]) != worker.pid  # a new one took its place


def test_renders_in_two_threads_at_once_each_get_workers(forking, alone, tmp_path):
    import threading

    log = tmp_path / "pids"

    def slow(pid, parent):  # every batch takes a while, so the two renders overlap
        time.sleep(0.02)
        if pid != parent:
            with open(log, "a") as f:
                f.write(f"{pid}\n")

    patch_render_tiles(forking, slow)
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
    assert len(set(log.read_text().split())) == 2  # the shared pool's worker and the other render's own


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
