"""Fan-out of the per-job event logs to streams, and the wire formats (see STREAMS.md).

The queue's event log is the only buffer: a stream reads at most
``stream_batch`` events at a time from the log at its own pace, so a slow client
holds back only itself and never grows server memory; the hub merely wakes up
streams whose job has new events (one poll of the log for the whole process).
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import struct
import threading
from collections import OrderedDict
from typing import Any

import numpy as np

from renderer.imageio import to_srgb8

from . import stagelog, tileblob
from .queue import Event, QueueBackend

log = logging.getLogger("tessera.events")

FRAME_MAGIC = b"TSF1"


class FrameCache:
    """Encoded stream frames of recent events by (job id, seq, wire format), up to `max_bytes` in all.

    Every client that streams a job gets the same bytes for an event, so a tile's frame is encoded (and its
    result read from the store) once, not once per connected client."""

    def __init__(self, max_bytes: int = 64 * 1024 * 1024):
        self.max_bytes = max_bytes
        self._frames: OrderedDict[tuple[str, int, str], bytes | str] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: tuple[str, int, str]) -> bytes | str | None:
        with self._lock:
            frame = self._frames.get(key)
            if frame is None:
                self.misses += 1
                return None
            self._frames.move_to_end(key)
            self.hits += 1
            return frame

    def put(self, key: tuple[str, int, str], frame: bytes | str) -> None:
        with self._lock:
            if key in self._frames:
                return
            self._frames[key] = frame
            self._bytes += len(frame)
            while self._bytes > self.max_bytes and len(self._frames) > 1:
                _, old = self._frames.popitem(last=False)
                self._bytes -= len(old)


class EventHub:
    """Wakes the streams of jobs that have new events: it follows the queue's change log, polling it at once
    when a worker rings the API's doorbell (service/doorbell.py) and at least every `interval` seconds."""

    def __init__(self, queue: QueueBackend, interval: float | None = None):
        self.queue = queue
        self.bell = None  # the API's doorbell, opened by `run`
        self._interval = interval
        self._watch: dict[str, asyncio.Event] = {}
        self.streams = 0
        self.frames = FrameCache()

    def frame(self, ev: Event, fmt: str) -> bytes | str:
        """Return event `ev` encoded for the wire format `fmt` ("sse" or "ws"), from the cache when another
        client had it encoded already (blocking: the store is read for a tile event; call it in a thread)."""
        key = (ev.job_id, ev.seq, fmt)
        frame = self.frames.get(key)
        if frame is None:
            blob = self.queue.tile_result(ev.job_id, ev.data["index"]) if ev.kind == "tile" else None
            with stagelog.stage(ev.job_id, "stream.encode"):
                frame = sse_event(ev, blob) if fmt == "sse" else ws_event(ev, blob)
            self.frames.put(key, frame)
        return frame

    @property
    def interval(self) -> float:
        """Seconds between polls of the change log when no ring comes."""
        if self._interval is not None:
            return self._interval
        # Without a doorbell that rings, the change log is all there is: poll it often.  With one, the poll is
        # only the fallback for a ring that cannot reach us (workers in another network namespace).
        return 0.25 if self.bell is not None and self.bell.rings else 0.05

    def watch(self, job_id: str) -> asyncio.Event:
        """An asyncio.Event set at the next new event of `job_id` (get it before reading the log)."""
        ev = self._watch.get(job_id)
        if ev is None:
            ev = self._watch[job_id] = asyncio.Event()
        return ev

    async def run(self) -> None:
        if self.bell is None:
            self.bell = self.queue.doorbell("api")
        gid = await asyncio.to_thread(self.queue.last_gid)
        while True:
            try:
                if self._watch:
                    jobs, gid = await asyncio.to_thread(self.queue.changed_jobs, gid)
                    for j in jobs:
                        ev = self._watch.pop(j, None)
                        if ev is not None:
                            ev.set()
                else:
                    gid = await asyncio.to_thread(self.queue.last_gid)
                    # nobody watched, so the log was skipped to its end; but a poll or stream that began watching
                    # while that ran may wait for an event the skip has just passed over (its job done meanwhile),
                    # and would wait for its timeout: wake those, to read their job again (unchanged, they wait on)
                    for ev in self._watch.values():
                        ev.set()
                    self._watch.clear()
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("event follower")
            await asyncio.to_thread(self.bell.wait, self.interval)

    def close(self) -> None:
        if self.bell is not None:
            self.bell.interrupt()
            self.bell.close()


def tile_arrays(blob: bytes) -> tuple[dict[str, Any], list[tuple[str, bytes]]]:
    """(geometry, [(section name, bytes)]) of a stored tile: RGBA8 sRGB, int32 LE samples, uint8 capped and, for a
    tile that carries one (progressive sampling; uniform and adaptive tiles rendered with AOVs), its float32 LE
    per-pixel error estimate."""
    result = tileblob.unpack(blob)
    t = result.tile
    rgb8 = to_srgb8(result.rgb)
    rgba = np.concatenate([rgb8, np.full(rgb8.shape[:2] + (1,), 255, np.uint8)], axis=2)
    # (the heatmap scale, max_samples, is the tile event's own: the job's, service/queue/base.py TileEvent)
    geo = {"index": t.index, "x0": t.x0, "y0": t.y0, "x1": t.x1, "y1": t.y1, "width": t.width,
           "height": t.height}
    sections = [("rgba8", np.ascontiguousarray(rgba).tobytes()), ("samples_i32", result.samples.astype("<i4").tobytes()),
                ("capped_u8", result.capped.astype(np.uint8).tobytes())]
    if result.error is not None:  # after the three older sections, so clients that know only those are unaffected
        sections.append(("error_f32", np.ascontiguousarray(result.error, dtype="<f4").tobytes()))
    return geo, sections


# SSE carries each section as a base64 field of the event's JSON (STREAMS.md): section name -> field name
SSE_FIELDS = {"rgba8": "rgba", "samples_i32": "samples_i32", "capped_u8": "capped_u8", "error_f32": "error_f32"}


def event_header(ev: Event) -> dict[str, Any]:
    data = dict(ev.data)
    data.update({"seq": ev.seq, "kind": ev.kind, "job_id": ev.job_id, "time": ev.created_at})
    return data


def sse_event(ev: Event, blob: bytes | None) -> str:
    data = event_header(ev)
    if ev.kind == "tile" and blob is not None:
        geo, sections = tile_arrays(blob)
        data.update(geo)
        for name, payload in sections:
            data[SSE_FIELDS[name]] = base64.b64encode(payload).decode()
    return f"id: {ev.seq}\nevent: {ev.kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def sse_plain(kind: str, data: dict[str, Any]) -> str:
    return f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def ws_frame(header: dict[str, Any], *payload: bytes) -> bytes:
    """A binary frame: magic, u32 header length, JSON header, then the payload sections back to back."""
    h = json.dumps(header, separators=(",", ":")).encode()
    return b"".join((FRAME_MAGIC, struct.pack("<I", len(h)), h, *payload))


def ws_event(ev: Event, blob: bytes | None) -> bytes:
    header = event_header(ev)
    if ev.kind == "tile" and blob is not None:
        geo, sections = tile_arrays(blob)
        header.update(geo)
        header["sections"] = [[name, len(payload)] for name, payload in sections]
        return ws_frame(header, *(payload for _, payload in sections))
    header["sections"] = []
    return ws_frame(header)


def parse_ws_frame(frame: bytes) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Decode a frame (for clients and tests): (header, {section name: bytes})."""
    if frame[:4] != FRAME_MAGIC:
        raise ValueError("not a Tessera stream frame")
    (n,) = struct.unpack_from("<I", frame, 4)
    header = json.loads(frame[8:8 + n])
    off = 8 + n
    sections = {}
    for name, size in header.get("sections", []):
        sections[name] = frame[off:off + size]
        off += size
    return header, sections
