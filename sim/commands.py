"""The simulated cell's own commands: a virtual operator, a person's push, a new workpiece, and
fault injection.

Each is a kind of `controller.commands.Extension`: the control loop takes it between ticks like any
other command and hands it to `MujocoCell.apply_extension` unchanged, without knowing its kind.
A cell that is not this simulation refuses every one of them (a `CellError`, which the server
answers with 409).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from controller.commands import Extension
from sim.faults import ActiveFault, Fault
from sim.ink import InkSpec
from sim.surfaces import SurfaceSpec


@dataclass(frozen=True)
class SimAttachOperator(Extension):
    """A virtual operator grips the handle (`sim.operators.OPERATORS` names the kinds)."""

    kind: str
    cycles: int
    seed: int


@dataclass(frozen=True)
class SimDetachOperator(Extension):
    """The virtual operator lets go of the handle."""


@dataclass(frozen=True)
class SimPush(Extension):
    """A person pushes the handle: a world-frame force for a while, optionally only while the pad
    is within a sector of the ink circle (degrees, counter-clockwise from +x)."""

    force_n: tuple[float, float, float]
    duration_s: float
    sector_deg: tuple[float, float] | None = None


@dataclass(frozen=True)
class SimSetWorkpiece(Extension):
    """A new workpiece, freshly marked (refused during a run)."""

    surface: SurfaceSpec
    ink: InkSpec | None = None


@dataclass(frozen=True)
class SimSensorFault(Extension):
    """A sensor fault by name (the older, shorter form of `SimInjectFault`)."""

    changes_faults = True

    which: str  # "handle" | "flange"
    fault: str  # "none" | "freeze" | "nan"


@dataclass(frozen=True)
class SimInjectFault(Extension):
    """Switch a fault on in the simulated cell (sim/faults.py), now or after its `after_s`."""

    changes_faults = True

    fault: Fault


@dataclass(frozen=True)
class SimClearFaults(Extension):
    """Switch every fault injected into the simulated cell off, a control error still to come
    too."""

    changes_faults = True


@dataclass(frozen=True)
class SimTickError(Extension):
    """A control error: the tick that reads the cell next (or the first one `after_s` of cell
    time from now) raises, and the tick's guard latches a fault."""

    changes_faults = True

    detail: str = "injected control error"
    after_s: float = 0.0


class InjectedTickError(RuntimeError):
    """The control tick raised because a fault injection asked it to (`SimTickError`)."""


@runtime_checkable
class SimFaults(Protocol):
    """What the simulated cell tells of its injected faults (read from any thread: the cell
    replaces what it hands out whole, never changes it in place)."""

    @property
    def active_faults(self) -> tuple[ActiveFault, ...]: ...

    @property
    def injected_tick_error(self) -> tuple[str, float] | None:
        """A control error still to come: (what it says, the cell time from which a tick
        raises)."""

    def faults_blocking_reset(self) -> list[str]: ...
