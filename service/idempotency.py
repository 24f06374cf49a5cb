"""``Idempotency-Key`` for ``POST /v1/jobs`` and ``POST /v1/batches``: a client that retries a request it got no
answer to (a timeout, a dropped connection) sends the same key, and gets the job or batch the first request
made instead of a second one.

A key is remembered for :data:`KEEP_SECONDS` in ``<data>/idempotency`` (one small file per key, named by its
hash, so it survives a restart), with the hash of the request body: the same key with another body is a 422.
Requests with one key are handled one at a time in this process, so two concurrent retries make one object.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import time
import uuid
import weakref
from pathlib import Path
from typing import Awaitable, Callable

from fastapi import Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from .deps import problems_response

KEEP_SECONDS = 24 * 3600
HEADER = "idempotency-key"

_locks: "weakref.WeakValueDictionary[str, asyncio.Lock]" = weakref.WeakValueDictionary()


def _file(data_dir: Path, key: str) -> Path:
    return Path(data_dir) / "idempotency" / hashlib.sha256(key.encode("latin-1")).hexdigest()


def _load(path: Path) -> dict | None:
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(entry, dict) or time.time() - entry.get("at", 0) > KEEP_SECONDS:
        return None
    return entry


def _save(path: Path, entry: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(entry))
    os.replace(tmp, path)


def collect(data_dir: Path) -> None:
    """Forget keys older than KEEP_SECONDS."""
    folder = Path(data_dir) / "idempotency"
    if not folder.is_dir():
        return
    cutoff = time.time() - KEEP_SECONDS
    for p in folder.iterdir():
        try:
            if p.stat().st_mtime < cutoff:
                p.unlink()
        except OSError:
            continue


async def idempotent(request: Request, kind: str, create: Callable[[], Awaitable[Response]],
                     replay: Callable[[str], Awaitable[Response]]) -> Response:
    """Run `create` (which answers 202 with a JSON body holding the new object's `id`), or, for a key seen
    before with the same body, `replay(id)` of what it created."""
    key = request.headers.get(HEADER)
    if key is None:
        return await create()
    if not 1 <= len(key) <= 255 or not key.isprintable() or not key.isascii():
        return problems_response(["Idempotency-Key: must be 1 to 255 printable ASCII characters"])
    digest = hashlib.sha256(await request.body()).hexdigest()
    path = _file(request.app.state.settings.data_dir, key)
    lock = _locks.get(key)
    if lock is None:
        lock = _locks[key] = asyncio.Lock()
    async with lock:
        entry = await run_in_threadpool(_load, path)
        if entry is not None:
            if entry.get("kind") != kind or entry.get("body") != digest:
                return problems_response([f"Idempotency-Key: {key[:60]!r} was used for a different request in the "
                                          f"last {KEEP_SECONDS // 3600} hours; use a new key for a new request"])
            return await replay(entry["id"])
        response = await create()
        if response.status_code == 202 and isinstance(response, JSONResponse):
            made = json.loads(response.body)["id"]
            try:
                await run_in_threadpool(_save, path, {"kind": kind, "body": digest, "id": made, "at": time.time()})
            except OSError:  # the object exists: answer for it; a retry would make another (as without a key)
                pass
        return response
