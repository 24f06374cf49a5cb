"""Worker processes for `renderer.render.render`: batches of tiles shared out between processes.

`run_batches` renders a list of batches (lists of tiles) with `workers` processes in all, and the
calling process is one of them whenever it can be: its heap, kernels and caches are already warm
from compiling the scene, whereas a forked child writes to fresh (copy-on-write or zeroed) pages
for its first wavefronts.  On scenes/classic.json at 512x512, 4 spp, two forked children spent
9% more CPU on the same batches than the parent alone, and the parent sat idle while they worked
(bench/RESULTS.md, ``kernels``).

Every process claims the next batch from one shared counter, so the batches are shared out as
they finish, and sends its results to the parent through a queue; the parent renders its own
claims in between.  The images do not depend on which process renders a batch (see
renderer/render.py).

Where the children come from:

- **fork** (the default on Linux), when this process has not started Embree: the children
  inherit the compiled scene and the loaded kernels and start in milliseconds.  Embree's TBB
  thread pool does not survive a fork, so a child builds its own Embree scene on its first
  triangle query, and the parent does not render batches of a scene Embree traverses: building
  Embree here would send every later render of this process through the fork server.
- **forkserver** (or spawn), once this process has started Embree: the children compile the
  scene from its canonical JSON; the parent, whose Embree scene is built, renders too.

A child that raises sends the exception to the parent, which raises it.  A child that dies
without a word (killed, or out of memory) loses only the batch it held: once no child is left,
the parent renders every batch that never came back.
"""

from __future__ import annotations

import pickle
import queue
import signal
from typing import Callable, Sequence

from .assets import AssetResolver
from .compile import CompiledScene, get_compiled
from .scene import Scene, canonical_json, parse_scene
from .tiles import Tile, TileResult

__all__ = ["run_batches"]

# How often (s) a parent with nothing left to render checks that its children are alive.
_POLL_S = 0.05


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


def _child(source: tuple, batches: Sequence[Sequence[Tile]], aovs: bool, counter, results) -> None:
    # In a worker process: render claimed batches until none is left, putting (index, results,
    # exception) on `results`.  `source` is ("inherited", compiled) or ("json", scene_json, base_dir).
    from .render import render_tiles

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops us
    try:
        if source[0] == "inherited":
            compiled = source[1]
            compiled.accel.forget_embree()  # the parent's handle (if any) is not this process's
        else:
            compiled = get_compiled(parse_scene(source[1]), AssetResolver(base_dir=source[2]))
        while (i := _claim(counter)) < len(batches):
            results.put((i, render_tiles(compiled, batches[i], aovs=aovs), None))
    except BaseException as exc:  # noqa: BLE001 - every failure is reported to the parent
        results.put((-1, None, _picklable(exc)))


def run_batches(compiled: CompiledScene, scene: Scene, resolver: AssetResolver,
                batches: Sequence[Sequence[Tile]], workers: int, aovs: bool,
                add: Callable[[list[TileResult]], None]) -> None:
    """Render `batches` with `workers` processes in all, calling `add(results)` in this process per batch.

    Batches finish in any order.  Raises the first exception a worker raised.
    """
    import multiprocessing as mp

    from .accel import embree_started
    from .jit import mode
    from .render import render_tiles, warm_stages

    started = embree_started()
    fork = not started and "fork" in mp.get_all_start_methods()
    # The parent renders unless that would start Embree here (see the module docstring).
    parent_renders = started or not compiled.accel.uses_embree
    if fork:
        ctx = mp.get_context("fork")
        if mode() == "jit":
            warm_stages(compiled)  # compiled kernels need no loading; JIT ones are loaded once, here
        source: tuple = ("inherited", compiled)
    else:
        method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(method)
        if method == "forkserver":  # the server imports the renderer (and numba) once for all its children
            ctx.set_forkserver_preload(["renderer.render", "renderer.integrator"])
        base = str(resolver.base_dir) if resolver.base_dir is not None else None
        source = ("json", canonical_json(scene), base)

    n = len(batches)
    counter = ctx.Value("q", 0)
    results = ctx.Queue()
    children = [ctx.Process(target=_child, args=(source, batches, aovs, counter, results), daemon=True)
                for _ in range(max(1, workers - 1) if parent_renders else workers)]
    pending = set(range(n))

    def receive(item: tuple) -> None:
        i, res, exc = item
        if exc is not None:
            raise exc
        pending.discard(i)
        add(res)

    try:
        for child in children:
            child.start()
        while parent_renders and (i := _claim(counter)) < n:
            res = render_tiles(compiled, batches[i], aovs=aovs)
            pending.discard(i)
            add(res)
            while True:  # what the children have finished meanwhile
                try:
                    receive(results.get_nowait())
                except queue.Empty:
                    break
        while pending:
            try:
                receive(results.get(timeout=_POLL_S))
            except queue.Empty:
                if any(child.is_alive() for child in children):
                    continue
                try:  # a child's last results may still be in the pipe
                    receive(results.get(timeout=_POLL_S))
                    continue
                except queue.Empty:
                    pass
                for i in sorted(pending):  # claimed by a child that died: render them here
                    add(render_tiles(compiled, batches[i], aovs=aovs))
                pending.clear()
    finally:
        for child in children:
            if child.is_alive():
                child.terminate()
        for child in children:
            child.join()
        results.close()
        results.join_thread()
