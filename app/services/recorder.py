"""The recorder: the one writer of a run's samples and of safety events and their clearing.

A thread of its own. It alone owns the read cursor into the loop's tick buffer and the chunk
numbers of the run it records, so no chunk is written twice or skipped (the database refuses a
second `(run_id, seq)` as well). A run's rows are its ticks from the one where the loop took its
start command to the first tick in another mode (which ends it, and is kept). The recorder decides
how a run ended from that tick: a fault, a stop someone asked for, the virtual operator done, or
the end of the plan; and writes the run's facts.

Safety events reach it in the order the loop raised them, each with the trip it belongs to (the
monitor's first latched event at that moment). A reset's clearing comes through the same queue
(`clear_alarms`), after every event the reset ended, and clears every stored event but those of the
trip latched then: a trip that began right after the reset stays active. Each stored event is
announced as an alarm.

It also stores the workpiece's ink map as each run started and ended (simulated cells only): the
scene handed to `begin` (the one the loop had published when it took the start, before the
spindle ran), and the latest one the loop published when the run's end is written (scenes are
refreshed about 30 times a second of cell time). A scene is a reference out of the loop's
snapshot, never written again; encoding and storing it happen here, never in the loop or on the
event loop.

Other threads talk to it only through `begin`, `request_end`, `clear_alarms` and `close`; none of
them blocks on the database.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import queue
import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session, func, select

from app.cellproc.link import CellLink
from app.services import inkmaps
from app.services.alarms import alarm_event, clear
from app.services.runs import finish_run
from app.tables import InkWhen, Run, RunInk, RunStatus, SafetyEventRow, SampleChunk
from app.usecases.headless import operator_done
from controller.cell import SceneView
from controller.commands import SetSpindle, Stop
from controller.modes import Mode
from controller.record import COL
from controller.safety import SafetyEvent
from sim.commands import SimDetachOperator

Emit = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class ClearAlarms:
    """A reset happened: clear the alarms of the trips it ended."""

    at: datetime
    by: str
    done: concurrent.futures.Future[int]  # how many alarms it cleared, once stored


Trip = SafetyEvent | None  # a trip is known by its first event


@dataclass(eq=False)
class _Active:
    run_id: int
    mode: Mode
    cursor: int  # next buffer row to read
    virtual_operator: bool
    done: concurrent.futures.Future[RunStatus]
    seq: int = 0  # the next chunk's number
    pending: list[np.ndarray] = field(default_factory=list)  # rows read, not yet stored
    end_status: RunStatus | None = None  # asked for (stop, shutdown) or decided (operator done)
    ended: RunStatus | None = None  # the rows ended: the run's facts still to be written
    dropped: int = 0
    ink: dict[InkWhen, SceneView] = field(default_factory=dict)  # captured, not yet stored
    ink_stored: set[InkWhen] = field(default_factory=set)


class Recorder:
    def __init__(self, engine: Engine, link: CellLink, chunk_s: float, emit: Emit) -> None:
        self.engine = engine
        self.link = link
        self.chunk_s = chunk_s
        self.emit = emit
        self._lock = threading.Lock()  # guards `_active` hand-over; never held across I/O
        self._active: _Active | None = None
        self._events: queue.SimpleQueue[tuple[SafetyEvent, Trip] | ClearAlarms] = (
            queue.SimpleQueue()
        )
        self._unsaved_events: list[tuple[SafetyEvent, Trip, int | None] | ClearAlarms] = []
        self._uncleared: list[tuple[int, Trip]] = []  # stored events not yet cleared, by id
        self._wake = threading.Event()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        link.on_safety_event(self._on_safety_event)  # one queue for the server's life: none lost

    # --- from any thread ---------------------------------------------------------------------
    @property
    def active_run(self) -> int | None:
        a = self._active
        return None if a is None else a.run_id

    def begin(
        self,
        run_id: int,
        mode: Mode,
        cursor: int,
        virtual_operator: bool,
        ink_before: SceneView | None = None,
    ) -> concurrent.futures.Future[RunStatus]:
        """Record run `run_id` from buffer row `cursor` on, and store `ink_before` as the ink map
        it started on. Returns a future of how it ended."""
        done: concurrent.futures.Future[RunStatus] = concurrent.futures.Future()
        with self._lock:
            if self._active is not None:
                raise RuntimeError(f"run {self._active.run_id} is still being recorded")
            self._active = _Active(run_id, mode, cursor, virtual_operator, done)
            if ink_before is not None:
                self._active.ink[InkWhen.BEFORE] = ink_before
        self._wake.set()
        return done

    def request_end(
        self, run_id: int, status: RunStatus
    ) -> concurrent.futures.Future[RunStatus] | None:
        """Say how run `run_id` is about to end (call before the command that ends it reaches the
        loop). None if it is not the run being recorded."""
        with self._lock:
            a = self._active
            if a is None or a.run_id != run_id:
                return None
            if a.end_status is None:
                a.end_status = status
            return a.done

    def wake(self) -> None:
        self._wake.set()

    def _on_safety_event(self, event: SafetyEvent, tripped: SafetyEvent | None) -> None:
        # `tripped`: the trip the cell had latched as it raised the event.
        self._events.put((event, tripped))

    def recover(self, run_id: int, cursor: int) -> int:
        """A server that went away left run `run_id` recording, from ring row `cursor` on; this
        server attached to the same cell: store the rows still in the ring after those already
        stored, up to the tick that ended the run, and end it as interrupted. Returns the rows
        stored now. Blocking (the database): from a worker thread, before `start`."""
        with Session(self.engine) as s:
            run = s.get(Run, run_id)
            # Only a run this start found recording (and marked interrupted): one that ended
            # with its server, or was recovered before, has every row it will have.
            if (
                run is None
                or run.status != RunStatus.INTERRUPTED.value
                or "recovered_rows" in (run.meta or {})
            ):
                return 0
            stored, chunks = s.exec(
                select(func.coalesce(func.sum(SampleChunk.n_rows), 0), func.count())
                .select_from(SampleChunk)
                .where(SampleChunk.run_id == run_id)
            ).one()
            mode = Mode.DEMONSTRATION if run.kind == "demonstration" else Mode.AUTONOMOUS
        d = self.link.buffer.drain(cursor + int(stored))
        rows = d.rows
        if len(rows) and rows[0, COL["mode"]] != float(mode) and not d.dropped:
            return 0  # its rows end before the first not stored: nothing is missing
        other = np.flatnonzero(rows[:, COL["mode"]] != float(mode))
        if len(other):
            rows = rows[: int(other[0]) + 1]  # the tick that ended it belongs to it
        a = _Active(run_id, mode, d.cursor, False, concurrent.futures.Future(), seq=int(chunks))
        a.dropped = d.dropped
        if len(rows):
            a.pending.append(rows)
            self._write_chunk(a)
        with Session(self.engine) as s:
            done = finish_run(s, run_id, RunStatus.INTERRUPTED)
            if done is not None:
                extra = {"recovered_rows": int(len(rows))}
                if d.dropped:
                    extra["dropped_rows"] = int(d.dropped)
                done.meta = {**done.meta, **extra}
                s.add(done)
                s.commit()
        return int(len(rows))

    def clear_alarms(self, by: str) -> concurrent.futures.Future[int]:
        """Call after a reset: clear the alarms of the trips it ended. A future of how many were
        cleared, set once stored."""
        done: concurrent.futures.Future[int] = concurrent.futures.Future()
        self._events.put(ClearAlarms(datetime.now(UTC), by, done))
        self._wake.set()
        return done

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 3.0) -> None:
        """Store what is left and stop; a run still recording ends as interrupted."""
        a = self._active
        if a is not None:
            self.request_end(a.run_id, RunStatus.INTERRUPTED)
        self._closing.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        else:
            self.step(final=True)

    # --- the recorder's thread ---------------------------------------------------------------
    def _run(self) -> None:
        while not self._closing.is_set():
            self._wake.wait(self.chunk_s)
            self._wake.clear()
            self._guarded_step(final=False)
        self._guarded_step(final=True)

    def _guarded_step(self, final: bool) -> None:
        try:
            self.step(final)
        except Exception:  # the database is down or refused: keep everything, retry next time
            traceback.print_exc()

    def step(self, final: bool = False) -> None:
        """Read new rows, store a chunk, store events, and end the run where its rows end.
        With `final`, the run ends here (as its requested status, or interrupted)."""
        self._save_events()
        a = self._active
        if a is None:
            return
        if a.ended is None:
            self._read(a, final)
        if a.pending:
            self._write_chunk(a)
        if a.ink:
            self._write_ink(a)
        if a.ended is not None:
            self._end(a)

    def _read(self, a: _Active, final: bool) -> None:
        d = self.link.buffer.drain(a.cursor)
        a.dropped += d.dropped
        rows = d.rows
        mode = rows[:, COL["mode"]] if len(rows) else rows[:, 0]
        other = np.flatnonzero(mode != float(a.mode))
        if len(other):
            last = int(other[0])  # the tick that ended the run belongs to it
            rows = rows[: last + 1]
            end_mode = Mode(int(mode[last]))
            a.ended = self._how_it_ended(a, end_mode)
            if end_mode is Mode.FAULT and a.virtual_operator and self.link.info.simulated:
                self.link.submit(SimDetachOperator())  # a person lets go when the robot stops
        elif final:
            a.ended = a.end_status or RunStatus.INTERRUPTED
        elif self.link.lost is not None:
            a.ended = RunStatus.FAULTED  # the cell process ended: its last rows are all there are
        else:
            self._check_operator(a)
        a.cursor = d.cursor - (d.rows.shape[0] - rows.shape[0])
        if len(rows):
            a.pending.append(rows)

    @staticmethod
    def _how_it_ended(a: _Active, end_mode: Mode) -> RunStatus:
        if end_mode is Mode.FAULT:
            return RunStatus.FAULTED
        if a.end_status is not None:
            return a.end_status
        return RunStatus.COMPLETED  # the plan ran out (autonomous)

    def _check_operator(self, a: _Active) -> None:
        """A virtual operator that has finished its cycles ends the demonstration: complete. Only
        a run that a virtual operator demonstrates: a person's ends when they stop it."""
        snap = self.link.snapshot
        if (
            a.mode is Mode.DEMONSTRATION
            and a.virtual_operator
            and a.end_status is None
            and snap is not None
            and operator_done(snap)
        ):
            with self._lock:
                if a.end_status is None:
                    a.end_status = RunStatus.COMPLETED
            self.link.submit(Stop())
            self.link.submit(SetSpindle(False))

    def _write_chunk(self, a: _Active) -> None:
        rows = np.concatenate(a.pending) if len(a.pending) > 1 else a.pending[0]
        with Session(self.engine) as s:
            s.add(
                SampleChunk(
                    run_id=a.run_id,
                    seq=a.seq,
                    t0_s=float(rows[0, 0]),
                    t1_s=float(rows[-1, 0]),
                    n_rows=int(rows.shape[0]),
                    n_cols=int(rows.shape[1]),
                    data=np.ascontiguousarray(rows, dtype="<f8").tobytes(),
                )
            )
            run = s.get(Run, a.run_id)
            if run is not None:
                run.n_samples += int(rows.shape[0])
                s.add(run)
            s.commit()
        # Only once stored: a failed write keeps the rows and the number for the next try.
        a.pending = []
        a.seq += 1

    def _scene(self) -> SceneView | None:
        """The latest scene the loop published; None on a cell without one (hardware)."""
        return self.link.latest_scene()

    def _write_ink(self, a: _Active) -> None:
        with Session(self.engine) as s:
            for when, scene in a.ink.items():
                e = inkmaps.encode(scene)
                s.add(
                    RunInk(
                        run_id=a.run_id,
                        when=when.value,
                        t_s=e.t_s,
                        resolution_m=e.resolution_m,
                        n_cells=e.n_cells,
                        data=e.data,
                    )
                )
            s.commit()
        # Only once stored: a failed write keeps the scenes for the next try.
        a.ink_stored.update(a.ink)
        a.ink = {}

    def _end(self, a: _Active) -> None:
        assert a.ended is not None
        if InkWhen.AFTER not in a.ink and InkWhen.AFTER not in a.ink_stored:
            scene = self._scene()
            if scene is not None:
                a.ink[InkWhen.AFTER] = scene
        if a.ink:
            self._write_ink(a)
        with Session(self.engine) as s:
            run = finish_run(s, a.run_id, a.ended)
            if run is not None and a.dropped:
                run.meta = {**run.meta, "dropped_rows": a.dropped}
                s.add(run)
                s.commit()
            msg = {
                "type": "run",
                "run_id": a.run_id,
                "kind": run.kind if run else None,
                "status": a.ended.value,
                "n_samples": run.n_samples if run else 0,
                "ink_removed": (run.meta or {}).get("ink_removed") if run else None,
            }
        with self._lock:
            self._active = None
        self.link.note_run(None, 0)  # the cell holds no run for a server that comes after
        a.done.set_result(a.ended)
        self.emit(msg)

    def _save_events(self) -> None:
        run_id = self.active_run
        while True:
            try:
                item = self._events.get_nowait()
            except queue.Empty:
                break
            self._unsaved_events.append(
                item if isinstance(item, ClearAlarms) else (item[0], item[1], run_id)
            )
        if not self._unsaved_events:
            return
        uncleared = list(self._uncleared)
        raised: list[dict[str, Any]] = []
        cleared: list[tuple[ClearAlarms, int]] = []
        with Session(self.engine) as s:
            for entry in self._unsaved_events:
                if isinstance(entry, ClearAlarms):
                    latched = self.link.tripped
                    ids = {i for i, trip in uncleared if trip is None or trip != latched}
                    clear(s, sorted(ids), entry.at, entry.by)
                    uncleared = [(i, trip) for i, trip in uncleared if i not in ids]
                    cleared.append((entry, len(ids)))
                    continue
                e, trip, rid = entry
                row = SafetyEventRow(
                    cell_t_s=e.t_s,
                    reason=e.reason.value,
                    detail=e.detail,
                    backoff=e.backoff,
                    run_id=rid,
                )
                s.add(row)
                s.flush()  # its id, for the alarm
                uncleared.append((int(row.id or 0), trip))
                raised.append(alarm_event(row, first_out=trip == e))
            s.commit()
        # Only once stored: a failed write keeps everything, in order, for the next try.
        self._uncleared = uncleared
        self._unsaved_events = []
        for c, n in cleared:
            with contextlib.suppress(concurrent.futures.InvalidStateError):  # gave up waiting
                c.done.set_result(n)
        for msg in raised:
            self.emit(msg)
