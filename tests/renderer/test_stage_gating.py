"""Stages a scene does not need are never entered; ray counts by kind prove it."""

import numpy as np
import pytest

from renderer.compile import compile_scene
from renderer.render import render
from renderer.scene import parse_scene

from .helpers import scene_doc, subdivided_triangle


def test_sphere_only_scene_never_builds_embree():
    scene = parse_scene(scene_doc())
    f = render(scene)
    cs = compile_scene(scene)
    assert "triangles" not in cs.features
    assert cs.accel._embree is None
    assert f.stats["embree_builds"] == 0


def test_mesh_scene_builds_embree_once_per_process():
    doc = scene_doc(objects=[{"type": "mesh", **subdivided_triangle([-1, -1, 0], [1, -1, 0], [0, 1, 0], 5),
                              "material": "white"}])
    f = render(parse_scene(doc), tile_size=8)
    assert f.stats["embree_builds"] == 1


def test_a_small_mesh_never_builds_embree():
    # a triangle (up to renderer.accel.SMALL_MESH of them) is cheaper to test in numba than to send to Embree
    doc = scene_doc(objects=[{"type": "mesh", "vertices": [[-1, -1, 0], [1, -1, 0], [0, 1, 0]],
                              "triangles": [[0, 1, 2]], "material": "white"}])
    f = render(parse_scene(doc), tile_size=8)
    assert f.stats["embree_builds"] == 0 and f.stats["shadow"] > 0
    assert f.rgb[12, 16].max() > 0.1  # the triangle is there, lit


def test_no_transmissive_material_casts_zero_refraction_rays():
    doc = scene_doc(materials={"white": {"diffuse": 0.5, "reflect": 0.5}})
    f = render(parse_scene(doc))
    assert f.stats["refraction"] == 0 and f.stats["translucent"] == 0
    assert f.stats["reflection"] > 0


def test_diffuse_scene_casts_only_camera_and_shadow_rays():
    f = render(parse_scene(scene_doc()))
    kinds = {k for k, v in f.stats.items() if v and k in ("camera", "shadow", "reflection", "refraction", "glossy", "translucent", "volume_steps")}
    assert kinds == {"camera", "shadow"}
    cs = compile_scene(parse_scene(scene_doc()))
    assert not {"textures", "bump", "volumes", "reflection", "refraction"} & cs.features.names()


def test_ray_weight_cutoff_prunes_the_tree():
    mirrors = {"m": {"diffuse": 0, "reflect": 0.5}}
    # two parallel mirrors: the ray bounces until its weight 0.5^k falls under min_weight
    objs = [{"type": "plane", "point": [0, 0, -1], "normal": [0, 0, 1], "material": "m"},
            {"type": "plane", "point": [0, 0, 6], "normal": [0, 0, -1], "material": "m"}]
    base = scene_doc(materials=mirrors, objects=objs, max_depth=16, lights=[], image={"width": 4, "height": 4},
                     sampling={"mode": "uniform", "spp": 1})
    deep = render(parse_scene(dict(base, min_weight=0.0))).stats["reflection"]
    pruned = render(parse_scene(dict(base, min_weight=0.01))).stats["reflection"]
    assert deep == 16 * 16
    # 0.5^k >= 0.01 -> k <= 6 bounces
    assert pruned == 6 * 16


def test_exploding_ray_trees_are_bounded_per_sample():
    # reflect 1 + transmit 1 at every interface, no pruning: 2^16 rays per camera ray without the budget
    from renderer.integrator import TREE_BUDGET

    # stacks of parallel panes on both sides of the camera: every hit reflects and transmits into more panes
    panes = [{"type": "plane", "point": [0, 0, z], "normal": [0, 0, 1], "material": "white"}
             for z in (-1, -1.5, -2, -2.5, 6, 6.5, 7, 7.5)]
    doc = scene_doc(image={"width": 4, "height": 4}, max_depth=16, min_weight=0.0, lights=[],
                    background=[1, 1, 1], sampling={"mode": "uniform", "spp": 1}, objects=panes,
                    materials={"white": {"diffuse": 0, "reflect": 1.0, "transmit": 1.0, "ior": 1.0}})
    f = render(parse_scene(doc))
    secondary = f.stats["reflection"] + f.stats["refraction"]
    assert f.stats["pruned_by_budget"] > 0
    assert secondary <= f.stats["camera"] * 16 * 2 * TREE_BUDGET
    assert np.isfinite(f.rgb).all()
    # and the same image whatever the tiling
    g = render(parse_scene(doc), tile_size=1)
    assert np.array_equal(f.rgb, g.rgb)


def test_a_misspelt_feature_raises_instead_of_switching_a_stage_off():
    from renderer.features import Features

    f = Features.of({"lights", "textures"})
    assert "lights" in f and "volumes" not in f
    with pytest.raises(KeyError):
        _ = "texture" in f
    with pytest.raises(ValueError):
        Features.of({"textures", "volume"})
