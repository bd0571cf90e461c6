"""Database engine and schema: SQLite by default, PostgreSQL by setting one URL.

The schema is created and upgraded by the alembic migrations in `app/migrations` (never by
`create_all` at run time), so a database made by an older version is brought up to date on start.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import anyio.to_thread
from alembic import command
from alembic.config import Config
from sqlalchemy import Engine, event
from sqlmodel import create_engine

T = TypeVar("T")
MIGRATIONS = Path(__file__).resolve().parent / "migrations"


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True)


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str) -> None:
    """Bring the database at `url` to the newest schema."""
    command.upgrade(alembic_config(url), "head")


def bound_threads(n: int) -> None:
    """Bound the worker threads of blocking work (sync routes and dependencies, file responses,
    `run_blocking`) to `n`; call from inside the running event loop (the lifespan)."""
    anyio.to_thread.current_default_thread_limiter().total_tokens = n


async def run_blocking(fn: Callable[..., T], *args: Any) -> T:
    """Run blocking database or file work off the event loop, in the bounded pool."""
    return await anyio.to_thread.run_sync(functools.partial(fn, *args))
