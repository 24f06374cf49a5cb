"""A small typed client for the Tessera HTTP API (httpx).

    from service.client import TesseraClient
    with TesseraClient("http://127.0.0.1:8000") as c:
        job = c.submit(scene_dict, name="demo")
        job = c.wait(job["id"], progress=lambda j: print(j["progress"]["tiles_done"]))
        c.download(job["id"], "image.png", "demo.png")
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import httpx

TERMINAL = ("done", "failed", "cancelled")


class TesseraError(Exception):
    """An API call failed; `status` is the HTTP status and `body` the decoded error document."""

    def __init__(self, status: int, body: Any):
        self.status, self.body = status, body
        msg = body
        if isinstance(body, dict):
            msg = "; ".join(body.get("problems") or []) or body.get("detail") or body
        super().__init__(f"HTTP {status}: {msg}")

    @property
    def bad_input(self) -> bool:
        """True when the server refused the request itself (4xx other than auth/limits): fix the input."""
        return self.status in (400, 404, 409, 413, 415, 422)


class TesseraUnreachable(TesseraError):
    """The server could not be reached (not running, wrong address, network down, timed out); `status` is 0."""

    def __init__(self, url: str, cause: Exception):
        self.status, self.body, self.url = 0, None, url
        reason = str(cause) or type(cause).__name__
        Exception.__init__(self, f"cannot reach the Tessera server at {url}: {reason}")


class _Transport(httpx.BaseTransport):
    # Turns every connection-level failure into one TesseraUnreachable naming the server.
    def __init__(self, base_url: str, inner: httpx.BaseTransport):
        self.base_url, self.inner = base_url, inner

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        try:
            return self.inner.handle_request(request)
        except httpx.TransportError as exc:
            raise TesseraUnreachable(self.base_url, exc) from None

    def close(self) -> None:
        self.inner.close()


class TesseraClient:
    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 30.0,
                 transport: httpx.BaseTransport | None = None):
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.base_url = base_url.rstrip("/")
        if not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"--server {base_url!r}: expected a URL like http://127.0.0.1:8000")
        self.http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout,
                                 transport=_Transport(self.base_url, transport or httpx.HTTPTransport()))

    def __enter__(self) -> "TesseraClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                body = r.json()
            except ValueError:
                body = r.text
            raise TesseraError(r.status_code, body)
        return r

    # ---------------------------------------------------------------- jobs
    def submit(self, scene: dict, name: str | None = None, priority: int = 0, tile_size: int | None = None,
               aovs: bool = False, denoise: bool | None = None, time_limit: float | None = None) -> dict:
        body: dict[str, Any] = {"scene": scene, "priority": priority}
        if time_limit is not None:
            body["time_limit"] = time_limit
        if name is not None:
            body["name"] = name
        if tile_size is not None:
            body["tile_size"] = tile_size
        if aovs:
            body["aovs"] = True
        if denoise is not None:  # else the scene's image.denoise decides
            body["denoise"] = denoise
        return self._check(self.http.post("/v1/jobs", json=body)).json()

    def continue_job(self, job_id: str, target_error: float | None = None, max_spp: int | None = None,
                     time_limit: float | None = None) -> dict:
        """Refine a done progressive job further (POST /v1/jobs/{id}/continue); return the job, running again."""
        body = {k: v for k, v in (("target_error", target_error), ("max_spp", max_spp), ("time_limit", time_limit))
                if v is not None}
        return self._check(self.http.post(f"/v1/jobs/{job_id}/continue", json=body)).json()

    def job(self, job_id: str, wait: float = 0.0) -> dict:
        """Return the job; with `wait` > 0, once it changes (or `wait` seconds pass; a finished job at once)."""
        params = {"wait": wait} if wait > 0 else None
        return self._check(self.http.get(f"/v1/jobs/{job_id}", params=params)).json()

    def jobs(self, status: str | None = None, limit: int = 50, offset: int = 0) -> dict:
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if status:
            params["status"] = status
        return self._check(self.http.get("/v1/jobs", params=params)).json()

    def cancel(self, job_id: str) -> dict:
        return self._check(self.http.post(f"/v1/jobs/{job_id}/cancel")).json()

    def delete(self, job_id: str) -> None:
        self._check(self.http.delete(f"/v1/jobs/{job_id}"))

    def wait(self, job_id: str, progress: Callable[[dict], None] | None = None, poll: float = 10.0,
             timeout: float | None = None) -> dict:
        """Return the job once it is done/failed/cancelled; call `progress(job)` on every change.

        Long-polls (``GET /v1/jobs/{id}?wait=``, at most `poll` seconds a request), so the answer comes when the
        job finishes, not at the next of a client's polls."""
        deadline = None if timeout is None else time.monotonic() + timeout
        last = None
        wait = 0.0
        while True:
            if deadline is not None:
                wait = min(wait, max(deadline - time.monotonic(), 0.0))
            job = self.job(job_id, wait=wait)
            p = job["progress"]
            key = (job["status"], p["tiles_done"], p.get("passes"), p.get("samples"))
            if progress is not None and key != last:
                progress(job)
            last = key
            if job["status"] in TERMINAL:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout}s")
            read = self.http.timeout.read  # a long poll must end well within the client's own read timeout
            wait = poll if read is None else max(0.0, min(poll, read / 2))

    def image(self, job_id: str, kind: str = "image.png", partial: bool = False, aovs: bool = False,
              raw: bool = False) -> bytes:
        """Return the bytes of a job's image (`kind`: image.png/.exr/.ppm, heatmap.png/.exr); `aovs`: the EXR
        with the AOV channels; `raw`: a denoised job's render as traced."""
        flags = {"partial": partial, "aovs": aovs, "raw": raw}
        params = {k: "1" for k, on in flags.items() if on} or None
        return self._check(self.http.get(f"/v1/jobs/{job_id}/{kind}", params=params)).content

    def download(self, job_id: str, kind: str, path: str | Path, partial: bool = False, aovs: bool = False,
                 raw: bool = False) -> Path:
        """Write a job's image (as `image`) to `path` and return the path."""
        path = Path(path)
        path.write_bytes(self.image(job_id, kind, partial, aovs, raw))
        return path

    def events(self, job_id: str, after: int = 0) -> Iterator[tuple[str, dict]]:
        """Follow the SSE stream: yields (event kind, data) until the `final` event."""
        headers = {"Last-Event-ID": str(after)} if after else {}
        with self.http.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=None) as r:
            self._check(r) if r.status_code >= 400 else None
            kind, data = None, []
            for line in r.iter_lines():
                if line.startswith("event:"):
                    kind = line[6:].strip()
                elif line.startswith("data:"):
                    data.append(line[5:].strip())
                elif line == "" and data:
                    doc = json.loads("\n".join(data))
                    yield kind or "message", doc
                    if kind == "final":
                        return
                    kind, data = None, []

    # ---------------------------------------------------------------- batches
    def batch(self, jobs: list[dict] | None = None, scene: dict | None = None, sweep: dict[str, list] | None = None,
              name: str | None = None, priority: int = 0, tile_size: int | None = None,
              aovs: bool = False, denoise: bool | None = None, time_limit: float | None = None) -> dict:
        body: dict[str, Any] = {"priority": priority}
        if time_limit is not None:
            body["time_limit"] = time_limit
        if aovs:
            body["aovs"] = True
        if denoise is not None:  # else the scene's image.denoise decides
            body["denoise"] = denoise
        if jobs is not None:
            body["jobs"] = jobs
        if scene is not None:
            body["scene"] = scene
        if sweep:
            body["sweep"] = sweep
        if name:
            body["name"] = name
        if tile_size:
            body["tile_size"] = tile_size
        return self._check(self.http.post("/v1/batches", json=body)).json()

    def batch_status(self, batch_id: str) -> dict:
        return self._check(self.http.get(f"/v1/batches/{batch_id}")).json()

    def wait_batch(self, batch_id: str, progress: Callable[[dict], None] | None = None, poll: float = 0.3) -> dict:
        while True:
            b = self.batch_status(batch_id)
            if progress is not None:
                progress(b)
            if b["status"] in TERMINAL:
                return b
            time.sleep(poll)

    # ---------------------------------------------------------------- assets
    def upload_asset(self, data: bytes | str | Path) -> str:
        """Upload bytes (or a file) and return its id 'sha256:...'."""
        if not isinstance(data, bytes):
            data = Path(data).read_bytes()
        return self._check(self.http.post("/v1/assets", content=data,
                                          headers={"Content-Type": "application/octet-stream"})).json()["id"]

    def upload_scene_files(self, scene: dict, base_dir: str | Path) -> dict:
        """Return a copy of `scene` whose `file` references (textures, meshes) are uploaded assets.

        A missing or escaping file raises renderer.assets.AssetError with the same JSON path and words as
        `tessera render` (e.g. ``textures.bricks.file: no file 'x.png' next to the scene``), before any upload.
        """
        from types import SimpleNamespace

        from renderer.assets import AssetResolver

        scene = json.loads(json.dumps(scene))
        resolver = AssetResolver(base_dir=base_dir)
        holders = [(f"textures.{k}", t) for k, t in (scene.get("textures") or {}).items() if isinstance(t, dict)]
        holders += [(f"objects[{i}]", o) for i, o in enumerate(scene.get("objects") or []) if isinstance(o, dict)]
        found = []
        for path, h in holders:
            if isinstance(h.get("file"), str):
                found.append((h, resolver.resolve(SimpleNamespace(file=h["file"]), path)))
        for h, target in found:
            del h["file"]
            h["asset"] = self.upload_asset(target)
        return scene

    # ---------------------------------------------------------------- meta
    def health(self) -> dict:
        return self._check(self.http.get("/healthz")).json()

    def schema(self) -> dict:
        return self._check(self.http.get("/v1/schema/scene")).json()
