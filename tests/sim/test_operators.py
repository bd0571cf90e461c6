"""Virtual operators calibrated to the thesis's figures; seeds make trials reproducible; their
habits (posture, sight, noise) measured on real demonstrations."""

import numpy as np
import pytest

from app.assembly import assemble
from app.usecases.headless import run_demonstration
from app.usecases.runfile import to_columns
from models.cycles import cycle_stats


def _trials(surface: str, operator: str, seeds=(1, 2, 3)):
    stats, rows_all, habits = [], [], []
    for seed in seeds:
        s = assemble(surface, seed=seed)
        rows, _ = run_demonstration(s, operator, 5, seed)
        assert not s.loop.events, s.loop.events
        stats.append(cycle_stats(to_columns(rows), (0.0, 0.0)))
        rows_all.append(rows)
        habits.append(s.habits)
    cat = {k: np.concatenate([getattr(st, k) for st in stats]) for k in stats[0]._fields}
    cat["habits"] = habits
    return cat, rows_all


@pytest.fixture(scope="module")
def expert_wb():
    return _trials("whiteboard", "expert")


@pytest.fixture(scope="module")
def expert_cb():
    return _trials("chipboard", "expert")


@pytest.fixture(scope="module")
def naive_wb():
    return _trials("whiteboard", "naive")


def test_expert_whiteboard_max_normal_force_matches_the_thesis(expert_wb) -> None:
    st, _ = expert_wb
    assert len(st["max_fh_n"]) >= 14  # about 5 cycles a trial
    assert float(np.mean(st["max_fh_n"])) == pytest.approx(11.1, rel=0.15)
    assert 6.0 <= float(np.min(st["max_fh_n"])) and float(np.max(st["max_fh_n"])) <= 20.0
    # thesis 3.8: the spread now comes from habits, not from a 42 % random press per cycle
    assert 1.0 <= float(np.std(st["max_fh_n"])) <= 5.5


def test_expert_chipboard_max_normal_force_matches_the_thesis(expert_cb) -> None:
    st, _ = expert_cb
    assert float(np.mean(st["max_fh_n"])) == pytest.approx(16.9, rel=0.15)
    assert 1.5 <= float(np.std(st["max_fh_n"])) <= 8.5  # thesis 5.9


def test_per_cycle_max_mu_has_a_spread_and_whiteboard_rubs_more(expert_wb, expert_cb) -> None:
    wb, _ = expert_wb
    cb, _ = expert_cb
    assert float(np.mean(wb["max_mu"])) == pytest.approx(1.2, abs=0.3)
    assert float(np.mean(cb["max_mu"])) == pytest.approx(0.7, abs=0.15)
    assert float(np.std(wb["max_mu"])) > 0.02 and float(np.std(cb["max_mu"])) > 0.02
    assert float(np.mean(wb["max_mu"])) > float(np.mean(cb["max_mu"]))


def test_naive_pushes_harder_and_less_evenly(expert_wb, naive_wb) -> None:
    ex, _ = expert_wb
    nv, _ = naive_wb
    assert float(np.mean(nv["max_fh_n"])) > 1.4 * float(np.mean(ex["max_fh_n"]))
    assert float(np.mean(nv["max_fh_t"])) > float(np.mean(ex["max_fh_t"]))
    assert float(np.std(nv["max_fh_n"])) > float(np.std(ex["max_fh_n"]))


def test_same_seed_same_trial_different_seed_different_trial() -> None:
    a = run_demonstration(assemble("whiteboard", seed=4), "expert", 1, seed=4)[0]
    b = run_demonstration(assemble("whiteboard", seed=4), "expert", 1, seed=4)[0]
    c = run_demonstration(assemble("whiteboard", seed=5), "expert", 1, seed=5)[0]
    np.testing.assert_array_equal(a, b)
    n = min(len(a), len(c))
    assert not np.allclose(a[:n, 10:13], c[:n, 10:13])


def test_operator_accelerates_and_decelerates_like_a_hand(expert_wb) -> None:
    _, rows_all = expert_wb
    cols = to_columns(rows_all[0])
    speed = np.hypot(cols["vel_x"], cols["vel_y"])
    contact = cols["in_contact"]
    idx = np.flatnonzero(contact)
    t = cols["t_s"]
    start = t[idx[0]]
    end = t[idx[-1]]
    early = speed[(t > start) & (t < start + 0.2)]
    late = speed[(t > end - 0.2) & (t <= end)]
    cruise = speed[(t > start + 3) & (t < end - 3)]
    assert float(np.mean(early)) < 0.5 * float(np.mean(cruise))
    assert float(np.mean(late)) < 0.5 * float(np.mean(cruise))
    assert 0.07 <= float(np.mean(cruise)) <= 0.15


def _fhn_by_phase(rows: np.ndarray, bins: int = 36) -> np.ndarray:
    cols = to_columns(rows)
    c = cols["in_contact"] > 0.5
    ang = np.arctan2(cols["pos_y"], cols["pos_x"]) % (2 * np.pi)
    b = np.minimum((ang / (2 * np.pi) * bins).astype(int), bins - 1)[c]
    fn = -cols["fh_z"][c]
    return np.bincount(b, weights=fn, minlength=bins) / np.bincount(b, minlength=bins)


def test_posture_is_the_operator_s_own_and_repeats_across_trials(expert_wb) -> None:
    from sim.operators import EXPERT, NAIVE, Posture

    assert Posture.of(EXPERT) == Posture.of(EXPERT)  # from the profile, not the trial's seed
    assert Posture.of(EXPERT) != Posture.of(NAIVE)
    theta = np.linspace(0, 2 * np.pi, 73)
    press = np.array([Posture.of(EXPERT).press_at(t) for t in theta])
    assert 0.15 <= float(press.max() - 1) <= 0.3 and 0.15 <= float(1 - press.min()) <= 0.3
    # Measured: each trial's F_h,n by phase follows the same profile.
    _, rows_all = expert_wb
    prof = [_fhn_by_phase(r) for r in rows_all]
    r = [np.corrcoef(prof[i], prof[j])[0, 1] for i in range(3) for j in range(i + 1, 3)]
    assert min(r) >= 0.7, r
    # and what each trial logged of its posture is the same function of the angle
    st, _ = expert_wb
    a, b = st["habits"][0], st["habits"][1]
    ia = np.argsort(a.theta_rad % (2 * np.pi))
    pa = np.interp(b.theta_rad % (2 * np.pi), (a.theta_rad % (2 * np.pi))[ia], a.posture[ia])
    np.testing.assert_allclose(pa, b.posture, atol=0.01)


def test_sight_sees_the_ink_ahead_of_the_pad_as_darkness() -> None:
    from sim import scene
    from sim.ink import InkMap, InkSpec
    from sim.operators import InkSight

    ink = InkMap(InkSpec(), scene.WORKPIECE_HALF_M)
    eye = InkSight(ink, np.zeros(3), (0.0, 0.0), scene.PAD_RADIUS_M)
    pad = np.array([0.1, 0.0, 0.0])  # on the ring at 0°, going counter-clockwise
    fresh = eye.darkness_ahead(pad, 1, 0.04, 0.25)
    assert fresh > 0.9  # a marker film: dark
    # Clean what lies ahead (about 37°–60° on): the eye sees it gone; behind is still dark.
    for deg in np.arange(30.0, 70.0, 2.0):
        x, y = 0.1 * np.cos(np.radians(deg)), 0.1 * np.sin(np.radians(deg))
        ink.apply(x, y, 0.01, 1e5, 1.0, 1.0, 1e-9)
    assert eye.darkness_ahead(pad, 1, 0.04, 0.25) < 0.1
    assert eye.darkness_ahead(pad, -1, 0.04, 0.25) == pytest.approx(fresh, abs=0.05)


def test_sight_judges_the_same_cells_as_the_rule_over_the_whole_ring() -> None:
    """A look picks its cells from the angle-sorted ring; they are, in the same order, those the
    rule picks from every cell: at any angle, either direction, arcs across ±180°, and angles
    exactly on a cell's (the window's edges)."""
    from sim import scene
    from sim.ink import InkMap, InkSpec
    from sim.operators import InkSight

    ink = InkMap(InkSpec(), scene.WORKPIECE_HALF_M)
    eye = InkSight(ink, np.zeros(3), (0.0, 0.0), scene.PAD_RADIUS_M)
    ang = eye._ang
    rng = np.random.default_rng(3)
    picked = 0
    for i in range(3000):
        if i % 3 == 0:
            theta = float(ang[rng.integers(len(ang))])  # a cell right on the window's edge
        else:
            theta = float(rng.uniform(-np.pi, np.pi))
        direction = 1 if i % 2 else -1
        a0 = float(rng.uniform(0.0, 0.6))
        a1 = a0 + float(rng.uniform(0.0, 1.2)) if i % 3 else a0 + 0.0
        if i % 3 == 0:  # put the cell exactly on a0 (from either side)
            theta -= direction * a0
        rel = (direction * (ang - theta)) % (2 * np.pi)
        want = np.flatnonzero((rel >= a0) & (rel <= a1))
        got = eye._cells_in(theta, direction, a0, a1)
        np.testing.assert_array_equal(got, want)
        picked += len(want)
    assert picked > 0
    # and a wide arc is judged over the whole ring
    rel = (ang - 0.3) % (2 * np.pi)
    want = np.flatnonzero((rel >= 0.1) & (rel <= 4.0))
    np.testing.assert_array_equal(eye._cells_in(0.3, 1, 0.1, 4.0), want)


def test_sight_presses_harder_while_ink_is_visible_and_eases_off_as_it_vanishes(
    expert_wb,
) -> None:
    st, rows_all = expert_wb
    ratios = []
    for lg, rows in zip(st["habits"], rows_all, strict=True):
        first, last = lg.cycle_pos < 1.0, lg.cycle_pos >= 4.0
        assert lg.darkness[first].mean() > 0.8 > lg.darkness[last].mean()
        assert lg.sight[first].mean() > lg.sight[last].mean() + 0.1
        # the factor follows the darkness seen, within the profile's bounds
        assert np.corrcoef(lg.darkness, lg.sight)[0, 1] > 0.99
        assert np.exp(lg.sight).min() >= 0.85 - 1e-9 and np.exp(lg.sight).max() <= 1.15 + 1e-9
        # Measured: over the same stretch of the circle, the first pass presses harder than the
        # fifth, on ink that is by then mostly gone.
        cols = to_columns(rows)
        c = cols["in_contact"] > 0.5
        cyc = np.unwrap(np.arctan2(cols["pos_y"][c], cols["pos_x"][c])) / (2 * np.pi)
        fn = -cols["fh_z"][c]
        f1 = fn[(cyc >= 0.2) & (cyc < 0.9)].mean()
        f5 = fn[(cyc >= 4.2) & (cyc < 4.9)].mean()
        ratios.append(f1 / f5)
    assert float(np.mean(ratios)) > 1.1, ratios


def test_noise_is_about_15_percent_and_the_habits_carry_most_of_the_spread(expert_wb) -> None:
    from sim.operators import EXPERT, NAIVE, variance_shares

    assert EXPERT.noise_std == pytest.approx(0.15, abs=0.01)
    assert NAIVE.noise_std == pytest.approx(0.15, abs=0.01)
    st, _ = expert_wb
    noise = np.concatenate([lg.noise for lg in st["habits"]])
    assert 0.09 <= float(np.std(noise)) <= 0.2
    shares = variance_shares(st["habits"])
    assert sum(shares) == pytest.approx(1.0)
    assert shares.posture > 0.25 and shares.sight > 0.1
    assert shares.posture + shares.sight > 0.5  # mostly habits
    at_max = variance_shares(st["habits"], per_cycle_max=True)
    assert sum(at_max) == pytest.approx(1.0) and at_max.sight > 0.2
