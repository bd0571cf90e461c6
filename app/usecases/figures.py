"""The use-case report's figures, as PNG.

They follow the thesis: 3.2a (normal force along the path, naive and expert), 3.2b (max forces
per cycle), 3.3 (an expert trial's signals), 4.1 (two surfaces), 4.2 (predicted and measured F_h,n
on a held-out trial), 4.3 (normal forces in autonomous polishing with and without a push); plus the
autonomous F_env,n along the phase against the expert's, and the ink map before and after each
autonomous run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.usecases.measures import PROFILE_BINS, demos_profile, fenv_n_profile, in_contact
from app.usecases.results import MeanStd, UsecaseReport, mean_of
from app.usecases.traces import AutoRun, Demo, Traces
from models.features import FeatureSet


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path, dpi=90, bbox_inches="tight")
    _plt().close(fig)


def fig_3_2a(naive: Demo, expert: Demo, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), sharex=True, sharey=True)
    vmax = max(float(np.max(-d.cols["fh_z"][in_contact(d.cols)])) for d in (naive, expert))
    for ax, d, title in ((axes[0], naive, "naive"), (axes[1], expert, "expert")):
        c = in_contact(d.cols)
        x, y = d.cols["pos_x"][c] * 1e3, d.cols["pos_y"][c] * 1e3
        sc = ax.scatter(x, y, c=-d.cols["fh_z"][c], s=2, cmap="viridis", vmin=0, vmax=vmax)
        ax.plot(x[0], y[0], "o", color="purple", ms=8, label="start")
        ax.plot(x[-1], y[-1], "o", color="red", ms=8, label="end")
        ax.set_title(f"{title} ({d.name})")
        ax.set_xlabel("x (mm)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (mm)")
    axes[1].legend(loc="lower right")
    fig.suptitle("normal human force along the path, whiteboard")
    fig.colorbar(sc, ax=axes, label="F_h,n (N)")
    _save(fig, path)


def _bars(ax: Any, groups: list[str], series: dict[str, list[MeanStd | None]], unit: str) -> None:
    width = 0.8 / max(len(series), 1)
    for i, (label, vals) in enumerate(series.items()):
        m = [mean_of(v) for v in vals]
        s = [v.std if v else 0.0 for v in vals]
        xs = np.arange(len(groups)) + (i - (len(series) - 1) / 2) * width
        ax.bar(xs, m, width, yerr=s, capsize=4, label=label)
    ax.set_xticks(np.arange(len(groups)), groups)
    ax.set_ylabel(unit)


def fig_3_2b(report: UsecaseReport, path: Path) -> None:
    plt = _plt()
    ops = report.uc1.operators()
    fig, ax = plt.subplots(figsize=(6, 4))
    _bars(
        ax,
        ["max tangential F_h,t", "max normal F_h,n"],
        {who: [ops[who].max_fh_t, ops[who].max_fh_n] for who in ("naive", "expert")},
        "force (N)",
    )
    ax.set_title("per-cycle max human force, whiteboard (mean ± std, all cycles of 3 trials)")
    ax.legend()
    _save(fig, path)


def fig_3_3(d: Demo, path: Path) -> None:
    from models.cycles import cycle_index, unwrapped_angle

    plt = _plt()
    cols = d.cols
    c = in_contact(cols)
    idx = np.flatnonzero(c)
    sl = slice(idx[0], idx[-1] + 1)
    t = cols["t_s"][sl] - cols["t_s"][sl][0]
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    rows = [
        ("position (m)", "pos"),
        ("velocity (m/s)", "vel"),
        ("F_env (N)", "fenv"),
        ("F_h (N)", "fh"),
    ]
    for ax, (label, key) in zip(axes, rows, strict=False):
        for axis in "xyz":
            ax.plot(t, cols[f"{key}_{axis}"][sl], lw=0.8, label=axis)
        ax.set_ylabel(label)
        ax.legend(loc="upper right", ncol=3, fontsize=8)
    axes[4].plot(t, cols["mu"][sl], lw=0.8, color="k")
    axes[4].set_ylabel("μ")
    axes[4].set_xlabel("time from first contact (s)")
    cyc = cycle_index(unwrapped_angle(cols["pos_x"][sl], cols["pos_y"][sl], d.circle.center_xy))
    edges = t[np.flatnonzero(np.diff(cyc)) + 1]
    for ax in axes:
        for e in [t[0], *edges, t[-1]]:
            ax.axvline(e, ls="--", color="grey", lw=0.7)
    axes[0].set_title(f"expert on whiteboard ({d.name}); dashed: cycle boundaries")
    _save(fig, path)


def fig_4_1(report: UsecaseReport, path: Path) -> None:
    plt = _plt()
    wb, cb = report.uc2.whiteboard, report.uc2.chipboard
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.8))
    panels = [
        ("max F_h,n (N)", wb.max_fh_n, cb.max_fh_n),
        ("max F_env,t (N)", wb.max_fenv_t, cb.max_fenv_t),
        ("max tangential speed (m/s)", wb.max_speed, cb.max_speed),
        ("max μ", wb.max_mu, cb.max_mu),
    ]
    for ax, (label, on_wb, on_cb) in zip(axes, panels, strict=True):
        _bars(ax, ["whiteboard", "chipboard"], {"expert": [on_wb, on_cb]}, label)
    fig.suptitle("expert, per-cycle maxima (mean ± std, all cycles of 3 trials per surface)")
    _save(fig, path)


def fig_4_2(tr: Traces, demos: list[Demo], path: Path, features: FeatureSet) -> None:
    plt = _plt()
    preds = tr.cv_predictions.get(features, [])
    surface_of = {d.name: d.surface for d in demos}
    picked = []
    for s in ("whiteboard", "chipboard"):
        for run_id, meas, pred in preds:
            if surface_of.get(run_id) == s:
                picked.append((s, run_id, meas, pred))
                break
    fig, axes = plt.subplots(len(picked), 1, figsize=(9, 3.2 * max(len(picked), 1)), squeeze=False)
    for ax, (s, run_id, meas, pred) in zip(axes[:, 0], picked, strict=True):
        t = np.arange(len(meas)) / tr.cv_rate_hz
        ax.plot(t, -meas[:, 2], lw=0.9, label="measured F_h,n")
        ax.plot(t, -pred[:, 2], lw=0.9, label=f"predicted F̂_h,n ({features})")
        ax.set_title(f"{s}: held-out trial {run_id}")
        ax.set_ylabel("N")
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time in contact (s)")
    _save(fig, path)


def fig_4_3(alone: AutoRun, pushed: AutoRun, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for run, color, label in ((alone, "tab:blue", "alone"), (pushed, "tab:red", "with push")):
        cols = run.cols
        t = cols["t_s"] - cols["t_s"][0]
        for ax, key, name in (
            (axes[0], "fh_z", "F_h,n (person)"),
            (axes[1], "fenv_z", "F_env,n"),
            (axes[2], "fdelta_z", "F_Δ,n (admittance input)"),
        ):
            ax.plot(t, -cols[key], lw=0.7, color=color, label=label)
            ax.set_ylabel(f"{name} (N)")
    axes[0].legend(loc="upper right")
    axes[2].set_xlabel("time in autonomous mode (s)")
    axes[0].set_title(f"autonomous polishing of a whiteboard with a dense arc ({alone.features})")
    _save(fig, path)


def fig_ink(run: AutoRun, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.4))
    vmax = float(run.ink_before.max()) or 1.0
    n = run.ink_before.shape[0]
    half = n / 2.0  # mm, 1 mm cells
    for ax, grid, title in ((axes[0], run.ink_before, "before"), (axes[1], run.ink_after, "after")):
        im = ax.imshow(
            grid, origin="lower", cmap="Greys", vmin=0, vmax=vmax, extent=(-half, half, -half, half)
        )
        ax.set_xlim(-130, 130)
        ax.set_ylim(-130, 130)
        ax.set_title(f"{title}")
        ax.set_xlabel("x (mm)")
    fig.colorbar(im, ax=axes, label="ink (µm)")
    removed = run.meta["ink_removed"] * 100
    fig.suptitle(f"{run.name}: {removed:.1f} % of the ink removed")
    _save(fig, path)


def fig_profile(report: UsecaseReport, tr: Traces, path: Path) -> None:
    """F_env,n by phase: the expert's demonstrations (mean of trials) and each autonomous run."""
    from app.usecases.results import FEATURE_SETS, SURFACES

    plt = _plt()
    fig, axes = plt.subplots(1, len(SURFACES), figsize=(11, 4.2), sharey=True)
    deg = (np.arange(PROFILE_BINS) + 0.5) * 360.0 / PROFILE_BINS
    autos = {a.name: a for a in tr.autos}
    for ax, s in zip(axes, SURFACES, strict=True):
        experts = [d for d in tr.demos if d.operator == "expert" and d.surface == s]
        ax.plot(deg, demos_profile(experts), "k-", lw=2, label="expert (demonstrations)")
        for fs in FEATURE_SETS:
            run = autos.get(f"uc2-{s}-{fs.value}")
            if run is None:
                continue
            r = report.uc2.surface(s).auto[fs].profile_corr
            label = f"autonomous, {fs.value} (r = {r:.2f})" if r is not None else fs.value
            ax.plot(deg, fenv_n_profile(run.cols, run.circle, polish_only=True), label=label)
        ax.set_title(s)
        ax.set_xlabel("phase along the circle (°)")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("F_env,n (N)")
    fig.suptitle("pressing force along the phase: autonomous against the expert")
    _save(fig, path)


def write_figures(report: UsecaseReport, tr: Traces, out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    by = {d.name: d for d in tr.demos}
    fig_3_2a(by["naive-whiteboard-1"], by["expert-whiteboard-1"], out / "fig3_2a.png")
    fig_3_2b(report, out / "fig3_2b.png")
    fig_3_3(by["expert-whiteboard-1"], out / "fig3_3.png")
    fig_4_1(report, out / "fig4_1.png")
    experts = [d for d in tr.demos if d.operator == "expert"]
    fig_4_2(tr, experts, out / "fig4_2.png", FeatureSet.THESIS)
    fig_4_2(tr, experts, out / "fig4_2_nocopy.png", FeatureSet.NOCOPY)
    autos = {a.name: a for a in tr.autos}
    default = report.uc2.default_features
    fig_4_3(autos[f"uc3-alone-{default}"], autos[f"uc3-push-{default}"], out / "fig4_3.png")
    other = FeatureSet.THESIS if default is FeatureSet.NOCOPY else FeatureSet.NOCOPY
    fig_4_3(autos[f"uc3-alone-{other}"], autos[f"uc3-push-{other}"], out / f"fig4_3_{other}.png")
    fig_profile(report, tr, out / "fig_profile.png")
    names = [
        "fig_profile",
        "fig3_2a",
        "fig3_2b",
        "fig3_3",
        "fig4_1",
        "fig4_2",
        "fig4_2_nocopy",
        "fig4_3",
        f"fig4_3_{other}",
    ]
    for a in tr.autos:
        fig_ink(a, out / f"ink_{a.name}.png")
        names.append(f"ink_{a.name}")
    return [f"{n}.png" for n in names]
