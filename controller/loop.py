"""`ControlLoop`: the only code that touches the cell.

Each tick: take queued commands (never blocking), read the cell, run the controller, send the
velocity, let the period pass, record the tick, publish an immutable snapshot. Pacing is `live`
(simulated time tracks the wall clock; a simulated plant may catch up in small batches) or
`headless` (as fast as the CPU allows, driven from the caller's thread).
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from controller import pacing
from controller.cell import Cell, CellCommand, CellReading, Extensible
from controller.commands import (
    Command,
    Extension,
    Jog,
    JogHold,
    JogStop,
    ProtectiveStop,
    Reset,
    Retract,
    SetAdmittance,
    SetSafetyLimits,
    SetSpindle,
    StartAutonomous,
    StartDemonstration,
    Stop,
    Tare,
    Ticket,
)
from controller.config import ControllerConfig
from controller.core import Controller, TickOutput
from controller.errors import CellError, ControllerError, ModeError
from controller.modes import Mode, Phase
from controller.record import COL, N_COLUMNS, Rows, TickBuffer, tick_row
from controller.safety import SafetyEvent, TripReason
from controller.snapshot import LoopHealth, Snapshot
from controller.timing import SECTIONS, CycleTimer


class ControlLoop:
    def __init__(
        self,
        cell: Cell,
        config: ControllerConfig | None = None,
        buffer_capacity: int = 1 << 17,
        auto_tare: bool = True,
    ) -> None:
        self.config = config or ControllerConfig()
        self.cell = cell
        self.period_s = self.config.period_s
        cell.connect(self.period_s)
        self.controller = Controller(self.config, cell.info)
        self.buffer: Rows = TickBuffer(buffer_capacity)
        self._queue: queue.SimpleQueue[Ticket] = queue.SimpleQueue()
        # The STOP's own queue: drained before any other command, so none can delay it.
        self._urgent: queue.SimpleQueue[Ticket] = queue.SimpleQueue()
        self._seq = 0
        self._snapshot: Snapshot | None = None
        # The contact point as last published (a copy), and the array it was copied from: it is
        # replaced, never written in place, so a new copy is due only when it changes.
        self._cp_from: np.ndarray | None = None
        self._cp_pub: np.ndarray | None = None
        self._origin = np.array(cell.info.workpiece_origin_m, dtype=float)
        self._origin.flags.writeable = False
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self.clock = CycleTimer()
        self._listeners: list[Callable[[SafetyEvent], None]] = []
        self.events: list[SafetyEvent] = []
        # The latching events raised since the last reset: a condition that trips again while
        # latched hands back its first event (SafetyMonitor.trip), which is not raised twice.
        self._raised: set[SafetyEvent] = set()
        self._failed_ticks = 0
        self._failed_actions = 0
        self._last_failure: str | None = None
        self._last_tick_wall: float | None = None  # time.monotonic() of the last measured tick
        self._last_attempt_wall: float | None = None
        self._heartbeat: float | None = None  # time.monotonic() each time the thread comes round
        self.last_reading: CellReading | None = None  # the last tick's, as the cell gave it
        if auto_tare:
            self.controller.request_tare()

    # --- commands ---
    def submit(self, command: Command) -> Ticket:
        """Queue a command for the next tick; never blocks."""
        ticket = Ticket(command)
        self._queue.put(ticket)
        return ticket

    def submit_urgent(self, command: Command) -> Ticket:
        """Queue a command ahead of every queued one (the STOP's path); never blocks."""
        ticket = Ticket(command)
        self._urgent.put(ticket)
        return ticket

    def fault(self, detail: str, reason: TripReason = TripReason.CELL) -> SafetyEvent:
        """Latch a fault from outside the controller (the cell's host lost its server): the next
        tick stops motion and the spindle. Call between ticks, from the thread that ticks."""
        event = self.controller.cell_fault(detail, reason)
        self._on_event_safely(event)
        return event

    def on_safety_event(self, fn: Callable[[SafetyEvent], None]) -> None:
        self._listeners.append(fn)

    def _apply(self, cmd: Command) -> Any:
        c = self.controller
        match cmd:
            case StartDemonstration():
                c.start_demonstration()
                return c.mode
            case StartAutonomous(plan=plan, source=source):
                c.start_autonomous(plan, source)
                return c.mode
            case Stop():
                c.stop()
                return c.mode
            case ProtectiveStop(by=by):
                event = c.protective_stop(by)
                self._on_event(event)
                return event
            case Reset():
                c.reset(blocked_by=self._reset_blockers())
                self._raised.clear()
                self._last_failure = None
                return c.mode
            case Retract():
                c.retract()
                return c.phase
            case Jog(direction=direction):
                c.jog(direction)
                return c.phase
            case JogHold():
                c.jog_hold()
                return c.phase
            case JogStop():
                c.jog_stop()
                return c.phase
            case Tare():
                c.request_tare()
                return None
            case SetAdmittance(params=params):
                c.set_admittance(params)
                return params
            case SetSafetyLimits(limits=limits):
                c.set_safety_limits(limits)
                return limits
            case SetSpindle(on=on):
                if on and c.mode is Mode.FAULT:
                    raise ModeError("cannot start the spindle in fault")
                return self.cell.set_spindle(on)
            case Extension():
                return self._extension(cmd)
        raise ControllerError(f"unknown command {cmd!r}")

    def _extension(self, cmd: Extension) -> Any:
        """A backend's own command goes to the cell unchanged: the loop knows none of their
        kinds, so a new backend adds no branch here."""
        cell = self.cell
        if not isinstance(cell, Extensible):
            raise CellError(
                f"{type(cmd).__name__} is not a command the {cell.info.backend} cell knows: "
                "it takes only the commands every cell understands"
            )
        return cell.apply_extension(cmd, self.controller.mode)

    def _reset_blockers(self) -> list[str]:
        """What the cell says would trip it again right after a reset (an injected fault)."""
        cell = self.cell
        return cell.reset_blockers() if isinstance(cell, Extensible) else []

    def _drain_commands(self) -> None:
        for q in (self._urgent, self._queue):
            while True:
                try:
                    ticket = q.get_nowait()
                except queue.Empty:
                    break
                self._take(ticket)

    def _take(self, ticket: Ticket) -> None:
        ticket.row = self.buffer.written  # this tick's row comes next
        try:
            ticket._finish(self._apply(ticket.command))
        except (ControllerError, ValueError, KeyError) as exc:
            ticket._finish(error=exc)  # refused: the cell's state or the input does not fit
        except Exception as exc:
            # Not a refusal but a failure of the cell or our code: the caller hears of it and
            # the tick's guard latches a fault and stops motion.
            ticket._finish(error=exc)
            raise

    # --- the tick ---
    SECTIONS = SECTIONS

    def tick(self) -> Snapshot:
        """One tick. It never raises: any error latches a fault, stops motion and the spindle,
        emits a safety event, and the loop goes on ticking so the cell can be watched and reset."""
        try:
            return self._tick()
        except Exception as exc:
            return self._tick_failed(exc)

    def _tick_failed(self, exc: BaseException) -> Snapshot:
        self._failed_ticks += 1
        detail = f"control tick failed: {type(exc).__name__}: {exc}"[:500]
        c = self.controller
        if detail != self._last_failure or c.mode is not Mode.FAULT:
            # One event per distinct failure while latched, not one per tick.
            self._last_failure = detail
            self._on_event_safely(c.cell_fault(detail, TripReason.CONTROL))
        cell = self.cell
        for action in (cell.stop_motion, lambda: cell.set_spindle(False), cell.step):
            try:
                action()
            except Exception:  # the cell itself is failing; the fault is latched already
                self._failed_actions += 1
        # Publish the fault without a new measurement: nothing was read that could be trusted.
        prev = self._snapshot
        row = np.full(N_COLUMNS, math.nan) if prev is None else prev.row.copy()
        row[COL["mode"]] = float(Mode.FAULT)
        row.flags.writeable = False
        self._seq += 1
        snap = Snapshot(
            seq=self._seq,
            t_s=prev.t_s if prev is not None else math.nan,
            mode=Mode.FAULT,
            phase=c.phase,
            row=row,
            origin_m=self._origin,
            in_contact=prev.in_contact if prev is not None else False,
            contact_point_m=prev.contact_point_m if prev is not None else None,
            spindle_on=False,
            tripped=c.safety.tripped,
            timing=self.clock.last(self._seq),
            truth=prev.truth if prev is not None else None,
        )
        self._snapshot = snap
        self._last_attempt_wall = time.monotonic()
        return snap

    def _on_event_safely(self, event: SafetyEvent) -> None:
        try:
            self._on_event(event)
        except Exception:  # a listener's failure must not take the guard down with it
            self._failed_actions += 1

    @property
    def health(self) -> LoopHealth:
        """What the loop is doing, for a health check: safe to call from any thread."""
        snap = self._snapshot
        now = time.monotonic()
        last, beat, tried = self._last_tick_wall, self._heartbeat, self._last_attempt_wall
        return LoopHealth(
            running=self.running,
            mode=snap.mode if snap is not None else None,
            last_tick_age_s=None if last is None else now - last,
            heartbeat_age_s=None if beat is None else now - beat,
            failed_ticks=self._failed_ticks,
            last_failure=self._last_failure,
            failing=tried is not None and (last is None or tried > last),
        )

    def _tick(self) -> Snapshot:
        pc = time.perf_counter
        t0 = pc()
        if not (self._urgent.empty() and self._queue.empty()):
            self._drain_commands()
        cell = self.cell
        t1 = pc()
        reading = cell.read()
        self.last_reading = reading
        t2 = pc()
        out = self.controller.update(reading)
        if out.event is not None:
            self._on_event(out.event)
        for warning in out.warnings:
            self._on_event(warning)
        if out.mode is Mode.FAULT and reading.spindle_on:
            cell.set_spindle(False)
        t3 = pc()
        try:
            v_applied = cell.send(CellCommand(out.v_cmd)).vel_m_s
        except CellError as exc:
            self._on_event(self.controller.cell_fault(str(exc)))
            v_applied = np.zeros(3)
        self.controller.command_sent(v_applied)
        if out.stop_motion:
            cell.stop_motion()
        t4 = pc()
        cell.step()
        t5 = pc()
        snap = self._publish(reading, out, v_applied)
        self.clock.tick_done((t0, t1, t2, t3, t4, t5, pc()))
        return snap

    @property
    def timing_ticks(self) -> int:
        """Ticks run since the loop was built."""
        return self._seq

    def section_breakdown_us(self) -> dict[str, float]:
        """Mean time per tick of each section since the loop was built (µs)."""
        return self.clock.breakdown_us(self._seq)

    def _on_event(self, event: SafetyEvent) -> None:
        if not event.warning:
            if event in self._raised:
                return  # the same condition again while latched: one alarm (ISA-18.2)
            self._raised.add(event)
        self.events.append(event)
        for fn in self._listeners:
            fn(event)

    def _publish(self, reading: CellReading, out: TickOutput, v_applied: np.ndarray) -> Snapshot:
        c = self.controller
        cp = c.contact_point
        if cp is not self._cp_from:
            self._cp_from = cp
            self._cp_pub = None if cp is None else cp.copy()
            if self._cp_pub is not None:
                self._cp_pub.flags.writeable = False
        row = tick_row(reading, out, v_applied, self._origin, cp)
        self.buffer.append(row)
        self._seq += 1
        seq = self._seq
        row.setflags(write=False)  # (measured: 0.7 us; through `flags`, 1.3)
        # Positional: this runs every tick (the fields in Snapshot's order).
        snap = Snapshot(
            seq,
            reading.t_s,
            out.mode,
            out.phase,
            row,
            self._origin,
            out.wrench.in_contact,
            self._cp_pub,
            reading.spindle_on,
            c.safety.tripped,
            self.clock.timing(seq, reading.t_s),
            reading.truth,
        )
        self._snapshot = snap
        self._last_tick_wall = self._last_attempt_wall = time.monotonic()
        return snap

    # --- pacing ---
    @property
    def snapshot(self) -> Snapshot | None:
        return self._snapshot

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run_for(self, duration_s: float) -> Snapshot:
        """Headless: run ticks for duration_s of cell time as fast as possible."""
        self._require_not_live()
        n = max(1, int(round(duration_s / self.period_s)))
        snap = self.tick()
        for _ in range(n - 1):
            snap = self.tick()
        return snap

    def run_until(
        self,
        predicate: Callable[[Snapshot], bool],
        timeout_s: float,
        progress: Callable[[Snapshot], None] | None = None,
    ) -> Snapshot:
        """Headless: tick until predicate(snapshot) holds or timeout_s of cell time has passed."""
        self._require_not_live()
        n = max(1, int(round(timeout_s / self.period_s)))
        snap = self.tick()
        for i in range(n):
            if predicate(snap):
                return snap
            snap = self.tick()
            if progress is not None and i % 250 == 0:
                progress(snap)
        raise TimeoutError(f"condition not reached within {timeout_s:g} s of cell time")

    def _require_not_live(self) -> None:
        if self.running:
            raise ModeError("the loop is running live; headless runs need it stopped")

    def start_live(self, wake_s: float = 0.005) -> None:
        """Run in a thread paced to the wall clock (its tick ring made resident first)."""
        if self._still_running():
            return  # not prefaulted: that would hold the ring's lock while the loop appends
        if isinstance(self.buffer, TickBuffer):
            self.buffer.prefault()
        self._start(pacing.run_live, wake_s)

    def start_headless(self, idle_sleep_s: float = 0.002, batch: int = 50) -> None:
        """Run in a thread as fast as the CPU allows while anything happens; sleep when idle."""
        self._start(pacing.run_headless, idle_sleep_s, batch)

    def _still_running(self, stopping_timeout_s: float = 10.0) -> bool:
        """Running and not asked to stop. A thread asked to stop is waited for, so that a new one
        never ticks beside it; ModeError if it does not end in time."""
        if not self.running:
            return False
        if self._running.is_set():
            return True
        if not self.stop_live(stopping_timeout_s):
            raise ModeError("the loop's previous thread has not ended; it cannot start again yet")
        return False

    def _start(self, target: Callable[..., None], *args: Any) -> None:
        if self._still_running():
            return
        self._running.set()
        self._thread = threading.Thread(
            target=target, args=(self, self._running, *args), name="control-loop", daemon=True
        )
        self._thread.start()

    def stop_live(self, timeout_s: float = 2.0) -> bool:
        """Ask the loop's thread to stop and wait up to `timeout_s` for it; True once it ended.
        A thread still finishing its tick stays the loop's (`running` stays true until it ends),
        so that no second thread can start ticking beside it."""
        self._running.clear()
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            if thread.is_alive():
                return False
            self._thread = None
        return True

    def busy(self) -> bool:
        """Anything to do: a run, a fault's motion, an operator's retract or jog, a pending tare,
        a queued command, or what a backend's own command started (a person's push on a simulated
        cell, a fault injected into it or still to come); otherwise the cell is at rest."""
        c = self.controller
        cell = self.cell
        return (
            c.mode is not Mode.IDLE
            or c.phase is not Phase.NONE
            or c.tare_pending
            or not self._queue.empty()
            or not self._urgent.empty()
            or (isinstance(cell, Extensible) and cell.extension_busy)
        )

    def beat(self) -> None:
        """The pacing thread came round (for the health check)."""
        self._heartbeat = time.monotonic()

    def failed_outside_tick(self, exc: BaseException) -> None:
        """The pacing itself raised: the same guard as a tick's."""
        self._tick_failed(exc)
