"""The `Cell` protocol: what the control loop needs from a robot cell, simulated or real.

The loop reads, computes, sends, then lets one control period pass (`step`). `send` returns what
was actually applied after the cell's own clamping. A backend with commands of its own (the
simulation's pushes, faults, workpieces) is also `Extensible`: the loop hands it those commands
without knowing their kinds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from controller.commands import Extension
    from controller.modes import Mode


class SensorSample(NamedTuple):
    """One raw 6-axis reading in the sensor's own frame: (fx, fy, fz, tx, ty, tz)."""

    wrench: np.ndarray  # (6,) N, N·m — raw, bias included
    seq: int  # increases by one per new sample; unchanged means stale
    t_s: float  # cell time of the sample


class ContactTruth(NamedTuple):
    """The simulator's own contact force on the workpiece (world frame) and the pair's μ."""

    force_n: np.ndarray  # (3,) force the pad applies to the workpiece
    mu: float
    n_contacts: int


class SceneView(NamedTuple):
    """What a 3D view needs of a simulated cell (arrays are copies or never written again)."""

    t_s: float
    body_names: tuple[str, ...]
    xpos: np.ndarray  # (nbody, 3) world
    xquat: np.ndarray  # (nbody, 4) w, x, y, z
    ink_xy: np.ndarray  # (n, 2) ring cells, workpiece frame
    ink_left: np.ndarray  # (n,) fraction of each cell's ink left
    workpiece_origin: np.ndarray  # (3,)
    ink_cell_m: float  # side of one square ink cell (the grid's resolution)


class SimTruth(NamedTuple):
    """What only a simulator knows, read with the sensors in the same tick. A real cell has none:
    its readings carry `truth=None`."""

    hand_force_n: np.ndarray  # (3,) force the (virtual) hand puts on the handle, world frame
    contact: ContactTruth
    ink_removed: float  # fraction of the workpiece's ink removed so far
    operator_phase: int | None  # the virtual operator's `OperatorPhase`; None without one
    operator_cycles: float  # cycles the virtual operator has polished
    pushing: bool  # a person's push acts on the handle now
    scene: SceneView | None  # for a 3D view, refreshed at about 30 Hz of cell time


class CellReading(NamedTuple):
    """Everything the loop reads from the cell in one tick (arrays are copies)."""

    t_s: float
    tcp_pos_m: np.ndarray  # (3,) tool centre point (pad face centre), world frame
    tcp_vel_m_s: np.ndarray  # (3,) world frame
    sensor_rot: np.ndarray  # (3, 3) world-from-sensor rotation (both sensors share the tool frame)
    handle: SensorSample  # F_h sensor, handle ↔ polisher
    flange: SensorSample  # F_int sensor, polisher ↔ flange
    spindle_on: bool
    truth: SimTruth | None  # the simulator's truth; None on hardware


class CellCommand(NamedTuple):
    """A Cartesian velocity for the tool centre point, world frame, tool kept pointing down."""

    vel_m_s: np.ndarray  # (3,)


@dataclass(frozen=True)
class CellInfo:
    """Static facts about a cell the controller needs."""

    backend: str
    simulated: bool
    workpiece_origin_m: np.ndarray  # (3,) world position of the workpiece frame's origin (top)
    payload_flange_kg: float  # mass beyond the flange sensor (polisher, pad, handle)
    payload_handle_kg: float  # mass beyond the handle sensor
    max_tcp_speed_m_s: float
    handle_rate_hz: float
    flange_rate_hz: float


@runtime_checkable
class Cell(Protocol):
    """A robot cell. Only the control loop calls these methods."""

    @property
    def info(self) -> CellInfo: ...

    def connect(self, control_period_s: float) -> None: ...

    def read(self) -> CellReading: ...

    def send(self, command: CellCommand) -> CellCommand: ...

    def step(self) -> None:
        """Let one control period pass: a simulator integrates it, hardware returns at once."""

    def set_spindle(self, on: bool) -> bool: ...

    def stop_motion(self) -> None:
        """Bring the tool to rest now (a protective stop)."""

    def close(self) -> None: ...


@runtime_checkable
class Extensible(Protocol):
    """A cell with commands of its own beyond `Cell` (kinds of `controller.commands.Extension`).
    Only the control loop calls these, between ticks."""

    def apply_extension(self, command: Extension, mode: Mode) -> Any:
        """Carry out one of the backend's own commands, the controller being in `mode`; returns
        the command's result. A `ControllerError` (a `CellError`) refuses it: a kind this backend
        does not know, or one that does not fit now."""

    @property
    def extension_busy(self) -> bool:
        """Something these commands started still needs ticks (a push acting, a fault injected
        or still to come), so a loop paced headless keeps ticking."""

    def reset_blockers(self) -> list[str]:
        """What would trip the cell again at once after a reset (e.g. an injected fault)."""
