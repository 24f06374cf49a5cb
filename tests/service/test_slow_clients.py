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
    srv = server_factory(workers=2)
    with srv.client() as c:
        # 768 tiles: an event log of ~2.5 MB that every stalled stream would hold if the server buffered
        r = c.post("/v1/jobs", json={"scene": tiny_scene(512, 384, sampling={"mode": "uniform", "spp": 1}),
                                     "tile_size": 16, "name": "many tiles"})
        assert r.status_code == 202, r.text
        jid = r.json()["id"]
        rss0 = _rss_kib(srv.proc.pid)
        stalled = [_stalled_stream(srv.port, f"/v1/jobs/{jid}/events") for _ in range(STALLED)]
        try:
            t0 = time.monotonic()
            job = srv.wait_job(jid, timeout=120)
            assert job["status"] == "done" and job["progress"]["tiles_total"] == 768
            # a healthy client still gets the whole replay while the stalled ones sit on full buffers
            tiles = 0
            with httpx.stream("GET", f"{srv.url}/v1/jobs/{jid}/events", timeout=60) as s:
                for line in s.iter_lines():
                    if line.startswith("event:") and line.split(":", 1)[1].strip() == "tile":
                        tiles += 1
                    if line.startswith("event:") and line.split(":", 1)[1].strip() == "final":
                        break
            assert tiles == 768
            grown_mib = (_rss_kib(srv.proc.pid) - rss0) / 1024
            print(f"API RSS grew {grown_mib:.1f} MiB with {STALLED} stalled streams")
            # buffering every stalled stream's log would take ~50 MB; a read batch per client is ~0.1 MB
            assert grown_mib < 25, f"API process grew by {grown_mib:.0f} MiB"
            assert c.get("/healthz").status_code == 200
            assert time.monotonic() - t0 < 120
        finally:
            for s in stalled:
                s.close()
