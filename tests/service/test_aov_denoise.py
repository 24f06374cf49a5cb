"""AOVs and denoising through the API (issue 12 items 5 and 6): the job options `aovs` and `denoise`, the AOV
channels of image.exr?aovs=1, the denoised image with the raw one at ?raw=1, and a restart between the last tile
and the denoise.  In-process (TestClient + a Worker thread on the real renderer), on 48x32 images."""

from __future__ import annotations

import io
import struct
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from renderer import imageio
from renderer.assets import AssetResolver
from renderer.denoise import available, denoise, denoise_film
from renderer.render import render
from renderer.scene import parse_scene
from renderer.tiles import Tile, TileResult
from service import results, tileblob
from service.app import create_app
from service.settings import Settings
from service.worker import Worker
from svc_helpers import soft_shadow_scene

W, H = 48, 32
SOFT = soft_shadow_scene(W, H)
AOV_NAMES = ["albedo.R", "albedo.G", "albedo.B", "N.X", "N.Y", "N.Z", "Z", "id"]
needs_oidn = pytest.mark.skipif(not available(), reason="pyoidn (Open Image Denoise) is not installed")


def soft(**sampling) -> dict:
    return {**SOFT, "sampling": {**SOFT["sampling"], **sampling}} if sampling else dict(SOFT)


@pytest.fixture
def service(tmp_path):
    """make() -> (app, worker) on one data folder: calling it again is a restart of the API (same tessera.db)."""
    settings = Settings(data_dir=tmp_path / "d", renderer="real", default_tile_size=16, allowed_hosts="testserver")

    def make():
        app = create_app(settings)
        return app, Worker(settings, queue=app.state.queue)

    return make


def run_jobs(client: TestClient, worker: Worker, bodies: list[dict]) -> list[str]:
    """Submit `bodies`, render them with `worker` in a thread until all are done; return the job ids."""
    ids = []
    for body in bodies:
        r = client.post("/v1/jobs", json=body)
        assert r.status_code == 202, r.text
        ids.append(r.json()["id"])
    t = threading.Thread(target=worker.run, daemon=True)
    t.start()
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            states = [client.get(f"/v1/jobs/{j}").json()["status"] for j in ids]
            if all(s == "done" for s in states):
                break
            assert "failed" not in states, [client.get(f"/v1/jobs/{j}").json()["error"] for j in ids]
            time.sleep(0.05)
        else:
            raise TimeoutError(states)
    finally:
        worker.stop.set()
        t.join(30)
    return ids


def exr(data: bytes, tmp_path) -> tuple[np.ndarray, list[str]]:
    path = tmp_path / f"x{time.monotonic_ns()}.exr"
    path.write_bytes(data)
    return imageio.read_exr_channels(path)


def png(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), np.int32)


def reference(doc: dict, **kw):
    return render(parse_scene(doc), AssetResolver(), tile_size=16, **kw)


def test_aovs_are_extra_exr_channels_named_as_openexr_users_expect(service, tmp_path):
    app, worker = service()
    with TestClient(app) as c:
        modes = {"uniform": soft(), "progressive": soft(mode="progressive", max_spp=8),
                 "adaptive": {**SOFT, "sampling": {"mode": "adaptive", "max_depth": 1, "seed": 1}}}
        ids = run_jobs(c, worker, [{"scene": scene, "aovs": True} for scene in modes.values()] + [{"scene": soft()}])
        uni, plain = ids[0], ids[-1]
        job = c.get(f"/v1/jobs/{uni}").json()
        assert job["aovs"] is True and job["denoise"] is False and job["links"]["image_exr_aovs"].endswith("?aovs=1")
        for jid, (mode, scene) in zip(ids, modes.items()):  # the service asks the renderer the same in every mode
            r = c.get(f"/v1/jobs/{jid}/image.exr?aovs=1")
            assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
            px, names = exr(r.content, tmp_path)
            assert px.shape == (H, W, len(names)) and names[:3] == ["R", "G", "B"], names
            # (OpenEXR stores channels by name, so they come back in its order, not the order written)
            # the error estimate: progressive always, uniform (2 spp here) and adaptive when AOVs are asked for
            assert set(names) == {"R", "G", "B", "samples", "error", *AOV_NAMES}
            ch = {n: px[..., i] for i, n in enumerate(names)}
            albedo = np.stack([ch["albedo.R"], ch["albedo.G"], ch["albedo.B"]], -1)
            normal = np.stack([ch["N.X"], ch["N.Y"], ch["N.Z"]], -1)
            ids_ = ch["id"]
            hit = ids_ >= 0
            assert set(np.unique(ids_)) == {-1.0, 0.0, 1.0}  # sky, floor, sphere
            assert albedo.min() >= 0 and albedo.max() <= 1
            np.testing.assert_allclose(albedo[H // 2, W // 2], [0.8, 0.1, 0.1], atol=1e-5)  # the red sphere
            norm = np.linalg.norm(normal, axis=-1)
            # N is averaged over the pixel's samples (shorter on silhouettes); id is the first sample's object
            assert np.median(norm[hit]) > 0.999 and norm.max() < 1 + 1e-4 and np.all(ids_[norm < 1e-6] == -1)
            assert ch["N.Y"][-1, 0] > 0.99  # the floor faces up
            assert np.all(ch["Z"][hit] > 0) and np.all(np.isfinite(ch["Z"][hit])) and np.all(np.isinf(ch["Z"][~hit]))
            # the AOVs are the renderer's own, and asking for them leaves the image as it is
            film = reference(scene, aovs=True)
            np.testing.assert_array_equal(ch["id"], film.aovs["id"])
            np.testing.assert_allclose(albedo, film.aovs["albedo"], atol=1e-6)
            np.testing.assert_array_equal(px[..., :3], film.rgb)
            plain_px, plain_names = exr(c.get(f"/v1/jobs/{jid}/image.exr").content, tmp_path)
            assert not set(AOV_NAMES) & set(plain_names) and np.array_equal(plain_px[..., :3], px[..., :3])
        # a job rendered without AOVs, or AOVs in a format that has no channels: a 4xx naming aovs
        r = c.get(f"/v1/jobs/{plain}/image.exr?aovs=1")
        assert r.status_code == 409 and r.json()["errors"][0]["path"] == "aovs" and '"aovs": true' in r.json()["problems"][0]
        r = c.get(f"/v1/jobs/{uni}/image.png?aovs=1")
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "aovs"
        assert "image_exr_aovs" not in c.get(f"/v1/jobs/{plain}").json()["links"]


@needs_oidn
def test_denoised_job_serves_the_denoised_image_and_keeps_the_raw_one(service, tmp_path):
    app, worker = service()
    with TestClient(app) as c:
        (jid,) = run_jobs(c, worker, [{"scene": soft(), "denoise": True, "name": "dn"}])
        job = c.get(f"/v1/jobs/{jid}").json()
        assert job["denoise"] is True and job["aovs"] is True and job["links"]["raw_png"].endswith("image.png?raw=1")
        den_px, names = exr(c.get(f"/v1/jobs/{jid}/image.exr").content, tmp_path)
        raw_px, raw_names = exr(c.get(f"/v1/jobs/{jid}/image.exr?raw=1").content, tmp_path)
        # a uniform render of 2 spp with AOVs carries its error estimate, by which the denoised image is blended
        assert set(names) == set(raw_names) == {"R", "G", "B", "samples", "error"}
        film = reference(soft(), aovs=True)
        np.testing.assert_array_equal(raw_px[..., :3], film.rgb)  # the raw render is the renderer's, untouched
        den, raw = den_px[..., :3], raw_px[..., :3]
        truth = reference(soft(spp=256, seed=7)).rgb
        rmse = lambda a: float(np.sqrt(np.mean((a - truth) ** 2)))  # noqa: E731
        assert np.abs(den - raw).max() > 0.02
        # what the renderer's denoise makes of the film (blended by its error estimate), and closer to the truth
        np.testing.assert_allclose(den, denoise_film(film), atol=1e-5)
        assert rmse(den) < 0.95 * rmse(raw), (rmse(den), rmse(raw))
        # PNG / PPM follow: denoised by default, raw with ?raw=1
        assert np.abs(png(c.get(f"/v1/jobs/{jid}/image.png").content) - imageio.to_srgb8(den)).max() == 0
        assert np.abs(png(c.get(f"/v1/jobs/{jid}/image.png?raw=1").content) - imageio.to_srgb8(raw)).max() == 0
        assert c.get(f"/v1/jobs/{jid}/image.ppm?raw=1").status_code == 200
        # the AOV EXR: denoised RGB, the raw render as raw.R/G/B (as `tessera render --denoise` writes it)
        px, names = exr(c.get(f"/v1/jobs/{jid}/image.exr?aovs=1").content, tmp_path)
        assert {"raw.R", "raw.G", "raw.B", *AOV_NAMES} <= set(names)
        np.testing.assert_array_equal(px[..., :3], den)
        np.testing.assert_array_equal(px[..., names.index("raw.R")], raw[..., 0])
        r = c.get(f"/v1/jobs/{jid}/image.exr?aovs=1&raw=1")
        assert r.status_code == 422 and "raw.R" in r.text
        # the heatmap is the same as without denoising
        assert c.get(f"/v1/jobs/{jid}/heatmap.png").status_code == 200


@needs_oidn
def test_a_denoised_adaptive_job_is_blended_by_its_estimate_and_has_no_target_to_report(service, tmp_path):
    scene = {**SOFT, "sampling": {"mode": "adaptive", "max_depth": 1, "seed": 1}}
    app, worker = service()
    with TestClient(app) as c:
        (jid,) = run_jobs(c, worker, [{"scene": scene, "denoise": True}])
        film = reference(scene, aovs=True)
        assert film.error is not None and (film.error > 0).any() and (film.error == 0).any()
        den_px, names = exr(c.get(f"/v1/jobs/{jid}/image.exr").content, tmp_path)
        raw_px, _ = exr(c.get(f"/v1/jobs/{jid}/image.exr?raw=1").content, tmp_path)
        assert "error" in names
        np.testing.assert_array_equal(raw_px[..., :3], film.rgb)  # the raw render is the renderer's, untouched
        np.testing.assert_array_equal(raw_px[..., names.index("error")], film.error)
        # the service's denoised image is the renderer's blend of this film (the denoiser alone differs from it)
        np.testing.assert_allclose(den_px[..., :3], denoise_film(film), atol=1e-5)
        plain = denoise(film.rgb, film.aovs["albedo"], film.aovs["N"])
        assert np.abs(plain - denoise_film(film)).max() > 0.01
        # an estimate without a target: no progress.error (at_target would mean nothing)
        assert c.get(f"/v1/jobs/{jid}").json()["progress"].get("error") is None


@needs_oidn
def test_a_scene_asking_for_denoising_is_denoised_unless_the_job_says_otherwise(service, tmp_path):
    asks = {**SOFT, "image": {**SOFT["image"], "denoise": True}}
    app, worker = service()
    with TestClient(app) as c:
        den_id, raw_id, plain_id = run_jobs(c, worker, [{"scene": asks}, {"scene": asks, "denoise": False},
                                                         {"scene": soft(), "denoise": True}])
        job = c.get(f"/v1/jobs/{den_id}").json()
        assert job["denoise"] is True and job["aovs"] is True and job["links"]["raw_png"].endswith("image.png?raw=1")
        assert c.get(f"/v1/jobs/{raw_id}").json()["denoise"] is False
        film = reference(soft(), aovs=True)
        den = exr(c.get(f"/v1/jobs/{den_id}/image.exr").content, tmp_path)[0][..., :3]
        np.testing.assert_allclose(den, denoise_film(film), atol=1e-5)  # denoised as a job's `denoise` is
        np.testing.assert_array_equal(exr(c.get(f"/v1/jobs/{den_id}/image.exr?raw=1").content, tmp_path)[0][..., :3],
                                      film.rgb)
        # the same image as the job option asks for on a scene that does not; the overriding job is the raw render
        assert c.get(f"/v1/jobs/{den_id}/image.png").content == c.get(f"/v1/jobs/{plain_id}/image.png").content
        assert np.array_equal(png(c.get(f"/v1/jobs/{raw_id}/image.png").content), imageio.to_srgb8(film.rgb))
        assert c.get(f"/v1/jobs/{raw_id}/scene").json()["image"]["denoise"] is True  # the scene as submitted


def test_bad_options_are_refused_naming_the_field(service, monkeypatch):
    app, _ = service()
    with TestClient(app) as c:
        for opt in ("aovs", "denoise"):
            r = c.post("/v1/jobs", json={"scene": soft(), opt: "true"})  # strict: a boolean, not a string
            assert r.status_code == 422 and r.json()["errors"][0]["path"] == opt
        r = c.post("/v1/batches", json={"jobs": [{"scene": soft()}, {"scene": soft(), "aovs": 1}]})
        assert r.status_code == 422 and "jobs[1].aovs" in r.text
        monkeypatch.setattr("service.rendering.denoise_available", lambda: False)
        r = c.post("/v1/jobs", json={"scene": soft(), "denoise": True})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "denoise" and "pyoidn" in r.text
        r = c.post("/v1/batches", json={"jobs": [{"scene": soft(), "denoise": True}]})
        assert r.status_code == 422 and "jobs[0].denoise" in r.text
        # a scene that asks is refused the same way, naming its field; a job that says no is rendered raw
        asks = {**SOFT, "image": {**SOFT["image"], "denoise": True}}
        r = c.post("/v1/jobs", json={"scene": asks})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "scene.image.denoise" and "pyoidn" in r.text
        r = c.post("/v1/batches", json={"jobs": [{"scene": soft()}, {"scene": asks}]})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "jobs[1].scene.image.denoise"
        r = c.post("/v1/batches", json={"scene": asks, "sweep": {"camera.fov": [40, 45]}})
        assert r.status_code == 422 and "scene.image.denoise" in r.text
        r = c.post("/v1/jobs", json={"scene": {**SOFT, "image": {**SOFT["image"], "denoise": "yes"}}})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "scene.image.denoise"
        assert c.get("/v1/jobs").json()["total"] == 0
        r = c.post("/v1/jobs", json={"scene": soft(), "aovs": True})  # AOVs need no OIDN
        assert r.status_code == 202 and c.get("/v1/jobs").json()["total"] == 1
        # a live job: ?partial=1 works with aovs=1 (the AOVs of the tiles so far) and raw=1 (partials are raw)
        jid = r.json()["id"]
        assert c.get(f"/v1/jobs/{jid}/image.exr?aovs=1").status_code == 409
        r = c.get(f"/v1/jobs/{jid}/image.exr?aovs=1&partial=1")
        assert r.status_code == 200 and r.headers["x-tessera-tiles-done"] == "0"
        assert c.get(f"/v1/jobs/{jid}/image.png?raw=1&partial=1").status_code == 200
        r = c.post("/v1/jobs", json={"scene": asks, "denoise": False})  # the job's option overrides the scene's
        assert r.status_code == 202 and r.json()["denoise"] is False and r.json()["aovs"] is False


@needs_oidn
def test_a_restart_between_the_last_tile_and_the_denoise_still_gives_the_denoised_image(service, monkeypatch, tmp_path):
    app, worker = service()
    with TestClient(app) as c, monkeypatch.context() as m:
        m.setattr(results, "ensure_final", lambda *a, **k: None)  # the worker dies before writing the finals
        (jid,) = run_jobs(c, worker, [{"scene": soft(), "denoise": True}])
    folder = results.job_dir(app.state.settings.results_dir, jid)
    assert not (folder / "image.png").exists()

    calls = []
    denoise = results.outputs.denoise
    monkeypatch.setattr(results.outputs, "denoise", lambda film: calls.append(1) or denoise(film))
    app2, _ = service()  # the restarted API
    with TestClient(app2) as c:
        got = {}

        def fetch(u):
            got[u] = c.get(f"/v1/jobs/{jid}/{u}")

        urls = ["image.png", "image.exr", "image.png?raw=1", "image.exr?aovs=1"]
        threads = [threading.Thread(target=fetch, args=(u,)) for u in urls]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert all(got[u].status_code == 200 for u in urls), {u: got[u].text[:200] for u in urls}
        assert calls == [1], "the image is denoised once, however many requests race for it"
        den = exr(got["image.exr"].content, tmp_path)[0][..., :3]
        raw = reference(soft()).rgb
        assert np.abs(den - raw).max() > 0.02
        assert np.array_equal(png(got["image.png"].content), imageio.to_srgb8(den).astype(np.int32))
        assert np.array_equal(png(got["image.png?raw=1"].content), imageio.to_srgb8(raw).astype(np.int32))
        # files lost after the denoise (a crash half-way through writing them) come back from the stored
        # denoised image, without denoising again
        for k in ("image.png", "image.raw.png", "image-aovs.exr"):
            (folder / k).unlink()
        assert c.get(f"/v1/jobs/{jid}/image.png").content == got["image.png"].content
        assert c.get(f"/v1/jobs/{jid}/image.exr?aovs=1").content == got["image.exr?aovs=1"].content
        assert calls == [1]


def test_tile_blobs_carry_error_and_aovs_and_plain_ones_keep_the_first_format():
    tile = Tile(3, 16, 0, 24, 4)
    rng = np.random.default_rng(1)
    rgb = rng.random((4, 8, 3), dtype=np.float32)
    samples = np.full((4, 8), 5, np.int32)
    capped = rng.random((4, 8)) < 0.5
    plain = TileResult(tile, rgb, samples, capped, {"camera": 160})
    blob = tileblob.pack(plain)
    assert blob[:4] == b"TTR1" and len(blob) == 32 + len(b'{"camera":160}') + 4 * 8 * 17  # the layout of old blobs
    back = tileblob.unpack(blob)
    assert back.error is None and back.aovs is None and np.array_equal(back.rgb, rgb)
    # the heatmap scale is the job's now (0 in the blob); a blob of an older version carries its own, still read
    assert tileblob.legacy_max_samples(blob) == 0
    old = blob[:24] + struct.pack("<I", 9) + blob[28:]
    assert tileblob.legacy_max_samples(old) == 9 and np.array_equal(tileblob.unpack(old).samples, samples)
    aovs = {"albedo": rng.random((4, 8, 3)), "N": rng.random((4, 8, 3)), "Z": rng.random((4, 8)) + 1,
            "id": rng.integers(-1, 3, (4, 8))}
    error = rng.random((4, 8), dtype=np.float32)
    full = TileResult(tile, rgb, samples, capped, {"camera": 160}, error=error, aovs=aovs)
    back = tileblob.unpack(tileblob.pack(full))
    assert tileblob.pack(full)[:4] == b"TTR2" and tileblob.legacy_max_samples(tileblob.pack(full)) == 0
    assert np.array_equal(back.rgb, rgb) and np.array_equal(back.capped, capped) and np.array_equal(back.error, error)
    assert back.aovs["id"].dtype == np.int32 and np.array_equal(back.aovs["id"], aovs["id"])
    np.testing.assert_allclose(back.aovs["N"], aovs["N"], rtol=1e-7)
    assert back.aovs["albedo"].shape == (4, 8, 3) and back.aovs["Z"].shape == (4, 8)
    with pytest.raises(ValueError, match="AOV N"):
        tileblob.pack(TileResult(tile, rgb, samples, capped, {}, aovs={**aovs, "N": aovs["N"][:2]}))


def test_worker_renders_aovs_only_for_jobs_that_ask_and_partials_carry_them(tmp_path):
    settings = Settings(data_dir=tmp_path / "d", renderer="fake", default_tile_size=16, allowed_hosts="testserver")
    app = create_app(settings)
    calls = []

    def render_fn(scene, tile, should_abort, resolver, **options):
        calls.append(options)
        from service.rendering import fake_render

        return fake_render(scene, tile, should_abort, resolver, **options)

    worker = Worker(settings, queue=app.state.queue, render_fn=render_fn)
    with TestClient(app) as c:
        with_aovs = c.post("/v1/jobs", json={"scene": soft(), "aovs": True, "priority": 1}).json()["id"]
        plain = c.post("/v1/jobs", json={"scene": soft()}).json()["id"]
        for _ in range(2):  # the AOV job's first two tiles (it has the higher priority)
            worker.process(app.state.queue.lease(worker.worker_id, 30))
        assert calls == [{"aovs": True}, {"aovs": True}]
        r = c.get(f"/v1/jobs/{with_aovs}/image.exr?aovs=1&partial=1")
        assert r.status_code == 200 and r.headers["x-tessera-tiles-done"] == "2"
        px, names = exr(r.content, tmp_path)
        ny = px[..., names.index("N.Y")]
        done = px[..., names.index("samples")] > 0
        assert done.sum() == 2 * 16 * 16 and np.all(ny[done] == 1) and np.all(ny[~done] == 0)
        for _ in range(10):  # 6 tiles a job
            worker.process(app.state.queue.lease(worker.worker_id, 30))
        assert calls[2:] == [{"aovs": True}] * 4 + [{}] * 6  # the plain job's tiles: no AOVs asked for
        assert c.get(f"/v1/jobs/{plain}").json()["status"] == "done"
        blob = app.state.queue.tile_results(plain)[0][1]
        assert blob[:4] == b"TTR1"  # tiles without AOVs keep the first blob format


def test_a_sweep_batch_passes_its_options_to_every_job(service, tmp_path):
    app, worker = service()
    with TestClient(app) as c:
        r = c.post("/v1/batches", json={"jobs": [{"scene": soft()}], "aovs": True})
        assert r.status_code == 422 and "jobs[i].aovs" in r.text  # with `jobs`, options go on each job
        r = c.post("/v1/batches", json={"scene": soft(), "sweep": {"camera.fov": [40, 50]}, "aovs": True})
        assert r.status_code == 202, r.text
        ids = [j["id"] for j in r.json()["jobs"]]
        t = threading.Thread(target=worker.run, daemon=True)
        t.start()
        try:
            deadline = time.time() + 240
            while not all(c.get(f"/v1/jobs/{j}").json()["status"] == "done" for j in ids):
                assert time.time() < deadline
                time.sleep(0.05)
        finally:
            worker.stop.set()
            t.join(30)
        for jid, fov in zip(ids, (40, 50)):
            job = c.get(f"/v1/jobs/{jid}").json()
            assert job["aovs"] is True and job["meta"]["sweep"] == {"camera.fov": fov}
            px, names = exr(c.get(f"/v1/jobs/{jid}/image.exr?aovs=1").content, tmp_path)
            assert set(AOV_NAMES) <= set(names)
            film = reference(dict(soft(), camera={**SOFT["camera"], "fov": fov}), aovs=True)
            np.testing.assert_array_equal(px[..., names.index("albedo.R")], film.aovs["albedo"][..., 0].astype(np.float32))
