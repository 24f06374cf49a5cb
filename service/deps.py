"""Shared FastAPI dependencies: settings, queue, auth, request bodies and error helpers."""

from __future__ import annotations

import functools
import hmac
import json
import re
from typing import Any, Iterable

from fastapi import HTTPException, Request
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from renderer.scene import did_you_mean, json_path, known_keys

from .queue import JobRecord, QueueBackend
from .settings import Settings

# The largest integer a query parameter or header may carry (offsets, sequence numbers): 2^53 - 1, exact in
# JSON, JavaScript and both stores (SQLite and Redis integers are 64-bit; a larger value overflows them).
MAX_INT = 2**53 - 1


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_queue(request: Request) -> QueueBackend:
    return request.app.state.queue


# ------------------------------------------------------------------ auth


def token_ok(settings: Settings, authorization: str | None, query_token: str | None = None) -> bool:
    """Return True if no token is configured or the request carries it (bearer header, or ?token= for streams)."""
    token = settings.api_token
    if not token:
        return True
    if authorization:
        scheme, _, value = authorization.partition(" ")
        if scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), token.encode()):
            return True
    return query_token is not None and hmac.compare_digest(query_token.encode(), token.encode())


def _unauthorized() -> HTTPException:
    return HTTPException(401, "missing or wrong bearer token (this server requires Authorization: Bearer <token>)",
                         headers={"WWW-Authenticate": "Bearer"})


def require_token(request: Request) -> None:
    """If TESSERA_API_TOKEN is set, mutating endpoints need 'Authorization: Bearer <token>'."""
    if not token_ok(request.app.state.settings, request.headers.get("authorization")):
        raise _unauthorized()


def require_read_token(request: Request) -> None:
    """Reads need the token too when one is set, unless TESSERA_PUBLIC_READS is on (see Settings.reads_public),
    in the Authorization header (URLs end up in logs and browser history)."""
    settings: Settings = request.app.state.settings
    if not settings.reads_public and not token_ok(settings, request.headers.get("authorization")):
        raise _unauthorized()


def require_media_token(request: Request) -> None:
    """As require_read_token, but the token may also come as ``?token=``: for streams and images, which browsers
    fetch with EventSource, WebSocket or <img> and cannot add a header to."""
    settings: Settings = request.app.state.settings
    if settings.reads_public:
        return
    if not token_ok(settings, request.headers.get("authorization"), request.query_params.get("token")):
        raise _unauthorized()


# ------------------------------------------------------------------ errors


def problems_from_errors(errors: Iterable[dict], prefix: str = "", strip_source: bool = False,
                         schema: dict | None = None) -> list[str]:
    """Return 'json.path: message' strings for pydantic error dicts (the one formatter of the API's 422s).

    `strip_source` drops FastAPI's leading 'body' / 'query' / 'path' / 'header' location step; with the JSON
    `schema` of the validated model, an unknown key gets the closest known one ("did you mean ...")."""
    out = []
    for e in errors:
        loc = tuple(e.get("loc", ()))
        if strip_source and loc and loc[0] in ("body", "query", "path", "header"):
            loc = loc[1:]
        path = json_path(loc)
        if prefix:
            path = f"{prefix}.{path}" if path else prefix
        msg = str(e.get("msg", "")).removeprefix("Value error, ")
        if e.get("type") == "extra_forbidden":
            msg = "unknown key" + (did_you_mean(loc[-1], known_keys(schema, loc[:-1])) if schema and loc else "")
        out.append(f"{path or 'body'}: {msg}")
    return out


def problems_response(problems: list[str], status: int = 422, detail: str = "invalid request") -> JSONResponse:
    errors = []
    for p in problems:
        path, sep, msg = p.partition(": ")
        errors.append({"path": path, "message": msg} if sep else {"path": "", "message": p})
    return JSONResponse({"detail": detail, "problems": problems, "errors": errors}, status_code=status)


def limit_response(status: int, limit: str, message: str, **extra: Any) -> JSONResponse:
    headers = {"Retry-After": "5"} if status in (429, 503, 507) else None
    return JSONResponse({"detail": message, "limit": limit, **extra}, status_code=status, headers=headers)


# ------------------------------------------------------------------ request bodies


class BodyError(Exception):
    """A request body that cannot be used; `problems` are 'path: message' strings, `status` the HTTP status."""

    def __init__(self, problems: list[str], status: int = 422):
        self.problems, self.status = problems, status


def _is_json(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


def _parse_int(text: str) -> int | float:
    # Python refuses to convert integers over 4300 digits (a ValueError for the whole body): parse an absurdly
    # long integer as a float instead (infinity), so the field it sits in reports "must be a finite number".
    return int(text) if len(text) <= 64 else float(text)


async def read_json(request: Request):
    """Return the parsed JSON body; raise BodyError (415 unless the Content-Type is JSON, 422 if malformed).

    Requiring application/json keeps other web pages out: a browser sends a cross-site POST without asking
    (no CORS preflight) only for text/plain, form and multipart bodies."""
    ctype = request.headers.get("content-type", "")
    if not _is_json(ctype):
        raise BodyError([f"Content-Type: must be application/json (got {ctype[:60] or 'none'!r})"], 415)
    raw = await request.body()
    try:  # JSON is UTF-8 (RFC 8259); json.loads would also take UTF-16 and UTF-32 bytes, and UTF-8 surrogates
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BodyError([f"body: not UTF-8 text ({exc.reason} at byte {exc.start}); send JSON as UTF-8"]) from None
    try:
        data = json.loads(text, parse_int=_parse_int)
    except RecursionError:
        raise BodyError(["body: JSON nested too deeply"]) from None
    except ValueError as exc:  # JSONDecodeError, and integers over 4300 digits
        raise BodyError([f"body: malformed JSON ({str(exc)[:200]})"]) from None
    if _SURROGATE.search(text):
        problem = lone_surrogate(data)
        if problem:
            raise BodyError([problem])
    return data


# A JSON escape of a UTF-16 surrogate (\ud800-\udfff): json.loads keeps it as a lone surrogate when it is not half
# of a pair, a str that nothing can encode (every later .encode() failed with a 500).  The pattern only says
# whether to look; lone_surrogate decides.
_SURROGATE = re.compile(r"\\u[dD][89a-fA-F]")


def _has_lone_surrogate(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return True
    return False


def lone_surrogate(data: Any) -> str | None:
    """Return 'json.path: message' for the first string (key or value) of `data` that holds a lone UTF-16
    surrogate, else None.  Walks without recursion (the body may nest as deep as the parser allowed)."""
    stack: list[tuple[tuple, Any]] = [((), data)]
    while stack:
        loc, node = stack.pop()
        if isinstance(node, dict):
            for key, value in node.items():
                if _has_lone_surrogate(key):
                    where = json_path(loc) or "body"
                    return (f"{where}: the key '{ascii(key)[1:-1]}' holds a lone UTF-16 surrogate (half of a "
                            "\\ud800-\\udfff pair), which is not a Unicode character")
                stack.append((loc + (key,), value))
        elif isinstance(node, list):
            stack.extend((loc + (i,), v) for i, v in enumerate(node))
        elif isinstance(node, str) and _has_lone_surrogate(node):
            return (f"{json_path(loc) or 'body'}: holds a lone UTF-16 surrogate (half of a \\ud800-\\udfff pair), "
                    "which is not a Unicode character")
    return None


async def read_body(request: Request, model, shape: str):
    """Return the request body validated as `model`; raise BodyError naming each problem (`shape` says what a
    body must look like when it is not a JSON object)."""
    data = await read_json(request)
    if not isinstance(data, dict):
        raise BodyError([f"body: must be a JSON object {shape}".rstrip()])
    if "scene" in model.model_fields and "scene" not in data and set(data) & set(_scene_keys()):
        # a scene sent as it is (e.g. GET /v1/jobs/{id}/scene re-posted): one hint, not a problem per key
        raise BodyError([f"body: this is a scene, not a request: wrap it as {{\"scene\": <the scene>}}, with the "
                         f"options ({', '.join(k for k in model.model_fields if k != 'scene')}) beside \"scene\""])
    try:
        return model.model_validate(data)
    except RecursionError:
        raise BodyError(["body: JSON nested too deeply"]) from None
    except ValidationError as err:
        raise BodyError(problems_from_errors(err.errors(include_url=False), schema=_schema(model))) from None


@functools.lru_cache(maxsize=None)
def _schema(model) -> dict:
    return model.model_json_schema()


@functools.lru_cache(maxsize=1)
def _scene_keys() -> tuple[str, ...]:
    from renderer.scene import Scene

    return tuple(f.alias or name for name, f in Scene.model_fields.items())


# ------------------------------------------------------------------ jobs


def job_public(job: JobRecord) -> dict[str, Any]:
    """Return the public JSON form of a job (schemas.JobPublic read from the record's attributes)."""
    from .schemas import JobPublic

    return JobPublic.model_validate(job, from_attributes=True).model_dump(mode="json")
