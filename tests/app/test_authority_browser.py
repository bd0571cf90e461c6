"""Control authority in the console, in two real browsers against `polishcell serve` as its own
process: the cell's own screen (Chromium on 127.0.0.1, a local station) and a browser elsewhere
(the same Chromium through a forwarder whose connections to the server come from 127.0.0.2, so
the server sees another address: Remote). Signing in by name and PIN at the station and by key
elsewhere, the hand-over between them on the status bar's own row, the console's lock with the
STOP still at hand, and the STOP on the sign-in view of a station. Screenshots go to artifacts/.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.db import make_engine
from app.services.auth import create_key
from app.tables import Role
from tests.app.server_proc import ServerProcess, server_process
from tests.app.test_frontend import (  # the browser as the console's own tests launch it
    ARTIFACTS,
    SHOT_MS,
    STOP_ON_TOP,
    Watched,
    box,
    browser,
    open_page,  # a page in a context of its own: its own cookies, as another screen has
    overlaps,
)
from tests.app.waits import wait_mode

__all__ = ["browser"]  # a fixture: used by name

pytestmark = pytest.mark.timeout(600)

HERE = "127.0.0.1"  # the cell PC's own kiosk browser: the local station
ELSEWHERE = "127.0.0.2"  # where the forwarder's connections to the server come from
OPERATOR, PIN = "A. Operator", "2468"
REMOTE = "B. Remote"  # a person with a key and no PIN, in a browser elsewhere
SIZE = {"width": 1280, "height": 800}


def _people(srv: ServerProcess) -> str:
    """A. Operator with a PIN (the station's person) and B. Remote's key (an operator's)."""
    engine = make_engine(srv.db_url)
    try:
        create_key(engine, Role.OPERATOR, OPERATOR, pin=PIN)
        return create_key(engine, Role.OPERATOR, REMOTE)
    finally:
        engine.dispose()


@dataclass
class Cell:
    srv: ServerProcess
    remote_key: str
    far: str  # the forwarder's base URL: the server as a browser elsewhere reaches it

    @property
    def here(self) -> str:
        return self.srv.base

    def api(self) -> httpx.Client:
        return httpx.Client(base_url=self.srv.base, headers=self.srv.keys["admin"], timeout=60)


def _pump(src: socket.socket, dst: socket.socket) -> None:
    """Bytes from src to dst until src ends; then dst hears the end (the other way goes on)."""
    try:
        while data := src.recv(65536):
            dst.sendall(data)
        dst.shutdown(socket.SHUT_WR)
    except OSError:
        for s in (src, dst):
            with suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)


@contextmanager
def forwarder(upstream_port: int, source: str = ELSEWHERE) -> Iterator[str]:
    """A TCP forwarder on 127.0.0.1 whose connections to the server on `upstream_port` leave
    from `source`: the server sees a browser elsewhere. Yields its base URL."""
    listener = socket.create_server((HERE, 0))
    listener.settimeout(0.25)  # so that the accepting thread sees the end
    port = listener.getsockname()[1]
    done = threading.Event()
    open_sockets: list[socket.socket] = []

    def accept() -> None:
        while not done.is_set():
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.settimeout(None)
            try:
                up = socket.create_connection(
                    (HERE, upstream_port), timeout=30, source_address=(source, 0)
                )
            except OSError:
                client.close()
                continue
            up.settimeout(None)
            open_sockets.extend((client, up))
            for a, b in ((client, up), (up, client)):
                threading.Thread(target=_pump, args=(a, b), daemon=True).start()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield f"http://{HERE}:{port}"
    finally:
        done.set()
        thread.join(30)
        listener.close()
        for s in open_sockets:
            s.close()


@contextmanager
def cell_with(tmp: Path, **env: str) -> Iterator[Cell]:
    with server_process(tmp, pacing="headless", POLISHCELL_LOCAL_STATIONS=HERE, **env) as srv:
        remote_key = _people(srv)
        port = int(srv.base.rsplit(":", 1)[1])
        with forwarder(port) as far:
            yield Cell(srv, remote_key, far)


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    with cell_with(Path(tmp_path_factory.mktemp("authority"))) as c:
        yield c


def close(w: Watched) -> None:
    w.page.context.close()


def shot(page: Any, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / f"{name}-{SIZE['width']}x{SIZE['height']}.png"
    page.screenshot(path=str(path), timeout=SHOT_MS, animations="disabled")
    return path


def text_is(page: Any, el: str, want: str) -> None:
    page.wait_for_function(
        "([el, want]) => document.getElementById(el).textContent === want", arg=[el, want]
    )


def text_has(page: Any, el: str, part: str) -> None:
    page.wait_for_function(
        "([el, part]) => document.getElementById(el).textContent.includes(part)", arg=[el, part]
    )


def sign_in_view(page: Any, base: str) -> None:
    """The sign-in view, once it has asked the server where this browser is."""
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    page.wait_for_function("document.getElementById('signin-where').textContent.includes('.')")
    page.wait_for_function(
        "(t => t.includes('local station') || t.includes('is Remote'))"
        "(document.getElementById('signin-where').textContent)"
    )


def in_app(page: Any) -> None:
    page.wait_for_selector("#app", state="visible")
    page.wait_for_function("document.getElementById('mode').textContent !== '—'")
    page.wait_for_function("document.getElementById('control').textContent !== '—'")


def pin_sign_in(page: Any, base: str, name: str = OPERATOR, pin: str = PIN) -> None:
    sign_in_view(page, base)
    page.wait_for_selector("#signin-person", state="visible")
    page.fill("#signin-name", name)
    page.fill("#signin-pin", pin)
    page.click("#signin-person button[type=submit]")
    in_app(page)


def key_sign_in(page: Any, base: str, key: str) -> None:
    sign_in_view(page, base)
    page.fill("#key", key)
    page.click("#signin button[type=submit]")
    in_app(page)


def take_control_here(page: Any) -> None:
    if page.inner_text("#control") != "Local":
        text_is(page, "take-control", "Take control")
        page.click("#take-control")
    text_is(page, "control", "Local")


def test_the_station_signs_in_by_name_and_pin_and_elsewhere_only_by_key(browser, cell) -> None:
    # The server sees the forwarder's connections from elsewhere: not a local station.
    with httpx.Client(base_url=cell.far, timeout=60) as far:
        where = far.get("/api/v1/station").json()
    assert where == {
        "address": ELSEWHERE,
        "listed": False,
        "token_required": False,
        "station": None,
    }, where
    local = open_page(browser)
    page = local.page
    sign_in_view(page, cell.here)
    # At the station: name and PIN first, the key below it, and the STOP.
    assert page.is_visible("#signin-person") and page.is_visible("#signin")
    assert page.inner_text("#signin-key-head") == "or sign in with an API key"
    assert page.is_enabled("#signin-stop") and "software protective stop" in page.inner_text(
        "#signin-stop-box"
    )
    assert not page.is_visible("#station-form")
    name_y = box(page, "#signin-name")["y"]
    assert name_y < box(page, "#key")["y"], "the PIN form comes first"
    # A wrong PIN: the server's own words, and still signed out.
    page.fill("#signin-name", OPERATOR)
    page.fill("#signin-pin", "1111")
    page.click("#signin-person button[type=submit]")
    text_has(page, "signin-msg", "unknown name or wrong PIN")
    assert page.is_visible("#signin-view") and not page.is_visible("#app")
    pin_sign_in(page, cell.here)
    text_is(page, "role", f"{OPERATOR} · operator · Local (station {HERE})")
    # Never cut off: the whole text shows (it wraps if it must).
    assert page.evaluate("(e => e.scrollWidth <= e.clientWidth)(document.getElementById('role'))")

    remote = open_page(browser)
    rpage = remote.page
    sign_in_view(rpage, cell.far)
    assert rpage.is_visible("#signin")
    for hidden in ("#signin-person", "#signin-stop", "#station-form", "#signin-key-head"):
        assert not rpage.is_visible(hidden), hidden
    assert "(127.0.0.2) is Remote" in rpage.inner_text("#signin-where")
    key_sign_in(rpage, cell.far, cell.remote_key)
    text_is(rpage, "role", f"{REMOTE} · operator · Remote")

    local.check({(401, "api/v1/session")})  # the wrong PIN
    # Sign out ends the session on the server, and the station's sign-in view is back, with no
    # message (a read the page had under way may still come back 401: that is all it may get).
    before = len(local.failed)
    page.click("#sign-out")
    page.wait_for_selector("#signin-person", state="visible")
    assert not page.is_visible("#app")
    assert page.evaluate("fetch('/api/v1/session').then(r => r.status)") == 401
    assert page.evaluate("localStorage.getItem('polishcell.role')") is None
    assert page.inner_text("#signin-msg") == ""
    assert {status for status, _ in local.failed[before:]} == {401}, local.failed[before:]
    del local.failed[before:]
    local.check({(401, "api/v1/session")})
    remote.check()
    close(local)
    close(remote)


def test_remote_asks_local_accepts_on_the_status_bar_and_takes_it_back(browser, cell) -> None:
    local = open_page(browser)
    page = local.page
    pin_sign_in(page, cell.here)
    take_control_here(page)
    text_is(page, "control-by", f"by {OPERATOR}")
    text_is(page, "take-control", "Give to Remote")
    remote = open_page(browser)
    rpage = remote.page
    key_sign_in(rpage, cell.far, cell.remote_key)
    text_is(rpage, "control", "Local")
    text_is(rpage, "take-control", "Ask for control")
    text_is(page, "handover-text", "no request for control open")
    # Where things are before a request: none of them may move when it comes. (Taking control's
    # confirmation fades from the status bar first: it has a row of its own while shown.)
    text_is(page, "status-msg", "")
    watched = ["#stop", "#take-control", ".tab[data-view=operate]", "#demo-start", "#sign-out"]
    before = {s: box(page, s) for s in watched}

    rpage.click("#take-control")
    text_is(rpage, "take-control", "Withdraw request")
    text_is(rpage, "handover-text", "waiting for Local to answer your request")
    shot(rpage, "authority-remote-waiting")
    page.wait_for_selector("#handover-accept", state="visible")
    banner = page.inner_text("#handover-text")
    assert re.fullmatch(rf"{REMOTE} asks for control \(since \d\d:\d\d:\d\d\)", banner), banner
    assert page.is_enabled("#handover-accept") and page.is_enabled("#handover-decline")
    assert page.get_attribute("#handover-banner", "role") == "status"
    shot(page, "authority-handover-banner")  # before the checks: a failure shows in it
    after = {s: box(page, s) for s in watched}
    assert after == before, "the banner moved what is under a finger"
    for b in ("#handover-banner", "#handover-accept", "#handover-decline"):
        assert not overlaps(box(page, b), box(page, "#stop")), b
    assert page.evaluate(STOP_ON_TOP, "stop")
    assert page.evaluate("document.documentElement.scrollWidth") <= SIZE["width"]

    # Declined first: Local keeps control and the request is gone on both screens.
    page.click("#handover-decline")
    text_is(page, "handover-text", "no request for control open")
    text_is(rpage, "take-control", "Ask for control")
    assert page.inner_text("#control") == "Local"
    # Asked again and withdrawn by Remote itself.
    rpage.click("#take-control")
    page.wait_for_selector("#handover-accept", state="visible")
    rpage.click("#take-control")
    page.wait_for_selector("#handover-accept", state="hidden")
    text_is(rpage, "handover-text", "no request for control open")
    # Asked and accepted: Remote has control, on both screens and in the server.
    rpage.click("#take-control")
    page.wait_for_selector("#handover-accept", state="visible")
    page.click("#handover-accept")
    text_is(page, "control", "Remote")
    text_is(rpage, "control", "Remote")
    text_is(rpage, "take-control", "Give to Local")
    text_is(page, "take-control", "Take control")
    text_is(page, "handover-text", "no request for control open")
    with cell.api() as api:
        state = api.get("/api/v1/control").json()
    assert state["location"] == "remote" and state["changed_by"] == OPERATOR, state
    assert state["request"] is None
    # The cell's screen takes it back at once.
    page.click("#take-control")
    text_is(page, "control", "Local")
    text_is(rpage, "control", "Local")
    text_is(rpage, "take-control", "Ask for control")
    with cell.api() as api:
        state = api.get("/api/v1/control").json()
    assert state["location"] == "local" and state["changed_by"] == OPERATOR, state
    local.check()
    remote.check()
    close(local)
    close(remote)


def test_signed_out_at_the_station_the_sign_in_view_s_stop_latches(browser, cell) -> None:
    w = open_page(browser)
    page = w.page
    sign_in_view(page, cell.here)
    page.wait_for_selector("#signin-stop", state="visible")
    assert page.evaluate(STOP_ON_TOP, "signin-stop")
    # The same look as the status bar's STOP.
    looks = page.evaluate(
        """(() => {
        const s = getComputedStyle(document.getElementById('signin-stop'));
        return [s.backgroundColor, s.width, s.minHeight];
      })()"""
    )
    assert looks[1] == "240px" and looks[2] == "88px", looks
    assert page.evaluate("document.documentElement.scrollWidth") <= SIZE["width"]
    # The whole view on one screen, down to the key's button.
    last = box(page, "#signin button[type=submit]")
    assert last["y"] + last["height"] <= SIZE["height"], last
    shot(page, "authority-signin-station")
    with cell.api() as api:
        wait_mode(api, {}, "idle", timeout_s=120)
        page.click("#signin-stop")
        cell_now = wait_mode(api, {}, "fault", timeout_s=120)
        assert cell_now["tripped"], cell_now
    text_has(page, "signin-stop-msg", "protective stop latched by nobody signed in")
    assert page.is_visible("#signin-view") and not page.is_visible("#app")
    # Reset from the station (a Local session that takes control), for the tests after this one.
    with httpx.Client(base_url=cell.here, timeout=60) as screen:
        r = screen.post("/api/v1/session", json={"name": OPERATOR, "pin": PIN})
        assert r.status_code == 200, r.text
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        assert screen.post("/api/v1/safety/reset").status_code == 200
    w.check()
    close(w)


@pytest.fixture
def quick_lock(tmp_path: Path) -> Iterator[Cell]:
    """A cell whose console locks after 3 s without use."""
    with cell_with(tmp_path, POLISHCELL_CONSOLE_LOCK_S="3") as c:
        yield c


# The lock bar's and the STOP's places, read at one moment: None while the bar is not shown.
LOCKED_LAYOUT = """(() => {
  const bar = document.getElementById('lock-bar');
  if (bar.hidden) return null;
  const r = (id) => { const b = document.getElementById(id).getBoundingClientRect();
    return {x: b.x, y: b.y, width: b.width, height: b.height}; };
  return {bar: r('lock-bar'), stop: r('stop')};
})()"""
UNLOCKED_STOP = """(() => {
  if (!document.getElementById('lock-bar').hidden) return null;
  const b = document.getElementById('stop').getBoundingClientRect();
  return {x: b.x, y: b.y, width: b.width, height: b.height};
})()"""


def test_the_console_locks_the_stop_still_latches_and_the_pin_unlocks(browser, quick_lock) -> None:
    cell = quick_lock
    w = open_page(browser)
    page = w.page
    pin_sign_in(page, cell.here)
    # Nobody touches the screen: it locks, as a bar of its own under the STOP.
    locked = page.wait_for_function(LOCKED_LAYOUT).json_value()
    assert page.inner_text("#lock-what") == "Locked after 3 s without use"
    assert page.is_visible("#unlock-pin") and page.is_visible("#unlock")
    assert not page.is_visible("#lock-sign-in")
    assert not overlaps(locked["bar"], locked["stop"])
    assert locked["bar"]["y"] >= locked["stop"]["y"] + locked["stop"]["height"]
    assert page.is_enabled("#stop") and page.evaluate(STOP_ON_TOP, "stop")
    assert page.evaluate("document.documentElement.scrollWidth") <= SIZE["width"]
    shot(page, "authority-lock-bar")
    # A command is refused in the server's words; the STOP is not.
    page.click("#take-control")
    text_has(page, "status-msg", "locked after")
    with cell.api() as api:
        wait_mode(api, {}, "idle", timeout_s=120)
        page.click("#stop")
        text_has(page, "status-msg", f"protective stop latched by {OPERATOR}")
        assert wait_mode(api, {}, "fault", timeout_s=120)["tripped"]
    assert page.is_visible("#lock-bar")
    # A wrong PIN is refused in the server's words; the right one unlocks.
    page.fill("#unlock-pin", "1111")
    page.click("#unlock")
    text_has(page, "unlock-msg", "wrong PIN")
    assert page.is_visible("#lock-bar")
    page.fill("#unlock-pin", PIN)
    with page.expect_response(lambda r: r.url.endswith("/api/v1/session/unlock")) as unlocked:
        page.click("#unlock")
    assert unlocked.value.status == 200
    stop_after = page.wait_for_function(UNLOCKED_STOP).json_value()
    # Where it is (its height follows the status bar's first row, which the latched stop's
    # reason may make taller).
    place = ("x", "y", "width")
    assert {k: stop_after[k] for k in place} == {k: locked["stop"][k] for k in place}, (
        "the STOP moved with the lock bar"
    )
    text_has(page, "status-msg", f"unlocked: {OPERATOR}")
    w.check(
        {
            (401, "api/v1/control"),  # the command refused while locked
            (401, "api/v1/session/unlock"),  # the wrong PIN
            # A socket's ticket asked for after the lock (a busy machine's start can outlast
            # 3 s): refused as a command, it is asked again once unlocked.
            (401, "api/v1/ws-ticket"),
        }
    )
    close(w)

    # A key's session at the station locks too, and offers to sign in again (it has no PIN).
    k = open_page(browser)
    kpage = k.page
    key_sign_in(kpage, cell.here, cell.srv.keys["operator"]["X-API-Key"])
    kpage.wait_for_selector("#lock-bar", state="visible")
    assert kpage.is_visible("#lock-sign-in") and not kpage.is_visible("#unlock-pin")
    kpage.click("#lock-sign-in")
    kpage.wait_for_selector("#signin-view", state="visible")
    text_has(kpage, "signin-msg", "sign in again")
    k.check({(401, "api/v1/ws-ticket")})
    close(k)


def test_a_station_that_needs_its_token_registers_first(browser, tmp_path: Path) -> None:
    """With station tokens required, the station's browser registers with the token that
    `polishcell stations add` printed before its people sign in by PIN."""
    with cell_with(tmp_path, POLISHCELL_STATION_TOKENS="always") as cell:
        add = subprocess.run(
            [sys.executable, "-m", "app.cli", "stations", "add", "kiosk 1"],
            env={"POLISHCELL_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert add.returncode == 0, add.stderr
        token = add.stdout.strip()
        w = open_page(browser)
        page = w.page
        page.goto(f"{cell.here}/")
        page.wait_for_selector("#station-form", state="visible")
        # Registering first, the key below it; no PIN form and no STOP before the token.
        assert box(page, "#station-token")["y"] < box(page, "#key")["y"]
        assert not page.is_visible("#signin-person") and not page.is_visible("#signin-stop")
        assert page.inner_text("#signin-key-head") == "or sign in with an API key"
        page.fill("#station-token", "st_wrong")
        page.click("#station-form button[type=submit]")
        text_has(page, "signin-msg", "unknown or revoked station token")
        page.fill("#station-token", token)
        page.click("#station-form button[type=submit]")
        page.wait_for_selector("#signin-person", state="visible")
        text_has(page, "signin-msg", "registered as the local station kiosk 1")
        assert not page.is_visible("#station-form") and page.is_visible("#signin-stop")
        assert any(
            c["name"] == "polishcell_station" and c["httpOnly"] for c in page.context.cookies()
        )
        pin_sign_in(page, cell.here)
        text_is(page, "role", f"{OPERATOR} · operator · Local (kiosk 1)")
        w.check({(401, "api/v1/station")})
        close(w)
