"""Worker processes: lease a batch of tiles, render it with heartbeats, store the results; and their supervisor.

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
import math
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

from renderer import compilecache
from renderer.scene import Scene, parse_scene
from renderer.stats import first_pass_samples, ray_count
from renderer.tiles import Tile

from . import results, stagelog, tileblob
from .queue import Lease, QueueBackend, QueueUnavailable, TileDone, open_queue
from .queue.base import now
from .rendering import (Aborted, RenderFn, asset_ids, batch_of, get_render_fn, job_options, make_resolver, passes_of,
                        real_render, render_options)
from .settings import Settings

log = logging.getLogger("tessera.worker")
HOST = socket.gethostname()


class _StopEvent(threading.Event):
    """The worker's stop flag: setting it also ends the worker's wait for work at once (`on_set`)."""

    def __init__(self, on_set):
        super().__init__()
        self._on_set = on_set

    def set(self) -> None:
        super().set()
        self._on_set()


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


# The exit code of a worker that ends itself because its resident memory grew past settings.worker_max_rss: its
# supervisor starts a fresh one at once and does not count it as a failure.
RECYCLE_EXIT = 75


def resident_bytes() -> int:
    """This process's resident memory now (0 where /proc is not available)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _trim_heap() -> None:
    # give the C heap's free pages back to the system (glibc): a job's large arrays, once freed, otherwise stay
    # resident in the heap for the next job to reuse; and drop the pages of the compiled pieces mapped from disk
    # (a texture's pyramid), which the next job that reads them maps again from the page cache
    compilecache.release_pages()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


# Seconds a worker waits idle before it trims its heap (_trim_heap): longer than the gap between two passes of a
# job, which would otherwise fault the freed pages and the texture pyramids' pages in again for every pass.
TRIM_AFTER_SECONDS = 0.25

# Seconds a worker waits idle before it drops its large compiled scenes (renderer.compile.release_large): longer
# than the gap between two passes of a job, which would compile its scene again.
IDLE_RELEASE_SECONDS = 2.0

# A batch holds at most this fraction of its job's tiles, so that every job is shared by at least two workers
# (a small job finishes in half the time when two workers are idle) and reaches the browser in steps.
SHARE_OF_JOB = 2
# A worker's first batch of a large job (more first-pass work than one batch) is this fraction of a batch:
# its first tiles reach the browser in a fraction of a batch's time, before the job's full-size batches.
FIRST_BATCH_FRACTION = 16
# A refinement pass's batch gathers this many times the samples of a first-pass one.  Its rounds run over the whole
# batch, each with the integrator's fixed cost per wavefront whatever it traces, and a late round traces a few
# pixels: in small batches most of a refinement pass's time is that fixed cost, paid once per batch and round.  A
# job with a time limit keeps first-pass-sized batches: the pass in flight when its time is up still runs its first
# round over its whole batch, and on an expensive scene a batch four times the size would overrun the limit by
# seconds.
REFINE_BATCH_FACTOR = 4


class Worker:
    """The lease/render/complete loop; `render_fn` is the renderer (see service.rendering).

    A worker leases a *batch*: tiles of one job until their first-pass samples reach
    ``settings.batch_samples`` (its first batch of a large job: 1/FIRST_BATCH_FRACTION of it, so the browser
    sees tiles sooner), at most ``settings.batch_tiles`` of them and at most 1/SHARE_OF_JOB of the job's
    tiles, and traces them as one wavefront (the image is the same as tile by tile).  Every lease of the
    batch is heartbeated while it renders; the batch's tiles are stored in one queue call when it is done.  A lease lost meanwhile (its job cancelled, or expired and
    taken by another worker) only drops that tile's result; the render stops when every lease of the
    batch is lost, or on a stop (SIGTERM), which gives the batch's tiles back uncounted.  A worker that finds
    nothing to lease rings the others (the ``idle`` doorbell), and one tracing a pass of a progressive job's
    tiles then stores about half of the work it has left for it to lease (work stealing: `_hand_off`).
    """

    def __init__(self, settings: Settings, queue: QueueBackend | None = None, render_fn: RenderFn | None = None,
                 worker_id: str | None = None):
        self.settings = settings
        self.queue = queue if queue is not None else open_queue(settings)
        self.render_fn = render_fn if render_fn is not None else get_render_fn(settings.renderer)
        self.worker_id = worker_id or worker_id_for(os.getpid(), uuid.uuid4().hex[:8])
        self.assets = self.queue.asset_store(settings.assets_dir)
        self.resolver = make_resolver(settings, self.assets)
        self.bell = self.queue.doorbell("workers")  # rung by the API when there is new work (service/doorbell.py)
        self.lease_bell = self.queue.doorbell("leases")  # rung by the API when it takes leases away (a cancel)
        # rung by a worker that found nothing to lease: a top-up or refinement pass in flight gives part of its tiles
        # away for it (renderer.progressive.HandOff), so a job's last long pass is not one worker's while another waits
        self.idle_bell = self.queue.doorbell("idle")
        self.stop = _StopEvent(self._interrupt)
        self.tiles_rendered = 0
        self.batches_rendered = 0
        self.recycle = False  # set when the worker ended itself past settings.worker_max_rss (run_worker's exit code)
        self._scenes: OrderedDict[str, Scene] = OrderedDict()
        self._options: dict[str, dict] = {}  # job id -> render options (service.rendering.render_options)
        self._denoised: set[str] = set()  # the jobs among them that are denoised
        self._passes: set[str] = set()  # ... and those rendered by passes (progressive jobs)
        self._revisions: dict[str, int] = {}  # job id -> the scene revision held in _scenes
        self._job_tiles: dict[str, int] = {}  # job id -> its tile count (for the jobs in _scenes)
        # job id -> when its time limit runs out (queue clock, now()), for the jobs in _scenes that have one: a pass in
        # flight then ends after its round instead of folding more rounds in (renderer.progressive.tile_pass)
        self._deadlines: dict[str, float] = {}
        self._started: set[str] = set()  # the jobs in _scenes this worker has leased a batch of
        # job id -> {pass: [tiles, camera samples]}: what the tiles this worker gave pass - 1 of a progressive job
        # take in pass `pass` (each state says what its next pass traces: renderer.progressive.next_samples)
        self._pass_work: dict[str, dict[int, list[int]]] = {}
        self._held: dict[str, Lease] = {}  # lease id -> lease: every tile this worker holds (heartbeated)
        self._lost: set[str] = set()  # lease ids the queue no longer lets this worker hold
        self._handed: set[str] = set()  # lease ids of the batch in flight whose tiles were given away (stored)
        self._render_batch = batch_of(self.render_fn)
        self._render_passes = passes_of(self.render_fn)
        self._hb_outage: str | None = None  # why the last heartbeat failed (None: it went through)
        self._releasing: dict[str, Lease] = {}  # leases to give back once the store takes calls again
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        if settings.stage_log and not stagelog.enabled():
            stagelog.configure(settings.stage_log)
        # compiled pieces (texture pyramids, volume bounds) shared with this host's other workers and kept for
        # the next job that uses them
        compilecache.configure(settings.compiled_dir)

    # -------------------------------------------------------------- heartbeat
    def _heartbeat_loop(self) -> None:
        while not self.stop.is_set():
            # after a failed beat, try again soon: the first call that reaches the store again ends the outage
            # for this worker's leases (queue/base.py, "Outages"), and a lease has only part of itself left then
            wait = self.settings.heartbeat_seconds if self._hb_outage is None else min(self.settings.heartbeat_seconds, 0.5)
            # a ring: the API took leases away (a cancel), so beat now; a lost lease stops its render at the next
            # wavefront (should_abort), and the worker leases its next batch within about a wavefront's time
            self.lease_bell.wait(wait)
            if not self.stop.is_set():
                self.heartbeat_once()

    def heartbeat_once(self) -> None:
        """Extend every held lease (one queue call for the batch); mark the ones the queue refuses as lost."""
        releasing = list(self._releasing)
        ids = [i for i in list(self._held) if i not in self._lost and i not in self._releasing] + releasing
        if not ids:
            return
        try:
            alive = self.queue.heartbeat_many(ids, self.settings.lease_seconds)
        except QueueUnavailable as exc:  # busy, full or unreachable: try again soon, the lease has slack
            if self._hb_outage is None:  # said once per outage, not at every retry
                log.warning("heartbeat failed: %s (retrying)", exc)
            self._hb_outage = str(exc)
            return
        except Exception:
            log.exception("heartbeat failed")
            return
        if self._hb_outage is not None:
            log.warning("heartbeats go through again")
            self._hb_outage = None
        for lease_id, ok in zip(ids, alive):
            if lease_id in self._releasing:
                if not ok:
                    self._releasing.pop(lease_id, None)
            elif not ok and lease_id in self._held:
                self._lost.add(lease_id)
        self._release_pending()

    def _release_pending(self) -> None:
        # give back the leases a store outage kept this worker from releasing (held, i.e. heartbeated, until then:
        # left to expire, each would cost its tile an attempt)
        given = 0
        for lease_id in list(self._releasing):
            try:
                self.queue.release(lease_id)
            except QueueUnavailable:
                break
            except Exception:
                log.exception("release failed")
            self._releasing.pop(lease_id, None)
            given += 1
        if given:
            self.bell.ring("workers")

    def _interrupt(self) -> None:
        # a stop: end both waits at once (the loop's wait for work, the heartbeat thread's for its next beat)
        self.bell.interrupt()
        self.lease_bell.interrupt()

    def _aborter(self, leases: list[Lease]):
        # return should_abort for a render of `leases`: on a stop, or once every one of them is lost
        ids = [x.lease_id for x in leases]
        return lambda: self.stop.is_set() or all(i in self._lost or i in self._handed for i in ids)

    # -------------------------------------------------------------- loop
    def preload(self) -> None:
        """Import the renderer's modules now (a few tenths of a second), not in the first job's critical path."""
        if self.render_fn is real_render:
            import renderer.compile  # noqa: F401
            import renderer.progressive  # noqa: F401
            import renderer.render  # noqa: F401

    def run(self) -> None:
        self.preload()
        self._hb_thread.start()
        idle = self.settings.poll_seconds
        log.info("worker %s started", self.worker_id)
        outage: str | None = None
        busy = False
        quiet_since: float | None = None  # when the worker last went idle, until its large compiled scenes are dropped
        trimmed = True  # whether the heap was trimmed since the worker last worked
        rung = False  # whether the last wait for work ended with a ring
        while not self.stop.is_set():
            t_lease = time.monotonic()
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
                if busy or rung:  # idle now, or woken for work another worker took: busy peers may share theirs
                    self.bell.ring("idle")
                if busy:
                    busy, trimmed = False, False
                    quiet_since = time.monotonic()
                elif not trimmed and time.monotonic() - quiet_since >= TRIM_AFTER_SECONDS:
                    # the work is done for now (not a gap between two passes of a job): what it freed goes back
                    _trim_heap()
                    trimmed = True
                elif quiet_since is not None and time.monotonic() - quiet_since >= IDLE_RELEASE_SECONDS:
                    # idle for a while (not between two passes of a job): large compiled scenes go too
                    from renderer.compile import release_large

                    if release_large():
                        _trim_heap()
                    quiet_since = None
                rung = self.bell.wait(idle)
                if not rung:  # nothing rang: poll less often (expired leases, another API)
                    idle = min(idle * 1.5, self.settings.poll_seconds * 10)
                continue
            idle = self.settings.poll_seconds
            busy, rung = True, False
            batch = self._fill_batch(lease)
            stagelog.record(lease.job_id, "lease", t_lease, time.monotonic(), len(batch))
            self.process_batch(batch)
            if not self._releasing and self.over_budget():  # (leases still to give back keep it until they are)
                self.recycle = True
                break
        self.bell.close()
        self.lease_bell.close()
        self.idle_bell.close()
        log.info("worker %s stopped after %d tiles", self.worker_id, self.tiles_rendered)

    def over_budget(self) -> bool:
        """Whether this worker should end itself now (it holds no lease between batches) to be started afresh: its
        resident memory, after the free heap is trimmed, is past settings.worker_max_rss (0: no budget)."""
        budget = self.settings.worker_max_rss
        if not budget or resident_bytes() <= budget:
            return False
        _trim_heap()
        rss = resident_bytes()
        if rss <= budget:
            return False
        log.warning("worker %s is recycled: its resident memory (%d MiB) is past worker_max_rss (%d MiB)",
                    self.worker_id, rss >> 20, budget >> 20)
        return True

    def step(self) -> int:
        """Lease one batch and render it (no heartbeat thread: for tests and tools); return its tile count (0:
        nothing to lease)."""
        lease = self.queue.lease(self.worker_id, self.settings.lease_seconds)
        if lease is None:
            return 0
        batch = self._fill_batch(lease)
        self.process_batch(batch)
        return len(batch)

    def batch_target(self, lease: Lease, job_work: int) -> int:
        """Return the first-pass samples to gather into a batch that starts with `lease`, of a job whose first
        pass takes `job_work` samples in all.

        ``settings.batch_samples``; for this worker's first batch of a job with more work than that, a
        1/FIRST_BATCH_FRACTION of it (the job's first tiles then reach the browser sooner)."""
        full = self.settings.batch_samples
        if lease.job_id in self._started or job_work <= full:
            return full
        return max(1, full // FIRST_BATCH_FRACTION)

    def _fill_batch(self, first: Lease) -> list[Lease]:
        """Return `first` plus more tiles of its job, leased now, until the batch's first-pass samples reach
        batch_target (at most batch_tiles tiles and 1/SHARE_OF_JOB of the job's; every lease is held, i.e.
        heartbeated, from here on).

        A tile of another job is given back at once (uncounted): a worker never holds tiles of two jobs, so a
        scene that kills its worker costs attempts only to its own job's tiles.
        """
        self._lost = set()
        self._handed = set()
        self._held = {first.lease_id: first}
        self.idle_bell.wait(0)  # forget the idle rings heard before this batch: only a peer idle during it counts
        batch = [first]
        if self.settings.batch_tiles <= 1:
            return batch
        try:
            scene = self._scene(first)
        except Exception:  # a bad scene: process_batch records the error on this tile
            return batch
        # the samples a pixel takes in the pass leased: a job by passes takes one in pass 0 (the rest of the first
        # pass is pass 1's), and a refinement pass by what its tiles' previous pass said it takes (below)
        per_pixel = 1 if first.job_id in self._passes else first_pass_samples(scene.sampling)
        target = self.batch_target(first, scene.image.width * scene.image.height * per_pixel)
        self._started.add(first.job_id)
        per_tile = (first.x1 - first.x0) * (first.y1 - first.y0) * per_pixel  # the job's tiles: one size (or less)
        if first.pass_no > 0:  # a refinement pass samples a share of the tile: batch what it is said to take
            per_tile = self._refinement_work(first.job_id, first.pass_no) or per_tile
            if first.job_id not in self._deadlines:  # (a time limit's pass in flight ends soon after it)
                target *= REFINE_BATCH_FACTOR
        cap = min(self.settings.batch_tiles, max(1, -(-self._tiles_of(first.job_id) // SHARE_OF_JOB)))
        want = min(cap - 1, -(-(target - per_tile) // max(per_tile, 1)))
        if want <= 0:
            return batch
        try:
            more = self.queue.lease_more(self.worker_id, self.settings.lease_seconds, first.job_id, want)
        except Exception as exc:  # render what is leased; the next batch tries again
            log.warning("could not lease more tiles of job %s: %s", first.job_id, exc)
            more = []
        for x in more:
            batch.append(x)
            self._held[x.lease_id] = x
        return batch

    def _refinement_work(self, job_id: str, pass_no: int) -> int | None:
        """Return the camera samples a tile of `job_id` takes in refinement pass `pass_no`: the mean of what the
        tiles this worker gave the pass before said their next pass takes, else of the latest pass before it that
        it knows of; None before any.  (A round doubles the samples of the pixels still refining, so a later
        pass can take more than an earlier one: what a pass measured is no guide to the next.)"""
        seen = self._pass_work.get(job_id, {})
        known = [k for k in seen if 0 < k <= pass_no]
        if not known:
            return None
        tiles, samples = seen[max(known)]
        return max(1, -(-samples // max(tiles, 1)))

    def _drop(self, lease: Lease) -> None:
        # stop holding (heartbeating) one lease
        self._held.pop(lease.lease_id, None)

    def _give_back(self, leases: list[Lease]) -> None:
        # release the leases still ours (uncounted: a stop), and stop holding all of them; a store that cannot
        # take the first is not asked for the rest (one log line, not one a tile, on a full disk: they expire)
        mine = [x for x in leases if x.lease_id not in self._lost and x.lease_id not in self._handed]
        for i, x in enumerate(mine):
            try:
                self.queue.release(x.lease_id)
            except QueueUnavailable as exc:
                log.warning("could not give back %d tiles of job %s yet (they are given back when the store takes "
                            "calls again): %s", len(mine) - i, x.job_id, exc)
                for y in mine[i:]:
                    self._releasing[y.lease_id] = y
                break
            except Exception:
                log.exception("release failed")
        for x in leases:
            self._drop(x)
        if mine:
            self.bell.ring("workers")  # another worker may take them now

    def process(self, lease: Lease) -> None:
        """Render one leased tile; never raises (except for a deliberate test crash)."""
        self._lost = set()
        self._held = {lease.lease_id: lease}
        self.process_batch([lease])

    def process_batch(self, leases: list[Lease]) -> None:
        """Render leased tiles of one job (already held, see _fill_batch) as one wavefront; never raises.

        The image is bit-identical to rendering them one by one.  If a batch of several fails, each tile is
        rendered on its own, so an error is recorded on the tile that causes it and no other.
        """
        for x in leases:
            self._held.setdefault(x.lease_id, x)
        should_abort = self._aborter(leases)
        given = [0.0, 0]  # render seconds that went with tiles given away (_hand_off) so far, and the parts stored
        try:
            crash = self.settings.test_crash_on_scene_name
            if crash and leases[0].job_name == crash:
                os._exit(99)
            scene = self._scene(leases[0])
            tiles = [Tile(x.index, x.x0, x.y0, x.x1, x.y1) for x in leases]
            self._test_delay(len(leases), should_abort)
            t0 = time.perf_counter()
            options = self._options.get(leases[0].job_id, {})
            with stagelog.working_on(leases[0].job_id):
                if leases[0].job_id in self._passes:
                    rendered = self._pass_batch(scene, leases, tiles, should_abort, options, t0, given)
                elif len(leases) == 1:
                    rendered = [self.render_fn(scene, tiles[0], should_abort, self.resolver, **options)]
                else:
                    rendered = self._render_batch(scene, tiles, should_abort, self.resolver, **options)
            # the batch's time over the tiles it stores, less what went with tiles given away; a stop from here on
            # still stores the batch
            seconds = (time.perf_counter() - t0 - given[0]) / max(sum(1 for got in rendered if got is not None), 1)
        except Aborted:
            if self.stop.is_set():
                self._give_back(leases)
            for x in leases:
                self._drop(x)
            return
        except QueueUnavailable as exc:  # the store (e.g. an asset from the broker), not the tiles: uncounted
            log.error("tiles of job %s could not be rendered: %s", leases[0].job_id, exc)
            self._give_back(leases)
            return
        except Exception as exc:
            leases = [x for x in leases if x.lease_id not in self._handed]  # (tiles given away are stored)
            if len(leases) > 1:  # find the tile that fails: one at a time, the others still held meanwhile
                log.info("batch of %d tiles failed (%s); rendering them one by one", len(leases), exc)
                for i, x in enumerate(leases):
                    if self.stop.is_set():
                        self._give_back(leases[i:])
                        return
                    self.process_batch([x])
                return
            self._failed(leases[0], exc)
            return
        self.batches_rendered += 1
        kept = [(x, got) for x, got in zip(leases, rendered) if got is not None]  # (None: given away, stored)
        self._store([x for x, _ in kept], [got for _, got in kept], seconds,
                    f"{self.worker_id}:{self.batches_rendered}")
        for x in leases:
            self._drop(x)

    def _pass_batch(self, scene: Scene, leases: list[Lease], tiles: list[Tile], should_abort, options: dict,
                    t0: float, given: list) -> list:
        # one more pass of each tile of a progressive job's batch (their states read from the store), the tiles
        # given away meanwhile stored by _hand_off (their places None)
        states = self._states_of(leases, scene.image.width)
        deadline = self._deadlines.get(leases[0].job_id)
        more_rounds = None if deadline is None else (lambda: now() < deadline)

        def give(idx: list[int], results: list, share: float) -> None:
            self._hand_off([leases[i] for i in idx], results, share, t0, given)

        return self._render_passes(scene, tiles, states, should_abort, self.resolver, more_rounds=more_rounds,
                                   hand_off=self._peer_idle, give=give, **options)

    def _peer_idle(self) -> bool:
        # whether a worker found nothing to lease since this batch began (an idle ring): the pass in flight then gives
        # part of its tiles away (renderer.progressive.HandOff); each ring is heard once
        return self.idle_bell.wait(0)

    def _hand_off(self, leases: list[Lease], results: list, share: float, t0: float, given: list) -> None:
        # store the tiles a pass in flight gives away (their next pass is queued for the idle peer), then stop
        # holding them.  They are a batch of their own to the ETA (renderer/eta.py measures batches): their render
        # seconds are their share of the samples traced for the tiles held until now, of the time not given before
        seconds = (time.perf_counter() - t0 - given[0]) * share
        given[0] += seconds
        given[1] += 1
        key = f"{self.worker_id}:{self.batches_rendered + 1}.{given[1]}"  # (the batch in flight's number, a part)
        self._store(leases, results, seconds / max(len(leases), 1), key)
        for x in leases:
            self._handed.add(x.lease_id)
            self._drop(x)

    @staticmethod
    def _states_of(leases: list[Lease], width: int) -> list:
        # the tiles' progressive states from their previous passes (None: a first pass), each read from the store
        # once and decoded together (unpack_states: one array per field for the batch, which the pass traces without
        # copying it end to end).  A state that is missing or unreadable starts its tile again from its first pass:
        # deterministic samples reach the same image.
        from renderer.progressive import tile_pixels, unpack_states

        blobs = [x.state if x.pass_no > 0 else None for x in leases]
        pixs = [None if blob is None else tile_pixels(width, Tile(x.index, x.x0, x.y0, x.x1, x.y1))
                for x, blob in zip(leases, blobs)]
        for x, blob in zip(leases, blobs):
            if x.pass_no > 0 and blob is None:
                log.warning("tile %s/%d: no state from its pass %d; rendering it from its first", x.job_id, x.index,
                            x.pass_no - 1)
        stored = [i for i, blob in enumerate(blobs) if blob is not None]
        states = [None] * len(leases)
        try:
            decoded = unpack_states([blobs[i] for i in stored], [pixs[i] for i in stored])
        except ValueError:  # one of them unreadable: each on its own, so that one alone starts again
            decoded = []
            for i in stored:
                try:
                    decoded.extend(unpack_states([blobs[i]], [pixs[i]]))
                except ValueError as exc:
                    log.warning("tile %s/%d: its stored state is unreadable (%s); rendering it from its first pass",
                                leases[i].job_id, leases[i].index, exc)
                    decoded.append(None)
        for i, st in zip(stored, decoded):
            states[i] = st
        return states

    def _failed(self, lease: Lease, exc: Exception) -> None:
        # record a render error on its tile (re-queued, or the job fails after max_attempts)
        log.warning("tile %s/%d failed: %s", lease.job_id, lease.index, exc)
        msg = f"{type(exc).__name__}: {exc}"
        if not isinstance(exc, ValueError):
            msg += " | " + traceback.format_exc(limit=3).strip().splitlines()[-2].strip()
        self._safe(self.queue.fail, lease.lease_id, msg[:2000])
        self._drop(lease)

    def _store(self, leases: list[Lease], rendered: list, seconds: float, batch: str) -> None:
        """Store the results of a rendered batch in one queue call (each tile a `tile` event) and, when the job
        is done, its final images.  Lost leases are skipped; a store failure gives the tiles back uncounted."""
        items, kept = [], []
        job_id = leases[0].job_id
        t_pack = time.monotonic()
        passes = job_id in self._passes
        for x, got in zip(leases, rendered):
            if x.lease_id in self._lost:  # its result would be refused anyway
                continue
            try:
                if passes:
                    from renderer.progressive import pack_state

                    # a tile done says the target it is settled at: a continue to it or looser leaves it done
                    settled = None if got.more or not math.isfinite(got.settled) else got.settled
                    item = TileDone(x.lease_id, tileblob.pack(got.result), ray_count(got.result.stats),
                                    got.new_samples, None, pack_state(got.state), got.more, settled)
                    if got.more:
                        work = self._pass_work.setdefault(job_id, {}).setdefault(x.pass_no + 1, [0, 0])
                        work[0] += 1
                        work[1] += got.next_samples
                else:
                    result, _ = got  # (the heatmap scale is the job's: JobRecord.max_samples)
                    item = TileDone(x.lease_id, tileblob.pack(result), ray_count(result.stats),
                                    int(result.samples.sum()))
            except Exception as exc:
                self._failed(x, exc)
                continue
            # render_seconds is the batch's time over its tiles: the batch key lets the ETA (renderer/eta.py) measure
            # whole batches, the unit that was timed
            item.data = {"render_seconds": round(seconds, 4), "batch": batch}
            if passes and got.more:  # what its next pass will take, which the ETA cannot tell from the film
                item.data["next_samples"] = int(got.next_samples)
                if x.pass_no > 0 and got.state.hot is not None:  # given away before its top-up: that is next
                    item.data["topup"] = True
            items.append(item)
            kept.append(x)
        stagelog.record(job_id, "pack", t_pack, time.monotonic(), len(items))
        if not items:
            return
        try:
            with stagelog.stage(job_id, "store", len(items)):
                done = self._complete_when_stored(items, kept)
        except QueueUnavailable as exc:  # a stop during an outage
            log.error("%d tiles of job %s could not be stored: %s", len(kept), kept[0].job_id, exc)
            self._give_back(kept)
            return
        except Exception as exc:
            log.warning("%d tiles of job %s could not be stored: %s", len(kept), kept[0].job_id, exc)
            for x in kept:
                self._safe(self.queue.fail, x.lease_id, f"{type(exc).__name__}: {exc}"[:2000])
            return
        self.bell.ring("api")  # streams show the tiles now, not at the API's next poll
        if any(item.more and c.accepted for item, c in zip(items, done)):
            # the tiles' next pass is queued: an idle peer takes its share now, not at its next poll (which backs
            # off to 10x poll_seconds while it finds nothing), so the job's last passes are not one worker's alone
            self.bell.ring("workers")
        self.tiles_rendered += sum(1 for c in done if c.accepted)
        if any(c.job_done for c in done) and not self.queue.shared:  # shared broker: the API writes them
            self._denoise(job_id)

    def _complete_when_stored(self, items: list[TileDone], kept: list[Lease]) -> list:
        """Store a rendered batch (complete_many); while the store is unavailable (broker down, disk full) keep
        the results and the leases (heartbeated) and try again, up to 5 s apart, until it is back: its leases
        do not expire meanwhile (queue/base.py, "Outages"), so the tiles are stored once, with their attempts
        unchanged, instead of being rendered again.  Leases lost meanwhile are dropped; a stop re-raises."""
        wait, said = 0.25, False
        while True:
            try:
                done = self.queue.complete_many(items)
                if said:
                    log.warning("%d tiles of job %s stored after the outage", len(items), kept[0].job_id)
                return done
            except QueueUnavailable as exc:
                if self.stop.is_set():
                    raise
                if not said:
                    log.error("%d tiles of job %s could not be stored: %s; keeping them until the store is back",
                              len(items), kept[0].job_id, exc)
                    said = True
                self.stop.wait(wait)
                wait = min(wait * 2, 5.0)
                keep = [i for i, x in enumerate(kept) if x.lease_id not in self._lost]
                items[:] = [items[i] for i in keep]
                kept[:] = [kept[i] for i in keep]
                if not items:
                    return []

    def _denoise(self, job_id: str) -> None:
        # A done denoise job: denoise it now, the one costly final image, so that its first request does not
        # wait for it.  Every other final image is encoded by the API when it is first asked for.
        if job_id not in self._denoised:
            return
        try:
            job = self.queue.get_job(job_id)
            if job is not None and job.status == "done":
                with stagelog.stage(job.id, "final"):
                    results.ensure_final(self.queue, job, self.settings.results_dir, {"image.exr"})
        except results.ResultsGone as exc:  # deleted meanwhile, or (a broker) its tiles expired: nothing to denoise
            log.info("%s", exc)
        except Exception:
            log.exception("final images of job %s", job_id)

    def _test_delay(self, tiles: int, should_abort) -> None:
        # TEST ONLY: hold the leased work for settings.test_tile_delay seconds per tile (abortable)
        delay_end = time.monotonic() + self.settings.test_tile_delay * tiles
        while time.monotonic() < delay_end:
            if should_abort():
                raise Aborted()
            time.sleep(0.01)

    def _tiles_of(self, job_id: str) -> int:
        # the job's tile count, read with its scene (if the store could not say, the batch is not capped by it)
        return self._job_tiles.get(job_id, 1 << 30)

    def _scene(self, lease: Lease) -> Scene:
        scene = self._scenes.get(lease.job_id)
        if scene is not None and self._revisions.get(lease.job_id, 0) != lease.revision:
            scene = None  # the job was continued with another scene (a tighter target): read it again
        if scene is None:
            scene_json = lease.scene_json  # read from the store only here, once per job
            if scene_json is None:  # the job was deleted since the lease: nothing to render for it
                raise Aborted()
            with stagelog.stage(lease.job_id, "scene", len(scene_json)):
                scene = parse_scene(scene_json)
                self.assets.fetch(asset_ids(scene))  # from the broker, when the API is on another machine
            job = self.queue.get_job(lease.job_id)
            self._options[lease.job_id] = render_options(job.meta if job else None)
            if job_options(job.meta if job else None)["denoise"]:
                self._denoised.add(lease.job_id)
            if job is not None and job.meta.get("passes"):
                self._passes.add(lease.job_id)
            self._revisions[lease.job_id] = lease.revision
            self._job_tiles[lease.job_id] = job.tiles_total if job else 1
            end = job.limit_end(now()) if job is not None else None  # as the queue counts it (its _batch_job)
            if end is not None:
                self._deadlines[lease.job_id] = end
            else:
                self._deadlines.pop(lease.job_id, None)
            self._scenes[lease.job_id] = scene
            while len(self._scenes) > 32:
                old = self._scenes.popitem(last=False)[0]
                self._started.discard(old)
                self._options.pop(old, None)
                self._denoised.discard(old)
                self._passes.discard(old)
                self._revisions.pop(old, None)
                self._job_tiles.pop(old, None)
                self._deadlines.pop(old, None)
                self._pass_work.pop(old, None)
        return scene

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
        self.recycles = 0  # workers that ended themselves past settings.worker_max_rss (not failures)
        self.exits: list[tuple[float, int | None]] = []  # (monotonic time, exit code) of recent worker exits
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._monitor, name="supervisor", daemon=True)
        self.bell = self.queue.doorbell()  # rings the other workers when a dead one's tiles are re-queued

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
        if n:
            self.bell.ring("workers")
        return n

    def _monitor(self) -> None:
        last_reclaim = 0.0
        outage: str | None = None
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
                    if rc == RECYCLE_EXIT:  # past its memory budget, between batches: a fresh one now, no failure
                        log.info("worker %s recycled (worker_max_rss); starting a fresh one", wid)
                        self.recycles += 1
                        self.procs[slot] = None
                        self.next_start[slot] = time.monotonic()
                        if self.queue.release_worker(wid, "worker process recycled"):  # it holds none: a safeguard
                            self.bell.ring("workers")
                        continue
                    log.warning("worker %s exited with code %s; restarting", wid, rc)
                    self.exits = self.exits[-50:] + [(time.monotonic(), rc)]
                    if self.queue.release_worker(wid, f"worker process exited with code {rc}"):
                        self.bell.ring("workers")
                    ran = time.monotonic() - self.started[slot]
                    self.failures[slot] = 0 if ran > 30 else self.failures[slot] + 1
                    self.next_start[slot] = time.monotonic() + min(0.1 * 2 ** self.failures[slot], 5.0)
                    self.procs[slot] = None
                if time.monotonic() - last_reclaim > 1.0:
                    last_reclaim = time.monotonic()
                    self.reclaim_dead_local()
                outage = None
            except QueueUnavailable as exc:  # e.g. a full disk: say so once, retry quietly until it passes
                if outage is None:
                    log.warning("supervisor: %s (retrying)", exc)
                outage = str(exc)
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
    return RECYCLE_EXIT if worker.recycle else 0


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
