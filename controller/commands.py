"""Commands for the control loop (plain data, queued, taken between ticks) and the ticket that
carries each one's result back."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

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
class EStop:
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
class SimAttachOperator:
    kind: str
    cycles: int
    seed: int


@dataclass(frozen=True)
class SimDetachOperator:
    """The virtual operator lets go of the handle."""


@dataclass(frozen=True)
class SimPush:
    force_n: tuple[float, float, float]
    duration_s: float
    sector_deg: tuple[float, float] | None = None


@dataclass(frozen=True)
class SimSetWorkpiece:
    surface: Any  # sim.surfaces.SurfaceSpec (the loop does not import sim)
    ink: Any = None  # sim.ink.InkSpec | None


@dataclass(frozen=True)
class SimSensorFault:
    which: str  # "handle" | "flange"
    fault: str  # "none" | "freeze" | "nan"


@dataclass(frozen=True)
class SimInjectFault:
    """Switch a fault on in the simulated cell."""

    fault: Any  # sim.faults.Fault (the loop does not import sim)


@dataclass(frozen=True)
class SimClearFaults:
    """Switch every fault injected into the simulated cell off."""


@dataclass(frozen=True)
class SimTickError:
    """Fault injection in the loop itself: the next control tick raises (or the first one
    `after_s` of cell time from now)."""

    detail: str = "injected control error"
    after_s: float = 0.0


Command = (
    StartDemonstration
    | StartAutonomous
    | Stop
    | EStop
    | Reset
    | Tare
    | SetAdmittance
    | SetSafetyLimits
    | SetSpindle
    | SimAttachOperator
    | SimDetachOperator
    | SimPush
    | SimSetWorkpiece
    | SimSensorFault
    | SimInjectFault
    | SimClearFaults
    | SimTickError
)


@runtime_checkable
class SimControls(Protocol):
    """What a simulated cell offers beyond `Cell`."""

    def attach_operator(self, kind: str, cycles: int, seed: int) -> Any: ...

    def detach_operator(self) -> None: ...

    def push(
        self, force_n: np.ndarray, duration_s: float, sector_deg: tuple[float, float] | None = None
    ) -> Any: ...

    def set_workpiece(self, surface: Any, ink: Any = None) -> None: ...

    def sensor_fault(self, which: str, fault: str) -> None: ...


@runtime_checkable
class SimFaults(Protocol):
    """A simulated cell's fault injection (sim/faults.py)."""

    def inject_fault(self, spec: Any) -> Any: ...

    def clear_faults(self) -> tuple[Any, ...]: ...

    @property
    def active_faults(self) -> tuple[Any, ...]: ...

    def faults_blocking_reset(self) -> list[str]: ...


class Ticket:
    """The result of a queued command, available once the loop has taken it."""

    def __init__(self, command: Command) -> None:
        self.command = command
        self._done = threading.Event()
        self._result: Any = None
        self._error: BaseException | None = None
        self.row: int | None = None  # the tick buffer row of the tick that took the command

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
