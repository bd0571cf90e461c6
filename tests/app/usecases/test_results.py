"""The typed report and its JSON: pairs as [mean, std], one key per surface and feature set, NaN as
null in the file and NaN again when read back (no simulation needed)."""

from __future__ import annotations

import json
import math

import pytest

from app.usecases.results import (
    UC1,
    UC2,
    AutoMeasures,
    AxesRmse,
    Check,
    LoopGains,
    MeanStd,
    OperatorBlock,
    PredictorsRmse,
    ReportMeta,
    RmseZ,
    Shares,
    SurfaceBlock,
    UC3Block,
    UsecaseReport,
    mean_of,
)
from models.features import FeatureSet

NAN = math.nan


def _report(diverged: MeanStd) -> UsecaseReport:
    ms = MeanStd(2.0, 0.5)
    op = OperatorBlock(
        max_fh_n=ms, max_fh_t=None, ink_removed=0.9, ink_per_impulse=1e-3, ink_uniformity=0.1,
        variance_shares=Shares(posture=0.5, sight=0.3, noise=0.2),
        variance_shares_max_fh_n=Shares(posture=NAN, sight=NAN, noise=NAN),
    )  # fmt: skip
    auto = AutoMeasures(
        ink_removed=0.95, contact_fraction=1.0, fenv_n=ms, expert_fenv_n=ms, fdelta_n=None,
        alpha=0.0, path_error_m=None, profile_corr=NAN, cycles=5, safety_trips=0,
    )  # fmt: skip
    surface = SurfaceBlock(
        max_fh_n=ms, max_fenv_t=ms, max_speed=ms, max_mu=ms,
        rmse_z=RmseZ(thesis=diverged, nocopy=ms, constant=ms, replay=ms),
        auto={fs: auto for fs in FeatureSet},
    )  # fmt: skip
    axes = AxesRmse(x=ms, y=ms, z=diverged)
    cv = PredictorsRmse(mlp=axes, constant=axes, replay=axes)
    meta = ReportMeta(
        quick=True, cut="", seed=0, control_hz=500.0, duration_s=1.0, version="0", epochs=1,
        trials=3, cycles=5, push_n=5.0, dense_arc_deg=(45.0, 135.0),
        cv={FeatureSet.THESIS: {"whiteboard": cv}},
        timed_out_runs=[], models={FeatureSet.NOCOPY: LoopGains(alpha=0.0, beta=0.0, features=[])},
    )  # fmt: skip
    return UsecaseReport(
        uc1=UC1(expert=op, naive=op),
        uc2=UC2(default_features=FeatureSet.NOCOPY, whiteboard=surface, chipboard=surface),
        uc3={
            FeatureSet.NOCOPY: UC3Block(
                dense_ink_left_alone=0.5,
                dense_ink_left_with_intervention=None,
                push_amplification=1.0,
                safety_trips=0,
            )
        },
        meta=meta,
        checks=[Check(name="a check", kind="result", passed=True, detail="1 vs 2")],
        figures=["fig3_2a.png"],
    )


def test_the_json_keeps_the_report_shape() -> None:
    data = _report(MeanStd(1.0, 0.1)).model_dump(mode="json")
    assert list(data) == ["uc1", "uc2", "uc3", "meta", "checks", "figures"]
    assert (
        data["uc1"]["expert"]["max_fh_n"] == [2.0, 0.5] and data["uc1"]["naive"]["max_fh_t"] is None
    )
    assert list(data["uc2"]) == ["default_features", "whiteboard", "chipboard"]
    assert data["uc2"]["default_features"] == "nocopy"
    assert set(data["uc2"]["chipboard"]["auto"]) == {"thesis", "nocopy"}
    assert list(data["uc3"]) == ["nocopy"]
    assert data["meta"]["cv"]["thesis"]["whiteboard"]["mlp"]["z"] == [1.0, 0.1]
    assert data["meta"]["dense_arc_deg"] == [45.0, 135.0]
    assert data["meta"]["report_version"] == 3
    assert data["uc1"]["expert"]["variance_shares"] == {"posture": 0.5, "sight": 0.3, "noise": 0.2}
    assert data["uc1"]["expert"]["variance_shares_max_fh_n"]["sight"] is None  # NaN: null
    assert data["uc2"]["whiteboard"]["auto"]["nocopy"]["profile_corr"] is None
    assert data["checks"] == [
        {"name": "a check", "kind": "result", "passed": True, "detail": "1 vs 2"}
    ]


def test_nan_is_null_in_the_file_and_nan_when_read_back() -> None:
    report = _report(MeanStd(NAN, NAN))
    text = json.dumps(report.model_dump(mode="json"), allow_nan=False)  # strict JSON
    data = json.loads(text)
    assert data["uc2"]["whiteboard"]["rmse_z"]["thesis"] == [None, None]
    assert data["meta"]["cv"]["thesis"]["whiteboard"]["replay"]["z"] == [None, None]
    assert data["uc2"]["whiteboard"]["auto"]["thesis"]["path_error_m"] is None  # None stays None
    back = UsecaseReport.model_validate(data)
    assert math.isnan(back.uc2.whiteboard.rmse_z.thesis.mean)
    assert back.uc2.whiteboard.auto[FeatureSet.THESIS].path_error_m is None
    assert back.model_dump(mode="json") == data


def test_a_surface_block_by_name_and_a_mean_where_there_is_none() -> None:
    report = _report(MeanStd(1.0, 0.1))
    assert report.uc2.surface("chipboard") is report.uc2.chipboard
    with pytest.raises(KeyError, match="whiteboard, chipboard"):
        report.uc2.surface("granite")
    assert mean_of(MeanStd(3.0, 1.0)) == 3.0 and math.isnan(mean_of(None))
