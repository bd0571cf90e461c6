"""schemathesis against the running server: no 5xx, every response matches its declared schema."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, settings

from app.auth import create_key
from app.db import make_engine, upgrade
from app.server import create_app
from app.settings import Settings
from app.tables import Role


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    data = Path(tmp_path_factory.mktemp("fuzz"))
    port = _free_port()
    cfg = Settings(data_dir=data, pacing="headless", port=port, viewer=False)
    upgrade(cfg.db_url())
    key = create_key(make_engine(cfg.db_url()), Role.ADMIN, "fuzz")
    server = uvicorn.Server(
        uvicorn.Config(create_app(cfg), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", key
    server.should_exit = True
    thread.join(10)


def test_api_never_fails_and_keeps_its_schema(live_server: tuple[str, str]) -> None:
    base, key = live_server
    schema = schemathesis.openapi.from_url(f"{base}/openapi.json")
    failures: list[str] = []
    n_ops = 0
    for result in schema.get_all_operations():
        op = result.ok()
        n_ops += 1

        @settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def run(case) -> None:  # type: ignore[no-untyped-def]
            case.call_and_validate(headers={"X-API-Key": key})

        try:
            run()
        except BaseException as exc:  # collect every operation's failure, then report them all
            subs = getattr(exc, "exceptions", [exc])
            text = " | ".join(str(e)[:400] for e in subs[:3])
            failures.append(f"{op.method.upper()} {op.path}: {text}")
    assert n_ops >= 30
    assert not failures, "\n\n".join(failures)
