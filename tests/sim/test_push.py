"""A person's push on the handle: a force for a time (cell time), optionally over a sector."""

import numpy as np

from app.usecases.headless import Recorder
from controller.commands import StartDemonstration
from sim.commands import SimPush
from tests.helpers import col, session


def test_push_adds_its_force_for_its_duration_in_cell_time() -> None:
    s = session()
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    s.loop.run_for(0.1)
    t0 = s.loop.snapshot.t_s
    s.loop.submit(SimPush((3.0, 0.0, 4.0), 0.25))
    s.loop.run_for(0.5)
    rows = rec.rows()
    t = col(rows, "t_s")
    on = (t > t0 + 0.01) & (t < t0 + 0.24)
    off = t > t0 + 0.27
    np.testing.assert_allclose(col(rows, "hand_x")[on], 3.0)
    np.testing.assert_allclose(col(rows, "hand_z")[on], 4.0)
    np.testing.assert_allclose(col(rows, "hand_z")[off], 0.0)
    # The handle sensor measured it (minus the handle's own inertia, small here).
    assert abs(float(np.mean(col(rows, "fh_z")[on])) - 4.0) < 0.2


def test_push_only_over_a_sector_of_the_path() -> None:
    s = session()
    rec = Recorder(s.loop)
    s.loop.submit(StartDemonstration())
    # The tool starts at angle 0° about the circle's centre: a push over 90–180° does not act.
    s.loop.submit(SimPush((0.0, 0.0, 5.0), 1.0, sector_deg=(90.0, 180.0)))
    s.loop.run_for(0.3)
    assert np.all(col(rec.rows(), "hand_z") == 0.0)
    s.loop.submit(SimPush((0.0, 0.0, 5.0), 1.0, sector_deg=(350.0, 10.0)))  # wraps through 0°
    s.loop.run_for(0.3)
    assert np.any(col(rec.rows(), "hand_z") == 5.0)
