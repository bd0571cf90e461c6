"""The cell process and its link, with real processes and real signals: what the cell does when
its server is killed, hangs or never comes, what the server does when its cell is killed, the
STOP's own path past a burst of queued commands, what the server's readers see while a reset
starts a new cell, a server that attaches to a cell already running (and a second one after it),
and the telemetry's float64 time stamps.

Everything is judged from what the processes leave to be seen: the ring's rows (counted in
ticks, never in wall-clock time), the cell's latched trip, its log, the files in /dev/shm and
the socket's directory, and the server's API. Every wait is a poll with a deadline meant for a
heavily loaded machine.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from app.cellproc import layout
from app.cellproc.config import HostConfig
from app.cellproc.link import CellLink, LinkConfig
from app.cellproc.ring import Slot, TickRing, Vector
from app.cellproc.wire import socket_path
from app.subprocs import popen_owned, stop_group
from controller.commands import Tare, Ticket
from controller.modes import Mode
from controller.record import COL
from controller.safety import TripReason
from sim.commands import SimClearFaults, SimInjectFault, SimPush
from sim.faults import Frozen
from sim.surfaces import preset
from tests.app.server_proc import server_process
from tests.app.waits import poll, wait_status

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="pidfds, /proc, /dev/shm: Linux only"
)

ROOT = Path(__file__).resolve().parents[3]
DEADLINE_S = 120.0  # a wait longer than this is a hang, not a busy machine
CONTROL_HZ = 500.0
VCMD = slice(COL["vcmd_x"], COL["vcmd_z"] + 1)
SETTLE_ROWS = 3  # ticks from the first FAULT row by which the spindle and the motion are off

_serial = itertools.count()


def _cell_id() -> str:
    """A cell id no other test (nor another run of the suite) uses: its segments are named by
    it."""
    return f"pt{os.getpid()}x{next(_serial)}"


def _segments_left(cell_id: str, pid: int) -> list[str]:
    prefix = f"polishcell-{cell_id}-{pid}-"
    return sorted(n for n in os.listdir("/dev/shm") if n.startswith(prefix))


def _state(pid: int) -> str:
    """The process's state letter in /proc (R, S, T stopped, Z zombie), "" once it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return ""


def _children(pid: int) -> list[tuple[int, str]]:
    """The processes whose parent is `pid`, with their command lines."""
    out: list[tuple[int, str]] = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append((int(d.name), cmd))
    return out


def _end(proc: subprocess.Popen[Any]) -> None:
    """End a process this module started, and its group, whatever state it was left in (a
    stopped process takes no SIGTERM until it is continued)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGCONT)
        except (ProcessLookupError, PermissionError):
            pass
    stop_group(proc)


def _wait_for(what: str, cond: Callable[[], bool], timeout_s: float = DEADLINE_S) -> None:
    poll(cond, bool, what, timeout_s=timeout_s, every_s=0.02)


# --- a standalone cell -------------------------------------------------------------------------


class Cell:
    """`python -m app.cli cell`, standalone, as an installation runs it next to its server."""

    def __init__(self, data: Path, cell_id: str, **env: str) -> None:
        self.data = data
        self.cell_id = cell_id
        self.sock = socket_path(cell_id, data)
        self.log = data / f"cell-{cell_id}.log"
        full_env = {
            **os.environ,
            "POLISHCELL_DATA_DIR": str(data),
            "POLISHCELL_CELL_ID": cell_id,
            "POLISHCELL_PACING": "live",
            # FIFO scheduling would take a core of the test machine away from everything else.
            "POLISHCELL_CELL_REALTIME": "false",
            "POLISHCELL_CELL_ORPHAN_S": "30",
            # Long, unless a test means the heartbeat: a loaded machine must not make a healthy
            # server look hung.
            "POLISHCELL_CELL_HEARTBEAT_S": "10",
            **env,
        }
        with self.log.open("w") as out:
            self.proc: subprocess.Popen[bytes] = popen_owned(
                [sys.executable, "-m", "app.cli", "cell"],
                env=full_env,
                cwd=ROOT,
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        self.pid = self.proc.pid

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_listening(self) -> None:
        """Until the cell says it listens: its segments and its socket are made by then. (No
        probe of the socket: a connection that closes is a server lost, which latches a fault.)"""
        line = f"cell {self.cell_id}: pid {self.pid}, socket {self.sock}"
        deadline = time.monotonic() + DEADLINE_S
        while line not in self.text():
            assert self.proc.poll() is None, f"the cell ended at start:\n{self.text()}"
            assert time.monotonic() < deadline, f"the cell did not start:\n{self.text()}"
            time.sleep(0.05)

    def segment(self, part: str) -> str:
        return layout.segments(self.cell_id, self.pid)[part]

    def link_config(self) -> LinkConfig:
        cell = HostConfig(
            cell_id=self.cell_id, socket_path=self.sock, surface=preset("whiteboard"),
            realtime=False,
        )  # fmt: skip
        return LinkConfig(cell=cell, start_timeout_s=DEADLINE_S)


@contextmanager
def standalone_cell(data: Path, **env: str) -> Iterator[Cell]:
    cell = Cell(data, _cell_id(), **env)
    try:
        cell.wait_listening()
        yield cell
    finally:
        _end(cell.proc)


# A server reduced to its link, in a process of its own, that starts a demonstration with a
# virtual operator as CellService.start_demonstration does and then does nothing but send its
# heartbeat: the process the tests kill or stop.
LINK_CHILD = textwrap.dedent(
    """
    import sys, threading
    from pathlib import Path

    from app.cellproc.config import HostConfig
    from app.cellproc.link import CellLink, LinkConfig
    from controller.commands import SetSpindle, StartDemonstration
    from sim.commands import SimAttachOperator
    from sim.surfaces import SurfaceSpec

    cell_id, sock, surface_json = sys.argv[1:4]
    cell = HostConfig(cell_id=cell_id, socket_path=Path(sock),
                      surface=SurfaceSpec.model_validate_json(surface_json), realtime=False)
    link = CellLink(LinkConfig(cell=cell, start_timeout_s=120.0))
    link.start()
    if link.owned:  # it started a cell of its own: not the one under test
        print("owned", flush=True)
        link.close()
        sys.exit(3)
    for cmd in (SimAttachOperator("expert", 100, 1), StartDemonstration(), SetSpindle(True)):
        link.submit(cmd).wait(120.0)
    print("ready", link.welcome["pid"], flush=True)
    threading.Event().wait()
    """
)


@contextmanager
def link_child(cell: Cell) -> Iterator[subprocess.Popen[bytes]]:
    """The child server, once its demonstration runs with the spindle on."""
    log = cell.data / "link-child.log"
    cfg = cell.link_config()
    with log.open("w") as out:
        proc: subprocess.Popen[bytes] = popen_owned(
            [
                sys.executable,
                "-c",
                LINK_CHILD,
                cfg.cell.cell_id,
                str(cfg.socket_path),
                cfg.cell.surface.model_dump_json(),
            ],
            env={**os.environ},
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + DEADLINE_S
        while f"ready {cell.pid}" not in log.read_text(errors="replace"):
            assert proc.poll() is None, f"the child server ended:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"no demonstration started:\n{log.read_text()}"
            time.sleep(0.05)
        yield proc
    finally:
        _end(proc)


class RingWatch:
    """The cell's ring as the test reads it, apart from any link: the newest row, and the rows
    from a given one on."""

    def __init__(self, cell: Cell) -> None:
        self.ring = TickRing.attach(cell.segment("ring"))

    def close(self) -> None:
        self.ring.close()

    def last(self) -> tuple[int, np.ndarray] | None:
        """(row number, row) of the newest row, or None before the first."""
        w = self.ring.written
        if w == 0:
            return None
        d = self.ring.drain(w - 1)
        if not len(d.rows):
            return None
        return d.cursor - 1, d.rows[-1]

    def wait_row(self, what: str, cond: Callable[[np.ndarray], bool]) -> tuple[int, np.ndarray]:
        """The newest row once `cond` holds of it."""
        got = poll(self.last, lambda x: x is not None and cond(x[1]), what, DEADLINE_S, 0.01)
        assert got is not None
        return got

    def wait_written(self, n: int) -> None:
        _wait_for(f"{n} rows in the ring", lambda: self.ring.written >= n)


def _moving_with_spindle(row: np.ndarray) -> bool:
    return (
        row[COL["mode"]] == float(Mode.DEMONSTRATION)
        and row[COL["spindle"]] == 1.0
        and float(np.linalg.norm(row[VCMD])) > 1e-4
    )


def _is_fault(row: np.ndarray) -> bool:
    return bool(row[COL["mode"]] == float(Mode.FAULT))


def _check_held(rows: np.ndarray, first_row: int) -> int:
    """The rows (consecutive, from ring row `first_row`) run a demonstration with the spindle on
    and then fault; from the first FAULT row on, the spindle and the commanded velocity are off
    within SETTLE_ROWS ticks and stay off. The ring row of the first FAULT row."""
    t = rows[:, COL["t_s"]]
    # One row per tick, none lost: each row one period of cell time after the one before.
    assert np.allclose(np.diff(t), 1.0 / CONTROL_HZ, rtol=0, atol=1e-9), np.diff(t)
    fault = np.flatnonzero(rows[:, COL["mode"]] == float(Mode.FAULT))
    assert fault.size, "no FAULT row"
    f = int(fault[0])
    assert f > 0, "the rows start in FAULT: the demonstration's rows are missing"
    before = rows[f - 1]
    assert before[COL["mode"]] == Mode.DEMONSTRATION and before[COL["spindle"]] == 1.0, before
    assert (rows[f:, COL["mode"]] == float(Mode.FAULT)).all(), "the fault did not stay latched"
    after = rows[f + SETTLE_ROWS :]
    assert len(after) >= 50, f"only {len(after)} rows after the fault settled"
    assert (after[:, COL["spindle"]] == 0.0).all(), after[:, COL["spindle"]]
    assert (after[:, VCMD] == 0.0).all(), after[:, VCMD]
    # And the robot came to rest (what it measures, a hundred ticks or more on).
    vel = rows[-1, COL["vel_x"] : COL["vel_z"] + 1]
    assert float(np.linalg.norm(vel)) < 1e-3, rows[-1]
    return first_row + f


def _resumed_link(cell: Cell) -> tuple[CellLink, dict[str, Any]]:
    """A second server's link, from this process: the cell takes it as a resumption. Its
    welcome and its first state, read at once."""
    link = CellLink(cell.link_config())
    link.start()
    assert not link.owned and link.child is None
    welcome = dict(link.welcome)
    _wait_for("the cell's state", lambda: link.state.get("tripped") is not None or bool(link.lost))
    assert link.lost is None, link.lost
    return link, welcome


def _server_lost(
    cell: Cell,
    kill: Callable[[subprocess.Popen[bytes]], None],
    why: tuple[str, ...],
    after: Callable[[subprocess.Popen[bytes]], None] | None = None,
) -> None:
    """A demonstration under way with the spindle on, its server `kill`ed: the cell holds the
    robot within SETTLE_ROWS ticks and says why (one of `why` in its trip), keeps its ring, and a
    second server attaches as a resumption. `after(child)` checks the child at the end."""
    watch = RingWatch(cell)
    link: CellLink | None = None
    try:
        with link_child(cell) as child:
            seen, row = watch.wait_row("the spindle on and the robot moving", _moving_with_spindle)
            killed_at = watch.ring.written
            kill(child)
            fault_at, _ = watch.wait_row("the cell's fault", _is_fault)
            watch.wait_written(fault_at + 100)  # the cell ticks on, in fault
            link, welcome = _resumed_link(cell)
            assert welcome["resumed"] is True and welcome["pid"] == cell.pid
            trip = link.tripped
            assert trip is not None and trip.reason is TripReason.CELL
            assert trip.detail.startswith("the server was lost ("), trip.detail
            assert any(w in trip.detail for w in why), trip.detail
            snap = link.snapshot
            assert snap is not None and snap.mode is Mode.FAULT and not snap.spindle_on
            # The ring kept the rows from before the loss: the new link reads them from there.
            d = link.buffer.drain(seen)
            assert d.dropped == 0
            assert d.rows[0][COL["t_s"]] == row[COL["t_s"]]
            first_fault = _check_held(d.rows, seen)
            # The fault came of the kill, not before it.
            assert killed_at <= first_fault <= fault_at, (killed_at, first_fault, fault_at)
            if after is not None:
                after(child)
    finally:
        if link is not None:
            link.close()
            link.detach()
        watch.close()


# --- 1, 2: the server dies, or hangs ----------------------------------------------------------


def test_a_server_killed_under_a_run_leaves_the_robot_held(tmp_path: Path) -> None:
    def kill(child: subprocess.Popen[bytes]) -> None:
        child.send_signal(signal.SIGKILL)
        child.wait(DEADLINE_S)

    with standalone_cell(tmp_path) as cell:
        # The cell hears of the death from the process (its pidfd) or from its socket closing,
        # long before its heartbeat (10 s here) would lapse.
        _server_lost(cell, kill, (" exited)", "its socket closed)"))
        assert cell.proc.poll() is None, cell.text()


def test_a_hung_server_is_noticed_by_its_missing_heartbeat(tmp_path: Path) -> None:
    def stop(child: subprocess.Popen[bytes]) -> None:
        os.kill(child.pid, signal.SIGSTOP)

    def still_stopped(child: subprocess.Popen[bytes]) -> None:
        # Hung, not gone: the cell had nothing to go by but the silence.
        assert _state(child.pid) == "T"

    # Short (the link beats every 50 ms), yet long enough that a loaded machine does not make
    # the child look hung before it is stopped: the fault must come after the SIGSTOP.
    with standalone_cell(tmp_path, POLISHCELL_CELL_HEARTBEAT_S="1.0") as cell:
        _server_lost(cell, stop, ("no heartbeat for ",), still_stopped)


# --- 3: a cell nobody attaches to --------------------------------------------------------------


def test_a_cell_left_alone_exits_and_leaves_nothing_behind(tmp_path: Path) -> None:
    cell = Cell(tmp_path, _cell_id(), POLISHCELL_CELL_ORPHAN_S="1")
    try:
        cell.wait_listening()  # its segments and its socket were made
        code = cell.proc.wait(60)
    finally:
        _end(cell.proc)
    text = cell.text()
    assert code == 0, text
    assert f"cell {cell.cell_id}: ended (no server for 1 s)" in text, text
    assert _segments_left(cell.cell_id, cell.pid) == []
    assert not cell.sock.exists()


# --- 4, 5: the server's cell --------------------------------------------------------------------


DEMO = {"surface": "whiteboard", "virtual_operator": "expert", "cycles": 1, "seed": 3,
        "operator_label": "after the restart"}  # fmt: skip


def test_a_killed_cell_is_refused_alarmed_and_restarted_by_the_reset(
    server: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    client, keys, _ = server
    op, viewer = keys["operator"], keys["viewer"]
    link: CellLink = client.app.state.service.link
    assert link.owned and link.child is not None
    poll(lambda: client.get("/api/v1/health").status_code, lambda c: c == 200, "health")
    old_pid = link.child.pid
    written = link.buffer.written
    os.kill(old_pid, signal.SIGKILL)

    h = poll(
        lambda: client.get("/api/v1/health"),
        lambda r: r.status_code == 503,
        "health after the cell was killed",
    ).json()
    assert not h["loop"]["running"]
    failure = h["loop"]["last_failure"]
    assert failure.startswith("the cell process ended (") and "signal 9" in failure, failure
    r = client.post("/api/v1/demonstrations", json=DEMO, headers=op)
    assert r.status_code == 409 and "the cell process ended" in r.json()["detail"], r.text
    alarms = poll(
        lambda: client.get("/api/v1/alarms", params={"active": True}, headers=viewer).json(),
        lambda a: any("the cell process ended" in x["text"] for x in a),
        "an alarm for the ended cell",
    )
    alarm = next(x for x in alarms if "the cell process ended" in x["text"])
    assert alarm["reason"] == TripReason.CELL.value and alarm["priority"] == "high", alarm
    # The STOP is answered: nothing can move anyway.
    r = client.post("/api/v1/safety/protective-stop", headers=viewer)
    assert r.status_code == 200 and "the cell process ended" in r.json()["detail"], r.text

    r = client.post("/api/v1/safety/reset", headers=op)
    assert r.status_code == 200, r.text
    assert link.child is not None and link.child.pid != old_pid and link.lost is None
    poll(lambda: client.get("/api/v1/health").status_code, lambda c: c == 200, "health again")
    after_restart = link.buffer.written
    assert after_restart >= written  # the numbering goes on from the old cell's rows
    poll(
        lambda: client.get("/api/v1/alarms", params={"active": True}, headers=viewer).json(),
        lambda a: not any("the cell process ended" in x["text"] for x in a),
        "the reset clearing the ended cell's alarm",
    )
    r = client.post("/api/v1/demonstrations", json={**DEMO, "cycles": 3}, headers=op)
    assert r.status_code == 201, r.text
    run = r.json()
    poll(
        lambda: client.get(f"/api/v1/runs/{run['id']}", headers=op).json(),
        lambda x: x["n_samples"] > 0,
        "the demonstration's first samples",
    )
    stopped = client.post(f"/api/v1/runs/{run['id']}/stop", headers=op)
    assert stopped.status_code == 200 and stopped.json()["status"] == "stopped", stopped.text
    assert link.buffer.written > after_restart


def test_a_restart_never_shows_its_readers_a_closed_ring(
    server: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    client, keys, _ = server
    link: CellLink = client.app.state.service.link
    assert link.child is not None
    poll(lambda: client.get("/api/v1/health").status_code, lambda c: c == 200, "health")
    os.kill(link.child.pid, signal.SIGKILL)
    poll(lambda: link.lost, lambda lost: lost is not None, "the link noticing the cell's end")
    before = link.buffer.written
    # What a reader (the hub, the recorder, a route) sees while the restart attaches the new
    # cell's ring and its snapshot vector: probed from the attaching itself, so that the window
    # is hit every time.
    seen: list[tuple[str, str, Any]] = []

    def probe(when: str) -> None:
        for what, read in (
            ("written", lambda: link.buffer.written),
            ("drain", lambda: link.buffer.drain(max(0, before - 10)).cursor),
            ("snapshot", lambda: link.snapshot),
            ("health", lambda: link.health),
        ):
            try:
                seen.append((when, what, read()))
            except Exception as exc:
                seen.append((when, what, exc))

    def probing(cls: type[Any], name: str, attach: Any = None) -> Any:
        probe(cls.__name__)
        return attach(cls, name)

    with monkeypatch.context() as m:
        for cls in (TickRing, Vector):
            real = cls.attach.__func__  # the classmethod's own function (maybe a base's)
            m.setattr(cls, "attach", classmethod(functools.partial(probing, attach=real)))
        r = client.post("/api/v1/safety/reset", headers=keys["operator"])
    assert r.status_code == 200, r.text
    assert seen, "the restart attached no ring"
    assert {when for when, _, _ in seen} == {"TickRing", "Vector"}, seen
    failed = [s for s in seen if isinstance(s[2], BaseException)]
    assert not failed, failed
    after = link.buffer.written
    counts = [got for _, what, got in seen if what in ("written", "drain")]
    assert all(before <= n <= after for n in counts), (before, counts, after)


def test_the_stop_is_taken_no_later_than_the_commands_queued_before_it(server: Any) -> None:
    client, keys, _ = server
    svc = client.app.state.service
    link: CellLink = svc.link
    assert link.child is not None
    cell_pid = link.child.pid
    poll(lambda: client.get("/api/v1/health").status_code, lambda c: c == 200, "health")
    stop_slot = Slot.attach(link.welcome["segments"]["stop"])
    answer: list[httpx.Response | BaseException] = []

    def press() -> None:
        try:
            answer.append(client.post("/api/v1/safety/protective-stop", headers=keys["viewer"]))
        except BaseException as exc:  # handed to the test's thread
            answer.append(exc)

    presser = threading.Thread(target=press, name="stopper")
    try:
        # The cell held still while the burst is queued and the STOP pressed: on its next round
        # both are there at once, so the order it takes them in is the one under test, not the
        # order they arrived in.
        os.kill(cell_pid, signal.SIGSTOP)
        _wait_for("the cell stopped", lambda: _state(cell_pid) == "T")
        tickets: list[Ticket] = [svc.submit(Tare()) for _ in range(200)]
        v0 = stop_slot.version
        presser.start()
        _wait_for("the STOP pressed", lambda: stop_slot.version > v0 and stop_slot.version % 2 == 0)
    finally:
        os.kill(cell_pid, signal.SIGCONT)
    presser.join(DEADLINE_S)
    stop_slot.close()
    assert answer and isinstance(answer[0], httpx.Response), answer
    assert answer[0].status_code == 200, answer[0].text
    _wait_for("the burst taken", lambda: all(t.done for t in tickets))
    rows = [t.row for t in tickets]
    assert all(r is not None for r in rows), rows
    taken, stop_row = link.stop_taken()
    assert taken >= v0 + 2 and stop_row >= 0
    assert stop_row <= max(r for r in rows if r is not None)
    # Every command of the burst was queued before the STOP, none was taken before it.
    assert stop_row <= min(r for r in rows if r is not None), (stop_row, rows)
    snap = link.snapshot
    assert snap is not None and snap.mode is Mode.FAULT
    assert snap.tripped is not None and snap.tripped.reason is TripReason.PROTECTIVE_STOP


def test_only_the_commands_that_switch_faults_are_answered_with_the_faults(server: Any) -> None:
    """A fault command's answer carries the faults as the tick that took it left them; the
    simulation's other commands (a push) are answered without asking the cell for them."""
    client, _, _ = server
    svc = client.app.state.service
    frozen = Frozen(fault="frozen", sensor="handle", after_s=30.0)  # due later: nothing trips
    push = svc.submit(SimPush(force_n=(0.0, 0.0, -1.0), duration_s=0.01))
    inject = svc.submit(SimInjectFault(frozen))
    for t in (push, inject):
        t.wait(DEADLINE_S)
    clear = svc.submit(SimClearFaults())  # after: one tick may take several commands
    clear.wait(DEADLINE_S)
    assert push.extra is None
    assert inject.extra is not None and clear.extra is not None
    active, _ = inject.extra["faults"]
    assert [f.spec for f in active] == [frozen], active
    assert list(clear.extra["faults"][0]) == []


# --- 6: a server attaches to a cell that runs alone ---------------------------------------------


def test_servers_attach_to_a_standalone_cell_that_outlives_them(tmp_path: Path) -> None:
    with standalone_cell(tmp_path) as cell:
        env = {"POLISHCELL_CELL_ID": cell.cell_id, "POLISHCELL_CELL_REALTIME": "false"}
        with server_process(tmp_path, **env) as srv:
            # Attached, not started: the server has no cell of its own, and the segments are
            # those of the cell started above.
            assert not [c for c in _children(srv.proc.pid) if " cell" in c[1]]
            assert {n.rsplit("-", 2)[1] for n in os.listdir("/dev/shm")
                    if n.startswith(f"polishcell-{cell.cell_id}-")} == {str(cell.pid)}  # fmt: skip
            r = httpx.post(
                f"{srv.base}/api/v1/demonstrations",
                json={**DEMO, "operator_label": "first server"},
                headers=srv.keys["operator"],
                timeout=DEADLINE_S,
            )
            assert r.status_code == 201, r.text
            with httpx.Client(base_url=srv.base, timeout=DEADLINE_S) as http:
                run = wait_status(http, int(r.json()["id"]), srv.keys["viewer"], DEADLINE_S * 3)
            assert run["status"] == "completed" and run["n_samples"] > 0, run
            srv.terminate(DEADLINE_S)
        assert cell.proc.poll() is None, cell.text()  # the cell outlives its server
        with server_process(tmp_path, **env) as srv2:
            assert not [c for c in _children(srv2.proc.pid) if " cell" in c[1]]
            h = httpx.get(f"{srv2.base}/api/v1/health", timeout=DEADLINE_S)
            assert h.status_code == 200 and h.json()["loop"]["mode"] == "idle", h.text
            got = httpx.get(
                f"{srv2.base}/api/v1/runs/{run['id']}", headers=srv2.keys["viewer"], timeout=60
            ).json()
            assert got["status"] == "completed"
        assert cell.proc.poll() is None, cell.text()
        cell.proc.send_signal(signal.SIGTERM)
        code = cell.proc.wait(DEADLINE_S)
    assert code == 128 + signal.SIGTERM, cell.text()
    assert not cell.sock.exists()
    assert _segments_left(cell.cell_id, cell.pid) == []


# --- 7: telemetry time stamps -------------------------------------------------------------------


def test_telemetry_frames_carry_time_stamps_float32_cannot_hold() -> None:
    from app.services.telemetry import pack_frame, unpack_frame

    n = 200
    rows = np.random.default_rng(7).normal(size=(n, len(COL)))
    rows[:, 0] = 20000.0 + np.arange(n) / CONTROL_HZ  # five and a half hours of cell time
    assert (rows[:, 0].astype(np.float32).astype(np.float64) != rows[:, 0]).any()
    msg, data = unpack_frame(pack_frame(5, rows))
    assert msg["seq"] == 5 and msg["n"] == n and data.shape == rows.shape
    assert msg["t_dtype"] == "<f8"
    t = np.frombuffer(bytes(msg["t"]), dtype=msg["t_dtype"])
    assert t.shape == (n,) and np.array_equal(t, rows[:, 0])
    # Consecutive ticks stay apart, and one period apart (float32 has 2 ms steps up here).
    assert np.allclose(np.diff(t), 1.0 / CONTROL_HZ, rtol=0, atol=1e-9)
    assert not math.isclose(float(data[1, 0]) - float(data[0, 0]), 1.0 / CONTROL_HZ)
