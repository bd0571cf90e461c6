import math
import subprocess
import sys

import numpy as np
import pytest

from models.cycles import cycle_stats


def test_cycle_segmentation_by_angle_and_per_cycle_maxima() -> None:
    n = 5000
    turns = 3.5
    ang = np.linspace(0, 2 * math.pi * turns, n)
    cycle = np.floor(ang / (2 * math.pi))
    cols = {
        "in_contact": np.ones(n, dtype=bool),
        "pos_x": 0.1 * np.cos(ang),
        "pos_y": 0.1 * np.sin(ang),
        "fh_x": np.zeros(n),
        "fh_y": np.full(n, 2.0),
        "fh_z": -(5.0 + cycle + 0.5 * np.sin(ang)),  # cycle c peaks at 5.5 + c
        "fenv_x": np.zeros(n),
        "fenv_y": np.ones(n),
        "vel_x": np.zeros(n),
        "vel_y": np.full(n, 0.1),
        "mu": 0.2 + 0.1 * cycle,
    }
    st = cycle_stats(cols, (0.0, 0.0))
    assert len(st.max_fh_n) == 3  # the last half turn is not a cycle
    np.testing.assert_allclose(st.max_fh_n, [5.5, 6.5, 7.5], atol=1e-3)
    np.testing.assert_allclose(st.max_mu, [0.2, 0.3, 0.4])
    np.testing.assert_allclose(st.max_fh_t, 2.0)
    np.testing.assert_allclose(st.max_speed, 0.1)
    np.testing.assert_allclose(st.mean_speed, 0.1)
    assert np.isnan(st.ink_removed).all() and len(st.ink_removed) == 3  # no ink column


def test_per_cycle_mean_speed_and_the_ink_each_cycle_removed() -> None:
    # Cycles count from the first contact: the sample at angle 0.
    ang = np.concatenate(
        [np.linspace(-0.3, 0, 50, endpoint=False), np.linspace(0, 6.4 * math.pi, 6000)]
    )
    n = ang.size
    cycle = np.floor(ang / (2 * math.pi))
    # Off the surface before it; ink removed only in contact, 2 % in the first turn, 3 % in the
    # second, 4 % in the third (cumulative, as the recorder stores it).
    contact = ang >= 0.0
    rate = np.array([0.0, 0.02, 0.03, 0.04, 0.05])[cycle.astype(int) + 1]
    removed = np.cumsum(np.where(contact, rate * np.gradient(ang) / (2 * math.pi), 0.0))
    speed = 0.05 + 0.05 * np.maximum(cycle, 0)  # 0.05, 0.10, 0.15 m/s along +y
    cols = {
        "in_contact": contact,
        "pos_x": 0.1 * np.cos(ang),
        "pos_y": 0.1 * np.sin(ang),
        "fh_x": np.zeros(n),
        "fh_y": np.zeros(n),
        "fh_z": np.full(n, -5.0),
        "fenv_x": np.zeros(n),
        "fenv_y": np.zeros(n),
        "vel_x": np.zeros(n),
        "vel_y": speed,
        "mu": np.full(n, 0.5),
        "ink_removed": 0.1 + removed,  # 10 % was gone before this run
    }
    st = cycle_stats(cols, (0.0, 0.0))
    np.testing.assert_allclose(st.mean_speed, [0.05, 0.10, 0.15])
    np.testing.assert_allclose(st.ink_removed, [0.02, 0.03, 0.04], rtol=2e-3)
    assert st.max_speed.tolist() == pytest.approx([0.05, 0.10, 0.15])


def test_the_control_loop_and_the_learned_source_do_not_import_torch() -> None:
    code = (
        "import sys, controller.loop, models.source, models.artifact, sim.cell,"
        " app.usecases.headless;"
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
