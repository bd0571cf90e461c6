"""The server's side of the cell process: everything the server knows of the cell comes through
here, and nothing here runs controller code.

`CellLink` starts the cell as a child process (`polishcell cell --owned`) or attaches to one that
runs alone on the same socket, and then:

- reads the tick rows from the cell's ring (`buffer.drain`) and the latest snapshot from its
  vector, both in shared memory, never waiting for the cell;
- sends commands over the socket from a writer thread, with a heartbeat every 50 ms; a reader
  thread takes the answers (each with the ring row of the tick that took the command), the safety
  events and the cell's state;
- presses the STOP through a slot of its own in shared memory, which the cell reads before any
  queued command;
- notices the cell's end (its socket closes): every command waiting fails, motion is refused
  (`CellLost`), health says so, and a fault event goes to the listeners (the recorder stores the
  alarm). `restart` starts a new cell (an operator's reset); its rows continue the old ring's
  numbering, so the readers' cursors stay valid.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import itertools
import os
import pickle
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.cellproc import layout
from app.cellproc.config import HostConfig, host_config
from app.cellproc.realtime import single_thread_env
from app.cellproc.ring import Slot, TickRing, Vector
from app.cellproc.wire import Framer, WireError, check_peer, pack
from controller.cell import CellInfo, SceneView
from controller.commands import Command, Ticket
from controller.config import ControllerConfig
from controller.errors import ControllerError
from controller.record import N_COLUMNS, Drained
from controller.safety import SafetyEvent, TripReason
from controller.snapshot import LoopHealth, Snapshot

BEAT_S = 0.05
Listener = Callable[[SafetyEvent, "SafetyEvent | None"], None]


class CellLost(ControllerError):
    """The cell process has ended: nothing moves until a reset starts a new one."""


@dataclass(frozen=True)
class LinkConfig:
    cell: HostConfig  # the cell to attach to, or to start (as its own child, owned)
    start_timeout_s: float = 120.0  # a loaded machine takes long to import MuJoCo

    @property
    def socket_path(self) -> Path:
        return self.cell.socket_path


class _Rows:
    """The ring as the readers see it: row numbers continue across cells (a restarted cell's
    first row follows the last of the one before). The ring and its offset change together, as
    one tuple, so a reader on another thread never pairs one cell's ring with another's offset;
    a replaced ring stays mapped until `CellLink.detach` (a reader may still be copying from it)."""

    def __init__(self) -> None:
        self.current: tuple[TickRing | None, int] = (None, 0)
        self.retired: list[TickRing] = []

    @property
    def ring(self) -> TickRing | None:
        return self.current[0]

    @property
    def offset(self) -> int:
        return self.current[1]

    def replace(self, ring: TickRing | None) -> None:
        old, offset = self.current
        if old is not None:
            offset += old.written
            self.retired.append(old)
        self.current = (ring, offset)

    @property
    def written(self) -> int:
        ring, offset = self.current
        return offset + (ring.written if ring is not None else 0)

    def append(self, row: np.ndarray) -> None:
        raise RuntimeError("only the cell writes its ring")

    def drain(self, cursor: int) -> Drained:
        ring, offset = self.current
        if ring is None:
            return Drained(np.zeros((0, N_COLUMNS)), max(cursor, offset), 0)
        lost = max(0, offset - cursor)  # rows of an old cell that were never read
        d = ring.drain(max(0, cursor - offset))
        return Drained(d.rows, d.cursor + offset, d.dropped + lost)


class CellLink:
    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self.buffer = _Rows()
        self.child: subprocess.Popen[bytes] | None = None
        self.owned = False
        self.lost: str | None = "the cell has not started"
        self.welcome: dict[str, Any] = {}
        self.state: dict[str, Any] = {}
        self._vec: Vector | None = None
        self._scene: Slot | None = None
        self._stop: Slot | None = None
        self._retired: list[Vector | Slot] = []  # a dead cell's, mapped until `detach`
        self._cell_pid: int | None = None
        self._note: tuple[int | None, int] = (None, 0)  # the run being recorded, ring row
        self._scene_cache: tuple[int, SceneView | None] = (-1, None)
        self._sock: socket.socket | None = None
        self._out: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._ids = itertools.count(1)
        self._pending: dict[int, Ticket] = {}
        self._answers: dict[int, concurrent.futures.Future[Any]] = {}
        self._lock = threading.Lock()  # guards the two dicts above; never held across I/O
        self._listeners: list[Listener] = []
        self._threads: list[threading.Thread] = []
        self._closing = False
        self._last: Snapshot | None = None
        self._lost_event: SafetyEvent | None = None

    # --- starting and ending ---------------------------------------------------------------------
    def start(self) -> None:
        """Attach to the cell on the socket, or start one as a child; returns once it has said
        welcome. Blocking: call from a worker thread once the server runs."""
        self._closing = False
        sock = self._connect_existing()
        if sock is None:
            self._spawn()
            sock = self._connect_new()
        self._attach(sock)

    def _connect_existing(self) -> socket.socket | None:
        path = self.cfg.socket_path
        if not path.exists():
            return None
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(str(path))
        except OSError:
            s.close()
            return None
        return s

    def _spawn(self) -> None:
        c = self.cfg.cell
        args = [
            sys.executable, "-m", "app.cli", "cell", "--owned",
            "--cell-id", c.cell_id, "--socket", str(c.socket_path),
            "--pacing", c.pacing, "--control-hz", repr(c.control_hz), "--seed", str(c.seed),
            "--backend", c.backend, "--surface-json", c.surface.model_dump_json(),
            "--heartbeat-s", repr(c.heartbeat_s), "--orphan-s", repr(c.orphan_s),
            "--realtime" if c.realtime else "--no-realtime",
        ]  # fmt: skip
        env = {**os.environ, **single_thread_env()}
        # A session of its own: a terminal's Ctrl-C is for the server, which then says goodbye.
        self.child = subprocess.Popen(args, env=env, start_new_session=True)
        self.owned = True

    def _connect_new(self) -> socket.socket:
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while True:
            child = self.child
            if child is not None and child.poll() is not None:
                raise RuntimeError(f"the cell process ended at start (exit {child.returncode})")
            s = self._connect_existing()
            if s is not None:
                return s
            if time.monotonic() > deadline:
                raise RuntimeError(f"the cell did not open {self.cfg.socket_path} in time")
            time.sleep(0.02)

    def _attach(self, sock: socket.socket) -> None:
        check_peer(sock)
        sock.sendall(pack(("hello", {"pid": os.getpid()})))
        framer = Framer()
        sock.settimeout(self.cfg.start_timeout_s)
        welcome: dict[str, Any] | None = None
        early: list[tuple[Any, ...]] = []
        while welcome is None:
            data = sock.recv(1 << 20)
            if not data:
                raise RuntimeError("the cell closed its socket before it said welcome")
            for msg in framer.feed(data):
                if msg[0] == "refused":
                    raise RuntimeError(f"the cell refused this server: {msg[1]}")
                if msg[0] == "welcome":
                    welcome = msg[1]
                else:
                    early.append(msg)
        sock.settimeout(None)
        self.welcome = welcome  # before the segments: a reader that finds them needs it
        names = welcome["segments"]
        if welcome["pid"] != self._cell_pid or self._vec is None:
            self._map(names)
        self._cell_pid = welcome["pid"]
        self._sock = sock
        self._out = queue.SimpleQueue()
        self.lost = None
        self._lost_event = None
        for msg in early:
            self._handle(msg)
        reader = threading.Thread(target=self._reader, args=(sock, framer), name="cell-reader")
        writer = threading.Thread(target=self._writer, args=(sock, self._out), name="cell-writer")
        reader.daemon = writer.daemon = True
        self._threads = [reader, writer]
        reader.start()
        writer.start()
        run_id, cursor = self._note
        if run_id is not None:  # the run being recorded, for a server that comes after
            self.note_run(run_id, cursor)

    def _map(self, names: dict[str, str]) -> None:
        """A new cell's segments."""
        # Attached first, then each swapped in whole; the old ones stay mapped until `detach`,
        # for a reader that may still be copying from them.
        ring = TickRing.attach(names["ring"])
        vec, scene, stop = (
            Vector.attach(names["snap"]),
            Slot.attach(names["scene"]),
            Slot.attach(names["stop"]),
        )
        self._retired += [x for x in (self._vec, self._scene, self._stop) if x is not None]
        self.buffer.replace(ring)
        self._vec, self._scene, self._stop = vec, scene, stop
        self._scene_cache = (-1, None)

    def restart(self) -> None:
        """After the cell ended: start a new one (blocking; from a worker thread)."""
        if self.lost is None:
            return
        self._end_child(timeout_s=5.0)
        self.start()

    def close(self, timeout_s: float = 5.0) -> None:
        """Say goodbye (an owned cell then exits), and wait for it. The segments stay mapped
        until `detach`."""
        self._closing = True
        if self._sock is not None and self.lost is None:
            self._out.put(pack(("bye",)))
            self._out.put(None)
        for t in self._threads:
            t.join(timeout_s)
        self._end_child(timeout_s)
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()

    def detach(self) -> None:
        """Unmap the cell's segments: last, once nothing reads them any more (a reader's copy
        from an unmapped segment would crash the process)."""
        segs = [self.buffer.ring, self._vec, self._scene, self._stop, *self._retired]
        segs += self.buffer.retired
        self.buffer.current = (None, self.buffer.written)
        self.buffer.retired, self._retired = [], []
        self._vec = self._scene = self._stop = None
        for seg in segs:
            if seg is not None:
                with contextlib.suppress(Exception):
                    seg.close()

    def _end_child(self, timeout_s: float) -> None:
        child = self.child
        if child is None:
            return
        try:
            child.wait(timeout_s)
        except subprocess.TimeoutExpired:
            child.terminate()
            try:
                child.wait(timeout_s)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        self.child = None

    # --- the socket's threads --------------------------------------------------------------------
    def _writer(self, sock: socket.socket, out: queue.SimpleQueue[bytes | None]) -> None:
        beat = pack(("beat",))
        while True:
            try:
                data = out.get(timeout=BEAT_S)
            except queue.Empty:
                data = beat
            if data is None:
                return
            try:
                sock.sendall(data)
            except OSError:
                return  # the reader sees the end and says why

    def _reader(self, sock: socket.socket, framer: Framer) -> None:
        why = "its socket closed"
        try:
            while True:
                data = sock.recv(1 << 20)
                if not data:
                    break
                for msg in framer.feed(data):
                    self._handle(msg)
        except (OSError, WireError, pickle.UnpicklingError) as exc:
            why = f"its socket failed: {exc}"
        if self._closing:
            return
        if self._cell_alive():
            self._reattach(why)
        else:
            self._cell_lost(why)

    def _cell_alive(self) -> bool:
        child = self.child
        if child is not None:
            # Its socket closes as it dies, a moment before it can be reaped: give it that.
            try:
                child.wait(0.5)
            except subprocess.TimeoutExpired:
                return True
            return False
        pid = self.welcome.get("pid")
        if pid is None:
            return False
        try:
            os.kill(int(pid), 0)
        except OSError:
            return False
        return True

    def _reattach(self, why: str) -> None:
        """The cell dropped this server but runs on (it took the server for hung: its heartbeat
        lapsed on an overloaded machine). The cell holds the robot, its fault latched: attach
        again, as a restarted server would. Commands in flight are lost."""
        detail = f"the cell dropped this server ({why}); attaching again"
        self.lost = detail
        self._fail_waiting(detail)
        deadline = time.monotonic() + self.cfg.start_timeout_s
        while time.monotonic() < deadline and not self._closing:
            sock = self._connect_existing()
            if sock is not None:
                try:
                    self._attach(sock)
                except Exception:
                    with contextlib.suppress(OSError):
                        sock.close()
                else:
                    print(f"cell: attached again ({why})", flush=True)
                    return
            if not self._cell_alive():
                break
            time.sleep(0.05)
        if not self._closing:
            self._cell_lost(f"{why}; attaching again failed")

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "done":
            _, mid, row, result, error, extra = msg
            with self._lock:
                ticket = self._pending.pop(mid, None)
            if ticket is not None:
                ticket.row = None if row is None else row + self.buffer.offset
                ticket.extra = extra
                ticket._finish(result, error)
        elif kind == "answer":
            _, mid, value, error = msg
            with self._lock:
                fut = self._answers.pop(mid, None)
            if fut is not None:
                if error is not None:
                    fut.set_exception(error)
                else:
                    fut.set_result(value)
        elif kind == "state":
            self.state = msg[1]
        elif kind == "event":
            _, event, tripped = msg
            for fn in list(self._listeners):
                fn(event, tripped)

    def _cell_lost(self, why: str) -> None:
        child = self.child
        code = None if child is None else child.poll()
        if code is None and child is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = child.wait(1.0)
        how = f"exit {code}" if code is not None and code >= 0 else f"signal {-(code or 0)}"
        detail = (
            f"the cell process ended ({why}; {how if code is not None else 'still running'}): "
            "motion refused until a reset starts a new one"
        )
        self.lost = detail
        snap = self._last
        event = SafetyEvent(
            t_s=snap.t_s if snap is not None else 0.0,
            reason=TripReason.CELL,
            detail=detail,
            backoff=False,
        )
        self._lost_event = event
        self._fail_waiting(detail)
        for fn in list(self._listeners):
            fn(event, event)

    def _fail_waiting(self, detail: str) -> None:
        """Every command and question still waiting for this cell gets `CellLost(detail)`."""
        with self._lock:
            pending, self._pending = self._pending, {}
            answers, self._answers = self._answers, {}
        for t in pending.values():
            t._finish(error=CellLost(detail))
        for f in answers.values():
            f.set_exception(CellLost(detail))

    # --- what the server asks --------------------------------------------------------------------
    def on_safety_event(self, fn: Listener) -> None:
        """`fn(event, tripped)` for each safety event, from the reader thread; `tripped` is the
        trip latched as it was raised."""
        self._listeners.append(fn)

    def submit(self, command: Command) -> Ticket:
        """Send a command; the ticket is finished once the cell's tick has taken it. Never
        blocks."""
        ticket = Ticket(command)
        if self.lost is not None:
            ticket._finish(error=CellLost(self.lost))
            return ticket
        mid = next(self._ids)
        with self._lock:
            self._pending[mid] = ticket
        try:
            self._out.put(pack(("cmd", mid, command)))
        except Exception as exc:  # it does not pickle: nothing was sent
            with self._lock:
                self._pending.pop(mid, None)
            ticket._finish(error=ControllerError(f"cannot send {type(command).__name__}: {exc}"))
        return ticket

    def query(self, name: str, *args: Any) -> concurrent.futures.Future[Any]:
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        if self.lost is not None:
            fut.set_exception(CellLost(self.lost))
            return fut
        mid = next(self._ids)
        with self._lock:
            self._answers[mid] = fut
        self._out.put(pack(("query", mid, name, args)))
        return fut

    def note_run(self, run_id: int | None, cursor: int) -> None:
        """Tell the cell which run is being recorded, so that a server that restarts knows
        (told again each time this server attaches)."""
        self._note = (run_id, cursor)
        if self.lost is None:
            self._out.put(pack(("run", run_id, cursor - self.buffer.offset)))

    def protective_stop(self, by: str) -> int:
        """Press the STOP through its own slot; the slot's new version (see `stop_taken`)."""
        if self._stop is None:
            raise CellLost(self.lost or "the cell has not started")
        return self._stop.write(pickle.dumps(by))

    def stop_taken(self) -> tuple[int, int]:
        """(the STOP slot's version the cell has taken, the ring row of the tick that took it)."""
        snap_v = self._read_vector()
        if snap_v is None:
            return (0, -1)
        return int(snap_v[layout.H["stop_taken"]]), int(snap_v[layout.H["stop_row"]])

    def _read_vector(self) -> np.ndarray | None:
        vec = self._vec
        if vec is None:
            return None
        got = vec.read()
        return None if got is None else got[1]

    @property
    def snapshot(self) -> Snapshot | None:
        v = self._read_vector()
        if v is None or np.isnan(v[layout.H["seq"]]):
            return self._last
        snap = layout.unpack(v, self.origin_m, self.tripped)
        if self.lost is not None:
            from controller.modes import Mode

            snap = snap._replace(mode=Mode.FAULT, tripped=self._lost_event, spindle_on=False)
        self._last = snap
        return snap

    def latest_scene(self) -> SceneView | None:
        """The simulated cell's latest scene (about 30 times a second of cell time)."""
        slot = self._scene
        if slot is None:
            return None
        version = slot.version
        if version == self._scene_cache[0]:
            return self._scene_cache[1]
        got = slot.read()
        if got is None:
            return self._scene_cache[1]
        scene: SceneView = pickle.loads(got[1])
        self._scene_cache = (got[0], scene)
        return scene

    @property
    def info(self) -> CellInfo:
        info: CellInfo = self.welcome["info"]
        return info

    @property
    def origin_m(self) -> np.ndarray:
        return np.asarray(self.info.workpiece_origin_m, dtype=float)

    @property
    def config(self) -> ControllerConfig:
        cfg: ControllerConfig = self.state.get("config") or self.welcome["config"]
        return cfg

    @property
    def tripped(self) -> SafetyEvent | None:
        if self._lost_event is not None:
            return self._lost_event
        t: SafetyEvent | None = self.state.get("tripped")
        return t

    @property
    def admittance(self) -> Any:
        return self.state["admittance"]

    @property
    def limits(self) -> Any:
        return self.state["limits"]

    @property
    def surface(self) -> Any:
        return self.state.get("surface") or self.welcome.get("surface")

    @property
    def scheduling(self) -> str | None:
        """What the cell process got, in words (None before it says, or paced headless)."""
        rt = self.state.get("realtime")
        if not rt:
            return None
        prio = f" {rt['priority']}" if rt["policy"] == "SCHED_FIFO" else ""
        guard = f", RLIMIT_RTTIME {rt['rttime_us']} us" if rt.get("rttime_us") else ""
        cpus = ",".join(str(c) for c in rt["cpus"])
        return f"{rt['policy']}{prio} on cpu {cpus}{guard}"

    @property
    def health(self) -> LoopHealth:
        v = self._read_vector()
        now = time.monotonic_ns()
        snap = self.snapshot
        if v is None:
            return LoopHealth(False, None, None, None, 0, self.lost, False)
        beat, tick = v[layout.H["beat_ns"]], v[layout.H["tick_ns"]]
        return LoopHealth(
            running=self.lost is None,
            mode=None if snap is None else snap.mode,
            last_tick_age_s=None if tick <= 0 else (now - tick) / 1e9,
            heartbeat_age_s=(now - beat) / 1e9,
            failed_ticks=int(v[layout.H["failed_ticks"]]),
            last_failure=self.lost or self.state.get("last_failure"),
            failing=v[layout.H["failing"]] == 1.0,
        )


def link_config(settings: Any, surface: Any) -> LinkConfig:
    """The link the server's settings describe, for a cell that starts with `surface` (a
    SurfaceSpec)."""
    return LinkConfig(
        cell=host_config(settings, surface, owned=True),
        start_timeout_s=settings.cell_start_timeout_s,
    )
