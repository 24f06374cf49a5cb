"""Slow stream clients never block workers, other clients, or grow the server's memory without bound."""

from __future__ import annotations

import socket
import time

import httpx

from svc_helpers import tiny_scene


def _rss_kib(pid: int) -> int:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def _stalled_stream(port: int, path: str) -> socket.socket:
    """Open a stream request with a tiny receive buffer and never read from it."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nAccept: text/event-stream\r\n\r\n".encode())
    return s


STALLED = 20


def test_stalled_clients_do_not_block_workers_or_other_streams(server_factory):
    # a stream holds one read batch of the log while its client is stalled: keep it small so the
    # bounded footprint (clients x batch) stands well apart from buffering the whole log per client
    srv = server_factory(workers=2, env={"TESSERA_STREAM_BATCH": "4"})
    with srv.client() as c:
        # warm every code path the measured part uses (streams, events, images), so RSS growth is the backlog only
        warm = c.post("/v1/jobs", json={"scene": tiny_scene(64, 48), "tile_size": 16, "name": "warm-up"}).json()["id"]
        srv.wait_job(warm)
        with httpx.stream("GET", f"{srv.url}/v1/jobs/{warm}/events", timeout=60) as s:
            for line in s.iter_lines():
                if line.startswith("event:") and line.split(":", 1)[1].strip() == "final":
                    break
        # 3072 tiles: an event log of ~10 MB, more than a socket's kernel buffers (4 MB) can absorb, so the
        # server itself must hold back; buffering it per stalled client would take ~200 MB
        r = c.post("/v1/jobs", json={"scene": tiny_scene(1024, 768, sampling={"mode": "uniform", "spp": 1}),
                                     "tile_size": 16, "name": "many tiles"})
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        rss0 = _rss_kib(srv.proc.pid)
        stalled = [_stalled_stream(srv.port, f"/v1/jobs/{jid}/events") for _ in range(STALLED)]
        try:
            t0 = time.monotonic()
            job = srv.wait_job(jid, timeout=120)
            assert job["status"] == "done" and job["progress"]["tiles_total"] == 3072
            grown_mib = (_rss_kib(srv.proc.pid) - rss0) / 1024
            print(f"API RSS grew {grown_mib:.1f} MiB with {STALLED} stalled streams")
            # measured: ~0.5 MiB per stalled client (one read batch and socket state), whatever the log's length
            assert grown_mib < 40, f"API process grew by {grown_mib:.0f} MiB"
            # a healthy client still gets the whole replay while the stalled ones sit on full buffers
            tiles = 0
            with httpx.stream("GET", f"{srv.url}/v1/jobs/{jid}/events", timeout=60) as s:
                for line in s.iter_lines():
                    if line.startswith("event:") and line.split(":", 1)[1].strip() == "tile":
                        tiles += 1
                    if line.startswith("event:") and line.split(":", 1)[1].strip() == "final":
                        break
            assert tiles == 3072
            assert c.get("/healthz").status_code == 200
            assert time.monotonic() - t0 < 120
        finally:
            for s in stalled:
                s.close()


def _reply(s: socket.socket, timeout: float = 30) -> bytes:
    """What the server sends until it closes the connection (raises socket.timeout if it never does)."""
    s.settimeout(timeout)
    out = b""
    while chunk := s.recv(65536):
        out += chunk
    return out


def _one_response(s: socket.socket, timeout: float = 30) -> bytes:
    """One whole response (head and Content-Length body) off a kept-alive connection: a recv may hold only
    part of it, and the rest would be read as the start of the next."""
    s.settimeout(timeout)
    out = b""
    while b"\r\n\r\n" not in out:
        chunk = s.recv(65536)
        assert chunk, f"the connection closed mid-response: {out!r}"
        out += chunk
    head, _, body = out.partition(b"\r\n\r\n")
    length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:"))
    while len(body) < length:
        chunk = s.recv(65536)
        assert chunk, f"the connection closed mid-response: {out!r}"
        body += chunk
    return head + b"\r\n\r\n" + body


def test_headers_and_bodies_that_never_finish_are_timed_out(server_factory):
    srv = server_factory(workers=0, env={"TESSERA_RENDERER": "fake", "TESSERA_HEADER_TIMEOUT": "1",
                                         "TESSERA_BODY_TIMEOUT": "1"})
    heads = []
    for _ in range(50):  # slowloris: connections that never finish their headers
        s = socket.create_connection(("127.0.0.1", srv.port))
        s.sendall(b"GET /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        heads.append(s)
    body = socket.create_connection(("127.0.0.1", srv.port))  # a body that stalls after 10 of 1000 bytes
    body.sendall(b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                 b"Content-Length: 1000\r\n\r\n{\"scene\": ")
    idle = socket.create_connection(("127.0.0.1", srv.port))  # a kept-alive connection that starts a second head
    idle.sendall(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    first = _one_response(idle)
    assert first.startswith(b"HTTP/1.1 200"), first
    idle.sendall(b"GET /healthz HTTP/1.1\r\nHo")
    try:
        for s in heads:
            assert _reply(s).startswith(b"HTTP/1.1 408"), "a connection without complete headers stayed open"
        reply = _reply(body)
        assert reply.startswith(b"HTTP/1.1 408") and b"body_timeout" in reply, reply
        assert _reply(idle).startswith(b"HTTP/1.1 408")
    finally:
        for s in heads + [body, idle]:
            s.close()
    with srv.client() as c:  # ordinary clients are not affected
        assert c.get("/healthz").status_code == 200
        assert c.post("/v1/jobs", json={"scene": tiny_scene(8, 8)}).status_code == 202
