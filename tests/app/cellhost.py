"""A cell process with a fake cell inside (hardware we cannot reach, a cell whose reads break),
that the server under test attaches to as it would to `polishcell cell`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from app.cellproc.wire import socket_path
from app.subprocs import popen_owned, stop_group

WRAPPERS = ("HardwareLikeCell", "SwitchableFlakyCell")


def _run(sock: str, wrapper: str, orphan_s: float) -> None:  # in the cell's own process
    import tests.fakes as fakes
    from app.assembly import assemble
    from app.cellproc.host import CellHost, HostConfig

    def _end(signum: int, _frame: Any) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, _end)
    session = assemble("whiteboard", backend="sim")
    session.loop.cell = getattr(fakes, wrapper)(session.cell)  # the loop reads it from here
    cfg = HostConfig(
        cell_id="cell-1",
        socket_path=Path(sock),
        surface=session.cell.surface,
        pacing="headless",
        heartbeat_s=5.0,
        orphan_s=orphan_s,
        realtime=False,
    )
    host = CellHost(cfg, session)
    try:
        host.run()
    finally:
        host.close()


@contextmanager
def fake_cell(data_dir: Path, wrapper: str, orphan_s: float = 60.0) -> Iterator[Path]:
    """A cell process whose loop drives `tests.fakes.<wrapper>` around the simulated cell, on
    the socket a server with `data_dir` looks for; ended at teardown."""
    assert wrapper in WRAPPERS
    sock = socket_path("cell-1", data_dir)
    # A process of its own (not multiprocessing's, which would share this one's resource
    # tracker), in a group of its own, with SIGTERM as its death signal.
    code = f"from tests.app.cellhost import _run; _run({str(sock)!r}, {wrapper!r}, {orphan_s!r})"
    proc = popen_owned([sys.executable, "-c", code], env=dict(os.environ))
    deadline = time.monotonic() + 120
    while not sock.exists():
        assert proc.poll() is None, f"the fake cell's process ended at start ({proc.returncode})"
        assert time.monotonic() < deadline, "the fake cell did not open its socket"
        time.sleep(0.02)
    try:
        yield sock
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            stop_group(proc)
