"""The operator console in a real browser (Debian's chromium through Playwright) against a real
server with the simulated cell: sign-in, the status bar, every view, and a use-case report opened
from it. No console errors: every page records its console errors, uncaught exceptions and the
answers of 400 and above it got, and a test fails on any it did not provoke on purpose."""

from __future__ import annotations

import shutil
import time
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.app.live import live_server

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    playwright = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    with playwright.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, str]]]:
    with live_server(Path(tmp_path_factory.mktemp("front"))) as s:
        yield s


@dataclass
class Watched:
    """A page and what went wrong on it."""

    page: Any
    errors: list[str] = field(default_factory=list)
    failed: list[tuple[int, str]] = field(default_factory=list)

    def check(self, allowed: Collection[tuple[int, str]] = ()) -> None:
        # The browser logs "Failed to load resource" for every answer >= 400: those are judged
        # by the answers themselves, against what the test provoked on purpose.
        errors = [e for e in self.errors if "Failed to load resource" not in e]
        assert errors == [], errors
        unexpected = [f for f in self.failed if f not in allowed]
        assert unexpected == [], unexpected


def open_page(browser: Any, width: int = 1280, height: int = 800) -> Watched:
    page = browser.new_page(viewport={"width": width, "height": height})
    w = Watched(page)
    page.on("console", lambda m: w.errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: w.errors.append(f"uncaught: {e}"))

    def response(r: Any) -> None:
        if r.status >= 400:
            w.failed.append((r.status, r.url.split("?")[0].split("//", 1)[1].split("/", 1)[1]))

    page.on("response", response)
    return w


def sign_in(page: Any, base: str, key: str) -> None:
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    page.fill("#key", key)
    page.click("#signin button[type=submit]")
    page.wait_for_selector("#app", state="visible", timeout=10000)
    page.wait_for_function("document.getElementById('mode').textContent !== '—'", timeout=10000)


def test_the_page_asks_for_a_key_then_shows_the_cell(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    assert not page.is_visible("#app")
    page.fill("#key", "pc_not-a-key")
    page.click("#signin button[type=submit]")
    page.wait_for_function("document.getElementById('signin-msg').textContent.length > 0")
    assert "unknown or revoked API key" in page.inner_text("#signin-msg")
    assert page.is_visible("#signin")  # still signed out
    sign_in(page, base, keys["viewer"])
    assert page.inner_text("#mode") == "IDLE"
    assert page.inner_text("#role") == "signed in as viewer"
    # A viewer may stop the cell but not start anything: the controls say why.
    assert page.is_enabled("#stop")
    assert page.is_disabled("#demo-start")
    assert "needs the operator role; you are viewer" in page.inner_text("#why-f-demo")
    assert page.get_attribute("a[href='/docs']", "href") == "/docs"
    # The session cookie is HttpOnly: the page's scripts cannot read it.
    assert page.evaluate("document.cookie") == ""
    assert any(c["httpOnly"] for c in page.context.cookies())
    w.check({(401, "api/v1/session")})
    page.close()


def test_a_completed_report_opens_from_the_page_with_its_figures(browser, server) -> None:
    base, keys = server
    eng = {"X-API-Key": keys["engineer"]}
    job = httpx.post(f"{base}/api/v1/usecase-reports", headers=eng, json={"quick": True}).json()
    deadline = time.monotonic() + 400
    while time.monotonic() < deadline:
        st = httpx.get(f"{base}/api/v1/usecase-reports/{job['id']}", headers=eng).json()
        if st["status"] not in ("queued", "running"):
            break
        time.sleep(1.0)
    assert st["status"] == "completed", st
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["viewer"])
    page.click(".tab[data-view=reports]")
    link = page.wait_for_selector("#reports a[href$='report.html']", timeout=15000)
    assert f"{st['checks_passed']} of {st['checks_total']} checks hold" in page.inner_text(
        "#reports"
    )
    w.check()
    link.click()
    page.wait_for_load_state("load")
    assert page.title() == "polishcell use-case report"
    widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert len(widths) == len(st["files"]) - 3 and all(w > 0 for w in widths), widths
    assert "FAIL" not in page.inner_text("body")
    page.close()
