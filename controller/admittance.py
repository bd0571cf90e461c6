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
    set measured at 125 Hz: x, y 20 kg / 150 N·s/m; z 24 kg / 700 N·s/m, above 4·k·T = 640 N·s/m
    for a 2·10⁴ N/m surface and with m/b = 34 ms above four periods (32 ms). A 25 mm/s touchdown
    on a 10 N press there peaked at 21 N and stayed within 0.5 N of 10 N from 96 ms on.
    """
    period = 1.0 / control_hz
    k = min(max((period - 0.002) / 0.006, 0.0), 1.0)
    m_t = 3.0 + 17.0 * k
    b_t = 100.0 + 50.0 * k
    m_z = 10.0 + 14.0 * k
    b_z = 400.0 + 300.0 * k
    return AdmittanceParams(mass_kg=(m_t, m_t, m_z), damping_n_s_per_m=(b_t, b_t, b_z))


class AdmittanceLimits(BaseModel):
    """The rules the validator holds admittance parameters to, each with its number."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    residual_force_n: float = Field(
        default=0.5,
        gt=0.0,
        le=50.0,
        description="force left on an axis after taring (sensor drift, imperfect gravity "
        "compensation), which the admittance turns into motion",
    )
    max_drift_speed_m_s: float = Field(
        default=0.01,
        gt=0.0,
        le=1.0,
        description="fastest the tool may drift under that residual force: b ≥ F_res / v_drift",
    )
    mass_per_payload: float = Field(
        default=1.5,
        ge=1.0,
        le=100.0,
        description="virtual mass at least this many times the tool's mass behind the flange "
        "sensor (the cell's payload), whose inertia the sensor feeds back",
    )
    time_constant_periods: float = Field(
        default=4.0,
        gt=0.0,
        le=1000.0,
        description="time constant m/b at least this many control periods",
    )


class StabilityLimits(NamedTuple):
    min_mass_kg: float
    min_tangential_mass_kg: float
    min_normal_damping_n_s_per_m: float
    min_damping_n_s_per_m: float  # every axis: F_res / v_drift
    min_time_constant_s: float  # every axis: m/b


def stability_limits(
    payload_kg: float,
    contact_stiffness_n_per_m: float,
    period_s: float,
    limits: AdmittanceLimits | None = None,
) -> StabilityLimits:
    """What a discrete admittance loop needs to stay stable in contact and in free space.

    The flange sensor feels the payload's inertia, which feeds back as a negative mass; a virtual
    mass below about 1.5× the payload rings or diverges. Against a contact of stiffness k at period
    T the normal damping needs roughly b ≥ 4·k·T. Along the surface, static friction acts like a
    damper c; the discrete loop needs m ≥ 2·c·T there. On every axis a residual force bias F_res
    drifts the tool at F_res / b, so b ≥ F_res / v_drift, and a time constant m/b of a few periods
    keeps the velocity from answering a force within one tick.
    """
    lim = limits or AdmittanceLimits()
    min_mass = lim.mass_per_payload * payload_kg
    return StabilityLimits(
        min_mass,
        max(min_mass, 2.0 * STICK_DAMPING_N_S_PER_M * period_s),
        4.0 * contact_stiffness_n_per_m * period_s,
        lim.residual_force_n / lim.max_drift_speed_m_s,
        lim.time_constant_periods * period_s,
    )


def validate_params(
    params: AdmittanceParams,
    *,
    payload_kg: float,
    contact_stiffness_n_per_m: float,
    period_s: float,
    limits: AdmittanceLimits | None = None,
) -> None:
    """Raise ConfigError with the reason (the rule and its numbers) if the parameters cannot be
    stable or would let the tool drift."""
    rules = limits or AdmittanceLimits()
    lim = stability_limits(payload_kg, contact_stiffness_n_per_m, period_s, rules)
    for axis, m, b in zip(AXES, params.mass_kg, params.damping_n_s_per_m, strict=True):
        if not (math.isfinite(m) and math.isfinite(b)) or m <= 0 or b <= 0:
            raise ConfigError(f"{axis}: mass and damping must be positive, got m={m}, b={b}")
        if m < lim.min_mass_kg:
            raise ConfigError(
                f"{axis}: virtual mass {m:g} kg is below {rules.mass_per_payload:g}× the "
                f"{payload_kg:g} kg payload beyond the flange sensor ({lim.min_mass_kg:g} kg); "
                f"the loop would be unstable"
            )
        if axis != "z" and m < lim.min_tangential_mass_kg:
            raise ConfigError(
                f"{axis}: virtual mass {m:g} kg is too light for a {period_s * 1e3:g} ms period: "
                f"a pad held by friction would start a limit cycle; need at least "
                f"{lim.min_tangential_mass_kg:g} kg (2·c·T, c = {STICK_DAMPING_N_S_PER_M:g} N·s/m)"
            )
        if b < lim.min_damping_n_s_per_m:
            raise ConfigError(
                f"{axis}: damping {b:g} N·s/m is below {lim.min_damping_n_s_per_m:g} N·s/m "
                f"(b ≥ F_res / v_drift: a residual force of {rules.residual_force_n:g} N would "
                f"drift the tool faster than {rules.max_drift_speed_m_s * 1e3:g} mm/s)"
            )
        if m / b < lim.min_time_constant_s:
            raise ConfigError(
                f"{axis}: time constant m/b = {m / b * 1e3:.3g} ms is below "
                f"{lim.min_time_constant_s * 1e3:g} ms (m/b ≥ {rules.time_constant_periods:g}·T "
                f"at a {period_s * 1e3:g} ms period): raise the mass or lower the damping"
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
        self._v = (0.0, 0.0, 0.0)  # the velocity as floats; `v` gives it as an array
        self.set_params(params)

    @property
    def v(self) -> np.ndarray:
        """The velocity (3,), m/s (a new array)."""
        return np.array(self._v)

    def set_params(self, params: AdmittanceParams) -> None:
        m = np.asarray(params.mass_kg, dtype=float)
        b = np.asarray(params.damping_n_s_per_m, dtype=float)
        if np.any(m <= 0) or np.any(b <= 0):
            raise ConfigError(f"mass and damping must be positive, got m={m}, b={b}")
        self.params = params
        self._a = np.exp(-b * self.period_s / m)
        self._g = (1.0 - self._a) / b
        # The same coefficients as floats for the tick (three axes: numpy's per-call cost exceeds
        # the arithmetic).
        self._af = tuple(self._a.tolist())
        self._gf = tuple(self._g.tolist())

    def update(self, f_delta_n: np.ndarray) -> np.ndarray:
        fx, fy, fz = f_delta_n.tolist()
        return np.array(self.update_xyz(fx, fy, fz))

    def update_xyz(self, fx: float, fy: float, fz: float) -> tuple[float, float, float]:
        """`update` on floats: F_Δ in, the velocity out (the control tick stays on floats from the
        wrench to the velocity clamp)."""
        ax, ay, az = self._af
        gx, gy, gz = self._gf
        vx, vy, vz = self._v
        v = (ax * vx + gx * fx, ay * vy + gy * fy, az * vz + gz * fz)
        self._v = v
        return v

    def reset(self, v_m_s: np.ndarray | None = None) -> None:
        if v_m_s is None:
            self._v = (0.0, 0.0, 0.0)
        else:
            vx, vy, vz = np.asarray(v_m_s, dtype=float).tolist()
            self._v = (vx, vy, vz)
