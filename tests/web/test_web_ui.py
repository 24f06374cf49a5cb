"""The browser front end in real headless Chromium against a real `tessera serve`.

Every page is checked for console errors and for requests that leave 127.0.0.1 (there must be
none: no CDNs). Screenshots for people to look at land in test-output/web/.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal

import httpx
import numpy as np
from PIL import Image

from .conftest import CRASH_NAME, small_scene

READ_CANVAS = """(id) => { const c = document.getElementById(id);
  return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data); }"""


def canvas(page, cid: str, w: int, h: int) -> np.ndarray:
    return np.array(page.evaluate(READ_CANVAS, cid), dtype=np.int32).reshape(h, w, 4)


def png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.int32)


def exr_channel0(data: bytes, tmp_path) -> np.ndarray:
    import OpenImageIO as oiio

    p = tmp_path / "x.exr"
    p.write_bytes(data)
    buf = oiio.ImageBuf(str(p))
    assert not buf.has_error, buf.geterror()
    return np.asarray(buf.get_pixels(oiio.FLOAT))[..., 0]


def clean(p, *expected: str) -> None:
    """No console errors (except the browser's own log line for an `expected` HTTP failure) and no external requests."""
    errors = [e for e in p.errors if not any(f"Failed to load resource: {x}" in e for x in expected)]
    assert not errors, f"console errors: {errors}"
    assert not p.external, f"requests off the server: {p.external}"


def set_editor(page, scene_or_text) -> None:
    text = scene_or_text if isinstance(scene_or_text, str) else json.dumps(scene_or_text, indent=2)
    page.fill("#scene-editor", text)


def submit_api(server, scene: dict, **body) -> dict:
    with server.client() as c:
        r = c.post("/v1/jobs", json={"scene": scene, **body})
        assert r.status_code == 202, r.text
        return r.json()


def wait_status(page, status: str, timeout: float = 60_000) -> None:
    page.wait_for_function("(s) => document.querySelector('#state')?.dataset.status === s", arg=status, timeout=timeout)


# --------------------------------------------------------------------------- home page


def test_home_editor_validation_and_live_list(page, server, web_out):
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    assert pg.locator("#example option").first.inner_text() == "classic"
    assert "Valid scene" in pg.inner_text("#validation")
    scene = json.loads(pg.input_value("#scene-editor"))
    assert scene["objects"], "the example is loaded into the editor"

    # invalid JSON: the message names where, and submitting is refused
    set_editor(pg, '{\n  "image": {"width": 64,\n}')
    pg.wait_for_selector("#validation[data-state=syntax]")
    text = pg.inner_text("#validation")
    assert "Invalid JSON" in text and "line 3" in text, text
    pg.click("#submit")
    assert "Fix the JSON" in pg.inner_text("#submit-note")
    assert pg.url.rstrip("/") == server.url

    # schema errors: each with its JSON path, before anything is sent
    bad = small_scene()
    bad["objects"][0]["radius"] = -1
    bad["camera"]["colour"] = [1, 1, 1]
    bad["lights"][0]["type"] = "spot"
    bad["sampling"]["mode"] = "fancy"
    set_editor(pg, bad)
    pg.wait_for_selector("#validation[data-state=schema]")
    text = pg.inner_text("#validation")
    for line in ("objects[0].radius: must be > 0", "camera.colour: unknown key",
                 "lights[0].type: unknown type \"spot\"", "sampling.mode: must be one of"):
        assert line in text, (line, text)
    # a problem links to its place in the editor
    pg.click("#validation .problem-link >> nth=0")
    assert pg.evaluate("document.activeElement.id") == "scene-editor"
    pg.screenshot(path=str(web_out / "home_validation_errors.png"))

    # passes the schema but the server rejects it (unknown material): the 422 problems are shown
    ref = small_scene()
    ref["objects"][0]["material"] = "no_such_material"
    set_editor(pg, ref)
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.click("#submit")
    pg.wait_for_selector("#validation[data-state=server]")
    text = pg.inner_text("#validation")
    assert "The server rejected the job (422)" in text and "objects[0].material" in text, text

    # the job list updates without a reload: a job submitted elsewhere appears and finishes
    job = submit_api(server, small_scene(32, 32), name="from the API")
    row = pg.locator(f"#job-list li[data-id='{job['id']}']")
    row.wait_for()
    pg.wait_for_selector(f"#job-list li[data-id='{job['id']}'][data-status=done]", timeout=60_000)
    assert "from the API" in row.inner_text() and "100%" in row.inner_text()
    pg.wait_for_function(f"() => document.querySelector(\"li[data-id='{job['id']}'] img\").naturalWidth > 0")
    set_editor(pg, json.loads(json.dumps(small_scene())))  # a valid scene for the screenshot
    pg.select_option("#example", "classic")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.screenshot(path=str(web_out / "home.png"))
    clean(page, "the server responded with a status of 422")


# --------------------------------------------------------------------------- the main flow


# Installed before the page's own scripts: at every update of the job page's head (each tile, each in-flight
# poll, each clock tick; #tiles[data-done] is rewritten every time) it records what the page shows, so the test
# sees every intermediate state however slowly it runs itself.
RECORD_FRAMES = """
window.__frames = [];
new MutationObserver(() => {
  const v = window.tessera && window.tessera.view, c = document.getElementById('render');
  const o = document.querySelector('.canvas-wrap .overlay');
  if (!v || !c || !o) return;
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] === 255;
  const od = o.getContext('2d').getImageData(0, 0, o.width, o.height).data;
  let on = 0; for (let i = 3; i < od.length; i += 64) on += od[i] > 0;
  window.__frames.push({drawn: n, status: v.status, overlay: on, done: v.tilesDone, total: v.tilesTotal,
                        leased: [...v.leased].filter(i => !v.received.has(i)).length});
}).observe(document, {subtree: true, attributes: true, attributeFilter: ['data-done']});
"""

# The page shows `done` tiles drawn and some in flight, the job running.
SHOWS_IN_FLIGHT = """(done) => { const t = document.getElementById('tiles'), f = document.getElementById('in-flight');
  return document.getElementById('state')?.dataset.status === 'running' && t && +t.dataset.done === done
    && f && +f.dataset.count > 0; }"""


@contextlib.contextmanager
def workers_paused(server):
    """SIGSTOP the server's worker processes (the API goes on serving): nothing changes until SIGCONT."""
    pids = server.worker_pids()
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        yield
    finally:
        for pid in pids:
            os.kill(pid, signal.SIGCONT)


def screenshot_mid_render(pg, server, job_id: str, path) -> None:
    """Take the screenshot with a third to three quarters of the tiles drawn and some in flight: once the
    server has stored a third, its workers are paused (their tiles stay leased) until the page shows exactly
    what was stored, with the in-flight outlines; if neither worker held a tile when paused, go on a tile."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    with server.client() as c:
        def tiles_done():
            return c.get(f"/v1/jobs/{job_id}").json()["progress"]["tiles_done"]

        total = c.get(f"/v1/jobs/{job_id}").json()["progress"]["tiles_total"]
        done = server.wait_tiles(job_id, math.ceil(0.3 * total), timeout=120)["progress"]["tiles_done"]
        while done <= 0.75 * total:
            with workers_paused(server):
                done = tiles_done()  # final while they are stopped
                try:
                    pg.wait_for_function(SHOWS_IN_FLIGHT, arg=done, timeout=10_000)
                except PlaywrightTimeout:
                    pass  # no tile in flight (or the page lagging): try again a tile later
                else:
                    pg.screenshot(path=str(path))
                    return
            done = server.wait_tiles(job_id, done + 1, timeout=60)["progress"]["tiles_done"]
    raise AssertionError("no mid-render screenshot: the page never showed tiles in flight between 30% and 75%")


def test_submit_example_watch_tiles_heatmap_and_download(page, server, web_out, tmp_path):
    page.page.add_init_script(RECORD_FRAMES)
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.select_option("#example", "classic")
    scene = json.loads(pg.input_value("#scene-editor"))
    w, h = 128, 96  # 48 tiles of 16 (tiles are held 0.35 s): mid-render lasts seconds
    scene["image"] = {"width": w, "height": h}
    # the quadrant scheme: a job of tiles, each once, and a heatmap with up to 4^(depth+1) rays a pixel
    scene["sampling"] = {**scene.get("sampling", {}), "mode": "adaptive", "max_depth": 2}
    set_editor(pg, scene)
    pg.fill("#job-name", "browser test")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.click("#submit")
    pg.wait_for_url("**/jobs/*")
    job_id = pg.url.rstrip("/").rsplit("/", 1)[1]
    pg.wait_for_selector("#render")

    screenshot_mid_render(pg, server, job_id, web_out / "job_mid_render.png")
    wait_status(pg, "done", timeout=120_000)

    # tiles appeared over time: the pixels drawn at each update of the page until the job was done
    frames = pg.evaluate("window.__frames")
    seen = [f["drawn"] for f in frames]
    partial = sorted({n for n in seen if 0 < n < w * h})
    assert len(partial) >= 3, f"tiles did not arrive progressively: {seen}"
    assert seen == sorted(seen), "drawn pixels never decrease"
    assert any(f["leased"] > 0 for f in frames) and any(f["overlay"] > 0 and f["status"] == "running" for f in frames), \
        "tiles in flight were outlined"

    wait_status(pg, "done")
    assert pg.get_attribute("#progress", "aria-valuenow") == "100"
    assert pg.inner_text("#tiles") == "48 / 48 tiles"
    assert "rays/s" in pg.inner_text("#rays") and "—" not in pg.inner_text("#rays")

    with server.client() as c:
        final_png = png(c.get(f"/v1/jobs/{job_id}/image.png").content)
        heat_png = png(c.get(f"/v1/jobs/{job_id}/heatmap.png").content)
        counts = exr_channel0(c.get(f"/v1/jobs/{job_id}/heatmap.exr").content, tmp_path)
    # the render canvas is the final image
    got = canvas(pg, "render", w, h)
    assert (got[..., 3] == 255).all()
    assert np.abs(got[..., :3] - final_png).max() <= 1

    # palette heatmap (the default, as everywhere): exactly the server's heatmap.png
    max_samples = pg.evaluate("window.tessera.view.maxSamples")
    assert max_samples == 64  # adaptive, depth 2: 4^(2+1) camera rays at most
    assert pg.get_attribute("#heatmap-palette", "aria-pressed") == "true"
    pal = canvas(pg, "heatmap", w, h)
    assert np.abs(pal[..., :3] - heat_png).max() <= 1
    assert "capped" in pg.inner_text("#legend")
    pg.screenshot(path=str(web_out / "job_done_palette.png"), full_page=True)
    # grayscale: not blank, and grey = count * 255 / max_samples at sampled pixels
    pg.click("#heatmap-gray")
    assert pg.get_attribute("#heatmap-gray", "aria-pressed") == "true"
    gray = canvas(pg, "heatmap", w, h)
    assert gray[..., 0].std() > 1 and (gray[..., 0] == gray[..., 2]).all()
    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, h, 200), rng.integers(0, w, 200)
    expect = np.clip(np.round(counts[ys, xs] * 255 / max_samples), 0, 255)
    assert np.abs(gray[ys, xs, 0] - expect).max() <= 1
    assert counts.max() > counts.min(), "adaptive sampling spent more rays somewhere"
    assert "0" in pg.inner_text("#legend") and str(max_samples) in pg.inner_text("#legend")
    pg.click("#heatmap-palette")

    # download links return valid images
    hrefs = {a: pg.get_attribute(f"#{a}", "href") for a in ("dl-png", "dl-exr", "dl-ppm", "dl-heatmap-png", "dl-heatmap-exr")}
    with httpx.Client(base_url=server.url, timeout=30) as c:
        for key, href in hrefs.items():
            assert href and href.startswith(f"/v1/jobs/{job_id}/"), (key, href)
            r = c.get(href)
            assert r.status_code == 200, (key, r.status_code)
            if href.endswith(".png"):
                assert Image.open(io.BytesIO(r.content)).size == (w, h)
            elif href.endswith(".exr"):
                assert r.content[:4] == b"\x76\x2f\x31\x01"
                assert exr_channel0(r.content, tmp_path).shape == (h, w)
            else:
                assert r.content.startswith(b"P6") and Image.open(io.BytesIO(r.content)).size == (w, h)
    pg.screenshot(path=str(web_out / "job_done.png"), full_page=True)

    # a finished job opened afresh shows the final images at once
    pg.reload()
    pg.wait_for_function("() => window.tessera && window.tessera.view.status === 'done' && window.tessera.view.received.size === 48")
    assert np.abs(canvas(pg, "render", w, h)[..., :3] - final_png).max() <= 1
    assert pg.get_attribute("#progress", "aria-valuenow") == "100"
    clean(page)


# --------------------------------------------------------------------------- replay, reconnect, cancel, failure


def test_reload_mid_job_replays_then_completes(page, server, tmp_path):
    job = submit_api(server, small_scene(96, 64), name="reload me")
    n = job["progress"]["tiles_total"]
    pg = page.goto(f"/jobs/{job['id']}")
    pg.wait_for_function("() => window.tessera && window.tessera.view.received.size >= 6", timeout=60_000)
    pg.reload()
    # replay: right after the reload, everything done so far is on the canvas at once
    done_now = httpx.get(f"{server.url}/v1/jobs/{job['id']}").json()["progress"]["tiles_done"]
    pg.wait_for_function("(k) => window.tessera && window.tessera.view.received.size >= k", arg=min(done_now, n), timeout=30_000)
    assert pg.evaluate("window.tessera.view.status") in ("running", "done")
    wait_status(pg, "done")
    v = pg.evaluate("({n: window.tessera.view.received.size, dups: window.tessera.view.duplicates})")
    assert v == {"n": n, "dups": 0}
    final = png(httpx.get(f"{server.url}/v1/jobs/{job['id']}/image.png").content)
    assert np.abs(canvas(pg, "render", 96, 64)[..., :3] - final).max() <= 1
    clean(page)


def test_dropped_connection_resumes_without_gaps(page, server):
    # 48 tiles held 0.35 s each by 2 workers: the job outlasts both drops and the reconnect delays between
    job = submit_api(server, small_scene(128, 96), name="flaky network")
    n = job["progress"]["tiles_total"]
    pg = page.goto(f"/jobs/{job['id']}")
    for i, k in enumerate((3, 9)):
        # (after the first drop: once the stream is open again, as drop() closes an open connection)
        pg.wait_for_function("([k, i]) => { const t = window.tessera; return t && t.view.received.size >= k "
                             "&& t.stream.reconnects >= i && t.stream.ws && t.stream.ws.readyState === 1; }",
                             arg=[k, i], timeout=60_000)
        pg.evaluate("window.tessera.stream.drop()")
    wait_status(pg, "done")
    v = pg.evaluate("""() => { const t = window.tessera; return {n: t.view.received.size, dups: t.view.duplicates,
        reconnects: t.stream.reconnects, last: t.stream.lastSeq}; }""")
    assert v["n"] == n and v["dups"] == 0 and v["reconnects"] >= 2, v
    final = png(httpx.get(f"{server.url}/v1/jobs/{job['id']}/image.png").content)
    assert np.abs(canvas(pg, "render", 128, 96)[..., :3] - final).max() <= 1
    clean(page)


def test_cancel_shows_cancelled(page, server):
    job = submit_api(server, small_scene(128, 96), name="cancel me")
    pg = page.goto(f"/jobs/{job['id']}")
    pg.wait_for_function("() => window.tessera && window.tessera.view.received.size >= 1", timeout=60_000)
    pg.click("#cancel")
    wait_status(pg, "cancelled", timeout=30_000)
    assert pg.inner_text("#state") == "cancelled"
    assert "cancelled" in pg.inner_text("#job-message")
    assert pg.is_hidden("#cancel") and pg.is_visible("#delete")
    assert httpx.get(f"{server.url}/v1/jobs/{job['id']}").json()["status"] == "cancelled"
    clean(page)


def test_failed_job_shows_its_reason(page, server):
    job = submit_api(server, small_scene(16, 16), name=CRASH_NAME, priority=5)
    pg = page.goto(f"/jobs/{job['id']}")
    wait_status(pg, "failed", timeout=60_000)
    msg = pg.inner_text("#job-message")
    assert msg.startswith("This job failed:") and "attempts" in msg, msg
    clean(page)


def test_unknown_job_and_unreachable_server_are_said_in_words(page, server):
    pg = page.goto("/jobs/does-not-exist")
    pg.wait_for_selector("#job-missing")
    assert "no job does-not-exist" in pg.inner_text("#job-missing")
    pg.route("**/v1/**", lambda route: route.abort())
    pg.route("**/healthz", lambda route: route.abort())
    pg.goto(server.url + "/")
    pg.wait_for_selector("#banner:not([hidden])")
    assert "Cannot reach the Tessera server" in pg.inner_text("#banner")
    assert "server unreachable" in pg.inner_text("#server-status")
    pg.wait_for_function("() => document.querySelector('#job-list-note')?.textContent.startsWith('Could not load the jobs')")
    assert "Could not load the examples" in pg.inner_text("#validation") or "Could not load the scene schema" in pg.inner_text("#validation")
    clean(page, "the server responded with a status of 404", "net::ERR_FAILED")


def test_a_job_that_never_reached_the_server_is_not_called_rejected(page, server):
    """Render while the server is out of reach: the page says the job was not sent and keeps the scene to send
    again; it does not say the server rejected it (it never saw it)."""
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    scene = pg.input_value("#scene-editor")
    pg.route("**/v1/jobs", lambda route: route.abort() if route.request.method == "POST" else route.continue_())
    pg.click("#submit")
    pg.wait_for_selector("#validation:not([data-state=ok])")
    text = pg.inner_text("#validation")
    assert pg.get_attribute("#validation", "data-state") == "unsent", text
    assert "not sent" in text and "Cannot reach the Tessera server" in text and "rejected" not in text, text
    assert pg.input_value("#scene-editor") == scene and pg.is_enabled("#submit")
    assert pg.url.rstrip("/") == server.url
    clean(page, "net::ERR_FAILED")


# --------------------------------------------------------------------------- layout and keyboard


def test_phone_width_and_keyboard(page_factory, server, web_out):
    p = page_factory(width=390, height=844, device_scale_factor=2, is_mobile=True, has_touch=True)
    pg = p.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.wait_for_selector("#job-list li")
    assert pg.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "no sideways scrolling"
    pg.screenshot(path=str(web_out / "phone_home.png"))
    job = submit_api(server, small_scene(64, 48), name="phone")
    pg.goto(f"{server.url}/jobs/{job['id']}")
    wait_status(pg, "done")
    boxes = [pg.locator(f"#{c}").bounding_box() for c in ("render", "heatmap")]
    assert boxes[1]["y"] >= boxes[0]["y"] + boxes[0]["height"], "canvases stack at phone width"
    assert all(b["x"] >= 0 and b["x"] + b["width"] <= 390 for b in boxes)
    assert pg.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    pg.screenshot(path=str(web_out / "phone_job.png"), full_page=True)
    clean(p)

    # keyboard: Tab reaches the editor, the options and the Render button; Enter in a field submits
    k = page_factory()
    pg = k.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    reached = []
    for _ in range(20):
        pg.keyboard.press("Tab")
        reached.append(pg.evaluate("document.activeElement.id || document.activeElement.tagName"))
        if reached[-1] == "submit":
            break
    for target in ("example", "scene-editor", "job-name", "submit"):
        assert target in reached, reached
    pg.focus("#job-name")
    pg.keyboard.type("keyboard")
    pg.keyboard.press("Enter")
    pg.wait_for_url("**/jobs/*")
    pg.wait_for_selector("#state")
    pg.keyboard.press("Tab")
    assert pg.evaluate("document.activeElement.textContent").strip() in ("Skip to content", "Tessera")
    clean(k)
