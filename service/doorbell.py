"""Doorbells: how the API and the workers of one queue wake each other at once instead of at their next poll.

Three audiences wait for news.  Idle *workers* wait for work: the API rings them when it stores a job (or a
worker gives tiles back).  The *api* waits for changes to stream: a worker rings it when it has stored tiles.
The *leases* audience is every worker's heartbeat thread: the API rings it when it takes leases away (a job
cancelled), and each worker heartbeats at once, learns which of its leases are gone and stops their render at
the next wavefront instead of at its next heartbeat.  The *idle* audience is every worker again: a worker that
finds nothing to lease rings it, and a worker in the middle of a long refinement pass gives part of its tiles
away for the idle one to go on with (service/worker.py, renderer.progressive.HandOff).
A process that waits calls ``wait(timeout)``, which returns as soon as its audience is rung, or after
`timeout` (every waiter still polls the queue then: a ring is a hint that saves the wait, never the only way
news arrives, so a lost ring costs at most one poll interval).

Each queue backend picks its doorbell (``QueueBackend.doorbell``):

* :class:`LocalDoorbell` (SQLite): every waiter binds an abstract Unix datagram socket (Linux; no file, no
  path-length limit) and leaves an empty marker file named after it in ``<store>.doorbells/``; a ring lists
  the markers of its audience on this host and sends each socket one byte.  A marker whose socket is gone
  (its process died) is removed by the next ring.  Processes that do not share the host's network namespace
  (separate containers) simply do not hear each other and fall back to polling.
* :class:`RedisDoorbell` (Redis): a pub/sub channel per audience, for workers on other machines.
* :class:`ThreadDoorbell` (the in-memory queue): events between threads of one process.
* :class:`Doorbell` itself never rings: waiting is a plain interruptible sleep.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import os
import select
import socket
import threading
from pathlib import Path

log = logging.getLogger("tessera.doorbell")

AUDIENCES = ("workers", "api", "leases", "idle")


class Doorbell:
    """A doorbell that never rings: ``wait`` sleeps for its timeout unless ``interrupt`` is called."""

    #: whether rings reach other waiters (False: waiters must poll at their own pace)
    rings = False

    def __init__(self, role: str | None = None):
        if role is not None and role not in AUDIENCES:
            raise ValueError(f"unknown doorbell role {role!r} ({', '.join(AUDIENCES)})")
        self.role = role
        self._woken = threading.Event()

    def ring(self, audience: str) -> None:
        """Wake every process waiting as `audience` ("workers", "api", "leases" or "idle")."""

    def wait(self, timeout: float) -> bool:
        """Block until this waiter is rung (or interrupted) or `timeout` seconds pass; return whether it was."""
        rung = self._woken.wait(timeout)
        self._woken.clear()
        return rung

    def interrupt(self) -> None:
        """End the current or next ``wait`` at once (e.g. from a signal handler: it only sets a flag)."""
        self._woken.set()

    def close(self) -> None:
        """Stop listening (rings to this waiter are dropped from now on)."""


class ThreadDoorbell(Doorbell):
    """Waiters in threads of one process, rung by any of them (the in-memory queue's doorbell)."""

    rings = True

    def __init__(self, hall: dict[str, set], lock: threading.Lock, role: str | None = None):
        super().__init__(role)
        self._hall, self._lock = hall, lock
        if role is not None:
            with lock:
                hall.setdefault(role, set()).add(self)

    def ring(self, audience: str) -> None:
        with self._lock:
            waiters = list(self._hall.get(audience, ()))
        for w in waiters:
            w._woken.set()

    def close(self) -> None:
        with self._lock:
            self._hall.get(self.role, set()).discard(self)


_serial = itertools.count()


class LocalDoorbell(Doorbell):
    """Waiters in processes of one host sharing a store file (see the module docstring)."""

    rings = True

    def __init__(self, store: str | os.PathLike, role: str | None = None):
        super().__init__(role)
        store = Path(store).resolve()
        self.hall = store.with_name(store.name + ".doorbells")
        self._key = hashlib.sha256(str(store).encode()).hexdigest()[:16]
        self._host = socket.gethostname().replace("-", "_").replace("/", "_")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self._marker: Path | None = None
        self._name = b""
        if role is not None:
            me = f"{role}-{self._host}-{os.getpid()}-{next(_serial)}"
            self._name = self._address(me)
            self._sock.bind(self._name)
            self.hall.mkdir(parents=True, exist_ok=True)
            self._marker = self.hall / me
            self._marker.touch()

    def _address(self, marker: str) -> bytes:
        # the abstract socket name of a waiter: a leading NUL, no file behind it
        return b"\0tessera-" + self._key.encode() + b"-" + marker.encode()

    def ring(self, audience: str) -> None:
        prefix = f"{audience}-{self._host}-"
        try:
            names = [n for n in os.listdir(self.hall) if n.startswith(prefix)]
        except OSError:
            return
        for name in names:
            try:
                self._sock.sendto(b"!", self._address(name))
            except BlockingIOError:  # its buffer is full of rings it has not read: it is awake already
                pass
            except (ConnectionRefusedError, FileNotFoundError):  # nobody listens: a process that died
                try:
                    (self.hall / name).unlink()
                except OSError:
                    pass
            except OSError as exc:
                log.debug("ring %s: %s", name, exc)

    def wait(self, timeout: float) -> bool:
        if self._woken.is_set():
            self._woken.clear()
            return True
        if self.role is None:
            return super().wait(timeout)
        try:
            readable, _, _ = select.select([self._sock], [], [], max(timeout, 0.0))
        except (OSError, ValueError):  # closed meanwhile
            return False
        rung = bool(readable) or self._woken.is_set()
        self._woken.clear()
        while readable:
            try:
                self._sock.recv(64)
            except (BlockingIOError, OSError):
                break
        return rung

    def interrupt(self) -> None:
        self._woken.set()
        if self._name:
            try:  # wake a select() in progress: a byte to ourselves (safe in a signal handler)
                self._sock.sendto(b"!", self._name)
            except OSError:
                pass

    def close(self) -> None:
        if self._marker is not None:
            try:
                self._marker.unlink()
            except OSError:
                pass
            self._marker = None
        self._sock.close()


class RedisDoorbell(Doorbell):
    """Waiters on any machine sharing a Redis broker: one pub/sub channel per audience."""

    rings = True

    def __init__(self, client, prefix: str, role: str | None = None):
        super().__init__(role)
        self._r = client
        self._prefix = prefix
        self._pubsub = None
        if role is not None:
            self._pubsub = client.pubsub(ignore_subscribe_messages=True)
            self._pubsub.subscribe(self._channel(role))

    def _channel(self, audience: str) -> str:
        return f"{self._prefix}bell:{audience}"

    def ring(self, audience: str) -> None:
        try:
            self._r.publish(self._channel(audience), b"!")
        except Exception as exc:  # the broker is down: the waiters poll
            log.debug("ring %s: %s", audience, exc)

    def wait(self, timeout: float) -> bool:
        if self._pubsub is None:
            return super().wait(timeout)
        if self._woken.is_set():
            self._woken.clear()
            return True
        # get_message blocks up to its timeout: wait in short steps so that `interrupt` is heard soon
        left, step, rung = max(timeout, 0.0), 0.1, False
        while True:
            try:
                msg = self._pubsub.get_message(timeout=min(step, left))
            except Exception:  # the broker is down: sleep instead of spinning
                return super().wait(left)
            rung = msg is not None
            left -= step
            if rung or self._woken.is_set() or left <= 0:
                break
        while rung:  # drain the rings queued meanwhile
            try:
                if self._pubsub.get_message(timeout=0) is None:
                    break
            except Exception:
                break
        rung = rung or self._woken.is_set()
        self._woken.clear()
        return rung

    def close(self) -> None:
        if self._pubsub is not None:
            try:
                self._pubsub.close()
            except Exception:
                pass
            self._pubsub = None
