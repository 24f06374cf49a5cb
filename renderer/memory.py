"""The C heap's settings for the wavefront loop: freed arrays stay in the process for the next wavefront.

Every stage of a wavefront allocates its outputs afresh (numpy arrays of a few hundred KB to
~10 MB: the surface records, the shadow-ray candidates, the spawned rays) and frees them a
stage later.  glibc's malloc serves blocks above its mmap threshold (128 KB at start, raised
dynamically up to 32 MB) with a fresh ``mmap`` and unmaps them on free, and returns freed
memory at the top of the heap to the kernel once it exceeds the trim threshold (twice the mmap
threshold).  Either way the next wavefront's arrays land on pages the kernel must fault in and
zero again, and on a scene such as ``scenes/classic.json`` those faults were a large share of
the render (bench/HISTORY.md, section kernels, "C heap kept between wavefronts").

`keep_freed_memory` raises both thresholds to `HEAP_KEEP_BYTES`, so blocks up to that size come
from the heap and up to that much freed memory stays mapped between wavefronts.  A worker's
peak resident memory grows by what its largest wavefront frees (a few tens of MB), and blocks larger than `HEAP_KEEP_BYTES` are still mapped and unmapped as
before.  On a C library without ``mallopt`` (macOS, Windows) it does nothing.
"""

from __future__ import annotations

import ctypes

__all__ = ["keep_freed_memory", "HEAP_KEEP_BYTES"]

HEAP_KEEP_BYTES = 256 << 20
# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Set the C heap's trim and mmap thresholds to HEAP_KEEP_BYTES once per process; return whether they are set."""
    global _done
    if _done is None:
        try:
            mallopt = ctypes.CDLL(None).mallopt
        except (OSError, AttributeError, TypeError):  # no C library to open (Windows) or no mallopt in it
            _done = False
        else:
            mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
            mallopt.restype = ctypes.c_int
            _done = bool(mallopt(_M_MMAP_THRESHOLD, HEAP_KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                         HEAP_KEEP_BYTES))
    return _done
