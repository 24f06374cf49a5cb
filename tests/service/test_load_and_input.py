"""Real processes: 100 concurrent jobs with priorities, queue full, and the bad-input list of the issue."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from svc_helpers import ROOT, tiny_scene

from renderer import imageio


def test_100_jobs_priorities_and_extra_worker(server_factory):
    # No pool workers: everything is queued first, then one `tessera worker` process drains the queue,
    # so the order of execution must follow priority (higher first), FIFO within a priority.
    srv = server_factory(workers=0)
    scene = tiny_scene(8, 8)
    prios = [(i * 7) % 4 for i in range(100)]

    def submit(i):
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            r = c.post("/v1/jobs", json={"scene": scene, "name": f"job{i}", "priority": prios[i], "tile_size": 8})
            assert r.status_code == 202, r.text
            return r.json()["id"]

    with ThreadPoolExecutor(16) as pool:
        ids = list(pool.map(submit, range(100)))
    assert len(set(ids)) == 100
    worker = subprocess.Popen([sys.executable, "-m", "service.cli", "worker", "--data", str(srv.data_dir)],
                              env=srv.env, cwd=str(ROOT))
    try:
        jobs = [srv.wait_job(i, timeout=120) for i in ids]
    finally:
        worker.terminate()
        worker.wait(20)
    assert all(j["status"] == "done" for j in jobs)
    with srv.client() as c:
        listing = c.get("/v1/jobs", params={"status": "done", "limit": 500}).json()
        assert listing["total"] == 100
        page = c.get("/v1/jobs", params={"limit": 10, "offset": 95}).json()
        assert len(page["items"]) == 5 and page["total"] == 100
    # execution order: by start time, priority never increases; within a priority, submission order
    import sqlite3

    db = sqlite3.connect(srv.data_dir / "tessera.db")
    order = db.execute("SELECT priority, seq FROM jobs ORDER BY started_at, seq").fetchall()
    db.close()
    assert order == sorted(order, key=lambda r: (-r[0], r[1]))


def test_queue_full_is_429(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_MAX_QUEUED_JOBS": "3"})
    with srv.client() as c:
        for _ in range(3):
            assert c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).status_code == 202
        r = c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)})
        assert r.status_code == 429 and r.json()["limit"] == "max_queued_jobs"
        assert "queue is full" in r.json()["detail"] and r.headers["retry-after"]
        b = c.post("/v1/batches", json={"scene": tiny_scene(8, 8), "sweep": {"camera.fov": [30, 40]}})
        assert b.status_code == 429 and "max_queued_jobs" in b.text


@pytest.fixture(scope="module")
def input_server(tmp_path_factory):
    from svc_helpers import ServerProc

    srv = ServerProc(tmp_path_factory.mktemp("bad"), workers=0,
                     env={"TESSERA_MAX_ASSET_BYTES": "100000", "TESSERA_MAX_BODY_BYTES": "2000000"}).start()
    yield srv
    srv.stop()


def _post(srv, body, raw=False):
    with srv.client() as c:
        if raw:
            return c.post("/v1/jobs", content=body, headers={"content-type": "application/json"})
        return c.post("/v1/jobs", json=body)


ZERO = "sha256:" + "0" * 64


def scene_with(**over):
    s = tiny_scene(16, 16)
    s.update(over)
    return s


def _cam(**kw):
    c = dict(tiny_scene()["camera"])
    c.update(kw)
    return c


BAD = [
    ("malformed JSON", b'{"scene": {', True, 422, "body: malformed JSON"),
    ("NaN string", {"scene": scene_with(camera=_cam(fov="NaN"))}, False, 422, "scene.camera.fov"),
    ("NaN literal", b'{"scene": {"camera": {"fov": NaN}}}', True, 422, "scene.camera.fov"),
    ("huge number", b'{"scene": {"camera": {"fov": 1e999}}}', True, 422, "scene.camera.fov"),
    ("unknown scene key", {"scene": scene_with(bogus=1)}, False, 422, "scene.bogus: unknown key"),
    ("unknown body key", {"scene": tiny_scene(), "colour": "red"}, False, 422, "colour: unknown key"),
    ("negative size", {"scene": scene_with(image={"width": -5, "height": 16})}, False, 422, "scene.image.width"),
    ("100000x100000", {"scene": scene_with(image={"width": 100000, "height": 100000})}, False, 422,
     "scene.image.width"),
    ("too many objects", {"scene": scene_with(objects=[{"type": "sphere", "center": [0, 0, 0], "radius": 1,
                                                        "material": "white"}] * 10001)}, False, 422, "scene.objects"),
    ("unknown asset", {"scene": scene_with(textures={"t": {"type": "image", "asset": ZERO}})}, False, 422,
     "scene.textures.t.asset: unknown asset"),
    ("server path", {"scene": scene_with(textures={"t": {"type": "image", "file": "wood.png"}})}, False, 422,
     "scene.textures.t.file"),
    ("../ in file", {"scene": scene_with(textures={"t": {"type": "image", "file": "../../etc/passwd"}})}, False,
     422, "scene.textures.t"),
    ("../ in job name", {"scene": tiny_scene(), "name": "../../x"}, False, 422, "name:"),
    ("../ in material name", {"scene": scene_with(materials={"../x": {}})}, False, 422, "scene.materials"),
    ("priority", {"scene": tiny_scene(), "priority": 10**9}, False, 422, "priority"),
    ("tile size", {"scene": tiny_scene(), "tile_size": -1}, False, 422, "tile_size"),
    ("not an object", b"[1, 2]", True, 422, "body"),
    ("UTF-16 body", json.dumps({"scene": tiny_scene(8, 8)}).encode("utf-16"), True, 422, "body: not UTF-8"),
    ("no scene", {}, False, 422, "scene: Field required"),
]


@pytest.mark.parametrize("label,body,raw,status,needle", BAD, ids=[b[0] for b in BAD])
def test_bad_input_names_the_field(input_server, label, body, raw, status, needle):
    r = _post(input_server, body, raw)
    assert r.status_code == status, r.text
    assert needle in r.text, r.text


def test_ten_million_objects_rejected_by_body_size(input_server):
    obj = b'{"type":"sphere","center":[0,0,0],"radius":1,"material":"white"},'
    body = b'{"scene":{"objects":[' + obj * 10_000_000 + b"]}}"
    with input_server.client() as c:
        r = c.post("/v1/jobs", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "max_body_bytes" in r.text


def test_assets_limits_and_names(input_server):
    png = base64.b64decode("iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR42mP8z8BQDwAEhQGAhKmMIQAAAABJRU5ErkJggg==")
    with input_server.client() as c:
        r = c.post("/v1/assets", content=b"\x89PNG\r\n\x1a\n" + b"0" * 100_001)
        assert r.status_code == 413 and "max_asset_bytes" in r.text
        r = c.post("/v1/assets", files={"file": ("../evil.png", png, "image/png")})
        assert r.status_code == 422 and "file.filename" in r.text
        r = c.post("/v1/assets", content=b"\x00\x01garbage")
        assert r.status_code == 415
        r = c.post("/v1/assets", files={"file": ("tex.png", png, "image/png")})
        assert r.status_code == 201, r.text
        aid = r.json()["id"]
        assert aid.startswith("sha256:") and r.json()["kind"] == "png"
        assert c.post("/v1/assets", content=png).json()["id"] == aid  # content-addressed
        scene = scene_with(textures={"t": {"type": "image", "asset": aid}})
        scene["materials"]["white"] = dict(scene["materials"]["white"], diffuse="t")
        assert c.post("/v1/jobs", json={"scene": scene}).status_code == 202
        c.post("/v1/jobs/" + c.get("/v1/jobs").json()["items"][0]["id"] + "/cancel")


def test_nothing_reached_a_worker(input_server):
    with input_server.client() as c:
        jobs = c.get("/v1/jobs", params={"limit": 500}).json()
    # only the one valid job of test_assets_limits_and_names exists (and it was cancelled, no pool workers)
    assert jobs["total"] <= 1 and all(j["status"] == "cancelled" for j in jobs["items"])


def test_submit_cli_wait_out_sweep_and_failure(server_factory, tmp_path):
    srv = server_factory(workers=1, env={"TESSERA_TEST_CRASH_ON_SCENE_NAME": "doomed"})
    scene_file = tmp_path / "tiny.json"
    scene_file.write_text(json.dumps(tiny_scene(16, 16)))
    base = [sys.executable, "-m", "service.cli", "submit", "--server", srv.url]
    out = tmp_path / "out"
    r = subprocess.run(base + [str(scene_file), "--out", str(out), "--sweep", "camera.fov=30,40"],
                       env=srv.env, cwd=str(ROOT), capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(list(out.glob("*.png"))) == 4  # 2 images + 2 heatmaps
    from renderer.denoise import available

    if available():  # --denoise: the denoised image, the raw one beside it, and the AOVs in the EXR
        dn = tmp_path / "dn"
        r = subprocess.run(base + [str(scene_file), "--out", str(dn), "--denoise", "--name", "dn"], env=srv.env,
                           cwd=str(ROOT), capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert sorted(p.name for p in dn.iterdir()) == ["dn.exr", "dn.heatmap.png", "dn.png", "dn.raw.png"]
        _, names = imageio.read_exr_channels(dn / "dn.exr")
        assert {"raw.R", "albedo.R", "N.X", "Z", "id"} <= set(names)
    r = subprocess.run(base + [str(scene_file), "--wait", "--name", "doomed"], env=srv.env, cwd=str(ROOT),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "poison tile" in r.stderr
