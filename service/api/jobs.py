"""/v1/jobs: submit, list, inspect, cancel, delete, images and live streams."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import time
import uuid
from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse

from renderer.scene import SceneError, canonical_json, parse_scene
from renderer.stats import max_samples_per_pixel

from .. import results, stagelog
from ..deps import (MAX_INT, BodyError, get_queue, get_settings, job_public, limit_response, problems_response,
                    read_body, require_media_token, require_read_token, require_token, token_ok)
from ..events import EventHub, sse_plain, ws_frame
from ..idempotency import idempotent
from ..progress import progress_of
from ..queue import QueueBackend, QueueFull, QueueUnavailable
from ..queue.base import STATUSES
from ..rendering import check_limits, job_options, prepare_job, total_limits
from ..schemas import JobContinue, JobCreate, JobList, JobPublic, json_body, links_to_job
from ..settings import Settings

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
log = logging.getLogger("tessera.api")
# A long poll answers a change that leaves its job running no sooner than this after it began (a job's end at
# once).  Every answer computes the job's live progress (the ETA, the error statistics) and goes through the HTTP
# stack, a few milliseconds of the API's CPU on the cores the workers render on; a job stores a batch every few
# tens of milliseconds, so answering each one made a client that polls for its result slow its own job down
# (bench/HISTORY.md, "Long polls that answer every batch").  Five answers a second still show progress live.
ANSWER_EVERY = 0.2


@router.post("", status_code=202, response_model=JobPublic, dependencies=[Depends(require_token)],
             openapi_extra=json_body(JobCreate),
             responses={202: {"description": "the job, queued", "links": links_to_job()},
                        415: {"description": "the body is not application/json"},
                        422: {"description": "invalid job; `problems` names each JSON path"},
                        429: {"description": "queue full; `limit` names the limit"},
                        507: {"description": "the store's disk is full"}})
async def submit_job(request: Request, settings: Settings = Depends(get_settings),
                     queue: QueueBackend = Depends(get_queue)):
    """Submit a scene; returns 202 with the job (render it with the workers). A retry with the same
    `Idempotency-Key` header (and body) returns the job the first request made."""
    return await idempotent(request, "job", lambda: _submit_job(request, settings, queue),
                            lambda job_id: _submitted(queue, job_id))


async def _submitted(queue: QueueBackend, job_id: str) -> JSONResponse:
    job = await _job(queue, job_id)
    return JSONResponse(job_public(job), status_code=202, headers={"Location": f"/v1/jobs/{job.id}"})


async def _submit_job(request: Request, settings: Settings, queue: QueueBackend) -> JSONResponse:
    job_id = uuid.uuid4().hex[:16]
    t0 = time.monotonic()
    try:
        body = await read_body(request, JobCreate, '{"scene": {...}, ...}')
        t1 = time.monotonic()
        new = await run_in_threadpool(prepare_job, body, settings, "scene", request.app.state.assets)
    except BodyError as exc:
        return problems_response(exc.problems, exc.status)
    except SceneError as exc:
        return problems_response(exc.problems, 422, "invalid scene")
    t2 = time.monotonic()
    try:
        job = await run_in_threadpool(queue.create_job, job_id, new, total_limits(settings))
    except QueueFull as exc:
        return limit_response(429, exc.limit, str(exc))
    request.app.state.bell.ring("workers")
    stagelog.record(job_id, "admit.body", t0, t1)
    stagelog.record(job_id, "admit.validate", t1, t2)
    stagelog.record(job_id, "admit.store", t2, time.monotonic(), len(new.tiles))
    return JSONResponse(job_public(job), status_code=202, headers={"Location": f"/v1/jobs/{job.id}"})


@router.get("", response_model=JobList, dependencies=[Depends(require_read_token)])
async def list_jobs(request: Request, status: str | None = Query(None, description="queued|running|done|failed|cancelled"),
                    batch_id: str | None = None, limit: int = Query(50, ge=1, le=500), offset: int = Query(0, ge=0, le=MAX_INT),
                    queue: QueueBackend = Depends(get_queue)):
    if status is not None and status not in STATUSES:
        return problems_response([f"status: must be one of {', '.join(STATUSES)}"])
    jobs, total = await run_in_threadpool(queue.list_jobs, status, batch_id, limit, offset)
    paused = await run_in_threadpool(queue.writable)
    items = [_shown(j, paused) for j in jobs]
    for j, out in zip(jobs, items):
        if j.status == "running":
            await run_in_threadpool(request.app.state.etas.progress, queue, j, out["progress"], request.app.state.films)
    return {"items": items, "total": total, "limit": limit, "offset": offset}


def _shown(job, paused: str | None) -> dict:
    # a live job cannot progress while the store refuses writes: say so on the job itself
    out = job_public(job)
    if paused and not job.terminal:
        out["notice"] = f"paused: {paused}; rendering resumes when space is freed"
    return out


async def _job(queue: QueueBackend, job_id: str):
    job = await run_in_threadpool(queue.get_job, job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return job


async def with_error(request: Request, queue: QueueBackend, job, out: dict) -> dict:
    """Add a progressive job's error estimate so far (progress.error) and the job's remaining-time estimate
    (progress.eta, progress.eta_range) to its public form `out`."""
    await run_in_threadpool(live_progress, request.app.state, queue, job, out["progress"])
    return out


def live_progress(state, queue: QueueBackend, job, progress: dict) -> dict:
    """Set what a job's stored record does not hold in `progress`: a progressive job's error estimate and the
    remaining-time estimate (renderer/eta.py, from service/etatrack.py's measurements); blocking."""
    if job.meta.get("passes") and job.tiles_total:
        progress["error"] = state.films.error_stats(queue, job)
    if job.status == "running":
        state.etas.progress(queue, job, progress, state.films)
    return progress


@router.get("/{job_id}", response_model=JobPublic, dependencies=[Depends(require_read_token)])
async def get_job(job_id: str, request: Request, queue: QueueBackend = Depends(get_queue),
                  wait: float = Query(0, ge=0, le=60, description="long poll: hold the answer up to this many seconds "
                                      "until the job changes (a tile done, a new state); a finished job answers at "
                                      "once, a change that leaves it running no sooner than 0.2 s after the poll "
                                      "began (the state then). Poll with ?wait=10 to follow a job as it runs")):
    """The job and its progress."""
    job = first = await _job(queue, job_id)
    start = time.monotonic()
    deadline = start + wait
    earliest = start + min(ANSWER_EVERY, wait)  # a running job's change is answered from here on
    while not job.terminal:
        now = time.monotonic()
        if now >= deadline or (job != first and now >= earliest):
            break
        changed = request.app.state.hub.watch(job_id)  # watch first, then read: no change falls in between
        job = await _job(queue, job_id)
        now = time.monotonic()
        if job.terminal or (job != first and now >= earliest):
            break
        # changed too soon: wait for `earliest` (or the job's end); unchanged: for a change.  (The hub may wake us
        # for an event older than our first read: then the record is unchanged, and we wait on.)
        until = earliest if job != first else deadline
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(changed.wait(), max(until - now, 0.0))
        job = await _job(queue, job_id)
    return await with_error(request, queue, job, _shown(job, await run_in_threadpool(queue.writable)))


@router.get("/{job_id}/tiles", dependencies=[Depends(require_read_token)])
async def job_tiles(job_id: str, state: str | None = Query(None, description="queued|leased|done|cancelled"),
                    queue: QueueBackend = Depends(get_queue)):
    """The job's tiles with their state (e.g. ?state=leased: the tiles being rendered right now)."""
    await _job(queue, job_id)
    tiles = await run_in_threadpool(queue.tiles, job_id)
    return [{"index": t.index, "state": t.state, "attempts": t.attempts, "x0": t.x0, "y0": t.y0, "x1": t.x1,
             "y1": t.y1} for t in tiles if state is None or t.state == state]


@router.get("/{job_id}/scene", dependencies=[Depends(require_read_token)])
async def job_scene(job_id: str, queue: QueueBackend = Depends(get_queue)):
    """The job's scene as validated (defaults left out, assets by id): submit it again to re-run or clone the job."""
    scene_json = await run_in_threadpool(queue.get_scene_json, job_id)
    if scene_json is None:
        raise HTTPException(404, f"no job {job_id!r}")
    return parse_scene(scene_json).model_dump(mode="json", by_alias=True, exclude_defaults=True)


@router.post("/{job_id}/continue", status_code=202, response_model=JobPublic, dependencies=[Depends(require_token)],
             openapi_extra=json_body(JobContinue),
             responses={202: {"description": "the job, refining again"},
                        409: {"description": "the job is not a done progressive job"},
                        422: {"description": "a looser target, fewer samples, or nothing given"}})
async def continue_job(job_id: str, request: Request, settings: Settings = Depends(get_settings),
                       queue: QueueBackend = Depends(get_queue)):
    """Refine a done progressive job from its stored state: a tighter `target_error`, a larger `max_spp` and/or a
    new `time_limit`. The result is the image a new job with those settings renders, at the cost of the new
    samples only."""
    try:
        body = await read_body(request, JobContinue, '{"target_error": 0.005}')
    except BodyError as exc:
        return problems_response(exc.problems, exc.status)
    job = await _job(queue, job_id)
    if not job.meta.get("passes"):
        return problems_response([f"job {job_id}: only a progressive job can be continued (its scene's "
                                  "sampling.mode is not progressive)"], 409, "not progressive")
    if job.status != "done":
        return problems_response([f"job {job_id} is {job.status}; continue it once it is done"], 409, "not done")
    scene = parse_scene(await run_in_threadpool(queue.get_scene_json, job_id))
    s = scene.sampling
    problems = []
    if body.target_error is None and body.max_spp is None and body.time_limit is None:
        problems.append("body: give target_error, max_spp or time_limit")
    if body.target_error is not None and body.target_error > s.target_error:
        problems.append(f"target_error: {body.target_error} is looser than the job's {s.target_error}; continuing "
                        "refines (give at most it)")
    if body.max_spp is not None and body.max_spp < s.max_spp:
        problems.append(f"max_spp: {body.max_spp} is below the job's {s.max_spp}; continuing refines (give at "
                        "least it)")
    if problems:
        return problems_response(problems)
    sampling = s.model_copy(update={k: v for k, v in (("target_error", body.target_error),
                                                     ("max_spp", body.max_spp)) if v is not None})
    scene = parse_scene(scene.model_copy(update={"sampling": sampling}).model_dump(mode="json", by_alias=True))
    problems = check_limits(scene, settings)
    if problems:
        return problems_response(problems)
    meta = {k: v for k, v in job.meta.items() if k != "time_limit"}
    meta["target_error"] = scene.sampling.target_error
    if body.time_limit is not None:
        meta["time_limit"] = body.time_limit
    # the passes each tile has stored, read while the job is done (none can change before continue_job re-queues
    # them): the film the API holds keeps every tile and re-reads only those a continued pass stores again
    passes = {t.index: t.passes for t in await run_in_threadpool(queue.tiles, job_id)}
    try:
        # with max_spp as it was, the tiles settled at the new target stay done (queue/base.py, "Passes")
        settled_at = scene.sampling.target_error if scene.sampling.max_spp == s.max_spp else None
        job = await run_in_threadpool(queue.continue_job, job_id, canonical_json(scene), meta, total_limits(settings),
                                      max_samples_per_pixel(scene.sampling), settled_at)
    except QueueFull as exc:
        return limit_response(429, exc.limit, str(exc))
    if job is None:  # it changed meanwhile, or (Redis) its tiles' states expired
        return problems_response([f"job {job_id} cannot be continued now: it is no longer done, or its stored "
                                  "state has expired"], 409, "cannot continue")
    request.app.state.films.reopen(job_id, passes)
    request.app.state.etas.forget(job_id)
    await run_in_threadpool(results.delete_files, settings.results_dir, job_id)  # the finished images are stale
    request.app.state.bell.ring("workers")
    return JSONResponse(job_public(job), status_code=202, headers={"Location": f"/v1/jobs/{job.id}"})


@router.post("/{job_id}/cancel", response_model=JobPublic, dependencies=[Depends(require_token)])
async def cancel_job(job_id: str, request: Request, queue: QueueBackend = Depends(get_queue)):
    await _job(queue, job_id)
    job = await run_in_threadpool(queue.cancel_job, job_id)
    # the workers rendering its tiles heartbeat now, learn that their leases are gone and stop at the next
    # wavefront, instead of at their next heartbeat (service/doorbell.py, "leases")
    request.app.state.bell.ring("leases")
    return job_public(job)


@router.delete("/{job_id}", status_code=204, dependencies=[Depends(require_token)])
async def delete_job(job_id: str, request: Request, queue: QueueBackend = Depends(get_queue),
                     settings: Settings = Depends(get_settings)):
    job = await _job(queue, job_id)
    if not job.terminal:
        raise HTTPException(409, f"job {job_id} is {job.status}; cancel it before deleting")
    await run_in_threadpool(queue.delete_job, job_id)
    await run_in_threadpool(results.delete_files, settings.results_dir, job_id)
    request.app.state.films.forget(job_id)
    return Response(status_code=204)


async def _image(job_id: str, kind: str, partial: bool, queue: QueueBackend, settings: Settings,
                 films: results.Films, job=None, if_none_match: str | None = None):
    # `if_none_match`: the request's If-None-Match; a done image whose ETag it names is answered 304, unsent
    job = job or await _job(queue, job_id)
    media = results.MEDIA[kind.rsplit(".", 1)[1]]
    if job.status == "done":
        # a progressive job's images change at the same address when it is continued: a cache revalidates them
        # (the file's ETag), where any other done job's never change
        cache = {"Cache-Control": "no-cache" if job.meta.get("passes") else "max-age=31536000, immutable"}
        try:  # only the file asked for: the others are written when they are asked for
            folder = await run_in_threadpool(results.ensure_final, queue, job, settings.results_dir, {kind}, films)
        except results.ResultsStale as exc:
            raise HTTPException(409, f"{exc}; it is refining again (its image is final once it is done)") from None
        except results.ResultsGone as exc:
            raise HTTPException(410, str(exc)) from None
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            # no room for the file: a done job stays readable, encoded for this request alone
            data = await run_in_threadpool(results.final_bytes, queue, job, settings.results_dir, kind, films)
            return Response(data, media_type=media, headers=cache)
        path = folder / kind
        file = FileResponse(path, media_type=media, headers=cache, stat_result=os.stat(path))
        if if_none_match and file.headers["etag"] in {t.strip() for t in if_none_match.split(",")}:
            # what a cache revalidating a continuable job's image (no-cache) holds is still the image: not sent again
            return Response(status_code=304, headers={"ETag": file.headers["etag"], **cache})
        return file
    if not partial:
        raise HTTPException(409, f"job {job_id} is {job.status}; the final image exists once it is done "
                                 "(use ?partial=1 for the current state)")
    if kind in results.RAW_KINDS:  # a live job's partial image is always the raw render
        kind = f"image.{kind.rsplit('.', 1)[1]}"
    data, tiles, hit = await run_in_threadpool(films.get, queue, job, kind)
    return Response(data, media_type=media, headers={"Cache-Control": "no-store", "X-Tessera-Tiles-Done": str(tiles),
                                                      "X-Tessera-Cache": "hit" if hit else "miss"})


@router.get("/{job_id}/image.{fmt}", response_class=Response, dependencies=[Depends(require_media_token)],
            responses={200: {"content": {"image/png": {}, "image/x-exr": {}, "image/x-portable-pixmap": {}}},
                       409: {"description": "not done (without ?partial=1), ?aovs=1 on a job without AOVs, or continued "
                                   "while its image was written"},
                       422: {"description": "?aovs=1 on png/ppm, or with ?raw=1"}})
async def image(job_id: str, fmt: str, request: Request, partial: bool = False,
                aovs: bool = Query(False, description="exr only: add the first-hit AOV channels albedo.R/G/B, "
                                   "N.X/Y/Z, Z, id (and raw.R/G/B on a denoised job); the job needs \"aovs\": true"),
                raw: bool = Query(False, description="a denoised job's raw render (the image as traced); on other "
                                  "jobs the image itself"),
                queue: QueueBackend = Depends(get_queue), settings: Settings = Depends(get_settings)):
    """The render: png / ppm (8-bit sRGB), exr (linear float RGB + exact 'samples' channel, 'error' for progressive
    sampling). A job submitted with "denoise": true serves its denoised image; ?raw=1 the raw one."""
    if fmt not in ("png", "exr", "ppm"):
        raise HTTPException(404, "image formats: png, exr, ppm")
    job = None
    kind = f"image.{fmt}"
    if aovs:
        if fmt != "exr":
            return problems_response([f"aovs: only image.exr carries AOV channels, not image.{fmt}"])
        if raw:
            return problems_response(["aovs: use image.exr?aovs=1 without raw=1: on a denoised job it carries the "
                                      "raw render as the channels raw.R, raw.G, raw.B"])
        job = await _job(queue, job_id)
        if not job_options(job.meta)["aovs"]:
            return problems_response([f"aovs: job {job_id} was rendered without AOVs (submit it with \"aovs\": true "
                                      "to get albedo, N, Z and id channels)"], 409, "no AOVs")
        kind = "image-aovs.exr"
    elif raw:
        job = await _job(queue, job_id)
        if job_options(job.meta)["denoise"]:
            kind = results.raw_kind(fmt)
    return await _image(job_id, kind, partial, queue, settings, request.app.state.films, job,
                        request.headers.get("if-none-match"))


@router.get("/{job_id}/heatmap.{fmt}", response_class=Response, dependencies=[Depends(require_media_token)],
            responses={200: {"content": {"image/png": {}, "image/x-exr": {}}}})
async def heatmap(job_id: str, fmt: str, request: Request, partial: bool = False, style: Literal["palette", "gray"] = "palette",
                  queue: QueueBackend = Depends(get_queue), settings: Settings = Depends(get_settings)):
    """Camera rays per pixel: png (false colour, capped pixels red; ?style=gray: the classic grayscale image,
    rays * 255 / max rays), exr (exact counts as float)."""
    if fmt not in ("png", "exr"):
        raise HTTPException(404, "heatmap formats: png, exr")
    kind = "heatmap-gray.png" if fmt == "png" and style == "gray" else f"heatmap.{fmt}"
    return await _image(job_id, kind, partial, queue, settings, request.app.state.films,
                        if_none_match=request.headers.get("if-none-match"))


# ------------------------------------------------------------------ streams


async def follow(request_or_ws, queue: QueueBackend, hub: EventHub, settings: Settings, job_id: str, after: int,
                 fmt: str, keepalive: float = 15.0):
    """Yield ('event', Event, its frame in wire format `fmt`) / ('progress', dict, None) / ('keepalive', None,
    None) until the final event."""
    while True:
        watcher = hub.watch(job_id)
        evs = await run_in_threadpool(queue.events, job_id, after, settings.stream_batch)
        if not evs and await seen_final(queue, job_id, after):  # resumed at (or past) `final`
            return
        if evs:
            for ev in evs:
                yield "event", ev, await run_in_threadpool(hub.frame, ev, fmt)
                after = ev.seq
                if ev.kind == "final":
                    return
            if len(evs) < settings.stream_batch:
                job = await run_in_threadpool(queue.get_job, job_id)
                if job is None:
                    return
                progress = {"status": job.status, **progress_of(job)}
                await run_in_threadpool(live_progress, request_or_ws.app.state, queue, job, progress)
                yield "progress", progress, None
            continue
        try:
            await asyncio.wait_for(watcher.wait(), keepalive)
        except asyncio.TimeoutError:
            job = await run_in_threadpool(queue.get_job, job_id)
            if job is None:
                return
            yield "keepalive", None, None


async def seen_final(queue: QueueBackend, job_id: str, after: int) -> bool:
    """Whether a client that has seen the events up to `after` has seen the job's `final` event (or the job is
    gone): the job is over and nothing is logged after `after`."""
    job = await run_in_threadpool(queue.get_job, job_id)
    if job is None:
        return True
    # the status is read before the log: `final` is logged with the terminal status, so a job that was over
    # before this read has nothing left to send once the log is empty past `after`
    return job.terminal and not await run_in_threadpool(queue.events, job_id, after, 1)


@router.get("/{job_id}/events", response_class=StreamingResponse, dependencies=[Depends(require_media_token)],
            responses={200: {"content": {"text/event-stream": {}}, "description": "see service/STREAMS.md"}})
async def events(job_id: str, request: Request, after: int | None = Query(None, ge=0, le=MAX_INT),
                 queue: QueueBackend = Depends(get_queue), settings: Settings = Depends(get_settings)):
    """Server-Sent Events: the job's event log from `Last-Event-ID` (or ?after=) on, live, until `final`."""
    await _job(queue, job_id)
    start = after or 0
    last = request.headers.get("last-event-id")
    if last is not None:
        start = parse_seq(last)
        if start is None:
            return problems_response([f"Last-Event-ID: must be an integer sequence number from 0 to {MAX_INT}"])
    hub: EventHub = request.app.state.hub
    if await seen_final(queue, job_id, start):
        # 204 is what tells an EventSource to stop reconnecting (it reconnects after any stream that ends)
        return Response(status_code=204, headers={"Cache-Control": "no-store"})

    async def gen():
        hub.streams += 1
        try:
            yield "retry: 1000\n\n"
            async for kind, a, b in follow(request, queue, hub, settings, job_id, start, "sse"):
                if kind == "event":
                    yield b
                elif kind == "progress":
                    yield sse_plain("progress", a)
                else:
                    yield ": keepalive\n\n"
        except Exception as exc:  # the response has started: say why the stream ends instead of cutting it
            yield sse_plain("error", stream_error(job_id, exc))
        finally:
            hub.streams -= 1

    return StreamingResponse(gen(), media_type="text/event-stream",
                             headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})


def stream_error(job_id: str, exc: Exception) -> dict:
    """The `error` event that ends a stream which cannot go on (the store failed while it was read)."""
    if isinstance(exc, QueueUnavailable):
        log.warning("stream of job %s ended: %s", job_id, exc)
        detail = f"{exc}; the stream cannot go on"
    else:
        log.exception("stream of job %s ended", job_id)
        detail = f"internal error while reading the job's events ({type(exc).__name__})"
    return {"kind": "error", "seq": None, "job_id": job_id, "time": time.time(), "detail": detail}


def parse_seq(value: str | None) -> int | None:
    """Return an event sequence number from a query parameter or header (0 if absent), None if invalid."""
    if value is None or value == "":
        return 0
    value = value.strip()
    # isdigit() alone also takes superscripts and other scripts' digits ('²', '٣'), which int() refuses
    if not (value.isascii() and value.isdigit()) or len(value) > 16 or int(value) > MAX_INT:
        return None
    return int(value)


async def _deny(websocket: WebSocket, status: int, problems: list[str], detail: str) -> None:
    """Refuse a WebSocket handshake with an HTTP `status` and a JSON body (close code 1008 if the server cannot)."""
    try:
        await websocket.send_denial_response(problems_response(problems, status, detail))
    except RuntimeError:
        await websocket.close(code=1008, reason=problems[0][:120])


@router.websocket("/{job_id}/stream")
async def stream(websocket: WebSocket, job_id: str):
    """WebSocket: binary frames (see service/STREAMS.md), resume with ?after=<seq>."""
    from ..security import origin_allowed

    app = websocket.app
    queue: QueueBackend = app.state.queue
    settings: Settings = app.state.settings
    hub: EventHub = app.state.hub
    origin = websocket.headers.get("origin")
    if not origin_allowed(settings, origin, websocket.headers.get("host")):
        return await _deny(websocket, 403, [f"Origin: {origin[:80]!r} is not this server; a WebSocket from another "
                                            "site is refused (see allowed_hosts)"], "cross-site request refused")
    if not settings.reads_public and not token_ok(settings, websocket.headers.get("authorization"),
                                                  websocket.query_params.get("token")):
        return await _deny(websocket, 401, ["token: missing or wrong (pass Authorization: Bearer <token> or "
                                            "?token=<token>)"], "unauthorized")
    after = parse_seq(websocket.query_params.get("after"))
    if after is None:
        return await _deny(websocket, 422, [f"after: must be an integer sequence number from 0 to {MAX_INT}"],
                           "invalid request")
    job = await run_in_threadpool(queue.get_job, job_id)
    if job is None:
        await websocket.close(code=4404, reason=f"no job {job_id}")
        return
    await websocket.accept()
    hub.streams += 1
    try:
        async for kind, a, b in follow(websocket, queue, hub, settings, job_id, after, "ws"):
            if kind == "event":
                await websocket.send_bytes(b)
            elif kind == "progress":
                await websocket.send_bytes(ws_frame({"kind": "progress", "seq": None, "job_id": job_id,
                                                     "time": time.time(), "sections": [], **a}))
            else:
                await websocket.send_bytes(ws_frame({"kind": "keepalive", "seq": None, "sections": []}))
        await websocket.close(code=1000)
    except (WebSocketDisconnect, RuntimeError):
        pass
    except Exception as exc:  # the store failed mid-stream: an error frame, then close as a server error
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            await websocket.send_bytes(ws_frame({**stream_error(job_id, exc), "sections": []}))
            await websocket.close(code=1011)
    finally:
        hub.streams -= 1
