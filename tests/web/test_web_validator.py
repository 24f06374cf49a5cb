"""The browser's JSON Schema validator (web/js/schema.js) agrees with the server's scene model.

Valid scenes (the examples and the benchmark scenes, which use every object, light, texture and
volume kind) must show no problem; broken scenes must be flagged at the path the server names.
"""

from __future__ import annotations

import copy
import json


from renderer.scene import SceneError, parse_scene

from .conftest import ROOT, small_scene

VALIDATE = """async ([scenes]) => {
  const m = await import('/js/schema.js');
  const schema = await (await fetch('/v1/schema/scene')).json();
  return scenes.map((s) => m.validate(schema, s));
}"""


def server_paths(scene: dict) -> set[str]:
    try:
        parse_scene(scene)
    except SceneError as exc:
        return {p.split(": ", 1)[0] for p in exc.problems}
    return set()


def broken_scenes() -> list[tuple[str, dict]]:
    base = small_scene()
    out = []

    def mutate(label, fn):
        s = copy.deepcopy(base)
        fn(s)
        out.append((label, s))

    mutate("negative width", lambda s: s["image"].update(width=-4))
    mutate("float width", lambda s: s["image"].update(width=12.5))
    mutate("unknown top-level key", lambda s: s.update(lightz=[]))
    mutate("missing sphere radius", lambda s: s["objects"][0].pop("radius"))
    mutate("vector of 2", lambda s: s["camera"].update(position=[0, 1]))
    mutate("string for a number", lambda s: s["camera"].update(fov="wide"))
    mutate("numeric string for a number", lambda s: s["camera"].update(fov="40"))
    mutate("numeric string in a vector", lambda s: s["objects"][0].update(center=[0, "1", 0]))
    mutate("string for a boolean", lambda s: s["sampling"].update(jitter="false"))
    mutate("unknown object type", lambda s: s["objects"].append({"type": "torus", "material": "red"}))
    mutate("missing light type", lambda s: s["lights"][0].pop("type"))
    mutate("bad enum", lambda s: s["sampling"].update(contrast="max"))
    mutate("too deep", lambda s: s["sampling"].update(max_depth=9))
    mutate("bad material value", lambda s: s["materials"]["red"].update(shininess=-3))
    mutate("bad area light samples", lambda s: s["lights"][2].update(samples=0))
    return out


def test_validator_accepts_valid_scenes_and_flags_what_the_server_flags(page, server):
    valid = {p.stem: json.loads(p.read_text()) for p in sorted((ROOT / "scenes").glob("*.json"))}
    for p in sorted((ROOT / "bench" / "scenes").glob("*.json")):
        valid[p.stem] = json.loads(p.read_text())
    for name, scene in valid.items():
        assert server_paths(scene) == set(), f"{name} is valid for the server"
    broken = broken_scenes()
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    results = pg.evaluate(VALIDATE, [list(valid.values()) + [s for _, s in broken]])
    for name, errs in zip(valid, results[: len(valid)]):
        assert errs == [], f"false alarm on {name}: {errs}"
    for (label, scene), errs in zip(broken, results[len(valid):]):
        expected = server_paths(scene)
        assert expected, f"{label}: the server accepts it"
        got = {e["path"] for e in errs}
        # the same place, or one containing the other (the browser says `camera.position` where
        # the server says `camera.position[2]` for a missing third item)
        assert any(g == x or x.startswith(g + "[") or x.startswith(g + ".") or g.startswith(x + "[")
                   or g.startswith(x + ".") for g in got for x in expected), \
            f"{label}: browser says {errs}, server says {expected}"
    assert not page.errors
