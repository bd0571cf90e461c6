"""The run lifecycle: the cell, through its link (app/cellproc/link.py) only. The cell runs in a
process of its own; this one sends it commands and reads its rows and snapshots.

One owner, an `asyncio.Lock`, orders what starts a run or changes the workpiece; a second start
while one is under way is refused at once (409), never queued. Stop and the STOP never wait for the
owner: they go onto the loop's command queue. No thread lock is held across an `await`; the
database is reached only from worker threads (`run_blocking`).
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import numpy as np
from sqlalchemy import Engine
from sqlmodel import Session, select

from app.cellproc.link import CellLink, CellLost, link_config
from app.db import run_blocking
from app.services.control import Control
from app.services.errors import Conflict
from app.services.recorder import Recorder
from app.services.runs import clean_board_warning, surface_named, surface_spec
from app.settings import Settings
from app.tables import Run, RunKind, RunStatus, Surface
from controller.cell import SceneView
from controller.commands import (
    Command,
    Reset,
    SetSpindle,
    StartAutonomous,
    StartDemonstration,
    Stop,
    Ticket,
)
from controller.errors import ControllerError
from controller.modes import Mode
from sim.commands import SimAttachOperator, SimDetachOperator, SimSetWorkpiece
from sim.surfaces import PRESETS

STOP_WAIT_S = 5.0  # how long a stop waits for the recorder to write the run's end
SCENE_WAIT_S = 1.0  # how long a reader waits for the simulated cell's first scene


async def await_ticket(ticket: Ticket, timeout_s: float = 5.0) -> Any:
    """Wait for the loop to take a command without blocking the event loop."""
    deadline = time.monotonic() + timeout_s
    while not ticket.done:
        if time.monotonic() > deadline:
            raise TimeoutError("the control loop did not answer in time")
        await asyncio.sleep(0.001)
    return ticket.wait(0)


def _surface_named(engine: Engine, name: str) -> Surface:
    with Session(engine) as s:
        return surface_named(s, name)


def _insert_run(engine: Engine, run: Run) -> Run:
    with Session(engine) as s:
        s.add(run)
        s.commit()
        s.refresh(run)
    return run


class CellService:
    def __init__(self, settings: Settings, engine: Engine) -> None:
        self.settings = settings
        self.engine = engine
        with Session(engine) as s:
            row = s.exec(select(Surface).where(Surface.name == settings.surface)).first()
            spec = surface_spec(row) if row is not None else PRESETS["whiteboard"]
            self.surface_id: int | None = row.id if row is not None else None
            self.surface_name: str | None = row.name if row is not None else None
        # The cell, in its own process: started now (or attached to, if one runs alone on its
        # socket), built there by app/assembly.py as the settings' backend says.
        self.link = CellLink(link_config(settings, spec))
        self.listeners: list[Any] = []  # called with event dicts, from any thread
        self.recorder = Recorder(engine, self.link, settings.chunk_s, self._emit)
        # who may move the robot: Local or Remote
        self.control = Control(self._emit, settings.local_absent_s)
        self._owner: asyncio.Lock | None = None

    def _emit(self, msg: dict[str, Any]) -> None:
        for fn in list(self.listeners):
            fn(msg)

    def announce(self, msg: dict[str, Any]) -> None:
        """An event for the listeners (the events socket), from any thread."""
        self._emit(msg)

    # --- lifecycle -------------------------------------------------------------------------------
    async def start(self) -> None:
        """Start the cell (or attach to the one that runs alone on its socket), then the
        recorder; from the lifespan, once the server's start-up garbage is collected (a long
        collection would hold back the heartbeat the cell watches)."""
        self._owner = asyncio.Lock()
        await run_blocking(self.link.start)
        welcome = self.link.welcome
        if welcome.get("resumed") or not self.link.owned:
            surface = self.link.surface  # the cell's workpiece, whatever this server would choose
            if surface is not None and surface.name != self.surface_name:
                self.surface_id = self.surface_name = None
        run_id, cursor = welcome.get("run") or (None, 0)
        if run_id is not None:
            # A server before this one was recording on this cell when it went: its rows still in
            # the ring are stored, and the run ends as interrupted.
            n = await run_blocking(self.recorder.recover, int(run_id), int(cursor))
            print(f"cell: run {run_id} interrupted by the last server's end; {n} rows recovered")
            self.link.note_run(None, 0)
        self.recorder.start()

    async def shutdown(self) -> None:
        """Stop motion and the spindle first, then end the recording (interrupted), then the
        loop."""
        run_id = self.recorder.active_run
        if run_id is not None:
            self.recorder.request_end(run_id, RunStatus.INTERRUPTED)
        tickets = [self.submit(Stop()), self.submit(SetSpindle(False))]
        for t in tickets:
            try:
                await await_ticket(t, timeout_s=1.0)
            except (ControllerError, TimeoutError):
                pass  # in fault the robot is held already; a dead loop is stopped below
        await run_blocking(self.recorder.close)
        await run_blocking(self.link.close)

    def surface_changed(self, row: Surface) -> None:
        """A surface was renamed: the cell's state names its workpiece anew."""
        if row.id == self.surface_id:
            self.surface_name = row.name

    def submit(self, cmd: Command) -> Ticket:
        return self.link.submit(cmd)

    async def protective_stop(self, by: str, timeout_s: float = 5.0) -> int:
        """The protective stop, through its own path (no queued command can delay it); waits
        until the cell has taken it, and returns the ring row of the tick that took it."""
        version = self.link.protective_stop(by)
        deadline = time.monotonic() + timeout_s
        while True:
            taken, row = self.link.stop_taken()
            if taken >= version:
                return row
            if self.link.lost is not None:
                raise CellLost(self.link.lost)
            if time.monotonic() > deadline:
                raise TimeoutError("the cell did not take the STOP in time")
            await asyncio.sleep(0.001)

    async def restart_cell(self) -> None:
        """The cell process ended: start a new one (an operator's reset)."""
        await run_blocking(self.link.restart)
        self.surface_id, self.surface_name = await run_blocking(self._surface_of_cell)

    def _surface_of_cell(self) -> tuple[int | None, str | None]:
        with Session(self.engine) as s:
            row = s.exec(select(Surface).where(Surface.name == self.settings.surface)).first()
            return (row.id, row.name) if row is not None else (None, None)

    async def scene(self, wait_s: float = SCENE_WAIT_S) -> SceneView:
        """The simulated cell's latest scene (body poses, the ink left) from the loop's snapshot,
        refreshed about 30 times a second; waits briefly for the first. Conflict, with the reason,
        on a cell that has none (hardware)."""
        info = self.link.info
        if not info.simulated:
            raise Conflict(f"the {info.backend} cell has no ink map: only a simulation models ink")
        deadline = time.monotonic() + wait_s
        while True:
            snap = self.link.snapshot
            scene = self.link.latest_scene()
            if scene is not None:
                return scene
            if time.monotonic() > deadline:
                why = "the control loop has not ticked yet" if snap is None else "none published"
                raise Conflict(f"the simulated cell has no ink map yet ({why}): try again shortly")
            await asyncio.sleep(0.02)

    def _latest_scene(self) -> SceneView | None:
        return self.link.latest_scene()

    @property
    def active_run(self) -> int | None:
        return self.recorder.active_run

    @property
    def owner(self) -> asyncio.Lock:
        if self._owner is None:
            raise RuntimeError("the cell service has not been started")
        return self._owner

    # --- runs ------------------------------------------------------------------------------------
    def _claim(self, what: str) -> asyncio.Lock:
        """The owner, if free now; a start never waits behind another."""
        owner = self.owner
        if owner.locked():
            raise Conflict(f"cannot {what}: another run is being started on the cell")
        return owner

    def _require_idle(self) -> Any:
        if self.link.lost is not None:
            raise CellLost(self.link.lost)
        snap = self.link.snapshot
        if self.active_run is not None:
            raise Conflict(f"the cell is busy (run {self.active_run}); stop the current run first")
        if snap is not None and snap.mode is not Mode.IDLE:
            reason = f": {snap.tripped.detail}" if snap.tripped is not None else ""
            raise Conflict(f"the cell is busy ({snap.mode.name.lower()}{reason})")
        return snap

    async def _workpiece(self, surface: Surface, fresh: bool) -> None:
        """Put the run's workpiece in (in simulation with `fresh`, a newly marked one even of the
        same surface: a new part)."""
        if surface.id != self.surface_id or (fresh and self.link.info.simulated):
            await await_ticket(self.submit(SimSetWorkpiece(surface_spec(surface))))
            self.surface_id, self.surface_name = surface.id, surface.name

    async def set_workpiece(self, surface_name: str, ink: Any) -> Surface:
        async with self._claim("change the workpiece"):
            self._require_idle()
            row = await run_blocking(_surface_named, self.engine, surface_name)
            await await_ticket(self.submit(SimSetWorkpiece(surface_spec(row), ink)))
            self.surface_id, self.surface_name = row.id, row.name
            return row

    async def _undo_start(self) -> None:
        """A start failed half way: leave the cell idle, spindle off, hands off."""
        cmds: list[Command] = [Stop(), SetSpindle(False)]
        if self.link.info.simulated:
            cmds.append(SimDetachOperator())
        for cmd in cmds:
            try:
                await await_ticket(self.submit(cmd), timeout_s=1.0)
            except (ControllerError, TimeoutError):
                pass

    async def _start(self, surface: Surface, commands: list[Command], run: Run) -> Run:
        """Queue the start commands, store the run and hand it to the recorder from the tick that
        took the start on. Called with the owner held."""
        cursor: int | None = None
        ink_before: SceneView | None = None
        try:
            for cmd in commands:
                ticket = self.submit(cmd)
                await await_ticket(ticket)
                if isinstance(cmd, StartDemonstration | StartAutonomous):
                    cursor = ticket.row
                    # The part as the run starts, the spindle still off: the loop's latest scene
                    # (a reference; the recorder encodes and stores it).
                    ink_before = self._latest_scene()
            await await_ticket(self.submit(SetSpindle(True)))
            run = await run_blocking(_insert_run, self.engine, run)
        except BaseException:
            await asyncio.shield(self._undo_start())
            raise
        assert cursor is not None and run.id is not None
        mode = Mode.DEMONSTRATION if run.kind == RunKind.DEMONSTRATION.value else Mode.AUTONOMOUS
        self.link.note_run(run.id, cursor)
        self.recorder.begin(
            run.id,
            mode,
            cursor,
            virtual_operator=run.virtual_operator is not None,
            ink_before=ink_before,
        )
        self._emit({"type": "run", "run_id": run.id, "kind": run.kind, "status": run.status})
        return run

    async def start_demonstration(
        self,
        surface_name: str,
        operator_label: str,
        virtual_operator: str | None,
        cycles: int,
        seed: int,
    ) -> Run:
        async with self._claim("start a demonstration"):
            self._require_idle()
            surface = await run_blocking(_surface_named, self.engine, surface_name)
            await self._workpiece(surface, fresh=False)
            commands: list[Command] = []
            if virtual_operator is not None:
                commands.append(SimAttachOperator(virtual_operator, cycles, seed))
            elif self.link.info.simulated:
                # A person demonstrates: no virtual operator is left holding the handle from
                # a demonstration before (one that finished its cycles stays attached, done).
                commands.append(SimDetachOperator())
            commands.append(StartDemonstration())
            meta = await asyncio.wrap_future(
                self.link.query(
                    "demonstration_meta", virtual_operator or operator_label, cycles, seed
                )
            )
            snap = self.link.snapshot
            if snap is not None and math.isfinite(snap.ink_removed):
                # The ink left as the run starts; on a nearly clean board, said at once.
                meta["ink_left_start"] = 1.0 - snap.ink_removed
                warning = clean_board_warning(meta["ink_left_start"])
                if warning:
                    meta["warning"] = warning
            run = Run(
                kind=RunKind.DEMONSTRATION.value,
                surface_id=int(surface.id or 0),
                operator_label=operator_label,
                virtual_operator=virtual_operator,
                status=RunStatus.RECORDING.value,
                sample_rate_hz=self.link.config.control_hz,
                meta=meta,
            )
            return await self._start(surface, commands, run)

    async def start_autonomous(
        self, surface: Surface, model_id: int, artifact: Any, cycles: float, fresh: bool = False
    ) -> Run:
        from models.source import LearnedSource, autonomous_plan

        async with self._claim("start an autonomous run"):
            self._require_idle()
            await self._workpiece(surface, fresh)
            origin = self.link.info.workpiece_origin_m
            plan = autonomous_plan(artifact, origin, cycles)
            centre_wp = (np.asarray(plan.circle_center_m) - origin).tolist()
            source = LearnedSource(artifact, surface.name)
            run = Run(
                kind=RunKind.AUTONOMOUS.value,
                surface_id=int(surface.id or 0),
                operator_label=f"model {model_id}",
                status=RunStatus.RECORDING.value,
                sample_rate_hz=self.link.config.control_hz,
                meta={
                    "kind": "autonomous",
                    "surface": surface.name,
                    "model_id": model_id,
                    "features": artifact.features.value,
                    "alpha": artifact.alpha,
                    "cycles": cycles,
                    "control_hz": self.link.config.control_hz,
                    "sample_rate_hz": self.link.config.control_hz,
                    "circle_center_wp_m": centre_wp,
                    "circle_radius_m": plan.radius_m,
                    "circle_direction": plan.direction,
                },
            )
            return await self._start(surface, [StartAutonomous(plan, source)], run)

    async def reset(self, by: str) -> int | None:
        """Reset a fault (none to reset: the cell refuses, a ControllerError) and clear the alarms
        of the trip it ended. How many were cleared; None if the database did not answer in time
        (the recorder clears them once it does). Never waits for the owner. A cell process that
        ended is started anew first."""
        if self.link.lost is not None:
            await self.restart_cell()  # a new cell, idle: nothing latched to reset
        else:
            await await_ticket(self.submit(Reset()))
        done = self.recorder.clear_alarms(by)
        try:  # (shielded: a wait that times out must not cancel the recorder's future)
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(done)), STOP_WAIT_S)
        except TimeoutError:
            return None

    async def stop_run(self, run_id: int) -> RunStatus | None:
        """Stop run `run_id` and wait until its end is written; None when the robot stopped but
        the end was not written within `STOP_WAIT_S` (a busy machine: it follows, announced as a
        run event). Never waits for the owner."""
        done = self.recorder.request_end(run_id, RunStatus.STOPPED)
        if done is None:
            raise Conflict(f"run {run_id} is not running")
        try:
            await await_ticket(self.submit(Stop()))
        except ControllerError:
            pass  # the cell faulted meanwhile: the run ends as faulted, the robot is held
        await await_ticket(self.submit(SetSpindle(False)))
        if self.link.info.simulated:
            await await_ticket(self.submit(SimDetachOperator()))
        self.recorder.wake()
        try:
            return await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(done)), STOP_WAIT_S)
        except TimeoutError:
            return None
