"""The relations the use-case report is expected to show, each computed from the report."""

from __future__ import annotations

import math
from typing import Literal

from app.usecases.results import SURFACES, Check, MeanStd, UsecaseReport, mean_of


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:.3f}"


def checks(report: UsecaseReport) -> list[Check]:
    """The relations the issue asks for, each computed from the report."""
    out: list[Check] = []

    def add(name: str, kind: Literal["sign", "result"], ok: bool, detail: str) -> None:
        out.append(Check(name=name, kind=kind, passed=bool(ok), detail=detail))

    uc1, uc2, uc3 = report.uc1, report.uc2, report.uc3
    for key, expert, naive in (
        ("max_fh_n", uc1.expert.max_fh_n, uc1.naive.max_fh_n),
        ("max_fh_t", uc1.expert.max_fh_t, uc1.naive.max_fh_t),
    ):
        e, n = mean_of(expert), mean_of(naive)
        add(f"expert {key} below naive", "sign", e < n, f"{e:.2f} N vs {n:.2f} N")
    wb, cb = uc2.whiteboard, uc2.chipboard
    add(
        "chipboard max F_h,n above whiteboard",
        "sign",
        mean_of(cb.max_fh_n) > mean_of(wb.max_fh_n),
        f"{mean_of(cb.max_fh_n):.2f} N vs {mean_of(wb.max_fh_n):.2f} N",
    )
    add(
        "whiteboard max μ above chipboard",
        "sign",
        mean_of(wb.max_mu) > mean_of(cb.max_mu),
        f"{mean_of(wb.max_mu):.2f} vs {mean_of(cb.max_mu):.2f}",
    )
    for s in SURFACES:
        r = uc2.surface(s).rmse_z
        t = r.thesis.mean
        add(
            f"{s}: thesis-feature RMSE z below both baselines",
            "result",
            t < r.constant.mean and t < r.replay.mean,
            f"{t:.2f} N vs constant {r.constant.mean:.2f} N, replay {r.replay.mean:.2f} N",
        )
    for s in SURFACES:
        r = uc2.surface(s).rmse_z
        for name, v in (("replay", r.replay.mean), ("nocopy", r.nocopy.mean)):
            add(
                f"{s}: {name} RMSE z at most 0.85 × constant",
                "result",
                v <= 0.85 * r.constant.mean,
                f"{v:.2f} N vs {r.constant.mean:.2f} N ({v / r.constant.mean:.2f}×)",
            )
    d = uc2.default_features
    for s in SURFACES:
        a = uc2.surface(s).auto[d]
        pc = a.profile_corr
        add(
            f"{s} ({d}): F_env,n along the phase follows the expert's (r ≥ 0.7)",
            "result",
            pc is not None and math.isfinite(pc) and pc >= 0.7,
            f"r = {_fmt(pc)}",
        )
        f, ref = mean_of(a.fenv_n), mean_of(a.expert_fenv_n)
        fd = a.fdelta_n or MeanStd(math.nan, math.nan)
        add(
            f"{s} ({d}): contact ≥ 95 %",
            "result",
            a.contact_fraction >= 0.95,
            f"{a.contact_fraction * 100:.1f} %",
        )
        add(
            f"{s} ({d}): pressing within 20 % of the expert's",
            "result",
            abs(f - ref) <= 0.2 * ref,
            f"{f:.2f} N vs {ref:.2f} N",
        )
        add(
            f"{s} ({d}): |mean F_Δ,n| ≤ 0.3 N, std ≤ 1 N",
            "result",
            abs(fd.mean) <= 0.3 and fd.std <= 1.0,
            f"{fd.mean:+.3f} ± {fd.std:.3f} N",
        )
        add(
            f"{s} ({d}): ≥ 90 % of the ink removed",
            "result",
            a.ink_removed >= 0.9,
            f"{a.ink_removed * 100:.1f} %",
        )
        add(
            f"{s} ({d}): no safety trip",
            "result",
            a.safety_trips == 0,
            f"{a.safety_trips} trips",
        )
    fa, fw = mean_of(wb.auto[d].fenv_n), mean_of(cb.auto[d].fenv_n)
    add(
        f"chipboard pressed harder than whiteboard by the same {d} model",
        "result",
        fa < fw,
        f"{fw:.2f} N vs {fa:.2f} N",
    )
    u = uc3[d]
    left_a, left_p = u.dense_ink_left_alone, u.dense_ink_left_with_intervention
    amp = u.push_amplification
    add(
        f"UC3 ({d}): the push leaves less ink in the dense arc",
        "result",
        left_a is not None and left_p is not None and left_p < left_a,
        f"{_fmt(left_p)} left with the push vs {_fmt(left_a)} alone",
    )
    add(
        f"UC3 ({d}): push amplification in [0.8, 1.25]",
        "result",
        amp is not None and 0.8 <= amp <= 1.25,
        _fmt(amp),
    )
    add(f"UC3 ({d}): no safety trip", "result", u.safety_trips == 0, f"{u.safety_trips} trips")
    return out
