"""Commands for the control loop (plain data, queued, taken between ticks) and the ticket that
carries each one's result back.

These are what any cell understands. A backend's own commands (the simulation's) are kinds of
`Extension`, defined with the backend, so that a new backend adds no command, and no branch, here
or in the loop."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, ClassVar

from controller.admittance import AdmittanceParams
from controller.config import AutonomousPlan
from controller.reference import ForceReferenceSource
from controller.safety import SafetyLimits


@dataclass(frozen=True)
class StartDemonstration:
    pass


@dataclass(frozen=True)
class StartAutonomous:
    plan: AutonomousPlan
    source: ForceReferenceSource


@dataclass(frozen=True)
class Stop:
    pass


@dataclass(frozen=True)
class ProtectiveStop:
    by: str = ""  # who pressed it, for the trip's detail (the event log and the alarm)


@dataclass(frozen=True)
class Reset:
    pass


@dataclass(frozen=True)
class Tare:
    pass


@dataclass(frozen=True)
class SetAdmittance:
    params: AdmittanceParams


@dataclass(frozen=True)
class SetSafetyLimits:
    limits: SafetyLimits


@dataclass(frozen=True)
class SetSpindle:
    on: bool


@dataclass(frozen=True)
class Retract:
    """Idle only: lift the tool straight up off the part, slowly, `RETRACT_M` above where it
    starts (or until the workspace's top stops it). A reset comes first after a trip."""


@dataclass(frozen=True)
class Jog:
    """Idle only: move at reduced speed along `direction` (a unit axis vector in the world frame)
    while the hold lasts: each Jog, or JogHold, holds it `JOG_HOLD_S` longer; when the holds
    lapse the tool stops. Never presses: toward the part it stops at contact."""

    direction: tuple[float, float, float]


@dataclass(frozen=True)
class JogHold:
    """Keep the jog under way moving (a hold-to-run button still held); refused if none is."""


@dataclass(frozen=True)
class JogStop:
    """End a jog or a retract at once (the button let go)."""


class Extension:
    """A command of one backend's own, beyond what every cell understands (the simulation's
    pushes, faults and workpieces: sim/commands.py). Each kind is a subclass. The loop takes it
    between ticks like any other and hands it, unchanged, to the cell (`Extensible`), which
    carries it out or refuses it; a cell with no commands of its own refuses every one.

    `changes_faults`: the command switches the cell's injected faults (its answer then carries
    them as the tick that took it left them)."""

    changes_faults: ClassVar[bool] = False


Command = (
    StartDemonstration
    | StartAutonomous
    | Stop
    | ProtectiveStop
    | Reset
    | Tare
    | SetAdmittance
    | SetSafetyLimits
    | SetSpindle
    | Retract
    | Jog
    | JogHold
    | JogStop
    | Extension
)


class Ticket:
    """The result of a queued command, available once the loop has taken it."""

    def __init__(self, command: Command) -> None:
        self.command = command
        self._done = threading.Event()
        self._result: Any = None
        self._error: BaseException | None = None
        self.row: int | None = None  # the tick buffer row of the tick that took the command
        self.extra: Any = None  # what a cell in another process says beside the result

    def _finish(self, result: Any = None, error: BaseException | None = None) -> None:
        self._result, self._error = result, error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout_s: float | None = 5.0) -> Any:
        if not self._done.wait(timeout_s):
            raise TimeoutError(
                f"the control loop did not take {type(self.command).__name__} in time"
            )
        if self._error is not None:
            raise self._error
        return self._result
