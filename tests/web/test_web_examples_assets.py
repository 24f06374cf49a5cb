"""Issue 13 items 1, 2, 8 in real Chromium: every example renders from the editor, assets are
uploaded from the editor and used, /docs works with no outside network, the editor keeps short
arrays on one line."""

from __future__ import annotations

import hashlib
import json

import httpx
import numpy as np
from PIL import Image

from .conftest import ROOT
from .test_web_ui import clean, png, set_editor, wait_status

EXAMPLES = sorted(p.stem for p in (ROOT / "scenes").glob("*.json"))


def editor_scene(pg) -> dict:
    return json.loads(pg.input_value("#scene-editor"))


def render_from_editor(pg, scene: dict, name: str) -> str:
    """Put `scene` in the editor, press Render, wait for the job to finish; return its id."""
    set_editor(pg, scene)
    pg.fill("#job-name", name)
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.click("#submit")
    pg.wait_for_url("**/jobs/*", timeout=15_000)
    job_id = pg.url.rstrip("/").rsplit("/", 1)[1]
    wait_status(pg, "done", timeout=120_000)
    return job_id


def test_every_example_renders_from_the_browser(page, server, web_out):
    """Three examples referenced image files, which the API refuses (422 `file paths are only allowed
    from the CLI`): each example offered by the editor must render to `done` as it is (made small)."""
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    offered = pg.eval_on_selector_all("#example option", "os => os.map(o => o.value)")
    assert offered == EXAMPLES
    for name in offered:
        pg.goto(server.url + "/")
        pg.wait_for_selector("#validation[data-state=ok]")
        pg.select_option("#example", name)
        scene = editor_scene(pg)
        assert "file" not in json.dumps(scene), f"{name}: the served example still names a file"
        scene["image"] = {"width": 32, "height": 24}
        job_id = render_from_editor(pg, scene, f"example {name}")
        assert pg.get_attribute("#progress", "aria-valuenow") == "100"
        img = png(httpx.get(f"{server.url}/v1/jobs/{job_id}/image.png").content)
        assert img.shape == (24, 32, 3) and img.std() > 1, f"{name}: blank image"
        if name == "demo":
            pg.screenshot(path=str(web_out / "example_demo_done.png"), full_page=True)
    clean(page)


def test_picking_the_same_example_again_after_editing_restores_it(page, server):
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.select_option("#example", "classic")
    example = editor_scene(pg)
    set_editor(pg, {**example, "image": {"width": 40, "height": 30}})
    assert pg.input_value("#example") == ""  # the edited scene is no example
    pg.select_option("#example", "classic")
    assert editor_scene(pg) == example
    clean(page)


def test_upload_a_texture_and_an_obj_from_the_editor_and_render(page, server, web_out, tmp_path):
    tex = tmp_path / "red stripes.png"
    a = np.zeros((16, 16, 3), np.uint8)
    a[..., 0] = 230
    a[::4, :, 1] = 200
    Image.fromarray(a).save(tex)
    digest = "sha256:" + hashlib.sha256(tex.read_bytes()).hexdigest()

    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.select_option("#example", "classic")
    pg.set_input_files("#asset-file", str(tex))
    item = pg.locator(f"#asset-list li[data-id='{digest}']")
    item.wait_for()
    assert "png" in item.inner_text() and "added as texture" in item.inner_text(), item.inner_text()
    scene = editor_scene(pg)
    assert scene["textures"]["red_stripes"] == {"type": "image", "asset": digest}
    with httpx.Client(base_url=server.url) as c:
        assert c.get(f"/v1/assets/{digest}").json()["kind"] == "png"

    # an OBJ dropped on the editor becomes a mesh object
    obj = "v -1 0 -1\nv 1 0 -1\nv 0 1.5 -1\nf 1 2 3\n"
    pg.evaluate("""(text) => { const dt = new DataTransfer();
        dt.items.add(new File([text], 'tri.obj', { type: 'text/plain' }));
        document.getElementById('scene-editor').dispatchEvent(new DragEvent('drop', { dataTransfer: dt, bubbles: true, cancelable: true })); }""", obj)
    obj_id = "sha256:" + hashlib.sha256(obj.encode()).hexdigest()
    pg.locator(f"#asset-list li[data-id='{obj_id}']").wait_for()
    scene = editor_scene(pg)
    assert scene["objects"][-1]["asset"] == obj_id and scene["objects"][-1]["type"] == "mesh"
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.screenshot(path=str(web_out / "home_assets_uploaded.png"))

    # use the texture on the floor and render: the floor comes out red
    scene["materials"]["white"]["diffuse"] = "red_stripes"
    scene["image"] = {"width": 48, "height": 32}
    job_id = render_from_editor(pg, scene, "uploaded texture")
    img = png(httpx.get(f"{server.url}/v1/jobs/{job_id}/image.png").content)
    floor = img[-6:].reshape(-1, 3)
    assert (floor[:, 0] > floor[:, 2] + 40).mean() > 0.5, floor.mean(axis=0)
    clean(page)


def test_docs_load_with_every_outside_request_blocked(page_factory, server, web_out):
    p = page_factory()
    blocked = []

    def route(r):
        if r.request.url.startswith(server.url):
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    p.page.route("**/*", route)
    pg = p.goto("/docs")
    pg.wait_for_selector(".opblock", timeout=20_000)
    text = pg.inner_text("body")
    for op in ("/v1/jobs", "/v1/assets", "/v1/jobs/{job_id}/scene", "/v1/examples"):
        assert op in text, op
    assert pg.locator(".opblock").count() >= 15
    pg.screenshot(path=str(web_out / "docs_offline.png"))
    assert not blocked, f"/docs asked for outside resources: {blocked}"
    clean(p)
    with httpx.Client(base_url=server.url) as c:
        assert "cdn" not in c.get("/docs").text
        assert c.get("/docs/static/LICENSE").status_code == 200
        assert c.get("/docs/static/..%2Fapp.py").status_code == 404


def test_editor_keeps_short_arrays_on_one_line(page):
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.select_option("#example", "classic")
    text = pg.input_value("#scene-editor")
    served = httpx.get(page.base + "/v1/examples/classic").json()
    assert json.loads(text) == served
    lines = text.splitlines()
    assert len(lines) <= 40, f"{len(lines)} lines"  # JSON.stringify(_, null, 2) gives 205
    assert '"position": [0, 1.5, 6]' in text
    assert max(len(line) for line in lines) <= 100
    # Format keeps that layout, from any indentation
    set_editor(pg, json.dumps(served))
    pg.click("#format")
    assert pg.input_value("#scene-editor") == text
    clean(page)
