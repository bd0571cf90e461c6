"""Virtual operators that grip the handle and push it, and a person's push.

An operator never sets a position: each tick it returns the force its hand puts on the handle. It
reaches above the circle's start, presses down until the pad touches, follows the circle for a
number of cycles with a hand's speed profile (smooth start and stop), then lifts the tool and
lets go. Press level and speed vary from cycle to cycle; a seed makes a trial reproducible.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class OperatorProfile(BaseModel):
    """How a person polishes: press level and its spread, speed, and how firmly they steer."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    press_n: float = Field(gt=0, le=100, description="mean press level on the reference surface")
    press_cycle_std: float = Field(ge=0, le=1, description="relative cycle-to-cycle spread")
    press_trial_std: float = Field(
        default=0.10, ge=0, le=1, description="relative spread of a whole trial's mean press"
    )
    press_ripple: float = Field(ge=0, le=1, description="relative ripple within a cycle")
    adapts_to_surface: bool = Field(description="presses harder where ink comes off slower")
    speed_m_s: float = Field(gt=0, le=1)
    speed_cycle_std: float = Field(ge=0, le=1)
    path_jitter_m: float = Field(ge=0, le=0.05, description="cycle-to-cycle radius wander")
    grip_stiffness_n_per_m: float = Field(default=400.0, gt=0)
    grip_damping_n_s_per_m: float = Field(default=40.0, gt=0)
    grip_integral_n_per_m_s: float = Field(default=800.0, ge=0)
    damping_feel_n_s_per_m: float = Field(default=100.0, ge=0, description="felt robot damping")


EXPERT = OperatorProfile(
    name="expert",
    press_n=8.4,
    press_cycle_std=0.42,
    press_ripple=0.10,
    adapts_to_surface=True,
    speed_m_s=0.10,
    speed_cycle_std=0.08,
    path_jitter_m=0.002,
)
NAIVE = OperatorProfile(
    name="naive",
    press_n=14.0,
    press_cycle_std=0.35,
    press_ripple=0.30,
    adapts_to_surface=False,
    speed_m_s=0.14,
    speed_cycle_std=0.15,
    path_jitter_m=0.006,
    grip_stiffness_n_per_m=700.0,
)
OPERATORS: dict[str, OperatorProfile] = {"expert": EXPERT, "naive": NAIVE}


class OperatorPhase(enum.IntEnum):
    REACH = 0
    DESCEND = 1
    POLISH = 2
    LIFT = 3
    DONE = 4


@dataclass(frozen=True)
class Circle:
    """The path in the world frame: centre (3,), radius, direction (+1 counter-clockwise)."""

    center_m: np.ndarray
    radius_m: float
    direction: int = 1
    start_angle_rad: float = 0.0


class ToolState(NamedTuple):
    """What an operator sees and feels of the tool."""

    t_s: float
    pos_m: np.ndarray  # (3,) pad centre, world frame
    vel_m_s: np.ndarray  # (3,)
    pad_height_m: float  # pad face above the workpiece surface
    contact_normal_n: float


class VirtualOperator:
    def __init__(
        self,
        profile: OperatorProfile,
        circle: Circle,
        cycles: int,
        seed: int,
        surface_scale: float = 1.0,
        friction_hint: float = 0.8,
        hover_m: float = 0.02,
    ) -> None:
        if cycles < 1:
            raise ValueError(f"cycles must be at least 1, got {cycles}")
        self.profile = profile
        self.circle = circle
        self.cycles = cycles
        rng = np.random.default_rng(seed)
        scale = surface_scale if profile.adapts_to_surface else 1.0
        n = cycles + 2
        # Cycle-to-cycle the press wanders widely, but a trial's mean is the person's own level
        # (within press_trial_std): an expert who pressed lightly all trial would not have erased
        # the circle in five cycles, as the thesis's experts did in every trial.
        z = rng.standard_normal(n)
        z = (z - z.mean()) * math.sqrt(n / (n - 1))
        cycle_levels = profile.press_cycle_std * z
        self._speed = np.clip(
            profile.speed_m_s * (1 + profile.speed_cycle_std * rng.standard_normal(n)),
            0.3 * profile.speed_m_s,
            None,
        )
        self._radius = circle.radius_m + profile.path_jitter_m * rng.standard_normal(n)
        self._ripple_phase = rng.uniform(0, 2 * math.pi, size=(n, 2))
        self._friction_hint = friction_hint * (1 + 0.1 * rng.standard_normal())
        trial = 1 + profile.press_trial_std * float(rng.standard_normal())
        self._press = np.clip(
            profile.press_n * scale * (trial + cycle_levels),
            0.3 * profile.press_n * scale,
            None,
        )
        self._hover = hover_m
        self.phase = OperatorPhase.REACH
        self._s = 0.0  # arc length travelled along the path (m)
        self._v = 0.0  # path speed (m/s)
        self._t_last: float | None = None
        self._ix = 0.0
        self._iy = 0.0
        self._lift_z = 0.0
        self._total_s = 2 * math.pi * circle.radius_m * cycles

    @property
    def finished(self) -> bool:
        return self.phase is OperatorPhase.DONE

    @property
    def cycles_done(self) -> float:
        return self._s / (2 * math.pi * self.circle.radius_m)

    def _start_point(self) -> np.ndarray:
        c = self.circle
        a = c.start_angle_rad
        return c.center_m + np.array([c.radius_m * math.cos(a), c.radius_m * math.sin(a), 0.0])

    def press_level(self, cycle_pos: float) -> float:
        """Pressing force (N) at a position along the run, in cycles (smooth between cycles)."""
        i = int(cycle_pos)
        frac = cycle_pos - i
        a, b = self._press[i], self._press[i + 1]
        base = a + (b - a) * (0.5 - 0.5 * math.cos(math.pi * frac))
        ph = self._ripple_phase[i]
        rip = 0.6 * math.sin(2 * math.pi * 2 * frac + ph[0]) + 0.4 * math.sin(
            2 * math.pi * 5 * frac + ph[1]
        )
        return base * (1 + self.profile.press_ripple * rip)

    MAX_HAND_FORCE_N = 60.0  # what a hand on a handle can put in

    def force(self, tool: ToolState) -> np.ndarray:
        """The hand's force on the handle (3,), world frame, at most a hand's strength."""
        return _clip_norm(self._force(tool), self.MAX_HAND_FORCE_N)

    def _force(self, tool: ToolState) -> np.ndarray:
        dt = 0.0 if self._t_last is None else max(tool.t_s - self._t_last, 0.0)
        self._t_last = tool.t_s
        p = self.profile
        k, c = p.grip_stiffness_n_per_m, p.grip_damping_n_s_per_m
        pos, vel = tool.pos_m, tool.vel_m_s
        start = self._start_point()
        if self.phase is OperatorPhase.REACH:
            target = start + np.array([0.0, 0.0, self._hover])
            err = target - pos
            f = k * err - c * vel
            f[2] = 4 * k * err[2] - 10 * c * vel[2]
            f = _clip_norm(f, 8.0)
            if (
                np.linalg.norm(err[:2]) < 0.002
                and abs(err[2]) < 0.003
                and np.linalg.norm(vel) < 0.005
            ):
                self.phase = OperatorPhase.DESCEND
            return f
        if self.phase is OperatorPhase.DESCEND:
            err = start - pos
            f = np.array([k * err[0] - c * vel[0], k * err[1] - c * vel[1], -0.8 * self._press[0]])
            if tool.contact_normal_n > 0.5 * self._press[0]:
                self.phase = OperatorPhase.POLISH
            return f
        if self.phase is OperatorPhase.POLISH:
            return self._polish_force(tool, dt)
        if self.phase is OperatorPhase.LIFT:
            if tool.pad_height_m > self._hover:
                self.phase = OperatorPhase.DONE
                return np.zeros(3)
            f = -c * vel
            f[2] = 12.0
            return f
        return np.zeros(3)

    def _polish_force(self, tool: ToolState, dt: float) -> np.ndarray:
        p = self.profile
        cyc = self.cycles_done
        i = min(int(cyc), self.cycles)
        v_cruise = float(self._speed[i])
        # A hand's speed profile: smooth start, cruise, and a stop that lands on the end of the run.
        remaining = self._total_s - self._s
        accel = 0.15  # m/s²
        v_stop = math.sqrt(max(2 * accel * remaining, 0.0))
        v_target = min(v_cruise, v_stop)
        dv = v_target - self._v
        self._v += max(min(dv, accel * dt), -accel * dt)
        self._s += self._v * dt
        if remaining <= 1e-4 and self._v <= 1e-3:
            self.phase = OperatorPhase.LIFT
            self._ix = self._iy = 0.0
            return np.array([0.0, 0.0, 12.0])
        c = self.circle
        radius = float(self._radius[i] + (self._radius[i + 1] - self._radius[i]) * (cyc - int(cyc)))
        theta = c.start_angle_rad + c.direction * self._s / c.radius_m
        # Scalars, not small numpy arrays: this runs every tick.
        rx, ry = math.cos(theta), math.sin(theta)
        tx, ty = -c.direction * ry, c.direction * rx
        px, py = float(tool.pos_m[0]), float(tool.pos_m[1])
        vx, vy = float(tool.vel_m_s[0]), float(tool.vel_m_s[1])
        ex = float(c.center_m[0]) + radius * rx - px
        ey = float(c.center_m[1]) + radius * ry - py
        v = self._v
        if dt > 0:
            lim = 0.02
            self._ix = min(max(self._ix + ex * dt, -lim), lim)
            self._iy = min(max(self._iy + ey * dt, -lim), lim)
        press = self.press_level(min(cyc, self.cycles + 0.999))
        moving = min(v / 0.02, 1.0)
        ff_t = p.damping_feel_n_s_per_m * v + self._friction_hint * press * moving
        ff_r = -3.0 * v * v / max(radius, 1e-3)  # centripetal: the felt inertia of the tool
        kp, kd, ki = p.grip_stiffness_n_per_m, p.grip_damping_n_s_per_m, p.grip_integral_n_per_m_s
        fx = ff_t * tx + ff_r * rx + kp * ex + kd * (v * tx - vx) + ki * self._ix
        fy = ff_t * ty + ff_r * ry + kp * ey + kd * (v * ty - vy) + ki * self._iy
        return np.array([fx, fy, -press])


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    x, y, z = v.tolist()
    n = math.sqrt(x * x + y * y + z * z)
    return v if n <= limit else v * (limit / n)


@dataclass(frozen=True)
class HumanPush:
    """A person's extra force on the handle (3,) for duration_s of cell time from t_start_s.

    With a sector (start, end) in degrees about the circle's centre, it acts only while the pad is
    over that sector.
    """

    force_n: np.ndarray
    t_start_s: float
    duration_s: float
    sector_deg: tuple[float, float] | None = None

    def force_at(self, t_s: float, pad_angle_deg: float) -> np.ndarray | None:
        if not (self.t_start_s <= t_s < self.t_start_s + self.duration_s):
            return None
        if self.sector_deg is not None:
            a0, a1 = (a % 360.0 for a in self.sector_deg)
            if (pad_angle_deg - a0) % 360.0 > (a1 - a0) % 360.0:
                return None
        return self.force_n

    def expired(self, t_s: float) -> bool:
        return t_s >= self.t_start_s + self.duration_s
