"""A denoised job in real Chromium (issue 12 item 6): the raw tiles stream in as always, and once the job is done
the render canvas shows the denoised image (= image.png) with a Denoised / Raw toggle (raw = image.png?raw=1);
the editor's Denoise box submits `"denoise": true`."""

from __future__ import annotations

import httpx
import numpy as np
import pytest

from renderer.denoise import available
from svc_helpers import soft_shadow_scene

from .test_web_ui import canvas, clean, png, set_editor, submit_api, wait_status

pytestmark = pytest.mark.skipif(not available(), reason="pyoidn (Open Image Denoise) is not installed")

W, H = 48, 32
NOISY = soft_shadow_scene(W, H)


def test_done_denoised_job_shows_the_denoised_image_with_a_raw_toggle(page, server, web_out):
    job = submit_api(server, NOISY, name="denoised", denoise=True, tile_size=16)
    plain = submit_api(server, NOISY, name="not denoised", tile_size=16)
    pg = page.goto(f"/jobs/{job['id']}")
    pg.wait_for_selector("#render-toggle")
    assert pg.is_disabled("#render-denoised")  # until the job is done and denoised
    wait_status(pg, "done")
    pg.wait_for_selector("#render[data-shown=denoised]", timeout=60_000)
    with server.client() as c:
        denoised = png(c.get(f"/v1/jobs/{job['id']}/image.png").content)
        raw = png(c.get(f"/v1/jobs/{job['id']}/image.png?raw=1").content)
    assert np.abs(denoised - raw).max() > 8  # denoising visibly changed the picture
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - denoised).max() <= 1
    assert pg.get_attribute("#render-denoised", "aria-pressed") == "true"
    assert "Denoised" in pg.inner_text("#render-hint")
    # its tiles carry an error estimate (for the blend), but a job with no target_error offers no error view
    with server.client() as c:
        events = c.get(f"/v1/jobs/{job['id']}/events").text
    assert '"error_f32"' in events
    assert pg.query_selector("#heatmap-quantity").is_hidden() and pg.evaluate("tessera.view.errorPx") is None
    pg.screenshot(path=str(web_out / "job_denoised.png"))
    pg.click("#render-raw")
    assert pg.get_attribute("#render", "data-shown") == "raw"
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - raw).max() <= 1  # the streamed tiles, as traced
    pg.click("#render-denoised")
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - denoised).max() <= 1
    # the downloads offer the raw render and the EXR with AOV channels
    assert pg.get_attribute("#dl-raw-png", "href").endswith("/image.png?raw=1")
    assert pg.get_attribute("#dl-exr-aovs", "href").endswith("/image.exr?aovs=1")
    assert pg.get_attribute("#dl-exr-aovs", "download").endswith("-image-aovs.exr")
    clean(page)

    # a job without denoising has no toggle, and its canvas is its image
    pg = page.goto(f"/jobs/{plain['id']}")
    wait_status(pg, "done")
    assert pg.query_selector("#render-toggle").is_hidden() and pg.query_selector("#dl-raw-png") is None
    pg.wait_for_function("() => tessera.view.received.size === tessera.view.tilesTotal")
    assert np.abs(canvas(pg, "render", W, H)[..., :3] - raw).max() <= 1
    clean(page)


def test_editor_denoise_box_submits_a_denoised_job(page, server):
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    set_editor(pg, NOISY)
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.check("#job-denoise")
    assert pg.is_checked("#job-aovs") and pg.is_disabled("#job-aovs")  # denoising needs the AOVs
    pg.uncheck("#job-denoise")  # changing one's mind gives the AOVs box back as it was: unticked
    assert not pg.is_checked("#job-aovs") and pg.is_enabled("#job-aovs")
    pg.check("#job-denoise")
    pg.click("#submit")
    pg.wait_for_function("() => location.pathname.startsWith('/jobs/')")
    job_id = pg.url.rstrip("/").rsplit("/", 1)[1]
    job = httpx.get(f"{server.url}/v1/jobs/{job_id}").json()
    assert job["denoise"] is True and job["aovs"] is True
    wait_status(pg, "done")
    pg.wait_for_selector("#render[data-shown=denoised]", timeout=60_000)
    # the AOVs box alone: a job with AOVs (any sampling mode), not denoised
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    set_editor(pg, {**NOISY, "sampling": {"mode": "adaptive", "max_depth": 1}})
    pg.wait_for_selector("#validation[data-state=ok]")
    pg.check("#job-aovs")
    pg.click("#submit")
    pg.wait_for_function("(old) => location.pathname.startsWith('/jobs/') && !location.pathname.endsWith(old)", arg=job_id)
    job = httpx.get(f"{server.url}/v1/jobs/{pg.url.rstrip('/').rsplit('/', 1)[1]}").json()
    assert job["aovs"] is True and job["denoise"] is False
    wait_status(pg, "done")
    assert pg.get_attribute("#dl-exr-aovs", "href").endswith("/image.exr?aovs=1")
    assert pg.query_selector("#render-toggle").is_hidden()
    clean(page)


def test_the_denoise_box_follows_a_scene_that_asks_to_be_denoised(page, server):
    # a scene's image.denoise ticks the box (the translucency example's), a scene without it unticks it, and the
    # box unticked on a scene that asks submits "denoise": false: the raw render
    asking = {**NOISY, "image": {**NOISY["image"], "denoise": True}}
    checked = "() => document.querySelector('#job-denoise').checked"
    pg = page.goto("/")
    pg.wait_for_selector("#validation[data-state=ok]")
    set_editor(pg, NOISY)
    pg.wait_for_selector("#validation[data-state=ok]")
    assert not pg.is_checked("#job-denoise")
    set_editor(pg, asking)
    pg.wait_for_function(checked)
    assert pg.is_checked("#job-aovs") and pg.is_disabled("#job-aovs")
    set_editor(pg, NOISY)
    pg.wait_for_function(f"() => !({checked})()")
    assert not pg.is_checked("#job-aovs")
    set_editor(pg, asking)
    pg.wait_for_function(checked)
    pg.uncheck("#job-denoise")
    pg.click("#submit")
    pg.wait_for_function("() => location.pathname.startsWith('/jobs/')")
    job = httpx.get(f"{server.url}/v1/jobs/{pg.url.rstrip('/').rsplit('/', 1)[1]}").json()
    assert job["denoise"] is False
    wait_status(pg, "done")
    assert pg.query_selector("#render-toggle").is_hidden()
    clean(page)
