"""The FastAPI application: ``create_app(settings)``."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse

from renderer import compilecache

from . import datacache, etatrack, idempotency, results, stagelog
from .api import assets, batches, health, jobs, meta
from .deps import problems_from_errors, problems_response
from .events import EventHub
from .queue import QueueBackend, QueueUnavailable, open_queue
from .security import HostAndOrigin
from .settings import Settings

log = logging.getLogger("tessera.app")


class BodyLimit:
    """ASGI middleware: reject request bodies over the limit with 413 before anything parses them."""

    def __init__(self, app, settings: Settings):
        self.app = app
        self.settings = settings

    def limit_for(self, path: str) -> tuple[int, str]:
        if path.rstrip("/") == "/v1/assets":
            return self.settings.max_asset_bytes + 64 * 1024, "max_asset_bytes"
        return self.settings.max_body_bytes, "max_body_bytes"

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS"):
            return await self.app(scope, receive, send)
        limit, name = self.limit_for(scope["path"])
        real = limit - 64 * 1024 if name == "max_asset_bytes" else limit
        headers = dict(scope.get("headers") or [])
        try:
            declared = int(headers.get(b"content-length", b"-1"))
        except ValueError:
            declared = -1
        if declared > limit:
            return await self._reject(send, name, real, declared)
        chunks, size = [], 0
        deadline = asyncio.get_running_loop().time() + self.settings.body_timeout
        while True:
            try:
                msg = await asyncio.wait_for(receive(), deadline - asyncio.get_running_loop().time())
            except asyncio.TimeoutError:  # a body that stalls holds a connection: no longer than body_timeout
                return await self._timed_out(send, size, declared)
            if msg["type"] == "http.disconnect":
                return
            body = msg.get("body", b"")
            size += len(body)
            if size > limit:
                return await self._reject(send, name, real, size)
            chunks.append(body)
            if not msg.get("more_body"):
                break
        data = b"".join(chunks)
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": data, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _timed_out(self, send, size: int, declared: int):
        body = json.dumps({"detail": f"request body not complete within {self.settings.body_timeout:g} s ({size} of "
                                     f"{declared if declared >= 0 else 'an unknown number of'} bytes arrived; the "
                                     "limit body_timeout)", "limit": "body_timeout"}).encode()
        await send({"type": "http.response.start", "status": 408,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    @staticmethod
    async def _reject(send, name: str, limit: int, size: int):
        body = json.dumps({"detail": f"request body of {size}+ bytes exceeds the limit {name}={limit}",
                           "limit": name}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


async def housekeeping(queue, settings: Settings, interval: float = 0.5, collect_every: float = 600.0) -> None:
    """Run the store's background maintenance (QueueBackend.housekeeping) every `interval` seconds, and keep the
    workers' compiled pieces (renderer/compilecache.py) within their budget every `collect_every` seconds."""
    next_collect = 0.0
    while True:
        try:
            await asyncio.to_thread(queue.housekeeping)
            if time.monotonic() >= next_collect:
                next_collect = time.monotonic() + collect_every
                await asyncio.to_thread(compilecache.collect, settings.compiled_dir, settings.compiled_cache_bytes)
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # an unavailable store: the next round tries again
            log.debug("housekeeping: %s", exc)
        await asyncio.sleep(interval)


async def write_finals(queue, settings: Settings, interval: float = 0.5) -> None:
    """Shared brokers (Redis): write the final images of newly done jobs into this API's data directory, then let
    the broker expire their tile results (workers on other machines cannot write files the API serves)."""
    while True:
        try:
            for job_id in await asyncio.to_thread(queue.pending_finals):
                job = await asyncio.to_thread(queue.get_job, job_id)
                if job is not None and job.status == "done":
                    try:
                        await asyncio.to_thread(results.ensure_final, queue, job, settings.results_dir)
                    except results.ResultsStale as exc:  # continued meanwhile: its images come when it is done again
                        log.info("%s", exc)
                    except results.ResultsGone as exc:  # expired before this API wrote them: nothing to retry
                        log.warning("%s", exc)
                await asyncio.to_thread(queue.finalized, job_id)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("writing final images")
        await asyncio.sleep(interval)


async def collect_data_files(queue, settings: Settings) -> None:
    """At start-up and every datacache.COLLECT_SECONDS: remove decoded data: URI files no live job needs, and
    forget expired Idempotency-Keys."""
    while True:
        await asyncio.to_thread(datacache.collect_quietly, queue, settings.data_dir)
        await asyncio.to_thread(idempotency.collect, settings.data_dir)
        await asyncio.sleep(datacache.COLLECT_SECONDS)


PROBLEMS_SCHEMA = {
    "title": "HTTPValidationError", "type": "object", "required": ["detail"],
    "description": "`detail` says what was refused; `problems` are 'json.path: message' strings, `errors` the same "
                   "as {path, message} objects",
    "properties": {
        "detail": {"type": "string"},
        "problems": {"type": "array", "items": {"type": "string"}},
        "errors": {"type": "array", "items": {"type": "object", "required": ["path", "message"], "properties": {
            "path": {"type": "string"}, "message": {"type": "string"}}}},
    },
}


def create_app(settings: Settings | None = None, queue: QueueBackend | None = None, supervisor=None) -> FastAPI:
    settings = settings or Settings()
    settings.ensure_dirs()
    if settings.stage_log and not stagelog.enabled():
        stagelog.configure(settings.stage_log)
    queue = queue if queue is not None else open_queue(settings)
    hub = EventHub(queue)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        tasks = [asyncio.create_task(hub.run()), asyncio.create_task(collect_data_files(queue, settings)),
                 asyncio.create_task(housekeeping(queue, settings))]
        if queue.shared:
            tasks.append(asyncio.create_task(write_finals(queue, settings)))
        try:
            yield
        finally:
            for task in tasks:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            hub.close()

    app = FastAPI(title="Tessera render service", version="1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Submit scenes, follow their tiles live, download images. See service/STREAMS.md.")
    app.state.settings = settings
    app.state.queue = queue
    app.state.hub = hub
    app.state.bell = queue.doorbell()  # rings the workers when there is new work
    app.state.assets = queue.asset_store(settings.assets_dir)
    app.state.films = results.Films(max_pixels=2 * settings.max_job_pixels)
    app.state.etas = etatrack.Etas()
    app.state.supervisor = supervisor
    # read the whole store once: damage inside the file is reported by /healthz, not found job by job
    app.state.store_damage = queue.check()

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return problems_response(problems_from_errors(exc.errors(), strip_source=True))

    @app.exception_handler(QueueUnavailable)
    async def _store_down(request: Request, exc: QueueUnavailable):
        log.warning("store error: %s", exc)
        status = 507 if exc.full else 503
        return JSONResponse({"detail": f"{exc}; retry later", "limit": "store"}, status_code=status,
                            headers={"Retry-After": "10" if exc.full else "2"})

    for r in (jobs.router, batches.router, assets.router, meta.router, health.router):
        app.include_router(r)

    base_openapi = app.openapi

    def openapi() -> dict:
        # FastAPI documents its own 422 body (a list of pydantic errors under `detail`); the API answers with
        # problems_response's shape instead, so the document says that, or a client validating answers against
        # it refuses every 422
        if app.openapi_schema is None:
            schema = base_openapi()
            schema.setdefault("components", {}).setdefault("schemas", {})["HTTPValidationError"] = PROBLEMS_SCHEMA
        return app.openapi_schema

    app.openapi = openapi

    index = settings.web_dir / "index.html"
    if index.is_file():
        from fastapi.staticfiles import StaticFiles

        @app.get("/jobs/{job_id}", include_in_schema=False)
        async def viewer(job_id: str):
            return FileResponse(index)

        app.mount("/", StaticFiles(directory=settings.web_dir, html=True), name="web")

    app.add_middleware(BodyLimit, settings=settings)
    app.add_middleware(HostAndOrigin, settings=settings)  # added last: runs first
    return app
