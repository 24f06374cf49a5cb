"""The `startup` bench suite's probe (bench/startup_probe.py): one fresh process times every layer it names
and really renders the scene it is given."""

import json

from bench import suite_startup as S


def test_probe_times_every_layer_and_writes_the_image(tmp_path):
    scene = tmp_path / "empty.json"
    scene.write_text(json.dumps({"image": {"width": 16, "height": 12}}))
    out = tmp_path / "empty.png"
    wall, steps = S.probe(scene, out)
    assert set(steps) == {k for k, _ in S.LAYERS}
    assert all(t > 0 for t in steps.values())
    assert sum(steps.values()) < wall  # the interpreter's start and exit are outside the steps
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
