"""Cells for tests: each implements the `controller.cell.Cell` protocol around the simulated cell
and changes only what its test is about."""

from __future__ import annotations

import dataclasses
from typing import Any

from controller.cell import CellCommand, CellInfo, CellReading
from controller.commands import Extension
from controller.modes import Mode
from sim.cell import MujocoCell


class WrappedCell:
    """A `Cell` that passes every call on to a simulated one."""

    def __init__(self, inner: MujocoCell) -> None:
        self.inner = inner

    @property
    def info(self) -> CellInfo:
        return self.inner.info

    def connect(self, control_period_s: float) -> None:
        self.inner.connect(control_period_s)

    def read(self) -> CellReading:
        return self.inner.read()

    def send(self, command: CellCommand) -> CellCommand:
        return self.inner.send(command)

    def step(self) -> None:
        self.inner.step()

    def set_spindle(self, on: bool) -> bool:
        return self.inner.set_spindle(on)

    def stop_motion(self) -> None:
        self.inner.stop_motion()

    def close(self) -> None:
        self.inner.close()


class HardwareLikeCell(WrappedCell):
    """The simulated cell presented as a real one: `simulated=False`, no simulator truth in its
    readings, and none of the simulation's own commands (it is not `Extensible`: every
    `Extension` it is handed is refused)."""

    def __init__(self, inner: MujocoCell) -> None:
        super().__init__(inner)
        self._info = dataclasses.replace(inner.info, backend="hardware-like", simulated=False)

    @property
    def info(self) -> CellInfo:
        return self._info

    def read(self) -> CellReading:
        return self.inner.read()._replace(truth=None)


class FlakyCell(WrappedCell):
    """A cell whose methods raise on demand (a driver's bug, a broken socket): what the loop does
    then is what its tests are about."""

    def __init__(self, inner: MujocoCell) -> None:
        super().__init__(inner)
        self.fail_send: Exception | None = None
        self.fail_read: Exception | None = None
        self.stop_motion_calls = 0
        self.spindle_off_calls = 0

    def read(self) -> CellReading:
        if self.fail_read is not None:
            raise self.fail_read
        return self.inner.read()

    def send(self, command: CellCommand) -> CellCommand:
        if self.fail_send is not None:
            raise self.fail_send
        return self.inner.send(command)

    def set_spindle(self, on: bool) -> bool:
        if not on:
            self.spindle_off_calls += 1
        return self.inner.set_spindle(on)

    def stop_motion(self) -> None:
        self.stop_motion_calls += 1
        self.inner.stop_motion()


@dataclasses.dataclass(frozen=True)
class FailReads(Extension):
    """Make a `SwitchableFlakyCell`'s reads raise `OSError(error)` from now on (None: stop)."""

    error: str | None


class SwitchableFlakyCell(FlakyCell):
    """A `FlakyCell` whose reads are broken and mended by a command (`FailReads`), so that a test
    can do it to a cell running in a process of its own; the simulation's own commands pass on."""

    def apply_extension(self, command: Extension, mode: Mode) -> Any:
        if isinstance(command, FailReads):
            self.fail_read = None if command.error is None else OSError(command.error)
            return None
        return self.inner.apply_extension(command, mode)

    @property
    def extension_busy(self) -> bool:
        return self.inner.extension_busy

    def reset_blockers(self) -> list[str]:
        return self.inner.reset_blockers()
