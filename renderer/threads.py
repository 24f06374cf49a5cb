"""numpy's BLAS gets one thread in a process that renders, unless the user chose a count.

numpy's wheels link OpenBLAS, which starts one thread per core when numpy is imported and lets
them spin for a while before they sleep.  The renderer has no use for them: its only BLAS calls are
products of (n, 3) arrays with 3-vectors (camera set-up, thin-lens focus), which are memory-bound,
and its parallelism is processes (renderer/workers.py).  On a 2-core machine the spinning thread
took a core from the process that was starting: ``tessera render`` of an empty 512x512 scene used
1.09 s of CPU with it and 0.91 s without (bench/RESULTS.md, ``kernels``).

`one_blas_thread` must run before numpy is first imported; the command-line entry points
(``tessera``, ``python -m renderer.cli``) call it first thing.  A library user who imports the
renderer keeps whatever their process has.
"""

from __future__ import annotations

import os
import sys

__all__ = ["one_blas_thread", "BLAS_THREAD_VARIABLES"]

# OpenBLAS reads the first of these that is set (OMP_NUM_THREADS last)
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")


def one_blas_thread() -> bool:
    """Set OPENBLAS_NUM_THREADS=1 unless a BLAS thread count is chosen or numpy is loaded; return whether it was set."""
    if "numpy" in sys.modules or any(os.environ.get(v) for v in BLAS_THREAD_VARIABLES):
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return True
