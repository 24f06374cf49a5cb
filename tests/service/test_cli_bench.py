"""`tessera bench` hands every argument to the bench runner (including options such as --quick)."""

import subprocess
import sys


def test_bench_entry_point_accepts_its_options():
    r = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "--quick" in r.stdout and "unrecognized arguments" not in r.stderr
