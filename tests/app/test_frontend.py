"""The operator console in a real browser (Debian's chromium through Playwright) against a real
server with the simulated cell: sign-in, the status bar, every view, and a use-case report opened
from it. No console errors: every page records its console errors, uncaught exceptions and the
answers of 400 and above it got, and a test fails on any it did not provoke on purpose."""

from __future__ import annotations

import re
import shutil
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.app import waits
from tests.app.live import free_port, hand_to_remote, live_server
from tests.app.waits import STOPPED, wait_mode, wait_status

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
# WebGL (the 3D view) through SwiftShader; the page itself composited in software. Compositing
# through SwiftShader too costs the GPU process a good part of a core for every frame of a page
# that repaints, and a screenshot waits for such a frame: on a busy machine it took many seconds.
ARGS = [
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-gpu-compositing",
]
# Generous on purpose: a machine kept busy by other work is several times slower, and every wait
# here is on a condition, so a long limit costs nothing where the condition comes quickly.
WAIT_MS = 90_000
SHOT_MS = 180_000  # a screenshot of the 3D view waits for a frame drawn in software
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
    with live_server(Path(tmp_path_factory.mktemp("front")), viewer_port=free_port()) as s:
        yield s


def api(base: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=base, headers={"X-API-Key": key}, timeout=60)


def poll(
    fetch: Callable[[], dict], done: Callable[[dict], bool], timeout_s: float, what: str
) -> dict:
    """fetch() again, every 0.25 s, until done(answer) holds (the shared wait's order of
    arguments as these tests call it)."""
    return waits.poll(fetch, done, what, timeout_s, every_s=0.25)


def ended(job: dict) -> bool:
    """A training run or report job that is no longer queued or running."""
    return job["status"] not in ("queued", "running")


def after_cell_time(client: httpx.Client, dt_s: float) -> dict:
    """The cell once its clock has run `dt_s` simulated seconds past now (every tick up to then is
    recorded), or once no run is active any more."""
    t0 = client.get("/api/v1/cell").json()["t_s"]
    return poll(
        lambda: client.get("/api/v1/cell").json(),
        lambda c: c["t_s"] >= t0 + dt_s or c["active_run"] is None,
        120,
        f"the cell's clock did not pass t = {t0 + dt_s:.2f} s",
    )


def shot(page: Any, path: Path, **kw: Any) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(path), timeout=SHOT_MS, animations="disabled", **kw)


@pytest.fixture(scope="module")
def model(server) -> int:
    """A small model trained through the API (three expert demonstrations, 40 epochs), active
    for the whiteboard. The MES does it: Remote takes control first."""
    base, keys = server
    with api(base, keys["operator"]) as op, api(base, keys["engineer"]) as eng:
        hand_to_remote(base, keys["operator"])
        wait_mode(op, {}, "idle", timeout_s=60)
        run_ids = []
        for seed in (1, 2, 3):
            body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 2}
            body["seed"] = seed
            r = op.post("/api/v1/demonstrations", json=body)
            assert r.status_code == 201, r.text
            assert wait_status(op, r.json()["id"], {}, timeout_s=180)["status"] == "completed"
            run_ids.append(r.json()["id"])
        r = eng.post("/api/v1/training-runs", json={"run_ids": run_ids, "epochs": 40})
        assert r.status_code == 202, r.text
        tr = poll(
            lambda: eng.get(f"/api/v1/training-runs/{r.json()['id']}").json(),
            ended,
            300,
            "the training run has not ended",
        )
        assert tr["status"] == "completed", tr
        r = eng.post(f"/api/v1/models/{tr['model_id']}/activate", json={"surface": "whiteboard"})
        assert r.status_code == 200, r.text
        return int(tr["model_id"])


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
    page.set_default_timeout(WAIT_MS)
    page.set_default_navigation_timeout(WAIT_MS)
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
    page.wait_for_selector("#app", state="visible")
    page.wait_for_function("document.getElementById('mode').textContent !== '—'")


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
    # Who is signed in: the key's name, its role, and Local (the browser is on the cell's PC).
    me = "viewer · viewer · Local (station 127.0.0.1)"
    page.wait_for_function(f"document.getElementById('role').textContent === '{me}'")
    # The limit lines come from the server's safety limits, and the notes name the route.
    # (The fallback's note names the route too, "defaults until GET ... answers": wait for the
    # answer itself.)
    page.wait_for_function(
        "(t => t.includes('GET /api/v1/safety/limits') && !t.includes('until'))"
        "(document.getElementById('plot-fenvn').textContent)"
    )
    for plot, limit in (("#plot-fenvn", "limit 80 N"), ("#plot-speed", "limit 0.2 m/s")):
        text = page.inner_text(plot)
        assert limit in text and "GET /api/v1/safety/limits" in text, text
    assert "until" not in page.inner_text("#plot-fenvn")
    # A viewer may stop the cell but not start anything: the controls say why.
    assert page.is_enabled("#stop")
    assert page.is_disabled("#demo-start")
    assert "needs the operator role; you are viewer" in page.inner_text("#why-f-demo")
    assert page.get_attribute("a[href='/docs']", "href") == "/docs"
    # A document opens in a new tab: the console, with its STOP, stays where it is.
    assert page.get_attribute("a[href='/docs']", "target") == "_blank"
    assert page.get_attribute("a[href='/docs']", "rel") == "noopener"
    # The session cookie is HttpOnly: the page's scripts cannot read it.
    assert page.evaluate("document.cookie") == ""
    assert any(c["httpOnly"] for c in page.context.cookies())
    # The role is the server's (GET /api/v1/session), not what the browser remembers.
    page.evaluate("localStorage.setItem('polishcell.role', 'admin')")
    page.reload()
    page.wait_for_selector("#app", state="visible")
    page.wait_for_function(f"document.getElementById('role').textContent === '{me}'")
    assert page.evaluate("localStorage.getItem('polishcell.role')") == "viewer"
    assert page.is_disabled("#demo-start")
    w.check({(401, "api/v1/session")})
    page.close()


def operator_at_the_cell(browser: Any, base: str, key: str) -> Watched:
    """A page signed in at the cell's screen that holds control, with no stop latched."""
    w = open_page(browser)
    sign_in(w.page, base, key)
    take_control(w.page)
    reset_from_page(w.page)
    return w


def take_control(page: Any) -> None:
    """This screen takes control (Local), as an operator does before starting anything."""
    page.wait_for_function("document.getElementById('control').textContent !== '—'")
    if page.inner_text("#control") != "Local":
        page.click("#take-control")
        page.wait_for_function("document.getElementById('control').textContent === 'Local'")


def console(page: Any, expr: str) -> Any:
    return page.evaluate(f"(() => {{ const c = window.__console; return {expr}; }})()")


def box(page: Any, selector: str) -> dict[str, float]:
    b = page.locator(selector).bounding_box()
    assert b is not None, f"{selector} is not shown"
    return b


def overlaps(a: dict[str, float], b: dict[str, float]) -> bool:
    return not (
        a["x"] + a["width"] <= b["x"]
        or b["x"] + b["width"] <= a["x"]
        or a["y"] + a["height"] <= b["y"]
        or b["y"] + b["height"] <= a["y"]
    )


# The STOP is what a finger meets at its centre: nothing covers it.
STOP_ON_TOP = """(id => {
  const r = document.getElementById(id).getBoundingClientRect();
  const at = document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2);
  return Boolean(at && at.closest('#' + id));
})"""

# The 3D view's frame holds no viser document: it was unloaded (about:blank).
VIEWER_UNLOADED = """(() => {
  const f = document.getElementById('viewer-frame');
  const d = f.contentDocument;
  return f.getAttribute('src') === 'about:blank' && (!d || d.location.href === 'about:blank');
})()"""


# Every trend chart drawn at its present size (a column per pixel of its plot), with ticks in it.
TRENDS_DRAWN = """(() => {
  const tr = window.__console.trends;
  const w = Math.max(200, tr.root.clientWidth - 14);
  return tr.charts.length > 0 && tr.charts.every(
    (t) => t.u.width === w && t.env && t.env.x.length === t.bins && t.env.ticks > 0);
})()"""


def test_a_lost_telemetry_socket_shows_and_reconnects_with_a_fresh_ticket(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    tickets: list[str] = []

    def request(r: Any) -> None:
        if r.method == "POST" and r.url.endswith("/api/v1/ws-ticket"):
            tickets.append(r.url)

    page.on("request", request)
    sign_in(page, base, keys["viewer"])
    live = "document.getElementById('connection').textContent === 'live'"
    page.wait_for_function(live)
    # Frames stream while the cell moves (an idle headless cell does not tick): the MES starts a
    # demonstration.
    op = api(base, keys["operator"])
    hand_to_remote(base, keys["operator"])
    wait_mode(op, {}, "idle", timeout_s=60)
    body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 100}
    r = op.post("/api/v1/demonstrations", json=body)
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    page.wait_for_function("window.__console.stats.frames > 0")
    before = len(tickets)
    # The socket drops (closed from the page's side): the status bar says so before it is live
    # again. The observer records every text it shows, with its class, so that a reconnection
    # quicker than a look at the page still leaves its trace.
    page.evaluate(
        """(() => {
        const el = document.getElementById('connection');
        window.__seen = [];
        new MutationObserver(() => window.__seen.push([el.textContent, el.className])).observe(
          el, { childList: true, characterData: true, subtree: true, attributes: true });
        window.__oldWs = window.__console.telemetry.ws;
        window.__oldWs.close();
    })()"""
    )
    page.wait_for_function("window.__seen.some(([t]) => t.startsWith('LOST'))")
    lost = [c for t, c in page.evaluate("window.__seen") if t.startswith("LOST")]
    assert "abn-high" in lost[0], lost
    # ...then it is live again by itself, on a new socket with a fresh ticket, and frames arrive.
    page.wait_for_function(live)
    assert page.evaluate("window.__console.telemetry.ws !== window.__oldWs")
    assert len(tickets) > before, tickets
    frames = console(page, "c.stats.frames")
    page.wait_for_function(f"window.__console.stats.frames > {frames}")
    # Read at the moment the status bar says live again (on a busy machine a frame may come late
    # enough to show "stale" for a moment on the way).
    seen = page.wait_for_function(
        "(s => s.length && s[s.length - 1][0] === 'live' ? s : null)(window.__seen)"
    ).json_value()
    seen = [t for t, _ in seen]
    assert any(t.startswith("LOST · retry") for t in seen) and seen[-1] == "live", seen
    assert op.post(f"/api/v1/runs/{run_id}/stop").status_code in STOPPED
    assert wait_status(op, run_id, {})["status"] == "stopped"
    op.close()
    w.check()
    page.close()


def test_the_console_polls_nothing_while_its_events_socket_is_live_and_falls_back_without(
    browser, server
) -> None:
    """The store's one feed is the events socket: while it is live no GET /cell or /control
    leaves the page, and the state it shows is pushed (a stop from the MES shows at once); while
    it is down the page polls instead, and once it is back it stops polling again."""
    base, keys = server
    w = open_page(browser)
    page = w.page
    asked: list[str] = []

    def request(r: Any) -> None:
        path = r.url.split("//", 1)[1].split("/", 1)[1].split("?")[0]
        if r.method == "GET" and path in ("api/v1/cell", "api/v1/control"):
            asked.append(path)

    page.on("request", request)
    sign_in(page, base, keys["viewer"])
    page.wait_for_function("window.__console.store.events.state === 'live'")
    op = api(base, keys["operator"])
    hand_to_remote(base, keys["operator"])
    wait_mode(op, {}, "idle", timeout_s=60)

    def pushes_after(n: int) -> None:
        # The cell's state comes at least once a second: n of them span several seconds, in
        # which the old console polled /cell 4 times a second.
        cells = console(page, "c.feed.cells")
        page.wait_for_function(f"window.__console.feed.cells >= {cells + n}")

    pushes_after(1)
    before = len(asked)
    pushes_after(5)
    assert asked[before:] == [], asked[before:]
    # A stop from elsewhere shows without a poll: the state is pushed.
    assert op.post("/api/v1/safety/protective-stop").status_code == 200
    page.wait_for_function("document.getElementById('mode').textContent === 'STOPPED'")
    assert asked[before:] == [], asked[before:]
    assert op.post("/api/v1/safety/reset").status_code == 200
    page.wait_for_function("document.getElementById('mode').textContent !== 'STOPPED'")
    # The events socket lost, and no ticket to open another: the page polls, and still shows a
    # stop.
    page.route("**/api/v1/ws-ticket", lambda route: route.abort())
    page.evaluate("window.__console.events.ws.close()")
    page.wait_for_function("window.__console.store.events.state === 'lost'")
    down = len(asked)
    page.wait_for_function(f"window.__console.feed.polls >= {console(page, 'c.feed.polls') + 8}")
    assert asked[down:].count("api/v1/cell") >= 2, asked[down:]
    assert op.post("/api/v1/safety/protective-stop").status_code == 200
    page.wait_for_function("document.getElementById('mode').textContent === 'STOPPED'")
    assert op.post("/api/v1/safety/reset").status_code == 200
    # Tickets again: the socket comes back by itself, and the polls stop.
    page.unroute("**/api/v1/ws-ticket")
    page.wait_for_function("window.__console.store.events.state === 'live'", timeout=WAIT_MS)
    pushes_after(1)
    back = len(asked)
    pushes_after(5)
    assert asked[back:] == [], asked[back:]
    op.close()
    # The aborted tickets are the test's own doing.
    w.errors[:] = [e for e in w.errors if "ws-ticket" not in e and "ERR_FAILED" not in e]
    w.check()
    page.close()


def test_a_virtual_expert_demonstration_starts_streams_and_stops_from_the_page(
    browser, server
) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["operator"])
    take_control(page)
    page.fill("#demo-label", "browser test")
    page.fill("#demo-cycles", "100")
    page.check("input[name=vop][value=expert]")
    page.click("#demo-start")
    page.wait_for_selector("#demo-msg.ok")
    assert "recording (virtual expert" in page.inner_text("#demo-msg")
    page.wait_for_function("document.getElementById('mode').textContent === 'DEMONSTRATION'")
    # The mode now forbids a second start, and says so.
    assert page.is_disabled("#demo-start")
    assert page.inner_text("#why-f-demo") == "stop the demonstration first"
    # The trends' data grow, tick by tick, and the colormap fills.
    page.wait_for_function("window.__console.liveMap.points > 50")
    ticks0 = console(page, "c.ring.written")
    points0 = console(page, "c.liveMap.points")
    page.wait_for_function(
        "([t, p]) => window.__console.ring.written > t && window.__console.liveMap.points > p",
        arg=[ticks0, points0],
    )
    assert console(page, "c.trends.charts.every((t) => t.env && t.env.ticks > 0)")
    assert console(page, "c.stats.lost") == 0
    legend = page.inner_text("#plot-fenvn")
    assert "F_env,n" in legend and " N" in legend and "limit 80 N" in legend
    page.evaluate("window.scrollTo(0, 0)")
    page.wait_for_function(TRENDS_DRAWN)
    shot(page, ARTIFACTS / "console-operate-streaming-1280x800.png")
    page.set_viewport_size({"width": 1920, "height": 1080})
    page.wait_for_function(TRENDS_DRAWN)
    shot(page, ARTIFACTS / "console-operate-streaming-1920x1080.png")
    page.set_viewport_size({"width": 1280, "height": 800})
    run_id = int(re.search(r"demonstration (\d+) recording", page.inner_text("#demo-msg"))[1])
    page.click("#run-stop")
    page.wait_for_selector("#runstop-msg.ok")
    page.wait_for_function("document.getElementById('mode').textContent === 'IDLE'")
    with api(base, keys["operator"]) as op:
        run = wait_status(op, run_id, {})
    assert run["status"] == "stopped" and run["operator_label"] == "browser test"
    assert f"run {run_id}: stopped" in page.inner_text("#runstop-msg")
    w.check()
    page.close()


def test_my_own_hand_pushes_from_the_page_and_the_push_is_recorded(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["operator"])
    take_control(page)
    page.check("input[name=vop][value=hand]")
    page.fill("#demo-cycles", "1")
    page.click("#demo-start")
    page.wait_for_selector("#demo-msg.ok")
    assert "the push controls below are your hand" in page.inner_text("#demo-msg")
    page.wait_for_function("document.getElementById('mode').textContent === 'DEMONSTRATION'")
    # A force the API refuses shows next to the push, in the API's words.
    page.fill("#push-force", "500")
    page.click("#push-px")
    page.wait_for_selector("#push-msg.err")
    assert "422" in page.inner_text("#push-msg") and "200" in page.inner_text("#push-msg")
    page.fill("#push-force", "10")
    page.fill("#push-duration", "1")
    page.click("#push-px")
    page.wait_for_selector("#push-msg.ok")
    assert "pushing [10.0, 0.0, 0.0] N for 1 s" in page.inner_text("#push-msg")
    run_id = int(re.search(r"demonstration (\d+) recording", page.inner_text("#demo-msg"))[1])
    with api(base, keys["operator"]) as op:
        after_cell_time(op, 1.0)  # the whole push, on the cell's own clock
        page.click("#run-stop")
        assert wait_status(op, run_id, {})["status"] == "stopped"
        samples = op.get(f"/api/v1/runs/{run_id}/samples").json()
    fh_x = [r[samples["columns"].index("fh_x")] for r in samples["rows"]]
    assert max(v for v in fh_x if v is not None) > 8.0, max(fh_x)
    w.check({(422, "api/v1/sim/human-force")})
    page.close()


def test_the_active_model_polishes_from_the_page_and_a_push_gets_in(browser, server, model) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["operator"])
    take_control(page)
    page.wait_for_function(f"document.getElementById('model').textContent.includes('{model}')")
    assert page.is_enabled("#auto-start")
    # The trends' normal bands are the server's, from the runs that trained the active model.
    with api(base, keys["viewer"]) as viewer:
        bands = viewer.get("/api/v1/safety/bands", params={"surface": "whiteboard"}).json()
    assert bands["model_id"] == model and len(bands["run_ids"]) == 3, bands
    page.wait_for_function("m => (window.__console.store.bands || {}).model_id === m", arg=model)
    drawn = page.evaluate(
        "Object.fromEntries(window.__console.trends.charts.map((c) => [c.spec.id, c.spec.band()]))"
    )
    assert list(drawn.values()) == [bands[k] for k in ("forces", "fenv_n", "speed", "mu")], drawn
    note = page.inner_text("#plots")
    assert f"from the 3 run(s) that trained model {model}, active here" in note, note
    page.fill("#auto-cycles", "20")
    page.click("#auto-start")
    page.wait_for_selector("#auto-msg.ok")
    run_id = int(re.search(r"autonomous run (\d+) started", page.inner_text("#auto-msg"))[1])
    page.wait_for_function("document.getElementById('mode').textContent === 'AUTONOMOUS'")
    page.wait_for_function("document.getElementById('phase').textContent === 'phase: polish'")
    page.fill("#push-force", "8")
    page.fill("#push-duration", "2")
    page.click("#push-py")
    page.wait_for_selector("#push-msg.ok")
    with api(base, keys["operator"]) as op:
        after_cell_time(op, 2.0)  # the whole push, on the cell's own clock
        page.click("#run-stop")
        run = wait_status(op, run_id, {}, timeout_s=120)
        samples = op.get(f"/api/v1/runs/{run_id}/samples?every=2").json()
    assert run["kind"] == "autonomous" and run["status"] == "stopped", run
    hand_y = [r[samples["columns"].index("hand_y")] for r in samples["rows"]]
    assert max(v for v in hand_y if v is not None) > 7.0
    w.check()
    page.close()


def test_stop_latches_reset_needs_a_confirmation_and_control_is_local(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["engineer"])
    take_control(page)
    assert "ISO 13850" in page.inner_text("#stop") and "Esc" in page.inner_text("#stop")
    page.keyboard.press("Escape")
    with api(base, keys["viewer"]) as viewer:
        cell = wait_mode(viewer, {}, "fault", timeout_s=120)
        assert cell["tripped"]
        page.wait_for_function("document.getElementById('mode').textContent === 'STOPPED'")
        assert cell["tripped"] in page.inner_text("#tripped")
        # The alarm, its priority in a word and its first-out, acknowledged from the page.
        page.click(".tab[data-view=alarms]")
        if "/api/v1/alarms" in httpx.get(f"{base}/openapi.json").json()["paths"]:
            # A locator, not a handle: the table is redrawn when the alarms change.
            row = page.locator("#alarms-table tr[data-alarm]").first
            row.wait_for()
            text = row.inner_text()
            assert "Medium" in text and "FIRST OUT" in text and "unacknowledged" in text
            row.locator("button[data-ack]").click()
            page.wait_for_function(
                "document.querySelector('#alarms-table tr[data-alarm]').textContent"
                ".includes('acknowledged by')"
            )
        else:  # a server without the alarms route: the view says so, and calls nothing
            page.wait_for_selector("#alarms-msg.missing")
            assert "no alarms route" in page.inner_text("#alarms-msg")
        # The pad's contact as the cell says it, in the status bar (a pad still pressed after a
        # stop is what the operator must see before a reset).
        contact = "in contact" if viewer.get("/api/v1/cell").json()["in_contact"] else "clear"
        page.wait_for_function(
            "want => document.getElementById('contact').textContent === want", arg=contact
        )
        # Reset asks first, inline beside it: nothing covers the STOP, nothing is modal.
        page.click(".tab[data-view=operate]")
        page.click("#reset")
        page.wait_for_selector("#reset-confirm-box", state="visible")
        assert f"Reset clears: latched: {cell['tripped']}" in page.inner_text("#reset-confirm-box")
        assert page.evaluate("document.querySelector('dialog') === null")
        assert page.evaluate(STOP_ON_TOP, "stop")
        assert not overlaps(box(page, "#reset-confirm-box"), box(page, "#stop"))
        # Esc presses the STOP first (as everywhere: a STOP while one is latched raises no second
        # alarm), then cancels the confirmation; the stop stays latched.
        with page.expect_request(
            lambda r: r.method == "POST" and r.url.endswith("/api/v1/safety/protective-stop")
        ):
            page.keyboard.press("Escape")
        page.wait_for_selector("#reset-confirm-box", state="hidden")
        assert viewer.get("/api/v1/cell").json()["mode"] == "fault"
        # Cancel keeps it latched too.
        page.click("#reset")
        page.wait_for_selector("#reset-confirm-box", state="visible")
        page.click("#reset-cancel")
        page.wait_for_selector("#reset-confirm-box", state="hidden")
        assert viewer.get("/api/v1/cell").json()["mode"] == "fault"
        # Confirm resets.
        page.click("#reset")
        page.click("#reset-confirm")
        wait_mode(viewer, {}, "idle", timeout_s=120)
        page.wait_for_selector("#reset-confirm-box", state="hidden")
    page.wait_for_function("document.getElementById('mode').textContent === 'IDLE'")
    # The validator's refusal of unstable parameters, word for word, next to Apply.
    page.fill("#m-x", "0.05")
    page.click("#params-apply")
    page.wait_for_selector("#params-msg.err")
    assert page.inner_text("#params-msg").startswith("409 ")
    page.click("#params-load")
    # Local has control: the MES's start is refused, naming who has it.
    with api(base, keys["operator"]) as mes:
        r = mes.post(
            "/api/v1/demonstrations", json={"surface": "whiteboard", "virtual_operator": "expert"}
        )
    assert r.status_code == 409 and "Local" in r.json()["detail"], r.text
    w.check({(409, "api/v1/controller/params")})
    page.close()


@pytest.fixture(scope="module")
def live_cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, dict[str, str]]]:
    """A server whose cell runs on the wall clock (as `make run` does): a jog's hold time is
    cell time, which a headless cell runs through many times faster than the page holds."""
    with live_server(Path(tmp_path_factory.mktemp("live")), pacing="live") as s:
        yield s


JOG_PATH = "/api/v1/motion/jog"


def test_after_a_stop_the_pad_is_retracted_and_jogged_held_to_run_from_the_page(
    browser, live_cell
) -> None:
    base, keys = live_cell
    w = operator_at_the_cell(browser, base, keys["operator"])
    page = w.page
    with api(base, keys["viewer"]) as viewer:
        # A demonstration presses the pad on the part; the STOP latches with it still pressed.
        page.fill("#demo-cycles", "100")
        page.check("input[name=vop][value=expert]")
        page.click("#demo-start")
        page.wait_for_selector("#demo-msg.ok")
        poll(lambda: viewer.get("/api/v1/cell").json(), lambda c: c["in_contact"], 120, "contact")
        page.click("#stop")
        wait_mode(viewer, {}, "fault", timeout_s=120)
        assert viewer.get("/api/v1/cell").json()["in_contact"]
        page.wait_for_function("document.getElementById('contact').textContent === 'in contact'")
        assert "abn-med" in page.get_attribute("#contact", "class")
        # Nothing moves before the reset: the motion controls say why.
        page.wait_for_function("document.getElementById('mode').textContent === 'STOPPED'")
        page.wait_for_function("document.getElementById('f-motion').disabled")
        assert page.inner_text("#why-f-motion") == "reset the stop first"
        reset_from_page(page)
        page.wait_for_function("!document.getElementById('f-motion').disabled")
        assert viewer.get("/api/v1/cell").json()["in_contact"]  # still pressed after the reset
        z0 = viewer.get("/api/v1/cell").json()["pos_wp_m"][2]
        # Retract: the pad leaves the part, straight up.
        page.click("#retract")
        page.wait_for_selector("#motion-msg.ok")
        assert page.inner_text("#motion-msg").startswith("retracting: 20 mm up")
        page.wait_for_function("document.getElementById('contact').textContent === 'clear'")
        lifted = poll(
            lambda: viewer.get("/api/v1/cell").json(),
            lambda c: c["phase"] == "none" and not c["in_contact"],
            120,
            "the retract has not ended",
        )
        assert lifted["pos_wp_m"][2] > z0 + 0.015, (z0, lifted["pos_wp_m"])
        # Jog +x held to run: pressed, the page starts the jog and sends a hold every 50 ms
        # while the button is down; let go, it sends the stop. (On a machine so loaded that the
        # page stalled past the cell's 200 ms hold time, the cell stopped the jog by itself, as
        # it must, and the page says so and sends nothing more: still a jog that moved.)
        sent: list[str] = []
        page.on(
            "request",
            lambda r: (
                sent.append(r.url.split("/api/v1")[1])
                if r.method == "POST" and "/api/v1/motion/" in r.url
                else None
            ),
        )
        x0 = lifted["pos_wp_m"][0]
        page.hover("button[data-jog='x+']")
        page.mouse.down()
        page.wait_for_function(
            "document.getElementById('motion-msg').textContent.startsWith('jogging x+')"
            " || document.getElementById('motion-msg').textContent.includes('no jog under way')"
        )
        lapsed_msg = (
            "document.getElementById('motion-msg').textContent.includes('no jog under way')"
        )

        def held_or_lapsed() -> dict:
            c = viewer.get("/api/v1/cell").json()
            page.wait_for_timeout(1)  # lets the page's request events in (sync Playwright)
            holds = sent.count("/motion/jog/hold")
            return {"cell": c, "holds": holds, "lapsed": page.evaluate(lapsed_msg)}

        got = poll(
            held_or_lapsed,
            lambda g: g["lapsed"] or (g["holds"] >= 3 and g["cell"]["pos_wp_m"][0] > x0 + 0.002),
            120,
            "the jog held for three holds and 2 mm",
        )
        if not got["lapsed"]:
            assert got["cell"]["phase"] == "jog" and not got["cell"]["in_contact"], got
            assert page.get_attribute("button[data-jog='x+']", "aria-pressed") == "true"
        page.mouse.up()
        if not got["lapsed"]:
            page.wait_for_function(
                "document.getElementById('motion-msg').textContent.startsWith('jog stopped')"
                f" || {lapsed_msg}"
            )
        after = poll(
            lambda: viewer.get("/api/v1/cell").json(),
            lambda c: c["phase"] == "none",
            60,
            "the jog has not stopped",
        )
        assert after["mode"] == "idle" and not after["in_contact"]
        assert after["pos_wp_m"][0] > x0 + 0.0005, (x0, after["pos_wp_m"])  # it moved +x
        page.wait_for_function(
            "document.querySelector(\"button[data-jog='x+']\").getAttribute('aria-pressed')"
            " === null"
        )
        # What the page sent: the jog's start, holds, and (unless it had lapsed) one stop, last.
        assert sent[0] == "/motion/jog", sent
        holds = sent[1:]
        assert holds and set(holds) <= {"/motion/jog/hold", "/motion/jog/stop"}, sent
        if "/motion/jog/stop" in holds:
            assert holds.index("/motion/jog/stop") == len(holds) - 1, sent
    w.check(allowed=[(409, "api/v1/motion/jog/hold")])  # a hold after the cell had stopped it
    page.close()


def test_a_nearly_clean_board_is_said_before_a_start_and_its_runs_are_flagged(
    browser, server
) -> None:
    base, keys = server
    w = operator_at_the_cell(browser, base, keys["operator"])
    page = w.page
    warn = "#demo-ink-warn"
    with api(base, keys["viewer"]) as viewer:
        # A fresh workpiece: nothing to say.
        page.click("#workpiece")
        page.wait_for_selector("#workpiece-msg.ok")
        page.wait_for_selector(warn, state="hidden")
        # An expert demonstration polishes most of the ink away.
        page.fill("#demo-cycles", "5")
        page.check("input[name=vop][value=expert]")
        page.click("#demo-start")
        page.wait_for_selector("#demo-msg.ok")
        first = int(re.search(r"demonstration (\d+) recording", page.inner_text("#demo-msg"))[1])
        done = wait_status(viewer, first, {}, timeout_s=300)
        assert done["status"] == "completed" and done["meta"]["ink_left"] < 0.2, done["meta"]
        # Before the next start, the page says so, in the server's words, beside the start.
        ink = viewer.get("/api/v1/cell/ink").json()
        assert ink["ink_left"] < 0.2 and "nearly clean" in ink["warning"], ink
        page.wait_for_selector(warn, state="visible")
        assert page.inner_text("#demo-ink-text") == ink["warning"]
        # Started anyway: the run is flagged in the runs table, with its ink at start and end.
        page.wait_for_function("document.getElementById('mode').textContent === 'IDLE'")
        page.fill("#demo-cycles", "1")
        page.click("#demo-start")
        page.wait_for_function(
            "f => !document.getElementById('demo-msg').textContent.includes(`demonstration ${f} `)",
            arg=first,
        )
        second = int(re.search(r"demonstration (\d+) recording", page.inner_text("#demo-msg"))[1])
        meta = wait_status(viewer, second, {}, timeout_s=300)["meta"]
        page.click(".tab[data-view=runs]")
        row = page.locator(f"#runs-table tr[data-run='{second}']")
        row.wait_for()
        pct = f"{round(100 * meta['ink_left_start'])} % → {round(100 * meta['ink_left'])} %"
        assert pct in row.inner_text() and "clean board" in row.inner_text(), row.inner_text()
        earlier = page.locator(f"#runs-table tr[data-run='{first}']").inner_text()
        assert f"{round(100 * done['meta']['ink_left_start'])} % →" in earlier, earlier
        assert "clean board" not in earlier
        # The fresh workpiece offered beside the warning: the warning goes.
        page.click(".tab[data-view=operate]")
        page.click("#demo-fresh")
        page.wait_for_function(
            "document.getElementById('demo-msg').textContent.includes('a fresh workpiece')"
        )
        page.wait_for_selector(warn, state="hidden")
        assert viewer.get("/api/v1/cell/ink").json()["warning"] is None
    w.check()
    page.close()


def test_the_3d_view_comes_from_the_app_s_origin_behind_the_session(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["viewer"])
    page.click(".tab[data-view=viewer3d]")
    page.wait_for_selector("#viewer-frame", state="visible")
    assert page.get_attribute("#viewer-frame", "src") == "/viewer/"
    page.wait_for_function(
        "(() => { const d = document.getElementById('viewer-frame').contentDocument;"
        " return d && d.location.pathname === '/viewer/' && d.readyState === 'complete'; })()"
    )
    frame = page.query_selector("#viewer-frame").content_frame()
    assert frame.url.startswith(f"{base}/viewer/"), frame.url  # viser may add a query
    frame.wait_for_selector("canvas")  # viser's scene, drawn in the page
    assert "through this app" in page.inner_text("#viewer-note")
    assert httpx.get(f"{base}/viewer/").status_code == 401
    # The frame fills the view's free space: to the bottom of the window, less main's padding.
    fb = box(page, "#viewer-frame")
    assert fb["height"] >= 300 and fb["y"] + fb["height"] <= 800
    assert fb["y"] + fb["height"] >= 800 - 40, fb
    # Leaving the view unloads viser (its WebGL would render on, hidden, and take the trends'
    # frames); coming back loads it again.
    page.click(".tab[data-view=operate]")
    page.wait_for_function(VIEWER_UNLOADED)
    assert page.is_hidden("#viewer-frame")
    page.click(".tab[data-view=viewer3d]")
    page.wait_for_function(
        "(() => { const d = document.getElementById('viewer-frame').contentDocument;"
        " return d && d.location.pathname === '/viewer/' && d.readyState === 'complete'; })()"
    )
    page.frame_locator("#viewer-frame").locator("canvas").first.wait_for()
    page.click(".tab[data-view=alarms]")
    page.wait_for_function(VIEWER_UNLOADED)
    w.check()
    page.close()


def reset_from_page(page: Any) -> None:
    """A latched stop reset from the page (this screen holds control), confirmed inline."""
    if page.inner_text("#mode") == "STOPPED":
        page.click("#reset")
        page.click("#reset-confirm")
    page.wait_for_function("document.getElementById('mode').textContent === 'IDLE'")


BANNER_EMPTY = "document.getElementById('banner-text').textContent === 'no unacknowledged alarms'"


def new_alarm(client: httpx.Client, after: int = 0) -> dict:
    """The newest active alarm once it is stored (the recorder writes it just after the trip)."""
    return poll(
        lambda: {"items": client.get("/api/v1/alarms?active=true").json()},
        lambda r: bool(r["items"]) and r["items"][0]["id"] > after,
        60,
        "the STOP's alarm is not listed",
    )["items"][0]


def banner_shows(page: Any, alarm_id: int) -> None:
    page.wait_for_function(
        "id => document.getElementById('banner-ack').dataset.alarm === String(id)", arg=alarm_id
    )


def test_the_alarm_banner_on_every_view_acknowledge_shelve_and_acknowledge_all(
    browser, server
) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["operator"])
    take_control(page)
    reset_from_page(page)
    with api(base, keys["operator"]) as op:
        assert op.post("/api/v1/alarms/ack-all").status_code == 200  # earlier tests' alarms
        page.wait_for_function(BANNER_EMPTY)
        # (Earlier tests' stops, reset, are no longer in the banner but are counted until the
        # acknowledgement's announcement has been read.)
        page.wait_for_function("document.getElementById('alarm-count').textContent === ''")
        before = box(page, ".tab[data-view=diagnostics]")  # the last tab: after the count too
        # A STOP: its alarm in the banner, under the status bar, with its priority in a word and
        # a shape, its text and time, on this view and on another.
        page.click("#stop")
        wait_mode(op, {}, "fault", timeout_s=120)
        alarm = new_alarm(op)
        assert alarm["reason"] == "protective_stop" and not alarm["acknowledged"], alarm
        banner_shows(page, alarm["id"])
        assert page.inner_text("#banner-priority").strip() == "Medium"
        # Its whole text, or the part of it that fits the banner (up to a clause; the whole text
        # in the title), never cut off with an ellipsis.
        shown = page.inner_text("#banner-text")
        assert page.get_attribute("#banner-text", "title") == alarm["text"]
        assert alarm["text"].startswith(shown) and shown.startswith("Protective stop"), shown
        assert not shown.endswith("…")
        assert page.inner_text("#banner-time") != ""
        assert page.inner_text("#alarm-count") == "1"
        assert box(page, ".tab[data-view=diagnostics]") == before, "the alarm moved the tabs"
        page.click(".tab[data-view=runs]")
        page.wait_for_selector("#view-runs", state="visible")
        assert page.is_visible("#alarm-banner") and page.is_enabled("#banner-ack")
        banner_shows(page, alarm["id"])
        assert page.evaluate(STOP_ON_TOP, "stop")
        # Acknowledged from the banner: the banner is empty, the alarm acknowledged by this screen.
        page.click("#banner-ack")
        page.wait_for_function(BANNER_EMPTY)
        assert page.is_hidden("#banner-ack")
        got = op.get("/api/v1/alarms?active=true").json()[0]
        assert got["id"] == alarm["id"] and got["acknowledged_by"] == "operator", got
        page.wait_for_function("document.getElementById('alarm-count').textContent === ''")
        # A second STOP after a reset: a new alarm; shelved from the Alarms view (the banner's
        # link opens it), it leaves the banner and the count and is listed as shelved.
        page.click(".tab[data-view=operate]")
        reset_from_page(page)
        page.click("#stop")
        wait_mode(op, {}, "fault", timeout_s=120)
        second = new_alarm(op, after=alarm["id"])
        banner_shows(page, second["id"])
        page.click("#banner-alarms")
        page.wait_for_selector("#view-alarms", state="visible")
        assert page.get_attribute(".tab[data-view=alarms]", "aria-selected") == "true"
        page.click(f"button[data-shelve='{second['id']}']")
        form = page.locator(f"form[data-shelve-form='{second['id']}']")
        form.wait_for()
        # A reason is required and the time is 1-480 minutes: refused here, before any request.
        form.locator("[name=minutes]").fill("481")
        form.locator("[name=reason]").fill("checking the pad")
        form.locator("button[type=submit]").click()
        page.wait_for_selector("#alarms-msg.err")
        assert "1 to 480 minutes" in page.inner_text("#alarms-msg")
        form.locator("[name=minutes]").fill("30")
        form.locator("[name=reason]").fill("   ")
        form.locator("button[type=submit]").click()
        page.wait_for_function(
            "document.getElementById('alarms-msg').textContent.includes('needs a reason')"
        )
        form.locator("[name=reason]").fill("checking the pad")
        form.locator("button[type=submit]").click()
        page.wait_for_selector("#alarms-msg.ok")
        page.wait_for_function(BANNER_EMPTY)
        page.wait_for_function("document.getElementById('alarm-count').textContent === ''")
        got = next(a for a in op.get("/api/v1/alarms").json() if a["id"] == second["id"])
        assert got["shelved"] and got["shelved_by"] == "operator", got
        assert got["shelved_reason"] == "checking the pad" and not got["acknowledged"], got
        row = page.locator(f"#alarms-table tr[data-alarm='{second['id']}']")
        row.wait_for()
        assert re.search(r"shelved by operator until \d\d:\d\d: checking the pad", row.inner_text())
        # Unshelved: announced again, in the banner and the count.
        row.locator(f"button[data-unshelve='{second['id']}']").click()
        banner_shows(page, second["id"])
        page.wait_for_function("document.getElementById('alarm-count').textContent === '1'")
        # Acknowledge all: nothing left to announce.
        page.click("#ack-all")
        # (The unshelve's own confirmation may still be there: wait for this one's words.)
        page.wait_for_function(
            "document.getElementById('alarms-msg').textContent.includes('acknowledged')"
        )
        assert page.get_attribute("#alarms-msg", "class") == "msg ok"
        page.wait_for_function(BANNER_EMPTY)
        page.wait_for_function("document.getElementById('alarm-count').textContent === ''")
        assert all(a["acknowledged"] for a in op.get("/api/v1/alarms").json())
        shot(page, ARTIFACTS / "console-alarms-acknowledged-1280x800.png")
        page.click(".tab[data-view=operate]")
        reset_from_page(page)
    w.check()
    page.close()


def test_a_connection_whose_frames_stop_turns_stale_with_its_socket_open(browser, server) -> None:
    base, keys = server
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["viewer"])
    live = "document.getElementById('connection').textContent === 'live'"
    page.wait_for_function(live)
    # Frames stream while the cell moves: the MES starts a demonstration.
    with api(base, keys["operator"]) as op:
        hand_to_remote(base, keys["operator"])
        if op.get("/api/v1/cell").json()["mode"] == "fault":  # left latched by a failed test
            assert op.post("/api/v1/safety/reset").status_code == 200
        wait_mode(op, {}, "idle", timeout_s=60)
        body = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 100}
        r = op.post("/api/v1/demonstrations", json=body)
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        page.wait_for_function("window.__console.stats.frames > 0")
        page.wait_for_function(live)
        # The page stops taking frames in (the socket stays open): the cell's clock runs on, and
        # past 0.5 s without a newer frame the connection is abnormal, saying how old.
        page.evaluate(
            "(() => { const t = window.__console.telemetry;"
            " window.__take = t.onMessage; t.onMessage = () => {}; })()"
        )
        page.wait_for_function(
            "/^stale: newest frame \\d+\\.\\d s old$/"
            ".test(document.getElementById('connection').textContent)"
        )
        assert "abn-med" in page.get_attribute("#connection", "class")
        assert console(page, "c.telemetry.ws.readyState") == 1  # open all along
        assert console(page, "c.store.telemetry.state") == "live"
        # Frames taken in again: live.
        page.evaluate("window.__console.telemetry.onMessage = window.__take")
        page.wait_for_function(live)
        assert op.post(f"/api/v1/runs/{run_id}/stop").status_code in STOPPED
        assert wait_status(op, run_id, {})["status"] == "stopped"
    w.check()
    page.close()


def test_diagnostics_flags_rise_and_clear_with_hysteresis_and_long_texts_are_abridged(
    browser, server
) -> None:
    """The console's own rules, run in the page with given instants (no clock is read): a flag
    rises after its figure has been past its limit for 2 s and clears after 2 s back inside the
    tighter limit; a text longer than its place is cut at a clause, never with an ellipsis."""
    base, _ = server
    w = open_page(browser)
    page = w.page
    page.goto(f"{base}/")
    page.wait_for_selector("#signin", state="visible")
    seen = page.evaluate(
        """async () => {
        const { Hysteresis, HOLD_MS } = await import('/js/diagnostics.js');
        const h = new Hysteresis();
        const out = [HOLD_MS];
        // [instant ms, past the raising limit, inside the clearing limit]
        for (const [t, raise, clear] of [[0, true, false], [1999, true, false], [2000, true, false],
            [2500, false, false], [3000, false, true], [4999, false, true], [5000, false, true],
            [6000, true, false], [7000, false, false], [8500, true, false], [10000, true, false],
            [10500, true, false]]) out.push(h.update(raise, clear, t));
        return out;
      }"""
    )
    assert seen == [2000, False, False, True, True, True, True, False] + [False] * 4 + [True]
    cut = page.evaluate(
        """async () => {
        const { abridge } = await import('/js/api.js');
        const long = 'the tool is 12.3 mm from where its commands put it (limit 10 mm): '
          + 'the robot is not following its commands';
        return [abridge('protective stop pressed by operator', 90), abridge(long, 90)];
      }"""
    )
    assert cut == [
        "protective stop pressed by operator",
        "the tool is 12.3 mm from where its commands put it (limit 10 mm)",
    ]
    w.check()
    page.close()


# Each view once it shows what it loads (an empty answer shows too, in words), so that the width
# is measured and the photograph taken on the view as it stands.
_D = "document.getElementById"
VIEWS = {
    "operate": "document.querySelectorAll('#plots .uplot').length"
    " === window.__console.trends.charts.length && !window.__console.liveMap.dirty",
    "alarms": "document.querySelector('#alarms-table tbody tr') !== null"
    f" || {_D}('alarms-msg').classList.contains('missing')",
    "runs": f"{_D}('runs-page').textContent !== ''",
    "training": f"""(() => {{
      if (!document.querySelector('#tr-table tbody tr')) return false;
      if ({_D}('tr-table').textContent.includes('no training runs yet')) return true;
      if ({_D}('tr-progress-text').textContent.includes(': completed'))
        return {_D}('tr-fig-note').textContent !== '';
      return document.querySelector('#tr-folds tbody tr') !== null;
    }})()""",
    "models": "document.querySelector('#models-table tbody tr') !== null"
    " && document.querySelector('#activations-table tbody tr') !== null",
    "analysis": f"""{_D}('an-note').textContent.startsWith('Tick')
      || (['a', 'b'].every((k) => {_D}(`an-map-${{k}}-title`).textContent.includes(':'))
          && {_D}('an-fig43-note').textContent !== '')""",
    "orders": "document.querySelector('#orders-table tbody tr') !== null",
    "events": f"{_D}('ev-page').textContent !== ''",
    "reports": f"{_D}('reports').textContent !== 'none yet'",
    "viewer3d": f"!{_D}('viewer-frame').hidden",
    "diagnostics": "document.querySelector('#diag-table tbody tr') !== null",
}
# The run opened in the runs view: its path, its four plots and its ink maps.
RUN_OPENED = f"""{_D}('run-map-note').textContent.includes('points')
  && document.querySelectorAll('#run-plots .uplot').length === 4
  && !{_D}('run-plots').textContent.includes('loading…')
  && {_D}('ink-after-note').textContent !== ''"""


def stop_run(base: str, key: str, run_id: int) -> None:
    """A run stopped through the API (an operator may stop any run), once it no longer records
    (409: it had ended by itself)."""
    with api(base, key) as op:
        r = op.post(f"/api/v1/runs/{run_id}/stop")
        assert r.status_code in (*STOPPED, 409), r.text
        assert wait_status(op, run_id, {})["status"] != "recording"


# The Operate view at the window's size: the document's height against the window's, the
# canvases of the four trends and of the live map that are not wholly inside the window, and the
# status values (status bar, alarm row) cut off (wider than their box, or ending in an ellipsis).
OPERATE_FITS = """(() => {
  const inside = (e) => { const r = e.getBoundingClientRect();
    return r.width > 0 && r.height > 0 && r.left >= 0 && r.top >= 0
      && r.right <= innerWidth && r.bottom <= innerHeight; };
  const canvases = [...document.querySelectorAll('#plots .uplot canvas'),
    document.querySelector('#live-map .map-box canvas')];
  const values = [...document.querySelectorAll(
    '#statusbar .v, #statusbar .sub, #banner-text, #banner-priority, #handover-text, #who')]
    .filter((e) => e.offsetParent);
  return {
    scroll: document.documentElement.scrollHeight,
    inner: innerHeight,
    canvases: canvases.length,
    outside: canvases.filter((e) => !inside(e)).map((e) => e.closest('[id]').id),
    cut: values.filter((e) => e.scrollWidth > e.clientWidth || e.textContent.trim().endsWith('…'))
      .map((e) => [e.id || e.className, e.textContent.trim(), e.scrollWidth, e.clientWidth]),
  };
})()"""
# The header in view: the document itself does not scroll (views scroll inside main), the STOP
# and the alarm banner lie inside the window, and the tabs share one row.
HEADER_IN_VIEW = """(() => {
  const r = (id) => document.getElementById(id).getBoundingClientRect();
  const within = (b) => b.top >= 0 && b.left >= 0
    && b.bottom <= innerHeight && b.right <= innerWidth;
  const tabs = [...document.querySelectorAll('#tabs .tab, #tabs .tabs-end button')]
    .map((e) => e.getBoundingClientRect());
  return {
    noPageScroll: document.documentElement.scrollHeight <= innerHeight,
    stop: within(r('stop')),
    banner: within(r('alarm-banner')),
    tabsOneRow: Math.max(...tabs.map((b) => b.top)) < Math.min(...tabs.map((b) => b.bottom)),
  };
})()"""


@pytest.mark.parametrize("size", [(1280, 800), (1920, 1080)])
def test_every_view_fits_the_screen_and_is_photographed(browser, server, size) -> None:
    base, keys = server
    width, height = size
    w = open_page(browser, width, height)
    page = w.page
    sign_in(page, base, keys["operator"])
    take_control(page)
    reset_from_page(page)
    with api(base, keys["operator"]) as op:
        runs = op.get("/api/v1/runs").json()
    # The views as an operator sees them with the cell at work: a demonstration runs meanwhile.
    page.fill("#demo-cycles", "100")
    page.check("input[name=vop][value=expert]")
    page.click("#demo-start")
    page.wait_for_selector("#demo-msg.ok")
    run_id = int(re.search(r"demonstration (\d+) recording", page.inner_text("#demo-msg"))[1])
    page.wait_for_function("document.getElementById('mode').textContent === 'DEMONSTRATION'")
    page.wait_for_function("window.__console.liveMap.points > 0")
    for view, ready in VIEWS.items():
        if view == "viewer3d":
            # The demonstration ends before the 3D view: viser redrawing a moving cell in software
            # WebGL takes the page's frames (seconds each here) until the view is left.
            stop_run(base, keys["operator"], run_id)
        page.click(f".tab[data-view={view}]")
        page.wait_for_function(ready)
        if view == "operate":
            # The state, the four trends and the live map on one screen: no page scroll, every
            # canvas inside the window, no status value cut off.
            page.wait_for_function(TRENDS_DRAWN)
            fits = page.evaluate(OPERATE_FITS)
            assert fits["scroll"] <= fits["inner"], fits
            assert fits["canvases"] == 5 and fits["outside"] == [], fits
            assert fits["cut"] == [], fits
        if view == "runs" and runs:
            page.check(f"input[data-pick='{runs[0]['id']}']")
            page.click(f"button[data-open='{runs[0]['id']}']")
            page.wait_for_function(RUN_OPENED)
        if view == "viewer3d":  # viser's page up, its scene's canvas in it
            page.frame_locator("#viewer-frame").locator("canvas").first.wait_for()
        if view == "diagnostics":  # the 3D view, left just before, is unloaded
            assert page.evaluate(VIEWER_UNLOADED)
        assert page.evaluate("document.documentElement.scrollWidth") <= width, view
        # Whatever the view, the header (status bar, alarm banner, tabs in one row) and the STOP
        # stay in view, and nothing covers the STOP.
        header = page.evaluate(HEADER_IN_VIEW)
        assert all(header.values()), (view, header)
        assert page.evaluate(STOP_ON_TOP, "stop"), view
        shot(page, ARTIFACTS / f"console-{view}-{width}x{height}.png")
    page.click("#theme")
    page.click(".tab[data-view=operate]")
    # The charts are built again in the dark palette at once; the live map is drawn in it when
    # the operate view's next animation frame comes.
    page.wait_for_function(
        "document.documentElement.dataset.theme === 'dark' && !window.__console.liveMap.dirty"
    )
    shot(page, ARTIFACTS / f"console-operate-dark-{width}x{height}.png")
    assert page.evaluate("localStorage.getItem('polishcell.theme')") == "dark"
    page.click("#theme")
    # Targets for gloved hands: every button at least 15 mm (57 CSS px) high and wide.
    small = page.eval_on_selector_all(
        "#view-operate button, #stop, #reset",
        "els => els.filter(e => e.offsetParent).map(e => [e.id || e.textContent.trim(),"
        " e.offsetWidth, e.offsetHeight]).filter(([, w, h]) => w < 57 || h < 57)",
    )
    assert small == [], small
    page.wait_for_function("document.getElementById('mode').textContent === 'IDLE'")
    w.check()
    page.close()


# A quick report runs every use-case of the thesis in its own process (several CPU-minutes); on a
# machine kept busy by other work it takes several times as long.
REPORT_S = 2400


@pytest.mark.timeout(REPORT_S + 300)
def test_a_quick_report_started_from_the_page_opens_with_its_checks_and_figures(
    browser, server
) -> None:
    base, keys = server
    eng = {"X-API-Key": keys["engineer"]}
    w = open_page(browser)
    page = w.page
    sign_in(page, base, keys["engineer"])
    page.click(".tab[data-view=reports]")
    assert page.is_checked("#rp-quick")
    page.click("#rp-start")
    page.wait_for_function("document.getElementById('rp-msg').textContent.includes('started')")
    job_id = int(page.inner_text("#rp-msg").split("report ")[1].split(" ")[0])
    # Its steps show while it runs.
    page.wait_for_function(
        f"document.getElementById('reports').textContent.includes('report {job_id}')"
    )
    with httpx.Client(base_url=base, headers=eng, timeout=60) as c:
        st = poll(
            lambda: c.get(f"/api/v1/usecase-reports/{job_id}").json(),
            ended,
            REPORT_S,
            f"report {job_id} has not ended",
        )
    assert st["status"] == "completed", st
    # A locator, not a handle: the list is redrawn every few seconds while the view is open.
    link = page.locator(f"#reports a[href='/api/v1/usecase-reports/{job_id}/files/report.html']")
    link.wait_for()
    assert f"{st['checks_passed']} of {st['checks_total']} checks hold" in page.inner_text(
        "#reports"
    )
    page.wait_for_function(
        f"document.querySelectorAll('#checks-table tbody tr').length === {st['checks_total']}"
    )
    assert page.locator("#checks-figures a").count() >= 1
    shot(page, ARTIFACTS / "reports-checks.png", full_page=True)
    w.check()
    # The report opens in a new tab: the console, with its STOP, stays open where it was.
    assert link.get_attribute("target") == "_blank" and link.get_attribute("rel") == "noopener"
    with page.context.expect_page() as opened:
        link.click()
    report = opened.value
    report.wait_for_load_state()
    assert report.url.endswith(f"/usecase-reports/{job_id}/files/report.html"), report.url
    assert page.is_visible("#stop") and page.url.startswith(base)
    assert report.title() == "polishcell use-case report"
    widths = report.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
    assert len(widths) == len(st["files"]) - 3 and all(w > 0 for w in widths), widths
    # Every check that does not hold is shown as such, and only those.
    assert report.locator("td.FAIL").count() == st["checks_total"] - st["checks_passed"]
    report.close()
    page.close()
