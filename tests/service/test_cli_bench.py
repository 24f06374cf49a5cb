"""`tessera bench` hands every argument to the bench runner (including options such as --quick)."""

import subprocess
import sys


def test_bench_entry_point_accepts_its_options():
    r = subprocess.run([sys.executable, "-m", "service.cli", "bench", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "--quick" in r.stdout and "unrecognized arguments" not in r.stderr


def test_publish_figure_leaves_the_committed_figures_alone_when_not_publishing(tmp_path, monkeypatch):
    from bench import common as C

    src = tmp_path / "plot.png"
    src.write_bytes(b"not really a png")
    monkeypatch.setattr(C, "FIGURES", tmp_path / "figures")
    monkeypatch.setattr(C, "PUBLISH", False)  # what `python -m bench --no-write` sets
    assert C.publish_figure(src, "plot.png") == src
    assert not (tmp_path / "figures").exists()
    monkeypatch.setattr(C, "PUBLISH", True)
    dst = C.publish_figure(src, "plot.png")
    assert dst == tmp_path / "figures" / "plot.png" and dst.read_bytes() == src.read_bytes()
