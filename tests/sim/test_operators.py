"""Virtual operators calibrated to the thesis's figures; seeds make trials reproducible."""

import numpy as np
import pytest

from app.usecases.headless import make_session, run_demonstration
from app.usecases.runfile import to_columns
from models.cycles import cycle_stats


def _trials(surface: str, operator: str, seeds=(1, 2, 3)):
    stats, rows_all = [], []
    for seed in seeds:
        s = make_session(surface, seed=seed)
        rows, _ = run_demonstration(s, operator, 5, seed)
        assert not s.loop.events, s.loop.events
        stats.append(cycle_stats(to_columns(rows), (0.0, 0.0)))
        rows_all.append(rows)
    cat = {k: np.concatenate([getattr(st, k) for st in stats]) for k in stats[0]._fields}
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
    assert 2.0 <= float(np.std(st["max_fh_n"])) <= 5.5  # thesis 3.8


def test_expert_chipboard_max_normal_force_matches_the_thesis(expert_cb) -> None:
    st, _ = expert_cb
    assert float(np.mean(st["max_fh_n"])) == pytest.approx(16.9, rel=0.15)
    assert 3.0 <= float(np.std(st["max_fh_n"])) <= 8.5  # thesis 5.9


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
    a = run_demonstration(make_session("whiteboard", seed=4), "expert", 1, seed=4)[0]
    b = run_demonstration(make_session("whiteboard", seed=4), "expert", 1, seed=4)[0]
    c = run_demonstration(make_session("whiteboard", seed=5), "expert", 1, seed=5)[0]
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
