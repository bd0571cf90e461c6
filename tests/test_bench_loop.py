"""`polishcell bench loop`: its reading of /proc/stat and of the targets, its command line, and one
short window against a real server whose report must hold together (never a timing target: the
machine running the tests is shared)."""

from __future__ import annotations

import json
from typing import Any

import pytest

from app.cli import _cmd_bench, build_parser
from bench.loop import CpuTimes, parse_cpu_line, run, steal_fraction, targets

STAT = """cpu  100 5 50 800 10 1 2 30 7 0
cpu0 50 2 25 400 5 1 1 15 7 0
cpu1 50 3 25 400 5 0 1 15 0 0
intr 12345
"""


def test_the_aggregate_cpu_line_is_read_and_guest_time_is_not_counted_twice() -> None:
    # user nice system idle iowait irq softirq steal: 998; guest (7) is inside user already.
    assert parse_cpu_line(STAT) == CpuTimes(total=998, steal=30)


def test_a_stat_without_the_aggregate_line_is_refused() -> None:
    with pytest.raises(ValueError):
        parse_cpu_line("cpu0 1 2 3 4\n")


def test_steal_is_the_share_of_all_cpu_time_between_two_readings() -> None:
    assert steal_fraction(CpuTimes(1000, 10), CpuTimes(1400, 30)) == pytest.approx(0.05)
    assert steal_fraction(None, CpuTimes(1400, 30)) is None
    assert steal_fraction(CpuTimes(1000, 10), CpuTimes(1000, 10)) is None  # no time passed


def _result(**over: Any) -> dict[str, Any]:
    res: dict[str, Any] = {
        "control_hz": 500.0,
        "load": "full",
        "late": {"count": 1, "percent": 0.05},
        "period_error_us": {"p50": 1.0, "p99": 400.0, "p999": 900.0, "max": 2000.0},
        "stop": {"cell_ticks_max": 2},
        "telemetry": {"fps_min": 25.0},
    }
    res.update(over)
    return res


def test_targets_met_at_their_limits() -> None:
    t = targets(_result())
    assert t["applies"] is True
    assert {k: t[k]["met"] for k in t if k != "applies"} == {
        "late_pct": True,
        "period_error_p99_us": True,
        "stop_ticks": True,
        "telemetry_fps_min": True,
    }


def test_targets_missed_and_unmeasured() -> None:
    t = targets(
        _result(
            load="idle",
            late={"count": 9, "percent": 0.2},
            period_error_us=None,  # a server without /cell/timing
            stop={"cell_ticks_max": 3},
            telemetry={"fps_min": None},  # no clients
        )
    )
    assert t["applies"] is False
    assert t["late_pct"]["met"] is False
    assert t["period_error_p99_us"]["met"] is None
    assert t["stop_ticks"]["met"] is False
    assert t["telemetry_fps_min"]["met"] is None


def test_the_command_line_takes_the_loads_minutes_and_another_checkout() -> None:
    args = build_parser().parse_args(
        ["bench", "loop", "--control-hz", "1000", "--load", "full", "--minutes", "0.5"]
        + ["--repo", "/somewhere"]
    )
    assert (args.what, args.control_hz, args.load, args.minutes, args.repo) == (
        "loop",
        1000.0,
        "full",
        0.5,
        "/somewhere",
    )
    assert build_parser().parse_args(["bench", "loop"]).load == "idle"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["bench", "loop", "--load", "heavy"])


def test_a_repo_that_is_no_checkout_is_refused_before_anything_starts(
    tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    args = build_parser().parse_args(["bench", "loop", "--repo", str(tmp_path)])
    assert _cmd_bench(args) == 2
    assert "not a polishcell checkout" in capsys.readouterr().err
    args = build_parser().parse_args(["bench", "loop", "--minutes", "0"])
    assert _cmd_bench(args) == 2


def _ordered(q: dict[str, float]) -> bool:
    return 0.0 <= q["p50"] <= q["p99"] <= q["p999"] <= q["max"]


@pytest.mark.timeout(300)
def test_a_short_window_under_clients_reports_a_consistent_whole() -> None:
    n_ws, stops = 2, 2
    res = run(control_hz=500.0, load="clients", minutes=0.2, n_ws=n_ws, rps=5.0, stops=stops)
    json.dumps(res)  # what --json prints

    assert res["control_hz"] == 500.0 and res["load"] == "clients" and res["repo"] is None
    assert res["timing_route"] is True and res["cell_replaced"] is False
    assert res["window_s"] > 0
    assert res["ticks"] > 0 and res["rate_hz"] > 0
    low, high = res["rate_hz_bounds"]
    assert low <= res["rate_hz"] <= high

    assert _ordered(res["period_error_us"])
    late = res["late"]
    assert isinstance(late["count"], int) and 0 <= late["count"] <= res["ticks"]
    assert late["percent"] == pytest.approx(100.0 * late["count"] / res["ticks"])
    assert isinstance(res["skipped"], int) and res["skipped"] >= 0
    assert res["sensor_age_us"]["ticks"] > 0 and _ordered(res["sensor_age_us"])
    assert res["steal_fraction"] is None or 0.0 <= res["steal_fraction"] <= 1.0
    rt = res["realtime"]
    assert rt["policy"] and rt["cpus"] and isinstance(rt["warnings"], list)

    stop = res["stop"]
    assert stop["planned"] == stops and len(stop["presses"]) == stops
    for p in stop["presses"]:
        assert p["status"] == 200 and p["moving"] is True and p["restarted"] is True
        assert p["client_ms"] > 0
        assert isinstance(p["cell_ticks"], int) and p["cell_ticks"] >= 0
    assert stop["cell_ticks_max"] == max(p["cell_ticks"] for p in stop["presses"])
    assert stop["client_ms_max"] == max(p["client_ms"] for p in stop["presses"])
    # The last STOP, pressed near the window's end, is the one the cell reports at the end.
    assert res["stop_at_window_end"]["ticks_to_zero_command"] == stop["presses"][-1]["cell_ticks"]
    # A STOP ends the demonstration and the bench starts another: one before the window, one
    # after each STOP at least.
    assert res["demonstrations_started"] >= 1 + stops
    # Each STOP is in the safety log; the cell process was never lost.
    events = res["safety_events"]
    assert 1 <= events["reasons"].get("protective_stop", 0) <= stops and events["cell_ended"] == []
    assert res["faults_reset"] == []  # no trip but its own STOPs

    tel = res["telemetry"]
    assert tel["clients"] == n_ws and len(tel["fps"]) == n_ws and tel["refused"] == []
    assert all(f > 0 for f in tel["fps"])
    assert tel["fps_min"] <= tel["fps_median"]
    assert 0 <= res["rest"]["errors"] < res["rest"]["requests"]
    assert res["flood"]["answers"] == {} and res["training"] is None  # not this load

    tg = res["targets"]
    assert tg["applies"] is False
    for name in ("late_pct", "period_error_p99_us", "stop_ticks", "telemetry_fps_min"):
        assert isinstance(tg[name]["met"], bool)
    assert "STOP" in res["text"] and "telemetry" in res["text"]


def test_run_refuses_an_unknown_load_or_an_empty_window_before_starting_a_server() -> None:
    with pytest.raises(ValueError, match="load"):
        run(load="heavy")
    with pytest.raises(ValueError, match="minutes"):
        run(minutes=0)
