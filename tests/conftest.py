import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
OUTPUT = ROOT / "test-output"
os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".cache" / "numba"))


@pytest.fixture(scope="session")
def output_dir() -> Path:
    """A folder for artefacts tests leave for people to look at (screenshots, images)."""
    OUTPUT.mkdir(exist_ok=True)
    return OUTPUT


@pytest.fixture(autouse=True)
def _fresh_compile_cache():
    """Every test starts with nothing kept between compiles (renderer/compilecache.py), in memory or on disk."""
    from renderer import compilecache

    compilecache.clear()
    compilecache.configure(None)
    yield


# Tests that spend a long time computing what their assertion compares against, on one core, in a process of
# their own: each runs last, and its module's start_<name>() starts that process when the service tests begin
# (they mostly wait on servers and workers; the renderer's tests before them keep both cores busy), so it runs
# beside them instead of after everything.  Without service tests selected, the test computes it itself.
BACKGROUND = {"test_compiled_kernels_render_every_probe_as_the_jit_does_without_numba": "jit_probes"}
BACKGROUND_BESIDE = "tests/service/"
_pending: list = []
_started: list = []


@pytest.hookimpl(trylast=True)  # after -m / -k deselection
def pytest_collection_modifyitems(config, items):
    late = [item for item in items if item.name in BACKGROUND]
    if not late:
        return
    items[:] = [item for item in items if item.name not in BACKGROUND] + late
    if not config.option.collectonly:
        _pending.extend((item.module, BACKGROUND[item.name]) for item in late)


def pytest_runtest_setup(item):
    if _pending and item.nodeid.startswith(BACKGROUND_BESIDE):
        for module, name in _pending:
            getattr(module, f"start_{name}")()
            _started.append((module, name))
        _pending.clear()


def pytest_sessionfinish(session):
    for module, name in _started:
        getattr(module, f"stop_{name}")()
