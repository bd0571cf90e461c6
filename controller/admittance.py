"""Per-axis admittance 1/(m s + b), discretised exactly by a zero-order hold.

    v ← a·v + (1 − a)/b · F_Δ,   a = exp(−b·T/m)

Steady velocity F/b, time constant m/b. Parameters may change at run time: the velocity state is
kept, so the commanded velocity does not jump.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.errors import ConfigError

AXES = ("x", "y", "z")


class AdmittanceParams(BaseModel):
    """Virtual mass (kg) and damping (N·s/m) per Cartesian axis, world frame."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass_kg: tuple[float, float, float] = Field(default=(3.0, 3.0, 10.0))
    damping_n_s_per_m: tuple[float, float, float] = Field(default=(100.0, 100.0, 400.0))


# A pad stuck on the surface by friction acts on the tangential axes like a damper of about this
# much (measured in the simulated cell: with m = 3 kg the tangential loop held at 500 Hz and broke
# into a friction limit cycle at 125 Hz, F_int,x std 13 N; 20–30 kg held at 125 Hz).
STICK_DAMPING_N_S_PER_M = 750.0


def defaults_for_rate(control_hz: float) -> AdmittanceParams:
    """Default parameters that hold in contact at a control rate.

    At 500 Hz and above: x, y m = 3 kg, b = 100 N·s/m; z m = 10 kg, b = 400 N·s/m. Slower loops need
    heavier tangential axes and more normal damping; these grow linearly with the period up to the
    set measured to settle a 10 N touchdown at 125 Hz (x, y 20 kg / 150 N·s/m, z 10 kg / 1000).
    """
    period = 1.0 / control_hz
    k = min(max((period - 0.002) / 0.006, 0.0), 1.0)
    m_t = 3.0 + 17.0 * k
    b_t = 100.0 + 50.0 * k
    b_z = 400.0 + 600.0 * k
    return AdmittanceParams(mass_kg=(m_t, m_t, 10.0), damping_n_s_per_m=(b_t, b_t, b_z))


class StabilityLimits(NamedTuple):
    min_mass_kg: float
    min_tangential_mass_kg: float
    min_normal_damping_n_s_per_m: float


def stability_limits(
    payload_kg: float, contact_stiffness_n_per_m: float, period_s: float
) -> StabilityLimits:
    """What a discrete admittance loop needs to stay stable in contact and in free space.

    The flange sensor feels the payload's inertia, which feeds back as a negative mass; a virtual
    mass below about 1.5× the payload rings or diverges. Against a contact of stiffness k at period
    T the normal damping needs roughly b ≥ 4·k·T. Along the surface, static friction acts like a
    damper c; the discrete loop needs m ≥ 2·c·T there.
    """
    return StabilityLimits(
        1.5 * payload_kg,
        max(1.5 * payload_kg, 2.0 * STICK_DAMPING_N_S_PER_M * period_s),
        4.0 * contact_stiffness_n_per_m * period_s,
    )


def validate_params(
    params: AdmittanceParams,
    *,
    payload_kg: float,
    contact_stiffness_n_per_m: float,
    period_s: float,
) -> None:
    """Raise ConfigError with the reason if the parameters cannot be stable."""
    lim = stability_limits(payload_kg, contact_stiffness_n_per_m, period_s)
    for axis, m, b in zip(AXES, params.mass_kg, params.damping_n_s_per_m, strict=True):
        if not (math.isfinite(m) and math.isfinite(b)) or m <= 0 or b <= 0:
            raise ConfigError(f"{axis}: mass and damping must be positive, got m={m}, b={b}")
        if m < lim.min_mass_kg:
            raise ConfigError(
                f"{axis}: virtual mass {m:g} kg is below 1.5× the {payload_kg:g} kg payload beyond "
                f"the flange sensor ({lim.min_mass_kg:g} kg); the loop would be unstable"
            )
        if axis != "z" and m < lim.min_tangential_mass_kg:
            raise ConfigError(
                f"{axis}: virtual mass {m:g} kg is too light for a {period_s * 1e3:g} ms period: "
                f"a pad held by friction would start a limit cycle; need at least "
                f"{lim.min_tangential_mass_kg:g} kg (2·c·T, c = {STICK_DAMPING_N_S_PER_M:g} N·s/m)"
            )
    bz = params.damping_n_s_per_m[2]
    if bz < lim.min_normal_damping_n_s_per_m:
        raise ConfigError(
            f"z: damping {bz:g} N·s/m is too low for contact stiffness "
            f"{contact_stiffness_n_per_m:g} N/m at a {period_s * 1e3:g} ms period; "
            f"need at least {lim.min_normal_damping_n_s_per_m:g} N·s/m (4·k·T)"
        )


class Admittance:
    """The discrete admittance filter; `update` takes F_Δ (3,) and returns the velocity (3,)."""

    def __init__(self, params: AdmittanceParams, period_s: float) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ConfigError(f"control period must be positive, got {period_s}")
        self.period_s = period_s
        self.v = np.zeros(3)
        self.set_params(params)

    def set_params(self, params: AdmittanceParams) -> None:
        m = np.asarray(params.mass_kg, dtype=float)
        b = np.asarray(params.damping_n_s_per_m, dtype=float)
        if np.any(m <= 0) or np.any(b <= 0):
            raise ConfigError(f"mass and damping must be positive, got m={m}, b={b}")
        self.params = params
        self._a = np.exp(-b * self.period_s / m)
        self._g = (1.0 - self._a) / b

    def update(self, f_delta_n: np.ndarray) -> np.ndarray:
        self.v = self._a * self.v + self._g * f_delta_n
        return self.v

    def reset(self, v_m_s: np.ndarray | None = None) -> None:
        self.v = np.zeros(3) if v_m_s is None else np.array(v_m_s, dtype=float)
