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
# their own: each runs last, and its module's start_<name>() starts that process when collection ends, so it
# runs beside the rest of the suite (which mostly waits on servers and workers) instead of after it.
BACKGROUND = {"test_compiled_kernels_render_every_probe_as_the_jit_does_without_numba": "jit_probes"}
_started: list = []


@pytest.hookimpl(trylast=True)  # after -m / -k deselection
def pytest_collection_modifyitems(config, items):
    late = [item for item in items if item.name in BACKGROUND]
    if not late:
        return
    items[:] = [item for item in items if item.name not in BACKGROUND] + late
    if config.option.collectonly:
        return
    for item in late:
        name = BACKGROUND[item.name]
        getattr(item.module, f"start_{name}")()
        _started.append((item.module, name))


def pytest_sessionfinish(session):
    for module, name in _started:
        getattr(module, f"stop_{name}")()
