"""Worker processes for `renderer.render.render`: batches of tiles shared out between processes.

`run_batches` renders a list of batches (lists of tiles) with `workers` processes in all, and the
calling process is one of them whenever it can be: its heap, kernels and caches are warm, whereas
a new process writes to fresh pages for its first wavefronts.

The worker processes outlive a render.  A process forked for one render and ended after it makes
both sides pay page faults: the fork write-protects every page the two share, so each first
write after it (the parent's wavefront arrays, every Python object whose reference count
changes) takes a fault: thousands per render, enough that a two-worker render spent clearly more
CPU than one process alone, while two long-lived processes rendering side by side spend about
what one does (bench/HISTORY.md, section kernels, "workers kept between renders").
So the first render that needs workers starts them, later renders reuse them (a script rendering
many scenes, `tessera demo`), and they end with this process, after IDLE_SECONDS without work, or
at `shutdown`.  A process forked from this one (by this module or by anyone else) forgets them:
they are not its children, and a render there starts its own.

Every render, each process claims the next batch from one shared counter, so the batches are
shared out as they finish; the workers send their results to the caller through a queue and
the caller renders its own claims in between.  Images do not depend on which process renders
a batch (see renderer/render.py).

Where the workers come from:

- **fork** (the default on Linux), when this process has not started Embree: they inherit the
  imported renderer, the loaded kernels and the compiled scenes (renderer.compile's cache), so
  the first render starts in milliseconds.  Embree's TBB thread pool does not survive a fork: a
  worker forgets inherited Embree scenes and builds its own on its first triangle query, and
  the caller does not render batches of a scene Embree traverses (that would start Embree here
  and send every later pool through the fork server).
- **forkserver** (or spawn), once this process has started Embree.

A worker is sent each render's scene as canonical JSON and its compile-cache key, and compiles
the scene unless its cache already holds the key (so an inherited scene is not even parsed).  A
worker that raises sends the exception, which `run_batches` raises after ending the pool.  A
worker that dies without a word (killed, out of memory) loses only the batch it held: once every
other worker is done, the caller renders whatever never came back.
"""

from __future__ import annotations

import atexit
import os
import pickle
import queue
import signal
import threading
from typing import Any, Callable, Sequence

from .assets import AssetResolver
from .compile import CompiledScene, cache_key, cached, forget_inherited_embree, get_compiled
from .scene import Scene, canonical_json, parse_scene
from .tiles import Tile, TileResult

__all__ = ["run_batches", "shutdown", "IDLE_SECONDS"]

IDLE_SECONDS = 120.0  # a worker without a render for this long exits (the next render starts another)
_POLL_S = 0.05  # how often a caller waiting on its workers checks that they are alive
_DONE = -2  # a result index: this worker has claimed all it will of this render


def _claim(counter) -> int:
    # Return the next unclaimed batch index (may be past the end) and advance the shared counter.
    with counter.get_lock():
        i = counter.value
        counter.value = i + 1
    return i


def _picklable(exc: BaseException) -> BaseException:
    # Return `exc`, or a RuntimeError naming it when it cannot cross a process boundary.
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _worker(tasks, counter, results) -> None:
    # A worker process: for each task (compile-cache key, scene JSON, base dir, batches, aovs) from
    # the `tasks` pipe, render claimed batches, putting (index, (results, seconds, end, worker),
    # exception) on `results` (what `run_batches` hands to `add`: timed here, where the batch ran, so
    # the seconds are the batch's own and not its wait in the queue), then (_DONE, its pid, None).
    # Returns on None, end of file, or IDLE_SECONDS without a task.
    # A render's messages cannot mix with another's: a render waits for every worker it sent a
    # task to, and one that raises ends the pool.
    from .tilerender import render_timed

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle: it ends us
    forget_inherited_embree()  # (nothing to forget when started by a fork server)
    while True:
        try:
            if not tasks.poll(IDLE_SECONDS):
                return
            task = tasks.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        key, scene_json, base_dir, batches, aovs = task
        try:
            compiled = cached(key) or get_compiled(parse_scene(scene_json), AssetResolver(base_dir=base_dir))
            while (i := _claim(counter)) < len(batches):
                results.put((i, render_timed(compiled, batches[i], aovs), None))
        except BaseException as exc:  # noqa: BLE001 - every failure is reported to the caller
            results.put((-1, None, _picklable(exc)))
        results.put((_DONE, os.getpid(), None))


class _Pool:
    """Worker processes of one start method, with the counter and result queue they share."""

    def __init__(self, ctx: Any, forked: bool):
        self.ctx = ctx
        self.forked = forked
        self.counter = ctx.Value("q", 0)
        self.results = ctx.Queue()
        self.workers: list[tuple[Any, Any]] = []  # (process, the caller's end of its task pipe)

    def alive(self) -> list[tuple[Any, Any]]:
        # Return the live workers, dropping (and closing the pipes of) the dead ones.
        live = []
        for p, c in self.workers:
            if p.is_alive():
                live.append((p, c))
            else:
                c.close()
                p.join()
        self.workers = live
        return live

    def grow(self, n: int) -> None:
        # Start workers until there are n.
        while len(self.alive()) < n:
            mine, theirs = self.ctx.Pipe()
            p = self.ctx.Process(target=_worker, args=(theirs, self.counter, self.results), daemon=True)
            p.start()
            theirs.close()
            self.workers.append((p, mine))

    def close(self) -> None:
        # End every worker and release the queue.
        for p, c in self.workers:
            try:
                c.send(None)
            except OSError:
                pass
        for p, c in self.workers:
            p.join(0.5)
            if p.is_alive():
                p.terminate()
                p.join()
            c.close()
        self.workers = []
        self.results.close()
        self.results.join_thread()


_POOL: _Pool | None = None  # the shared pool, kept between renders
_POOL_LOCK = threading.Lock()  # held by the render that is using the shared pool


def shutdown() -> None:
    """End the shared worker processes (they also end with this process, or after IDLE_SECONDS idle).

    Safe while a render runs: that render renders what its workers did not return itself."""
    global _POOL
    pool, _POOL = _POOL, None
    if pool is not None:
        pool.close()


atexit.register(shutdown)


def _forget_pool_in_child() -> None:
    # In a process forked from this one (by anyone): the pool's workers are not its children, and
    # not its to end; a render there starts workers of its own.
    global _POOL, _POOL_LOCK
    _POOL = None
    _POOL_LOCK = threading.Lock()  # a render in another thread may have held it at the fork


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_in_child)


def _can_fork() -> bool:
    # Whether workers can be forked from this process (it has not started Embree's threads).
    import multiprocessing as mp

    from .accel import embree_started

    return not embree_started() and "fork" in mp.get_all_start_methods()


def _new_pool(compiled: CompiledScene, fork: bool) -> _Pool:
    # Return an empty pool whose workers will be forked from here (`fork`) or started by a fork server.
    import multiprocessing as mp

    from .jit import mode

    if fork:
        if mode() == "jit":
            from .tilerender import warm_stages

            warm_stages(compiled)  # compiled kernels need no loading; JIT ones are loaded once, here
        return _Pool(mp.get_context("fork"), forked=True)
    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ctx = mp.get_context(method)
    if method == "forkserver":  # the server imports the renderer (and numba) once for all its workers
        ctx.set_forkserver_preload(["renderer.render", "renderer.integrator"])
    return _Pool(ctx, forked=False)


def _shared_pool(compiled: CompiledScene, n: int) -> _Pool:
    # Return the shared pool with at least n live workers, starting it (or a replacement) as needed.
    global _POOL
    fork = _can_fork()
    if _POOL is not None and len(_POOL.alive()) < n and _POOL.forked and not fork:
        shutdown()  # it needs more workers, and this process can no longer fork them
    if _POOL is None:
        _POOL = _new_pool(compiled, fork)
    _POOL.grow(n)
    return _POOL


def run_batches(compiled: CompiledScene, scene: Scene, resolver: AssetResolver,
                batches: Sequence[Sequence[Tile]], workers: int, aovs: bool,
                add: Callable[[list[TileResult], float, float, str], None]) -> None:
    """Render `batches` with `workers` processes in all, calling `add(results, seconds, end, worker)` in this
    process per batch: the seconds its render took (wall time, in the process that rendered it), when it
    ended (``time.monotonic()``, one clock for every process of the machine) and which process rendered it
    (its pid).

    Batches finish in any order.  Raises the first exception a worker raised.  Renders running at
    the same time in several threads each get workers: the shared pool goes to one of them, the
    others start workers of their own and end them afterwards.
    """
    from .accel import embree_started

    # The caller renders unless that would start Embree here (see the module docstring).
    caller_renders = embree_started() or not compiled.accel.uses_embree
    n_workers = max(1, workers - 1) if caller_renders else workers
    job = (compiled, scene, resolver, batches, n_workers, caller_renders, aovs, add)
    if _POOL_LOCK.acquire(blocking=False):
        try:
            pool = _shared_pool(compiled, n_workers)
            try:
                _render(pool, *job)
            except BaseException:
                if pool is _POOL:
                    shutdown()  # its workers may still be busy with this render: the next one starts afresh
                raise
        finally:
            _POOL_LOCK.release()
    else:
        pool = _new_pool(compiled, _can_fork())
        try:
            pool.grow(n_workers)
            _render(pool, *job)
        finally:
            pool.close()


def _render(pool: _Pool, compiled: CompiledScene, scene: Scene, resolver: AssetResolver,
            batches: Sequence[Sequence[Tile]], n_workers: int, caller_renders: bool, aovs: bool,
            add: Callable[[list[TileResult], float, float, str], None]) -> None:
    # run_batches with `pool`'s first n_workers workers (and this process when `caller_renders`).
    from .tilerender import render_timed

    n = len(batches)
    base = str(resolver.base_dir) if resolver.base_dir is not None else None
    pool.counter.value = 0  # every worker is idle between renders: none can claim from it yet
    task = (cache_key(scene, resolver), canonical_json(scene), base, [list(b) for b in batches], aovs)
    busy = []
    for p, conn in pool.workers[:n_workers]:
        try:
            conn.send(task)
            busy.append(p)
        except OSError:  # it has just exited (idle, or killed)
            pass
    pending = set(range(n))
    finished: set[int] = set()  # pids of the workers that have sent everything they will for this render

    def drain(timeout: float | None) -> bool:
        # Receive one message (waiting up to `timeout`; None: not at all); return whether there was one.
        try:
            i, res, exc = pool.results.get(timeout=timeout) if timeout else pool.results.get_nowait()
        except queue.Empty:
            return False
        if exc is not None:
            raise exc
        if i == _DONE:
            finished.add(res)
        else:
            pending.discard(i)
            add(*res)
        return True

    def here(i: int) -> None:
        # render batch i in this process
        res = render_timed(compiled, batches[i], aovs)
        pending.discard(i)
        add(*res)

    while caller_renders and (i := _claim(pool.counter)) < n:
        here(i)
        while drain(None):  # what the workers have finished meanwhile
            pass
    while not all(p.pid in finished for p in busy):
        if drain(_POLL_S):
            continue
        if all(p.pid in finished or not p.is_alive() for p in busy):
            while drain(_POLL_S):  # a dead worker's last results may still be in the pipe
                pass
            break
    for i in sorted(pending):  # claimed by a worker that died (or by none): render them here
        here(i)
