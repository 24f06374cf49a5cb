"""/healthz and /metrics (Prometheus text format)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, PlainTextResponse

from ..deps import get_queue, require_read_token
from ..queue import QueueBackend
from ..queue.base import STATUSES

router = APIRouter(tags=["health"])


def _workers(request: Request, queue: QueueBackend) -> int:
    sup = request.app.state.supervisor
    if sup is not None:
        return sup.alive()
    return len(queue.lease_owners())


def problems(request: Request, queue: QueueBackend) -> list[str]:
    """Return what keeps the service from working normally ('component: why'); empty when healthy."""
    out = []
    damage = request.app.state.store_damage
    if damage:
        out.append(f"store: {damage}")
    reason = queue.writable()
    if reason:
        out.append(f"store: {reason}; new jobs are refused and running jobs are paused until space is freed")
    sup = request.app.state.supervisor
    if sup is not None:
        looping = sup.crash_loop()
        if looping:
            out.append(f"workers: {looping}")
    return out


@router.get("/healthz", responses={503: {"description": "the store cannot be read at all"}})
async def healthz(request: Request, queue: QueueBackend = Depends(get_queue)):
    """Always public. `status` is ok, or degraded with `problems` (disk full, workers that keep dying: the
    service still serves what it has, so the answer stays 200); 503 when the store cannot be read."""
    try:
        counts = await run_in_threadpool(queue.status_counts)
    except Exception as exc:  # the store is unusable
        return JSONResponse({"status": "error", "detail": f"queue store unavailable: {exc}",
                             "problems": [f"store: {exc}"]}, status_code=503)
    found = await run_in_threadpool(problems, request, queue)
    # degraded is still 200: the service serves what it has (finished jobs, reads), so a load balancer must not
    # take it out; monitoring reads `status` and `problems`
    return {"status": "degraded" if found else "ok", "backend": request.app.state.settings.queue_backend,
            "workers": _workers(request, queue), "jobs": counts, "problems": found}


@router.get("/metrics", response_class=PlainTextResponse, dependencies=[Depends(require_read_token)])
async def metrics(request: Request, queue: QueueBackend = Depends(get_queue)):
    def collect():
        t = time.time()
        return queue.status_counts(), queue.queued_tiles(), queue.tiles_done_since(t - 60)

    counts, depth, recent = await run_in_threadpool(collect)
    hub = request.app.state.hub
    sup = request.app.state.supervisor
    lines = [
        "# HELP tessera_jobs Jobs by status.",
        "# TYPE tessera_jobs gauge",
        *[f'tessera_jobs{{status="{s}"}} {counts.get(s, 0)}' for s in STATUSES],
        "# HELP tessera_queue_depth Tiles waiting for a worker.",
        "# TYPE tessera_queue_depth gauge",
        f"tessera_queue_depth {depth}",
        "# HELP tessera_tiles_per_second Tiles completed per second over the last minute.",
        "# TYPE tessera_tiles_per_second gauge",
        f"tessera_tiles_per_second {recent / 60:.4f}",
        "# HELP tessera_workers Worker processes alive (supervised) or holding a lease.",
        "# TYPE tessera_workers gauge",
        f"tessera_workers {_workers(request, queue)}",
        "# HELP tessera_worker_restarts_total Worker processes restarted by the supervisor.",
        "# TYPE tessera_worker_restarts_total counter",
        f"tessera_worker_restarts_total {sup.restarts if sup is not None else 0}",
        "# HELP tessera_streams Open SSE/WebSocket streams.",
        "# TYPE tessera_streams gauge",
        f"tessera_streams {hub.streams}",
    ]
    return PlainTextResponse("\n".join(lines) + "\n", media_type="text/plain; version=0.0.4")
