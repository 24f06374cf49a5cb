"""`tessera submit` errors are one line, and agree with `tessera render` on the same scene (issue 13 item 3):
status 1 when the server cannot be reached or a job fails, 2 for bad input (scene, files, a 4xx)."""

from __future__ import annotations

import json
import subprocess
import sys

from svc_helpers import ROOT, free_port, tiny_scene


def tessera(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=str(ROOT), env=env,
                          capture_output=True, text=True, timeout=120)


def one_line(r: subprocess.CompletedProcess) -> str:
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_server_not_running_is_one_line_with_the_url_and_status_1(tmp_path):
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(tiny_scene(16, 16)))
    url = f"http://127.0.0.1:{free_port()}"
    for extra in ([], ["--wait"], ["--sweep", "camera.fov=30,40"]):
        r = tessera("submit", str(scene), "--server", url, *extra)
        line = one_line(r)
        assert r.returncode == 1, (extra, r.returncode, r.stderr)
        assert line.startswith(f"tessera: cannot reach the Tessera server at {url}: ") and "refused" in line.lower(), line
    # a scene with files fails the same way (the upload is the first request)
    (tmp_path / "t.png").write_bytes((ROOT / "scenes" / "assets" / "checker_fine.png").read_bytes())
    doc = tiny_scene(16, 16, textures={"t": {"type": "image", "file": "t.png"}})
    scene.write_text(json.dumps(doc))
    r = tessera("submit", str(scene), "--server", url)
    assert r.returncode == 1 and "cannot reach the Tessera server" in one_line(r)


def test_bad_input_agrees_with_render(tmp_path):
    """The same broken scene: `render` and `submit` both exit 2 with the same one-line reason (no server is
    needed to find these)."""
    url = f"http://127.0.0.1:{free_port()}"
    cases = {
        "missing_texture": json.dumps(tiny_scene(16, 16, textures={"bricks": {"type": "image", "file": "nope.png"}})),
        "missing_obj": json.dumps(tiny_scene(16, 16, objects=[{"type": "mesh", "file": "gone.obj", "material": "white"}])),
        "escaping_file": json.dumps(tiny_scene(16, 16, textures={"bricks": {"type": "image", "file": "../x.png"}})),
        "bad_json": '{"objects": [',
    }
    for name, text in cases.items():
        scene = tmp_path / f"{name}.json"
        scene.write_text(text)
        rendered = tessera("render", str(scene), "-o", str(tmp_path / "x.png"))
        submitted = tessera("submit", str(scene), "--server", url)
        assert rendered.returncode == 2 and submitted.returncode == 2, (name, rendered.stderr, submitted.stderr)
        why_render = one_line(rendered).removeprefix("tessera: ").removeprefix(f"{scene}: ")
        why_submit = one_line(submitted).removeprefix("tessera: ").removeprefix(f"{scene}: ")
        if name != "escaping_file":  # render rejects '..' in the scene model, submit before uploading
            assert why_render == why_submit, (name, why_render, why_submit)
        assert "Errno" not in why_submit, why_submit
    r = tessera("submit", str(tmp_path / "missing_texture.json"), "--server", url)
    assert "textures.bricks.file: no file 'nope.png' next to the scene" in r.stderr
    r = tessera("submit", str(tmp_path / "nothing.json"), "--server", url)
    assert r.returncode == 2 and "nothing.json" in one_line(r)
    r = tessera("submit", str(tmp_path / "bad_json.json"), "--server", "localhost:8000")
    assert r.returncode == 2 and "expected a URL" in one_line(r)


def test_rejected_scene_is_status_2_naming_the_path(server_factory, tmp_path):
    srv = server_factory(workers=0)
    doc = tiny_scene(16, 16)
    doc["objects"][0]["material"] = "no_such_material"
    scene = tmp_path / "s.json"
    scene.write_text(json.dumps(doc))
    r = tessera("submit", str(scene), "--server", srv.url)
    line = one_line(r)
    assert r.returncode == 2 and "HTTP 422" in line and "scene.objects[0].material" in line, line
