"""/v1/batches: many jobs at once, or one scene swept over parameters (cross product)."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import re
import time
import uuid
from typing import Any, Iterator

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from renderer.scene import SceneError

from ..deps import (BodyError, get_queue, get_settings, job_public, limit_response, problems_response, read_body,
                    require_read_token, require_token)
from renderer import eta
from ..idempotency import idempotent
from ..queue import QueueBackend, QueueFull
from ..rendering import prepare_job, total_limits
from ..schemas import BatchCreate, BatchPublic, JobCreate, json_body, links_to_job
from ..settings import Settings

router = APIRouter(prefix="/v1/batches", tags=["batches"])


def _steps(path: str) -> list[str | int]:
    out: list[str | int] = []
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", path):
        out.append(int(part[1:-1]) if part.startswith("[") else (int(part) if part.isdigit() else part))
    return out


def set_path(doc: dict, path: str, value: Any) -> None:
    """Set `value` at a dotted path (camera.fov, objects[0].radius or objects.0.radius), creating dicts."""
    steps = _steps(path)
    cur: Any = doc
    for i, step in enumerate(steps):
        last = i == len(steps) - 1
        if isinstance(step, int):
            if not isinstance(cur, list) or step >= len(cur):
                raise ValueError(f"sweep.{path}: no list element [{step}] in the scene")
            if last:
                cur[step] = value
            else:
                cur = cur[step]
        else:
            if not isinstance(cur, dict):
                raise ValueError(f"sweep.{path}: '{step}' is not inside an object")
            if last:
                cur[step] = value
            else:
                cur = cur.setdefault(step, {})


def expand(body: BatchCreate, settings: Settings) -> tuple[int, Iterator[tuple[JobCreate, dict]]]:
    """Return (number of jobs, an iterator of (job body, sweep parameters)) without building them all at once.

    A sweep's jobs are made one at a time (a deep copy of the base scene each), so the API holds one expanded
    scene, not hundreds (a 256-job sweep of a 575 KB scene took the API from 103 MB to 998 MB)."""
    if body.jobs is not None:
        if body.scene is not None or body.sweep is not None:
            raise BodyError(["body: give either `jobs` or `scene` (+ `sweep`), not both"])
        for opt in ("aovs", "denoise", "time_limit"):
            if getattr(body, opt) not in (None, False):
                raise BodyError([f"{opt}: with `jobs`, set it on each job (jobs[i].{opt})"])
        return len(body.jobs), ((j, {}) for j in body.jobs)
    if body.scene is None:
        raise BodyError(["body: give `jobs` (a list of jobs) or `scene` with an optional `sweep`"])
    sweep = body.sweep or {}
    keys = list(sweep)
    n = 1
    for k in keys:
        n *= len(sweep[k])
    if n > settings.max_batch_jobs:
        raise BodyError([f"sweep: the cross product has {n} jobs, more than the limit max_batch_jobs="
                         f"{settings.max_batch_jobs}"])

    def jobs():
        for combo in itertools.product(*(sweep[k] for k in keys)):
            scene = copy.deepcopy(body.scene)
            params = dict(zip(keys, combo))
            try:
                for k, v in params.items():
                    set_path(scene, k, v)
            except ValueError as exc:
                raise BodyError([str(exc)]) from None
            label = ",".join(f"{k}={v}" for k, v in params.items())
            name = body.name or "sweep"
            name = f"{name} {label}"[:128] if label else name
            name = re.sub(r"[^A-Za-z0-9 _.,=+\-]", "_", name)
            yield JobCreate(scene=scene, name=name, priority=body.priority, tile_size=body.tile_size,
                            aovs=body.aovs, denoise=body.denoise, time_limit=body.time_limit), params

    return n, jobs()


def aggregate(jobs, etas=None, queue=None, films=None) -> tuple[str, dict[str, int], dict[str, Any]]:
    """The batch's status, counts by status and progress; its ETA (renderer/eta.py ``batch_of_jobs``) from the
    running jobs' estimates (`etas`, the API's service.etatrack.Etas) and the runs of the finished ones."""
    counts: dict[str, int] = {}
    for j in jobs:
        counts[j.status] = counts.get(j.status, 0) + 1
    if counts.get("running") or (counts.get("queued") and len(counts) > 1):
        status = "running"
    elif counts.get("queued"):
        status = "queued"
    elif counts.get("failed"):
        status = "failed"
    elif counts.get("cancelled"):
        status = "cancelled"
    else:
        status = "done"
    done = sum(j.tiles_done for j in jobs)
    total = sum(j.tiles_total for j in jobs)
    started = [j.started_at for j in jobs if j.started_at]
    finished = [j.finished_at for j in jobs if j.finished_at]
    elapsed = None
    if started:
        end = max(finished) if status in ("done", "failed", "cancelled") and finished else time.time()
        elapsed = end - min(started)
    est = eta.DONE if status == "done" else None
    if status == "running" and etas is not None:
        running = [etas.estimate(queue, j, films) for j in jobs if j.status == "running"]
        durations = [j.finished_at - j.started_at for j in jobs if j.status == "done" and j.started_at]
        est = eta.batch_of_jobs(running, durations, counts.get("queued", 0))
    progress = {"tiles_done": done, "tiles_total": total, "fraction": done / total if total else 1.0,
                "rays": sum(j.rays for j in jobs), "samples": sum(j.samples for j in jobs), "elapsed": elapsed,
                **(est.public() if est is not None else {"eta": None, "eta_range": None})}
    return status, counts, progress


@router.post("", status_code=202, response_model=BatchPublic, dependencies=[Depends(require_token)],
             openapi_extra=json_body(BatchCreate),
             responses={202: {"description": "the batch, queued", "links": {"GetBatch": {
                 "operationId": "get_batch_v1_batches__batch_id__get", "parameters": {"batch_id": "$response.body#/id"}},
                 **links_to_job("$response.body#/jobs/0/id")}},
                 415: {"description": "the body is not application/json"},
                 422: {"description": "invalid jobs; `problems` names each JSON path"},
                 429: {"description": "queue full; `limit` names the limit"}})
async def create_batch(request: Request, settings: Settings = Depends(get_settings),
                       queue: QueueBackend = Depends(get_queue)):
    """Submit a list of jobs, or a base scene plus a sweep; returns 202 with the batch. A retry with the same
    `Idempotency-Key` header (and body) returns the batch the first request made."""
    return await idempotent(request, "batch", lambda: _create_batch(request, settings, queue),
                            lambda batch_id: _created(request, queue, batch_id))


async def _created(request: Request, queue: QueueBackend, batch_id: str) -> JSONResponse:
    out = await _batch(request, queue, batch_id)
    return JSONResponse(out, status_code=202, headers={"Location": f"/v1/batches/{batch_id}"})


async def _create_batch(request: Request, settings: Settings, queue: QueueBackend) -> JSONResponse:
    try:
        body = await read_body(request, BatchCreate, "")
        count, specs = expand(body, settings)
        if not count:
            raise BodyError(["jobs: a batch needs at least one job"])
        if count > settings.max_batch_jobs:
            raise BodyError([f"jobs: {count} jobs, more than the limit max_batch_jobs={settings.max_batch_jobs}"])

        def prepare_all():
            # one job at a time: expand, validate, keep only the canonical scene text
            prepared, problems = [], []
            for i, (job, params) in enumerate(specs):
                prefix = f"jobs[{i}].scene" if body.jobs is not None else "scene"
                try:
                    new = prepare_job(job, settings, prefix, request.app.state.assets)
                except SceneError as exc:
                    label = "" if body.jobs is not None else f" (sweep {params})"
                    problems.extend(p + label for p in exc.problems)
                    continue
                if params:  # beside the job's options (aovs, denoise), which also live in meta
                    new = dataclasses.replace(new, meta={**(new.meta or {}), "sweep": params})
                prepared.append((uuid.uuid4().hex[:16], new))
            if problems:
                raise SceneError(problems)
            return prepared

        prepared = await run_in_threadpool(prepare_all)
    except BodyError as exc:
        return problems_response(exc.problems, exc.status)
    except SceneError as exc:
        return problems_response(exc.problems, 422, "invalid scene")
    batch_id = "b" + uuid.uuid4().hex[:15]
    try:
        await run_in_threadpool(queue.create_batch_jobs, batch_id, prepared,
                                {"sweep": body.sweep} if body.sweep else {}, total_limits(settings))
    except QueueFull as exc:
        return limit_response(429, exc.limit, str(exc))
    request.app.state.bell.ring("workers")
    del prepared
    return await _created(request, queue, batch_id)


async def _batch(request: Request, queue: QueueBackend, batch_id: str) -> dict:
    state = request.app.state

    def load():
        b = queue.get_batch(batch_id)
        if b is None:
            return None
        jobs = [j for j in (queue.get_job(i) for i in b["job_ids"]) if j is not None]
        return b, jobs, aggregate(jobs, state.etas, queue, state.films)

    got = await run_in_threadpool(load)
    if got is None:
        raise HTTPException(404, f"no batch {batch_id!r}")
    b, jobs, (status, counts, progress) = got
    return {"id": batch_id, "status": status, "created_at": b["created_at"], "counts": counts, "progress": progress,
            "meta": b["meta"], "jobs": [job_public(j) for j in jobs]}


@router.get("/{batch_id}", response_model=BatchPublic, dependencies=[Depends(require_read_token)])
async def get_batch(batch_id: str, request: Request, queue: QueueBackend = Depends(get_queue)):
    return await _batch(request, queue, batch_id)
