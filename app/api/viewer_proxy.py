"""The 3D view on the app's own origin: viser's page and websocket, proxied under `/viewer/`.

viser's own port binds 127.0.0.1 and has no authentication. Here every request needs a session
cookie or an API key (viewer role and up), a browser's websocket must come from a page of the app
itself (its `Origin` is the request's own host) or from one of `allowed_origins` (`deps`'s check,
as for /ws/*), and a socket is dropped within `SESSION_CHECK_S` of its session ending. What viser
1.1.1 asks of a proxy:

- its client builds the websocket URL from the page's address with the trailing slash cut off, so
  the page at `/viewer/` connects to `/viewer`: both paths take the socket;
- it offers one subprotocol, `viser-v<version>`, which viser checks (a mismatch is closed with
  1002): it is offered upstream as it came and the one viser picks is accepted downstream;
- viser gzips its HTTP answers itself: their raw bytes go through with Content-Encoding and
  Content-Length as they are, never decoded;
- viser allows 50 MB messages (uvicorn's default limit is 16 MB, websockets' client 1 MB);
- of what a browser sends, only the camera's pose reaches viser: the stock client has a button
  that asks viser for a public share tunnel (`ShareUrlRequest`), and the view has no controls.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import cast
from urllib.parse import quote

import httpx
import msgpack
import websockets
from fastapi import APIRouter, HTTPException, Request, Response, WebSocket
from fastapi.responses import RedirectResponse
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection
from websockets.typing import Subprotocol

from app.api.deps import Viewer, caller_role, foreign_origin, identify, refuse_socket
from app.settings import VIEWER_HOST

WS_MAX_BYTES = 50 * 1024 * 1024  # viser's own message limit; uvicorn's ws_max_size must match
SESSION_CHECK_S = 2.0  # how often an open view's session is checked (expired, revoked)
UPSTREAM_TIMEOUT_S = 10.0
UPSTREAM_ATTEMPTS = 2  # a GET whose connection failed before an answer is asked once more
CLIENT_MESSAGE_MAX_BYTES = 64 * 1024  # a camera pose is ~200 bytes
FORWARDED_CLIENT_MESSAGES = frozenset({"ViewerCameraMessage"})
# What of viser's HTTP answer goes to the browser (its own Date/Server/Connection stay behind).
RESPONSE_HEADERS = frozenset({"content-type", "content-length", "content-encoding"})
SESSION_ENDED = 4401  # the close code when the session behind a socket ends (as /ws/* refuse)
UNSENDABLE_CLOSE_CODES = frozenset({1005, 1006, 1015})  # reported by a peer, never sent

router = APIRouter(include_in_schema=False)


class Upstream:
    """viser's own port, as the proxy reaches it. Built in the lifespan (off the event loop: the
    HTTP client reads its TLS defaults from disk) and closed there."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.ws_url = f"ws://{VIEWER_HOST}:{port}/"
        # trust_env=False: a shop's HTTP(S)_PROXY must never carry the loopback hop.
        self.http = httpx.AsyncClient(
            base_url=f"http://{VIEWER_HOST}:{port}", timeout=UPSTREAM_TIMEOUT_S, trust_env=False
        )

    async def aclose(self) -> None:
        await self.http.aclose()


def _upstream(conn: Request | WebSocket) -> Upstream | None:
    return cast(Upstream | None, getattr(conn.app.state, "viewer_upstream", None))


# --- HTTP ----------------------------------------------------------------------------------------
async def _get(up: Upstream, target: str, headers: dict[str, str]) -> tuple[httpx.Response, bytes]:
    asked = up.http.build_request("GET", target, headers=headers)
    answer = await up.http.send(asked, stream=True)
    try:
        body = b"".join([chunk async for chunk in answer.aiter_raw()])
    finally:
        await answer.aclose()
    return answer, body


@router.get("/viewer")
async def viewer_page_slash(_: Viewer) -> RedirectResponse:
    return RedirectResponse("/viewer/", status_code=307)


@router.get("/viewer/{path:path}")
async def viewer_page(path: str, request: Request, _: Viewer) -> Response:
    up = _upstream(request)
    if up is None:
        raise HTTPException(404, "the 3D view is off (POLISHCELL_VIEWER=false)")
    target = "/" + quote(path)
    if request.url.query:
        target += "?" + request.url.query
    # viser gzips when asked: ask as the browser did, and hand its bytes on untouched.
    headers = {"accept-encoding": request.headers.get("accept-encoding", "identity")}
    for attempt in range(UPSTREAM_ATTEMPTS):
        try:
            answer, body = await _get(up, target, headers)
            break
        except httpx.TimeoutException:
            raise HTTPException(502, "the 3D view is not answering (timed out)") from None
        except httpx.HTTPError as exc:
            # A connection that failed before an answer (refused, reset, closed by viser as it
            # was taken): a GET is safe to ask again, once, on a new connection.
            if attempt + 1 == UPSTREAM_ATTEMPTS:
                raise HTTPException(
                    502, f"the 3D view is not answering ({type(exc).__name__})"
                ) from None
    out = {k: v for k, v in answer.headers.items() if k.lower() in RESPONSE_HEADERS}
    out["cache-control"] = "no-store"  # behind a session: no shared cache keeps it
    out["vary"] = "Accept-Encoding"
    out["x-frame-options"] = "SAMEORIGIN"  # the console may frame it; other sites may not
    return Response(content=body, status_code=answer.status_code, headers=out)


# --- websocket -----------------------------------------------------------------------------------
def forwarded(message: bytes) -> bool:
    """Is this message from a browser one that viser may see (the camera's pose)?"""
    if len(message) > CLIENT_MESSAGE_MAX_BYTES:
        return False
    try:
        mapping = msgpack.unpackb(message)
    except (ValueError, msgpack.UnpackException):
        return False
    return isinstance(mapping, dict) and mapping.get("type") in FORWARDED_CLIENT_MESSAGES


async def _refuse(ws: WebSocket, status: int, detail: str) -> None:
    await refuse_socket(ws, status, detail, 4000 + status)


@router.websocket("/viewer")
@router.websocket("/viewer/{path:path}")
async def viewer_socket(ws: WebSocket) -> None:
    origin = foreign_origin(ws)
    if origin is not None:
        await refuse_socket(ws, 403, f"pages from {origin} may not open the 3D view", 1008)
        return
    if await caller_role(ws) is None:
        await _refuse(ws, 401, "a session (sign in) or an API key is required for the 3D view")
        return
    up = _upstream(ws)
    if up is None:
        await _refuse(ws, 404, "the 3D view is off (POLISHCELL_VIEWER=false)")
        return
    offered = [Subprotocol(p) for p in ws.scope.get("subprotocols", []) if p.startswith("viser-v")]
    try:
        upstream = await websockets.connect(
            up.ws_url,
            subprotocols=offered or None,
            max_size=WS_MAX_BYTES,
            compression=None,  # viser compresses with zstd itself and turns deflate off
            proxy=None,
            open_timeout=UPSTREAM_TIMEOUT_S,
        )
    except (OSError, TimeoutError, websockets.WebSocketException):
        await _refuse(ws, 502, "the 3D view is not answering")
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    await _relay(ws, upstream)


async def _relay(ws: WebSocket, upstream: ClientConnection) -> None:
    """Both directions until either end closes or the session ends; then both ends close."""

    async def viser_to_browser() -> None:
        async for message in upstream:
            if isinstance(message, bytes):
                await ws.send_bytes(message)
            else:
                await ws.send_text(message)

    async def browser_to_viser() -> None:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            if data is not None and forwarded(data):
                await upstream.send(data)

    async def session() -> None:
        while True:
            await asyncio.sleep(SESSION_CHECK_S)
            # A session that ended is no guess: not counted as a failed authentication.
            if (await identify(ws, slow=False)).role is None:
                return

    tasks = {
        name: asyncio.create_task(fn())
        for name, fn in (
            ("viser", viser_to_browser),
            ("browser", browser_to_viser),
            ("session", session),
        )
    }
    try:
        done, _ = await asyncio.wait(tasks.values(), return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks.values():
            task.cancel()
        await asyncio.gather(*tasks.values(), return_exceptions=True)
    code, reason = 1000, ""
    if tasks["session"] in done:
        code, reason = SESSION_ENDED, "the session ended: sign in again"
    elif tasks["viser"] in done and upstream.close_code is not None:
        # viser's own close (a version mismatch is 1002) reaches the browser as it was.
        code = 1011 if upstream.close_code in UNSENDABLE_CLOSE_CODES else upstream.close_code
        reason = upstream.close_reason or ""
    with contextlib.suppress(Exception):
        await upstream.close()
    await _close(ws, code, reason)


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    if WebSocketState.DISCONNECTED in (ws.client_state, ws.application_state):
        return
    with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):
        await ws.close(code=code, reason=reason.encode()[:120].decode(errors="ignore"))
