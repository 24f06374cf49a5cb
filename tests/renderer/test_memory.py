"""renderer/memory.py: after `keep_freed_memory`, a wavefront's freed arrays are reused without page faults."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

# A child process, so the parent's heap settings do not decide the result: allocate, fill and free a
# 24 MB array (a large wavefront's shadow-ray candidates) once, then count the minor page faults of
# doing it again.
_CHILD = textwrap.dedent("""
    import resource, sys
    import numpy as np
    if sys.argv[1] == "keep":
        from renderer.memory import keep_freed_memory
        assert keep_freed_memory()
    def fill():
        a = np.empty(3 << 20)
        a[:] = 1.0
        del a
    fill()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    fill()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


def _faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _CHILD, mode], capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_wavefront_array_is_reused_without_page_faults():
    # glibc maps a fresh block: the kernel faults its pages in again, at least one fault per 2 MB (huge) page
    assert _faults("default") >= 12
    assert _faults("keep") <= 2  # the heap keeps the block: the same pages, already mapped


def test_keep_freed_memory_is_idempotent():
    from renderer.memory import keep_freed_memory

    first = keep_freed_memory()
    assert keep_freed_memory() is first
