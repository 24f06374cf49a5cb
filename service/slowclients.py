"""Deadlines for clients that send a request slowly: its head (request line and headers), then its body.

uvicorn times out only idle kept-alive connections, and stops that timer at a connection's first byte, so a
client that never finishes its headers held a connection (and a file descriptor) for as long as it liked.
:func:`protocol_with_head_timeout` is uvicorn's h11 protocol with a deadline for every request head; the body
deadline is kept by the ``BodyLimit`` middleware (service/app.py), which reads every request body first.
Both answer ``408 Request Timeout`` and close the connection.
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.h11_impl import H11Protocol

_408 = (b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
        b"content-length: %d\r\n\r\n%s")


def timeout_response(message: bytes) -> bytes:
    return _408 % (len(message), message)


class HeadTimeoutH11(H11Protocol):
    """The h11 protocol with a deadline for the request head: `head_timeout` seconds from the connection (or the
    end of its previous response) to a complete request line and headers."""

    head_timeout = 10.0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head_timer: asyncio.TimerHandle | None = None
        self._arm_head_timer()

    def _arm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
        self._head_timer = self.loop.call_later(self.head_timeout, self._head_timed_out, self.cycle)

    def on_response_complete(self) -> None:
        self._arm_head_timer()  # before: a pipelined request handled in there starts a new cycle
        super().on_response_complete()

    def connection_lost(self, exc) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        super().connection_lost(exc)

    def _head_timed_out(self, cycle) -> None:
        self._head_timer = None
        if self.transport.is_closing() or self.transport.get_protocol() is not self:
            return  # closed, or upgraded to a WebSocket
        if self.cycle is not cycle or (cycle is not None and not cycle.response_complete):
            return  # a request head arrived since
        message = (b'{"detail": "request headers not complete within %g s (the limit header_timeout)", '
                   b'"limit": "header_timeout"}' % self.head_timeout)
        self.transport.write(timeout_response(message))
        self.transport.close()


def protocol_with_head_timeout(seconds: float) -> type[HeadTimeoutH11]:
    """Return the uvicorn ``http`` protocol class with a `seconds` deadline for request heads."""
    return type("HeadTimeoutH11", (HeadTimeoutH11,), {"head_timeout": float(seconds)})
