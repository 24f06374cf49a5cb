"""Progressive jobs by passes in real Chromium: pass 0 shows the whole frame and later passes refine it in place,
a finished job is refined from its page (Refine, POST /v1/jobs/{id}/continue) and the page follows it, a time
limit is set when submitting, and a stream the server ends with an error event (a damaged store) is said in
words instead of hanging or retrying."""

from __future__ import annotations

import sqlite3

import numpy as np

from .conftest import Page, ServerProc, small_scene
from .test_web_job_extras import BLOCK_WEBSOCKETS
from .test_web_ui import canvas, clean, png, set_editor, submit_api, wait_status, workers_paused


def progressive_scene(width: int = 64, height: int = 48, target: float = 0.02, max_spp: int = 16) -> dict:
    scene = small_scene(width, height)
    scene["sampling"] = {"mode": "progressive", "target_error": target, "max_spp": max_spp, "seed": 3}
    return scene


# Installed before the page's scripts: at every update of the job head (each tile event rewrites #pass's data
# attributes) it records what the page shows, so the test sees each state of the frame however slowly it runs.
RECORD_PASSES = """
window.__passFrames = [];
new MutationObserver(() => {
  const v = window.tessera && window.tessera.view, c = document.getElementById('render');
  const p = document.getElementById('pass');
  if (!v || !c || !p || p.dataset.pass === undefined) return;
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let drawn = 0, sum = 0;
  for (let i = 0; i < d.length; i += 4) { drawn += d[i + 3] === 255; sum = (sum * 31 + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) >>> 0; }
  const s = document.getElementById('spent');
  window.__passFrames.push({drawn, sum, covered: +p.dataset.covered, pass: +p.dataset.pass,
    refinements: +p.dataset.refinements, status: v.status, samples: +s.dataset.samples});
}).observe(document, {subtree: true, attributes: true, attributeFilter: ['data-covered']});
"""


def test_pass_0_shows_the_whole_frame_then_later_passes_refine_it_in_place(page, page_factory, server, web_out):
    page.page.add_init_script(RECORD_PASSES)
    W, H = 64, 48
    # the page is following the job before any worker takes it, so it sees every pass land
    with workers_paused(server):
        job = submit_api(server, progressive_scene(W, H), name="by passes", tile_size=16)
        pg = page.goto(f"/jobs/{job['id']}")
        pg.wait_for_selector("#connection[data-state=live]")
        assert pg.get_attribute("#pass", "data-covered") == "0"
    n = job["progress"]["tiles_total"]
    pg.wait_for_function("(n) => +document.getElementById('pass').dataset.covered === n", arg=n, timeout=120_000)
    pg.screenshot(path=str(web_out / "job_pass0.png"))
    wait_status(pg, "done", timeout=180_000)
    frames = pg.evaluate("window.__passFrames")
    full = next(i for i, f in enumerate(frames) if f["covered"] == n)
    first, last = frames[full], frames[-1]
    # pass 0 painted every pixel of the canvas while the job was still running, before the last pass landed
    assert first["drawn"] == W * H and first["status"] == "running", first
    assert last["pass"] > first["pass"] and last["refinements"] > first["refinements"], (first, last)
    assert last["samples"] > first["samples"]
    # each pass replaced the tile's pixels: never more tiles than the grid, and the picture changed in place
    assert pg.evaluate("({n: tessera.view.received.size, dups: tessera.view.duplicates})") == {"n": n, "dups": 0}
    assert any(f["sum"] != first["sum"] for f in frames[full + 1:]), "no later pass changed the frame"
    assert all(f["drawn"] == W * H for f in frames[full:])
    # the final canvas is the served image; the page says what the passes achieved
    with server.client() as c:
        done = c.get(f"/v1/jobs/{job['id']}").json()
        final = png(c.get(f"/v1/jobs/{job['id']}/image.png").content)
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - final).max() <= 1
    # (the page reads the achieved error from the job record once the final event is in)
    pg.wait_for_function("(m) => +document.getElementById('achieved').dataset.mean === m", arg=done["progress"]["error"]["mean"])
    assert "at target 0.02" in pg.inner_text("#achieved")
    assert pg.get_attribute("#spent", "data-samples") == str(done["progress"]["samples"])
    assert f"pass {last['pass']}" in pg.inner_text("#pass")
    # the heatmap can show the per-pixel error estimate the tiles carried
    pg.click("#heatmap-error")
    assert pg.get_attribute("#heatmap", "data-quantity") == "error"
    assert "target 0.02" in pg.inner_text("#legend")
    pg.screenshot(path=str(web_out / "job_passes_error.png"))
    clean(page)

    # replayed over SSE (WebSockets blocked): the same frame, with the error estimate from the base64 field
    sse = page_factory()
    sse.page.add_init_script(BLOCK_WEBSOCKETS)
    spg = sse.goto(f"/jobs/{job['id']}")
    spg.wait_for_function("() => window.tessera && tessera.stream.finished && tessera.stream.transport === 'sse'", timeout=60_000)
    assert np.abs(canvas(spg, "render", W, H)[..., :3] - final).max() <= 1
    spg.click("#heatmap-error")
    assert canvas(spg, "heatmap", W, H).tolist() == canvas(pg, "heatmap", W, H).tolist()
    clean(sse)


def test_time_limit_on_submit_and_refine_a_finished_job(page, server, web_out):
    W, H = 48, 32
    scene = progressive_scene(W, H, target=0.05, max_spp=16)
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    # the first example is progressive (the field enabled); a scene of the quadrant scheme disables it (waited
    # on: the validation state may still read ok from the example when the editor changes)
    set_editor(pg, small_scene())
    pg.wait_for_function("() => document.getElementById('job-time-limit').disabled", timeout=30_000)
    pg.wait_for_selector("#validation[data-state=ok]")
    assert pg.is_disabled("#job-time-limit")  # not a progressive scene
    # a scene without a sampling block samples as the schema's default says (progressive): the field is offered
    bare = {k: v for k, v in small_scene().items() if k != "sampling"}
    set_editor(pg, bare)
    pg.wait_for_function("() => !document.getElementById('job-time-limit').disabled", timeout=30_000)
    assert "progressive" in pg.text_content("#validation")
    set_editor(pg, scene)
    pg.wait_for_function("() => !document.getElementById('job-time-limit').disabled")
    pg.fill("#job-name", "refine me")
    pg.fill("#job-tile-size", "16")
    pg.fill("#job-time-limit", "600")
    pg.click("#submit")
    pg.wait_for_url("**/jobs/*")
    job_id = pg.url.rstrip("/").rsplit("/", 1)[1]
    with server.client() as c:
        assert c.get(f"/v1/jobs/{job_id}").json()["meta"]["time_limit"] == 600
    wait_status(pg, "done", timeout=180_000)
    pg.wait_for_selector("#refine:not([hidden])")
    with server.client() as c:
        first = png(c.get(f"/v1/jobs/{job_id}/image.png").content)
        err0 = c.get(f"/v1/jobs/{job_id}").json()["progress"]["error"]
    before = canvas(pg, "render", W, H)[..., :3]
    assert np.abs(before - first).max() <= 1

    pg.click("#refine")
    pg.wait_for_selector("#refine-form:not([hidden])")
    # what the server refuses is said beside the field it names, and nothing is continued
    for field, value, words in (("target_error", "0.5", "looser"), ("max_spp", "4", "below")):
        for f in ("target_error", "max_spp"):
            pg.fill(f"#refine-{f}", "")
        pg.fill(f"#refine-{field}", value)
        pg.click("#refine-submit")
        pg.wait_for_selector(f"#refine-{field}-error:not(:empty)")
        text = pg.inner_text(f"#refine-{field}-error")
        assert text.startswith(f"{field}:") and words in text, text
        assert pg.get_attribute(f"#refine-{field}", "aria-invalid") == "true"
    pg.fill("#refine-max_spp", "")
    pg.fill("#refine-target_error", "")
    pg.click("#refine-submit")
    pg.wait_for_selector("#refine-error:not([hidden])")
    assert "give target_error, max_spp or time_limit" in pg.inner_text("#refine-error")
    pg.screenshot(path=str(web_out / "job_refine_problems.png"))
    with server.client() as c:
        assert c.get(f"/v1/jobs/{job_id}").json()["revision"] == 0

    pg.fill("#refine-target_error", "0.01")
    pg.click("#refine-submit")
    pg.wait_for_function("() => document.getElementById('pass').dataset.revision === '1'", timeout=60_000)
    assert pg.is_hidden("#refine-form")
    wait_status(pg, "done", timeout=180_000)
    with server.client() as c:
        job = c.get(f"/v1/jobs/{job_id}").json()
        final = png(c.get(f"/v1/jobs/{job_id}/image.png").content)
    assert job["revision"] == 1 and job["status"] == "done"
    after = canvas(pg, "render", W, H)[..., :3]
    assert np.abs(after - final).max() <= 1  # the page ends with the refined image the server serves
    assert np.abs(after - before).max() > 1  # ... which is not the one it had
    assert job["progress"]["error"]["mean"] < err0["mean"]
    pg.wait_for_function("(m) => +document.getElementById('achieved').dataset.mean === m", arg=job["progress"]["error"]["mean"])
    n = job["progress"]["tiles_total"]
    assert pg.evaluate("({n: tessera.view.received.size, dups: tessera.view.duplicates})") == {"n": n, "dups": 0}

    # opened afresh, the page replays both revisions (the stream ends at the first final) and ends the same
    pg.reload()
    pg.wait_for_function("() => window.tessera && tessera.view.streamRevision === 1 && tessera.stream.finished", timeout=60_000)
    wait_status(pg, "done")
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - final).max() <= 1
    # the job list shows the refined image too: its thumbnail's address names the revision, so the image the
    # browser cached before the continue is not the one shown
    pg.goto(server.url + "/")
    pg.wait_for_function(f"() => {{ const i = document.querySelector(\"li[data-id='{job_id}'] img\"); "
                         "return i && i.src.endsWith('/image.png?rev=1') && i.naturalWidth > 0; }")
    clean(page, "the server responded with a status of 422")  # the refused refinements above


# ------------------------------------------------------------------ a stream the server ends with an error


def damage_results(db_path) -> int:
    """Break the chain of every overflow page of the stored tile results (the first 4 bytes of an overflow page are
    the next page's number): the jobs and their event log stay readable, a tile's pixels do not. Returns the links
    broken: the pages that had a next page (a blob's last overflow page has none, and SQLite never reads past it,
    so breaking it damages nothing: the blobs must span two overflow pages or more at the store's page size)."""
    db = sqlite3.connect(db_path)
    try:
        db.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()
        size = db.execute("PRAGMA page_size").fetchone()[0]
        pages = [r[0] for r in db.execute("SELECT pageno FROM dbstat WHERE name = 'results' AND pagetype = 'overflow'")]
    finally:
        db.close()
    broken = 0
    with open(db_path, "r+b") as f:
        for p in pages:
            f.seek((p - 1) * size)
            broken += f.read(4) != b"\0\0\0\0"
            f.seek((p - 1) * size)
            f.write(b"\xff\xff\xff\xff")
    return broken


def test_a_stream_the_server_ends_with_an_error_is_shown_and_not_retried(browser, tmp_path, web_out):
    data = tmp_path / "damaged"
    srv = ServerProc(data, workers=1)
    srv.start()
    try:
        job = submit_api(srv, small_scene(96, 96), name="damaged", tile_size=96)  # a result of several pages
        assert srv.wait_job(job["id"], timeout=120)["status"] == "done"
    finally:
        srv.stop()
    assert damage_results(data / "tessera.db") > 0
    srv = ServerProc(data, workers=0)
    srv.start()
    try:
        for blocked in (False, True):  # the WebSocket stream, then the SSE one
            ctx = browser.new_context(viewport={"width": 1200, "height": 800})
            try:
                p = Page(ctx.new_page(), srv.url)
                p.page.set_default_timeout(30_000)
                sockets = []
                p.page.on("websocket", lambda ws: sockets.append(ws.url))
                if blocked:
                    p.page.add_init_script(BLOCK_WEBSOCKETS)
                pg = p.goto(f"/jobs/{job['id']}")
                pg.wait_for_selector("#stream-error:not([hidden])", timeout=60_000)
                text = pg.inner_text("#stream-error")
                assert "The live view stopped" in text and "store" in text, text
                assert pg.get_attribute("#connection", "data-state") == "failed"
                pg.screenshot(path=str(web_out / f"job_stream_error_{'sse' if blocked else 'ws'}.png"))
                assert pg.get_attribute("#connection", "data-transport") == ("sse" if blocked else "websocket")
                # the stream is closed and nothing is scheduled to reopen it: no retry loop
                state = pg.evaluate("({ws: tessera.stream.ws, es: tessera.stream.es, failed: !!tessera.stream.failed,"
                                    " finished: tessera.stream.finished})")
                assert state["ws"] is None and state["es"] is None and state["failed"] and not state["finished"], state
                if not blocked:
                    assert len(sockets) == 1, sockets
                    # Reconnect tries again once, and the same error is shown again
                    pg.click("#stream-retry")
                    pg.wait_for_function("() => tessera.stream.failed && document.getElementById('stream-error').hidden === false"
                                         " && document.getElementById('connection').dataset.state === 'failed'")
                    assert len(sockets) == 2, sockets
                clean(p, "the server responded with a status of 503")
            finally:
                ctx.close()
    finally:
        srv.stop()
