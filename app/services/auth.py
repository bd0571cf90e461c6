"""API keys with roles (viewer < operator < engineer < admin), stored hashed.

Keys are random 32-byte tokens, so a SHA-256 digest is a sufficient hash. A request authenticates by
`X-API-Key`, `Authorization: Bearer`, or the HttpOnly session cookie a browser gets from
`POST /api/v1/session`; websockets also accept a short-lived ticket in the query string. Repeated
failures from one client address are slowed (`FailureThrottle`).
"""

from __future__ import annotations

import asyncio
import hashlib
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from ipaddress import IPv4Address, IPv6Address, ip_address, ip_network

import anyio
import anyio.to_thread
from sqlalchemy import Engine
from sqlmodel import Session, select

from app.tables import ApiKey, Role

KEY_PREFIX = "pc_"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(engine: Engine, role: Role, name: str = "") -> str:
    """Store a new key's hash; return the key itself (shown once)."""
    key = KEY_PREFIX + secrets.token_urlsafe(32)
    with Session(engine) as s:
        s.add(ApiKey(name=name, prefix=key[:10], key_hash=hash_key(key), role=int(role)))
        s.commit()
    return key


def role_of_key(engine: Engine, key: str) -> Role | None:
    if not key or len(key) > 200:
        return None
    return _role_of_digest(engine, hash_key(key))


def _role_of_digest(engine: Engine, digest: str) -> Role | None:
    with Session(engine) as s:
        row = s.exec(select(ApiKey).where(ApiKey.key_hash == digest)).first()
        if row is None or row.revoked:
            return None
        return Role(row.role)


@dataclass
class _Grant:
    role: Role
    expires: float


class TokenStore:
    """Session cookies and websocket tickets: opaque tokens in memory with an expiry."""

    def __init__(self) -> None:
        self._grants: dict[str, _Grant] = {}
        self._lock = threading.Lock()

    def issue(self, role: Role, ttl_s: float) -> str:
        token = secrets.token_urlsafe(32)
        with self._lock:
            now = time.monotonic()
            self._grants = {k: g for k, g in self._grants.items() if g.expires > now}
            self._grants[token] = _Grant(role, now + ttl_s)
        return token

    def role(self, token: str, consume: bool = False) -> Role | None:
        with self._lock:
            g = self._grants.get(token)
            if g is None or g.expires <= time.monotonic():
                return None
            if consume:
                del self._grants[token]
            return g.role

    def revoke(self, token: str) -> None:
        with self._lock:
            self._grants.pop(token, None)


class KeyCache:
    """API keys checked against the database off the event loop, and trusted for `ttl_s` after.

    The lookups have a small thread pool of their own, so a request that only needs its key
    checked (the e-stop) never queues behind the database work of other requests; requests that
    arrive together with the same key share one lookup. Use from the event loop only."""

    def __init__(self, engine: Engine, ttl_s: float, threads: int = 2) -> None:
        self.engine = engine
        self.ttl_s = ttl_s
        self._limiter = anyio.CapacityLimiter(threads)
        self._known: dict[str, _Grant] = {}
        self._inflight: dict[str, asyncio.Future[Role | None]] = {}

    async def role(self, key: str) -> Role | None:
        if not key or len(key) > 200:
            return None
        digest = hash_key(key)
        g = self._known.get(digest)
        if g is not None and g.expires > time.monotonic():
            return g.role
        lookup = self._inflight.get(digest)
        if lookup is None:
            lookup = asyncio.ensure_future(self._lookup(digest))
            self._inflight[digest] = lookup
            lookup.add_done_callback(lambda _: self._inflight.pop(digest, None))
        return await asyncio.shield(lookup)

    async def _lookup(self, digest: str) -> Role | None:
        now = time.monotonic()
        role = await anyio.to_thread.run_sync(
            _role_of_digest, self.engine, digest, limiter=self._limiter
        )
        if role is None:
            self._known.pop(digest, None)
        elif self.ttl_s > 0:
            if len(self._known) > 10_000:
                self._known.clear()
            self._known[digest] = _Grant(role, now + self.ttl_s)
        return role


# --- slowing repeated failures -------------------------------------------------------------------
@dataclass
class _Failures:
    count: int
    last: float


class FailureThrottle:
    """Failed authentications per client address: the first `free` within a window are answered
    at once, each further one waits `delay_s`, twice that the next time, up to `max_delay_s`. A
    success from the address forgets its failures; so does `window_s` without one. At most
    `capacity` addresses are remembered (the least recently failing are forgotten first).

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

    def succeeded(self, client: str) -> None:
        self._table.pop(client, None)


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
