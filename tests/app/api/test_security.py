"""The server's defences, against a real server process where the behaviour is the server's (the
body limit, the client's address, websockets' Origin) and the in-process app elsewhere: request
bodies are limited before they are read, keyless requests to guarded routes are refused before
theirs, repeated failed authentication is slowed, and browsers' websockets must come from the app's
own pages."""

from __future__ import annotations

import asyncio
import json
import select
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from app.api.limits import RequestGate
from app.db import make_engine, upgrade
from app.main import create_app
from app.services.auth import FailureThrottle, client_address, create_key
from app.settings import Settings
from app.tables import Role
from tests.app.server_proc import ServerProcess, server_process

MIB = 1024 * 1024
ANSWER_TIMEOUT_S = 30.0  # a hang, not a slow machine
# The real server's slowing of failed authentication: two free, then 0.4, 0.8, 1.6, 1.6 ... s.
SRV_FREE, SRV_DELAY_MS, SRV_MAX_MS = 2, 400, 6400


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    env = {
        "POLISHCELL_AUTH_FREE_FAILURES": str(SRV_FREE),
        "POLISHCELL_AUTH_DELAY_S": str(SRV_DELAY_MS / 1000),
        "POLISHCELL_AUTH_DELAY_MAX_S": str(SRV_MAX_MS / 1000),
    }
    with server_process(Path(tmp_path_factory.mktemp("security")), **env) as server:
        yield server


# --- raw HTTP: what a client that sends a large body meets ---------------------------------------
@dataclass
class RawAnswer:
    status: int
    head: str
    body: bytes
    sent_when_answered: int  # body bytes the client had sent when the answer arrived
    sent: int = 0  # body bytes sent in all
    send_error: str | None = None


@dataclass
class _Sender:
    sock: socket.socket
    chunks: Iterator[bytes]
    sent: int = 0
    error: str | None = None
    stop: threading.Event = field(default_factory=threading.Event)

    def run(self) -> None:
        try:
            for chunk in self.chunks:
                if self.stop.is_set():
                    return
                self.sock.sendall(chunk)
                self.sent += len(chunk)
        except OSError as exc:  # the server closed the connection: it read no further
            self.error = type(exc).__name__


def raw_request(base: str, head: str, chunks: Iterator[bytes] | None = None) -> RawAnswer:
    """Send `head` (request line and headers), stream `chunks` from a thread, and read the answer
    meanwhile, as a client that keeps sending while the server answers, and after."""
    host, port = base.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=ANSWER_TIMEOUT_S)
    sender = _Sender(sock, chunks or iter(()))
    try:
        sock.sendall(head.encode())
        thread = threading.Thread(target=sender.run, daemon=True)
        thread.start()
        data = b""
        sent_when_answered = -1
        while b"\r\n\r\n" not in data:
            got = sock.recv(65536)
            if not got:
                break
            if sent_when_answered < 0:
                sent_when_answered = sender.sent
            data += got
        head_part, _, body = data.partition(b"\r\n\r\n")
        lines = head_part.decode("latin-1").split("\r\n")
        length = next(
            (int(h.split(":", 1)[1]) for h in lines if h.lower().startswith("content-length:")), 0
        )
        while len(body) < length:
            got = sock.recv(65536)
            if not got:
                break
            body += got
        # The sender goes on: to its end if the server reads on, or to an error if it closed.
        thread.join(ANSWER_TIMEOUT_S)
        return RawAnswer(
            status=int(lines[0].split()[1]),
            head=head_part.decode("latin-1"),
            body=body,
            sent_when_answered=sent_when_answered,
            sent=sender.sent,
            send_error=sender.error,
        )
    finally:
        sender.stop.set()
        sock.close()


def test_a_declared_100_mb_body_is_refused_before_it_is_read(srv: ServerProcess) -> None:
    size = 100 * MIB
    # Without a key, as the one that cost the loop 79 late ticks when it was read: the limit
    # comes first. What the loop's timing makes of it is `polishcell bench`'s to measure.
    prefix, suffix = b'{"surface": "', b'"}'
    filler = (b"a" * MIB for _ in range(size // MIB - 1))
    last = b"a" * (MIB - len(prefix) - len(suffix)) + suffix
    head = (
        "POST /api/v1/demonstrations HTTP/1.1\r\nHost: test\r\n"
        f"Content-Type: application/json\r\nContent-Length: {size}\r\n\r\n"
    )
    answer = raw_request(srv.base, head, iter([prefix, *filler, last]))
    assert answer.status == 413, answer.head
    assert "1048576 bytes" in answer.body.decode() and "POLISHCELL_MAX_BODY_BYTES" in (
        answer.body.decode()
    )
    # Answered before the body came: most of it was never sent (the socket buffers hold a few MB),
    # and the connection is closed rather than read to its end.
    assert answer.sent_when_answered < 20 * MIB
    assert "connection: close" in answer.head.lower()
    assert answer.sent < size and answer.send_error is not None
    loop = httpx.get(f"{srv.base}/api/v1/health", timeout=60).json()["loop"]
    assert loop["running"] and loop["failed_ticks"] == 0, loop  # the loop went on untouched


def test_a_chunked_body_is_cut_off_once_it_passes_the_limit(srv: ServerProcess) -> None:
    chunk = b"a" * 65536
    frames = (b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(3200))  # 200 MB if read
    head = (
        "POST /api/v1/surfaces HTTP/1.1\r\nHost: test\r\n"
        f"X-API-Key: {srv.keys['engineer']['X-API-Key']}\r\n"
        "Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    )
    answer = raw_request(srv.base, head, frames)
    assert answer.status == 413, answer.head
    detail = answer.body.decode()
    assert "over the limit of 1048576 bytes" in detail and "POLISHCELL_MAX_BODY_BYTES" in detail
    assert "connection: close" in answer.head.lower()
    assert answer.sent < 100 * MIB and answer.send_error is not None  # closed, not read on


def _health_answers(base: str) -> bool:
    """The health check's own answer: ok, or 503 where a loaded machine left the live loop
    without a reading for a moment; never a refusal."""
    r = httpx.get(f"{base}/api/v1/health", timeout=10)
    return r.status_code in (200, 503) and r.json()["status"] in ("ok", "stale")


def test_keyless_requests_to_guarded_routes_are_refused_before_their_bodies(
    srv: ServerProcess,
) -> None:
    # The body is declared and never sent: an answer can only come before it is read.
    for method, path in (
        ("POST", "/api/v1/demonstrations"),
        ("PATCH", "/api/v1/controller/params"),
        ("POST", "/api/v1/sensors/tare"),
    ):
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: test\r\n"
            "Content-Type: application/json\r\nContent-Length: 500000\r\n\r\n"
        )
        answer = raw_request(srv.base, head)
        assert answer.status == 401, (path, answer.head)
        assert "API key" in answer.body.decode()
        assert "connection: close" in answer.head.lower()
    # A credential, even a wrong one, is the route's to judge: it waits for the body it declared.
    head = (
        "POST /api/v1/demonstrations HTTP/1.1\r\nHost: test\r\nX-API-Key: pc_wrong\r\n"
        "Content-Type: application/json\r\nContent-Length: 2\r\n\r\n"
    )
    assert raw_request(srv.base, head, iter([b"{}"])).status == 401
    # Routes open without a key keep their answers: the health check, signing in, and a body the
    # sign-in cannot parse.
    base = srv.base
    assert _health_answers(base)
    key = srv.keys["viewer"]["X-API-Key"]
    r = httpx.post(f"{base}/api/v1/session", json={"api_key": key}, timeout=10)
    assert r.status_code == 200 and "polishcell_session=" in r.headers["set-cookie"]
    r = httpx.post(f"{base}/api/v1/session", content=b"{not json", timeout=10)
    assert r.status_code == 422
    # Paths or methods no route takes are the router's to answer, as before.
    assert httpx.post(f"{base}/api/v1/health", timeout=10).status_code == 405
    assert httpx.get(f"{base}/api/v1/no-such-thing", timeout=10).status_code == 404


# --- slowing repeated failures, on the real server -----------------------------------------------
def _log_count(srv: ServerProcess, line: str) -> int:
    return srv.log.read_text(errors="replace").count(line)


def _from(address: str) -> httpx.Client:
    """A client whose connections come from `address` (loopback answers all of 127.0.0.0/8): an
    address of its own, whose failures no other test has counted (a valid key forgets none)."""
    return httpx.Client(transport=httpx.HTTPTransport(local_address=address), timeout=10)


def _wrong(
    base: str, headers: dict[str, str] | None = None, client: httpx.Client | None = None
) -> httpx.Response:
    get = client.get if client is not None else httpx.get
    return get(
        f"{base}/api/v1/cell", headers={"X-API-Key": "pc_wrong", **(headers or {})}, timeout=10
    )


def _delay_ms(r: httpx.Response) -> int:
    assert r.status_code == 401, r.text
    return int(r.headers.get("x-auth-delay-ms", "0"))


def test_x_forwarded_for_from_an_untrusted_peer_is_ignored(srv: ServerProcess) -> None:
    ok = srv.keys["viewer"]
    with _from("127.0.0.3") as peer:
        assert peer.get(f"{srv.base}/api/v1/cell", headers=ok).status_code == 200
        # Each failure claims another client; the peer (no trusted proxy) is what counts.
        delays = [
            _delay_ms(_wrong(srv.base, {"X-Forwarded-For": f"203.0.113.{i}"}, peer))
            for i in range(4)
        ]
        assert delays == [0, 0, SRV_DELAY_MS, 2 * SRV_DELAY_MS]
        assert peer.get(f"{srv.base}/api/v1/cell", headers=ok).status_code == 200


def test_a_held_failure_holds_nobody_else_and_a_valid_key_is_answered_at_once(
    srv: ServerProcess,
) -> None:
    ok = srv.keys["viewer"]
    me = "127.0.0.2"  # an address of its own
    with _from(me) as client:
        assert client.get(f"{srv.base}/api/v1/cell", headers=ok).status_code == 200
        delays = [_delay_ms(_wrong(srv.base, client=client)) for _ in range(6)]
        assert delays == [0, 0, SRV_DELAY_MS, 2 * SRV_DELAY_MS, 4 * SRV_DELAY_MS, 8 * SRV_DELAY_MS]
        # The next failure is held 6.4 s; meanwhile the same address, with its valid key, and
        # the health check are answered: they come back while the failure is still unanswered.
        # (The hold is long so that a loaded machine's slow answers still come well inside it.)
        host, port = srv.base.removeprefix("http://").split(":")
        hold_s = 16 * SRV_DELAY_MS / 1000
        held_line = f"authentication failed again from {me}: answered in {hold_s:g} s"
        logged = _log_count(srv, held_line)
        with socket.create_connection(
            (host, int(port)), timeout=ANSWER_TIMEOUT_S, source_address=(me, 0)
        ) as held:
            held.sendall(b"GET /api/v1/cell HTTP/1.1\r\nHost: test\r\nX-API-Key: pc_wrong\r\n\r\n")
            # The server has counted it and holds it (it says so as the hold begins): only then
            # the valid key.
            deadline = time.monotonic() + 60
            while _log_count(srv, held_line) == logged:
                assert time.monotonic() < deadline, srv.log.read_text()[-2000:]
                time.sleep(0.01)
            r = client.get(f"{srv.base}/api/v1/cell", headers=ok)
            assert r.status_code == 200 and "x-auth-delay-ms" not in r.headers
            assert _health_answers(srv.base)
            assert select.select([held], [], [], 0)[0] == [], "the failure was answered first"
            answer = b""
            while b"\r\n\r\n" not in answer:
                answer += held.recv(65536)
    head = answer.decode("latin-1").lower()
    assert head.startswith("http/1.1 401") and f"x-auth-delay-ms: {16 * SRV_DELAY_MS}" in head


# --- websockets: the app's own pages, or allowed_origins ------------------------------------------
def _signed_in_cookie(srv: ServerProcess) -> str:
    key = srv.keys["viewer"]["X-API-Key"]
    r = httpx.post(f"{srv.base}/api/v1/session", json={"api_key": key}, timeout=10)
    assert r.status_code == 200
    return f"polishcell_session={r.cookies['polishcell_session']}"


def _ticket(srv: ServerProcess) -> str:
    r = httpx.post(f"{srv.base}/api/v1/ws-ticket", headers=srv.keys["viewer"], timeout=10)
    assert r.status_code == 200
    return str(r.json()["ticket"])


async def _open(url: str, headers: dict[str, str]) -> int:
    """101 if the socket opened, else the HTTP status it was refused with."""
    import websockets

    try:
        async with websockets.connect(url, additional_headers=headers, max_size=None):
            return 101
    except websockets.InvalidStatus as exc:
        return int(exc.response.status_code)


def test_websockets_from_other_origins_are_refused_even_with_a_valid_session(
    srv: ServerProcess,
) -> None:
    ws_base = srv.base.replace("http://", "ws://")
    own = srv.base  # the page the app serves: http://127.0.0.1:<port>

    async def run() -> None:
        cookie = {"Cookie": _signed_in_cookie(srv)}
        for path in ("/ws/telemetry", "/ws/events"):
            url = ws_base + path
            assert await _open(url, {**cookie, "Origin": "http://evil.example"}) == 403
            port = own.rsplit(":", 1)[1]
            assert (
                await _open(url, {**cookie, "Origin": f"http://127.0.0.1:{int(port) + 1}"}) == 403
            )
            assert await _open(url, {**cookie, "Origin": "null"}) == 403
            assert await _open(url, {**cookie, "Origin": own}) == 101
            assert await _open(url, cookie) == 101  # no Origin: not a browser (the MES)
            assert await _open(url, srv.keys["viewer"]) == 101  # an API key, no Origin
            # A ticket with a foreign Origin is refused, and spent: it cannot be used again.
            ticket = _ticket(srv)
            refused = await _open(f"{url}?ticket={ticket}", {"Origin": "http://evil.example"})
            assert refused == 403
            assert await _open(f"{url}?ticket={ticket}", {"Origin": own}) == 403  # 4401: gone
            assert await _open(f"{url}?ticket={_ticket(srv)}", {"Origin": own}) == 101
            assert await _open(url, {"Origin": own}) == 403  # no credential at all

    asyncio.run(run())


# --- in process: the limit's edge, the slowing's steps, trusted proxies, the cookie --------------
PROXY = "10.1.2.3"  # the in-process app's peer, a trusted reverse proxy
FREE, DELAY_MS, MAX_MS = 3, 10, 40


@dataclass
class App:
    client: TestClient
    keys: dict[str, dict[str, str]]
    settings: Settings


@contextmanager
def _app(
    data: Path, client: tuple[str, int] = ("testclient", 50000), **overrides: object
) -> Iterator[App]:
    settings = Settings(**{"data_dir": data, "pacing": "headless", "viewer": False, **overrides})
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    keys = {r.name.lower(): {"X-API-Key": create_key(engine, r)} for r in Role}
    engine.dispose()
    with TestClient(create_app(settings), client=client) as tc:
        yield App(tc, keys, settings)


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    overrides = {
        "auth_free_failures": FREE,
        "auth_delay_s": DELAY_MS / 1000,
        "auth_delay_max_s": MAX_MS / 1000,
        "trusted_proxies": ["10.0.0.0/8"],
    }
    with _app(Path(tmp_path_factory.mktemp("app")), client=(PROXY, 40000), **overrides) as a:
        yield a


def _padded(payload: dict[str, str], size: int) -> bytes:
    """`payload` as JSON, padded with whitespace to exactly `size` bytes."""
    raw = json.dumps(payload).encode()
    return raw + b" " * (size - len(raw))


def test_a_body_at_the_limit_is_read_and_one_byte_more_is_refused(app: App) -> None:
    limit = app.settings.max_body_bytes
    assert limit == MIB  # the default
    key = app.keys["viewer"]["X-API-Key"]
    headers = {"Content-Type": "application/json"}
    r = app.client.post(
        "/api/v1/session", content=_padded({"api_key": key}, limit), headers=headers
    )
    assert r.status_code == 200, r.text
    r = app.client.post(
        "/api/v1/session", content=_padded({"api_key": key}, limit + 1), headers=headers
    )
    assert r.status_code == 413
    assert r.json()["detail"] == (
        f"the request body ({limit + 1} bytes) is over the limit of {limit} bytes "
        "(POLISHCELL_MAX_BODY_BYTES)"
    )
    # Streamed without a length, it is counted as it comes.
    body = _padded({"api_key": key}, limit + 1)
    stream = (body[i : i + 65536] for i in range(0, len(body), 65536))
    r = app.client.post("/api/v1/session", content=stream, headers=headers)
    assert r.status_code == 413 and "over the limit of 1048576 bytes" in r.json()["detail"]
    stream = (body[i : i + 65536] for i in range(0, limit, 65536))
    assert app.client.post("/api/v1/session", content=stream, headers=headers).status_code == 200


def _ok(app: App, headers: dict[str, str] | None = None) -> None:
    r = app.client.get("/api/v1/cell", headers={**app.keys["viewer"], **(headers or {})})
    assert r.status_code == 200 and "x-auth-delay-ms" not in r.headers


def test_repeated_wrong_keys_are_slowed_and_say_so(app: App) -> None:
    # Each part from a client address of its own behind the trusted proxy: a valid key forgets no
    # failure, so no other test may have counted any from it.
    me = {"X-Forwarded-For": "198.51.100.30"}
    answers = [
        app.client.get("/api/v1/cell", headers={**me, "X-API-Key": f"pc_{i}"}) for i in range(7)
    ]
    assert all(r.status_code == 401 for r in answers)
    delays = [int(r.headers.get("x-auth-delay-ms", "0")) for r in answers]
    assert delays == [0, 0, 0, DELAY_MS, 2 * DELAY_MS, 4 * DELAY_MS, MAX_MS]
    assert [r.headers.get("retry-after") for r in answers] == [None] * 3 + ["1"] * 4
    assert all("API key" in r.json()["detail"] for r in answers)
    # A valid key is answered without a wait and forgets nothing: the next failure is held.
    _ok(app, me)
    r = app.client.get("/api/v1/cell", headers={**me, "X-API-Key": "x"})
    assert r.headers["x-auth-delay-ms"] == str(MAX_MS)
    # Wrong keys by every way in count alike: the sign-in's body, a stale cookie, GET /session.
    other = {"X-Forwarded-For": "198.51.100.31"}
    for _ in range(FREE):
        r = app.client.post("/api/v1/session", json={"api_key": "pc_nope"}, headers=other)
        assert r.status_code == 401
    r = app.client.post("/api/v1/session", json={"api_key": "pc_nope"}, headers=other)
    assert r.status_code == 401 and r.json()["detail"] == "unknown or revoked API key"
    assert r.headers["x-auth-delay-ms"] == str(DELAY_MS)
    r = app.client.get("/api/v1/session", cookies={"polishcell_session": "stale"}, headers=other)
    assert r.status_code == 401 and r.headers["x-auth-delay-ms"] == str(2 * DELAY_MS)
    app.client.cookies.clear()
    # No credential at all guesses nothing: never slowed, never counted.
    third = {"X-Forwarded-For": "198.51.100.32"}
    for _ in range(FREE + 3):
        r = app.client.get("/api/v1/cell", headers=third)
        assert r.status_code == 401 and "x-auth-delay-ms" not in r.headers
    r = app.client.get("/api/v1/cell", headers={**third, "X-API-Key": "x"})
    assert "x-auth-delay-ms" not in r.headers


def test_a_trusted_proxy_s_x_forwarded_for_names_the_client(app: App) -> None:
    _ok(app)
    # Clients behind the proxy are counted one by one: one guessing does not slow another.
    guesser = {"X-Forwarded-For": "198.51.100.7", "X-API-Key": "pc_guess"}
    delays = [_delay_ms(app.client.get("/api/v1/cell", headers=guesser)) for _ in range(FREE + 2)]
    assert delays == [0] * FREE + [DELAY_MS, 2 * DELAY_MS]
    other = {"X-Forwarded-For": "198.51.100.8", "X-API-Key": "pc_guess"}
    assert _delay_ms(app.client.get("/api/v1/cell", headers=other)) == 0
    # Hops the client wrote itself, left of the proxy's, are not believed: the guesser is still
    # the guesser however it starts the header.
    spoofed = {"X-Forwarded-For": "192.0.2.1, 198.51.100.7", "X-API-Key": "pc_guess"}
    assert _delay_ms(app.client.get("/api/v1/cell", headers=spoofed)) == 4 * DELAY_MS
    # Its valid key clears nothing: the guesser's next guess is held the longest.
    _ok(app, {"X-Forwarded-For": "198.51.100.7"})
    assert _delay_ms(app.client.get("/api/v1/cell", headers=guesser)) == MAX_MS


def test_client_address_reads_forwarded_for_only_through_trusted_proxies() -> None:
    trusted = Settings(trusted_proxies=["10.0.0.0/8", "192.168.1.5"]).trusted_proxies
    assert client_address("203.0.113.9", "198.51.100.1", trusted) == "203.0.113.9"  # untrusted
    assert client_address("10.0.0.1", None, trusted) == "10.0.0.1"
    assert client_address("10.0.0.1", "198.51.100.1", trusted) == "198.51.100.1"
    # Through two proxies: the first address left of the trusted ones.
    assert client_address("10.0.0.1", "6.6.6.6, 198.51.100.1, 192.168.1.5", trusted) == (
        "198.51.100.1"
    )
    assert client_address("10.0.0.1", "garbage", trusted) == "10.0.0.1"
    assert client_address("10.0.0.1", "6.6.6.6, garbage", trusted) == "10.0.0.1"
    assert client_address("10.0.0.1", "198.51.100.1", []) == "10.0.0.1"
    assert client_address(None, "198.51.100.1", trusted) == "unknown"
    with pytest.raises(ValueError, match="IP address or a CIDR network"):
        Settings(trusted_proxies=["proxy.plant"])


def test_the_throttle_forgets_after_its_window_and_remembers_a_bounded_number() -> None:
    now = [0.0]
    t = FailureThrottle(
        free=1, window_s=60.0, delay_s=0.25, max_delay_s=5.0, capacity=16, clock=lambda: now[0]
    )
    assert [t.failed("a") for _ in range(7)] == [0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 5.0]
    now[0] += 59.0  # within the window of the last failure: still counted
    assert t.failed("a") == 5.0
    now[0] += 61.0
    assert t.failed("a") == 0.0
    for i in range(100):
        t.failed(f"client-{i}")
    assert len(t) == 16  # the least recently failing were forgotten
    assert t.failed("a") == 0.0  # among them
    assert not hasattr(t, "succeeded")  # only the window forgets: a success does not
    with pytest.raises(ValueError, match="auth_delay_max_s"):
        Settings(auth_delay_s=2.0, auth_delay_max_s=1.0)


def test_the_session_cookie_is_secure_only_when_set(tmp_path: Path, app: App) -> None:
    key = app.keys["viewer"]["X-API-Key"]
    plain = app.client.post("/api/v1/session", json={"api_key": key}).headers["set-cookie"]
    assert "httponly" in plain.lower() and "samesite=strict" in plain.lower()
    assert "secure" not in plain.lower()
    app.client.cookies.clear()
    with _app(tmp_path, cookie_secure=True) as tls:
        key = tls.keys["viewer"]["X-API-Key"]
        cookie = tls.client.post("/api/v1/session", json={"api_key": key}).headers["set-cookie"]
    assert "; secure" in cookie.lower() and "httponly" in cookie.lower()


def test_without_authentication_nothing_is_refused_before_the_route() -> None:
    gate = next(m for m in create_app(Settings(auth=False)).user_middleware if m.cls is RequestGate)
    assert gate.kwargs["guarded"] == ()
    guarded = next(m for m in create_app(Settings()).user_middleware if m.cls is RequestGate)
    paths = {(r.path, tuple(sorted(r.methods))) for r in guarded.kwargs["guarded"]}
    assert ("/api/v1/cell", ("GET",)) in paths and ("/api/v1/sensors/tare", ("POST",)) in paths
    # The STOP is not: at a local station it needs no sign-in.
    assert not any(
        p in ("/api/v1/health", "/api/v1/session", "/api/v1/safety/protective-stop")
        for p, _ in paths
    )


def test_controller_damping_that_would_let_the_tool_drift_is_refused_with_the_rule(
    app: App,
) -> None:
    eng = app.keys["engineer"]
    before = app.client.get("/api/v1/controller/params", headers=eng).json()
    for axis, b in ((0, 1e-3), (1, 1e-300)):
        damping = [100.0, 100.0, 400.0]
        damping[axis] = b
        body = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": damping}
        r = app.client.patch("/api/v1/controller/params", json=body, headers=eng)
        assert r.status_code == 409
        assert r.json()["detail"] == (
            f"{'xy'[axis]}: damping {b:g} N·s/m is below 50 N·s/m (b ≥ F_res / v_drift: a "
            "residual force of 0.5 N would drift the tool faster than 10 mm/s)"
        )
    body = {"mass_kg": [3, 3, 3], "damping_n_s_per_m": [100, 100, 400]}
    r = app.client.patch("/api/v1/controller/params", json=body, headers=eng)
    assert r.status_code == 409 and r.json()["detail"].startswith(
        "z: time constant m/b = 7.5 ms is below 8 ms (m/b ≥ 4·T at a 2 ms period)"
    )
    # Nothing refused was applied; what the schema refuses is a 422, as before.
    assert app.client.get("/api/v1/controller/params", headers=eng).json() == before
    body = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [0, 100, 400]}
    assert app.client.patch("/api/v1/controller/params", json=body, headers=eng).status_code == 422
    # At the bound it is taken.
    body = {"mass_kg": [3, 3, 10], "damping_n_s_per_m": [50, 50, 400]}
    assert app.client.patch("/api/v1/controller/params", json=body, headers=eng).status_code == 200
    r = app.client.patch("/api/v1/controller/params", json=before, headers=eng)
    assert r.status_code == 200


def test_a_command_riding_on_the_session_cookie_must_come_from_the_app_s_pages(app: App) -> None:
    key = app.keys["viewer"]["X-API-Key"]
    assert app.client.post("/api/v1/session", json={"api_key": key}).status_code == 200
    try:
        # A page on another port of the same host is the same site: the cookie goes with it.
        for origin in ("http://evil.example", "http://testserver:8081", "null"):
            r = app.client.post("/api/v1/ws-ticket", headers={"Origin": origin})
            assert r.status_code == 403, origin
            assert (
                r.json()["detail"] == f"pages from {origin} may not send commands with this session"
            )
        # The app's own page (its Host), or no Origin (not a browser), or only reading: as before.
        assert (
            app.client.post(
                "/api/v1/ws-ticket", headers={"Origin": "http://testserver"}
            ).status_code
            == 200
        )
        assert app.client.post("/api/v1/ws-ticket").status_code == 200
        assert (
            app.client.get("/api/v1/cell", headers={"Origin": "http://evil.example"}).status_code
            == 200
        )
    finally:
        app.client.cookies.clear()
    # An API key is no ambient credential: a browser never sends one by itself.
    headers = {**app.keys["viewer"], "Origin": "http://evil.example"}
    assert app.client.post("/api/v1/ws-ticket", headers=headers).status_code == 200
