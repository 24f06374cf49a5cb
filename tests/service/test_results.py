"""Final images: built once from stored tiles, and a clear error when those tiles are gone."""

from __future__ import annotations

import pytest

from service import results
from service.queue.base import JobRecord


class _NoTiles:
    """A queue whose tile results have expired (as a Redis TTL can do)."""

    def tile_results(self, job_id):
        return []


def _job():
    return JobRecord(id="j1", name=None, status="done", priority=0, seq=1, created_at=0.0, started_at=0.0,
                     finished_at=1.0, width=8, height=8, tile_size=8, tiles_total=1, tiles_done=1, rays=0,
                     samples=0, error=None, batch_id=None)


def test_done_job_without_stored_tiles_is_an_error_not_a_black_image(tmp_path):
    with pytest.raises(results.ResultsGone, match="j1"):
        results.ensure_final(_NoTiles(), _job(), tmp_path)
    assert not (tmp_path / "j1").exists()


def test_a_job_deleted_while_its_images_are_written_is_results_gone_not_a_traceback(tmp_path, monkeypatch):
    # what a delete does meanwhile: the job leaves the store and its folder is removed under the writer
    import contextlib
    import shutil

    import numpy as np

    from renderer.tiles import Tile, TileResult
    from service import tileblob

    tile = Tile(0, 0, 0, 8, 8)
    blob = tileblob.pack(TileResult(tile, np.zeros((8, 8, 3), np.float32), np.ones((8, 8), np.int32),
                                    np.zeros((8, 8), bool), {}))

    class Deleted:
        def tile_results(self, job_id):
            return [(0, blob)]

        def get_job(self, job_id):
            return None

    real_locked = results._locked

    @contextlib.contextmanager
    def deleted_meanwhile(d):
        with real_locked(d):
            shutil.rmtree(d)
            yield

    monkeypatch.setattr(results, "_locked", deleted_meanwhile)
    with pytest.raises(results.ResultsGone, match="deleted while its final images were written"):
        results.ensure_final(Deleted(), _job(), tmp_path, {"image.png"})


def _film_and_denoised():
    import numpy as np

    from renderer.film import Film
    from renderer.tiles import Tile, TileResult

    rng = np.random.default_rng(2)
    film = Film(8, 8)
    film.add(TileResult(Tile(0, 0, 0, 8, 8), rng.random((8, 8, 3), dtype=np.float32),
                        rng.integers(1, 17, (8, 8)).astype(np.int32), rng.random((8, 8)) < 0.2, {"camera": 64}))
    return film, np.full((8, 8, 3), 0.25, np.float32)


def test_the_service_serves_the_images_the_cli_writes(tmp_path):
    # one outputs module: each final file of a denoised job holds what `tessera render` writes for that output
    import numpy as np

    from renderer import imageio, outputs

    film, denoised = _film_and_denoised()
    cli = tmp_path / "cli"
    cli.mkdir()
    outputs.write_outputs(film, 16, str(cli / "image.png"), str(cli / "heatmap.png"), str(cli / "image.exr"),
                          denoised=denoised)
    outputs.write_outputs(film, 16, None, str(cli / "heatmap-gray.png"), None, heatmap_style="gray")
    outputs.write_outputs(film, 16, None, str(cli / "heatmap.exr"), None)
    svc = tmp_path / "svc"
    svc.mkdir()
    assert results.raw_kind("png") == "image.raw.png" == outputs.raw_path("image.png")
    for kind in ("image.png", "image.raw.png", "heatmap.png", "heatmap-gray.png", "image-aovs.exr",
                 "image.raw.exr", "heatmap.exr"):
        (svc / kind).write_bytes(results.render_kind(film, 16, kind, denoised))
    for kind in ("image.png", "image.raw.png", "heatmap.png", "heatmap-gray.png"):
        assert np.array_equal(imageio.read_image(svc / kind), imageio.read_image(cli / kind)), kind
    cli_exr, cli_names = imageio.read_exr_channels(cli / "image.exr")
    svc_exr, svc_names = imageio.read_exr_channels(svc / "image-aovs.exr")
    assert cli_names == svc_names and "raw.R" in svc_names and np.array_equal(cli_exr, svc_exr)
    raw_exr, raw_names = imageio.read_exr_channels(svc / "image.raw.exr")
    assert "raw.R" not in raw_names and np.array_equal(raw_exr[..., :3], film.rgb)
    assert np.array_equal(imageio.read_exr_channels(svc / "heatmap.exr")[0],
                          imageio.read_exr_channels(cli / "heatmap.exr")[0])


def test_a_job_folder_written_before_the_raw_files_were_renamed_still_serves_them(tmp_path):
    # a denoised job finished by the previous version has raw.png: its tiles may be gone (_NoTiles), the file stays
    folder = results.job_dir(tmp_path, "j1")
    folder.mkdir()
    (folder / "raw.png").write_bytes(b"the raw render")
    assert results.final_bytes(_NoTiles(), _job(), tmp_path, "image.raw.png") == b"the raw render"
    assert results.ensure_final(_NoTiles(), _job(), tmp_path, {"image.raw.png"}) == folder
    assert (folder / "image.raw.png").read_bytes() == b"the raw render" and not (folder / "raw.png").exists()


def test_the_film_reads_the_tiles_again_only_when_the_job_record_says_a_tile_was_stored():
    # a poll reads a job's film three times (error statistics, version, the ETA's inputs); the tiles are read once
    # per stored change, and a tile stored after the record was read still reaches the film with the next record
    import numpy as np

    from renderer.tiles import Tile, TileResult
    from service import tileblob
    from service.queue import NewJob
    from service.queue.memory import MemoryQueue

    q, films = MemoryQueue(), results.Films(max_pixels=1 << 20)
    tiles = [{"index": i, "x0": 8 * i, "y0": 0, "x1": 8 * i + 8, "y1": 8} for i in range(3)]
    q.create_job("j", NewJob(scene_json="{}", name=None, priority=0, width=24, height=8, tile_size=8, tiles=tiles))
    reads = []
    real = q.tiles
    q.tiles = lambda job_id: reads.append(job_id) or real(job_id)

    def store():
        lease = q.lease("w", 30)
        t = Tile(lease.index, lease.x0, lease.y0, lease.x1, lease.y1)
        r = TileResult(t, np.full((8, 8, 3), 0.5, np.float32), np.ones((8, 8), np.int32), np.zeros((8, 8), bool), {})
        assert q.complete(lease.lease_id, tileblob.pack(r), rays=64, samples=64).accepted

    store()
    job = q.get_job("j")
    for _ in range(3):
        films.film(q, job)
    assert len(reads) == 1 and int(films.film(q, job)[0].done.sum()) == 64
    store()  # stored after `job` was read: the stale record shows the film as it was, without reading again
    assert int(films.film(q, job)[0].done.sum()) == 64 and len(reads) == 1
    assert int(films.film(q, q.get_job("j"))[0].done.sum()) == 128 and len(reads) == 2


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7, 64, 4096, 512 * 512])
def test_the_error_statistics_are_numpys_median_and_95th_percentile(n):
    # progress.error's p95 and the ETA's per-tile decay are read by one partition instead of numpy's sorts: the same
    # numbers (the 95th percentile interpolated between ranks as np.percentile does), whatever the count
    import numpy as np

    a = np.random.default_rng(n).random(n).astype(np.float32) ** 3
    assert results._median(a) == pytest.approx(float(np.median(a)), rel=1e-6, abs=1e-12)
    assert results._percentile(a, 95) == pytest.approx(float(np.percentile(a, 95)), rel=1e-6, abs=1e-12)
