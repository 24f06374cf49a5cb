"""The `eta` bench's jobs (bench/eta.py) are what its table says they are: its `tile` rows are tile jobs (the
service renders a scene whose sampling is progressive by passes, service/rendering.py, so a tile row with the
seed scene's own sampling would measure the progressive estimate twice and renderer.eta.tile_job never)."""

import pytest

from bench import eta as B
from renderer.cli import DEMO_THRESHOLDS
from renderer.scene import parse_scene


@pytest.mark.parametrize("name", B.SCENES)
def test_a_tile_row_is_a_tile_job_with_the_classic_quadrant_sampling(name):
    doc = B.scene(name, 96, "tile", seed=123)
    sampling = parse_scene(doc).sampling
    assert sampling.mode == "adaptive"  # not progressive: the service renders it tile by tile
    assert sampling.seed == 123  # each job its own samples
    if name in DEMO_THRESHOLDS:
        assert list(sampling.threshold) == pytest.approx(DEMO_THRESHOLDS[name])
    assert doc["image"]["width"] == 96


@pytest.mark.parametrize("name", B.SCENES)
def test_a_progressive_row_is_a_job_by_passes_at_the_bench_target(name):
    sampling = parse_scene(B.scene(name, 96, "progressive", seed=5)).sampling
    assert sampling.mode == "progressive"
    assert sampling.target_error == B.PROGRESSIVE["target_error"] and sampling.max_spp == B.PROGRESSIVE["max_spp"]
    assert sampling.seed == 5
