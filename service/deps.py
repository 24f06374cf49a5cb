"""Shared FastAPI dependencies: settings, queue, auth, error helpers."""

from __future__ import annotations

import hmac
from typing import Any

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse

from .queue import JobRecord, QueueBackend
from .settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request) -> QueueBackend:
    return request.app.state.queue


def require_token(request: Request) -> None:
    """If TESSERA_API_TOKEN is set, mutating endpoints need 'Authorization: Bearer <token>'."""
    token = request.app.state.settings.api_token
    if not token:
        return
    got = request.headers.get("authorization", "")
    scheme, _, value = got.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(), token.encode()):
        raise HTTPException(401, "missing or wrong bearer token (this server requires Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def problems_response(problems: list[str], status: int = 422, detail: str = "invalid request") -> JSONResponse:
    errors = []
    for p in problems:
        path, sep, msg = p.partition(": ")
        errors.append({"path": path, "message": msg} if sep else {"path": "", "message": p})
    return JSONResponse({"detail": detail, "problems": problems, "errors": errors}, status_code=status)


def limit_response(status: int, limit: str, message: str, **extra: Any) -> JSONResponse:
    headers = {"Retry-After": "5"} if status in (429, 503) else None
    return JSONResponse({"detail": message, "limit": limit, **extra}, status_code=status, headers=headers)


def job_links(job: JobRecord) -> dict[str, str]:
    base = f"/v1/jobs/{job.id}"
    return {
        "self": base,
        "cancel": f"{base}/cancel",
        "events": f"{base}/events",
        "stream": f"{base}/stream",
        "image_png": f"{base}/image.png",
        "image_exr": f"{base}/image.exr",
        "image_ppm": f"{base}/image.ppm",
        "heatmap_png": f"{base}/heatmap.png",
        "heatmap_exr": f"{base}/heatmap.exr",
        "viewer": f"/jobs/{job.id}",
    }


def job_public(job: JobRecord) -> dict[str, Any]:
    from .events import progress_of

    return {
        "id": job.id, "name": job.name, "status": job.status, "priority": job.priority,
        "created_at": job.created_at, "started_at": job.started_at, "finished_at": job.finished_at,
        "width": job.width, "height": job.height, "tile_size": job.tile_size, "batch_id": job.batch_id,
        "error": job.error, "progress": progress_of(job), "meta": job.meta, "links": job_links(job),
    }
