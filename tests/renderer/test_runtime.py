"""The command-line entry points' process settings (renderer/runtime.py): numpy's BLAS starts with one
thread unless the user chose a count (OpenBLAS's extra threads spin at import and took a core from the
render on 2 cores), and a render command leaves without the interpreter's teardown, its exit handlers
run, its streams flushed and its status kept."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from renderer.runtime import BLAS_THREAD_VARIABLES

ROOT = Path(__file__).resolve().parents[2]
# count this process's threads once numpy is loaded, after the entry point's own start-up code ran
PROBE = ("import os, sys, runpy; sys.argv = ['tessera', '--help'];\n"
         "try:\n    runpy.run_module({module!r}, run_name='__main__')\nexcept SystemExit:\n    pass\n"
         "import numpy\nprint(len(os.listdir('/proc/self/task')), os.environ.get('OPENBLAS_NUM_THREADS'))")


def threads_after(module: str, **env: str) -> tuple[int, str]:
    base = {k: v for k, v in os.environ.items() if k not in BLAS_THREAD_VARIABLES}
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


EXIT_PROBE = ("import atexit, sys\n"
              "from renderer.runtime import exit_now\n"
              "atexit.register(lambda: print('exit handler ran', flush=True))\n"
              "print('buffered line')  # stdout is a pipe here: block-buffered until flushed\n"
              "exit_now({status!r})\n"
              "print('not reached')\n")


@pytest.mark.parametrize("status, code", [(0, 0), (3, 3), (None, 0), ("a message", 1)])
def test_exit_now_runs_exit_handlers_flushes_and_keeps_the_status(status, code):
    r = subprocess.run([sys.executable, "-c", EXIT_PROBE.format(status=status)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == code
    assert r.stdout.splitlines() == ["buffered line", "exit handler ran"]
    assert r.stderr == ("a message\n" if isinstance(status, str) else "")


@pytest.mark.parametrize("hook", ["", "sys.setprofile(lambda *a: None)", "sys.settrace(lambda *a: None)"])
def test_exit_now_under_a_profiler_or_tracer_exits_normally(hook):
    # a profiler wrapping the command (python -m cProfile, pyinstrument) reports after the code returns: the
    # quick exit would lose that report, so under one exit_now raises SystemExit and teardown runs
    code = ("import sys\nfrom renderer.runtime import exit_now\n" + hook + "\n"
            "try:\n    exit_now(4)\nfinally:\n    print('finally ran', flush=True)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 4
    assert ("finally ran" in r.stdout) == bool(hook)


@pytest.mark.parametrize("entry", [["-m", "service.cli"], ["-m", "renderer.cli"]])
def test_render_commands_exit_quickly_and_cleanly(entry, tmp_path):
    # a render with workers: the image is written, the workers end, stderr carries no teardown noise
    # (OpenImageIO's bindings print leak reports when the interpreter exits with their objects alive)
    out = tmp_path / "s.png"
    r = subprocess.run([sys.executable, *entry, "render", str(ROOT / "scenes" / "classic.json"), "-o", str(out),
                        "--width", "24", "--height", "18", "--spp", "1", "--workers", "2", "--tile-size", "8", "-q"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    bad = tmp_path / "bad.json"
    bad.write_text('{"image": {"width": 0}}')
    r = subprocess.run([sys.executable, *entry, "render", str(bad), "-o", str(out)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "image.width" in r.stderr and len(r.stderr.strip().splitlines()) == 1
