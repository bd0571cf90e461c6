"""A backend's own commands reach the cell through the loop's one extension command: the loop hands
each `Extension` to the cell unchanged, knows none of their kinds, and imports no simulation. The
cell here is a plain-numpy fake, no MuJoCo."""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.cell import (
    Cell,
    CellCommand,
    CellInfo,
    CellReading,
    Extensible,
    SensorSample,
)
from controller.commands import Extension, ProtectiveStop, Reset, StartDemonstration
from controller.errors import CellError, ModeError
from controller.loop import ControlLoop
from controller.modes import Mode

CONTROLLER = Path(__file__).resolve().parents[2] / "controller"


@dataclass(frozen=True)
class Wave(Extension):
    """A command of a backend the loop has never heard of."""

    hand: str


@dataclass(frozen=True)
class Unknown(Extension):
    """A command that backend does not know either."""


class StillCell:
    """A cell at rest 5 cm above its workpiece (within the default workspace), its sensors
    sending noise about a constant."""

    def __init__(self) -> None:
        self._info = CellInfo(
            backend="fake",
            simulated=False,
            workpiece_origin_m=np.array([0.45, 0.1, 0.0]),
            payload_flange_kg=1.0,
            payload_handle_kg=0.2,
            max_tcp_speed_m_s=0.25,
            handle_rate_hz=500.0,
            flange_rate_hz=500.0,
        )
        self._rng = np.random.default_rng(0)
        self._t = 0.0
        self._seq = 0
        self._period = 0.002
        self._spindle = False

    @property
    def info(self) -> CellInfo:
        return self._info

    def connect(self, control_period_s: float) -> None:
        self._period = control_period_s

    def read(self) -> CellReading:
        def sample(fz: float) -> SensorSample:
            w = np.array([0.0, 0.0, fz, 0.0, 0.0, 0.0]) + self._rng.normal(0.0, 0.01, 6)
            return SensorSample(w, self._seq, self._t)

        return CellReading(
            self._t,
            np.array([0.45, 0.1, 0.05]),
            np.zeros(3),
            np.eye(3),
            sample(-1.96),
            sample(-9.81),
            self._spindle,
            None,
        )

    def send(self, command: CellCommand) -> CellCommand:
        return command

    def step(self) -> None:
        self._t += self._period
        self._seq += 1

    def set_spindle(self, on: bool) -> bool:
        self._spindle = on
        return on

    def stop_motion(self) -> None:
        pass

    def close(self) -> None:
        pass


class WavingCell(StillCell):
    """A cell with commands of its own: it keeps what the loop hands it and knows only `Wave`."""

    def __init__(self) -> None:
        super().__init__()
        self.received: list[tuple[Extension, Mode]] = []
        self.busy = False
        self.blockers: list[str] = []

    def apply_extension(self, command: Extension, mode: Mode) -> Any:
        self.received.append((command, mode))
        if not isinstance(command, Wave):
            raise CellError(f"{type(command).__name__} is not a command the fake cell knows")
        return f"waved {command.hand}"

    @property
    def extension_busy(self) -> bool:
        return self.busy

    def reset_blockers(self) -> list[str]:
        return list(self.blockers)


def _loop(cell: Cell) -> ControlLoop:
    loop = ControlLoop(cell)
    loop.run_until(lambda s: not loop.controller.tare_pending, timeout_s=2.0)
    return loop


def test_the_loop_hands_an_extension_to_the_cell_unchanged_with_the_mode() -> None:
    cell = WavingCell()
    assert isinstance(cell, Cell) and isinstance(cell, Extensible)
    loop = _loop(cell)
    wave = Wave("left")
    t = loop.submit(wave)
    loop.tick()
    assert t.wait(0) == "waved left"
    assert cell.received == [(wave, Mode.IDLE)] and cell.received[0][0] is wave
    loop.submit(StartDemonstration())
    again = Wave("right")
    t = loop.submit(again)
    loop.tick()
    assert t.wait(0) == "waved right"
    assert cell.received[-1] == (again, Mode.DEMONSTRATION) and cell.received[-1][0] is again


def test_an_extension_the_backend_does_not_know_is_refused_and_latches_nothing() -> None:
    cell = WavingCell()
    loop = _loop(cell)
    t = loop.submit(Unknown())
    loop.tick()
    with pytest.raises(CellError, match="Unknown is not a command the fake cell knows"):
        t.wait(0)
    assert loop.snapshot is not None and loop.snapshot.mode is Mode.IDLE
    assert loop.health.failed_ticks == 0


def test_a_cell_without_commands_of_its_own_refuses_every_extension() -> None:
    cell = StillCell()
    assert isinstance(cell, Cell) and not isinstance(cell, Extensible)
    loop = _loop(cell)
    t = loop.submit(Wave("left"))
    loop.tick()
    with pytest.raises(CellError, match="Wave is not a command the fake cell knows"):
        t.wait(0)
    assert loop.snapshot is not None and loop.snapshot.mode is Mode.IDLE
    assert not loop.busy()


def test_what_the_backend_started_keeps_the_loop_busy_and_can_block_a_reset() -> None:
    cell = WavingCell()
    loop = _loop(cell)
    assert not loop.busy()
    cell.busy = True
    assert loop.busy(), "a headless loop ticks while the backend's command still acts"
    cell.busy = False
    loop.submit(ProtectiveStop())
    loop.tick()
    cell.blockers = ["a stuck sensor"]
    t = loop.submit(Reset())
    loop.tick()
    with pytest.raises(ModeError, match="still injected, a stuck sensor"):
        t.wait(0)
    cell.blockers = []
    t = loop.submit(Reset())
    loop.tick()
    assert t.wait(0) is Mode.IDLE


def test_the_control_core_imports_no_simulation() -> None:
    code = (
        "import sys, pkgutil, importlib, controller\n"
        "for m in pkgutil.iter_modules(controller.__path__):\n"
        "    importlib.import_module('controller.' + m.name)\n"
        "bad = sorted(n for n in sys.modules if n.split('.')[0] in ('sim', 'mujoco'))\n"
        "assert not bad, bad"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr


def test_no_controller_module_names_a_simulation_command() -> None:
    for path in sorted(CONTROLLER.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                mod = node.module if isinstance(node, ast.ImportFrom) else None
                names = [mod or ""] + [a.name for a in node.names]
                assert not any(n == "sim" or n.startswith("sim.") for n in names), path
            name = node.id if isinstance(node, ast.Name) else getattr(node, "name", None)
            if isinstance(name, str):
                # SimTruth is the reading's truth (None on hardware), not a command.
                assert not (name.startswith("Sim") and name != "SimTruth"), (path, name)
