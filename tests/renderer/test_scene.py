"""The scene model: validation errors name the JSON path and the limit; the schema is exported."""

import json
import math

import pytest

from renderer.scene import LIMITS, SceneError, parse_scene, scene_schema

from .helpers import scene_doc


def problems(doc):
    with pytest.raises(SceneError) as info:
        parse_scene(doc)
    return info.value.problems


def test_the_content_hash_is_computed_once_per_scene_and_forgotten_with_it(monkeypatch):
    # every render call and service batch keys the compiled-scene cache by it; a big inline mesh makes the
    # canonical JSON slow, so a scene object pays for it once
    import gc

    from renderer import scene as scene_module

    calls = []
    real = scene_module.canonical_json
    monkeypatch.setattr(scene_module, "canonical_json", lambda s: calls.append(1) or real(s))
    a = parse_scene(scene_doc())
    assert a.content_hash() == a.content_hash() == a.content_hash() and len(calls) == 1
    b = parse_scene(scene_doc())  # an equal scene: the same hash, its own computation
    assert b.content_hash() == a.content_hash() and len(calls) == 2
    c = parse_scene(scene_doc(background=[0.5, 0.5, 0.5]))
    assert c.content_hash() != a.content_hash() and len(calls) == 3
    live = len(scene_module._CONTENT_HASHES)
    del a, b, c
    gc.collect()
    assert len(scene_module._CONTENT_HASHES) == live - 3  # no entry outlives its scene


def test_a_valid_scene_parses_and_hashes_stably():
    a = parse_scene(scene_doc())
    b = parse_scene(json.dumps(scene_doc()))
    assert a.content_hash() == b.content_hash()
    assert a.materials["white"].diffuse == (0.8, 0.8, 0.8)


def test_unknown_key_is_an_error_with_its_path():
    doc = scene_doc()
    doc["objects"][0]["radiuss"] = 2
    assert problems(doc) == ["objects[0].radiuss: unknown key (not part of the scene format) (did you mean 'radius'?)"]


def test_unknown_material_names_the_path_and_the_defined_ones():
    doc = scene_doc()
    doc["objects"][0]["material"] = "gold"
    (msg,) = problems(doc)
    assert msg.startswith("objects[0].material: unknown material 'gold'") and "white" in msg


@pytest.mark.parametrize("bad", [math.nan, math.inf, "NaN"])
def test_non_finite_numbers_are_rejected(bad):
    doc = scene_doc()
    doc["objects"][0]["center"] = [0, bad, 0]
    (msg,) = problems(doc)
    assert msg.startswith("objects[0].center[1]:")


def test_nan_in_json_text_is_rejected():
    text = json.dumps(scene_doc()).replace('"radius": 1', '"radius": NaN')
    assert any(p.startswith("objects[0].radius") for p in problems(text))


def test_negative_radius():
    doc = scene_doc()
    doc["objects"][0]["radius"] = -1
    assert problems(doc) == ["objects[0].radius: Input should be greater than 0"]


def test_huge_image_names_the_limit():
    msgs = problems(scene_doc(image={"width": 100000, "height": 100000}))
    assert f"image.width: must be at most {LIMITS['max_image_side']} (the limit)" in msgs


def test_too_many_pixels_names_the_limit():
    msgs = problems(scene_doc(image={"width": 16000, "height": 16000}))
    assert any("exceeds the limit" in m and str(LIMITS["max_pixels"]) in m for m in msgs)


def test_mesh_indices_and_attribute_lengths_are_checked():
    doc = scene_doc(objects=[{"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                              "triangles": [[0, 1, 3]], "material": "white"}])
    (msg,) = problems(doc)
    assert msg.startswith("objects[0]:") and "outside 0..2" in msg


def test_file_paths_may_not_escape():
    doc = scene_doc(objects=[{"type": "mesh", "file": "../../etc/passwd", "material": "white"}])
    (msg,) = problems(doc)
    assert "objects[0]" in msg and "relative path" in msg


def test_camera_degenerate_frame():
    msgs = problems(scene_doc(camera={"position": [0, 0, 5], "look_at": [0, 0, 5]}))
    assert any(m.startswith("camera:") and "look_at" in m for m in msgs)


def test_scalar_colours_expand_to_grey():
    doc = scene_doc(materials={"white": {"diffuse": 0.5, "reflect": 0.25}})
    mat = parse_scene(doc).materials["white"]
    assert mat.diffuse == (0.5, 0.5, 0.5) and mat.reflect == (0.25, 0.25, 0.25)


def test_reflect_above_one_is_rejected():
    msgs = problems(scene_doc(materials={"white": {"reflect": 1.5}}))
    assert msgs[0].startswith("materials.white.reflect")


def test_schema_is_json_and_lists_the_object_types():
    schema = scene_schema()
    text = json.dumps(schema)
    for tag in ("sphere", "plane", "box", "mesh", "volume", "point", "directional", "area"):
        assert f'"{tag}"' in text
    assert schema["additionalProperties"] is False


def test_cone_jitter_lobe_mode_and_its_deprecated_alias_seed_parse_to_one_name():
    new = parse_scene(scene_doc(sampling={"lobe_sampling": "cone_jitter"}))
    old = parse_scene(scene_doc(sampling={"lobe_sampling": "seed"}))
    assert new.sampling.lobe_sampling == old.sampling.lobe_sampling == "cone_jitter"
    assert new.content_hash() == old.content_hash()  # same scene: same cache entry, same image
    assert parse_scene(scene_doc()).sampling.lobe_sampling == "importance"
    (msg,) = problems(scene_doc(sampling={"lobe_sampling": "jitter"}))
    assert msg.startswith("sampling.lobe_sampling:") and "cone_jitter" in msg
    enum = json.dumps(scene_schema()["$defs"]["Sampling"]["properties"]["lobe_sampling"])
    assert "cone_jitter" in enum and "seed" in enum  # the browser's validator accepts the alias too


# --------------------------------------------------------------------------- strict numbers (issue 13 item 6)

ROOT_DIR = __import__("pathlib").Path(__file__).resolve().parents[2]
SCENE_FILES = sorted((ROOT_DIR / "scenes").glob("*.json")) + sorted((ROOT_DIR / "bench" / "scenes").glob("*.json"))


def _leaves(doc, path=()):
    # (path, value) of every number and boolean in a JSON document
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _leaves(v, path + (i,))
    elif isinstance(doc, (bool, int, float)):
        yield path, doc


def _set(doc, path, value):
    doc = json.loads(json.dumps(doc))
    node = doc
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return doc


def test_numeric_string_is_rejected_naming_the_field():
    doc = scene_doc()
    doc["camera"]["fov"] = "40"
    assert problems(doc) == ["camera.fov: must be a number, not the string '40'"]
    assert problems(json.dumps(doc)) == ["camera.fov: must be a number, not the string '40'"]
    doc = scene_doc()
    doc["image"]["width"] = True
    assert problems(doc) == ["image.width: must be an integer, not true"]
    doc = scene_doc()
    doc["image"]["width"] = 32.5
    assert problems(doc) == ["image.width: must be an integer, not 32.5"]
    doc = scene_doc()
    doc["sampling"] = {"mode": "progressive", "target_error": "0.01", "max_spp": "64"}
    assert problems(doc) == ["sampling.target_error: must be a number, not the string '0.01'",
                             "sampling.max_spp: must be an integer, not the string '64'"]


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_every_shipped_scene_validates_and_no_number_in_it_takes_a_string(path):
    """Each number (and boolean) of each shipped scene, given as a string instead, is an error at its path."""
    from renderer.scene import json_path

    doc = json.loads(path.read_text())
    parse_scene(doc)
    parse_scene(path.read_text())
    leaves = list(_leaves(doc))
    if len(leaves) > 400:  # big meshes: a spread-out sample, the same every run
        leaves = leaves[:: len(leaves) // 400 + 1]
    for leaf, value in leaves:
        text = json.dumps(value)
        where = json_path(leaf)
        with pytest.raises(SceneError) as info:
            parse_scene(_set(doc, leaf, text))
        # at that path, or at the value it belongs to (a colour channel: the colour), never elsewhere
        assert any(p.split(": ", 1)[0] in (where, json_path(leaf[:-1])) for p in info.value.problems), \
            (where, info.value.problems)


def test_integers_still_fill_number_fields_and_the_schema_says_number():
    doc = scene_doc()
    doc["camera"]["fov"] = 40
    doc["objects"][0]["radius"] = 1
    s = parse_scene(doc)
    assert s.camera.fov == 40.0 and isinstance(s.camera.fov, float)
    camera = scene_schema()["$defs"]["Camera"]["properties"]
    assert camera["fov"]["type"] == "number"
