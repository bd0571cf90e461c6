"""The audit log: every command that changed the cell or its data, who gave it, from where, when,
and what came of it, in an append-only chain of hashes, one chain per cell.

Each entry's `hash` is the SHA-256 of a canonical JSON of its other columns and `prev_hash`, the
hash of the cell's entry before it (the first follows `GENESIS`). The chain's head (`audit_head`:
the newest seq and hash) is locked while an entry is appended, so that no two entries of a cell
get one seq, from threads or processes: on PostgreSQL by `SELECT ... FOR UPDATE`, on SQLite by
the write lock its first statement takes, and in one process by a thread lock per engine too.
The database refuses to change or delete entries (migration 0008); `verify` finds an entry
changed or deleted by someone who got past that: a hash that does not match its entry, a gap in
the seqs, or a head beyond the newest entry. The head's hash also goes to the server's log every
`audit_head_log_s`, so that deleting the newest entries together with the head is found against
the log.

Requests are recorded by the API's middleware (`app.api.routes.audit.AuditTrail`) through one
`AuditWriter` thread; the command line and the services call `append` themselves. Blocking:
call `append`, `verify` and the queries from a worker thread.
"""

from __future__ import annotations

import hashlib
import json
import queue
import threading
import time
import weakref
from collections.abc import Callable, Iterator, Mapping
from datetime import UTC, datetime
from typing import Any, NamedTuple

from sqlalchemy import Engine, func
from sqlalchemy.exc import OperationalError
from sqlmodel import Session, col, select

from app.tables import AuditEntry, AuditHead

GENESIS = "0" * 64  # what the first entry of a chain follows
UNKNOWN = "unknown"  # who and where, for a request no one was identified for
MASK = "***"
SECRET_FIELDS = frozenset({"api_key", "pin", "token", "key", "password"})
DETAIL_MAX_BYTES = 4096

# The longest text each column keeps (the table's lengths); longer is cut, before hashing.
LIMITS = {
    "cell_id": 64,
    "who": 200,
    "role": 16,
    "location": 16,
    "address": 100,
    "via": 16,
    "action": 300,
    "target": 300,
    "outcome": 400,
}
HASHED = (
    "cell_id",
    "seq",
    "at",
    "who",
    "role",
    "location",
    "address",
    "via",
    "action",
    "target",
    "outcome",
    "detail",
    "prev_hash",
)

# One appender at a time per engine in this process. Per engine, not per process: two engines (as
# two processes would) are kept apart by the database's own lock alone, which the tests rely on.
_LOCKS: weakref.WeakKeyDictionary[Engine, threading.Lock] = weakref.WeakKeyDictionary()
_LOCKS_LOCK = threading.Lock()


def _lock_of(engine: Engine) -> threading.Lock:
    with _LOCKS_LOCK:
        lock = _LOCKS.get(engine)
        if lock is None:
            lock = _LOCKS[engine] = threading.Lock()
        return lock


# --- what an entry holds -------------------------------------------------------------------------
def _is_secret(name: str) -> bool:
    n = name.lower()
    return n in SECRET_FIELDS or any(n.endswith("_" + s) for s in SECRET_FIELDS)


def redact(value: Any) -> Any:
    """`value` with every secret field's value (api_key, pin, token, key, password, and names
    ending in one of them, such as station_token) replaced by "***", at any depth."""
    if isinstance(value, Mapping):
        return {str(k): MASK if _is_secret(str(k)) else redact(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [redact(v) for v in value]
    return value


def canonical(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def body_value(raw: bytes) -> Any:
    """A request's body as JSON (None when empty); what is not JSON is only measured, never kept:
    its secrets could not be found to mask."""
    if not raw:
        return None
    try:
        return json.loads(raw, parse_constant=str)  # NaN and Infinity kept as their names
    except (ValueError, RecursionError):
        return {"body_bytes": len(raw), "json": False}


def detail_text(value: Any) -> str:
    """The entry's detail: `value` (raw bytes are a request's body: `body_value`) redacted, as
    canonical JSON of at most DETAIL_MAX_BYTES. ASCII only (NUL and the like escaped:
    PostgreSQL's text refuses a NUL). Longer detail keeps its start, inside a JSON object that
    says how long the whole was."""
    if isinstance(value, bytes | bytearray):
        value = body_value(bytes(value))
    try:
        text = json.dumps(redact(value), sort_keys=True, separators=(",", ":"), default=str)
    except RecursionError:
        text = json.dumps({"too_deep": True})
    if len(text) <= DETAIL_MAX_BYTES:
        return text
    start = text[: DETAIL_MAX_BYTES - 100]
    return json.dumps({"truncated_from_bytes": len(text), "start": start}, sort_keys=True)


def clean(text: object, limit: int) -> str:
    """One line of at most `limit` characters: control characters become "?" (no NUL for the
    database, no line breaks in the log or the CSV), longer text is cut and ends with "…"."""
    s = "".join("?" if ord(c) < 32 or ord(c) == 127 else c for c in str(text))
    return s if len(s) <= limit else s[: limit - 1] + "…"


def at_text(at: datetime) -> str:
    """The time as hashed: UTC to the microsecond (what both databases keep)."""
    aware = at if at.tzinfo is not None else at.replace(tzinfo=UTC)
    return aware.astimezone(UTC).isoformat(timespec="microseconds")


def entry_hash(fields: Mapping[str, Any]) -> str:
    """The SHA-256 (hex) of the canonical JSON of an entry's HASHED fields."""
    doc = {name: fields[name] for name in HASHED}
    doc["at"] = at_text(fields["at"])
    return hashlib.sha256(canonical(doc).encode("utf-8")).hexdigest()


def hash_of(e: AuditEntry) -> str:
    return entry_hash({name: getattr(e, name) for name in HASHED})


def _text(value: Any) -> str | None:
    """A role or a location as stored: an enum's name or value in lower case."""
    if value is None:
        return None
    if isinstance(value, str):
        return value
    name = getattr(value, "name", None)
    return str(name).lower() if name is not None else str(value)


def _fields(cell_id: str, at: datetime | None, **given: Any) -> dict[str, Any]:
    role = _text(given.pop("role"))
    location = given.pop("location")
    location = UNKNOWN if location is None else getattr(location, "value", location)
    detail = detail_text(given.pop("detail"))
    out: dict[str, Any] = {
        "cell_id": clean(cell_id, LIMITS["cell_id"]),
        "at": at or datetime.now(UTC),
        "role": None if role is None else clean(role, LIMITS["role"]),
        "location": clean(location, LIMITS["location"]),
        "detail": detail,
    }
    for name, value in given.items():
        if name == "via" and value is None:
            out[name] = None
        else:
            out[name] = clean(getattr(value, "value", value), LIMITS[name])
    return out


# --- appending -----------------------------------------------------------------------------------
def _claim_head(dialect: str, cell_id: str) -> Any:
    """An INSERT of the cell's empty head that does nothing when the head exists. As the
    transaction's first statement it also takes SQLite's write lock before anything is read."""
    if dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as pg_insert

        stmt: Any = pg_insert(AuditHead)
    else:
        from sqlalchemy.dialects.sqlite import insert as sqlite_insert

        stmt = sqlite_insert(AuditHead)
    return stmt.values(cell_id=cell_id, seq=0, hash=GENESIS).on_conflict_do_nothing(
        index_elements=["cell_id"]
    )


def append(
    engine: Engine,
    cell_id: str,
    *,
    who: str,
    role: Any,
    location: Any,
    address: str,
    via: Any,
    action: str,
    target: str,
    outcome: str,
    detail: Any,
    at: datetime | None = None,
) -> AuditEntry:
    """Append one entry to the cell's chain in one transaction: lock the head, chain the entry to
    it, insert the entry, move the head. `role` and `location` may be enums (stored by name and
    value) or text; `detail` is any JSON-able value, stored redacted (`detail_text`)."""
    fields = _fields(
        cell_id,
        at,
        who=who,
        role=role,
        location=location,
        address=address,
        via=via,
        action=action,
        target=target,
        outcome=outcome,
        detail=detail,
    )
    cell = fields["cell_id"]
    with _lock_of(engine), Session(engine, expire_on_commit=False) as s:
        with s.begin():
            s.execute(_claim_head(engine.dialect.name, cell))
            head = s.exec(
                select(AuditHead).where(col(AuditHead.cell_id) == cell).with_for_update()
            ).one()
            chained = {**fields, "seq": head.seq + 1, "prev_hash": head.hash}
            entry = AuditEntry(**chained, hash=entry_hash(chained))
            s.add(entry)
            head.seq, head.hash = entry.seq, entry.hash
            s.add(head)
        return entry


class Head(NamedTuple):
    seq: int  # 0: nothing appended yet
    hash: str


def head(engine: Engine, cell_id: str) -> Head:
    """The cell's chain head as stored (seq 0 and GENESIS before the first entry)."""
    with Session(engine) as s:
        row = s.get(AuditHead, cell_id)
        return Head(0, GENESIS) if row is None else Head(row.seq, row.hash)


# --- checking the chain --------------------------------------------------------------------------
class ChainCheck(NamedTuple):
    intact: bool
    entries: int  # how many were checked (up to the first bad one)
    head: Head  # the newest entry's seq and hash (as found, when intact)
    problem: str | None = None  # the first bad entry, in words
    bad_seq: int | None = None  # the seq the problem is at

    def text(self, cell_id: str) -> str:
        if self.intact:
            return f"audit chain intact: {self.entries} entries, head {self.head.hash}"
        return f"audit chain of {cell_id} broken: {self.problem}"


def verify(engine: Engine, cell_id: str, *, batch: int = 1000) -> ChainCheck:
    """Walk the cell's chain from its first entry: recompute every hash, check that the seqs have
    no gap and that each entry follows the one before, and compare the end with the head row. The
    head is read first: an entry appended while the walk runs is checked as part of the chain."""
    with Session(engine) as s:
        row = s.get(AuditHead, cell_id)
        stored = None if row is None else Head(row.seq, row.hash)
        entries = s.exec(
            select(AuditEntry)
            .where(col(AuditEntry.cell_id) == cell_id)
            .order_by(col(AuditEntry.seq))
            .execution_options(yield_per=batch)
        )
        n = 0
        last = Head(0, GENESIS)
        for e in entries:
            expected = last.seq + 1
            if e.seq != expected:
                return _broken(
                    n,
                    last,
                    expected,
                    f"entry {_span(expected, e.seq - 1)} deleted: the chain "
                    + (f"goes from #{last.seq} to #{e.seq}" if n else f"starts at #{e.seq}"),
                )
            if hash_of(e) != e.hash:
                return _broken(
                    n,
                    last,
                    e.seq,
                    f"entry #{e.seq} (id {e.id}) edited: its hash does not match what it holds",
                )
            if e.prev_hash != last.hash:
                return _broken(
                    n,
                    last,
                    e.seq,
                    f"entry #{e.seq} (id {e.id}) does not follow #{last.seq}: "
                    f"its prev_hash is not that entry's hash (#{last.seq} edited and its hash "
                    "recomputed, or replaced)",
                )
            if stored is not None and e.seq == stored.seq and e.hash != stored.hash:
                return _broken(
                    n,
                    last,
                    e.seq,
                    f"entry #{e.seq} (id {e.id}) is not the one the head holds: "
                    f"the head says {stored.hash}",
                )
            n += 1
            last = Head(e.seq, e.hash)
    if stored is None:
        if n == 0:
            return ChainCheck(True, 0, last)
        return _broken(n, last, 1, f"the head of {cell_id} is missing, with {n} entries stored")
    if stored.seq > last.seq:
        gone = _span(last.seq + 1, stored.seq)
        return _broken(
            n,
            last,
            last.seq + 1,
            f"entry {gone} deleted: the head is at #{stored.seq}, the newest entry is #{last.seq}",
        )
    return ChainCheck(True, n, last)


def _span(first: int, last: int) -> str:
    return f"#{first}" if first == last else f"#{first} to #{last}"


def _broken(n: int, last: Head, seq: int, problem: str) -> ChainCheck:
    return ChainCheck(False, n, last, problem, seq)


# --- reading it ----------------------------------------------------------------------------------
def _filtered(
    q: Any,
    *,
    cell_id: str,
    who: str | None,
    action: str | None,
    location: str | None,
    since: datetime | None,
    until: datetime | None,
    outcome: str | None,
) -> Any:
    q = q.where(col(AuditEntry.cell_id) == cell_id)
    if who is not None:
        q = q.where(col(AuditEntry.who) == who)
    if action is not None:
        q = q.where(col(AuditEntry.action).contains(action, autoescape=True))
    if location is not None:
        q = q.where(col(AuditEntry.location) == location)
    if since is not None:
        q = q.where(col(AuditEntry.at) >= _aware(since))
    if until is not None:
        q = q.where(col(AuditEntry.at) <= _aware(until))
    if outcome is not None:
        q = q.where(col(AuditEntry.outcome).startswith(outcome, autoescape=True))
    return q


def _aware(at: datetime) -> datetime:
    return at if at.tzinfo is not None else at.replace(tzinfo=UTC)


def list_entries(
    s: Session,
    *,
    cell_id: str,
    who: str | None = None,
    action: str | None = None,
    location: str | None = None,
    since: datetime | None = None,
    until: datetime | None = None,
    outcome: str | None = None,
    before_seq: int | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[AuditEntry], int]:
    """A page of the cell's entries matching every filter given, newest first, and how many
    match in all (before the cursor and the paging). `who` and `location` are exact, `action` a
    substring, `outcome` a prefix ("refused"); `since` and `until` bound `at`, both inclusive;
    `before_seq` continues a listing below the last seq it showed."""
    filters: dict[str, Any] = {
        "cell_id": cell_id,
        "who": who,
        "action": action,
        "location": location,
        "since": since,
        "until": until,
        "outcome": outcome,
    }
    total = int(s.exec(_filtered(select(func.count()).select_from(AuditEntry), **filters)).one())
    q = _filtered(select(AuditEntry), **filters)
    if before_seq is not None:
        q = q.where(col(AuditEntry.seq) < before_seq)
    page = s.exec(q.order_by(col(AuditEntry.seq).desc()).offset(offset).limit(limit)).all()
    return list(page), total


def iter_entries(
    engine: Engine, *, page: int = 500, limit: int | None = None, **filters: Any
) -> Iterator[AuditEntry]:
    """Every entry `list_entries` would match (newest first, from `before_seq`), read a page at a
    time, each in a short session of its own: a slow reader holds no connection between pages."""
    before = filters.pop("before_seq", None)
    left = limit
    while left is None or left > 0:
        n = page if left is None else min(page, left)
        with Session(engine) as s:
            rows, _ = list_entries(s, **filters, before_seq=before, limit=n)
        yield from rows
        if len(rows) < n:
            return
        before = rows[-1].seq
        if left is not None:
            left -= len(rows)


# --- the requests' writer ------------------------------------------------------------------------
Appender = Callable[..., object]


class AuditWriter:
    """One thread that appends the requests' entries in the order they were submitted, so that
    no response waits for the database. A failed append is said in the log, with what it was,
    and never reaches the request; a busy database is tried again a few times first."""

    RETRIES = 3

    def __init__(
        self, engine: Engine, cell_id: str, *, capacity: int = 10_000, appender: Appender = append
    ) -> None:
        self.engine = engine
        self.cell_id = cell_id
        self.appender = appender  # `append`; replaceable, to watch the thread in tests
        self._queue: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=capacity)
        self._thread = threading.Thread(target=self._run, name="audit-writer", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def submit(self, **fields: Any) -> bool:
        """Queue an entry (`append`'s keyword arguments); False, said in the log, when the queue
        is full (the database has not kept up with `capacity` entries)."""
        try:
            self._queue.put_nowait(fields)
        except queue.Full:
            print(f"audit: queue full, not recorded: {_said(fields)}", flush=True)
            return False
        return True

    def stop(self, timeout_s: float = 10.0) -> None:
        """Append what is queued (for up to `timeout_s`), then end the thread."""
        if not self._thread.is_alive():
            return
        try:
            self._queue.put(None, timeout=timeout_s)
        except queue.Full:
            print("audit: the writer is stuck; entries still queued are lost", flush=True)
            return
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            fields = self._queue.get()
            if fields is None:
                return
            for attempt in range(1, self.RETRIES + 1):
                try:
                    self.appender(self.engine, self.cell_id, **fields)
                    break
                except OperationalError as exc:  # locked, or the connection dropped
                    if attempt == self.RETRIES:
                        print(f"audit: could not append {_said(fields)}: {exc!r}", flush=True)
                    else:
                        time.sleep(0.2 * attempt)
                except Exception as exc:
                    print(f"audit: could not append {_said(fields)}: {exc!r}", flush=True)
                    break


def _said(fields: Mapping[str, Any]) -> str:
    return clean(
        f"{fields.get('who')} {fields.get('action')} {fields.get('target', '')} -> "
        f"{fields.get('outcome')}",
        300,
    )
