"""The server fixture: the simulated cell with headless pacing and a real SQLite file."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.db import make_engine, upgrade
from app.main import create_app
from app.services.auth import create_key
from app.settings import Settings
from app.tables import Role

# In these tests the test process itself is the server of the cell process (TestClient, or
# uvicorn in a thread), and pytest's own full collections of its large heap can hold the GIL for
# longer than a server's heartbeat to the cell may lapse (0.25 s): the cell would take the server
# for hung and stop. A real server (`polishcell serve`, tests/app/server_proc.py) keeps the default.
os.environ.setdefault("POLISHCELL_CELL_HEARTBEAT_S", "5")

# Whom each role's test key belongs to.
NAMES = {r: f"{r.name.title()} Tester" for r in Role}
LOCAL_CLIENT = ("127.0.0.1", 50000)
PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"


def _postgres_url(name: str) -> str:
    """A fresh database on the local PostgreSQL, or a skip with the reason."""
    try:
        import psycopg

        with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
            conn.execute(f'CREATE DATABASE "{name}"')
    except Exception as exc:  # no server, no rights: the suite still runs on a laptop
        pytest.skip(f"PostgreSQL at 127.0.0.1:5432 is not usable here: {exc}")
    return f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"


@pytest.fixture
def server(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[tuple[TestClient, dict[str, dict[str, str]], Settings]]:
    """The app in a TestClient on SQLite; on PostgreSQL too for tests marked BOTH_DATABASES."""
    url = None
    if getattr(request, "param", "sqlite") == "postgresql":
        name = f"polishcell_test_{abs(hash(request.node.nodeid)) % 10**8}_{os.getpid()}"
        url = _postgres_url(name)
    settings = Settings(data_dir=tmp_path, pacing="headless", database_url=url, viewer=False)
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    keys = {r.name.lower(): {"X-API-Key": create_key(engine, r, NAMES[r])} for r in Role}
    engine.dispose()
    try:
        # The test client's address is the cell PC's own (a local station), so its session cookie
        # is Local; a request with an API key is Remote.
        with TestClient(create_app(settings), client=LOCAL_CLIENT) as client:
            yield client, keys, settings
    finally:
        if url is not None:  # the database goes with the test (a name is used once)
            import psycopg

            with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _attached(tmp_path: Path, wrapper: str) -> Iterator[tuple[TestClient, Any, Settings]]:
    """The app on SQLite, attached to a cell process whose loop drives a fake cell
    (tests/app/cellhost.py), as a server attaches to `polishcell cell`."""
    from tests.app.cellhost import fake_cell

    settings = Settings(data_dir=tmp_path, pacing="headless", viewer=False)
    upgrade(settings.db_url())
    engine = make_engine(settings.db_url())
    keys = {r.name.lower(): {"X-API-Key": create_key(engine, r, NAMES[r])} for r in Role}
    engine.dispose()
    with fake_cell(tmp_path, wrapper):
        with TestClient(create_app(settings), client=LOCAL_CLIENT) as client:
            assert not client.app.state.service.link.owned  # type: ignore[attr-defined]
            yield client, keys, settings


@pytest.fixture
def hardware_like(tmp_path: Path) -> Iterator[tuple[TestClient, Any, Settings]]:
    """The simulated cell presented as a real one (tests.fakes.HardwareLikeCell)."""
    yield from _attached(tmp_path, "HardwareLikeCell")


@pytest.fixture
def flaky_cell(tmp_path: Path) -> Iterator[tuple[TestClient, Any, Settings]]:
    """A cell whose reads a `tests.fakes.FailReads` command breaks and mends."""
    yield from _attached(tmp_path, "SwitchableFlakyCell")
