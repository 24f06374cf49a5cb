"""Fixtures for the browser tests: a real `tessera serve` and headless Debian Chromium via Playwright.

The tests skip (with the reason) only when /usr/bin/chromium or the playwright package is missing;
CI (.ci/run) installs chromium, so there they run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "service"))

from svc_helpers import ServerProc, tiny_scene  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Slow tiles down so mid-job states (tiles in flight, a reload half-way) can be observed.
TILE_DELAY = "0.35"
# ... and make each tile's work a whole batch, as it is for a tile that really takes that long: workers then
# stream such a job tile by tile (a job with less work than one batch is rendered in two halves).
BATCH_SAMPLES = "64"
# A job with this name makes its worker exit (the supervisor restarts it): a failed job for the UI.
CRASH_NAME = "crash-me"


def small_scene(width: int = 64, height: int = 48) -> dict:
    return tiny_scene(width, height)


@pytest.fixture(scope="session")
def web_out(output_dir) -> Path:
    d = output_dir / "web"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    if not CHROMIUM.exists():
        pytest.skip("browser tests need Debian's chromium at /usr/bin/chromium (apt-get install -y chromium)")
    s = ServerProc(tmp_path_factory.mktemp("webdata"), workers=2,
                   env={"TESSERA_TEST_TILE_DELAY": TILE_DELAY, "TESSERA_DEFAULT_TILE_SIZE": "16",
                        "TESSERA_BATCH_SAMPLES": BATCH_SAMPLES,
                        "TESSERA_TEST_CRASH_ON_SCENE_NAME": CRASH_NAME})
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="session")
def browser(server):
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")
    pw = sync_api.sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
    except Exception as exc:  # pragma: no cover - broken chromium install
        pw.stop()
        pytest.skip(f"cannot start /usr/bin/chromium: {exc}")
    yield b
    b.close()
    pw.stop()


class Page:
    """A page plus the checks every test wants: no console errors, no requests off 127.0.0.1."""

    def __init__(self, page, base: str):
        self.page = page
        self.base = base
        self.errors: list[str] = []
        self.external: list[str] = []
        page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on("request", self._request)

    def _request(self, req):
        url = req.url
        if not (url.startswith(self.base) or url.startswith(self.base.replace("http", "ws"))
                or url.startswith("data:") or url.startswith("blob:") or url == "about:blank"):
            self.external.append(url)

    def goto(self, path: str):
        self.page.goto(self.base + path)
        return self.page


@pytest.fixture
def page_factory(browser, server):
    contexts = []

    def make(width: int = 1360, height: int = 900, **kw) -> Page:
        ctx = browser.new_context(viewport={"width": width, "height": height}, **kw)
        contexts.append(ctx)
        p = ctx.new_page()
        p.set_default_timeout(30_000)
        return Page(p, server.url)

    yield make
    for c in contexts:
        c.close()


@pytest.fixture
def page(page_factory) -> Page:
    return page_factory()
