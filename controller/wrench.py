"""Wrench processing: raw sensor readings to F_h, F_int, F_env and μ (DESIGN.md's signs).

Each sensor reports the force its parent (the robot side) exerts on its child (the tool side), in
its own frame, plus a bias. With R the world-from-sensor rotation and m the payload beyond the
sensor, the force the child side transmits is

    F = −R·(raw − bias) − m·g        (g = (0, 0, −9.81))

which is F_h for the handle sensor and F_int for the flange sensor. The bias is the tare reading
minus the payload's predicted gravity reading at the tare pose, so gravity is not removed twice.
F_env = F_h − F_int, exactly unless `inertia_compensation` also removes the inertia of the tool body
between the sensors.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.errors import ConfigError

GRAVITY = np.array([0.0, 0.0, -9.81])


class WrenchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    cutoff_hz: float | None = Field(
        default=None,
        gt=0.0,
        le=500.0,
        description="causal low-pass; None = min(200 Hz, control rate / 2.5)",
    )
    contact_threshold_n: float = Field(default=1.5, gt=0.0, le=50.0)
    contact_hysteresis_n: float = Field(default=0.5, ge=0.0, le=20.0)
    contact_debounce_s: float = Field(default=0.004, ge=0.0, le=0.1)
    inertia_compensation: bool = Field(
        default=False,
        description=(
            "remove the inertia m_b·a of the tool body between the sensors from F_env; off, "
            "F_env = F_h − F_int exactly (contact is judged without that inertia either way)"
        ),
    )
    spike_reject_n: float = Field(
        default=6.0, gt=0.0, description="a jump this large in one tick, alone, is held back"
    )


class Wrench(NamedTuple):
    """Processed forces (3,) each, world frame, after bias, gravity and filtering."""

    f_h: np.ndarray
    f_int: np.ndarray
    f_env: np.ndarray
    f_env_n: float
    mu: float
    in_contact: bool
    max_force_n: float  # the largest of |F_h|, |F_int|, |F_env| (for the force limit)
    max_force_label: str


def butterworth2(cutoff_hz: float, period_s: float) -> tuple[float, float, float, float, float]:
    """Coefficients (b0, b1, b2, a1, a2) of a second-order Butterworth low-pass (bilinear)."""
    nyq = 0.5 / period_s
    if not 0 < cutoff_hz < nyq:
        raise ConfigError(f"filter cutoff {cutoff_hz} Hz must be in (0, {nyq:g}) Hz (Nyquist)")
    k = math.tan(math.pi * cutoff_hz * period_s)
    q = 1 / math.sqrt(2)
    norm = 1 / (1 + k / q + k * k)
    b0 = k * k * norm
    return b0, 2 * b0, b0, 2 * (k * k - 1) * norm, (1 - k / q + k * k) * norm


class LowPass:
    """Second-order Butterworth low-pass, causal (direct form II transposed), any state shape."""

    def __init__(self, cutoff_hz: float, period_s: float, shape: tuple[int, ...] = (3,)) -> None:
        self.b0, self.b1, self.b2, self.a1, self.a2 = butterworth2(cutoff_hz, period_s)
        self._z1 = np.zeros(shape)
        self._z2 = np.zeros(shape)
        # The state as lists while `update_list` drives the filter (one filter is driven by
        # either `update` or `update_list`, not both).
        self._zl: tuple[list[float], list[float]] | None = None
        self._primed = False

    def reset(self, value: np.ndarray) -> None:
        """Start at rest on value (no transient)."""
        # Steady state of DF-II-T for constant input x: y = x, z1 = x - b0 x, z2 = (b2 - a2) x.
        self._z1 = (1.0 - self.b0) * value
        self._z2 = (self.b2 - self.a2) * value
        self._zl = None
        self._primed = True

    def _list_state(self, x: list[float]) -> tuple[list[float], list[float]]:
        """The state as lists for `update_list` and `update9`, primed on x the first time."""
        if not self._primed:
            self.reset(np.array(x))
        if self._zl is None:
            self._zl = (self._z1.tolist(), self._z2.tolist())
        return self._zl

    def update_list(self, x: list[float]) -> list[float]:
        """The same filter on a list of floats (state shape must match len(x)), on Python floats:
        for a handful of channels, numpy's per-call cost exceeds the arithmetic."""
        z1, z2 = self._list_state(x)
        b0, b1, b2, a1, a2 = self.b0, self.b1, self.b2, self.a1, self.a2
        # One pass over the channels (measured: half the time of three comprehensions).
        y: list[float] = []
        n1: list[float] = []
        n2: list[float] = []
        y_add, n1_add, n2_add = y.append, n1.append, n2.append
        for xi, z1i, z2i in zip(x, z1, z2, strict=True):
            yi = b0 * xi + z1i
            y_add(yi)
            n1_add(b1 * xi - a1 * yi + z2i)
            n2_add(b2 * xi - a2 * yi)
        self._zl = (n1, n2)
        return y

    def update9(self, x: list[float]) -> list[float]:
        """`update_list` for nine channels (the wrench's), written out channel by channel: the
        same arithmetic in the same order, so the same values to the bit, without the loop and
        its appends (measured in isolation: 8.1 -> 3.6 us a tick)."""
        z1, z2 = self._list_state(x)
        b0, b1, b2, a1, a2 = self.b0, self.b1, self.b2, self.a1, self.a2
        x0, x1, x2, x3, x4, x5, x6, x7, x8 = x
        y0, y1, y2 = b0 * x0 + z1[0], b0 * x1 + z1[1], b0 * x2 + z1[2]
        y3, y4, y5 = b0 * x3 + z1[3], b0 * x4 + z1[4], b0 * x5 + z1[5]
        y6, y7, y8 = b0 * x6 + z1[6], b0 * x7 + z1[7], b0 * x8 + z1[8]
        self._zl = (
            [
                b1 * x0 - a1 * y0 + z2[0], b1 * x1 - a1 * y1 + z2[1], b1 * x2 - a1 * y2 + z2[2],
                b1 * x3 - a1 * y3 + z2[3], b1 * x4 - a1 * y4 + z2[4], b1 * x5 - a1 * y5 + z2[5],
                b1 * x6 - a1 * y6 + z2[6], b1 * x7 - a1 * y7 + z2[7], b1 * x8 - a1 * y8 + z2[8],
            ],
            [
                b2 * x0 - a2 * y0, b2 * x1 - a2 * y1, b2 * x2 - a2 * y2,
                b2 * x3 - a2 * y3, b2 * x4 - a2 * y4, b2 * x5 - a2 * y5,
                b2 * x6 - a2 * y6, b2 * x7 - a2 * y7, b2 * x8 - a2 * y8,
            ],
        )  # fmt: skip
        return [y0, y1, y2, y3, y4, y5, y6, y7, y8]

    def update(self, x: np.ndarray) -> np.ndarray:
        if not self._primed:
            self.reset(x)
        y = self.b0 * x + self._z1
        self._z1 = self.b1 * x - self.a1 * y + self._z2
        self._z2 = self.b2 * x - self.a2 * y
        return y


class SpikeGate:
    """Holds back a single-sample jump of either sensor, for both sensors together.

    A spike is one sensor's alone and lasts one sample; a real step of the hand reaches both
    sensors and persists. Holding both for that one sample keeps F_env = F_h − F_int free of the
    artefact a one-sided hold would create; a jump still there at the next sample passes.
    """

    def __init__(self, threshold: float) -> None:
        self.threshold = threshold
        self._last: tuple[list[float], list[float]] | None = None
        self._held = False
        self.rejected = 0

    def update(self, h: list[float], f: list[float]) -> tuple[list[float], list[float]]:
        last = self._last
        if last is None or self._held:
            self._last = (h, f)
            self._held = False
            return h, f
        thr = self.threshold
        lh, lf = last
        if (
            abs(h[0] - lh[0]) > thr
            or abs(h[1] - lh[1]) > thr
            or abs(h[2] - lh[2]) > thr
            or abs(f[0] - lf[0]) > thr
            or abs(f[1] - lf[1]) > thr
            or abs(f[2] - lf[2]) > thr
        ):
            self._held = True
            self.rejected += 1
            return last
        self._last = (h, f)
        return h, f


class WrenchProcessor:
    def __init__(
        self,
        config: WrenchConfig,
        period_s: float,
        payload_handle_kg: float,
        payload_flange_kg: float,
    ) -> None:
        self.config = config
        self.period_s = period_s
        self.cutoff_hz = (
            config.cutoff_hz if config.cutoff_hz is not None else min(200.0, 0.4 / period_s)
        )
        self.payload_handle_kg = payload_handle_kg
        self.payload_flange_kg = payload_flange_kg
        self.bias_handle = np.zeros(6)
        self.bias_flange = np.zeros(6)
        self.tared = False
        # Channels: F_h (3), F_int (3), TCP acceleration (3).
        self._lp = LowPass(self.cutoff_hz, period_s, shape=(9,))
        self._m_between = max(payload_flange_kg - payload_handle_kg, 0.0)
        self._gz_h = payload_handle_kg * -float(GRAVITY[2])
        self._gz_f = payload_flange_kg * -float(GRAVITY[2])
        self._bias_h = [0.0] * 6
        self._bias_f = [0.0] * 6
        self._in_contact = False
        self._last_wrench: Wrench | None = None
        self._spike = SpikeGate(config.spike_reject_n)
        self._contact_since: float | None = None
        self._t = 0.0
        self._prev_vel: list[float] | None = None
        # What the tick reads of the config, as plain values.
        self._thr = config.contact_threshold_n
        self._thr_off = config.contact_threshold_n - config.contact_hysteresis_n
        self._debounce = config.contact_debounce_s
        self._compensate = config.inertia_compensation
        self._inv_t = 1.0 / period_s

    def tare(self, raw_handle: np.ndarray, raw_flange: np.ndarray, sensor_rot: np.ndarray) -> None:
        """Set both biases from readings (6,) taken at rest, out of contact, hands off."""
        self.bias_handle = self._bias(raw_handle, sensor_rot, self.payload_handle_kg)
        self.bias_flange = self._bias(raw_flange, sensor_rot, self.payload_flange_kg)
        self.tared = True
        self._spike = SpikeGate(self.config.spike_reject_n)
        self._lp = LowPass(self.cutoff_hz, self.period_s, shape=(9,))
        self._bias_h = self.bias_handle.tolist()
        self._bias_f = self.bias_flange.tolist()

    @staticmethod
    def _bias(raw: np.ndarray, rot: np.ndarray, payload_kg: float) -> np.ndarray:
        # At rest the sensor reads the parent's support of the payload: −m·g in the world frame.
        predicted_force = rot.T @ (-payload_kg * GRAVITY)
        bias = np.array(raw, dtype=float)
        bias[:3] -= predicted_force
        return bias

    def update(
        self,
        raw_handle: np.ndarray,
        raw_flange: np.ndarray,
        sensor_rot: np.ndarray,
        vel_m_s: np.ndarray | None = None,
    ) -> Wrench:
        return self.update_lists(
            raw_handle.tolist(),
            raw_flange.tolist(),
            sensor_rot,
            vel_m_s.tolist() if vel_m_s is not None else None,
        )

    def update_lists(
        self,
        h_list: list[float],
        f_list: list[float],
        sensor_rot: np.ndarray,
        vel: list[float] | None = None,
    ) -> Wrench:
        """`update` on readings already converted to lists (the control tick converts each once);
        the lists are kept, never changed."""
        # Written on Python floats: at 500 Hz, small numpy operations cost more than the arithmetic.
        if not math.isfinite(sum(h_list) + sum(f_list)):
            # A broken reading never enters the filters (an IIR state once NaN stays NaN); the
            # safety layer trips on it, and the last good estimate stands meanwhile.
            if self._last_wrench is not None:
                return self._last_wrench
            nan3 = np.full(3, math.nan)
            return Wrench(nan3, nan3, nan3, math.nan, math.nan, False, math.nan, "F_h")
        h, f = self._spike.update(h_list, f_list)
        bh, bf = self._bias_h, self._bias_f
        hx, hy, hz = h[0] - bh[0], h[1] - bh[1], h[2] - bh[2]
        fx, fy, fz = f[0] - bf[0], f[1] - bf[1], f[2] - bf[2]
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = sensor_rot.ravel().tolist()
        gh, gf = self._gz_h, self._gz_f  # payload weight, N (gravity acts along −z)
        # F = −R·(raw − bias) − m·g, with m·g = (0, 0, −m·9.81).
        x = [
            -(r00 * hx + r01 * hy + r02 * hz),
            -(r10 * hx + r11 * hy + r12 * hz),
            -(r20 * hx + r21 * hy + r22 * hz) + gh,
            -(r00 * fx + r01 * fy + r02 * fz),
            -(r10 * fx + r11 * fy + r12 * fz),
            -(r20 * fx + r21 * fy + r22 * fz) + gf,
        ]
        # The tool body between the two sensors (housing and pad) has mass m_b; Newton for it gives
        # F_h − F_int = F_env + m_b·a. F_int itself is left as measured: it is the admittance input.
        v = vel if vel is not None else [0.0, 0.0, 0.0]
        pv = self._prev_vel if self._prev_vel is not None else v
        inv_t = self._inv_t
        x += [(v[0] - pv[0]) * inv_t, (v[1] - pv[1]) * inv_t, (v[2] - pv[2]) * inv_t]
        self._prev_vel = v
        y = self._lp.update9(x)
        mb = self._m_between
        dx, dy, dz = y[0] - y[3], y[1] - y[4], y[2] - y[5]
        # Contact is judged on the normal force without the body's inertia, so a hand's jerk in
        # free air (m_b·a reaches 2–4 N) is not taken for a touchdown. F_env keeps the term only if
        # asked: the acceleration, differentiated from the velocity, is noisy (measured against
        # MuJoCo's contact force over an expert cycle: 0.13 N RMS along z with it, 0.09 N without).
        fn_contact = -(dz - mb * y[8])
        if self._compensate:
            ex, ey, ez = dx - mb * y[6], dy - mb * y[7], dz - mb * y[8]
        else:
            ex, ey, ez = dx, dy, dz
        # One array holds the three forces; F_h, F_int and F_env are views of it (one allocation
        # instead of three).
        forces = np.array((y[0], y[1], y[2], y[3], y[4], y[5], ex, ey, ez))
        f_h, f_int, f_env = forces[0:3], forces[3:6], forces[6:9]
        f_n = -ez
        thr = self._thr
        self._t += self.period_s
        if self._in_contact:
            self._in_contact = fn_contact > self._thr_off
        elif fn_contact > thr:
            # Contact is declared once the force has stayed above the threshold a little while,
            # so a one- or two-tick transient of the estimate is not taken for a touchdown.
            if self._contact_since is None:
                self._contact_since = self._t
            self._in_contact = self._t - self._contact_since >= self._debounce
        else:
            self._contact_since = None
        if not self._in_contact and fn_contact <= thr:
            self._contact_since = None
        mu = math.hypot(ex, ey) / f_n if f_n > thr else 0.0
        mh = math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
        mi = math.sqrt(y[3] * y[3] + y[4] * y[4] + y[5] * y[5])
        me = math.sqrt(ex * ex + ey * ey + ez * ez)
        if mh >= mi and mh >= me:
            big, label = mh, "F_h"
        elif mi >= me:
            big, label = mi, "F_int"
        else:
            big, label = me, "F_env"
        w = Wrench(f_h, f_int, f_env, f_n, mu, self._in_contact, big, label)
        self._last_wrench = w
        return w

    def restart_filters(self) -> None:
        """Forget filter and gate state (after a fault); the next sample primes them."""
        self._lp = LowPass(self.cutoff_hz, self.period_s, shape=(9,))
        self._spike = SpikeGate(self.config.spike_reject_n)
        self._prev_vel = None
