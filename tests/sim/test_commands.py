"""The simulation's own commands: kinds of the loop's one extension command, carried out by the
MuJoCo cell (`MujocoCell.apply_extension`), which refuses what it does not know and what does not
fit the controller's mode."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from controller.cell import Extensible
from controller.commands import Extension, StartDemonstration
from controller.errors import CellError, ModeError
from controller.modes import Mode
from sim.commands import (
    SimAttachOperator,
    SimClearFaults,
    SimDetachOperator,
    SimInjectFault,
    SimPush,
    SimSensorFault,
    SimSetWorkpiece,
    SimTickError,
)
from sim.faults import NanValues
from sim.operators import VirtualOperator
from sim.surfaces import preset
from tests.helpers import session


@dataclass(frozen=True)
class RobotWave(Extension):
    """A command some other backend might have."""


def test_every_simulation_command_is_an_extension_the_cell_carries_out() -> None:
    s = session()
    cell, loop = s.cell, s.loop
    assert isinstance(cell, Extensible)
    for kind in (
        SimAttachOperator,
        SimDetachOperator,
        SimPush,
        SimSetWorkpiece,
        SimSensorFault,
        SimInjectFault,
        SimClearFaults,
        SimTickError,
    ):
        assert issubclass(kind, Extension), kind
    attach = loop.submit(SimAttachOperator("expert", 1, 3))
    push = loop.submit(SimPush((0.0, 0.0, -2.0), 0.1))
    fault = loop.submit(SimInjectFault(NanValues(fault="nan", sensor="handle", after_s=5.0)))
    error = loop.submit(SimTickError(after_s=5.0))
    loop.tick()
    assert isinstance(attach.wait(0), VirtualOperator) and cell.operator is attach.wait(0)
    assert push.wait(0).force_n.tolist() == [0.0, 0.0, -2.0]
    assert fault.wait(0).spec.sensor == "handle" and len(cell.active_faults) == 1
    assert error.wait(0) is None and cell.injected_tick_error is not None
    assert cell.extension_busy and loop.busy()
    clear = loop.submit(SimClearFaults())
    detach = loop.submit(SimDetachOperator())
    loop.tick()
    assert len(clear.wait(0)) == 1 and cell.active_faults == ()
    assert cell.injected_tick_error is None, "a control error still to come is cleared too"
    assert detach.wait(0) is None and cell.operator is None
    loop.run_for(0.2)  # the push runs out
    assert not cell.extension_busy and not loop.busy()


def test_an_extension_the_simulation_does_not_know_is_refused() -> None:
    s = session()
    t = s.loop.submit(RobotWave())
    s.loop.tick()
    with pytest.raises(CellError, match="RobotWave is not a command the simulated cell knows"):
        t.wait(0)
    assert s.loop.snapshot.mode is Mode.IDLE


def test_a_new_workpiece_is_refused_during_a_run() -> None:
    s = session()
    s.loop.submit(StartDemonstration())
    t = s.loop.submit(SimSetWorkpiece(preset("chipboard")))
    s.loop.tick()
    with pytest.raises(ModeError, match="cannot change the workpiece during a run"):
        t.wait(0)
    assert s.cell.surface.name == "whiteboard"
