"""Requests from other web sites and foreign host names: what the service refuses before any route runs.

* ``Host`` must be one of ``Settings.allowed_hosts`` (default: loopback names and the bind address), so a DNS
  rebinding page (evil.example resolving to 127.0.0.1) is not served.
* A request that changes something (POST, PUT, PATCH, DELETE) and carries an ``Origin`` header must come from
  this server's own origin; so must every WebSocket (browsers always send ``Origin`` there). Clients that are
  not browsers send no ``Origin`` and are not affected.
* JSON bodies must be ``application/json`` (service/deps.py ``read_json``), which a cross-site page cannot send
  without a CORS preflight that this service never grants.
"""

from __future__ import annotations

import json
import re
from urllib.parse import urlsplit

from .settings import Settings

UNSAFE = ("POST", "PUT", "PATCH", "DELETE")


def host_name(host: str | None) -> str:
    """Return the lower-case host name of a Host header value, without the port ('[::1]:8000' -> '::1')."""
    host = (host or "").strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    if host.count(":") == 1:
        host = host.split(":", 1)[0]
    return host


# host[:port] as RFC 9110 allows it in a Host header: a name or IPv4 address, or an [IPv6] literal, and digits
# for the port; anything else ('127.0.0.1:1@evil.example', two ports) is not a Host to compare with a name
HOST_SYNTAX = re.compile(r"(\[[0-9a-f:.]+\]|[a-z0-9_.-]+)(:[0-9]{1,5})?")


def host_allowed(settings: Settings, host: str | None) -> bool:
    """Return True if the Host header names this server (see Settings.allowed_hosts)."""
    allowed = settings.allowed_host_names
    if "*" in allowed:
        return True
    return HOST_SYNTAX.fullmatch((host or "").strip().lower()) is not None and host_name(host) in allowed


def origin_allowed(settings: Settings, origin: str | None, host: str | None) -> bool:
    """Return True if a request with this Origin may act: no Origin (not a browser), or the server's own origin."""
    if origin is None:
        return True
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False  # 'null' (sandboxed pages, file://) and anything else
    return parts.netloc.lower() == (host or "").strip().lower() and host_allowed(settings, parts.netloc)


class HostAndOrigin:
    """ASGI middleware: 400 for a Host outside allowed_hosts, 403 for an unsafe cross-origin HTTP request."""

    def __init__(self, app, settings: Settings):
        self.app = app
        self.settings = settings

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        raw = scope.get("headers") or []
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in raw}
        host = headers.get("host")
        if sum(k.lower() == b"host" for k, _ in raw) > 1:  # which one would the app, a proxy, a log believe?
            return await self._reject(scope, receive, send, 400, "Host: more than one Host header", "allowed_hosts")
        if not host_allowed(self.settings, host):
            return await self._reject(scope, receive, send, 400, f"Host: {host_name(host)[:80]!r} is not one of this "
                                      "server's names; add it to TESSERA_ALLOWED_HOSTS (comma-separated) to serve it",
                                      "allowed_hosts")
        if scope["type"] == "http" and scope["method"] in UNSAFE and not origin_allowed(
                self.settings, headers.get("origin"), host):
            return await self._reject(scope, receive, send, 403, f"Origin: {headers.get('origin', '')[:80]!r} is "
                                      "another site; requests that change something must come from this server's "
                                      "own pages or from a client that is not a browser", "origin")
        return await self.app(scope, receive, send)

    @staticmethod
    async def _reject(scope, receive, send, status: int, message: str, limit: str):
        body = json.dumps({"detail": message, "limit": limit, "problems": [message]}).encode()
        start = {"status": status, "headers": [(b"content-type", b"application/json"),
                                               (b"content-length", str(len(body)).encode())]}
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            if "websocket.http.response" in scope.get("extensions", {}):
                await send({"type": "websocket.http.response.start", **start})
                await send({"type": "websocket.http.response.body", "body": body})
            else:
                await send({"type": "websocket.close", "code": 1008})
            return
        await send({"type": "http.response.start", **start})
        await send({"type": "http.response.body", "body": body})
