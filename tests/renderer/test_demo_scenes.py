"""The classic demo set (docs/origins.md) renders through `tessera demo`, and every example scene validates."""

import subprocess
import sys

import numpy as np
import pytest

from renderer import imageio
from renderer.cli import DEMO_SCENES, SCENES_DIR, demo_document, load_scene_document
from renderer.compile import compile_scene
from renderer.assets import AssetResolver
from renderer.scene import parse_scene

EXAMPLES = sorted(p for p in SCENES_DIR.glob("*.json"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_every_example_scene_validates_and_compiles(path):
    scene = parse_scene(path.read_text())
    cs = compile_scene(scene, AssetResolver(base_dir=SCENES_DIR))
    assert cs.width * cs.height > 0


def test_demo_scenes_use_the_features_the_seed_names():
    feats = {name: compile_scene(parse_scene((SCENES_DIR / f"{name}.json").read_text()),
                                 AssetResolver(base_dir=SCENES_DIR)).features.names() for name in DEMO_SCENES}
    assert {"textures", "bump"} <= feats["demo"]
    assert {"textures", "glossy"} <= feats["dist1"]
    assert {"glossy", "translucent"} <= feats["translucency"]
    assert {"volumes", "bump", "textures", "glossy"} <= feats["object"]
    assert "volumes" in feats["volume"]


def test_examples_sample_progressively_and_the_demo_keeps_the_quadrant_scheme():
    # the examples (the browser's) refine by passes, but translucency, which is denoised from a few uniform samples
    # (what reaches its FLIP target soonest, bench/HISTORY.md); `tessera demo` draws the classic images and their
    # supersampling images with the classic scheme, raw, at each scene's classic threshold and the example's seed
    for name in DEMO_SCENES:
        doc = load_scene_document(str(SCENES_DIR / f"{name}.json"))
        own = parse_scene(doc)
        if name == "translucency":
            assert (own.sampling.mode, own.sampling.spp, own.image.denoise) == ("uniform", 2, True)
        else:
            assert own.sampling.mode == "progressive" and not own.image.denoise
        demo = parse_scene(demo_document(name, doc))
        s = demo.sampling
        assert (s.mode, s.max_depth, s.seed) == ("adaptive", 2, doc["sampling"]["seed"]) and not demo.image.denoise
        assert s.threshold == tuple(doc["sampling"]["threshold"])
    assert parse_scene({}).sampling.mode == "progressive"  # a new scene's default


def test_tessera_demo_quick_renders_all_six(tmp_path):
    r = subprocess.run([sys.executable, "-m", "service.cli", "demo", "--quick", "--width", "64", "--out", str(tmp_path),
                        "--workers", "1"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    # the quadrant scheme: at least four samples (one per quadrant) in every pixel
    spp = {line.split()[0]: float(line.split(" spp")[0].split()[-1]) for line in r.stdout.splitlines() if " spp " in line}
    assert set(spp) == set(DEMO_SCENES) and min(spp.values()) >= 4, r.stdout
    for name in list(DEMO_SCENES) + []:
        img = imageio.read_image(tmp_path / f"{name}.ppm")
        assert img.shape[1] == 64 and np.isfinite(img).all() and img.max() > 0.05
        heat = imageio.read_image(tmp_path / f"{name}ss.png")
        assert heat.shape[:2] == img.shape[:2]
        assert (tmp_path / f"{name}.png").exists() and (tmp_path / f"{name}ss-palette.png").exists()
    # objectss: the supersampling image of object, brighter where more rays were spent
    assert (tmp_path / "objectss.ppm").read_bytes().startswith(b"P6")
    assert "objectss" in r.stdout
