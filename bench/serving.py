"""The server the benchmarks measure: `polishcell serve --dev-admin-key` in a process of its own,
on a free port, with a fresh data directory, healthy before it is used and stopped after."""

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
from typing import NamedTuple

from app.subprocs import popen_owned, stop_group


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


@contextmanager
def served(**settings: str) -> Iterator[Served]:
    """`settings` are POLISHCELL_* variables beyond the data directory and the port."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "POLISHCELL_DATA_DIR": tmp, "POLISHCELL_PORT": str(port)}
        env.update({f"POLISHCELL_{k.upper()}": v for k, v in settings.items()})
        proc = popen_owned(
            [sys.executable, "-m", "app.cli", "serve", "--dev-admin-key"],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            assert proc.stdout is not None
            key = ""
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and not key:
                line = proc.stdout.readline()
                if not line and proc.poll() is not None:
                    raise RuntimeError(f"the server exited with {proc.returncode}")
                if "admin key" in line:
                    key = line.rsplit(":", 1)[1].strip()
            # Keep reading what the server prints (its access log): a full pipe would block it.
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            base = f"http://127.0.0.1:{port}"
            wait_healthy(base, deadline)
            yield Served(base, key, proc.pid)
        finally:
            stop_group(proc)
