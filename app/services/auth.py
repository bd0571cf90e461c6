"""API keys with roles (viewer < operator < engineer < admin), stored hashed, each belonging to a
named person or system; local stations; session cookies and websocket tickets.

Keys are random 32-byte tokens, so a SHA-256 digest is a sufficient hash; a person's PIN is short,
so it is salted and stretched (PBKDF2). A request authenticates by `X-API-Key`, `Authorization:
Bearer`, or the HttpOnly session cookie a browser gets from `POST /api/v1/session` (by a key, or
at a local station by a name and PIN); websockets also accept a short-lived ticket in the query
string. A cookie is never a ticket, nor a ticket a cookie. Repeated failures from one client
address are slowed (`FailureThrottle`).
"""

from __future__ import annotations

import asyncio
import enum
import hashlib
import hmac
import re
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from ipaddress import IPv4Address, IPv6Address, ip_address, ip_network
from typing import Generic, TypeVar

import anyio
import anyio.to_thread
from sqlalchemy import Engine
from sqlmodel import Session, select

from app.tables import ApiKey, Role, Station

V = TypeVar("V")
R = TypeVar("R", ApiKey, Station)

KEY_PREFIX = "pc_"
STATION_PREFIX = "st_"
PIN_ITERATIONS = 60_000  # PBKDF2-SHA256: a PIN has few digits, so each guess must cost work


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def hash_pin(pin: str, salt: bytes | None = None) -> str:
    """`pbkdf2_sha256$iterations$salt$digest` (hex), salted per person."""
    salt = salt if salt is not None else secrets.token_bytes(16)
    digest = hashlib.pbkdf2_hmac("sha256", pin.encode(), salt, PIN_ITERATIONS)
    return f"pbkdf2_sha256${PIN_ITERATIONS}${salt.hex()}${digest.hex()}"


def pin_matches(pin: str, stored: str | None) -> bool:
    if not stored:
        return False
    try:
        algo, iterations, salt, digest = stored.split("$")
        got = hashlib.pbkdf2_hmac("sha256", pin.encode(), bytes.fromhex(salt), int(iterations))
    except ValueError:
        return False
    return algo == "pbkdf2_sha256" and hmac.compare_digest(got.hex(), digest)


PIN_PATTERN = re.compile(r"^[0-9]{4,12}$")


def check_pin(pin: str) -> str:
    if not PIN_PATTERN.match(pin):
        raise ValueError("a PIN is 4 to 12 digits")
    return pin


class KeyKind(enum.StrEnum):
    PERSON = "person"
    SYSTEM = "system"  # the MES, a script: signs in by its key only


@dataclass(frozen=True)
class Holder:
    """Whom a key (and every session made from it) belongs to."""

    key_id: int
    name: str
    role: Role
    kind: str = KeyKind.PERSON.value


def create_key(
    engine: Engine,
    role: Role,
    name: str = "",
    *,
    kind: KeyKind = KeyKind.PERSON,
    pin: str | None = None,
) -> str:
    """Store a new key's hash (and its holder's PIN, hashed); return the key itself (shown
    once). Without a name the key is named by its prefix."""
    key = KEY_PREFIX + secrets.token_urlsafe(32)
    if pin is not None:
        check_pin(pin)
    with Session(engine) as s:
        s.add(
            ApiKey(
                name=name or f"key {key[:10]}",
                kind=kind.value,
                prefix=key[:10],
                key_hash=hash_key(key),
                role=int(role),
                pin_hash=hash_pin(pin) if pin is not None else None,
            )
        )
        s.commit()
    return key


def revoke_key(engine: Engine, which: str) -> ApiKey:
    """Revoke the key with this id, prefix or name (exactly one); LookupError otherwise."""
    with Session(engine) as s:
        rows = [r for r in s.exec(select(ApiKey)).all() if which in (str(r.id), r.prefix, r.name)]
        if len(rows) != 1:
            raise LookupError(
                f"no key matches {which!r}" if not rows else f"{len(rows)} keys match {which!r}"
            )
        return _revoked(s, rows[0])


def _revoked(s: Session, row: R) -> R:
    """Mark a key or a station revoked, now, and store it."""
    row.revoked, row.revoked_at = True, datetime.now(UTC)
    s.add(row)
    s.commit()
    s.refresh(row)
    return row


def _holder(row: ApiKey | None) -> Holder | None:
    if row is None or row.revoked or row.id is None:
        return None
    return Holder(row.id, row.name, Role(row.role), row.kind)


def _holder_of_digest(engine: Engine, digest: str) -> Holder | None:
    with Session(engine) as s:
        return _holder(s.exec(select(ApiKey).where(ApiKey.key_hash == digest)).first())


def holder_by_pin(engine: Engine, name: str, pin: str) -> Holder | None:
    """The person of this name whose PIN this is (not revoked), or None. Every key of the name
    with a PIN is tried, so two keys of one person each sign in by their own PIN."""
    with Session(engine) as s:
        rows = s.exec(
            select(ApiKey).where(ApiKey.name == name, ApiKey.kind == KeyKind.PERSON.value)
        ).all()
        for row in rows:
            if not row.revoked and pin_matches(pin, row.pin_hash):
                return _holder(row)
    return None


# --- stations ------------------------------------------------------------------------------------
def create_station(engine: Engine, name: str) -> str:
    """Store a new station's token hash; return the token (shown once)."""
    token = STATION_PREFIX + secrets.token_urlsafe(32)
    with Session(engine) as s:
        if s.exec(select(Station).where(Station.name == name)).first() is not None:
            raise ValueError(f"a station named {name!r} exists already")
        s.add(Station(name=name, token_hash=hash_key(token)))
        s.commit()
    return token


def revoke_station(engine: Engine, name: str) -> Station:
    with Session(engine) as s:
        row = s.exec(select(Station).where(Station.name == name)).first()
        if row is None:
            raise LookupError(f"no station named {name!r}")
        return _revoked(s, row)


def station_of_digest(engine: Engine, digest: str) -> str | None:
    """The name of the station whose token has this digest, unless revoked."""
    with Session(engine) as s:
        row = s.exec(select(Station).where(Station.token_hash == digest)).first()
        return None if row is None or row.revoked else row.name


class LocalStations:
    """Which client addresses are screens at the cell: the networks of POLISHCELL_LOCAL_STATIONS.
    A station beyond loopback (or any, with `tokens="always"`) also needs its token."""

    def __init__(self, networks: Sequence[str], tokens: str) -> None:
        self.networks = [ip_network(n, strict=False) for n in networks]
        self.tokens = tokens  # "network" (beyond loopback), "always" or "never"

    def listed(self, address: str) -> bool:
        try:
            ip = ip_address(address)
        except ValueError:
            return False
        return any(ip in net for net in self.networks)

    def needs_token(self, address: str) -> bool:
        if self.tokens == "always":
            return True
        if self.tokens == "never":
            return False
        try:
            return not ip_address(address).is_loopback
        except ValueError:
            return True


# --- sessions and tickets ------------------------------------------------------------------------
class Grant(enum.StrEnum):
    SESSION = "session"  # a browser's cookie
    TICKET = "ticket"  # a websocket's single-use ticket


@dataclass
class _Grant:
    holder: Holder
    expires: float
    last_active: float = 0.0
    by_pin: bool = False


@dataclass(frozen=True)
class Granted:
    holder: Holder
    idle_s: float  # since the session's last command or activity
    by_pin: bool


class TokenStore:
    """Session cookies and websocket tickets: opaque tokens in memory with an expiry, one store of
    each kind, so that neither is ever taken for the other (nor spent as the other)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._grants: dict[Grant, dict[str, _Grant]] = {g: {} for g in Grant}
        self._lock = threading.Lock()
        self._clock = clock

    def issue(self, holder: Holder, ttl_s: float, kind: Grant, by_pin: bool = False) -> str:
        token = secrets.token_urlsafe(32)
        with self._lock:
            now = self._clock()
            store = {k: g for k, g in self._grants[kind].items() if g.expires > now}
            store[token] = _Grant(holder, now + ttl_s, now, by_pin)
            self._grants[kind] = store
        return token

    def get(self, token: str, kind: Grant, consume: bool = False) -> Granted | None:
        with self._lock:
            g = self._grants[kind].get(token)
            now = self._clock()
            if g is None or g.expires <= now:
                return None
            if consume:
                del self._grants[kind][token]
            return Granted(g.holder, now - g.last_active, g.by_pin)

    def touch(self, token: str) -> None:
        """A command or activity on a session: its idle time starts again."""
        with self._lock:
            g = self._grants[Grant.SESSION].get(token)
            if g is not None:
                g.last_active = self._clock()

    def revoke(self, token: str) -> None:
        with self._lock:
            self._grants[Grant.SESSION].pop(token, None)

    def revoke_key(self, key_id: int) -> None:
        """End every session and ticket made from a key (it was revoked)."""
        with self._lock:
            for kind in Grant:
                self._grants[kind] = {
                    k: g for k, g in self._grants[kind].items() if g.holder.key_id != key_id
                }


class CachedLookup(Generic[V]):
    """A digest looked up in the database off the event loop, and trusted for `ttl_s` after.

    The lookups have a small thread pool of their own, so a request that only needs its key
    checked (the STOP) never queues behind the database work of other requests; requests that
    arrive together with the same digest share one lookup. Use from the event loop only."""

    def __init__(
        self,
        engine: Engine,
        ttl_s: float,
        fn: Callable[[Engine, str], V | None],
        threads: int = 2,
        digest: Callable[[str], str] = hash_key,
    ) -> None:
        self.engine = engine
        self.ttl_s = ttl_s
        self._fn = fn
        self._digest = digest
        self._limiter = anyio.CapacityLimiter(threads)
        self._known: dict[str, tuple[V, float]] = {}
        self._inflight: dict[str, asyncio.Future[V | None]] = {}

    async def get(self, secret: str) -> V | None:
        if not secret or len(secret) > 200:
            return None
        digest = self._digest(secret)
        known = self._known.get(digest)
        if known is not None and known[1] > time.monotonic():
            return known[0]
        lookup = self._inflight.get(digest)
        if lookup is None:
            lookup = asyncio.ensure_future(self._lookup(digest))
            self._inflight[digest] = lookup
            lookup.add_done_callback(lambda _: self._inflight.pop(digest, None))
        return await asyncio.shield(lookup)

    async def _lookup(self, digest: str) -> V | None:
        now = time.monotonic()
        value = await anyio.to_thread.run_sync(self._fn, self.engine, digest, limiter=self._limiter)
        if value is None:
            self._known.pop(digest, None)
        elif self.ttl_s > 0:
            if len(self._known) > 10_000:
                self._known.clear()
            self._known[digest] = (value, now + self.ttl_s)
        return value


class KeyCache(CachedLookup[Holder]):
    """API keys: whom a key belongs to."""

    def __init__(self, engine: Engine, ttl_s: float, threads: int = 2) -> None:
        super().__init__(engine, ttl_s, _holder_of_digest, threads)


def _holder_of_id(engine: Engine, key_id: str) -> Holder | None:
    with Session(engine) as s:
        return _holder(s.get(ApiKey, int(key_id)))


class KeyIdCache(CachedLookup[Holder]):
    """Keys by id: a session's key, checked again so that revoking a key ends its sessions."""

    def __init__(self, engine: Engine, ttl_s: float, threads: int = 1) -> None:
        super().__init__(engine, ttl_s, _holder_of_id, threads, digest=str)


class StationCache(CachedLookup[str]):
    """Station tokens: the station's name."""

    def __init__(self, engine: Engine, ttl_s: float, threads: int = 1) -> None:
        super().__init__(engine, ttl_s, station_of_digest, threads)


# --- slowing repeated failures -------------------------------------------------------------------
@dataclass
class _Failures:
    count: int
    last: float


class FailureThrottle:
    """Failed authentications per client address: the first `free` within a window are answered
    at once, each further one waits `delay_s`, twice that the next time, up to `max_delay_s`.
    Failures are forgotten only `window_s` after the last one: a valid credential from the same
    address forgets nothing (a guesser that holds one key would otherwise clear its count with it
    between guesses), and it is never held. At most `capacity` addresses are remembered (the least
    recently failing are forgotten first).

    It slows one client that guesses in sequence; a client's requests in parallel each wait their
    own delay. Use from the event loop only."""

    def __init__(
        self,
        *,
        free: int,
        window_s: float,
        delay_s: float,
        max_delay_s: float,
        capacity: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.free = free
        self.window_s = window_s
        self.delay_s = delay_s
        self.max_delay_s = max_delay_s
        self.capacity = capacity
        self._clock = clock
        self._table: OrderedDict[str, _Failures] = OrderedDict()

    def __len__(self) -> int:
        return len(self._table)

    def failed(self, client: str) -> float:
        """Count a failure from `client`; the seconds its answer is to wait (0 while free)."""
        now = self._clock()
        entry = self._table.pop(client, None)
        if entry is None or now - entry.last > self.window_s:
            entry = _Failures(0, now)
        entry.count += 1
        entry.last = now
        self._table[client] = entry  # the most recent last
        while len(self._table) > self.capacity:
            self._table.popitem(last=False)
        over = entry.count - self.free
        if over <= 0:
            return 0.0
        return min(self.delay_s * 2.0 ** min(over - 1, 64), self.max_delay_s)


def client_address(peer: str | None, forwarded_for: str | None, trusted: Sequence[str]) -> str:
    """Who a request comes from: the socket's peer, unless the peer is one of the `trusted` proxies
    (addresses or networks); then X-Forwarded-For is read from the right, past every trusted hop,
    to the first that is not (a client cannot spoof the hops a trusted proxy appended)."""
    if peer is None:
        return "unknown"
    if not trusted or not forwarded_for:
        return peer
    networks = [ip_network(t) for t in trusted]

    def is_trusted(addr: str) -> bool:
        try:
            ip: IPv4Address | IPv6Address = ip_address(addr)
        except ValueError:
            return False
        return any(ip in net for net in networks)

    client = peer
    for hop in reversed(forwarded_for.split(",")):
        if not is_trusted(client):
            break
        try:
            client = str(ip_address(hop.strip()))
        except ValueError:  # not an address: what stands to its right is the last one known
            break
    return client
