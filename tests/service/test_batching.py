"""Batches of tiles (service/worker.py): the same bits as one tile per render call, on every local backend."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service import results
from service.app import create_app
from service.settings import Settings
from renderer.stats import first_pass_samples
from service.worker import Worker
from svc_helpers import tiny_scene


def _render_job(tmp_path, backend: str, scene: dict, tile_size: int, job: dict | None = None, **settings):
    # submit `scene` (with the `job` options) through the API, render it with an in-process worker;
    # return (film, top, worker, {tile index: TileResult})
    from service import tileblob

    s = Settings(data_dir=tmp_path, queue_backend=backend, allowed_hosts="testserver", **settings)
    app = create_app(s)
    with TestClient(app) as c:
        r = c.post("/v1/jobs", json={"scene": scene, "tile_size": tile_size, **(job or {})})
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        q = app.state.queue
        w = Worker(s, queue=q)
        while w.step():
            pass
        job = q.get_job(jid)
        assert job.status == "done" and job.tiles_done == job.tiles_total
        assert sorted(i for i, _ in q.tile_results(jid)) == list(range(job.tiles_total))
        film, top = results.assemble(q, job)
        events = [e for e in q.events(jid, 0, 10000) if e.kind == "tile"]
        assert sorted(e.data["index"] for e in events) == list(range(job.tiles_total))  # each tile once
        tiles = {i: tileblob.unpack(b) for i, b in q.tile_results(jid)}
    return film, top, w, tiles


@pytest.mark.parametrize("backend", ["memory", "sqlite"])
@pytest.mark.parametrize("sampling", [{"mode": "uniform", "spp": 1, "seed": 3},
                                      {"mode": "adaptive", "max_depth": 2, "seed": 7}])
def test_default_batching_is_bit_identical_to_one_tile_at_a_time(tmp_path, backend, sampling):
    scene = tiny_scene(92, 60, sampling=sampling)  # 12 x 8 tiles: the last column and row 4 px wide
    one, top1, w1, _ = _render_job(tmp_path / "one", backend, scene, 8, batch_tiles=1)
    # the default batch, made small enough here that this little job needs several batches
    per_pixel = 1 if sampling["mode"] == "uniform" else 4
    many, top2, w2, _ = _render_job(tmp_path / "many", backend, scene, 8, batch_samples=64 * per_pixel * 6)
    assert w1.batches_rendered == 96 and w2.batches_rendered < 96 / 4 and w2.tiles_rendered == 96
    assert np.array_equal(one.rgb, many.rgb) and np.array_equal(one.samples, many.samples)
    assert np.array_equal(one.capped, many.capped) and top1 == top2


def test_batched_aov_jobs_carry_the_same_aovs(tmp_path):
    # a job that asks for AOVs: batched tiles carry exactly the AOVs of tiles rendered one at a time
    scene = tiny_scene(64, 32, sampling={"mode": "uniform", "spp": 2, "seed": 1})
    _, _, w1, one = _render_job(tmp_path / "one", "memory", scene, 8, {"aovs": True}, batch_tiles=1)
    _, _, w2, many = _render_job(tmp_path / "many", "memory", scene, 8, {"aovs": True})
    assert w1.batches_rendered == 32 and w2.batches_rendered < 32
    assert sorted(one) == sorted(many) == list(range(32))
    for i, a in one.items():
        b = many[i]
        assert a.aovs and sorted(a.aovs) == sorted(b.aovs), i
        for k in a.aovs:
            assert np.array_equal(a.aovs[k], b.aovs[k]), (i, k)
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.samples, b.samples)


def test_first_pass_samples_is_the_work_of_a_pixel():
    from renderer.scene import parse_scene

    def fp(sampling):
        return first_pass_samples(parse_scene(tiny_scene(8, 8, sampling=sampling)).sampling)

    assert fp({"mode": "uniform", "spp": 9}) == 9 and fp({"mode": "adaptive"}) == 4
    assert fp({"mode": "progressive", "spp": 16}) == 1 and fp({"mode": "progressive", "min_spp": 4}) == 4


def test_batch_samples_default_is_the_renderers_wavefront():
    from renderer.render import WAVEFRONT_SAMPLES

    assert Settings().batch_samples == WAVEFRONT_SAMPLES and Settings().batch_tiles > 1


def _batch_sizes(tmp_path, width: int, height: int, tile_size: int, **settings) -> list[int]:
    # submit a uniform 1-spp job, render it with one in-process worker (fake renderer); return its batches' sizes
    from service.rendering import fake_render

    s = Settings(data_dir=tmp_path, queue_backend="memory", allowed_hosts="testserver", **settings)
    app = create_app(s)
    with TestClient(app) as c:
        r = c.post("/v1/jobs", json={"scene": tiny_scene(width, height, sampling={"mode": "uniform", "spp": 1}),
                                     "tile_size": tile_size})
        assert r.status_code == 202, r.text
        w = Worker(s, queue=app.state.queue, render_fn=fake_render)
        sizes = []
        while n := w.step():
            sizes.append(n)
        assert app.state.queue.get_job(r.json()["id"]).status == "done"
    return sizes


def test_a_small_job_is_shared_by_two_workers_and_a_large_one_starts_with_a_small_batch(tmp_path):
    # a job with less first-pass work than one batch: two batches of half the job each, so that two idle
    # workers render it side by side (one worker here takes both halves in turn)
    assert _batch_sizes(tmp_path / "small", 64, 32, 8, batch_samples=4096) == [16, 16]
    # a larger job: this worker's first batch is 1/16 of a batch's work (a first tile soon), the rest full
    # batches of 4096 samples = 64 tiles of 8x8 pixels, and never more than half the job's tiles
    sizes = _batch_sizes(tmp_path / "large", 128, 128, 8, batch_samples=4096)
    assert sizes[0] == 4 and sizes[1:] == [64, 64, 64, 60], sizes


def test_refinement_passes_batch_more_tiles_unless_the_job_has_a_time_limit(tmp_path):
    # a refinement round runs over its whole batch: a worker gathers more tiles into a refinement pass than into a
    # first pass, except for a job with a time limit, whose pass in flight at the limit must end soon after it; the
    # image is the same either way
    def run(name, **job):
        s = Settings(data_dir=tmp_path / name, queue_backend="memory", allowed_hosts="testserver", batch_samples=512)
        app = create_app(s)
        scene = tiny_scene(64, 64, sampling={"mode": "progressive", "target_error": 0.004, "max_spp": 32, "seed": 3})
        with TestClient(app) as c:
            r = c.post("/v1/jobs", json={"scene": scene, "tile_size": 8, **job})
            assert r.status_code == 202, r.text
            jid = r.json()["id"]
            w = Worker(s, queue=app.state.queue)
            sizes, real = [], w.process_batch
            w.process_batch = lambda leases: sizes.append((leases[0].pass_no, len(leases))) or real(leases)
            while w.step():
                pass
            assert app.state.queue.get_job(jid).status == "done"
            png = c.get(f"/v1/jobs/{jid}/image.png").content
        return max(n for p, n in sizes if p >= 2), png

    plain, png = run("plain")
    limited, png_limited = run("limited", time_limit=3600)
    assert plain > limited and png == png_limited
