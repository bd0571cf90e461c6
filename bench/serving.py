"""The server the benchmarks measure: `polishcell serve --dev-admin-key` in a process of its own,
on a free port, with a fresh data directory, healthy before it is used and stopped after; and the
clients the benchmarks load it with (a telemetry socket, requests at a fixed rate).

It may be another checkout's server (`cwd`): the same interpreter, started in that directory and
with it on PYTHONPATH, imports that checkout's code, so a bench can measure a commit before a
change against the working tree after it."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np

# Imported here, not in the client: its import takes seconds on a busy machine, which must not
# fall inside a bench's window.
from app.services.telemetry import unpack_frame
from app.subprocs import popen_owned, stop_group

# A server's start includes its cell process's (`cell_start_timeout_s`, 120 s by default): on a
# machine that other work keeps busy, a minute was not always enough.
START_WAIT_S = 180.0


class Served(NamedTuple):
    base: str  # http://127.0.0.1:<port>
    key: str  # an admin key
    pid: int


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_healthy(base: str, deadline: float) -> None:
    import httpx

    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/api/v1/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError("the server did not become healthy")


def _drain(stream: IO[str]) -> None:
    # Line by line, kept nowhere: a long run's log (a flood of refused keys) would pile up in a
    # single read() until the server ends.
    for _ in stream:
        pass


@contextmanager
def served(cwd: str | Path | None = None, **settings: str) -> Iterator[Served]:
    """`settings` are POLISHCELL_* variables beyond the data directory and the port; `cwd`, another
    checkout whose server to run instead of this one's."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "POLISHCELL_DATA_DIR": tmp, "POLISHCELL_PORT": str(port)}
        env.update({f"POLISHCELL_{k.upper()}": v for k, v in settings.items()})
        if cwd is not None:
            # `-m app.cli` then finds that checkout's `app` before the installed one.
            env["PYTHONPATH"] = str(Path(cwd).resolve())
        proc = popen_owned(
            [sys.executable, "-m", "app.cli", "serve", "--dev-admin-key"],
            cwd=None if cwd is None else str(Path(cwd).resolve()),
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            assert proc.stdout is not None
            key = ""
            deadline = time.monotonic() + START_WAIT_S
            while time.monotonic() < deadline and not key:
                line = proc.stdout.readline()
                if not line and proc.poll() is not None:
                    raise RuntimeError(f"the server exited with {proc.returncode}")
                if "admin key" in line:
                    key = line.rsplit(":", 1)[1].strip()
            # Keep reading what the server prints (its access log): a full pipe would block it.
            threading.Thread(target=_drain, args=(proc.stdout,), daemon=True).start()
            base = f"http://127.0.0.1:{port}"
            wait_healthy(base, deadline)
            yield Served(base, key, proc.pid)
        finally:
            stop_group(proc)


async def telemetry(
    http: Any, base: str, done: asyncio.Event, on_frame: Callable[[np.ndarray], None]
) -> None:
    """One telemetry client until `done`: a ticket from `http` (an httpx.AsyncClient with the
    bench's key), then `on_frame(rows)` for every frame. What refuses it is raised."""
    import websockets

    ticket = (await http.post("/api/v1/ws-ticket")).json()["ticket"]
    url = base.replace("http", "ws", 1) + f"/ws/telemetry?ticket={ticket}"
    # No keepalive pings from this side (a browser sends none): a server that falls seconds
    # behind would otherwise have its sockets closed by the client, and the frames it still
    # sends would go uncounted.
    async with websockets.connect(url, max_size=2**24, ping_interval=None) as ws:
        while not done.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            _, rows = unpack_frame(data)  # type: ignore[arg-type]
            on_frame(rows)


async def at_rate(rps: float, done: asyncio.Event, one: Callable[[], Awaitable[None]]) -> None:
    """Start `one()` `rps` times a second until `done`, on a fixed schedule that never waits for
    an answer (an open-loop load), then wait for those still out."""
    period = 1.0 / rps
    next_t = time.perf_counter()
    pending: set[asyncio.Task[None]] = set()
    while not done.is_set():
        task = asyncio.ensure_future(one())
        pending.add(task)
        task.add_done_callback(pending.discard)
        next_t += period
        await asyncio.sleep(max(0.0, next_t - time.perf_counter()))
    await asyncio.gather(*pending, return_exceptions=True)
