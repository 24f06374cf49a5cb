"""Worker processes: lease a tile, render it with a heartbeat, store the result; and their supervisor.

A worker never dies of a bad scene: every exception while parsing, compiling
or rendering is recorded on the tile (``queue.fail``), which re-queues it or,
after ``max_attempts``, fails the job as a poison tile.  A tile that kills the
worker process outright (segfault, OOM kill, ``os._exit``) is caught by the
supervisor, which releases the dead worker's leases (counting the attempt) and
starts a new worker.

Test hook: ``TESSERA_TEST_CRASH_ON_SCENE_NAME=<name>`` makes a worker call
``os._exit(99)`` when it leases a tile of a job with that name.

Run one worker: ``python -m service.worker --data DIR`` (what ``tessera worker``
and the ``tessera serve`` supervisor start).
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from pathlib import Path

from renderer.scene import Scene, parse_scene
from renderer.stats import ray_count
from renderer.tiles import Tile

from . import results, tileblob
from .queue import Lease, QueueBackend, QueueUnavailable, open_queue
from .rendering import Aborted, RenderFn, asset_ids, batch_of, get_render_fn, make_resolver, render_options
from .settings import Settings

log = logging.getLogger("tessera.worker")
HOST = socket.gethostname()


def worker_id_for(pid: int, nonce: str) -> str:
    return f"{HOST}:{pid}:{nonce}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Worker:
    """The lease/render/complete loop; `render_fn` is the renderer (see service.rendering)."""

    def __init__(self, settings: Settings, queue: QueueBackend | None = None, render_fn: RenderFn | None = None,
                 worker_id: str | None = None):
        self.settings = settings
        self.queue = queue if queue is not None else open_queue(settings)
        self.render_fn = render_fn if render_fn is not None else get_render_fn(settings.renderer)
        self.worker_id = worker_id or worker_id_for(os.getpid(), uuid.uuid4().hex[:8])
        self.assets = self.queue.asset_store(settings.assets_dir)
        self.resolver = make_resolver(settings, self.assets)
        self.stop = threading.Event()
        self.tiles_rendered = 0
        self._scenes: OrderedDict[str, Scene] = OrderedDict()
        self._options: dict[str, dict] = {}  # job id -> render options (service.rendering.render_options)
        self._current: Lease | None = None
        self._held: list[Lease] = []  # leases of the batch being rendered
        self._render_batch = batch_of(self.render_fn)
        self._lost = threading.Event()
        self._hb_wake = threading.Event()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)

    # -------------------------------------------------------------- heartbeat
    def _heartbeat_loop(self) -> None:
        while not self.stop.is_set():
            self._hb_wake.wait(self.settings.heartbeat_seconds)
            self._hb_wake.clear()
            held = list(self._held)
            if self._current is not None and self._current not in held:
                held.append(self._current)
            for lease in held:
                try:
                    if not self.queue.heartbeat(lease.lease_id, self.settings.lease_seconds):
                        if lease is self._current or lease in self._held:
                            self._lost.set()
                except QueueUnavailable as exc:  # busy or full: try again next beat, the lease has slack
                    log.warning("heartbeat failed: %s", exc)
                except Exception:
                    log.exception("heartbeat failed")

    def should_abort(self) -> bool:
        return self.stop.is_set() or self._lost.is_set()

    # -------------------------------------------------------------- loop
    def run(self) -> None:
        self._hb_thread.start()
        idle = self.settings.poll_seconds
        log.info("worker %s started", self.worker_id)
        outage: str | None = None
        while not self.stop.is_set():
            try:
                lease = self.queue.lease(self.worker_id, self.settings.lease_seconds)
                if outage is not None:
                    log.warning("the job store is usable again; leasing tiles")
                    outage = None
            except QueueUnavailable as exc:
                # disk full, broker down: say so once, then wait (up to 5 s between tries) without spinning
                if str(exc) != outage:
                    log.error("cannot lease tiles: %s", exc)
                    outage = str(exc)
                self.stop.wait(min(max(idle, 0.5) * 2, 5.0))
                idle = min(max(idle, 0.5) * 2, 5.0)
                continue
            except Exception:
                log.exception("lease failed")
                lease = None
            if lease is None:
                self.stop.wait(idle)
                idle = min(idle * 1.5, self.settings.poll_seconds * 10)
                continue
            idle = self.settings.poll_seconds
            batch = self._fill_batch(lease)
            if len(batch) == 1:
                self.process(lease)
            else:
                self.process_batch(batch)
        log.info("worker %s stopped after %d tiles", self.worker_id, self.tiles_rendered)

    def _fill_batch(self, first: Lease) -> list[Lease]:
        """Return `first` plus up to batch_tiles - 1 more tiles of its job leased now (a wavefront's worth).

        A tile of another job is given back at once (uncounted): a worker never holds tiles of two jobs, so a
        scene that kills its worker costs attempts only to its own job's tiles.
        """
        batch = [first]
        self._held = [first]
        while len(batch) < self.settings.batch_tiles:
            try:
                more = self.queue.lease(self.worker_id, self.settings.lease_seconds)
            except Exception:
                break
            if more is None:
                break
            if more.job_id != first.job_id:
                self._safe(self.queue.release, more.lease_id)
                break
            batch.append(more)
            self._held = list(batch)
        return batch

    def process_batch(self, leases: list[Lease]) -> None:
        """Render several leased tiles of one job as one wavefront; never raises.

        The image is bit-identical to rendering them one by one.  If the batch fails, each tile is rendered on
        its own, so an error is recorded on the tile that causes it and no other.
        """
        self._lost.clear()
        self._held = list(leases)
        try:
            crash = self.settings.test_crash_on_scene_name
            if crash and leases[0].job_name == crash:
                os._exit(99)
            scene = self._scene(leases[0])
            tiles = [Tile(x.index, x.x0, x.y0, x.x1, x.y1) for x in leases]
            self._test_delay()
            t0 = time.perf_counter()
            rendered = self._render_batch(scene, tiles, self.should_abort, self.resolver,
                                          **self._options.get(leases[0].job_id, {}))
            seconds = (time.perf_counter() - t0) / len(leases)
            if self.should_abort():
                raise Aborted()
        except Aborted:
            self._held = []
            if self.stop.is_set() and not self._lost.is_set():
                for x in leases:
                    self._safe(self.queue.release, x.lease_id)
            return
        except Exception as exc:  # find the tile that fails: one at a time
            log.info("batch of %d tiles failed (%s); rendering them one by one", len(leases), exc)
            for x in leases:
                self._held = [y for y in leases if y is not x]
                self.process(x)
            self._held = []
            return
        for x, (result, max_samples) in zip(leases, rendered):
            self._complete(x, result, max_samples, seconds)
            self._held = [y for y in self._held if y is not x]
        self._held = []

    def _store(self, lease: Lease, result, max_samples: int, seconds: float) -> None:
        # store one tile's result and, when it was the job's last, the final images (raises on store failure)
        blob = tileblob.pack(result, max_samples)
        done = self.queue.complete(lease.lease_id, blob, rays=ray_count(result.stats),
                                   samples=int(result.samples.sum()), data={"max_samples": int(max_samples),
                                                                    "render_seconds": round(seconds, 4)})
        if done.accepted:
            self.tiles_rendered += 1
        if done.job_done and not self.queue.shared:  # shared broker: the API writes the final images
            job = self.queue.get_job(lease.job_id)
            if job is not None and job.status == "done":
                results.ensure_final(self.queue, job, self.settings.results_dir)

    def _complete(self, lease: Lease, result, max_samples: int, seconds: float) -> None:
        # store one tile of a batch (a store failure gives the tile back uncounted)
        try:
            self._store(lease, result, max_samples, seconds)
        except QueueUnavailable as exc:
            log.error("tile %s/%d could not be stored: %s", lease.job_id, lease.index, exc)
            self._safe(self.queue.release, lease.lease_id)
        except Exception as exc:
            log.warning("tile %s/%d could not be stored: %s", lease.job_id, lease.index, exc)
            self._safe(self.queue.fail, lease.lease_id, f"{type(exc).__name__}: {exc}"[:2000])

    def _test_delay(self) -> None:
        # TEST ONLY: hold the leased work for settings.test_tile_delay seconds (abortable)
        delay_end = time.monotonic() + self.settings.test_tile_delay
        while time.monotonic() < delay_end:
            if self.should_abort():
                raise Aborted()
            time.sleep(0.01)

    def _scene(self, lease: Lease) -> Scene:
        scene = self._scenes.get(lease.job_id)
        if scene is None:
            scene = parse_scene(lease.scene_json)
            self.assets.fetch(asset_ids(scene))  # from the broker, when the API is on another machine
            job = self.queue.get_job(lease.job_id)
            self._options[lease.job_id] = render_options(job.meta if job else None)
            self._scenes[lease.job_id] = scene
            while len(self._scenes) > 32:
                self._options.pop(self._scenes.popitem(last=False)[0], None)
        return scene

    def process(self, lease: Lease) -> None:
        """Render one leased tile; never raises (except for a deliberate test crash)."""
        self._lost.clear()
        self._current = lease
        try:
            crash = self.settings.test_crash_on_scene_name
            if crash and lease.job_name == crash:
                os._exit(99)
            scene = self._scene(lease)
            tile = Tile(lease.index, lease.x0, lease.y0, lease.x1, lease.y1)
            self._test_delay()
            t0 = time.perf_counter()
            result, max_samples = self.render_fn(scene, tile, self.should_abort, self.resolver,
                                                 **self._options.get(lease.job_id, {}))
            seconds = time.perf_counter() - t0
            if self.should_abort():
                raise Aborted()
            self._store(lease, result, max_samples, seconds)
            self._current = None
        except Aborted:
            self._current = None
            if self.stop.is_set() and not self._lost.is_set():
                self._safe(self.queue.release, lease.lease_id)
        except QueueUnavailable as exc:  # the store failed, not the tile: give it back uncounted if we can
            self._current = None
            log.error("tile %s/%d could not be stored: %s", lease.job_id, lease.index, exc)
            self._safe(self.queue.release, lease.lease_id)
        except Exception as exc:
            self._current = None
            log.warning("tile %s/%d failed: %s", lease.job_id, lease.index, exc)
            msg = f"{type(exc).__name__}: {exc}"
            if not isinstance(exc, ValueError):
                msg += " | " + traceback.format_exc(limit=3).strip().splitlines()[-2].strip()
            self._safe(self.queue.fail, lease.lease_id, msg[:2000])
        finally:
            self._current = None

    @staticmethod
    def _safe(fn, *args) -> None:
        try:
            fn(*args)
        except QueueUnavailable as exc:
            log.warning("queue call failed: %s", exc)
        except Exception:
            log.exception("queue call failed")


# ------------------------------------------------------------------ supervisor


class Supervisor:
    """Keeps N worker processes alive; releases the leases of any that die; stops them on shutdown."""

    def __init__(self, settings: Settings, n: int, queue: QueueBackend | None = None):
        self.settings = settings
        self.n = n
        self.queue = queue if queue is not None else open_queue(settings)
        self.procs: list[subprocess.Popen | None] = [None] * n
        self.ids: list[str | None] = [None] * n
        self.started: list[float] = [0.0] * n
        self.failures: list[int] = [0] * n
        self.next_start: list[float] = [0.0] * n
        self.restarts = 0
        self.exits: list[tuple[float, int | None]] = []  # (monotonic time, exit code) of recent worker exits
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._monitor, name="supervisor", daemon=True)

    def alive(self) -> int:
        return sum(1 for p in self.procs if p is not None and p.poll() is None)

    def crash_loop(self, threshold: int = 3, settle: float = 10.0) -> str | None:
        """Return why the workers look broken, or None: some slot's worker died `threshold` times in a row,
        each soon after it started, and no worker has run in it for `settle` seconds since (a poison tile
        that killed workers and failed its job recovers; a worker that cannot start does not)."""
        t = time.monotonic()
        for slot in range(self.n):
            proc = self.procs[slot]
            settled = proc is not None and proc.poll() is None and t - self.started[slot] > settle
            if self.failures[slot] >= threshold and not settled:
                rc = self.exits[-1][1] if self.exits else None
                return (f"worker processes keep exiting right after they start ({self.failures[slot]} times in a "
                        f"row, last exit code {rc}); they are being restarted, see the server log for why they die")
        return None

    def pids(self) -> list[int]:
        return [p.pid for p in self.procs if p is not None and p.poll() is None]

    def _spawn(self, slot: int) -> None:
        nonce = uuid.uuid4().hex[:8]
        env = dict(os.environ)
        env["TESSERA_DATA_DIR"] = str(self.settings.data_dir)
        env["TESSERA_QUEUE_BACKEND"] = self.settings.queue_backend
        if self.settings.broker:
            env["TESSERA_BROKER"] = self.settings.broker
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        proc = subprocess.Popen(
            [sys.executable, "-m", "service.worker", "--nonce", nonce, "--supervised", str(os.getpid())],
            env=env, cwd=root,
        )
        self.procs[slot] = proc
        self.ids[slot] = worker_id_for(proc.pid, nonce)
        self.started[slot] = time.monotonic()

    def start(self) -> None:
        for slot in range(self.n):
            self._spawn(slot)
        self._thread.start()

    def reclaim_dead_local(self) -> int:
        """Release the leases of workers on this host whose process is gone (e.g. after a server kill)."""
        n = 0
        mine = {i for i in self.ids if i}
        for owner in self.queue.lease_owners():
            parts = owner.split(":")
            if len(parts) == 3 and parts[0] == HOST and owner not in mine and parts[1].isdigit():
                if not _pid_alive(int(parts[1])):
                    n += self.queue.release_worker(owner, "worker process vanished")
        return n

    def _monitor(self) -> None:
        last_reclaim = 0.0
        while not self._stop.wait(0.1):
            try:
                for slot, proc in enumerate(self.procs):
                    if proc is None:
                        if time.monotonic() >= self.next_start[slot]:
                            self._spawn(slot)
                            self.restarts += 1
                        continue
                    rc = proc.poll()
                    if rc is None:
                        continue
                    wid = self.ids[slot]
                    log.warning("worker %s exited with code %s; restarting", wid, rc)
                    self.exits = self.exits[-50:] + [(time.monotonic(), rc)]
                    self.queue.release_worker(wid, f"worker process exited with code {rc}")
                    ran = time.monotonic() - self.started[slot]
                    self.failures[slot] = 0 if ran > 30 else self.failures[slot] + 1
                    self.next_start[slot] = time.monotonic() + min(0.1 * 2 ** self.failures[slot], 5.0)
                    self.procs[slot] = None
                if time.monotonic() - last_reclaim > 1.0:
                    last_reclaim = time.monotonic()
                    self.reclaim_dead_local()
            except Exception:
                log.exception("supervisor loop")

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every worker (they abandon and release their tile), wait, then SIGKILL stragglers."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        for p in self.procs:
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for slot, p in enumerate(self.procs):
            if p is None:
                continue
            try:
                p.wait(max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            try:
                self.queue.release_worker(self.ids[slot], "worker stopped")
            except QueueUnavailable as exc:
                log.warning("release on stop: %s", exc)
            except Exception:
                log.exception("release on stop")


# ------------------------------------------------------------------ entry point


def _die_with_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os.kill(os.getpid(), signal.SIGTERM)
                return

    threading.Thread(target=watch, daemon=True).start()


def run_worker(settings: Settings, nonce: str | None = None, parent: int | None = None) -> int:
    if parent:
        _die_with_parent(parent)
    worker = Worker(settings, worker_id=worker_id_for(os.getpid(), nonce or uuid.uuid4().hex[:8]))

    def on_signal(signum, frame):
        worker.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    worker.run()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.worker")
    parser.add_argument("--data", default=None, help="data directory (default: $TESSERA_DATA_DIR)")
    parser.add_argument("--nonce", default=None)
    parser.add_argument("--supervised", type=int, default=None, help="pid of the supervising process")
    args = parser.parse_args(argv)
    kw = {"data_dir": Path(args.data)} if args.data else {}
    settings = Settings(**kw)
    settings.configure_logging()
    return run_worker(settings, args.nonce, args.supervised)


if __name__ == "__main__":
    sys.exit(main())
