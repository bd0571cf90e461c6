"""Virtual operators that grip the handle and push it, and a person's push.

An operator never sets a position: each tick it returns the force its hand puts on the handle. It
reaches above the circle's start, presses down until the pad touches, follows the circle for a
number of cycles with a hand's speed profile (smooth start and stop), then lifts the tool and
lets go.

What it presses and how fast it goes come from three habits, each a rule written here (the
use-cases validate the pipeline on these rules, not how people polish):

- posture: press and speed change along the circle, the same way in every trial of one operator,
  because pushing away from the body differs from pulling toward it. A few harmonics of the pad's
  angle, drawn once from the profile's own `posture_seed` (their arm, not the trial's seed);
- sight: the person sees the marker just ahead of the pad, as darkness `1 − exp(−h/h_sat)` (a
  marker film is opaque: what is still visible is the cue, not how thick it is), presses harder
  and slows down where it is dark, and eases off as it vanishes, within `sight_press` and
  `sight_speed` of their level;
- noise: what neither explains, a trial level, a cycle-to-cycle level and a slow ripple of random
  phase, about 15 % together; the trial's seed draws it.

The press is `press_n · surface scale · posture(θ) · sight(D) · noise(t)`; each factor's log is
kept for every hand update while polishing (`habit_log`), so the variance shares of the three are
measured on the run, not assumed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class OperatorProfile(BaseModel):
    """How a person polishes: press level, speed, their habits, and how firmly they steer."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    press_n: float = Field(gt=0, le=100, description="press level on the reference surface")
    adapts_to_surface: bool = Field(description="presses harder where ink comes off slower")
    speed_m_s: float = Field(gt=0, le=1)
    path_jitter_m: float = Field(ge=0, le=0.05, description="cycle-to-cycle radius wander")
    # posture: relative amplitude of the press and speed profiles along the circle
    posture_seed: int = Field(ge=0, description="draws the posture profile: fixed per operator")
    posture_press: float = Field(
        default=0.2, ge=0, le=0.5, description="press change, first harmonic (away and back)"
    )
    posture_speed: float = Field(default=0.15, ge=0, le=0.5, description="speed change, likewise")
    # sight: darkness D in [0, 1] of the ink just ahead of the pad
    sight_h_sat_um: float = Field(default=0.25, gt=0, le=10, description="film seen as opaque")
    sight_press: tuple[float, float] = Field(
        default=(0.85, 1.15), description="press factor with nothing visible, and with dark ink"
    )
    sight_speed: tuple[float, float] = Field(
        default=(1.1, 0.9), description="speed factor with nothing visible, and with dark ink"
    )
    sight_ahead_m: float = Field(default=0.04, gt=0, le=0.2, description="looked at, past the pad")
    sight_period_s: float = Field(default=0.05, gt=0, le=1, description="how often they look")
    # noise: relative std of what neither habit explains
    noise_trial: float = Field(default=0.05, ge=0, le=1)
    noise_cycle: float = Field(default=0.12, ge=0, le=1)
    noise_ripple: float = Field(default=0.06, ge=0, le=1)
    speed_noise: float = Field(default=0.05, ge=0, le=1, description="cycle-to-cycle speed std")
    grip_stiffness_n_per_m: float = Field(default=400.0, gt=0)
    grip_damping_n_s_per_m: float = Field(default=40.0, gt=0)
    grip_integral_n_per_m_s: float = Field(default=800.0, ge=0)
    damping_feel_n_s_per_m: float = Field(default=100.0, ge=0, description="felt robot damping")

    @property
    def noise_std(self) -> float:
        """The relative std of the press that neither habit explains."""
        return math.sqrt(self.noise_trial**2 + self.noise_cycle**2 + self.noise_ripple**2)


EXPERT = OperatorProfile(
    name="expert",
    press_n=8.4,
    adapts_to_surface=True,
    speed_m_s=0.10,
    path_jitter_m=0.002,
    posture_seed=11,
)
NAIVE = OperatorProfile(
    name="naive",
    press_n=14.0,
    adapts_to_surface=False,
    speed_m_s=0.14,
    path_jitter_m=0.006,
    posture_seed=23,
    posture_press=0.22,
    sight_press=(0.9, 1.1),  # looks less at what is left
    sight_speed=(1.05, 0.95),
    noise_cycle=0.13,  # about 15 % in all, as the expert: the habits differ, not the noise
    noise_ripple=0.07,
    speed_noise=0.12,
    grip_stiffness_n_per_m=700.0,
)
OPERATORS: dict[str, OperatorProfile] = {"expert": EXPERT, "naive": NAIVE}


class Posture(NamedTuple):
    """Relative press and speed changes along the circle: sums of cos(k·θ − φ), k = 1, 2, 3."""

    press: tuple[tuple[float, float], ...]  # (amplitude, phase) per harmonic
    speed: tuple[tuple[float, float], ...]

    @classmethod
    def of(cls, profile: OperatorProfile) -> Posture:
        rng = np.random.default_rng([profile.posture_seed, 7])
        # Mostly the first harmonic (away from the body and back), a little of the next two.
        w = np.array([1.0, 0.3, 0.15]) * np.clip(1 + 0.2 * rng.standard_normal(3), 0.6, 1.4)
        w[0] = 1.0
        phases = rng.uniform(0, 2 * math.pi, 3)
        press = tuple(
            (profile.posture_press * float(a), float(p)) for a, p in zip(w, phases, strict=True)
        )
        # Slower where they press harder: the speed's harmonics are opposite the press's.
        sp = phases + math.pi + rng.uniform(-0.3, 0.3, 3)
        speed = tuple(
            (profile.posture_speed * float(a), float(p)) for a, p in zip(w, sp, strict=True)
        )
        return cls(press, speed)

    @staticmethod
    def _at(terms: tuple[tuple[float, float], ...], theta: float) -> float:
        # A loop, not a generator in sum(): the same terms added in the same order, faster.
        total: float = 0
        k = 1
        for a, p in terms:
            total += a * math.cos(k * theta - p)
            k += 1
        return total

    def press_at(self, theta_rad: float) -> float:
        return 1.0 + self._at(self.press, theta_rad)

    def speed_at(self, theta_rad: float) -> float:
        return 1.0 + self._at(self.speed, theta_rad)


class InkLike(Protocol):
    """What the eye needs of an ink map (sim.ink.InkMap)."""

    @property
    def ring_xy(self) -> np.ndarray: ...
    def left_fraction(self) -> np.ndarray: ...
    def initial_grid(self) -> np.ndarray: ...
    @property
    def cell_m(self) -> float: ...


class InkSight:
    """What a person sees of the ink ring just ahead of the pad: its mean darkness in [0, 1].

    `ink` is read each look (a callable, so a new workpiece is seen as such); `origin_m` is the
    workpiece origin in the world frame, `center_wp_m` the ring's centre on the workpiece."""

    def __init__(
        self,
        ink: InkLike,
        origin_m: np.ndarray,
        center_wp_m: tuple[float, float],
        pad_radius_m: float,
    ) -> None:
        self._ink = ink
        self._origin = np.asarray(origin_m, dtype=float)
        self._center = (float(center_wp_m[0]), float(center_wp_m[1]))
        self._pad_r = float(pad_radius_m)
        xy = np.asarray(ink.ring_xy)
        n = ink.initial_grid().shape[0]
        cell = float(ink.cell_m)
        half = n * cell / 2
        cols = np.clip(((xy[:, 0] + half) / cell).astype(int), 0, n - 1)
        rows = np.clip(((xy[:, 1] + half) / cell).astype(int), 0, n - 1)
        self._h0_um = ink.initial_grid()[rows, cols]
        self._ang = np.arctan2(xy[:, 1] - self._center[1], xy[:, 0] - self._center[0])
        self._r = float(np.median(np.hypot(xy[:, 0] - self._center[0], xy[:, 1] - self._center[1])))
        # The cells by angle, so a look judges only those near its arc, not the whole ring.
        self._by_angle = np.argsort(self._ang, kind="stable")
        self._ang_sorted = self._ang[self._by_angle]

    def darkness_ahead(
        self, pad_world_m: np.ndarray, direction: int, ahead_m: float, h_sat_um: float
    ) -> float:
        """Mean darkness 1 − exp(−h/h_sat) of the ring from the pad's leading edge to ahead_m on."""
        px = float(pad_world_m[0] - self._origin[0]) - self._center[0]
        py = float(pad_world_m[1] - self._origin[1]) - self._center[1]
        theta = math.atan2(py, px)
        r = max(self._r, 1e-3)
        a0 = math.asin(min(1.0, self._pad_r / r))
        a1 = a0 + ahead_m / r
        sel = self._cells_in(theta, direction, a0, a1)
        if not len(sel):
            return 0.0
        h = self._ink.left_fraction()[sel] * self._h0_um[sel]
        return float(np.mean(1.0 - np.exp(-h / h_sat_um)))

    def _cells_in(self, theta: float, direction: int, a0: float, a1: float) -> np.ndarray:
        """Indices, ascending, of the cells whose angle from theta along the direction is within
        [a0, a1]. The angle-sorted cells give the candidates, a margin wider; the rule is applied
        to those alone, so the cells and their order are those of the rule applied to all."""
        two_pi = 2 * math.pi
        if a1 - a0 >= math.pi:
            cand = np.arange(len(self._ang))
        else:
            margin = 1e-6
            if direction >= 0:
                lo, hi = theta + a0 - margin, theta + a1 + margin
            else:
                lo, hi = theta - a1 - margin, theta - a0 + margin
            srt = self._ang_sorted
            parts = []
            for shift in (-two_pi, 0.0, two_pi):
                i0, i1 = np.searchsorted(srt, (lo + shift, hi + shift)).tolist()
                if i1 > i0:
                    parts.append(self._by_angle[i0:i1])
            if not parts:
                return np.zeros(0, dtype=np.intp)
            cand = np.sort(np.concatenate(parts))
        rel = (direction * (self._ang[cand] - theta)) % two_pi
        out: np.ndarray = cand[(rel >= a0) & (rel <= a1)]
        return out


class HabitLog(NamedTuple):
    """Per hand update while polishing: where along the run, and the log of each press factor."""

    cycle_pos: np.ndarray  # (n,) cycles travelled
    theta_rad: np.ndarray  # (n,) the path angle
    posture: np.ndarray  # (n,) log posture factor
    sight: np.ndarray  # (n,) log sight factor
    noise: np.ndarray  # (n,) log noise factor
    darkness: np.ndarray  # (n,) what was seen ahead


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
        sight: InkSight | None = None,
    ) -> None:
        if cycles < 1:
            raise ValueError(f"cycles must be at least 1, got {cycles}")
        self.profile = profile
        self.circle = circle
        self.cycles = cycles
        self.posture = Posture.of(profile)
        self.sight = sight
        rng = np.random.default_rng(seed)
        self._scale = surface_scale if profile.adapts_to_surface else 1.0
        n = cycles + 2
        # Cycle-to-cycle the level wanders, but a trial's mean is the person's own level (within
        # noise_trial): an expert who pressed lightly all trial would not have erased the circle
        # in five cycles, as the thesis's experts did in every trial.
        z = rng.standard_normal(n)
        z = (z - z.mean()) * math.sqrt(n / (n - 1))
        trial = profile.noise_trial * float(rng.standard_normal())
        self._noise_level = np.clip(trial + profile.noise_cycle * z, -0.6, 0.6)
        self._speed_noise = np.clip(1 + profile.speed_noise * rng.standard_normal(n), 0.5, 1.5)
        self._radius = circle.radius_m + profile.path_jitter_m * rng.standard_normal(n)
        self._ripple_phase = rng.uniform(0, 2 * math.pi, size=(n, 2))
        self._friction_hint = friction_hint * (1 + 0.1 * rng.standard_normal())
        self._press0 = profile.press_n * self._scale
        self._hover = hover_m
        self.phase = OperatorPhase.REACH
        self._s = 0.0  # arc length travelled along the path (m)
        self._v = 0.0  # path speed (m/s)
        self._t_last: float | None = None
        self._ix = 0.0
        self._iy = 0.0
        self._lift_z = 0.0
        self._total_s = 2 * math.pi * circle.radius_m * cycles
        self._dark = 1.0  # before the first look: a freshly marked ring
        self._t_look = -math.inf
        self._log: list[tuple[float, float, float, float, float, float]] = []

    @property
    def finished(self) -> bool:
        return self.phase is OperatorPhase.DONE

    @property
    def cycles_done(self) -> float:
        return self._s / (2 * math.pi * self.circle.radius_m)

    def habit_log(self) -> HabitLog:
        a = np.asarray(self._log, dtype=float).reshape(-1, 6)
        return HabitLog(*(a[:, i].copy() for i in range(6)))

    def _start_point(self) -> np.ndarray:
        c = self.circle
        a = c.start_angle_rad
        return c.center_m + np.array([c.radius_m * math.cos(a), c.radius_m * math.sin(a), 0.0])

    def noise_factor(self, cycle_pos: float) -> float:
        """The press factor neither habit explains, at a position along the run (cycles)."""
        i = int(cycle_pos)
        frac = cycle_pos - i
        a, b = self._noise_level[i], self._noise_level[i + 1]
        level = a + (b - a) * (0.5 - 0.5 * math.cos(math.pi * frac))
        ph = self._ripple_phase[i]
        rip = 0.6 * math.sin(2 * math.pi * 2 * frac + ph[0]) + 0.4 * math.sin(
            2 * math.pi * 5 * frac + ph[1]
        )
        # 0.6² + 0.4² of unit sines have a std of √(0.26): scaled to noise_ripple.
        return (1 + level) * (1 + self.profile.noise_ripple * rip / math.sqrt(0.26))

    def sight_factors(self, darkness: float) -> tuple[float, float]:
        """(press, speed) factors for the darkness seen ahead."""
        p, s = self.profile.sight_press, self.profile.sight_speed
        d = min(max(darkness, 0.0), 1.0)
        return p[0] + (p[1] - p[0]) * d, s[0] + (s[1] - s[0]) * d

    def press_level(self, cycle_pos: float, theta_rad: float | None = None) -> float:
        """Pressing force (N) at a position along the run (cycles) and on the circle."""
        if theta_rad is None:
            theta_rad = (
                self.circle.start_angle_rad + 2 * math.pi * cycle_pos * self.circle.direction
            )
        sight_p, _ = self.sight_factors(self._dark)
        return (
            self._press0 * self.posture.press_at(theta_rad) * sight_p * self.noise_factor(cycle_pos)
        )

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
        if self.phase is OperatorPhase.POLISH:
            return self._polish_force(tool, dt)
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
            first_press = self.press_level(0.0, self.circle.start_angle_rad)
            err = start - pos
            f = np.array([k * err[0] - c * vel[0], k * err[1] - c * vel[1], -0.8 * first_press])
            if tool.contact_normal_n > 0.5 * first_press:
                self.phase = OperatorPhase.POLISH
            return f
        if self.phase is OperatorPhase.LIFT:
            if tool.pad_height_m > self._hover:
                self.phase = OperatorPhase.DONE
                return np.zeros(3)
            f = -c * vel
            f[2] = 12.0
            return f
        return np.zeros(3)

    def _look(self, tool: ToolState) -> None:
        if self.sight is None or tool.t_s - self._t_look < self.profile.sight_period_s:
            return
        self._t_look = tool.t_s
        p = self.profile
        self._dark = self.sight.darkness_ahead(
            tool.pos_m, self.circle.direction, p.sight_ahead_m, p.sight_h_sat_um
        )

    def _polish_force(self, tool: ToolState, dt: float) -> np.ndarray:
        p = self.profile
        self._look(tool)
        cyc = self.cycles_done
        i = min(int(cyc), self.cycles)
        c = self.circle
        theta = c.start_angle_rad + c.direction * self._s / c.radius_m
        sight_p, sight_v = self.sight_factors(self._dark)
        v_cruise = (
            p.speed_m_s * float(self._speed_noise[i]) * self.posture.speed_at(theta) * sight_v
        )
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
        radius = float(self._radius[i] + (self._radius[i + 1] - self._radius[i]) * (cyc - int(cyc)))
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
        cpos = min(cyc, self.cycles + 0.999)
        posture_p = self.posture.press_at(theta)
        noise = self.noise_factor(cpos)
        press = self._press0 * posture_p * sight_p * noise
        self._log.append(
            (cpos, theta, math.log(posture_p), math.log(sight_p), math.log(noise), self._dark)
        )
        moving = min(v / 0.02, 1.0)
        ff_t = p.damping_feel_n_s_per_m * v + self._friction_hint * press * moving
        ff_r = -3.0 * v * v / max(radius, 1e-3)  # centripetal: the felt inertia of the tool
        kp, kd, ki = p.grip_stiffness_n_per_m, p.grip_damping_n_s_per_m, p.grip_integral_n_per_m_s
        fx = ff_t * tx + ff_r * rx + kp * ex + kd * (v * tx - vx) + ki * self._ix
        fy = ff_t * ty + ff_r * ry + kp * ey + kd * (v * ty - vy) + ki * self._iy
        return np.array([fx, fy, -press])


class VarianceShares(NamedTuple):
    """Fractions of the press's log-variance owed to each habit (they sum to 1)."""

    posture: float
    sight: float
    noise: float


def variance_shares(logs: list[HabitLog], per_cycle_max: bool = False) -> VarianceShares:
    """Shares of posture, sight and noise in the press along the polish phase (every hand update
    of every trial), or, with `per_cycle_max`, at each cycle's strongest press.

    The three log factors add up to the log press and are drawn independently, so their variances
    add up to its variance (the covariances are reported away: each share is var_k / Σ var)."""
    rows: list[np.ndarray] = []
    for lg in logs:
        terms = np.stack([lg.posture, lg.sight, lg.noise], axis=1)
        if not len(terms):
            continue
        if per_cycle_max:
            cyc = np.floor(lg.cycle_pos).astype(int)
            total = terms.sum(axis=1)
            for k in np.unique(cyc):
                idx = np.flatnonzero(cyc == k)
                rows.append(terms[idx[int(np.argmax(total[idx]))]][None, :])
        else:
            rows.append(terms)
    if not rows:
        return VarianceShares(math.nan, math.nan, math.nan)
    var = np.concatenate(rows).var(axis=0)
    s = float(var.sum())
    if s <= 0:
        return VarianceShares(math.nan, math.nan, math.nan)
    return VarianceShares(*(float(v / s) for v in var))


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
