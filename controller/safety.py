"""Safety checked every tick: force, velocity, workspace, travel below contact, sensor watchdogs,
NaN, and an e-stop latch. A trip latches until an explicit reset; every trip is an event."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from controller.cell import CellReading


class SafetyLimits(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    max_force_n: float = Field(
        default=80.0, gt=0.0, le=500.0, description="|F_h|, |F_int|, |F_env|"
    )
    max_speed_m_s: float = Field(default=0.2, gt=0.0, le=1.0, description="commanded TCP speed")
    overspeed_factor: float = Field(default=1.5, ge=1.0, le=5.0, description="measured/limit trip")
    workspace_min_m: tuple[float, float, float] = (0.2, -0.15, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.7, 0.35, 0.35)
    max_travel_below_contact_m: float = Field(default=0.004, gt=0.0, le=0.05)
    watchdog_periods: float = Field(default=5.0, ge=1.5, le=100.0, description="missed samples")
    backoff_m: float = Field(default=0.005, ge=0.0, le=0.05)
    backoff_speed_m_s: float = Field(default=0.02, gt=0.0, le=0.1)

    @model_validator(mode="after")
    def _box(self) -> SafetyLimits:
        for lo, hi in zip(self.workspace_min_m, self.workspace_max_m, strict=True):
            if not lo < hi:
                raise ValueError(f"workspace_min_m {self.workspace_min_m} must be below max")
        return self


class TripReason(enum.Enum):
    FORCE = "force_limit"
    OVERSPEED = "overspeed"
    WORKSPACE = "workspace"
    TRAVEL_BELOW_CONTACT = "travel_below_contact"
    WATCHDOG = "sensor_watchdog"
    NAN = "nan"
    ESTOP = "estop"
    CELL = "cell_error"
    CONTROL = "control_error"  # an unexpected error inside a control tick


@dataclass(frozen=True)
class SafetyEvent:
    t_s: float
    reason: TripReason
    detail: str
    backoff: bool


class SafetyMonitor:
    def __init__(self, limits: SafetyLimits, handle_rate_hz: float, flange_rate_hz: float) -> None:
        self.limits = limits
        self._rates = {"handle": handle_rate_hz, "flange": flange_rate_hz}
        self._last_seq = {"handle": -1, "flange": -1}
        self._last_new_t = {"handle": math.nan, "flange": math.nan}
        self._seq_h = -1
        self._seq_f = -1
        self._stale_after = -math.inf
        self.tripped: SafetyEvent | None = None
        self.events: list[SafetyEvent] = []

    def set_limits(self, limits: SafetyLimits) -> None:
        self.limits = limits

    @property
    def latched(self) -> bool:
        return self.tripped is not None

    def trip(
        self, t_s: float, reason: TripReason, detail: str, backoff: bool = False
    ) -> SafetyEvent:
        event = SafetyEvent(t_s, reason, detail, backoff)
        self.events.append(event)
        if self.tripped is None:
            self.tripped = event
        return event

    def reset(self) -> None:
        self.tripped = None
        # Sensors are judged afresh after a reset.
        self._last_new_t = {"handle": math.nan, "flange": math.nan}
        self._seq_h = self._seq_f = -1
        self._stale_after = -math.inf

    def check_reading(self, reading: CellReading) -> SafetyEvent | None:
        """Sensor staleness, NaN and position checks on what was read this tick."""
        t = reading.t_s
        seq_h, seq_f = reading.handle.seq, reading.flange.seq
        if seq_h != self._seq_h or seq_f != self._seq_f or t > self._stale_after:
            event = self._watchdog(t, seq_h, seq_f)
            if event is not None:
                return event
        x, y, z = reading.tcp_pos_m.tolist()
        vx, vy, vz = reading.tcp_vel_m_s.tolist()
        # One sum finds any NaN or infinity among all readings (inf − inf is NaN too).
        total = float(reading.handle.wrench.sum()) + float(reading.flange.wrench.sum())
        if not math.isfinite(total + x + y + z + vx + vy + vz):
            return self.trip(t, TripReason.NAN, _nan_detail(reading))
        lo, hi = self.limits.workspace_min_m, self.limits.workspace_max_m
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            return self.trip(
                t,
                TripReason.WORKSPACE,
                f"tool at {[round(x, 4), round(y, 4), round(z, 4)]} left the workspace box",
            )
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > self.limits.max_speed_m_s * self.limits.overspeed_factor:
            return self.trip(t, TripReason.OVERSPEED, f"tool speed {speed:.3f} m/s over the limit")
        return None

    def _watchdog(self, t: float, seq_h: int, seq_f: int) -> SafetyEvent | None:
        if seq_h != self._seq_h and seq_f != self._seq_f:
            # Both sensors sent something new (the common case): both are fresh now.
            self._last_seq["handle"], self._last_seq["flange"] = seq_h, seq_f
            self._last_new_t["handle"] = self._last_new_t["flange"] = t
            self._seq_h, self._seq_f = seq_h, seq_f
            w = self.limits.watchdog_periods
            self._stale_after = t + w / max(self._rates["handle"], self._rates["flange"])
            return None
        for name, seq in (("handle", seq_h), ("flange", seq_f)):
            if seq != self._last_seq[name]:
                self._last_seq[name] = seq
                self._last_new_t[name] = t
            elif math.isnan(self._last_new_t[name]):
                self._last_new_t[name] = t
            elif t - self._last_new_t[name] > self.limits.watchdog_periods / self._rates[name]:
                return self.trip(
                    t,
                    TripReason.WATCHDOG,
                    f"{name} sensor sent no new sample for "
                    f"{(t - self._last_new_t[name]) * 1e3:.1f} ms "
                    f"(rate {self._rates[name]:g} Hz)",
                )
        self._seq_h, self._seq_f = seq_h, seq_f
        # Until this time, unchanged sequence numbers cannot yet mean a stale sensor.
        w = self.limits.watchdog_periods
        self._stale_after = min(
            self._last_new_t["handle"] + w / self._rates["handle"],
            self._last_new_t["flange"] + w / self._rates["flange"],
        )
        if math.isnan(self._stale_after):
            self._stale_after = -math.inf
        return None

    def check_forces(self, t_s: float, max_force_n: float, label: str) -> SafetyEvent | None:
        """The force limit on the largest processed force, |F_h|, |F_int| or |F_env|."""
        lim = self.limits.max_force_n
        if not math.isfinite(max_force_n):
            return self.trip(t_s, TripReason.NAN, f"{label} is not finite")
        if max_force_n > lim:
            return self.trip(
                t_s,
                TripReason.FORCE,
                f"|{label}| = {max_force_n:.1f} N over {lim:g} N",
                backoff=True,
            )
        return None

    def check_travel(self, t_s: float, z_m: float, contact_z_m: float | None) -> SafetyEvent | None:
        if contact_z_m is None:
            return None
        below = contact_z_m - z_m
        if below > self.limits.max_travel_below_contact_m:
            return self.trip(
                t_s,
                TripReason.TRAVEL_BELOW_CONTACT,
                f"tool {below * 1e3:.1f} mm below the first contact point "
                f"(limit {self.limits.max_travel_below_contact_m * 1e3:g} mm): workpiece missing?",
                backoff=True,
            )
        return None

    def clamp_velocity(self, v: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
        """Limit the command's speed and stop motion that would leave the workspace box."""
        out = v.tolist()
        speed = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
        vmax = self.limits.max_speed_m_s
        if speed > vmax:
            k = vmax / speed
            out = [out[0] * k, out[1] * k, out[2] * k]
        margin = 0.002
        lo, hi = self.limits.workspace_min_m, self.limits.workspace_max_m
        p = pos_m.tolist()
        for i in range(3):
            if p[i] <= lo[i] + margin and out[i] < 0:
                out[i] = 0.0
            if p[i] >= hi[i] - margin and out[i] > 0:
                out[i] = 0.0
        return np.array(out)


def _nan_detail(reading: CellReading) -> str:
    for label, arr in (
        ("handle sensor", reading.handle.wrench),
        ("flange sensor", reading.flange.wrench),
        ("position", reading.tcp_pos_m),
        ("velocity", reading.tcp_vel_m_s),
    ):
        if not np.all(np.isfinite(arr)):
            return f"{label} reading is not finite: {arr.tolist()}"
    return "a reading is not finite"
