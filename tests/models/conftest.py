"""Synthetic trials with a known force law, and recorded expert demonstrations (module-scoped)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.geometry import WorkpieceCircle
from models.preprocess import Trial


def synthetic_trial(
    run_id: str,
    surface: str,
    rng: np.random.Generator,
    n: int = 2500,
    noise_n: float = 0.2,
    slope: float = 0.0,
) -> Trial:
    """A circular trial whose F_h follows a smooth known law of the inputs (plus noise)."""
    t = np.arange(n) / 125.0
    # A hand's speed varies: the angular speed wanders ±40 % around a 6 s cycle.
    omega = 2 * math.pi / 6.0 * (1 + 0.4 * np.sin(2 * np.pi * 0.37 * t + rng.uniform(0, 6)))
    phase = np.concatenate([[0.0], np.cumsum(omega[1:] * np.diff(t))])
    r = 0.1 + 0.003 * rng.standard_normal()
    pos = np.stack([r * np.cos(phase) - r, r * np.sin(phase), -0.0002 * np.ones(n)], axis=1)
    vel = np.gradient(pos, t, axis=0)
    # A press that wanders independently of where the tool is (not a function of the phase).
    wander = sum(
        rng.uniform(0.5, 1.5) * np.sin(2 * np.pi * rng.uniform(0.05, 0.7) * t + rng.uniform(0, 6))
        for _ in range(4)
    )
    press = 10.0 + 1.0 * rng.standard_normal() + 1.5 * wander
    # Friction magnitude independent of the press, so that F_env,n and F_env,t are not collinear.
    f_t = 8.0 * (1 + 0.3 * np.sin(7 * phase + rng.uniform(0, 6)))
    f_env = np.stack([-f_t * np.sin(phase), f_t * np.cos(phase), -press], 1)
    mu = np.hypot(f_env[:, 0], f_env[:, 1]) / press
    law = np.stack(
        [
            30.0 * vel[:, 0] + 0.9 * f_env[:, 0],
            30.0 * vel[:, 1] + 0.9 * f_env[:, 1],
            slope * f_env[:, 2] - 2.0 * np.cos(phase) - (1 - slope) * 10.0,
        ],
        axis=1,
    )
    target = law + noise_n * rng.standard_normal(law.shape)
    return Trial(
        run_id=run_id,
        surface=surface,
        rate_hz=125.0,
        t_s=t,
        pos_rel_m=pos,
        vel_m_s=vel,
        f_env_n=f_env,
        mu=mu,
        phase_rad=phase,
        f_h_n=target,
        first_contact_wp_m=(0.1, 0.0, 0.0),
        circle=WorkpieceCircle((0.0, 0.0, 0.0), 0.1, 1),
    )


@pytest.fixture(scope="session")
def synthetic_trials() -> list[Trial]:
    rng = np.random.default_rng(7)
    return [synthetic_trial(f"s{i}", "whiteboard" if i < 3 else "chipboard", rng) for i in range(6)]


@pytest.fixture(scope="session")
def expert_runs(tmp_path_factory: pytest.TempPathFactory) -> list:
    """Six recorded expert demonstrations (3 whiteboard, 3 chipboard), 3 cycles each."""
    from app.assembly import assemble
    from app.usecases.headless import run_demonstration
    from app.usecases.runfile import read_run, write_run

    out = tmp_path_factory.mktemp("runs")
    runs = []
    for surface in ("whiteboard", "chipboard"):
        for seed in (1, 2, 3):
            rows, meta = run_demonstration(assemble(surface, seed=seed), "expert", 3, seed)
            path = write_run(out / f"{surface}_{seed}.parquet", rows, meta)
            cols, meta2 = read_run(path)
            runs.append((path.stem, cols, meta2, path))
    return runs
