"""A real server on a free localhost port, for clients that speak HTTP (fuzzer, browser)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import uvicorn

from app.api.viewer_proxy import WS_MAX_BYTES
from app.db import make_engine, upgrade
from app.main import create_app
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def live_server(
    data: Path,
    *,
    viewer_port: int | None = None,
    session_ttl_s: float | None = None,
    **overrides: Any,
) -> Iterator[tuple[str, dict[str, str]]]:
    """The server (simulated cell, headless pacing, SQLite in `data`) and a key per role; with
    `viewer_port`, the 3D view on that port (proxied under /viewer/)."""
    port = free_port()
    cfg = Settings(
        data_dir=data,
        pacing="headless",
        port=port,
        viewer=viewer_port is not None,
        viewer_port=viewer_port or 8080,
    )
    if session_ttl_s is not None:
        cfg = cfg.model_copy(update={"session_ttl_s": session_ttl_s})
    if overrides:  # validated as the settings of a real start would be
        cfg = Settings(**{**cfg.model_dump(), **overrides})
    upgrade(cfg.db_url())
    engine = make_engine(cfg.db_url())
    keys = {r.name.lower(): create_key(engine, r, r.name.lower()) for r in Role}
    engine.dispose()
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(cfg),
            host="127.0.0.1",
            port=port,
            log_level="warning",
            ws_max_size=WS_MAX_BYTES,  # as `polishcell serve` runs it: viser's messages
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", keys
    finally:
        server.should_exit = True
        thread.join(10)


def hand_to_remote(base: str, key: str) -> None:
    """Give control to Remote the way the rules allow while a console is open at the cell: from
    a Local session (a sign-in on 127.0.0.1, a local station), which may hand control over."""
    import httpx

    with httpx.Client(base_url=base, timeout=60) as screen:
        r = screen.post("/api/v1/session", json={"api_key": key})
        assert r.status_code == 200, r.text
        r = screen.post("/api/v1/control", json={"location": "remote"})
        assert r.status_code == 200 and r.json()["location"] == "remote", r.text
