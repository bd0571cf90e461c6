"""What a test starts ends with the test process: a pytest killed with SIGTERM (whose teardown never
runs) or SIGKILL leaves no server and no browser behind."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"

INNER = textwrap.dedent(
    """
    import os, shutil, threading
    from pathlib import Path

    from tests.app.server_proc import server_process

    def test_hold(tmp_path):
        out = Path(os.environ["HOLD_OUT"])
        with server_process(tmp_path, pacing="headless") as srv:
            browser = None
            if os.environ.get("HOLD_BROWSER"):
                from playwright.sync_api import sync_playwright
                pw = sync_playwright().start()
                browser = pw.chromium.launch(
                    executable_path=os.environ["HOLD_BROWSER"], args=["--no-sandbox"]
                )
                browser.new_page().goto(srv.base + "/api/v1/health")
            out.write_text(str(srv.proc.pid))
            threading.Event().wait()  # until killed
    """
)


def _alive(pid: int) -> bool:
    """Running, not a zombie waiting to be reaped."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state != "Z"


def _descendants(root: int) -> set[int]:
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                continue
    found: set[int] = set()
    frontier = {root}
    while frontier:
        kids = {p for p, pp in parent.items() if pp in frontier} - found
        found |= kids
        frontier = kids
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc; death signals")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_killed_pytest_leaves_no_server_and_no_browser(tmp_path: Path, sig: int) -> None:
    test_file = tmp_path / "test_hold.py"
    test_file.write_text(INNER)
    out = tmp_path / "server.pid"
    env = {**os.environ, "HOLD_OUT": str(out), "PYTHONPATH": str(ROOT)}
    with_browser = Path(CHROMIUM).exists()
    if with_browser:
        env["HOLD_BROWSER"] = CHROMIUM
    pytest_proc = subprocess.Popen(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(test_file)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    started: set[int] = set()
    try:
        deadline = time.monotonic() + 180
        while not out.exists() or not out.read_text():
            if pytest_proc.poll() is not None:
                output, _ = pytest_proc.communicate()
                pytest.fail(f"the inner pytest ended first:\n{output}")
            assert time.monotonic() < deadline, "the inner server did not come up"
            time.sleep(0.1)
        server_pid = int(out.read_text())
        started = _descendants(pytest_proc.pid)
        assert server_pid in started
        if with_browser:
            names = {Path(f"/proc/{p}/comm").read_text().strip() for p in started if _alive(p)}
            assert any("chrom" in n for n in names), names
        pytest_proc.send_signal(sig)
        pytest_proc.wait(60)
        deadline = time.monotonic() + 60
        while (left := {p for p in started if _alive(p)}) and time.monotonic() < deadline:
            time.sleep(0.1)
        described = {p: Path(f"/proc/{p}/cmdline").read_bytes()[:120] for p in left}
        assert not left, f"still running after pytest got {signal.Signals(sig).name}: {described}"
    finally:
        if pytest_proc.poll() is None:
            pytest_proc.kill()
            pytest_proc.wait()
        for p in started:  # whatever the assertion found left, so it does not outlive this test
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
