"""Fixtures for the service tests: real `tessera serve` processes on random ports."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


import pytest

from svc_helpers import ServerProc, tiny_scene  # noqa: E402,F401


@pytest.fixture
def server_factory(tmp_path):
    servers: list[ServerProc] = []

    def make(workers: int = 2, env: dict | None = None, data_dir: Path | None = None, start: bool = True):
        s = ServerProc(data_dir or tmp_path / f"data{len(servers)}", workers, env)
        servers.append(s)
        return s.start() if start else s

    yield make
    # what a test left running is killed, not stopped: a graceful stop is half a second a server that no test
    # asserts on here (the tests of SIGTERM call stop() and check what it did)
    for s in servers:
        if s.proc is not None:
            s.kill_all()


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory):
    """One private redis-server for the session (free loopback port, temp dir, AOF on); skip if not installed."""
    from redisproc import REDIS_SERVER, RedisProc

    if REDIS_SERVER is None:
        pytest.skip("redis-server binary not found (apt-get install redis-server) - Redis backend tests skipped")
    srv = RedisProc(tmp_path_factory.mktemp("redis")).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def reference_cache():
    """renderer.render of a scene, cached by canonical JSON (the bit-exact expectation)."""
    from renderer.assets import AssetResolver
    from renderer.render import render
    from renderer.scene import canonical_json, parse_scene

    cache: dict[str, object] = {}

    def ref(scene: dict):
        sc = parse_scene(scene)
        key = canonical_json(sc)
        if key not in cache:
            cache[key] = render(sc, AssetResolver(), tile_size=64)
        return cache[key]

    return ref
