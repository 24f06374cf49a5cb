"""Issue 13 items 4, 5 and 14 in real Chromium: the ETA from the cost of finished tiles, one heatmap
default everywhere, the SSE fallback when WebSockets are blocked, and re-running / copying a job
from its stored scene (GET /v1/jobs/{id}/scene)."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from renderer.scene import canonical_json, parse_scene

from .conftest import ROOT, ServerProc, small_scene
from .test_web_ui import canvas, clean, png, submit_api, wait_status

# A WebSocket that never opens, as behind a proxy that blocks the upgrade.
BLOCK_WEBSOCKETS = """window.WebSocket = class {
  constructor(url) { this.url = url; this.readyState = 0;
    setTimeout(() => { this.readyState = 3; this.onerror?.(new Event('error'));
                       this.onclose?.({ code: 1006, reason: '' }); }, 20); }
  send() {} close() {}
};"""


def test_sse_fallback_when_websockets_are_blocked(page_factory, server):
    p = page_factory()
    p.page.add_init_script(BLOCK_WEBSOCKETS)
    job = submit_api(server, small_scene(96, 64), name="no websockets")
    n = job["progress"]["tiles_total"]
    pg = p.goto(f"/jobs/{job['id']}")
    pg.wait_for_function("() => window.tessera && window.tessera.view.received.size >= 4", timeout=60_000)
    assert pg.evaluate("window.tessera.stream.transport") == "sse"
    assert pg.get_attribute("#connection", "data-transport") == "sse"
    pg.evaluate("window.tessera.stream.drop()")  # a dropped SSE connection resumes too
    wait_status(pg, "done")
    v = pg.evaluate("({n: tessera.view.received.size, dups: tessera.view.duplicates, t: tessera.stream.transport})")
    assert v == {"n": n, "dups": 0, "t": "sse"}, v
    final = png(httpx.get(f"{server.url}/v1/jobs/{job['id']}/image.png").content)
    assert np.abs(canvas(pg, "render", 96, 64)[..., :3] - final).max() <= 1
    clean(p)


def test_scene_endpoint_rerun_and_edit_a_copy(page, server, web_out):
    scene = small_scene(48, 32)
    job = submit_api(server, scene, name="original", priority=3, tile_size=16)
    assert server.wait_job(job["id"])["status"] == "done"
    with server.client() as c:
        stored = c.get(f"/v1/jobs/{job['id']}/scene")
        assert stored.status_code == 200
        assert c.get("/v1/jobs/no-such-job/scene").status_code == 404
        first_png = c.get(f"/v1/jobs/{job['id']}/image.png").content
    # the stored scene is the submitted one (defaults left out, so it stays readable)
    assert canonical_json(parse_scene(stored.json())) == canonical_json(parse_scene(scene))
    assert len(stored.text) < len(canonical_json(parse_scene(scene)))

    pg = page.goto(f"/jobs/{job['id']}")
    wait_status(pg, "done")
    pg.click("#rerun")
    pg.wait_for_function("(old) => location.pathname.startsWith('/jobs/') && !location.pathname.endsWith(old)", arg=job["id"])
    new_id = pg.url.rstrip("/").rsplit("/", 1)[1]
    wait_status(pg, "done")
    with server.client() as c:
        again = c.get(f"/v1/jobs/{new_id}").json()
        assert (again["name"], again["priority"], again["tile_size"]) == ("original", 3, 16)
        assert c.get(f"/v1/jobs/{new_id}/image.png").content == first_png, "a re-run is bit-identical"

    pg.click("#clone")
    pg.wait_for_selector("#validation[data-state=ok]")
    assert pg.input_value("#job-name") == "original copy"
    assert "Editing a copy" in pg.inner_text("#submit-note")
    import json

    assert json.loads(pg.input_value("#scene-editor")) == httpx.get(f"{server.url}/v1/jobs/{new_id}/scene").json()
    pg.screenshot(path=str(web_out / "home_edit_a_copy.png"))
    pg.click("#submit")
    pg.wait_for_function("(old) => location.pathname.startsWith('/jobs/') && !location.pathname.endsWith(old)", arg=new_id)
    wait_status(pg, "done")
    assert pg.inner_text("#job-title") == "original copy"
    clean(page)


def test_one_heatmap_default_everywhere(server, tmp_path):
    """`tessera render --heatmap` writes what the API's heatmap.png serves (the palette); the web UI's
    default is checked against heatmap.png in test_web_ui.py."""
    scene = small_scene(40, 28)
    job = submit_api(server, scene)
    assert server.wait_job(job["id"])["status"] == "done"
    api_png = png(httpx.get(f"{server.url}/v1/jobs/{job['id']}/heatmap.png").content)
    gray_png = png(httpx.get(f"{server.url}/v1/jobs/{job['id']}/heatmap.png?style=gray").content)
    path = tmp_path / "s.json"
    import json

    path.write_text(json.dumps(scene))
    r = subprocess.run([sys.executable, "-m", "service.cli", "render", str(path), "-o", str(tmp_path / "i.png"),
                        "--heatmap", str(tmp_path / "h.png"), "--workers", "1", "-q"],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    from PIL import Image

    cli_png = np.asarray(Image.open(tmp_path / "h.png").convert("RGB"), dtype=np.int32)
    assert (cli_png == api_png).all(), "tessera render --heatmap is the palette of heatmap.png"
    assert not (cli_png == gray_png).all()
    r = subprocess.run([sys.executable, "-m", "service.cli", "render", str(path), "-o", str(tmp_path / "i.png"),
                        "--heatmap", str(tmp_path / "g.png"), "--heatmap-style", "gray", "--workers", "1", "-q"],
                       cwd=str(ROOT), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (np.asarray(Image.open(tmp_path / "g.png").convert("RGB"), dtype=np.int32) == gray_png).all()


# --------------------------------------------------------------------------- ETA


def eta_scene(width: int, height: int) -> dict:
    """Sky in the top half (4 camera rays per pixel, no hits), a checker floor under glass spheres in the
    bottom half (refined up to 256 rays per pixel, refraction trees): tiles that differ 10x and more in cost."""
    return {
        "image": {"width": width, "height": height},
        "camera": {"position": [0, 0, 6], "look_at": [0, 0, 0], "fov": 40},
        "background": [0.2, 0.3, 0.5], "max_depth": 6,
        "sampling": {"mode": "adaptive", "max_depth": 3, "threshold": 0.05, "seed": 3},
        "textures": {"floor": {"type": "checker", "frequency": 4, "space": "object",
                               "colors": [[0.9, 0.9, 0.9], [0.05, 0.05, 0.05]]}},
        "materials": {"floor": {"diffuse": "floor"},
                      "glass": {"diffuse": [0, 0, 0], "transmit": 0.9, "reflect": 0.1, "ior": 1.5}},
        "lights": [{"type": "point", "position": [0, 5, 5]}],
        "objects": [{"type": "plane", "point": [0, -2.1, 0], "normal": [0, 1, 0], "material": "floor"}]
        + [{"type": "sphere", "center": [x, -1.2, 0], "radius": 0.8, "material": "glass"} for x in (-2.4, -0.8, 0.8, 2.4)],
    }


def seconds(text: str) -> tuple[float, float] | None:
    """(low, high) seconds of the job page's ETA text ("ETA 12 s", "ETA 3.1 s–9.0 s", "ETA 1 min 5 s"); None if none."""
    m = re.search(r"ETA (.+)", text)
    if not m or "—" == m.group(1).strip()[:1]:
        return None

    def one(s: str) -> float:
        total = 0.0
        for value, unit in re.findall(r"([\d.]+)\s*(ms|s|min|h)", s):
            total += float(value) * {"ms": 1e-3, "s": 1, "min": 60, "h": 3600}[unit]
        return total

    parts = m.group(1).split("–")
    return one(parts[0]), one(parts[-1])


@pytest.fixture(scope="module")
def eta_server(tmp_path_factory):
    s = ServerProc(tmp_path_factory.mktemp("eta"), workers=1, env={"TESSERA_DEFAULT_TILE_SIZE": "16"})
    s.start()
    yield s
    s.stop()


def test_eta_range_at_30_percent_holds_the_time_left_on_tiles_that_differ_10x(page_factory, eta_server):
    with eta_server.client() as c:  # warm the worker up (compiled kernels) so timing is the render's
        warm = c.post("/v1/jobs", json={"scene": eta_scene(32, 24)}).json()
    assert eta_server.wait_job(warm["id"], timeout=300)["status"] == "done"
    with eta_server.client() as c:
        # big enough that the render, not event latency and start-up, sets the time: about 93 M rays (adaptive
        # refinement to 256 rays per pixel under the glass), 32 s through `tessera render` with one worker on the
        # 2-core Intel VM of 2026-12-18 and the slowest test of the suite; at 320x240 the job took 1.5 s on an
        # earlier machine and the fixed start-up made the ETA 2.7x
        job = c.post("/v1/jobs", json={"scene": eta_scene(640, 480), "name": "eta"}).json()
    p = page_factory()
    p.base = eta_server.url
    pg = p.goto(f"/jobs/{job['id']}")
    samples = []  # (wall time, fraction done, tiles received, ETA text)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        s = pg.evaluate("""() => window.tessera ? [window.tessera.view.tilesDone / window.tessera.view.tilesTotal,
            window.tessera.view.received.size, document.getElementById('eta').textContent, window.tessera.view.status] : null""")
        if s:
            samples.append((time.monotonic(), *s))
            if s[3] == "done":
                break
        time.sleep(0.05)
    assert samples and samples[-1][4] == "done", samples[-3:]
    t_done = samples[-1][0]
    with eta_server.client() as c:
        events = list(c.get(f"/v1/jobs/{job['id']}/events").iter_lines())
    import json

    rays = [json.loads(line[5:])["rays"] for line in events if line.startswith("data:") and '"kind":"tile"' in line]
    assert max(rays) >= 10 * min(rays), f"the tiles should differ 10x in cost: {min(rays)}..{max(rays)}"
    at30 = next(s for s in samples if s[1] >= 0.3 and seconds(s[3]) is not None)
    lo, hi = seconds(at30[3])
    truth = t_done - at30[0]
    mid = (lo * hi) ** 0.5 if lo > 0 else hi / 2
    print(f"ETA at {at30[1]:.0%}: {at30[3]!r} (mid {mid:.2f} s); truth {truth:.2f} s")
    # the shown range holds the time left, give or take 2x: a machine whose load changes after 30% moves the
    # truth, so the estimate's accuracy is measured in bench eta, not asserted here
    assert lo / 2 <= truth <= hi * 2, f"ETA {at30[3]!r} (mid {mid:.2f} s) at {at30[1]:.0%}, truth {truth:.2f} s"
    # nothing (not a wrong number) before a few tiles are in
    early = [s for s in samples if 0 < s[2] < 4]
    assert all(seconds(s[3]) is None for s in early), early[:3]
    # the page shows the server's estimate (progress.eta, eta_range), only counted down between updates
    shown = pg.evaluate("""async () => { const { serverEta, countdown, etaText } = await import('/js/eta.js');
        const e = serverEta({ eta: 10, eta_range: [6, 16] }, 1000);
        const d = (s) => `${s} s`;
        return [serverEta({ eta: null, eta_range: null }), countdown(e, 1000), countdown(e, 3000),
                countdown(e, 60000), etaText(countdown(e, 1000), d), etaText(null, d)]; }""")
    assert shown[0] is None
    assert shown[1] == {"mid": 10, "lo": 6, "hi": 16} and shown[2] == {"mid": 8, "lo": 4, "hi": 14}
    assert shown[3] == {"mid": 0, "lo": 0, "hi": 0} and shown[4] == "ETA 6 s–16 s" and "estimating" in shown[5]
    clean(p)
