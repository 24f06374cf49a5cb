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
                                    np.zeros((8, 8), bool), {}), 1)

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
