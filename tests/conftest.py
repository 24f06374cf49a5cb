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
