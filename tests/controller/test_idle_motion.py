"""An operator's own motion while idle, after a stop: the retract that lifts the pad off the part,
and the hold-to-run jog at reduced speed. Both only once a reset has cleared the stop, both
through the safety layer. Reaction times are counted in ticks."""

from __future__ import annotations

import numpy as np
import pytest

from app.usecases.headless import Recorder
from controller.commands import Jog, JogHold, JogStop, ProtectiveStop, Reset, Retract
from controller.core import JOG_HOLD_S, JOG_SPEED_M_S, RETRACT_M, RETRACT_SPEED_M_S
from controller.errors import ConfigError, ModeError
from controller.modes import Mode, Phase
from tests.helpers import col, press_down, session


def _refused(s, command, match: str) -> None:
    t = s.loop.submit(command)
    s.loop.tick()
    with pytest.raises(ModeError, match=match):
        t.wait(0)


def _stopped_pressed_and_reset():
    """A demonstration pressed onto the part, stopped by the STOP, then reset: the pad rests
    on the part, idle (the person has let go)."""
    s = session()
    press_down(s, press_n=15.0, hold_s=3.0)
    s.loop.submit(ProtectiveStop(by="test"))
    s.loop.run_for(3.0)  # the person's push is over
    assert s.loop.snapshot.mode is Mode.FAULT and s.loop.snapshot.in_contact
    _refused(s, Retract(), "reset it first")
    _refused(s, Jog((0.0, 0.0, 1.0)), "reset it first")
    s.loop.submit(Reset())
    s.loop.run_for(0.2)
    snap = s.loop.snapshot
    assert snap.mode is Mode.IDLE and snap.in_contact  # still pressed on the part
    return s


def test_a_retract_lifts_the_pad_off_the_part_slowly_and_only_after_the_reset() -> None:
    s = _stopped_pressed_and_reset()
    z0 = float(s.loop.snapshot.pos_m[2])
    n_events = len(s.loop.events)
    rec = Recorder(s.loop)
    s.loop.submit(Retract())
    s.loop.run_until(lambda snap: snap.phase is Phase.LIFT, timeout_s=1.0)
    s.loop.run_until(lambda snap: snap.phase is Phase.NONE, timeout_s=10.0)
    rows = rec.rows()
    snap = s.loop.snapshot
    assert snap.mode is Mode.IDLE and not snap.in_contact
    assert float(snap.pos_m[2]) >= z0 + RETRACT_M - 1e-3
    assert float(np.max(col(rows, "vcmd_z"))) == pytest.approx(RETRACT_SPEED_M_S)
    assert float(np.max(np.abs(col(rows, "vcmd_x")))) == 0.0
    assert len(s.loop.events) == n_events  # no trip on the way
    # The pad left the part: F_env,n back near zero.
    assert abs(float(col(rows, "fenv_z")[-1])) < 1.0


def test_a_jog_moves_at_reduced_speed_while_held_and_stops_when_the_holds_lapse() -> None:
    s = _stopped_pressed_and_reset()
    s.loop.submit(Retract())
    s.loop.run_until(lambda snap: snap.phase is Phase.NONE and not snap.in_contact, 10.0)
    period = s.loop.controller.period_s
    rec = Recorder(s.loop)
    s.loop.submit(Jog((1.0, 0.0, 0.0)))
    held = 0
    for _ in range(10):  # held for ten hold periods: a hold every 0.1 s
        s.loop.run_for(0.1)
        s.loop.submit(JogHold())
        held += 1
    s.loop.run_for(1.0)  # let go: the holds lapse
    rows = rec.rows()
    vx = col(rows, "vcmd_x")
    moving = np.flatnonzero(vx > 0)
    assert float(vx.max()) == pytest.approx(JOG_SPEED_M_S)
    assert float(np.max(np.abs(col(rows, "vcmd_y")))) == 0.0
    # It moved from the tick that took the jog until the last hold's JOG_HOLD_S ran out: ticks.
    last_hold_tick = int(round((held * 0.1) / period))
    stop_tick = int(moving[-1])
    assert 0 <= stop_tick - last_hold_tick <= int(round(JOG_HOLD_S / period)) + 2, (
        stop_tick,
        last_hold_tick,
    )
    assert s.loop.snapshot.phase is Phase.NONE and float(vx[-1]) == 0.0
    _refused(s, JogHold(), "no jog under way")


def test_a_jog_toward_the_part_stops_at_contact_and_a_jog_stop_ends_it_at_once() -> None:
    s = _stopped_pressed_and_reset()
    s.loop.submit(Retract())
    s.loop.run_until(lambda snap: snap.phase is Phase.NONE and not snap.in_contact, 10.0)
    s.loop.submit(Jog((0.0, 0.0, -1.0)))

    def holding(snap) -> bool:
        s.loop.submit(JogHold()) if snap.phase is Phase.JOG else None
        return snap.in_contact or snap.phase is not Phase.JOG

    s.loop.run_until(holding, timeout_s=20.0)
    s.loop.run_for(0.1)
    snap = s.loop.snapshot
    assert snap.phase is Phase.NONE and snap.mode is Mode.IDLE  # it never pressed on
    assert float(snap.vel_m_s[2]) > -1e-3
    s.loop.submit(Jog((0.0, 1.0, 0.0)))
    s.loop.run_for(0.05)
    assert s.loop.snapshot.phase is Phase.JOG
    s.loop.submit(JogStop())
    s.loop.tick()
    assert s.loop.snapshot.phase is Phase.NONE


def test_a_jog_takes_one_axis_and_no_run_moves_by_hand() -> None:
    s = session()
    s.loop.run_for(0.05)
    for bad in ((1.0, 1.0, 0.0), (0.5, 0.0, 0.0), (0.0, 0.0, 0.0)):
        t = s.loop.submit(Jog(bad))
        s.loop.tick()
        with pytest.raises(ConfigError, match="one axis"):
            t.wait(0)
    press_down(s, hold_s=3.0)
    _refused(s, Retract(), "stop the run first")
    _refused(s, Jog((0.0, 0.0, 1.0)), "stop the run first")
