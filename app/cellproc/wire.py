"""The messages between the server and the cell process, over a Unix stream socket.

A message is a 4-byte big-endian length and a pickle. Pickle is safe here only because the socket
is reachable by nobody else: it lives in a directory of mode 0700, and each side checks its peer's
user id (`SO_PEERCRED`) before it reads a byte. Both sides read without blocking into a `Framer`,
which hands out whole messages.

Server → cell:  ("hello", {"pid"}) · ("cmd", id, command) · ("query", id, name, args) ·
                ("beat",) · ("run", run_id | None, cursor) · ("bye",)
Cell → server:  ("welcome", {...}) · ("done", id, row, result, error, extra)
                · ("answer", id, value, error)
                · ("event", SafetyEvent, tripped) · ("state", {...})
"""

from __future__ import annotations

import hashlib
import os
import pickle
import socket
import struct
from pathlib import Path
from typing import Any

HEADER = struct.Struct(">I")
MAX_MESSAGE = 64 << 20  # a scene or a model is large; anything past this is a broken peer


class WireError(RuntimeError):
    """The peer sent something that is not a message, or is not who it should be."""


def pack(msg: tuple[Any, ...]) -> bytes:
    body = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
    return HEADER.pack(len(body)) + body


class Framer:
    """Bytes in, whole messages out."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[Any, ...]]:
        self._buf += data
        out: list[tuple[Any, ...]] = []
        while len(self._buf) >= HEADER.size:
            (n,) = HEADER.unpack_from(self._buf)
            if n > MAX_MESSAGE:
                raise WireError(f"a message of {n} bytes: the peer is broken")
            if len(self._buf) < HEADER.size + n:
                break
            body = bytes(self._buf[HEADER.size : HEADER.size + n])
            del self._buf[: HEADER.size + n]
            out.append(pickle.loads(body))
        return out


def check_peer(sock: socket.socket) -> None:
    """Only a process of our own user may talk to the cell (or be the cell)."""
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    _pid, uid, _gid = struct.unpack("3i", creds)
    if uid != os.getuid():
        raise WireError(f"a peer of user {uid} is not allowed (this is user {os.getuid()})")


def runtime_dir() -> Path:
    """A directory of our own for the cell's socket (short: a socket path has at most 107
    bytes), mode 0700."""
    base = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    d = Path(base) / f"polishcell-{os.getuid()}"
    d.mkdir(mode=0o700, exist_ok=True)
    st = d.stat()
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise WireError(f"{d} must belong to this user and be private (mode 0700)")
    return d


def socket_path(cell_id: str, data_dir: Path) -> Path:
    """The cell's socket: one per cell id and data directory, so that `polishcell cell` and
    `polishcell serve` with the same settings find each other, and two installations (or two
    tests) on one machine never do."""
    digest = hashlib.sha256(str(data_dir.resolve()).encode()).hexdigest()[:10]
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in cell_id)[:40]
    return runtime_dir() / f"{safe}-{digest}.sock"
