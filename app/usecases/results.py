"""The use-case report as typed records; report.json is `UsecaseReport.model_dump(mode="json")`.

A mean ± std is a `MeanStd`, the pair `[mean, std]` in JSON. A float that is not finite (a fold that
diverged, a run that never crossed the dense arc) stays NaN in memory and is null in JSON, so
report.json is strict JSON and reads back into the same records.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, NamedTuple

from pydantic import BaseModel, BeforeValidator, ConfigDict, PlainSerializer

from models.features import FeatureSet

REPORT_VERSION = 3  # 3: per-surface baselines, profile_corr, the operators' variance shares
SURFACES = ("whiteboard", "chipboard")  # one UC2 block each
FEATURE_SETS = (FeatureSet.THESIS, FeatureSet.NOCOPY)  # one model each, in every use-case


def _nan_for_null(value: object) -> object:
    return math.nan if value is None else value


def _null_for_nan(value: float) -> float | None:
    return value if math.isfinite(value) else None


# NaN in memory, null in JSON.
Real = Annotated[
    float,
    BeforeValidator(_nan_for_null),
    PlainSerializer(_null_for_nan, return_type=float | None, when_used="json"),
]


class MeanStd(NamedTuple):
    """Mean ± std of a quantity (in JSON the pair `[mean, std]`)."""

    mean: Real
    std: Real


def mean_of(v: MeanStd | None) -> float:
    """The mean, NaN where there is no value."""
    return v.mean if v is not None else math.nan


class _Record(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Shares(_Record):
    """Fractions of the variance of an operator's press owed to each of their habits (sum 1)."""

    posture: Real
    sight: Real
    noise: Real


class OperatorBlock(_Record):
    """UC1, one operator on whiteboard over all trials: per-cycle maxima (N) and the ink, and the
    variance shares of their habits in F_h,n along the polish phase (`variance_shares`) and in
    each cycle's max F_h,n (`variance_shares_max_fh_n`)."""

    max_fh_n: MeanStd | None
    max_fh_t: MeanStd | None
    ink_removed: Real  # mean fraction removed per trial
    ink_per_impulse: Real  # fraction removed per N·s of F_env,n in contact
    ink_uniformity: Real  # coefficient of variation of the ink left along the line
    variance_shares: Shares
    variance_shares_max_fh_n: Shares


class UC1(_Record):
    expert: OperatorBlock
    naive: OperatorBlock

    def operators(self) -> dict[str, OperatorBlock]:
        return {"expert": self.expert, "naive": self.naive}


class RmseZ(_Record):
    """Leave-one-trial-out RMSE of F_h along z (N), mean ± std over the surface's folds."""

    thesis: MeanStd  # the MLP on the thesis's features
    nocopy: MeanStd  # the MLP on the nocopy features
    constant: MeanStd
    replay: MeanStd


class AutoMeasures(_Record):
    """One autonomous run by a pooled model on a freshly marked surface."""

    ink_removed: Real
    contact_fraction: Real  # from touchdown to the retract
    fenv_n: MeanStd | None  # pressing force while polishing in contact (N)
    expert_fenv_n: MeanStd | None  # the expert's on the same surface (N)
    fdelta_n: MeanStd | None  # normal admittance input while polishing (N)
    alpha: Real  # the model's loop gain ∂F̂_h,n/∂F_env,n
    path_error_m: Real | None  # mean distance from the circle while polishing
    # Pearson r of F_env,n by phase (36 bins) against the demonstrations' mean on the surface
    profile_corr: Real | None
    cycles: int
    safety_trips: int


class SurfaceBlock(_Record):
    """UC2, the expert on one surface: per-cycle maxima, open-loop RMSE, autonomous runs."""

    max_fh_n: MeanStd | None
    max_fenv_t: MeanStd | None
    max_speed: MeanStd | None
    max_mu: MeanStd | None
    rmse_z: RmseZ
    auto: dict[FeatureSet, AutoMeasures]


class UC2(_Record):
    default_features: FeatureSet
    whiteboard: SurfaceBlock
    chipboard: SurfaceBlock

    def surface(self, name: str) -> SurfaceBlock:
        if name not in SURFACES:
            raise KeyError(f"the report has UC2 blocks for {', '.join(SURFACES)}, not {name!r}")
        block: SurfaceBlock = getattr(self, name)
        return block


class UC3Block(_Record):
    """UC3, one model on a whiteboard with a dense arc: alone and with a person's push."""

    dense_ink_left_alone: Real | None
    dense_ink_left_with_intervention: Real | None
    push_amplification: Real | None  # extra F_env,n over the arc per newton of push
    safety_trips: int


class AxesRmse(_Record):
    x: MeanStd
    y: MeanStd
    z: MeanStd


class PredictorsRmse(_Record):
    """Cross-validation on one surface: RMSE of F_h (N) per predictor and axis."""

    mlp: AxesRmse
    constant: AxesRmse
    replay: AxesRmse


class LoopGains(_Record):
    """A pooled model's α and β (N·s/m) and its inputs."""

    alpha: Real
    beta: Real
    features: list[str]


class ReportMeta(_Record):
    report_version: int = REPORT_VERSION
    quick: bool
    cut: str  # what a quick run leaves out
    seed: int
    control_hz: Real
    duration_s: Real
    version: str
    epochs: int
    trials: int
    cycles: int
    push_n: Real
    dense_arc_deg: tuple[Real, Real]
    cv: dict[FeatureSet, dict[str, PredictorsRmse]]  # per feature set, per surface
    timed_out_runs: list[str]  # autonomous runs stopped at three times the expert's time
    models: dict[FeatureSet, LoopGains]


class Check(_Record):
    """One expected relation, computed from the report."""

    name: str
    kind: Literal["sign", "result"]
    passed: bool
    detail: str  # the figures compared


class UsecaseReport(_Record):
    uc1: UC1
    uc2: UC2
    uc3: dict[FeatureSet, UC3Block]
    meta: ReportMeta
    checks: list[Check] = []
    figures: list[str] = []  # PNG file names beside report.json
