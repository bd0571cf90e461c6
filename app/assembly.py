"""The one place where the cell is put together: the cell that the `backend` setting names, the
controller's config for it, and the control loop that drives it.

The server (app/services/cell.py), the CLI's headless commands (`polishcell demo`, `usecases`,
`bench`), the use-cases (app/usecases/) and the tests all take their cell from here, as
ros2_control's controller manager builds its hardware from one description. A backend is one
builder in `BACKENDS`: `sim`, the MuJoCo cell (sim/). `hardware` (a UR over RTDE, ATI Net F/T
sensors) is a setting already but has no builder yet: choosing it is a `BackendUnavailable` that
says so, before anything is built. A backend's own commands are kinds of
`controller.commands.Extension` defined with it (sim/commands.py), so that adding a backend
touches neither the loop nor the commands every cell knows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from app.settings import BackendSetting, Settings
from controller.admittance import defaults_for_rate
from controller.config import ControllerConfig
from controller.loop import ControlLoop
from models.geometry import WorkpieceCircle
from sim.ink import InkSpec
from sim.surfaces import SurfaceSpec, preset

if TYPE_CHECKING:
    from sim.cell import MujocoCell, SimConfig
    from sim.operators import HabitLog

TARE_TIMEOUT_S = 2.0  # cell time a simulated cell gets to tare before it is handed out


class BackendUnavailable(RuntimeError):
    """The settings name a backend that this build has no cell for."""


@dataclass(frozen=True)
class CellPlan:
    """What a backend builds its cell from: the workpiece, the seed of everything random in a
    simulation, and the simulation's own settings (None: its defaults)."""

    surface: SurfaceSpec
    seed: int = 0
    ink: InkSpec | None = None
    sim: SimConfig | None = None


@dataclass
class SimSession:
    """An assembled simulated cell: the MuJoCo cell, its settings, and the loop that drives it."""

    cell: MujocoCell
    loop: ControlLoop
    config: SimConfig
    habits: HabitLog | None = None  # the last demonstration's operator: its habits, as pressed
    backend: BackendSetting = BackendSetting.SIM

    @property
    def circle_center_wp(self) -> tuple[float, float, float]:
        c = self.config.ink.center_m
        return (c[0], c[1], 0.0)

    def to_world(self, p_wp: np.ndarray) -> np.ndarray:
        return np.asarray(p_wp, dtype=float) + self.cell.info.workpiece_origin_m

    def demonstration_meta(self, operator: str, cycles: int, seed: int) -> dict[str, Any]:
        """A demonstration's metadata, as run files and the database both store it for training."""
        loop = self.loop
        surface, ink = self.cell.surface, self.cell.ink.spec  # the workpiece now in the cell
        return {
            "kind": "demonstration",
            "surface": surface.name,
            "surface_spec": surface.model_dump(),
            "operator": operator,
            "cycles": cycles,
            "seed": seed,
            "control_hz": loop.config.control_hz,
            "sample_rate_hz": loop.config.control_hz,
            # The virtual operators go round the ink circle counter-clockwise.
            **WorkpieceCircle((ink.center_m[0], ink.center_m[1], 0.0), ink.radius_m, 1).to_meta(),
            "workpiece_origin_world_m": self.cell.info.workpiece_origin_m.tolist(),
            "admittance": loop.config.admittance.model_dump(),
            "payload_flange_kg": self.cell.info.payload_flange_kg,
        }


def controller_config(
    control_hz: float = 500.0, controller: ControllerConfig | None = None
) -> ControllerConfig:
    """The controller's config at this control rate: the admittance tuned for the rate, unless a
    config is given."""
    if controller is None:
        controller = ControllerConfig(admittance=defaults_for_rate(control_hz))
    return controller.model_copy(update={"control_hz": control_hz})


def _sim(plan: CellPlan, config: ControllerConfig) -> SimSession:
    from sim.cell import MujocoCell, SimConfig  # MuJoCo is loaded only for this backend

    base = plan.sim or SimConfig()
    ink = {"ink": plan.ink} if plan.ink else {}
    cfg = base.model_copy(update={"surface": plan.surface, "seed": plan.seed, **ink})
    cell = MujocoCell(cfg)
    loop = ControlLoop(cell, config)
    # Tared headless, as fast as the CPU allows, so that the cell is handed out ready.
    loop.run_until(lambda s: not loop.controller.tare_pending, timeout_s=TARE_TIMEOUT_S)
    return SimSession(cell, loop, cfg)


# One builder per backend that exists: the only place that knows which cells there are.
BACKENDS: dict[BackendSetting, Callable[[CellPlan, ControllerConfig], SimSession]] = {
    BackendSetting.SIM: _sim,
}
# Backends that a setting may name but that have no builder yet, and what to say instead.
NOT_BUILT = {
    BackendSetting.HARDWARE: (
        "the hardware backend (a UR over RTDE, ATI Net F/T sensors) is not built yet; "
        "choose backend sim (POLISHCELL_BACKEND=sim)"
    ),
}


def check_backend(backend: BackendSetting | str) -> BackendSetting:
    """The backend a setting names, if it can be built; else `BackendUnavailable` with the reason
    (so that a server refuses to start with it, not with a traceback)."""
    try:
        b = BackendSetting(backend)
    except ValueError:
        names = ", ".join(v.value for v in BackendSetting)
        raise BackendUnavailable(f"unknown backend {backend!r}; expected one of {names}") from None
    if b not in BACKENDS:
        raise BackendUnavailable(NOT_BUILT.get(b, f"the {b.value} backend is not built"))
    return b


def assemble(
    surface: str | SurfaceSpec = "whiteboard",
    seed: int = 0,
    control_hz: float = 500.0,
    ink: InkSpec | None = None,
    controller: ControllerConfig | None = None,
    sim: SimConfig | None = None,
    *,
    backend: BackendSetting | str = BackendSetting.SIM,
) -> SimSession:
    """Build the cell `backend` names for this workpiece, the controller's config at
    `control_hz` (the admittance tuned for the rate unless `controller` is given) and the loop
    that drives it, tared. A surface is a preset's name or a spec; `ink` and `sim` change the
    simulation's defaults."""
    b = check_backend(backend)
    spec = preset(surface) if isinstance(surface, str) else surface
    plan = CellPlan(surface=spec, seed=seed, ink=ink, sim=sim)
    return BACKENDS[b](plan, controller_config(control_hz, controller))


def from_settings(settings: Settings, surface: SurfaceSpec) -> SimSession:
    """The server's cell: the backend, seed and control rate its settings name, with the
    workpiece it starts with."""
    return assemble(
        surface, seed=settings.seed, control_hz=settings.control_hz, backend=settings.backend
    )
