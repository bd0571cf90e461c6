"""The ink map's Preston removal, and its calibration against the virtual expert."""

import math

import numpy as np
import pytest

from app.assembly import assemble
from app.usecases.headless import run_demonstration
from controller.record import COL
from sim import scene
from sim.ink import InkMap, InkSpec
from sim.surfaces import preset

HALF = scene.WORKPIECE_HALF_M
PAD = scene.PAD_RADIUS_M
AREA = math.pi * PAD**2


def _pass_over(ink: InkMap, force_n: float, k: float, passes: int = 1, speed: float = 0.1) -> None:
    """Slide the pad along the whole circle `passes` times at `force_n` with the spindle on."""
    r = ink.spec.radius_m
    dt = 0.01
    slide = math.hypot(2.0, speed)
    n = int(2 * math.pi * r / speed / dt)
    for _ in range(passes):
        for i in range(n):
            a = 2 * math.pi * i / n
            ink.apply(r * math.cos(a), r * math.sin(a), PAD, force_n / AREA, slide, dt, k)


def test_removal_is_zero_order_floored_and_only_under_the_pad() -> None:
    ink = InkMap(InkSpec(thickness_variation=0.0), HALF)
    before = ink.thickness_grid()
    # The pad parked over the circle's +x point removes a fixed depth there, nothing elsewhere.
    depth_um = 1e-10 * 800.0 * 2.0 * 1.0 * 1e6
    ink.apply(0.1, 0.0, PAD, 800.0, 2.0, 1.0, 1e-10)
    after = ink.thickness_grid()
    changed = before - after
    assert changed.max() == pytest.approx(min(depth_um, before.max()))
    ys, xs = np.nonzero(changed)
    cell = ink.cell_m
    dist = np.hypot((xs + 0.5) * cell - HALF - 0.1, (ys + 0.5) * cell - HALF)
    assert dist.max() <= PAD + cell
    for _ in range(50):  # far more than the ink: floored at zero, never negative
        ink.apply(0.1, 0.0, PAD, 800.0, 2.0, 1.0, 1e-10)
    assert ink.thickness_grid().min() == 0.0


def test_more_pressure_and_more_passes_remove_more() -> None:
    k = preset("whiteboard").ink_removal_per_pa
    light, heavy, twice = (InkMap(InkSpec(), HALF) for _ in range(3))
    _pass_over(light, 6.0, k)
    _pass_over(heavy, 12.0, k)
    _pass_over(twice, 6.0, k, passes=2)
    assert heavy.removed_fraction > light.removed_fraction + 0.05
    assert twice.removed_fraction > light.removed_fraction + 0.05


def test_chipboard_needs_more_force_for_the_same_removal() -> None:
    wb, cb = preset("whiteboard"), preset("chipboard")
    a, b, c = (InkMap(InkSpec(), HALF) for _ in range(3))
    _pass_over(a, 10.0, wb.ink_removal_per_pa)
    _pass_over(b, 10.0, cb.ink_removal_per_pa)
    _pass_over(c, 10.0 * wb.ink_removal_per_pa / cb.ink_removal_per_pa, cb.ink_removal_per_pa)
    assert b.removed_fraction < a.removed_fraction - 0.05
    assert c.removed_fraction == pytest.approx(a.removed_fraction, abs=0.02)


def test_dense_arc_survives_five_passes_at_the_experts_whiteboard_force() -> None:
    k = preset("whiteboard").ink_removal_per_pa
    ink = InkMap(InkSpec(dense_arc_deg=(60.0, 120.0)), HALF)
    _pass_over(ink, 11.1, k, passes=5)  # the thesis's expert per-cycle max on whiteboard
    q = ink.quality()
    assert q.regular >= 0.9
    assert 1.0 - q.dense >= 0.25


@pytest.fixture(scope="module")
def expert_demo() -> tuple[np.ndarray, dict]:
    s = assemble("whiteboard", seed=1)
    return run_demonstration(s, "expert", 5, seed=1)


def test_expert_removes_20_to_60_percent_in_the_first_cycle_and_90_in_five(expert_demo) -> None:
    rows, meta = expert_demo
    pos = rows[:, COL["pos_x"] : COL["pos_y"] + 1]
    contact = rows[:, COL["in_contact"]] > 0
    ang = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))
    i0 = int(np.argmax(contact))
    turns = (ang - ang[i0]) / (2 * math.pi)
    after_one = int(np.argmax(turns >= 1.0))
    first_cycle = rows[after_one, COL["ink_removed"]]
    assert 0.2 <= first_cycle <= 0.6
    assert meta["ink_removed"] >= 0.9
