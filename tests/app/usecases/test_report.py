"""The three use-cases on a quick run: the report's contract, the sign checks and what the method
must achieve, computed from the simulation (nothing here is written into the report)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from app.cli import main
from app.usecases.report import write_report
from app.usecases.results import UsecaseReport
from app.usecases.runner import UsecaseConfig
from models.features import FeatureSet

# The quick report, many times slower on a machine kept busy by other work (a hang guard only).
pytestmark = pytest.mark.timeout(2700)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, UsecaseReport, dict]:
    """The directory written, the typed report returned, and report.json as read back."""
    out = tmp_path_factory.mktemp("usecases")
    steps: list[str] = []
    report = write_report(out, UsecaseConfig(quick=True), steps.append)
    assert steps[0].startswith("demonstration") and steps[-1] == "figures and report"
    return out, report, json.loads((out / "report.json").read_text())


def _ms(v) -> None:
    assert isinstance(v, list) and len(v) == 2
    assert all(isinstance(x, float) and math.isfinite(x) for x in v)
    assert v[1] >= 0.0


def _fraction(v) -> None:
    assert isinstance(v, float) and 0.0 <= v <= 1.0


def test_report_json_follows_the_contract(quick) -> None:
    _, report, r = quick
    assert r == report.model_dump(mode="json")  # the file is the typed report, nothing else
    for who in ("expert", "naive"):
        b = r["uc1"][who]
        _ms(b["max_fh_n"])
        _ms(b["max_fh_t"])
        _fraction(b["ink_removed"])
        assert b["ink_per_impulse"] > 0.0
        assert b["ink_uniformity"] >= 0.0
    uc2 = r["uc2"]
    assert uc2["default_features"] in ("thesis", "nocopy")
    for s in ("whiteboard", "chipboard"):
        b = uc2[s]
        for k in ("max_fh_n", "max_fenv_t", "max_speed", "max_mu"):
            _ms(b[k])
        assert set(b["rmse_z"]) == {"thesis", "nocopy", "constant", "replay"}
        for v in b["rmse_z"].values():
            _ms(v)
        assert set(b["auto"]) == {"thesis", "nocopy"}
        for a in b["auto"].values():
            assert set(a) == {
                "ink_removed", "contact_fraction", "fenv_n", "expert_fenv_n", "fdelta_n",
                "alpha", "path_error_m", "profile_corr", "cycles", "safety_trips",
            }  # fmt: skip
            assert a["profile_corr"] is None or -1.0 <= a["profile_corr"] <= 1.0
            _fraction(a["ink_removed"])
            _fraction(a["contact_fraction"])
            _ms(a["expert_fenv_n"])
            assert isinstance(a["cycles"], int) and isinstance(a["safety_trips"], int)
    for fs in ("thesis", "nocopy"):
        u = r["uc3"][fs]
        assert set(u) == {
            "dense_ink_left_alone", "dense_ink_left_with_intervention", "push_amplification",
            "safety_trips",
        }  # fmt: skip
        _fraction(u["dense_ink_left_alone"])
        _fraction(u["dense_ink_left_with_intervention"])
    for who in ("expert", "naive"):
        for key in ("variance_shares", "variance_shares_max_fh_n"):
            shares = r["uc1"][who][key]
            assert set(shares) == {"posture", "sight", "noise"}
            assert all(0.0 <= v <= 1.0 for v in shares.values())
            assert sum(shares.values()) == pytest.approx(1.0)
    m = r["meta"]
    assert m["report_version"] == 3
    assert m["quick"] is True and "epochs" in m["cut"]
    assert m["control_hz"] == 500.0 and m["duration_s"] > 0 and m["version"]


def _key_paths(o: object, pre: str = "") -> set[str]:
    if not isinstance(o, dict):
        return set()
    out: set[str] = set()
    for k, v in o.items():
        p = f"{pre}.{k}" if pre else k
        out.add(p)
        if p not in ("checks", "figures"):
            out |= _key_paths(v, p)
    return out


def test_every_v2_key_is_kept(quick) -> None:
    """The keys of a version 2 report.json (written by the code before version 3) are all there."""
    _, _, r = quick
    v2 = set(json.loads((Path(__file__).parent / "report_v2_keys.json").read_text()))
    assert len(v2) > 100
    assert v2 <= _key_paths(r), sorted(v2 - _key_paths(r))


def test_the_habits_spread_the_press_and_the_report_says_whose_rules_they_are(quick) -> None:
    out, r, _ = quick
    for who in ("expert", "naive"):
        sh = r.uc1.operators()[who].variance_shares
        assert sh.posture + sh.sight > sh.noise  # mostly the habits
    assert "follow rules written in sim/operators.py" in (out / "report.md").read_text()


def test_sign_checks_of_the_plumbing(quick) -> None:
    _, r, _ = quick
    uc1, uc2 = r.uc1, r.uc2
    assert uc1.expert.max_fh_n.mean < uc1.naive.max_fh_n.mean
    assert uc1.expert.max_fh_t.mean < uc1.naive.max_fh_t.mean
    assert uc2.chipboard.max_fh_n.mean > uc2.whiteboard.max_fh_n.mean
    assert uc2.whiteboard.max_mu.mean > uc2.chipboard.max_mu.mean


def test_the_thesis_features_beat_both_baselines_open_loop(quick) -> None:
    _, r, _ = quick
    for s in ("whiteboard", "chipboard"):
        rm = r.uc2.surface(s).rmse_z
        assert rm.thesis.mean < rm.constant.mean
        assert rm.thesis.mean < rm.replay.mean


def test_the_default_model_polishes_both_surfaces_like_the_expert(quick) -> None:
    _, r, _ = quick
    d = r.uc2.default_features
    pressing = {}
    for s in ("whiteboard", "chipboard"):
        a = r.uc2.surface(s).auto[d]
        assert a.contact_fraction >= 0.95, (s, a)
        ref = a.expert_fenv_n.mean
        assert abs(a.fenv_n.mean - ref) <= 0.2 * ref, (s, a)
        assert abs(a.fdelta_n.mean) <= 0.3 and a.fdelta_n.std <= 1.0, (s, a)
        assert a.ink_removed >= 0.9, (s, a)
        assert a.safety_trips == 0, (s, a)
        assert a.cycles >= 5 and a.path_error_m < 0.01, (s, a)
        pressing[s] = a.fenv_n.mean
    assert pressing["chipboard"] > pressing["whiteboard"]  # one model, two surfaces


def test_a_push_over_the_dense_arc_removes_more_of_it_without_amplification(quick) -> None:
    _, r, _ = quick
    u = r.uc3[r.uc2.default_features]
    assert u.dense_ink_left_with_intervention < u.dense_ink_left_alone
    assert 0.8 <= u.push_amplification <= 1.25
    assert u.safety_trips == 0


def test_the_other_feature_set_is_reported_as_it_is(quick) -> None:
    """The thesis set copies the reaction: its α is near 1 and its closed loop does not hold."""
    _, r, _ = quick
    assert r.meta.models[FeatureSet.THESIS].alpha > 0.5
    # Each run's α against what its feature set implies, not against the same figure read twice:
    # the thesis set is fed F_env (and the depth it presses), so F̂_h,n follows F_env,n about one to
    # one; nocopy is fed nothing the closed loop feeds back, so its α is exactly 0.
    for s in ("whiteboard", "chipboard"):
        auto = r.uc2.surface(s).auto
        assert abs(auto[FeatureSet.THESIS].alpha - 1.0) <= 0.2, (s, auto[FeatureSet.THESIS])
        assert auto[FeatureSet.NOCOPY].alpha == 0.0, (s, auto[FeatureSet.NOCOPY])
    # Whatever it shows, the checks list agrees with the numbers: every check but the issue's
    # open-loop targets holds (they are reported as they come out), and those say what they
    # measured.
    targets = [c for c in r.checks if "0.85 × constant" in c.name]
    assert len(targets) == 4
    for s in ("whiteboard", "chipboard"):
        rm = r.uc2.surface(s).rmse_z
        by = {c.name: c.passed for c in targets}
        assert by[f"{s}: replay RMSE z at most 0.85 × constant"] == (
            rm.replay.mean <= 0.85 * rm.constant.mean
        )
        assert by[f"{s}: nocopy RMSE z at most 0.85 × constant"] == (
            rm.nocopy.mean <= 0.85 * rm.constant.mean
        )
    others = [c for c in r.checks if c not in targets]
    assert all(c.passed for c in others), [c for c in others if not c.passed]


def test_report_files_and_figures(quick) -> None:
    out, r, _ = quick
    for f in ("report.html", "report.md"):
        assert (out / f).stat().st_size > 1000
    figures = set(r.figures)
    for f in ("fig_profile", "fig3_2a", "fig3_2b", "fig3_3", "fig4_1", "fig4_2", "fig4_3"):
        assert f"{f}.png" in figures
    # An ink map (before and after) for each of the 8 autonomous runs.
    assert len([f for f in figures if f.startswith("ink_")]) == 8
    for f in figures:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f
    html = (out / "report.html").read_text()
    assert "fig4_3.png" in html and "Quick run" in html


def test_cli_refuses_a_file_as_the_output_directory(tmp_path: Path, capsys) -> None:
    target = tmp_path / "report.txt"
    target.write_text("x")
    assert main(["usecases", "--out", str(target), "--quick"]) == 2
    assert "must be a directory" in capsys.readouterr().err
