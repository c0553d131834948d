"""Headless Chromium (Debian's /usr/bin/chromium) driven by Playwright; never `playwright install`."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from iiwa_comanip.timescale import scaled

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--autoplay-policy=no-user-gesture-required"]
#: screenshots for a person to look at (never committed); set IIWA_COMANIP_SHOTS to change
SHOTS = Path(os.environ.get("IIWA_COMANIP_SHOTS", "/tmp/iiwa-comanip-e2e"))
#: set to docs/img to refresh the screenshots the README shows (tests/e2e/test_ui_screens.py takes them)
DOC_SHOTS = os.environ.get("IIWA_COMANIP_DOC_SHOTS", "")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.e2e)
            if not CHROMIUM.exists():
                item.add_marker(pytest.mark.skip(
                    reason="/usr/bin/chromium is missing (apt-get install chromium; tools/setup --all does it)"))


class ScaledBrowser:
    """The launched browser; every context it makes waits ``scaled(30 s)`` by default (playwright's 30 s
    times the machine-speed factor, ``iiwa_comanip.timescale``) for anything without its own timeout."""

    def __init__(self, browser) -> None:
        self._browser = browser

    def new_context(self, **kwargs):
        ctx = self._browser.new_context(**kwargs)
        ctx.set_default_timeout(scaled(30_000))   # [ms]
        return ctx

    def __getattr__(self, name: str):
        return getattr(self._browser, name)


@pytest.fixture(scope="package")
def browser():
    """Package scope: Playwright's sync API keeps an event loop running in the main thread while it is
    open, so after tests/e2e (``pytest tests`` runs it first) every ``asyncio.run`` of a later test
    failed ("cannot be called from a running event loop")."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield ScaledBrowser(b)
        b.close()


@pytest.fixture
def page(browser):
    ctx = browser.new_context(viewport={"width": 1024, "height": 768})
    pg = ctx.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.js_errors = errors  # type: ignore[attr-defined]
    yield pg
    ctx.close()
    assert errors == [], f"JavaScript errors on the page: {errors}"


def shot(page, name: str, doc: bool = False) -> Path:
    """A screenshot under SHOTS; with ``doc``, also under DOC_SHOTS when that is set (the README's)."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    page.screenshot(path=str(path))
    if doc and DOC_SHOTS:
        Path(DOC_SHOTS).mkdir(parents=True, exist_ok=True)
        (Path(DOC_SHOTS) / f"{name}.png").write_bytes(path.read_bytes())
    return path
