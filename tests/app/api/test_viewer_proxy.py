"""The 3D view through the app's own origin (`/viewer/`), against a real server with the view on:
the session it asks for, viser's page and bytes as viser sent them, the websocket with viser's
subprotocol, the Origin check, both ends closing together, and viser's own port on loopback."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import msgpack
import msgspec
import pydantic
import pytest
import viser
import websockets
import zstandard

from app.api.deps import origin_allowed
from app.api.viewer_proxy import SESSION_CHECK_S, SESSION_ENDED, forwarded
from app.settings import Settings
from tests.app.live import free_port, live_server

SUBPROTOCOL = f"viser-v{viser.__version__}"
PROC_TCP = (Path("/proc/net/tcp"), Path("/proc/net/tcp6"))
LISTEN, ESTABLISHED = "0A", "01"


class View:
    def __init__(self, base: str, keys: dict[str, str], viewer_port: int) -> None:
        self.base, self.keys, self.viewer_port = base, keys, viewer_port
        self.ws = base.replace("http://", "ws://")

    @contextmanager
    def signed_in(self, role: str = "viewer") -> Iterator[httpx.Client]:
        """A browser's way in: a key exchanged for the session cookie."""
        with httpx.Client(base_url=self.base, timeout=10) as client:
            r = client.post("/api/v1/session", json={"api_key": self.keys[role]})
            assert r.status_code == 200, r.text
            yield client


def _cookie(client: httpx.Client) -> dict[str, str]:
    return {"Cookie": "; ".join(f"{k}={v}" for k, v in client.cookies.items())}


@pytest.fixture(scope="module")
def view(tmp_path_factory: pytest.TempPathFactory) -> Iterator[View]:
    port = free_port()
    with live_server(Path(tmp_path_factory.mktemp("view")), viewer_port=port) as (base, keys):
        yield View(base, keys, port)


def _messages(frame: bytes) -> list[dict[str, Any]]:
    """viser's wire format: two sizes, zstd-compressed msgpack, then raw binary buffers."""
    size = int.from_bytes(frame[:8], "little")
    packed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + packed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


async def _receive_until(
    ws: Any, done: Callable[[list[dict[str, Any]]], bool], timeout_s: float = 60.0
) -> list[dict[str, Any]]:
    """viser's messages, read until `done` holds for those seen (a generous deadline: a loaded
    machine replays the scene slowly)."""
    out: list[dict[str, Any]] = []
    try:
        async with asyncio.timeout(timeout_s):
            while not done(out):
                out.extend(_messages(await ws.recv()))
    except TimeoutError:
        types = sorted({m["type"] for m in out})
        raise AssertionError(f"not seen in {timeout_s:g} s; {len(out)} messages: {types}") from None
    return out


def _replayed(messages: list[dict[str, Any]]) -> bool:
    return any(m["type"] == "ReplayDoneMessage" for m in messages)


def _tcp(port: int, state: str, side: str) -> list[str]:
    """Addresses (hex, as /proc shows them) of sockets in `state` whose `side` port is `port`."""
    if not PROC_TCP[0].exists():
        pytest.skip("needs Linux's /proc/net/tcp")
    found = []
    for table in PROC_TCP:
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            f = line.split()
            local, remote = f[1], f[2]
            addr, p = (local if side == "local" else remote).split(":")
            if f[3] == state and int(p, 16) == port:
                found.append(addr)
    return found


def _upstream_sockets(view: View) -> int:
    return len(_tcp(view.viewer_port, ESTABLISHED, "remote"))


def _upstream_ends(view: View) -> set[str]:
    """The local ends (hex address:port) of the open connections to viser's port: the proxy's."""
    if not PROC_TCP[0].exists():
        pytest.skip("needs Linux's /proc/net/tcp")
    ends = set()
    for table in PROC_TCP:
        if not table.exists():
            continue
        for line in table.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == ESTABLISHED and int(f[2].split(":")[1], 16) == view.viewer_port:
                ends.add(f[1])
    return ends


def _wait(cond: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


def test_the_page_needs_a_session_and_comes_as_viser_sent_it(view: View) -> None:
    anonymous = httpx.get(f"{view.base}/viewer/", timeout=10)
    assert anonymous.status_code == 401
    assert httpx.get(f"{view.base}/viewer", timeout=10).status_code == 401
    with view.signed_in() as client:
        assert client.get("/api/v1/cell").json()["viewer_url"] == "/viewer/"
        slash = client.get("/viewer", follow_redirects=False)
        assert slash.status_code == 307 and slash.headers["location"] == "/viewer/"
        page = client.get("/viewer/")
        assert page.status_code == 200 and "<title>Viser</title>" in page.text
        assert page.headers["x-frame-options"] == "SAMEORIGIN"
        own_url = f"http://127.0.0.1:{view.viewer_port}/"
        for encoding, expect in (("gzip, deflate, br", "gzip"), ("identity", "identity")):
            asked = {"Accept-Encoding": encoding}
            # The bytes, encoding and length viser's own port answers with: never re-encoded.
            with client.stream("GET", "/viewer/", headers=asked) as proxied:
                body = b"".join(proxied.iter_raw())
                headers = proxied.headers
            with httpx.stream("GET", own_url, headers=asked, timeout=10) as own:
                assert body == b"".join(own.iter_raw())
                for h in ("content-encoding", "content-length", "content-type"):
                    assert headers[h] == own.headers[h], h
            assert headers["content-encoding"] == expect
            assert int(headers["content-length"]) == len(body)
        assert client.get("/viewer/no-such-file.js").status_code == 404  # viser's own answer


def test_the_socket_needs_a_session_and_speaks_viser(view: View) -> None:
    async def run() -> None:
        with pytest.raises(websockets.InvalidStatus) as refused:
            async with websockets.connect(f"{view.ws}/viewer", subprotocols=[SUBPROTOCOL]):
                pass
        assert refused.value.response.status_code == 401
        with view.signed_in() as client:
            # The client's own address for a page at /viewer/ is /viewer (slash cut off).
            for path in ("/viewer", "/viewer/"):
                async with websockets.connect(
                    view.ws + path,
                    subprotocols=[SUBPROTOCOL],
                    additional_headers={**_cookie(client), "Origin": view.base},
                    max_size=None,
                ) as ws:
                    assert ws.subprotocol == SUBPROTOCOL
                    messages = await _receive_until(ws, _replayed)
                types = {m["type"] for m in messages}
                assert "ReplayDoneMessage" in types  # the whole scene was replayed
                assert {"SetCameraPositionMessage", "SetCameraLookAtMessage"} <= types
                names = {m.get("name") for m in messages}
                assert {"/cell/path/00", "/cell/ink", "/cell/robot/arm"} <= names
                assert {"/cell/forces/f_h", "/cell/forces/f_env"} <= names

    asyncio.run(run())


def test_pages_of_other_origins_are_refused(view: View) -> None:
    async def status(origin: str) -> int:
        with view.signed_in() as client:
            try:
                async with websockets.connect(
                    f"{view.ws}/viewer",
                    subprotocols=[SUBPROTOCOL],
                    additional_headers={**_cookie(client), "Origin": origin},
                ):
                    return 101
            except websockets.InvalidStatus as exc:
                return exc.response.status_code

    async def run() -> None:
        assert await status("http://evil.example") == 403
        # Another port of the same host is another origin (viser's own page, for one).
        assert await status(f"http://127.0.0.1:{view.viewer_port}") == 403
        assert await status("null") == 403
        assert await status(view.base) == 101

    asyncio.run(run())


def test_either_end_closing_closes_the_other(view: View) -> None:
    async def run() -> None:
        with view.signed_in() as client:
            # Connections to viser seen by their own ends, so that others closing meanwhile (the
            # proxy's earlier page requests) count for nothing.
            before = _upstream_ends(view)
            ws = await websockets.connect(
                f"{view.ws}/viewer",
                subprotocols=[SUBPROTOCOL],
                additional_headers=_cookie(client),
                max_size=None,
            )
            await _receive_until(ws, _replayed)  # the proxy has its connection to viser
            new = _upstream_ends(view) - before
            assert len(new) == 1, new  # one upstream for the browser's socket
            await ws.close()
            assert await asyncio.to_thread(_wait, lambda: not _upstream_ends(view) & new, 60)
            # viser closing (it refuses a client of another version with 1002) reaches the
            # browser with viser's code and reason.
            async with websockets.connect(
                f"{view.ws}/viewer",
                subprotocols=["viser-v0.0.0"],
                additional_headers=_cookie(client),
            ) as old:
                with pytest.raises(websockets.ConnectionClosed):
                    await asyncio.wait_for(old.recv(), timeout=10)
            assert old.close_code == 1002 and "Version mismatch" in (old.close_reason or "")
            assert await asyncio.to_thread(_wait, lambda: _upstream_ends(view) <= before, 60)

    asyncio.run(run())


def test_the_socket_goes_when_its_session_ends(tmp_path: Path) -> None:
    ttl_s = 2.0
    port = free_port()
    with live_server(tmp_path, viewer_port=port, session_ttl_s=ttl_s) as (base, keys):
        view = View(base, keys, port)

        async def run() -> float:
            with view.signed_in() as client:
                cookie = _cookie(client)  # the jar forgets it once its max-age has passed
                t0 = time.monotonic()
                async with websockets.connect(
                    f"{view.ws}/viewer",
                    subprotocols=[SUBPROTOCOL],
                    additional_headers=cookie,
                    max_size=None,
                ) as ws:
                    # Open until the session ends; a generous deadline for a loaded machine.
                    async with asyncio.timeout(60):
                        with pytest.raises(websockets.ConnectionClosed):
                            while True:
                                await ws.recv()
                lived = time.monotonic() - t0
                assert ws.close_code == SESSION_ENDED
                # Closed because the session is over: the server no longer takes its cookie.
                r = await asyncio.to_thread(
                    httpx.get, f"{view.base}/api/v1/session", headers=cookie, timeout=60
                )
                assert r.status_code == 401, r.text
                return lived

        lived = asyncio.run(run())
        # Not before the session's end: its first check comes SESSION_CHECK_S (= ttl_s) after the
        # socket opened, which was after the sign-in. A lower bound, which load only makes later.
        assert ttl_s <= SESSION_CHECK_S and lived >= ttl_s
        assert _wait(lambda: _upstream_sockets(view) == 0, 60)


def test_viser_listens_on_loopback_only(view: View) -> None:
    listening = _tcp(view.viewer_port, LISTEN, "local")
    assert listening == ["0100007F"]  # 127.0.0.1, and nothing on IPv6 or other addresses
    with pytest.raises(pydantic.ValidationError, match="binds 127.0.0.1 only"):
        Settings(viewer_host="0.0.0.0")


def test_only_the_camera_reaches_viser() -> None:
    camera = msgpack.packb({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0]})
    assert forwarded(camera)
    assert not forwarded(msgpack.packb({"type": "ShareUrlRequest"}))  # a public tunnel
    assert not forwarded(msgpack.packb({"type": "GuiUpdateMessage", "uuid": "x", "updates": {}}))
    assert not forwarded(b"\xc1 not msgpack")
    assert not forwarded(msgpack.packb([1, 2, 3]))
    huge = msgpack.packb({"type": "ViewerCameraMessage", "pad": b"\0" * 100_000})
    assert not forwarded(huge)


def test_origins() -> None:
    host = "cell-7.plant:8000"
    assert origin_allowed(None, host, [])  # not a browser
    assert origin_allowed("http://cell-7.plant:8000", host, [])
    assert origin_allowed("HTTP://Cell-7.Plant:8000/", host, [])
    assert origin_allowed("https://cell-7.plant", "cell-7.plant:443", [])
    assert not origin_allowed("http://cell-7.plant:8080", host, [])
    assert not origin_allowed("http://evil.example", host, [])
    assert not origin_allowed("null", host, [])
    assert not origin_allowed("http://cell-7.plant:8000", None, [])
    allowed = Settings(allowed_origins=["https://HMI.plant/"]).allowed_origins
    assert origin_allowed("https://hmi.plant", host, allowed)
    with pytest.raises(pydantic.ValidationError, match="scheme://host"):
        Settings(allowed_origins=["hmi.plant"])


def test_a_connection_viser_drops_before_answering_is_asked_again_once() -> None:
    """A GET whose connection is closed before an answer (viser closing it as it was taken) goes
    to viser once more on a new connection; a second failure is a 502 that names it."""
    from types import SimpleNamespace

    from fastapi import HTTPException
    from starlette.requests import Request

    from app.api.viewer_proxy import Upstream, viewer_page

    async def scenario(drop: int) -> tuple[int, bytes, int]:
        seen = 0

        async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            nonlocal seen
            seen += 1
            await reader.readuntil(b"\r\n\r\n")
            if seen <= drop:
                writer.close()  # closed with the request read and no answer
                return
            body = b"<html>viser</html>"
            writer.write(
                b"HTTP/1.1 200 OK\r\nContent-Type: text/html\r\n"
                + f"Content-Length: {len(body)}\r\n\r\n".encode()
                + body
            )
            await writer.drain()
            writer.close()

        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        up = Upstream(port)
        app = SimpleNamespace(state=SimpleNamespace(viewer_upstream=up))
        scope = {
            "type": "http", "method": "GET", "path": "/viewer/", "query_string": b"",
            "headers": [], "app": app, "server": ("127.0.0.1", 80), "scheme": "http",
        }  # fmt: skip
        try:
            answer = await viewer_page("", Request(scope), None)
            return answer.status_code, bytes(answer.body), seen
        except HTTPException as exc:
            return exc.status_code, str(exc.detail).encode(), seen
        finally:
            await up.aclose()
            server.close()
            await server.wait_closed()

    assert asyncio.run(scenario(drop=1)) == (200, b"<html>viser</html>", 2)
    status, detail, seen = asyncio.run(scenario(drop=2))
    assert (status, seen) == (502, 2) and b"the 3D view is not answering (" in detail, detail
