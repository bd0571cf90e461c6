"""The first page in a real browser (Debian's chromium through Playwright): sign-in with a key for
an HttpOnly cookie, the cell's state, the links, and a use-case report opened from it."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.app.live import live_server

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    playwright = pytest.importorskip("playwright.sync_api")
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    with playwright.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, str]]]:
    with live_server(Path(tmp_path_factory.mktemp("front"))) as s:
        yield s


def _sign_in(page, base: str, key: str) -> None:
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    page.fill("#key", key)
    page.click("#signin button[type=submit]")
    page.wait_for_selector("#state td:text('mode')", timeout=10000)


def test_the_page_asks_for_a_key_then_shows_the_cell(browser, server) -> None:
    base, keys = server
    page = browser.new_page()
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    assert "sign in" in page.inner_text("#state")
    page.fill("#key", "pc_not-a-key")
    page.click("#signin button[type=submit]")
    page.wait_for_function("document.getElementById('signin-msg').textContent.length > 0")
    assert page.is_visible("#signin")  # still signed out
    _sign_in(page, base, keys["viewer"])
    state = page.inner_text("#state")
    assert "mode" in state and "idle" in state
    assert page.get_attribute("a[href='/docs']", "href") == "/docs"
    # The session cookie is HttpOnly: the page's scripts cannot read it.
    assert page.evaluate("document.cookie") == ""
    assert any(c["httpOnly"] for c in page.context.cookies())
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
    page = browser.new_page()
    _sign_in(page, base, keys["viewer"])
    link = page.wait_for_selector("#reports a[href$='report.html']", timeout=15000)
    assert f"{st['checks_passed']} of {st['checks_total']} checks hold" in page.inner_text(
        "#reports"
    )
    link.click()
    page.wait_for_load_state("load")
    assert page.title() == "polishcell use-case report"
    widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert len(widths) == len(st["files"]) - 3 and all(w > 0 for w in widths), widths
    assert "FAIL" not in page.inner_text("body")
    page.close()
