"""The cell process: the control loop in a process of its own, one Python thread.

It builds the cell from app/assembly.py and ticks it. Nothing else runs in this process: the
server's socket is polled without blocking between ticks, the rows go into a ring in shared
memory, and the latest snapshot into a seqlocked vector beside it (app/cellproc/ring.py,
layout.py). The STOP has a slot of its own, read at the start of every tick before any queued
command, so no command can delay it.

Pacing `live`: absolute deadlines on `time.monotonic_ns()` (controller/deadline.py): sleep until
about 200 µs before, then spin; a tick that starts more than half a period late is counted and the
schedule moves on; never a catch-up batch. The process asks for SCHED_FIFO, an RLIMIT_RTTIME guard
and a core of its own (app/cellproc/realtime.py), runs BLAS on one thread, and collects garbage
only in the slack after a tick (`gc.collect(0)`), frozen after start-up. Pacing `headless`: as fast
as the CPU allows while anything happens (tests), otherwise it sleeps on the socket.

When the server goes (its socket closes, its process exits as a pidfd says, or its heartbeat stops
for `heartbeat_s`), the cell latches a fault, which stops motion and the spindle on the next tick,
keeps its ring, and waits `orphan_s` for a server to attach again; then it exits and removes its
segments and its socket.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import os
import pickle
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from app.assembly import SimSession, assemble
from app.cellproc import layout, realtime
from app.cellproc.config import HostConfig
from app.cellproc.ring import Slot, TickRing, Vector
from app.cellproc.wire import Framer, WireError, check_peer, pack
from controller.commands import Extension, ProtectiveStop, Ticket
from controller.deadline import DeadlinePacer, PeriodStats
from controller.errors import CellError
from controller.record import N_COLUMNS
from controller.safety import SafetyEvent

RING_ROWS = 1 << 17  # 262 s of ticks at 500 Hz, 131 s at 1 kHz
SCENE_BYTES = 16 << 20
STOP_BYTES = 4096
MAX_UNSENT = 1000  # safety events kept for a server that has not attached (yet)
MAX_OUTBOX = 32 << 20  # a server that reads nothing for this long is hung
IDLE_POLL_S = 0.002  # headless, nothing to do: how long the socket is waited on
HEADLESS_BATCH = 50
GC_SLACK_NS = 400_000  # a gen-0 collection takes well under this


def _safe(value: Any) -> Any:
    """What can cross the socket: the value, or its text where it does not pickle."""
    try:
        pickle.dumps(value)
        return value
    except Exception:
        return CellError(f"{type(value).__name__}: {value}")


class CellHost:
    def __init__(self, cfg: HostConfig, session: SimSession | None = None) -> None:
        self.cfg = cfg
        self.session = session or assemble(
            cfg.surface, seed=cfg.seed, control_hz=cfg.control_hz, backend=cfg.backend
        )
        self.loop = loop = self.session.loop
        self.names = layout.segments(cfg.cell_id, os.getpid())
        self.ring = TickRing.create(self.names["ring"], RING_ROWS, N_COLUMNS)
        loop.buffer = self.ring  # rows go to shared memory from here on
        self.vec = Vector.create(self.names["snap"], layout.N_VECTOR)
        self.scene = Slot.create(self.names["scene"], SCENE_BYTES)
        self.stop = Slot.create(self.names["stop"], STOP_BYTES)
        self._stop_seen = self.stop.version
        self._stop_taken = 0
        self._stop_row = -1
        self._stop_ticks: int | None = None  # from taking the STOP to the first zero command
        self.sensor_age = PeriodStats()  # cell time from each sensor's sample to the tick
        self._late_base = 0  # late ticks of the stats' windows before this one
        self._tick_ns = 0  # time.monotonic_ns() of the last tick
        self.listener = self._listen(cfg.socket_path)
        self.conn: socket.socket | None = None
        self.framer = Framer()
        self.outbox = bytearray()
        self.pending: list[tuple[int, Ticket]] = []
        self.events: list[tuple[SafetyEvent, SafetyEvent | None]] = []
        self.server_pid: int | None = None
        self.pidfd: int | None = None
        self.last_heard = time.monotonic()
        self.alone_since: float | None = time.monotonic()  # no server yet
        self.had_server = False
        self.run_note: tuple[int | None, int] = (None, 0)
        self.unsent: list[tuple[Any, ...]] = []  # safety events raised with no server attached
        self.state_version = 0
        self._state: dict[str, Any] | None = None
        self._scene_obj: Any = None
        self.exiting: str | None = None
        self.realtime: realtime.Realtime | None = None
        loop.on_safety_event(self._on_event)

    # --- set-up ----------------------------------------------------------------------------------
    @staticmethod
    def _listen(path: Path) -> socket.socket:
        if path.exists():
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
            except OSError:
                path.unlink()  # a stale socket of a cell that is gone
            else:
                probe.close()
                raise RuntimeError(f"a cell already listens on {path}")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(str(path))
        os.chmod(path, 0o600)
        s.listen(4)
        s.setblocking(False)
        return s

    def _on_event(self, event: SafetyEvent) -> None:
        # In the ticking thread as the event is raised: the latched trip is the event's own.
        self.events.append((event, self.loop.controller.safety.tripped))

    # --- the server's side -----------------------------------------------------------------------
    def _send(self, msg: tuple[Any, ...]) -> None:
        if self.conn is None:
            if msg[0] == "event" and len(self.unsent) < MAX_UNSENT:
                self.unsent.append(msg)  # for the next server: its recorder stores them
            return
        self.outbox += pack(msg)
        self._flush()

    def _flush(self) -> None:
        conn = self.conn
        while conn is not None and self.outbox:
            try:
                n = conn.send(self.outbox)
            except BlockingIOError:
                break
            except OSError as exc:
                self._server_lost(f"its socket failed: {exc}")
                return
            del self.outbox[:n]
        if len(self.outbox) > MAX_OUTBOX:
            self._server_lost("it has read nothing for a long time")

    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except BlockingIOError:
            return
        try:
            check_peer(conn)
        except WireError:
            conn.close()
            return
        if self.conn is not None:
            conn.sendall(pack(("refused", "another server is attached to this cell")))
            conn.close()
            return
        conn.setblocking(False)
        self.conn = conn
        self.framer = Framer()
        self.outbox = bytearray()
        self.last_heard = time.monotonic()

    def _server_lost(self, why: str) -> None:
        """The server is gone: hold the robot (the fault stops motion and the spindle on the next
        tick), forget its commands, keep the ring, and wait for another."""
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        self.conn = None
        self.outbox = bytearray()
        self.pending = []
        if self.pidfd is not None:
            os.close(self.pidfd)
            self.pidfd = None
        self.alone_since = time.monotonic()
        if self.cfg.owned and why == "goodbye":
            self.exiting = "its server stopped"
            return
        if why != "goodbye":
            self.loop.fault(f"the server was lost ({why}): motion stopped, spindle off")

    def _poll(self, timeout_s: float) -> None:
        """Accept, read and act on the server's messages, without blocking past `timeout_s`."""
        fds: list[Any] = [self.listener]
        if self.conn is not None:
            fds.append(self.conn)
        if self.pidfd is not None:
            fds.append(self.pidfd)
        try:
            ready, _, _ = select.select(fds, [], [], timeout_s)
        except InterruptedError:
            ready = []
        now = time.monotonic()
        if self.pidfd is not None and self.pidfd in ready:
            self._server_lost(f"process {self.server_pid} exited")
        if self.conn is not None and self.conn in ready:
            self._read(now)
        if self.listener in ready:
            self._accept()
        if self.conn is not None and now - self.last_heard > self.cfg.heartbeat_s:
            ms = (now - self.last_heard) * 1e3
            self._server_lost(f"no heartbeat for {ms:.0f} ms")
        if self.outbox:
            self._flush()
        alone = self.alone_since
        if self.conn is None and alone is not None and now - alone > self.cfg.orphan_s:
            self.exiting = f"no server for {self.cfg.orphan_s:g} s"

    def _read(self, now: float) -> None:
        assert self.conn is not None
        try:
            data = self.conn.recv(1 << 20)
        except BlockingIOError:
            return
        except OSError as exc:
            self._server_lost(f"its socket failed: {exc}")
            return
        if not data:
            self._server_lost("its socket closed")
            return
        self.last_heard = now
        try:
            messages = self.framer.feed(data)
        except Exception as exc:
            self._server_lost(f"it sent garbage: {exc}")
            return
        for msg in messages:
            self._handle(msg)
            if self.conn is None:
                return

    def _handle(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "cmd":
            _, mid, command = msg
            self.pending.append((mid, self.loop.submit(command)))
        elif kind == "beat":
            pass
        elif kind == "query":
            _, mid, name, args = msg
            try:
                self._send(("answer", mid, _safe(self._query(name, *args)), None))
            except Exception as exc:
                self._send(("answer", mid, None, _safe(exc)))
        elif kind == "hello":
            self._hello(msg[1])
        elif kind == "run":
            self.run_note = (msg[1], msg[2])
        elif kind == "bye":
            self._server_lost("goodbye")

    def _hello(self, who: dict[str, Any]) -> None:
        self.server_pid = int(who["pid"])
        try:
            self.pidfd = os.pidfd_open(self.server_pid)
        except OSError:
            self.pidfd = None  # the heartbeat still notices it
        resumed = self.had_server
        self.had_server = True
        self.alone_since = None
        info = self.loop.cell.info  # the cell as the loop drives it
        self._send(
            (
                "welcome",
                {
                    "cell_id": self.cfg.cell_id,
                    "pid": os.getpid(),
                    "segments": self.names,
                    "info": info,
                    "config": self.loop.config,
                    "surface": self.session.cell.surface,
                    "pacing": self.cfg.pacing,
                    "resumed": resumed,
                    "run": self.run_note,
                    "realtime": None if self.realtime is None else self.realtime.as_dict(),
                    "ring_rows": RING_ROWS,
                },
            )
        )
        self._state = None  # send it anew
        self._publish_state()
        unsent, self.unsent = self.unsent, []
        for msg in unsent:
            self._send(msg)

    def _query(self, name: str, *args: Any) -> Any:
        session = self.session
        if name == "demonstration_meta":
            return session.demonstration_meta(*args)
        if name == "faults":
            cell = session.cell
            return (list(cell.active_faults), cell.injected_tick_error)
        if name == "stats":
            out = self.stats()
            if args and args[0]:  # and start a new window
                self._reset_stats()
            return out
        raise CellError(f"unknown query {name!r}")

    def stats(self) -> dict[str, Any]:
        """The pacing's own figures (the bench reads them)."""
        pacer = getattr(self, "pacer", None)
        out: dict[str, Any] = {"pacing": self.cfg.pacing, "late_ticks": self.loop.clock.late}
        if pacer is not None:
            out.update(pacer.stats.summary(), skipped=pacer.skipped)
        out["realtime"] = None if self.realtime is None else self.realtime.as_dict()
        out["sensor_age"] = self.sensor_age.summary()
        out["stop"] = {
            "taken": self._stop_taken,
            "row": self._stop_row,
            "ticks_to_zero_command": self._stop_ticks,
        }
        out["ticks"] = self.ring.written
        out["python_threads"] = threading.active_count()
        out["control_hz"] = self.loop.config.control_hz
        return out

    def _reset_stats(self) -> None:
        pacer = getattr(self, "pacer", None)
        if pacer is not None:
            self._late_base += pacer.stats.late  # the snapshot's late ticks keep counting
            pacer.stats.reset()
            pacer.skipped = 0
        self.sensor_age.reset()

    # --- after each tick -------------------------------------------------------------------------
    def _take_stop(self) -> None:
        """The STOP's own path: a new version of its slot is taken before any queued command."""
        v = self.stop.version
        if v == self._stop_seen or v % 2:  # odd: the server is writing it now
            return
        self._stop_seen = v
        got = self.stop.read()
        by = ""
        if got is not None:
            v, data = got
            with contextlib.suppress(Exception):
                by = str(pickle.loads(data))
        self.loop.submit_urgent(ProtectiveStop(by=by))
        self._stop_taken = v
        self._stop_row = self.ring.written
        self._stop_ticks = None

    def _publish_state(self) -> None:
        c = self.loop.controller
        state = {
            "tripped": c.safety.tripped,
            "admittance": c.admittance.params,
            "limits": c.safety.limits,
            "config": self.loop.config,
            "failed_ticks": self.loop._failed_ticks,
            "last_failure": self.loop._last_failure,
            "tare_pending": c.tare_pending,
            "surface": self.session.cell.surface,
            "realtime": None if self.realtime is None else self.realtime.as_dict(),
        }
        if state != self._state:
            self._state = state
            self.state_version += 1
            self._send(("state", state))

    def _after_tick(self) -> None:
        loop = self.loop
        snap = loop.snapshot
        for event, tripped in self.events:
            self._send(("event", event, tripped))
        done = [(mid, t) for mid, t in self.pending if t.done] if self.pending else []
        if self.events or done:
            # The state first: a server that sees a command taken sees what it changed.
            self._publish_state()
        self.events = []
        if done:
            self.pending = [(mid, t) for mid, t in self.pending if not t.done]
            for mid, t in done:
                err = t._error
                error = None if err is None else _safe(err)
                extra = None
                if isinstance(t.command, Extension) and t.command.changes_faults:
                    # The simulation's faults as the tick that took the command left them (a
                    # query would come ticks later, after a fault due soon had fired).
                    extra = {"faults": _safe(self._query("faults"))}
                self._send(("done", mid, t.row, _safe(t._result), error, extra))
        if snap is None:
            return
        truth = snap.truth
        if truth is not None and truth.scene is not None and truth.scene is not self._scene_obj:
            self._scene_obj = truth.scene
            data = pickle.dumps(truth.scene, protocol=pickle.HIGHEST_PROTOCOL)
            if len(data) <= SCENE_BYTES:
                self.scene.write(data)
        self._write_vector()

    def _write_vector(self) -> None:
        snap = self.loop.snapshot
        if snap is None:
            return
        extra = {
            "state_version": float(self.state_version),
            "stop_taken": float(self._stop_taken),
            "stop_row": float(self._stop_row),
            "written": float(self.ring.written),
            "failed_ticks": float(self.loop._failed_ticks),
            "failing": 1.0 if self.loop.health.failing else 0.0,
        }
        self.vec.write(layout.pack(snap, time.monotonic_ns(), self._tick_ns, extra))

    def _tick(self) -> None:
        self._take_stop()
        self.loop.beat()
        self.loop.tick()  # never raises: a failure latches a fault
        reading = self.loop.last_reading
        if reading is not None:
            age = max(reading.t_s - reading.handle.t_s, reading.t_s - reading.flange.t_s)
            self.sensor_age.add(int(age * 1e9))
        if self._stop_ticks is None and self._stop_row >= 0:
            snap = self.loop.snapshot
            if snap is not None and not snap.v_cmd.any():
                self._stop_ticks = self.ring.written - 1 - self._stop_row
        last = self.loop._last_tick_wall  # the last tick that read the cell (a failed one did not)
        self._tick_ns = 0 if last is None else int(last * 1e9)
        self._after_tick()

    # --- the loop --------------------------------------------------------------------------------
    def run(self) -> str:
        """Tick until the cell is asked to end or left alone too long; why it ended."""
        self._tick()  # one published snapshot before anyone attaches
        try:
            if self.cfg.pacing == "live":
                self._run_live()
            else:
                self._run_headless()
        finally:
            self.close()
        return self.exiting or "ended"

    def _run_live(self) -> None:
        cfg = self.cfg
        if cfg.realtime:
            self.realtime = realtime.apply(fifo=True, cpu=realtime.pick_cpu())
        else:
            self.realtime = realtime.apply(fifo=False)
        for w in self.realtime.warnings:
            print(f"cell: {w}", file=sys.stderr, flush=True)
        realtime.gc_setup()
        rt = self.realtime = dataclasses.replace(self.realtime, gc=realtime.gc_state())
        print(
            f"cell: {rt.policy} priority {rt.priority} on cpus {list(rt.cpus)}, RLIMIT_RTTIME "
            f"{rt.rttime_us} us, BLAS threads {rt.blas_threads}, gc {rt.gc}, "
            f"{threading.active_count()} Python thread(s)",
            file=sys.stderr,
            flush=True,
        )
        self._state = None
        self._publish_state()  # the server hears what it got
        self.pacer = pacer = DeadlinePacer(self.loop.period_s)
        pacer.start()
        clock = self.loop.clock
        while self.exiting is None:
            pacer.wait()
            self._poll(0.0)
            self._tick()
            clock.late = self._late_base + pacer.stats.late
            if pacer.slack_ns() > GC_SLACK_NS:
                realtime.gc_in_slack()

    def _run_headless(self) -> None:
        loop = self.loop
        gc.freeze()
        while self.exiting is None:
            busy = loop.busy()
            self._poll(0.0 if busy else IDLE_POLL_S)
            if busy:
                for _ in range(HEADLESS_BATCH):
                    self._tick()
            else:
                self._take_stop()
                loop.beat()
                self._after_tick()

    def close(self) -> None:
        """Hold the robot, then remove the socket and the segments (only the cell does)."""
        cell = self.session.cell
        for action in (cell.stop_motion, lambda: cell.set_spindle(False)):
            with contextlib.suppress(Exception):
                action()
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        with contextlib.suppress(OSError):
            self.listener.close()
        with contextlib.suppress(OSError):
            self.cfg.socket_path.unlink()
        for seg in (self.ring, self.vec, self.scene, self.stop):
            with contextlib.suppress(Exception):
                seg.close()
                seg.unlink()
        with contextlib.suppress(Exception):
            cell.close()


def main(cfg: HostConfig) -> int:
    """`polishcell cell`: run the cell until it is left alone; SIGTERM and SIGINT end it
    cleanly."""

    def _end(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, _end)
    signal.signal(signal.SIGINT, _end)
    host = CellHost(cfg)
    print(
        f"cell {cfg.cell_id}: pid {os.getpid()}, socket {cfg.socket_path}, "
        f"{cfg.control_hz:g} Hz {cfg.pacing}",
        file=sys.stderr,
        flush=True,
    )
    try:
        why = host.run()
    except SystemExit:
        host.close()
        raise
    print(f"cell {cfg.cell_id}: ended ({why})", file=sys.stderr, flush=True)
    return 0
