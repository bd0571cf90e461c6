"""Shared helpers for tests that drive the simulated cell headless."""

from __future__ import annotations

import numpy as np

from app.assembly import SimSession, assemble
from app.usecases.headless import Recorder
from controller.commands import StartDemonstration
from controller.config import ControllerConfig
from controller.record import COL
from sim.commands import SimPush
from sim.surfaces import SurfaceSpec

UNIFORM = SurfaceSpec(
    name="uniform",
    friction_mean=0.5,
    friction_std=0.0,
    contact_stiffness_n_per_m=2e4,
    ink_removal_per_pa=1e-10,
)


def session(
    surface: str | SurfaceSpec = "whiteboard",
    control_hz: float = 500.0,
    controller: ControllerConfig | None = None,
    seed: int = 0,
) -> SimSession:
    return assemble(surface, seed=seed, control_hz=control_hz, controller=controller)


def push(s: SimSession, force: tuple[float, float, float], duration_s: float) -> None:
    s.loop.submit(SimPush(force, duration_s))
    s.loop.tick()


def press_down(s: SimSession, press_n: float = 10.0, hold_s: float = 60.0) -> Recorder:
    """Demonstration, a person pressing the handle down; returns once settled in contact."""
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    push(s, (0.0, 0.0, -press_n), hold_s)
    s.loop.run_until(lambda snap: snap.in_contact, timeout_s=5.0)
    s.loop.run_for(0.5)
    return rec


def col(rows: np.ndarray, name: str) -> np.ndarray:
    return rows[:, COL[name]]


def window(rows: np.ndarray, t0: float, t1: float) -> np.ndarray:
    t = col(rows, "t_s")
    return rows[(t >= t0) & (t < t1)]
