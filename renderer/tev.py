"""Streaming images to a running tev viewer (https://github.com/Tom94/tev) over its TCP IPC protocol.

tev listens on TCP (127.0.0.1:14158 unless started with ``--hostname``) for packets laid out as::

    uint32 size          the whole packet's length in bytes, these four included (little-endian, like every number)
    uint8  type          4 = create image, 5 = update image (several channels)
    ...                  the type's fields: strings end in a NUL byte, booleans are one byte, integers int32

The update packets carry a rectangle of pixels, one float32 plane per channel (row-major), so tiles can be
sent as they finish.  A create packet for a name tev already shows replaces that image, so a re-render needs
no close packet.  Updates use type 5 (the channels' planes one after another; tev 1.17 and later): the
packed tiles need none of the offsets and strides of type 6.
"""

from __future__ import annotations

import socket
import struct
import sys
import threading
from typing import Callable, Mapping

import numpy as np

__all__ = ["TevClient"]


class TevClient:
    """A connection to a tev viewer that sends images from a background thread.

    The calls that send (`create_image`, `update_image`) only pack the packet and queue it, so a renderer
    calling them from its progress callback is not held up by the network or the viewer.  Updates
    of the same rectangle that are still queued when a newer one arrives are replaced by it: a viewer that
    cannot keep up gets fewer, coalesced updates, and the queue never holds more than one update per
    rectangle.  A viewer that cannot be reached, or goes away, is reported once through `warn`; everything
    sent afterwards is dropped (a display is never a reason for a render to fail).

    Parameters
    ----------
    host, port : str, int
        The viewer's address (see `parse_address`).
    warn : callable, optional
        Called once, with one line naming the address, when the viewer cannot be reached or the connection
        breaks; by default the line goes to stderr.
    timeout : float
        Seconds that connecting, or sending one packet, may take before the viewer counts as gone.

    Attributes
    ----------
    address : str
        ``HOST:PORT``, as the warning names it.
    failed : bool
        Whether the viewer could not be reached or went away (nothing more is sent).
    bytes_sent : int
        Bytes handed to the connection so far.
    """

    DEFAULT_HOST = "127.0.0.1"
    DEFAULT_PORT = 14158
    CREATE_IMAGE = 4
    UPDATE_IMAGE = 5
    # Larger updates are sent as bands of rows: tev reads a packet whole before it shows any of it.
    MAX_PACKET_PIXELS = 1 << 18
    # After sending, the thread waits this long (seconds) and then sends everything queued meanwhile in one
    # go: a renderer's tiles finish in bursts, and waking the thread for each would hand the interpreter lock
    # back and forth with the renderer's thread.  Twenty updates a second still look live.
    SEND_INTERVAL = 0.05

    def __init__(self, host: str, port: int, warn: Callable[[str], None] | None = None, timeout: float = 10.0):
        self.host, self.port = host, int(port)
        self.address = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        self.timeout = timeout
        self._warn = warn or (lambda line: print(line, file=sys.stderr, flush=True))
        self._cond = threading.Condition()
        # Queued packets in sending order: ("create", name) or ("update", name, rectangle, channels) -> packets.
        self._queue: dict[tuple, list[bytes]] = {}
        self._closing = False
        self._idle = False  # the sending thread waits for something to be queued
        self.failed = False
        self.bytes_sent = 0
        self._thread = threading.Thread(target=self._run, name=f"tev {self.address}", daemon=True)
        self._thread.start()

    @classmethod
    def parse_address(cls, text: str | None) -> tuple[str, int]:
        """Return (host, port) of a ``--tev`` value: ``HOST:PORT``, ``[IPv6]:PORT``, ``PORT``, or empty/None
        for tev's default 127.0.0.1:14158.

        Raises ValueError with one line saying what is wrong (not repeating `text`).
        """
        text = (text or "").strip()
        if not text:
            return cls.DEFAULT_HOST, cls.DEFAULT_PORT
        if text.isascii() and text.isdigit():
            host, port = cls.DEFAULT_HOST, text
        else:
            host, sep, port = text.rpartition(":")
            if not sep:
                raise ValueError(f"not an address: give HOST:PORT or PORT (tev listens on "
                                 f"{cls.DEFAULT_HOST}:{cls.DEFAULT_PORT} unless told otherwise)")
            if host.startswith("[") and host.endswith("]"):
                host = host[1:-1]
            elif ":" in host:
                raise ValueError(f"write an IPv6 address in brackets, e.g. [::1]:{cls.DEFAULT_PORT}")
            if not host or any(c.isspace() for c in host):
                raise ValueError("no host before the port (HOST:PORT)")
        if not port:
            raise ValueError("no port after the colon (HOST:PORT)")
        if not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
            raise ValueError(f"the port must be a number from 1 to 65535 (got '{port}')")
        return host, int(port)

    def create_image(self, name: str, width: int, height: int, channels: list[str], grab_focus: bool = True) -> None:
        """Queue a packet that makes (or replaces) an empty image in the viewer.

        Parameters
        ----------
        name : str
            The image's name in the viewer; a later create of the same name replaces it.
        width, height : int
            Its size in pixels.
        channels : list of str
            Its channels, e.g. ``["R", "G", "B", "samples"]`` (tev groups ``a.R``, ``a.G``... into a layer).
        grab_focus : bool
            Whether the viewer switches to the image.
        """
        packet = self._packet(self.CREATE_IMAGE, struct.pack("<?", grab_focus), self._string(name),
                              struct.pack("<iii", width, height, len(channels)), *map(self._string, channels))
        with self._cond:
            # Updates of an older image of this name still queued would land before the new create anyway.
            for key in [k for k in self._queue if k[1] == name]:
                del self._queue[key]
            self._enqueue(("create", name), [packet])

    def update_image(self, name: str, x: int, y: int, planes: Mapping[str, np.ndarray]) -> None:
        """Queue new pixels for a rectangle of an image the viewer has.

        Parameters
        ----------
        name : str
            The image (as given to `create_image`).
        x, y : int
            The rectangle's top-left pixel.
        planes : mapping of str to (h, w) arrays
            The rectangle's pixels by channel name, all of one shape; sent as float32 (copied here, so the
            caller may reuse the arrays).
        """
        names = list(planes)
        if not names or self.failed:
            return
        arrays = [np.asarray(planes[n]) for n in names]
        h, w = arrays[0].shape
        # The pixels are packed here rather than in the sending thread: a copy of a tile costs the caller
        # microseconds, while work in the sending thread would hold the interpreter lock the caller needs.
        head = struct.pack("<?", False) + self._string(name) + struct.pack("<i", len(names))
        head += b"".join(map(self._string, names))
        rows = max(1, self.MAX_PACKET_PIXELS // max(w, 1))
        packets = []
        for r0 in range(0, h, rows):
            r1 = min(h, r0 + rows)
            data = [np.ascontiguousarray(a[r0:r1], dtype="<f4").tobytes() for a in arrays]
            packets.append(self._packet(self.UPDATE_IMAGE, head, struct.pack("<iiii", x, y + r0, w, r1 - r0), *data))
        with self._cond:
            self._enqueue(("update", name, int(x), int(y), w, h, tuple(names)), packets)

    def _enqueue(self, key: tuple, packets: list[bytes]) -> None:
        # Queue `packets` under `key`, replacing what is still queued under it (the caller holds the lock).
        if not self.failed:
            self._queue[key] = packets
            if self._idle:
                self._cond.notify()

    def close(self) -> None:
        """Send what is queued, then close the connection (waits for the sending thread)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join()

    def __enter__(self) -> "TevClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _fail(self, what: str, exc: OSError) -> None:
        # Report once and drop everything from here on.
        with self._cond:
            if self.failed:
                return
            self.failed = True
            self._queue.clear()
        reason = exc.strerror or str(exc) or type(exc).__name__
        self._warn(f"tev at {self.address}: {what} ({reason}); the render goes on without the viewer")

    def _run(self) -> None:
        # The sending thread: connect, then send whatever is queued until closed.
        sock = None
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError as exc:
            self._fail("cannot connect", exc)
        try:
            while True:
                with self._cond:
                    self._idle = True
                    while not self._queue and not self._closing:
                        self._cond.wait()
                    self._idle = False
                    if not self._queue:
                        return
                    batch = list(self._queue.values())
                    self._queue.clear()
                if self.failed or sock is None:
                    continue
                try:
                    for packets in batch:
                        for packet in packets:
                            sock.sendall(packet)
                            self.bytes_sent += len(packet)
                except OSError as exc:  # refused, reset, broken pipe, timed out
                    self._fail("the connection broke", exc)
                with self._cond:
                    self._cond.wait_for(lambda: self._closing, self.SEND_INTERVAL)
        finally:
            if sock is not None:
                sock.close()

    @staticmethod
    def _packet(kind: int, *parts: bytes) -> bytes:
        # One packet: its length (these four bytes included), its type, its fields.
        return b"".join((struct.pack("<IB", 5 + sum(map(len, parts)), kind), *parts))

    @staticmethod
    def _string(text: str) -> bytes:
        return text.encode("utf-8") + b"\0"
