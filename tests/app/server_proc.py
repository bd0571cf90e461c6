"""The server as its own process (`polishcell serve`), as an MES or a browser meets it: real
sockets, real signals, live pacing by default."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

from app.db import make_engine, upgrade
from app.services.auth import create_key
from app.settings import Settings
from app.subprocs import popen_owned, stop_group
from app.tables import Role
from tests.app.live import free_port


@dataclass
class ServerProcess:
    proc: subprocess.Popen[str]
    base: str
    keys: dict[str, dict[str, str]]  # role name → headers
    db_url: str
    log: Path

    def terminate(self, timeout_s: float = 30.0) -> float:
        """SIGTERM; returns the seconds until the process ended."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout_s)
        return time.monotonic() - t0


@contextmanager
def server_process(data: Path, pacing: str = "live", **env: str) -> Iterator[ServerProcess]:
    port = free_port()
    settings = Settings(data_dir=data)
    url = settings.db_url()
    upgrade(url)
    engine = make_engine(url)
    keys = {r.name.lower(): {"X-API-Key": create_key(engine, r, r.name.lower())} for r in Role}
    engine.dispose()
    log = data / "server.log"
    full_env = {
        # `polishcell serve` is a real server: the cell watches its heartbeat at the default.
        **{k: v for k, v in os.environ.items() if k != "POLISHCELL_CELL_HEARTBEAT_S"},
        "POLISHCELL_DATA_DIR": str(data),
        "POLISHCELL_PORT": str(port),
        "POLISHCELL_PACING": pacing,
        "POLISHCELL_VIEWER": "false",
        **env,
    }
    with log.open("w") as out:
        # A session of its own, ended as a group at teardown, and SIGTERM as its death signal:
        # the server ends with this process even when teardown never runs (pytest killed).
        proc = popen_owned(
            [sys.executable, "-m", "app.cli", "serve"],
            env=full_env,
            stdout=out,
            stderr=subprocess.STDOUT,
            text=True,
        )
    scheme = "https" if env.get("POLISHCELL_TLS_CERTFILE") else "http"
    base = f"{scheme}://127.0.0.1:{port}"
    server = ServerProcess(proc, base, keys, url, log)
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited at start:\n{log.read_text()}")
            try:
                # A test's own certificate is self-signed: the health check does not verify it.
                health = httpx.get(f"{base}/api/v1/health", timeout=1, verify=False)
                if health.status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server did not come up:\n{log.read_text()}")
            time.sleep(0.1)
        yield server
    finally:
        stop_group(proc)
