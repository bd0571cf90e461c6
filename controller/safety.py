"""Safety checked every tick: force, velocity, workspace, travel below contact, sensor watchdogs
(stale, frozen, NaN, one-sample outliers, bias drift), the robot following its commands, and the
latch of the protective stop. A trip latches until an explicit reset; every trip is an event, once
per condition while latched, and so is a warning, which latches nothing. The faults these answer,
and how fast, are tabled in sim/faults.py."""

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
    watchdog_periods: float = Field(
        default=3.0, ge=1.5, le=100.0, description="a sensor's periods without a new sample"
    )
    frozen_repeats: int = Field(
        default=2, ge=1, le=1000, description="reads in a row whose new sample repeats the last"
    )
    spike_warn_n: float = Field(
        default=20.0, gt=0.0, le=1000.0, description="a one-sample outlier this large: a warning"
    )
    warn_interval_s: float = Field(
        default=1.0, gt=0.0, le=3600.0, description="at most one warning of a kind this often"
    )
    drift_warn_n: float = Field(
        default=3.0, gt=0.0, le=100.0, description="tare-relative bias seen in the air: warning"
    )
    drift_limit_n: float = Field(
        default=10.0, gt=0.0, le=200.0, description="tare-relative bias seen in the air: trip"
    )
    drift_clearance_m: float = Field(
        default=0.005, gt=0.0, le=0.2, description="pad height over the workpiece that is air"
    )
    drift_filter_s: float = Field(default=0.5, gt=0.0, le=60.0, description="bias low-pass")
    following_error_m: float = Field(
        default=0.002, gt=0.0, le=0.05, description="tool this far from where commands put it"
    )
    following_leak_s: float = Field(
        default=0.2, gt=0.0, le=60.0, description="how long the following error remembers"
    )
    backoff_m: float = Field(default=0.005, ge=0.0, le=0.05)
    backoff_speed_m_s: float = Field(default=0.02, gt=0.0, le=0.1)

    @model_validator(mode="after")
    def _box(self) -> SafetyLimits:
        for lo, hi in zip(self.workspace_min_m, self.workspace_max_m, strict=True):
            if not lo < hi:
                raise ValueError(f"workspace_min_m {self.workspace_min_m} must be below max")
        if not self.drift_warn_n < self.drift_limit_n:
            raise ValueError(
                f"drift_warn_n ({self.drift_warn_n:g} N) must be below drift_limit_n "
                f"({self.drift_limit_n:g} N)"
            )
        return self


class TripReason(enum.Enum):
    FORCE = "force_limit"
    OVERSPEED = "overspeed"
    WORKSPACE = "workspace"
    TRAVEL_BELOW_CONTACT = "travel_below_contact"
    WATCHDOG = "sensor_watchdog"
    NAN = "nan"
    PROTECTIVE_STOP = "protective_stop"
    CELL = "cell_error"
    CONTROL = "control_error"  # an unexpected error inside a control tick
    FROZEN = "sensor_frozen"  # new sequence numbers, the same values
    DRIFT = "sensor_drift"  # the tare-relative bias seen in the air reached its limit
    FOLLOWING = "following_error"  # the robot is not where its commands put it
    # Warnings: events that latch nothing.
    SPIKE = "sensor_spike"  # one-sample outliers, held back by the spike gate
    DRIFT_WARNING = "sensor_drift_warning"


@dataclass(frozen=True)
class SafetyEvent:
    t_s: float
    reason: TripReason
    detail: str
    backoff: bool
    warning: bool = False  # a warning latches nothing


@dataclass
class _SampleWatch:
    """One sensor's recent samples, for the frozen and outlier checks."""

    seq: int = -1
    last: list[float] | None = None  # the last sample read (6,)
    ref: list[float] | None = None  # the last sample that was not an outlier (forces, 3)
    outlier: float | None = None  # size of a jump waiting for the next sample to tell
    repeats: int = 0
    warned_t: float = -math.inf
    unreported: int = 0


class SafetyMonitor:
    def __init__(self, limits: SafetyLimits, handle_rate_hz: float, flange_rate_hz: float) -> None:
        self.set_limits(limits)
        self._rates = {"handle": handle_rate_hz, "flange": flange_rate_hz}
        self._last_seq = {"handle": -1, "flange": -1}
        self._last_new_t = {"handle": math.nan, "flange": math.nan}
        self._seq_h = -1
        self._seq_f = -1
        self._stale_after = -math.inf
        self.tripped: SafetyEvent | None = None
        # The trips since the latch, by condition: the same condition again (a second STOP while
        # latched) is the same alarm, not a new one (ISA-18.2: one alarm per condition).
        self._since_latch: dict[TripReason, SafetyEvent] = {}
        self.events: list[SafetyEvent] = []
        self._watch = {"handle": _SampleWatch(), "flange": _SampleWatch()}
        self._follow = [0.0, 0.0, 0.0]  # m: where the commands put the tool minus where it is
        self._bias = [0.0, 0.0, 0.0]  # N: F_env low-passed while the pad is in the air
        self._bias_warned = False

    def set_limits(self, limits: SafetyLimits) -> None:
        self.limits = limits
        # The limits the tick reads, as plain floats (a model's attribute costs more per read).
        lo, hi = limits.workspace_min_m, limits.workspace_max_m
        self._box = (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])
        self._trip_speed = limits.max_speed_m_s * limits.overspeed_factor
        self._vmax = limits.max_speed_m_s
        margin = 0.002  # the velocity clamp stops motion this close to the box's faces
        self._clamp_box = (
            lo[0] + margin, hi[0] - margin, lo[1] + margin, hi[1] - margin,
            lo[2] + margin, hi[2] - margin,
        )  # fmt: skip
        self._max_force = limits.max_force_n
        self._following_leak_s = limits.following_leak_s
        self._following_error_m = limits.following_error_m

    @property
    def latched(self) -> bool:
        return self.tripped is not None

    def trip(
        self, t_s: float, reason: TripReason, detail: str, backoff: bool = False
    ) -> SafetyEvent:
        """Latch (if not latched already) and raise an event; a condition that tripped already
        since the latch raises none, and its first event is returned."""
        same = self._since_latch.get(reason)
        if same is not None:
            return same
        event = SafetyEvent(t_s, reason, detail, backoff)
        self.events.append(event)
        if self.tripped is None:
            self.tripped = event
        self._since_latch[reason] = event
        return event

    def warn(self, t_s: float, reason: TripReason, detail: str) -> SafetyEvent:
        event = SafetyEvent(t_s, reason, detail, backoff=False, warning=True)
        self.events.append(event)
        return event

    def reset(self) -> None:
        self.tripped = None
        self._since_latch = {}
        # Sensors are judged afresh after a reset.
        self._last_new_t = {"handle": math.nan, "flange": math.nan}
        self._seq_h = self._seq_f = -1
        self._stale_after = -math.inf
        self._watch = {"handle": _SampleWatch(), "flange": _SampleWatch()}
        self.restart_following()
        self.restart_drift()

    def restart_following(self) -> None:
        """The robot was braked: its servo holds where it is, whatever it was commanded."""
        self._follow = [0.0, 0.0, 0.0]

    def restart_drift(self) -> None:
        """The sensors were tared (or the cell reset): the bias is judged from zero."""
        self._bias = [0.0, 0.0, 0.0]
        self._bias_warned = False

    def check_tick(
        self,
        reading: CellReading,
        h: list[float],
        f: list[float],
        pos: list[float],
        vel: list[float],
        sent_m_s: np.ndarray | None,
        period_s: float,
    ) -> tuple[SafetyEvent | None, SafetyEvent | None]:
        """The checks on what was read, in one pass: the reading (sensors stale, NaN, the
        workspace and speed), then each sensor's samples, then the following error (when a
        command was sent), each only if the one before found nothing.
        `h`, `f`, `pos`, `vel`: the reading's handle and flange samples, position and velocity as
        lists, converted once for the whole tick (the controller passes the same lists on to the
        wrench; nothing here changes them). Returns (trip, warning)."""
        event = self._check_reading(reading, h, f, pos, vel)
        if event is not None:
            return event, None
        t = reading.t_s
        event, warning = self._check_samples(t, reading.handle.seq, h, reading.flange.seq, f)
        if event is None and sent_m_s is not None:
            event = self._check_following(t, vel, sent_m_s.tolist(), period_s)
        return event, warning

    def _check_reading(
        self,
        reading: CellReading,
        h: list[float],
        f: list[float],
        pos: list[float],
        vel: list[float],
    ) -> SafetyEvent | None:
        """Sensor staleness, NaN and position checks on what was read this tick."""
        t = reading.t_s
        seq_h, seq_f = reading.handle.seq, reading.flange.seq
        if seq_h != self._seq_h or seq_f != self._seq_f or t > self._stale_after:
            event = self._watchdog(t, seq_h, seq_f)
            if event is not None:
                return event
        x, y, z = pos
        vx, vy, vz = vel
        # One sum finds any NaN or infinity among all readings (inf − inf is NaN too).
        total = sum(h) + sum(f)
        if not math.isfinite(total + x + y + z + vx + vy + vz):
            return self.trip(t, TripReason.NAN, _nan_detail(reading))
        x0, x1, y0, y1, z0, z1 = self._box
        if not (x0 <= x <= x1 and y0 <= y <= y1 and z0 <= z <= z1):
            return self.trip(
                t,
                TripReason.WORKSPACE,
                f"tool at {[round(x, 4), round(y, 4), round(z, 4)]} left the workspace box",
            )
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > self._trip_speed:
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
        lim = self._max_force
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

    def _check_samples(
        self, t_s: float, seq_h: int, h: list[float], seq_f: int, f: list[float]
    ) -> tuple[SafetyEvent | None, SafetyEvent | None]:
        """Each sensor's new sample against its last: a frozen sensor (the same six values under a
        new sequence number, `frozen_repeats` reads in a row) trips; a one-sample outlier of
        `spike_warn_n` or more, which the wrench's spike gate holds back, is a warning.
        Returns (trip, warning)."""
        warning = None
        for name, seq, x in (("handle", seq_h, h), ("flange", seq_f, f)):
            st = self._watch[name]
            if seq == st.seq:
                continue
            st.seq = seq
            if x == st.last:
                st.repeats += 1
                if st.repeats >= self.limits.frozen_repeats:
                    return self.trip(
                        t_s,
                        TripReason.FROZEN,
                        f"{name} sensor frozen: the same sample {st.repeats + 1} times under new "
                        f"sequence numbers",
                    ), warning
                continue
            st.repeats = 0
            st.last = x
            w = self._outlier(t_s, name, st, x)
            warning = warning or w
        return None, warning

    def _outlier(
        self, t_s: float, name: str, st: _SampleWatch, x: list[float]
    ) -> SafetyEvent | None:
        ref = st.ref
        st.ref = x[:3]
        if ref is None:
            return None
        thr = self.limits.spike_warn_n
        jump = max(abs(x[0] - ref[0]), abs(x[1] - ref[1]), abs(x[2] - ref[2]))
        if st.outlier is None:
            if jump >= thr:
                st.outlier = jump
                st.ref = ref  # judged against the sample before it, once the next one tells
            return None
        size, st.outlier = st.outlier, None
        if jump >= 0.25 * size:
            # It stayed, or faded over samples (the tool's inertia when the robot jerks): a real
            # change of force, which the force limit judges.
            return None
        if t_s - st.warned_t < self.limits.warn_interval_s:
            st.unreported += 1
            return None
        more = f"; {st.unreported} more since the last warning" if st.unreported else ""
        st.warned_t, st.unreported = t_s, 0
        over = (
            f", over the {self.limits.max_force_n:g} N force limit for that one sample"
            if size > self.limits.max_force_n
            else ""
        )
        return self.warn(
            t_s,
            TripReason.SPIKE,
            f"{name} sensor: a one-sample outlier of {size:.1f} N held back{over}{more}",
        )

    def _check_following(
        self, t_s: float, v: list[float], s: list[float], period_s: float
    ) -> SafetyEvent | None:
        """Where the commands sent put the tool, against where it went: the error integrates the
        velocity sent the tick before (`s`) minus the velocity measured now (`v`), forgotten over
        `following_leak_s` (a slow Jacobian error must not add up). A servo that ignores its
        commands leaves it growing."""
        e = self._follow
        k = 1.0 - period_s / self._following_leak_s
        ex = e[0] * k + (s[0] - v[0]) * period_s
        ey = e[1] * k + (s[1] - v[1]) * period_s
        ez = e[2] * k + (s[2] - v[2]) * period_s
        self._follow = [ex, ey, ez]
        err = math.sqrt(ex * ex + ey * ey + ez * ez)
        lim = self._following_error_m
        if err > lim:
            return self.trip(
                t_s,
                TripReason.FOLLOWING,
                f"the tool is {err * 1e3:.1f} mm from where its commands put it (limit "
                f"{lim * 1e3:g} mm): the robot is not following its commands",
            )
        return None

    @property
    def following_error_m(self) -> float:
        e = self._follow
        return math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])

    def check_drift(
        self, t_s: float, f_env: np.ndarray, height_m: float, period_s: float
    ) -> tuple[SafetyEvent | None, SafetyEvent | None]:
        """The tare-relative bias, seen where nothing can touch the pad: F_env = F_h − F_int is
        then the two sensors' bias change (and the housing's inertia, which the low-pass
        averages away). A warning from `drift_warn_n`, a trip at `drift_limit_n`; in contact the
        estimate holds and the force limit is the guard. Returns (trip, warning)."""
        if height_m < self.limits.drift_clearance_m:
            return None, None
        a = min(period_s / self.limits.drift_filter_s, 1.0)
        b = self._bias
        fx, fy, fz = f_env.tolist()
        bx, by, bz = b[0] + a * (fx - b[0]), b[1] + a * (fy - b[1]), b[2] + a * (fz - b[2])
        self._bias = [bx, by, bz]
        size = math.sqrt(bx * bx + by * by + bz * bz)
        if size >= self.limits.drift_limit_n:
            return self.trip(
                t_s,
                TripReason.DRIFT,
                f"the force sensors' bias has drifted {size:.1f} N since the tare (limit "
                f"{self.limits.drift_limit_n:g} N): their readings are no longer trusted",
            ), None
        if size >= self.limits.drift_warn_n and not self._bias_warned:
            self._bias_warned = True
            return None, self.warn(
                t_s,
                TripReason.DRIFT_WARNING,
                f"the force sensors' bias has drifted {size:.1f} N since the tare (warning at "
                f"{self.limits.drift_warn_n:g} N, stop at {self.limits.drift_limit_n:g} N): "
                f"tare them again out of contact",
            )
        if size < 0.5 * self.limits.drift_warn_n:
            self._bias_warned = False
        return None, None

    @property
    def drift_n(self) -> float:
        b = self._bias
        return math.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])

    def clamp_xyz(self, vx: float, vy: float, vz: float, pos: list[float]) -> np.ndarray:
        """Limit the command's speed and stop motion that would leave the workspace box (the
        velocity as floats, the position as a list: this runs every tick)."""
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        vmax = self._vmax
        if speed > vmax:
            k = vmax / speed
            vx, vy, vz = vx * k, vy * k, vz * k
        px, py, pz = pos
        x0, x1, y0, y1, z0, z1 = self._clamp_box
        if (px <= x0 and vx < 0) or (px >= x1 and vx > 0):
            vx = 0.0
        if (py <= y0 and vy < 0) or (py >= y1 and vy > 0):
            vy = 0.0
        if (pz <= z0 and vz < 0) or (pz >= z1 and vz > 0):
            vz = 0.0
        return np.array((vx, vy, vz))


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
