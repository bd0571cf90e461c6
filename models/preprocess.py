"""From a recorded run to training samples: the contact interval, outliers, resampling.

Inputs are taken as the control loop computed them live (the recorded F_env, μ and velocities went
through the loop's own causal filter), so a model never sees in the loop what it was not trained
on. Targets (F_h) and statistics may use zero-phase filtering. Resampling to the training rate picks
every k-th input sample (the inputs are already band-limited by the live filter, and a pointwise
regression has no use for the samples between) and low-passes the targets before decimating.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.errors import ConfigError
from controller.wrench import butterworth2
from models.cycles import unwrapped_angle
from models.errors import DataError
from models.geometry import WorkpieceCircle


def hampel(x: np.ndarray, half_window: int = 5, n_sigmas: float = 4.0) -> np.ndarray:
    """Replace samples further than n_sigmas robust deviations from their window's median."""
    x = np.asarray(x, dtype=float)
    n = x.size
    if n == 0:
        return x.copy()
    k = 1.4826  # MAD → σ for a normal distribution
    pad = np.pad(x, half_window, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * half_window + 1)
    med = np.median(windows, axis=1)
    mad = k * np.median(np.abs(windows - med[:, None]), axis=1)
    out = x.copy()
    bad = np.abs(x - med) > n_sigmas * np.maximum(mad, 1e-9)
    out[bad] = med[bad]
    return out


def butter2_zero_phase(x: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """Second-order Butterworth forward and backward (zero phase), edges padded by reflection."""
    try:
        b0, b1, b2, a1, a2 = butterworth2(cutoff_hz, 1.0 / rate_hz)  # the loop's own filter design
    except ConfigError as exc:
        raise DataError(str(exc)) from None

    def run(v: np.ndarray) -> np.ndarray:
        y = np.empty_like(v)
        z1 = (1 - b0) * v[0]
        z2 = (b2 - a2) * v[0]
        for i, xi in enumerate(v):
            yi = b0 * xi + z1
            z1 = b1 * xi - a1 * yi + z2
            z2 = b2 * xi - a2 * yi
            y[i] = yi
        return y

    x = np.asarray(x, dtype=float)
    if x.size < 8:
        return x.copy()
    pad = min(x.size - 1, int(3 * rate_hz / cutoff_hz))
    ext = np.concatenate([2 * x[0] - x[pad:0:-1], x, 2 * x[-1] - x[-2 : -pad - 2 : -1]])
    y = run(run(ext)[::-1])[::-1]
    return y[pad : pad + x.size]


@dataclass(frozen=True)
class Trial:
    """One demonstration's contact interval at the training rate."""

    run_id: str
    surface: str
    rate_hz: float
    t_s: np.ndarray  # (n,)
    pos_rel_m: np.ndarray  # (n, 3) relative to the first contact point
    vel_m_s: np.ndarray  # (n, 3)
    f_env_n: np.ndarray  # (n, 3) as the loop computed it (causal)
    mu: np.ndarray  # (n,)
    phase_rad: np.ndarray  # (n,) unwrapped angle about the circle centre, 0 at first contact
    f_h_n: np.ndarray  # (n, 3) target: outliers removed, zero-phase low-passed
    first_contact_wp_m: tuple[float, float, float]
    circle: WorkpieceCircle

    def __len__(self) -> int:
        return int(self.t_s.size)


def trial_from_columns(
    cols: dict[str, np.ndarray],
    meta: dict,
    run_id: str,
    rate_hz: float = 125.0,
) -> Trial:
    """Cut the contact interval of a recorded demonstration and bring it to `rate_hz`."""
    src_rate = float(meta.get("sample_rate_hz") or meta.get("control_hz") or 0.0)
    if src_rate <= 0:
        raise DataError(f"run {run_id}: metadata has no sample rate")
    step = src_rate / rate_hz
    if step < 1 - 1e-9:
        raise DataError(
            f"run {run_id}: recorded at {src_rate:g} Hz, below the training rate {rate_hz:g} Hz"
        )
    whole = abs(step - round(step)) <= 1e-6
    step_i = max(1, int(round(step)))
    contact = np.asarray(cols["in_contact"], dtype=bool)
    idx = np.flatnonzero(contact)
    if idx.size < 10 * step_i:
        raise DataError(f"run {run_id}: fewer than {10 * step_i} samples in contact")
    sl = slice(int(idx[0]), int(idx[-1]) + 1)
    circle = WorkpieceCircle.from_meta(meta, f"run {run_id}")
    first = cols["pos_x"][sl][0], cols["pos_y"][sl][0], cols["pos_z"][sl][0]
    pos = np.stack([cols["pos_x"][sl], cols["pos_y"][sl], cols["pos_z"][sl]], axis=1)
    rel = pos - np.array(first)
    vel = np.stack([cols["vel_x"][sl], cols["vel_y"][sl], cols["vel_z"][sl]], axis=1)
    fenv = np.stack([cols["fenv_x"][sl], cols["fenv_y"][sl], cols["fenv_z"][sl]], axis=1)
    mu = np.asarray(cols["mu"][sl], dtype=float)
    fh = np.stack([cols["fh_x"][sl], cols["fh_y"][sl], cols["fh_z"][sl]], axis=1)
    # Targets: spikes out (Hampel), then a zero-phase anti-alias low-pass before decimation.
    cutoff = 0.4 * rate_hz / 2
    fh = np.stack(
        [butter2_zero_phase(hampel(fh[:, i]), cutoff, src_rate) for i in range(3)], axis=1
    )
    phase = circle.direction * unwrapped_angle(pos[:, 0], pos[:, 1], circle.center_xy)
    t = np.asarray(cols["t_s"][sl], dtype=float)
    if whole:
        pick = slice(0, None, step_i)

        def at(a: np.ndarray) -> np.ndarray:
            return a[pick]

        t_out = t[pick]
    else:
        # A rate that is not a whole multiple: sample every series on the training grid.
        t_out = np.arange(t[0], t[-1] + 1e-9, 1.0 / rate_hz)

        def at(a: np.ndarray) -> np.ndarray:
            if a.ndim == 1:
                return np.interp(t_out, t, a)
            return np.stack([np.interp(t_out, t, a[:, i]) for i in range(a.shape[1])], axis=1)

    return Trial(
        run_id=run_id,
        surface=str(meta.get("surface", "unknown")),
        rate_hz=rate_hz,
        t_s=t_out,
        pos_rel_m=at(rel),
        vel_m_s=at(vel),
        f_env_n=at(fenv),
        mu=at(mu),
        phase_rad=at(phase),
        f_h_n=at(fh),
        first_contact_wp_m=(float(first[0]), float(first[1]), float(first[2])),
        circle=circle,
    )
