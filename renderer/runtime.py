"""Settings for a command-line process that renders: one BLAS thread, and a quick exit.

`one_blas_thread` is called first thing by the command-line entry points (``tessera``,
``python -m renderer.cli``), and `exit_now` ends them after a render.  A library user who imports
the renderer keeps whatever their process has.  Both were measured on ``tessera render`` of an empty
scene, fresh processes taking turns (bench/HISTORY.md, section kernels):

* **One BLAS thread.**  numpy's wheels link OpenBLAS, which starts one thread per core when numpy is
  imported and lets them spin for a while before they sleep.  The renderer has no use for them: its
  only BLAS calls are products of (n, 3) arrays with 3-vectors (camera set-up, thin-lens focus), which
  are memory-bound, and its parallelism is processes (renderer/workers.py).  On a small machine the
  spinning threads take cores from the process that is starting.
  This must happen before numpy is first imported.
* **A quick exit after a render.**  At exit the interpreter runs the cyclic garbage collector over
  every object still alive (numpy's, pydantic's schemas, the scene models) and tears the modules down,
  a noticeable part of a short command.  `exit_now` runs the exit handlers (the worker pool's shutdown,
  multiprocessing's and logging's among them), flushes the standard streams and leaves with
  ``os._exit``.  The render commands close their outputs before; the entry points use it only
  after them (``render``, ``demo``), whose threads and files are known, and not under a profiler or a
  tracer, whose report would be lost.  Freezing the collector instead (``gc.freeze`` in an exit
  handler) saved most of it, but OpenImageIO's bindings then report their still-live objects as
  leaks on stderr at every exit.
"""

from __future__ import annotations

import atexit
import os
import sys
from typing import NoReturn

__all__ = ["one_blas_thread", "exit_now", "exit_code", "BLAS_THREAD_VARIABLES"]

# OpenBLAS reads the first of these that is set (OMP_NUM_THREADS last)
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def one_blas_thread() -> bool:
    """Set OPENBLAS_NUM_THREADS=1 unless a BLAS thread count is chosen or numpy is loaded; return whether it was set.

    Call it first thing in an entry point, before numpy is imported.
    """
    if "numpy" in sys.modules or any(os.environ.get(v) for v in BLAS_THREAD_VARIABLES):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return True


def exit_code(status: object) -> int:
    """Return the process exit status `sys.exit(status)` gives (None: 0; an int: itself; else 1)."""
    if status is None:
        return 0
    if isinstance(status, int):
        return status
    return 1


def exit_now(status: object = 0) -> NoReturn:
    """Run the exit handlers, flush the standard streams and end the process with `status`, skipping teardown.

    `status` is what ``sys.exit`` takes: a non-integer other than None is printed to stderr (exit 1).
    Under a profiler or a tracer (cProfile, pyinstrument, coverage, a debugger) it exits as ``sys.exit``
    does, so the tool that wraps the command still reports when it ends.
    """
    if sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(status)
    if status is not None and not isinstance(status, int):
        print(status, file=sys.stderr)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):  # no stream, or a closed one: nothing more can be written
            pass
    os._exit(exit_code(status))
