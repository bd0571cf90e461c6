"""Control authority against `polishcell serve` as its own process, from real sockets on two
source addresses: the cell's own screen on 127.0.0.1 (a local station) and a browser or the MES
elsewhere, on 127.0.0.2 (httpx's `local_address`). `POLISHCELL_LOCAL_STATIONS` says which is Local.

Each bypass an outside probe found is tried here and must be refused: a Remote key taking control
from Local, a key or a ticket turned into a Local session, a cookie spent as a ticket, a Remote
fault injection while Local records; and every change names the person who made it."""

from __future__ import annotations

import shutil
import ssl
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import pytest
from websockets.exceptions import InvalidStatus, WebSocketException
from websockets.sync.client import connect as connect_ws

from app.db import make_engine
from app.services.auth import create_key
from app.tables import Role
from tests.app.server_proc import ServerProcess, server_process
from tests.app.waits import STOPPED, poll

HERE = "127.0.0.1"  # the cell PC's own kiosk browser
ELSEWHERE = "127.0.0.2"  # a browser on the plant network, or the MES
DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 20}
LOCAL_HAS_IT = "Local (the cell's screen) has control: take control first"


def _client(srv: ServerProcess, source: str) -> httpx.Client:
    transport = httpx.HTTPTransport(local_address=source)
    return httpx.Client(base_url=srv.base, transport=transport, timeout=30)


def _person(srv: ServerProcess, name: str, role: Role, pin: str) -> str:
    engine = make_engine(srv.db_url)
    try:
        return create_key(engine, role, name, pin=pin)
    finally:
        engine.dispose()


def _pin_sign_in(c: httpx.Client, name: str, pin: str) -> httpx.Response:
    return c.post("/api/v1/session", json={"name": name, "pin": pin})


@pytest.fixture
def cell(tmp_path: Path) -> Iterator[ServerProcess]:
    with server_process(
        tmp_path, pacing="headless", POLISHCELL_LOCAL_STATIONS=HERE, POLISHCELL_KEY_CACHE_S="0"
    ) as srv:
        yield srv


def _control(c: httpx.Client, headers: dict[str, str] | None = None) -> dict:
    r = c.get("/api/v1/control", headers=headers)
    assert r.status_code == 200, r.text
    return r.json()


def test_remote_never_takes_control_from_local_and_asks_instead(cell: ServerProcess) -> None:
    mes = cell.keys["admin"]
    _person(cell, "A. Operator", Role.OPERATOR, "2468")
    with _client(cell, HERE) as screen, _client(cell, ELSEWHERE) as far:
        r = _pin_sign_in(screen, "A. Operator", "2468")
        assert r.status_code == 200 and "A. Operator" in r.text, r.text
        me = screen.get("/api/v1/session").json()
        assert me["name"] == "A. Operator" and me["location"] == "local", me
        r = screen.post("/api/v1/control", json={"location": "local"})
        assert r.status_code == 200 and r.json()["changed_by"] == "A. Operator", r.text
        run = screen.post("/api/v1/demonstrations", json=DEMO)
        assert run.status_code == 201, run.text
        # The MES (an admin key) may not take control mid-run, nor while Local is at the screen.
        r = far.post("/api/v1/control", json={"location": "remote"}, headers=mes)
        assert r.status_code == 409 and "ask for control" in r.json()["detail"], r.text
        assert _control(screen)["location"] == "local"
        r = far.post(
            "/api/v1/sim/human-force", json={"force": [0, 0, -5], "duration_s": 0.2}, headers=mes
        )
        assert r.status_code == 409 and r.json()["detail"] == LOCAL_HAS_IT, r.text
        # It asks; the screen sees the request and declines, then accepts a second one.
        r = far.post("/api/v1/control/request", headers=mes)
        assert r.status_code == 200 and r.json()["request"]["by"] == "admin", r.text
        assert _control(screen)["request"]["by"] == "admin"
        r = far.post("/api/v1/control/request/answer", json={"accept": True}, headers=mes)
        assert r.status_code == 409, r.text  # Remote cannot accept its own request
        r = screen.post("/api/v1/control/request/answer", json={"accept": False})
        assert r.status_code == 200 and r.json()["request"] is None, r.text
        assert _control(screen)["location"] == "local"
        assert far.post("/api/v1/control/request", headers=mes).status_code == 200
        r = screen.post("/api/v1/control/request/answer", json={"accept": True})
        assert r.status_code == 200, r.text
        state = r.json()
        assert state["location"] == "remote" and state["changed_by"] == "A. Operator", state
        assert state["request"] is None
        # Now the screen's commands are refused, its STOP is not, and the STOP names the person.
        r = screen.post("/api/v1/sensors/tare")
        assert r.status_code == 409, r.text
        r = screen.post("/api/v1/safety/protective-stop")
        assert r.status_code == 200 and "A. Operator" in r.json()["detail"], r.text
        # Local takes control back at once: the cell's screen decides.
        r = screen.post("/api/v1/control", json={"location": "local"})
        assert r.status_code == 200 and r.json()["location"] == "local", r.text
        r = screen.post("/api/v1/safety/reset")
        assert r.status_code == 200, r.text


def test_no_credential_turns_into_another_kind(cell: ServerProcess) -> None:
    op_key = cell.keys["operator"]["X-API-Key"]
    _person(cell, "A. Operator", Role.OPERATOR, "2468")
    with _client(cell, HERE) as screen, _client(cell, ELSEWHERE) as far:
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        # A key's session from elsewhere is Remote: its start is refused while Local holds.
        r = far.post("/api/v1/session", json={"api_key": op_key})
        assert r.status_code == 200, r.text
        assert far.get("/api/v1/session").json()["location"] == "remote"
        r = far.post("/api/v1/demonstrations", json=DEMO)
        assert r.status_code == 409 and r.json()["detail"] == LOCAL_HAS_IT, r.text
        # PIN sign-in is for local stations only.
        r = _pin_sign_in(far, "A. Operator", "2468")
        assert r.status_code == 403 and "local stations" in r.json()["detail"], r.text
        # A ticket is never a cookie.
        ticket = far.post("/api/v1/ws-ticket").json()["ticket"]
        with httpx.Client(base_url=cell.base, timeout=30) as thief:
            thief.cookies.set("polishcell_session", ticket)
            r = thief.post("/api/v1/demonstrations", json=DEMO)
            assert r.status_code == 401, r.text
        # A cookie is never a ticket, and trying it signs no one out.
        cookie = screen.cookies["polishcell_session"]
        ws_base = cell.base.replace("http://", "ws://")
        with pytest.raises((InvalidStatus, WebSocketException)):
            with connect_ws(
                f"{ws_base}/ws/events?ticket={cookie}", proxy=None, source_address=(ELSEWHERE, 0)
            ) as ws:
                ws.recv(timeout=30)
        me = screen.get("/api/v1/session")
        assert me.status_code == 200 and me.json()["name"] == "A. Operator", me.text
        # A proper ticket opens the socket once.
        ticket = screen.post("/api/v1/ws-ticket").json()["ticket"]
        with connect_ws(
            f"{ws_base}/ws/events?ticket={ticket}", proxy=None, source_address=(ELSEWHERE, 0)
        ) as ws:
            assert screen.post("/api/v1/control", json={"location": "remote"}).status_code == 200
            msg = msgpack.unpackb(ws.recv(timeout=60))
            while msg.get("type") != "control":
                msg = msgpack.unpackb(ws.recv(timeout=60))
            assert msg["location"] == "remote" and msg["changed_by"] == "A. Operator", msg


def test_faults_and_resets_need_control(cell: ServerProcess) -> None:
    eng = cell.keys["engineer"]
    _person(cell, "A. Operator", Role.OPERATOR, "2468")
    with _client(cell, HERE) as screen, _client(cell, ELSEWHERE) as far:
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        run = screen.post("/api/v1/demonstrations", json=DEMO)
        assert run.status_code == 201, run.text
        fault = {"fault": "dropout", "sensor": "handle"}
        r = far.post("/api/v1/sim/faults", json=fault, headers=eng)
        assert r.status_code == 409 and r.json()["detail"] == LOCAL_HAS_IT, r.text
        r = far.patch(
            "/api/v1/controller/params",
            headers=eng,
            json={"mass_kg": [3, 3, 10], "damping_n_s_per_m": [9, 9, 9]},
        )
        assert r.status_code == 409, r.text
        assert screen.get(f"/api/v1/runs/{run.json()['id']}").json()["status"] == "recording"
        # The side in control clears an injected fault (an operator may).
        r = screen.delete("/api/v1/sim/faults")
        assert r.status_code == 200, r.text
        assert screen.post(f"/api/v1/runs/{run.json()['id']}/stop").status_code in STOPPED


def test_stop_at_a_station_needs_no_sign_in_elsewhere_it_does(cell: ServerProcess) -> None:
    with _client(cell, HERE) as screen, _client(cell, ELSEWHERE) as far:
        r = far.post("/api/v1/safety/protective-stop")
        assert r.status_code == 401, r.text
        r = screen.post("/api/v1/safety/protective-stop")
        assert r.status_code == 200 and "nobody signed in" in r.json()["detail"], r.text
        station = screen.get("/api/v1/station").json()
        assert station["listed"] and station["station"] == f"station {HERE}", station
        assert far.get("/api/v1/station").json()["station"] is None


def test_a_console_locks_when_idle_and_the_pin_unlocks_it(tmp_path: Path) -> None:
    with (
        server_process(
            tmp_path,
            pacing="headless",
            POLISHCELL_LOCAL_STATIONS=HERE,
            POLISHCELL_CONSOLE_LOCK_S="1",
        ) as srv,
        _client(srv, HERE) as screen,
    ):
        _person(srv, "A. Operator", Role.OPERATOR, "2468")
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        poll(
            lambda: screen.get("/api/v1/session").json(),
            lambda s: s["locked"],
            "the session locks after 1 s without a command",
            timeout_s=60,
        )
        r = screen.post("/api/v1/control", json={"location": "local"})
        assert r.status_code == 401 and r.headers.get("x-console-locked") == "1", r.text
        assert screen.get("/api/v1/cell").status_code == 200  # it still reads
        r = screen.post("/api/v1/safety/protective-stop")
        assert r.status_code == 200 and "A. Operator" in r.json()["detail"], r.text
        assert screen.post("/api/v1/session/unlock", json={"pin": "1111"}).status_code == 401
        r = screen.post("/api/v1/session/unlock", json={"pin": "2468"})
        assert r.status_code == 200, r.text

        # The next command may come too late on a loaded machine (1 s); retry until one lands
        # inside the second after an unlock.
        def take() -> int:
            screen.post("/api/v1/session/unlock", json={"pin": "2468"})
            return screen.post("/api/v1/control", json={"location": "local"}).status_code

        poll(take, lambda code: code == 200, "a command right after unlocking", timeout_s=60)


def test_remote_takes_control_only_when_local_is_gone_and_no_run_is_active(
    tmp_path: Path,
) -> None:
    with (
        server_process(
            tmp_path,
            pacing="headless",
            POLISHCELL_LOCAL_STATIONS=HERE,
            POLISHCELL_LOCAL_ABSENT_S="2",
        ) as srv,
        _client(srv, HERE) as screen,
        _client(srv, ELSEWHERE) as far,
    ):
        mes = srv.keys["operator"]
        _person(srv, "A. Operator", Role.OPERATOR, "2468")
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        r = far.post("/api/v1/control", json={"location": "remote"}, headers=mes)
        assert r.status_code == 409, r.text
        # The screen goes quiet; once it has been gone for 2 s the MES may take control.
        got = poll(
            lambda: far.post("/api/v1/control", json={"location": "remote"}, headers=mes),
            lambda r: r.status_code == 200,
            "Remote takes control after Local has gone",
            timeout_s=120,
            every_s=0.5,
        )
        assert got.json()["changed_by"] == "operator", got.text


def test_the_stations_setting_picks_which_address_is_local(tmp_path: Path) -> None:
    with (
        server_process(tmp_path, pacing="headless", POLISHCELL_LOCAL_STATIONS=ELSEWHERE) as srv,
        _client(srv, HERE) as here,
        _client(srv, ELSEWHERE) as there,
    ):
        _person(srv, "A. Operator", Role.OPERATOR, "2468")
        assert _pin_sign_in(here, "A. Operator", "2468").status_code == 403
        assert _pin_sign_in(there, "A. Operator", "2468").status_code == 200
        assert there.get("/api/v1/session").json()["location"] == "local"


def test_a_station_beyond_loopback_needs_its_token(tmp_path: Path) -> None:
    """With tokens required (as for a station on the network), the station's browser is Local
    only once registered with the token `polishcell stations add` printed, and not after the
    token is revoked."""
    env = {
        "POLISHCELL_LOCAL_STATIONS": HERE,
        "POLISHCELL_STATION_TOKENS": "always",
        "POLISHCELL_KEY_CACHE_S": "0",
    }
    with server_process(tmp_path, pacing="headless", **env) as srv, _client(srv, HERE) as kiosk:
        cli_env = {"POLISHCELL_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
        add = subprocess.run(
            [sys.executable, "-m", "app.cli", "stations", "add", "kiosk 1"],
            env=cli_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert add.returncode == 0, add.stderr
        token = add.stdout.strip()
        _person(srv, "A. Operator", Role.OPERATOR, "2468")
        assert kiosk.get("/api/v1/station").json() == {
            "address": HERE,
            "listed": True,
            "token_required": True,
            "station": None,
        }
        assert _pin_sign_in(kiosk, "A. Operator", "2468").status_code == 403
        r = kiosk.post("/api/v1/station", json={"token": "st_wrong"})
        assert r.status_code == 401, r.text
        r = kiosk.post("/api/v1/station", json={"token": token})
        assert r.status_code == 200 and r.json()["station"] == "kiosk 1", r.text
        assert _pin_sign_in(kiosk, "A. Operator", "2468").status_code == 200
        assert kiosk.get("/api/v1/session").json()["location"] == "local"
        revoke = subprocess.run(
            [sys.executable, "-m", "app.cli", "stations", "revoke", "kiosk 1"],
            env=cli_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert revoke.returncode == 0, revoke.stderr
        poll(
            lambda: kiosk.get("/api/v1/session").json()["location"],
            lambda loc: loc == "remote",
            "a revoked station's session is Remote",
            timeout_s=60,
        )


def test_events_say_who_stopped_reset_and_handed_over(cell: ServerProcess) -> None:
    mes = cell.keys["operator"]
    _person(cell, "A. Operator", Role.OPERATOR, "2468")
    with _client(cell, HERE) as screen, _client(cell, ELSEWHERE) as far:
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        assert screen.post("/api/v1/control", json={"location": "local"}).status_code == 200
        assert screen.post("/api/v1/safety/protective-stop").status_code == 200
        poll(
            lambda: screen.get("/api/v1/cell").json()["mode"],
            lambda m: m == "fault",
            "the cell latches the protective stop",
            timeout_s=60,
        )
        assert screen.post("/api/v1/safety/reset").status_code == 200
        assert far.post("/api/v1/control/request", headers=mes).status_code == 200
        r = screen.post("/api/v1/control/request/answer", json={"accept": True})
        assert r.status_code == 200, r.text
        viewer = cell.keys["viewer"]
        expected = [
            ("control request accepted", "by A. Operator (local, 127.0.0.1)"),
            ("control requested", "by operator (remote, 127.0.0.2)"),
            ("reset", "by A. Operator (local, 127.0.0.1)"),
            ("protective stop pressed", "by A. Operator (local, 127.0.0.1)"),
            ("control to Local", "by A. Operator (local, 127.0.0.1)"),
        ]
        got = poll(
            lambda: screen.get("/api/v1/events", params={"kind": "command"}, headers=viewer).json(),
            lambda evs: len(evs) >= len(expected),
            "the commands reach the event log",
            timeout_s=60,
        )
        assert [(e["what"], e["detail"]) for e in got] == expected, got
        # The trip itself names the person too, and the alarm after it.
        trips = screen.get("/api/v1/events", params={"kind": "safety"}, headers=viewer).json()
        assert "protective stop pressed by A. Operator, local (127.0.0.1)" in [
            e["detail"] for e in trips
        ], trips


def test_the_server_serves_tls_itself_when_given_a_certificate(tmp_path: Path) -> None:
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed here: no certificate to serve with")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    made = subprocess.run(
        [
            openssl,
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=127.0.0.1",
            "-addext",
            "subjectAltName=IP:127.0.0.1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert made.returncode == 0, made.stderr
    env = {
        "POLISHCELL_TLS_CERTFILE": str(cert),
        "POLISHCELL_TLS_KEYFILE": str(key),
        "POLISHCELL_COOKIE_SECURE": "true",
    }
    with server_process(tmp_path, pacing="headless", **env) as srv:
        assert srv.base.startswith("https://")
        with httpx.Client(
            base_url=srv.base, verify=ssl.create_default_context(cafile=str(cert)), timeout=30
        ) as c:
            r = c.post("/api/v1/session", json={"api_key": srv.keys["viewer"]["X-API-Key"]})
            assert r.status_code == 200, r.text
            assert "secure" in r.headers["set-cookie"].lower()
            assert c.get("/api/v1/session").json()["role"] == "viewer"
        plain = srv.base.replace("https://", "http://")
        with pytest.raises(httpx.HTTPError):  # no plain HTTP beside it
            httpx.get(f"{plain}/api/v1/health", timeout=10)


def test_revoking_a_key_ends_its_sessions(cell: ServerProcess) -> None:
    _person(cell, "A. Operator", Role.OPERATOR, "2468")
    with _client(cell, HERE) as screen:
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 200
        assert screen.get("/api/v1/session").status_code == 200
        cli_env = {"POLISHCELL_DATA_DIR": str(cell.log.parent), "PATH": "/usr/bin:/bin"}
        out = subprocess.run(
            [sys.executable, "-m", "app.cli", "keys", "revoke", "A. Operator"],
            env=cli_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0 and "revoked key" in out.stdout, out.stderr
        listed = subprocess.run(
            [sys.executable, "-m", "app.cli", "keys", "list"],
            env=cli_env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        line = next(x for x in listed.stdout.splitlines() if x.endswith("A. Operator"))
        assert "\trevoked\t" in line and "\tPIN\t" in line, line
        # The cell's key cache is off here (KEY_CACHE_S=0): the next request is refused.
        assert screen.get("/api/v1/session").status_code == 401
        assert _pin_sign_in(screen, "A. Operator", "2468").status_code == 401
