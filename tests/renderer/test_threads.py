"""The command-line entry points start numpy's BLAS with one thread (renderer/threads.py), unless the user
chose a count: OpenBLAS's extra threads spin at import and took a core from the render on 2 cores."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# count this process's threads once numpy is loaded, after the entry point's own start-up code ran
PROBE = ("import os, sys, runpy; sys.argv = ['tessera', '--help'];\n"
         "try:\n    runpy.run_module({module!r}, run_name='__main__')\nexcept SystemExit:\n    pass\n"
         "import numpy\nprint(len(os.listdir('/proc/self/task')), os.environ.get('OPENBLAS_NUM_THREADS'))")


def threads_after(module: str, **env: str) -> tuple[int, str]:
    base = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", PROBE.format(module=module)], cwd=ROOT, env={**base, **env},
                         capture_output=True, text=True, timeout=120, check=True).stdout.split()
    return int(out[-2]), out[-1]


pytestmark = pytest.mark.skipif(not Path("/proc/self/task").is_dir() or (os.cpu_count() or 1) < 2,
                                reason="counts threads through /proc on a machine with two or more cores")


@pytest.mark.parametrize("module", ["renderer.cli", "service.cli"])
def test_entry_points_start_numpy_with_one_thread(module):
    assert threads_after(module) == (1, "1")


def test_a_chosen_thread_count_is_kept():
    assert threads_after("renderer.cli", OPENBLAS_NUM_THREADS="2") == (2, "2")
    assert threads_after("renderer.cli", OMP_NUM_THREADS="2")[0] == 2


def test_without_the_entry_point_numpy_starts_its_own_threads():
    # the control: the probe sees OpenBLAS's threads when nothing asked for one
    out = subprocess.run([sys.executable, "-c", "import os, numpy; print(len(os.listdir('/proc/self/task')))"],
                         env={k: v for k, v in os.environ.items() if "NUM_THREADS" not in k},
                         capture_output=True, text=True, timeout=120, check=True).stdout
    assert int(out) > 1
