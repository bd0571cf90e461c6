"""The audit log's chain on real databases: one seq per entry under concurrent appends (threads,
and two engines at once), the triggers and grants that refuse changing it, `verify` finding each
kind of tampering, the CLI's `audit verify`, and the writer thread.

The database matters to every one of these, so each runs on SQLite and on the local PostgreSQL
(skipped, with the reason, where 127.0.0.1:5432 is not usable).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.exc import DBAPIError
from sqlmodel import Session, col, select

from app.db import make_engine, upgrade
from app.services import audit
from app.tables import AuditEntry, AuditHead, Role
from tests.app.conftest import PG_ADMIN_URL, _postgres_url
from tests.app.waits import poll

CELL = "cell-1"
BOTH = pytest.mark.parametrize("db", ["sqlite", "postgresql"], indirect=True)


@pytest.fixture
def db(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, Engine]]:
    """A fresh database at the newest schema: (url, engine)."""
    name = None
    if request.param == "postgresql":
        name = f"polishcell_test_audit_{abs(hash(request.node.nodeid)) % 10**8}_{os.getpid()}"
        url = _postgres_url(name)
    else:
        url = f"sqlite:///{tmp_path / 'polishcell.db'}"
    upgrade(url)
    engine = make_engine(url)
    try:
        yield url, engine
    finally:
        engine.dispose()
        if name is not None:
            import psycopg

            with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _append(engine: Engine, n: int = 1, cell: str = CELL, **over: Any) -> list[AuditEntry]:
    fields: dict[str, Any] = {
        "who": "A. Operator",
        "role": Role.OPERATOR,
        "location": "remote",
        "address": "10.0.0.7",
        "via": "key",
        "action": "POST /api/v1/safety/protective-stop: protective stop",
        "target": "",
        "outcome": "ok 200",
        "detail": {"note": "x"},
    }
    fields.update(over)
    return [audit.append(engine, cell, **fields) for _ in range(n)]


def _rows(engine: Engine, cell: str = CELL) -> list[AuditEntry]:
    with Session(engine) as s:
        q = select(AuditEntry).where(col(AuditEntry.cell_id) == cell).order_by(col(AuditEntry.seq))
        return list(s.exec(q).all())


def _drop_triggers(engine: Engine) -> None:
    """What an attacker with rights on the database does first."""
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            conn.execute(text("DROP TRIGGER audit_entry_no_change ON audit_entry"))
        else:
            conn.execute(text("DROP TRIGGER audit_entry_no_update"))
            conn.execute(text("DROP TRIGGER audit_entry_no_delete"))


# --- appending -----------------------------------------------------------------------------------
@BOTH
def test_entries_chain_from_genesis_and_the_head_follows(db: tuple[str, Engine]) -> None:
    _, engine = db
    assert audit.head(engine, CELL) == audit.Head(0, audit.GENESIS)
    first, second = _append(engine, 2)
    _append(engine, 1, cell="cell-2")  # a chain of its own
    assert (first.seq, second.seq) == (1, 2)
    assert first.prev_hash == audit.GENESIS and second.prev_hash == first.hash
    rows = _rows(engine)
    assert [r.seq for r in rows] == [1, 2]
    assert all(audit.hash_of(r) == r.hash for r in rows)  # the stored row hashes as appended
    assert audit.head(engine, CELL) == audit.Head(2, second.hash)
    assert audit.head(engine, "cell-2").seq == 1
    assert rows[0].role == "operator" and rows[0].location == "remote"


@BOTH
def test_concurrent_appends_from_threads_and_two_engines_never_share_a_seq(
    db: tuple[str, Engine],
) -> None:
    url, engine = db
    # A second engine is as a second process: only the database's lock keeps the two apart
    # (the thread lock is per engine).
    other = make_engine(url)
    per_thread = 15
    errors: list[BaseException] = []
    start = threading.Barrier(6)

    def work(e: Engine, i: int) -> None:
        try:
            start.wait()
            _append(e, per_thread, who=f"writer {i}")
        except BaseException as exc:
            errors.append(exc)

    threads = [
        threading.Thread(target=work, args=(engine if i % 2 else other, i)) for i in range(6)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    other.dispose()
    assert not errors, errors
    rows = _rows(engine)
    assert [r.seq for r in rows] == list(range(1, 6 * per_thread + 1))
    check = audit.verify(engine, CELL)
    assert check.intact and check.entries == 6 * per_thread, check


# --- the database refuses changes ----------------------------------------------------------------
@BOTH
def test_the_database_refuses_to_update_or_delete_entries(db: tuple[str, Engine]) -> None:
    _, engine = db
    _append(engine, 2)
    refusals = [
        "UPDATE audit_entry SET outcome = 'ok 200 (edited)' WHERE seq = 1",
        "DELETE FROM audit_entry WHERE seq = 2",
    ]
    if engine.dialect.name == "postgresql":
        refusals.append("TRUNCATE audit_entry")
    for statement in refusals:
        with pytest.raises(DBAPIError, match="append-only"), engine.begin() as conn:
            conn.execute(text(statement))
    assert [r.outcome for r in _rows(engine)] == ["ok 200", "ok 200"]
    assert audit.verify(engine, CELL).intact


@pytest.mark.parametrize("db", ["postgresql"], indirect=True)
def test_a_server_role_with_the_documented_grants_appends_but_cannot_change(
    db: tuple[str, Engine],
) -> None:
    """docs/security.md's GRANTs, for a role that does not own the tables: appending works,
    UPDATE, DELETE and TRUNCATE are refused by the privileges themselves."""
    url, engine = db
    role = f"polishcell_audit_writer_{os.getpid()}"
    database = engine.url.database
    grants = [
        f'DROP ROLE IF EXISTS "{role}"',
        f'CREATE ROLE "{role}" LOGIN',  # the local server trusts 127.0.0.1: no password
        # docs/security.md's statements, word for word but the names:
        f'GRANT CONNECT ON DATABASE "{database}" TO "{role}"',
        f'GRANT USAGE ON SCHEMA public TO "{role}"',
        f'GRANT SELECT, INSERT, UPDATE, DELETE ON ALL TABLES IN SCHEMA public TO "{role}"',
        f'GRANT USAGE, SELECT ON ALL SEQUENCES IN SCHEMA public TO "{role}"',
        f'REVOKE UPDATE, DELETE, TRUNCATE ON audit_entry FROM "{role}"',
        f'GRANT SELECT, INSERT ON audit_entry TO "{role}"',
        f'GRANT USAGE, SELECT ON SEQUENCE audit_entry_id_seq TO "{role}"',
        f'GRANT SELECT, INSERT, UPDATE ON audit_head TO "{role}"',
    ]
    with engine.begin() as conn:
        for g in grants:
            conn.execute(text(g))
    writer = create_engine(url.replace("postgres@", f"{role}@"))
    try:
        _append(writer, 3)
        assert audit.verify(writer, CELL).intact
        for statement in (
            "UPDATE audit_entry SET who = 'someone else'",
            "DELETE FROM audit_entry",
            "TRUNCATE audit_entry",
        ):
            with pytest.raises(DBAPIError, match="permission denied"), writer.begin() as conn:
                conn.execute(text(statement))
        with pytest.raises(DBAPIError, match="must be owner"), writer.begin() as conn:
            conn.execute(text("DROP TRIGGER audit_entry_no_change ON audit_entry"))
        _drop_triggers(engine)  # the owner may; even then the grants alone refuse
        with pytest.raises(DBAPIError, match="permission denied"), writer.begin() as conn:
            conn.execute(text("DELETE FROM audit_entry WHERE seq = 3"))
        assert len(_rows(engine)) == 3
    finally:
        writer.dispose()
        engine.dispose()
        import psycopg

        with psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)')
            conn.execute(f'DROP ROLE IF EXISTS "{role}"')


# --- verify finds tampering ----------------------------------------------------------------------
@BOTH
@pytest.mark.parametrize(
    "tamper,bad_seq,says",
    [
        ("UPDATE audit_entry SET who = 'someone else' WHERE seq = 3", 3, "#3 (id 3) edited"),
        ("DELETE FROM audit_entry WHERE seq = 3", 3, "entry #3 deleted"),
        ("DELETE FROM audit_entry WHERE seq >= 4", 4, "entry #4 to #5 deleted: the head is at #5"),
    ],
    ids=["edited-middle", "deleted-middle", "deleted-newest"],
)
def test_verify_names_the_first_entry_edited_or_deleted(
    db: tuple[str, Engine], tamper: str, bad_seq: int, says: str
) -> None:
    _, engine = db
    entries = _append(engine, 5)
    check = audit.verify(engine, CELL)
    assert check.intact and check.entries == 5 and check.head.hash == entries[-1].hash
    _drop_triggers(engine)
    with engine.begin() as conn:
        conn.execute(text(tamper))
    check = audit.verify(engine, CELL)
    assert not check.intact and check.bad_seq == bad_seq, check
    assert says in (check.problem or ""), check.problem


@BOTH
def test_verify_finds_an_entry_edited_with_its_hash_recomputed(db: tuple[str, Engine]) -> None:
    _, engine = db
    _append(engine, 4)
    _drop_triggers(engine)
    with Session(engine) as s:
        e = s.exec(select(AuditEntry).where(col(AuditEntry.seq) == 2)).one()
        e.outcome = "refused 409: nothing happened"
        e.hash = audit.hash_of(e)  # the attacker knows the recipe
        s.add(e)
        s.commit()
    check = audit.verify(engine, CELL)
    assert not check.intact and check.bad_seq == 3
    assert "does not follow #2" in (check.problem or "")


@BOTH
def test_deleting_the_newest_entries_with_the_head_leaves_a_shorter_chain(
    db: tuple[str, Engine],
) -> None:
    """What verify cannot see alone: the head moved back with the entries. The head in the
    server's log (the last line said #5) is what finds it; the database now says #3."""
    _, engine = db
    _append(engine, 5)
    logged = audit.head(engine, CELL)
    _drop_triggers(engine)
    with Session(engine) as s:
        s.connection().execute(text("DELETE FROM audit_entry WHERE seq > 3"))
        third = s.exec(select(AuditEntry).where(col(AuditEntry.seq) == 3)).one()
        head = s.get(AuditHead, CELL)
        assert head is not None
        head.seq, head.hash = 3, third.hash
        s.add(head)
        s.commit()
    check = audit.verify(engine, CELL)
    assert check.intact and check.entries == 3
    assert check.head != logged and logged.seq == 5


# --- what an entry holds -------------------------------------------------------------------------
def test_secrets_are_masked_at_any_depth_and_long_detail_is_cut() -> None:
    body = {
        "api_key": "pc_secret",
        "PIN": "1234",
        "nested": [{"station_token": "t", "password": "p", "keyboard": "kept"}],
        "key": "k",
    }
    doc = audit.json.loads(audit.detail_text(body))
    assert doc == {
        "api_key": "***",
        "PIN": "***",
        "nested": [{"station_token": "***", "password": "***", "keyboard": "kept"}],
        "key": "***",
    }
    raw = audit.json.dumps({"api_key": "pc_secret", "label": "x"}).encode()
    assert audit.json.loads(audit.detail_text(raw)) == {"api_key": "***", "label": "x"}
    assert audit.json.loads(audit.detail_text(b"api_key=pc_secret")) == {
        "body_bytes": 17,
        "json": False,
    }  # not JSON: measured, never kept
    long = audit.detail_text({"label": "x" * 10_000})
    assert len(long) <= audit.DETAIL_MAX_BYTES
    assert audit.json.loads(long)["truncated_from_bytes"] > 10_000
    assert audit.clean("a\nb\x00c", 10) == "a?b?c" and audit.clean("x" * 20, 5) == "xxxx…"


@BOTH
def test_a_nul_and_long_fields_are_stored_as_hashed(db: tuple[str, Engine]) -> None:
    _, engine = db
    (e,) = _append(engine, who="x\x00y" + "z" * 500, detail={"label": "a\x00b"})
    (row,) = _rows(engine)
    assert row.who == e.who and len(row.who) == audit.LIMITS["who"] and row.who.startswith("x?y")
    assert audit.json.loads(row.detail) == {"label": "a\x00b"}
    assert audit.verify(engine, CELL).intact


# --- the writer thread ---------------------------------------------------------------------------
@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_the_writer_appends_in_order_and_a_failure_is_said_not_raised(
    db: tuple[str, Engine], capfd: pytest.CaptureFixture[str]
) -> None:
    _, engine = db
    calls = {"n": 0}

    def flaky(e: Engine, cell: str, **fields: Any) -> object:
        calls["n"] += 1
        if fields["target"] == "run 2":
            raise ValueError("the disk is full")
        return audit.append(e, cell, **fields)

    writer = audit.AuditWriter(engine, CELL, appender=flaky)
    writer.start()
    fields = {k: v for k, v in _fields().items() if k != "target"}
    for i in range(1, 6):
        assert writer.submit(**fields, target=f"run {i}")
    writer.stop()
    assert [r.target for r in _rows(engine)] == ["run 1", "run 3", "run 4", "run 5"]
    assert calls["n"] == 5
    out = capfd.readouterr().out
    assert "audit: could not append" in out and "run 2" in out and "the disk is full" in out


def test_a_full_queue_is_said_and_never_blocks(capfd: pytest.CaptureFixture[str]) -> None:
    gate = threading.Event()
    writer = audit.AuditWriter(
        create_engine("sqlite://"), CELL, capacity=2, appender=lambda *a, **k: gate.wait(60)
    )
    writer.start()
    assert writer.submit(**_fields())
    poll(lambda: writer._queue.qsize(), lambda n: n == 0, "the thread taking the first entry")
    # The first is held at the gate: two more fill the queue, and the next is refused at once.
    assert [writer.submit(**_fields()) for _ in range(3)] == [True, True, False]
    assert "audit: queue full" in capfd.readouterr().out
    gate.set()
    writer.stop()


def _fields() -> dict[str, Any]:
    return {
        "who": "A. Operator",
        "role": "operator",
        "location": "local",
        "address": "127.0.0.1",
        "via": "session",
        "action": "POST /api/v1/runs/{run_id}/stop: stop run",
        "target": "run 1",
        "outcome": "ok 200",
        "detail": None,
    }


# --- the command line ----------------------------------------------------------------------------
@BOTH
def test_polishcell_audit_verify_exits_0_when_intact_and_1_naming_the_bad_entry(
    db: tuple[str, Engine], tmp_path: Path
) -> None:
    url, engine = db
    entries = _append(engine, 3)

    def verify(*extra: str) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "POLISHCELL_DATABASE_URL": url, "POLISHCELL_DATA_DIR": str(tmp_path)}
        return subprocess.run(
            [sys.executable, "-m", "app.cli", "audit", "verify", *extra],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )

    ok = verify()
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == f"audit chain intact: 3 entries, head {entries[-1].hash}"
    other = verify("--cell-id", "cell-9")
    assert other.returncode == 0 and "intact: 0 entries" in other.stdout
    _drop_triggers(engine)
    with engine.begin() as conn:
        conn.execute(text("UPDATE audit_entry SET target = 'run 7' WHERE seq = 2"))
    bad = verify()
    assert bad.returncode == 1
    assert "broken: entry #2 (id 2) edited" in bad.stdout, bad.stdout


def test_polishcell_audit_verify_without_a_database_exits_2(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "audit", "verify"],
        capture_output=True,
        text=True,
        env={**os.environ, "POLISHCELL_DATA_DIR": str(tmp_path / "none")},
        timeout=300,
    )
    assert p.returncode == 2 and "there is no database" in p.stderr
    assert not (tmp_path / "none").exists()  # nothing was created by looking


def test_keys_made_and_revoked_on_the_command_line_are_recorded(tmp_path: Path) -> None:
    env = {**os.environ, "POLISHCELL_DATA_DIR": str(tmp_path)}

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "app.cli", *args],
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )

    made = cli("keys", "create", "--role", "operator", "--name", "A. Operator")
    assert made.returncode == 0, made.stderr
    key = made.stdout.strip().splitlines()[0]
    revoked = cli("keys", "revoke", "A. Operator")
    assert revoked.returncode == 0, revoked.stderr
    engine = make_engine(f"sqlite:///{tmp_path / 'polishcell.db'}")
    try:
        created, gone = _rows(engine)
        assert audit.verify(engine, CELL).intact
    finally:
        engine.dispose()
    assert created.action == "polishcell keys create" and created.target == f"key {key[:10]}…"
    assert created.who.endswith(" (command line)") and created.via == "cli"
    assert audit.json.loads(created.detail) == {
        "name": "A. Operator",
        "role": "operator",
        "kind": "person",
        "pin_set": False,
    }
    assert key not in created.detail
    assert gone.action == "polishcell keys revoke" and gone.target.startswith("key 1 (")
    assert gone.outcome == "ok" and gone.prev_hash == created.hash
