"""The use-case report on disk: report.json, report.html, report.md and the figures (PNG)."""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

from app.usecases.figures import write_figures
from app.usecases.results import SURFACES, MeanStd, Shares, UsecaseReport
from app.usecases.runner import Progress, UsecaseConfig, run_usecases


# --- text ----------------------------------------------------------------------------------------
def _ms(v: MeanStd | float | None, unit: str = "", digits: int = 2) -> str:
    if v is None:
        return "—"
    if isinstance(v, MeanStd):
        return f"{v.mean:.{digits}f} ± {v.std:.{digits}f}{unit}"
    return f"{v:.{digits}f}{unit}" if math.isfinite(v) else "—"


def _pct(v: float | None) -> str:
    """A fraction in [0, 1] as a percentage."""
    return _ms(None if v is None else v * 100, " %", 1)


def _shares(v: Shares) -> str:
    return " / ".join(_pct(x) for x in (v.posture, v.sight, v.noise))


def _tables(report: UsecaseReport) -> list[tuple[str, list[str], list[list[str]]]]:
    uc1, uc2, uc3 = report.uc1, report.uc2, report.uc3
    t1 = (
        "UC1 — expert vs naive, whiteboard (3 trials, per-cycle maxima)",
        [
            "operator",
            "max F_h,n",
            "max F_h,t",
            "ink removed",
            "ink per N·s",
            "ink left CV",
            "variance shares posture / sight / noise: F_h,n along the polish",
            "at each cycle's max",
        ],
        [
            [
                who,
                _ms(b.max_fh_n, " N"),
                _ms(b.max_fh_t, " N"),
                _pct(b.ink_removed),
                f"{b.ink_per_impulse:.2e}",
                _ms(b.ink_uniformity),
                _shares(b.variance_shares),
                _shares(b.variance_shares_max_fh_n),
            ]
            for who, b in uc1.operators().items()
        ],
    )
    t2 = (
        "UC2 — the expert on two surfaces (per-cycle maxima)",
        ["surface", "max F_h,n", "max F_env,t", "max speed", "max μ"],
        [
            [
                s,
                _ms(b.max_fh_n, " N"),
                _ms(b.max_fenv_t, " N"),
                _ms(b.max_speed, " m/s", 3),
                _ms(b.max_mu),
            ]
            for s, b in ((s, uc2.surface(s)) for s in SURFACES)
        ],
    )
    t3 = (
        "UC2 — leave-one-trial-out RMSE of F_h along z (N)",
        ["surface", "MLP thesis", "MLP nocopy", "constant", "record-and-play"],
        [
            [s] + [_ms(r.thesis), _ms(r.nocopy), _ms(r.constant), _ms(r.replay)]
            for s, r in ((s, uc2.surface(s).rmse_z) for s in SURFACES)
        ],
    )
    t4 = (
        "UC2 — autonomous polishing by the pooled model, fresh surface",
        [
            "surface",
            "features",
            "ink removed",
            "contact",
            "F_env,n",
            "expert F_env,n",
            "F_Δ,n",
            "α",
            "path error",
            "profile r",
            "cycles",
            "trips",
        ],
        [
            [
                s,
                fs.value,
                _pct(a.ink_removed),
                _pct(a.contact_fraction),
                _ms(a.fenv_n, " N"),
                _ms(a.expert_fenv_n, " N"),
                _ms(a.fdelta_n, " N", 3),
                _ms(a.alpha),
                _ms((a.path_error_m or math.nan) * 1e3, " mm", 1),
                _ms(a.profile_corr),
                str(a.cycles),
                str(a.safety_trips),
            ]
            for s in SURFACES
            for fs, a in uc2.surface(s).auto.items()
        ],
    )
    t5 = (
        "UC3 — dense arc, alone and with a person's push",
        ["features", "dense ink left alone", "with push", "push amplification", "trips"],
        [
            [
                fs.value,
                _pct(u.dense_ink_left_alone),
                _pct(u.dense_ink_left_with_intervention),
                _ms(u.push_amplification),
                str(u.safety_trips),
            ]
            for fs, u in uc3.items()
        ],
    )
    checks = (
        "What must come out",
        ["check", "kind", "result", "measured"],
        [[c.name, c.kind, "pass" if c.passed else "FAIL", c.detail] for c in report.checks],
    )
    return [t1, t2, t3, t4, t5, checks]


def _intro(report: UsecaseReport) -> list[str]:
    m = report.meta
    lines = [
        f"polishcell {m.version} (report v{m.report_version}); seed {m.seed}; "
        f"control {m.control_hz:g} Hz; "
        f"{m.trials} trials × {m.cycles} cycles; {m.epochs} training epochs; "
        f"took {m.duration_s:.0f} s.",
        f"Default feature set: {report.uc2.default_features.value}. Model α/β: "
        + "; ".join(
            f"{k.value} α = {v.alpha:.2f}, β = {v.beta:.1f} N·s/m" for k, v in m.models.items()
        )
        + ".",
    ]
    lines.append(
        "The virtual operators follow rules written in sim/operators.py (a posture profile along "
        "the circle, pressing where they see ink, about 15 % noise): these use-cases validate the "
        "pipeline on them, not how people polish."
    )
    if m.quick:
        lines.append(f"Quick run — cut: {m.cut}.")
    failed = [c.name for c in report.checks if not c.passed]
    if failed:
        lines.append(f"Not reached ({len(failed)}): " + "; ".join(failed) + ".")
    return lines


def write_markdown(report: UsecaseReport, path: Path) -> None:
    def row(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", r"\|") for c in cells) + " |"

    out = ["# polishcell use-case report", ""] + _intro(report) + [""]
    for title, head, rows in _tables(report):
        out += [f"## {title}", "", row(head), "|" + "---|" * len(head)]
        out += [row(r) for r in rows]
        out.append("")
    out += ["## Figures", ""] + [f"![{f}]({f})" for f in report.figures]
    path.write_text("\n".join(out) + "\n")


def write_html(report: UsecaseReport, path: Path) -> None:
    e = html.escape
    parts = [
        "<!doctype html><html lang='en'><head><meta charset='utf-8'>",
        "<title>polishcell use-case report</title><style>",
        "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}",
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;",
        "padding:3px 8px;text-align:left}th{background:#f3f3f3}.FAIL{color:#b00;font-weight:bold}",
        "img{max-width:100%;margin:0.5em 0}</style></head><body>",
        "<h1>polishcell use-case report</h1>",
    ]
    parts += [f"<p>{e(line)}</p>" for line in _intro(report)]
    for title, head, rows in _tables(report):
        parts.append(f"<h2>{e(title)}</h2><table><tr>")
        parts += [f"<th>{e(h)}</th>" for h in head]
        parts.append("</tr>")
        for r in rows:
            parts.append("<tr>" + "".join(f"<td class='{e(c)}'>{e(c)}</td>" for c in r) + "</tr>")
        parts.append("</table>")
    parts.append("<h2>Figures</h2>")
    parts += [
        f"<figure><img src='{e(f)}' alt='{e(f)}'><figcaption>{e(f)}</figcaption></figure>"
        for f in report.figures
    ]
    parts.append("</body></html>")
    path.write_text("\n".join(parts))


def write_report(out: Path, cfg: UsecaseConfig, progress: Progress | None = None) -> UsecaseReport:
    """Run every use-case and write the report into `out` (created). Returns what report.json
    holds: NaN there is null (`results.Real`), so the file stays strict JSON."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report, traces = run_usecases(cfg, progress)
    if progress is not None:
        progress("figures and report")
    report = report.model_copy(update={"figures": write_figures(report, traces, out)})
    data = report.model_dump(mode="json")
    (out / "report.json").write_text(json.dumps(data, indent=2, allow_nan=False))
    write_markdown(report, out / "report.md")
    write_html(report, out / "report.html")
    return report
