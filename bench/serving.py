"""The server the benchmarks measure: `polishcell serve --dev-admin-key` in a process of its own,
on a free port, with a fresh data directory, healthy before it is used and stopped after.

It may be another checkout's server (`cwd`): the same interpreter, started in that directory and
with it on PYTHONPATH, imports that checkout's code, so a bench can measure a commit before a
change against the working tree after it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, NamedTuple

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
