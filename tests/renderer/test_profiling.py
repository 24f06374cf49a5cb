"""Per-stage accounting (renderer/profiling.py): each stage charged once, stages never overlapping."""

import json
import time
from pathlib import Path

import pytest

from renderer import profiling
from renderer.assets import AssetResolver
from renderer.render import render
from renderer.scene import parse_scene

SCENES = Path(__file__).resolve().parents[2] / "scenes"


@pytest.fixture
def accounting():
    profiling.enable()
    yield
    profiling.enable(False)


def test_every_stage_is_charged_once_per_wavefront(accounting):
    # demo: image textures, bump mapping and a checker, so the texture stage runs in every wavefront
    doc = json.loads((SCENES / "demo.json").read_text())
    doc["image"] = {"width": 64, "height": 48}
    doc["sampling"] = {"mode": "uniform", "spp": 1}
    scene = parse_scene(doc)
    t0 = time.perf_counter()
    film = render(scene, AssetResolver(base_dir=SCENES))
    wall = time.perf_counter() - t0
    stages = profiling.snapshot()
    assert film.stats["stage_texture"] > 0
    # the hit stages see the same hits, once each
    assert stages["textures"][2] == stages["interact"][2] > 0
    assert stages["camera"][2] == 64 * 48
    # stages run one after another: together they take no longer than the render
    assert sum(seconds for seconds, _, _ in stages.values()) <= wall
