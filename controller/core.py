"""The control law for one tick, apart from all plumbing: reading in, velocity command out.

    wrench processing → mode / autonomous phase → F_ref → F_Δ = F_ref + F_int → admittance
    → safety (limits, clamps, back-off) → command

Pure computation on data: no cell, no threads, no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from controller.admittance import Admittance, AdmittanceParams, validate_params
from controller.cell import CellInfo, CellReading
from controller.config import AutonomousPlan, ControllerConfig
from controller.errors import ConfigError, ModeError
from controller.modes import Mode, ModeMachine, Phase
from controller.reference import ForceReferenceSource, ReferenceInput
from controller.safety import SafetyEvent, SafetyLimits, SafetyMonitor, TripReason
from controller.wrench import Wrench, WrenchProcessor

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False  # shared by every tick that outputs a zero force

# Autonomous approach: the tool is servoed in position to the point above the start, and begins
# its descent once it is there and at rest.
APPROACH_ARRIVED_M = 0.001  # distance to that point that counts as arrived
APPROACH_AT_REST_M_S = 0.003  # tool speed below which it counts as at rest
APPROACH_GAIN_PER_S = 3.0  # the servo's velocity per metre of position error

# An operator's own motion while idle, after a stop: slow, and through the same safety checks
# and clamps as every other command.
RETRACT_M = 0.02  # a retract lifts the tool this far above where it starts
RETRACT_SPEED_M_S = 0.01
JOG_SPEED_M_S = 0.005  # reduced speed: a fortieth of the speed limit
JOG_HOLD_S = 0.2  # a jog stops when no hold came for this long (cell time)


class TickOutput(NamedTuple):
    v_cmd: np.ndarray  # (3,) velocity sent to the cell
    f_ref: np.ndarray  # (3,)
    f_delta: np.ndarray  # (3,) exactly what went into the admittance (zero where nothing did)
    wrench: Wrench
    mode: Mode
    phase: Phase
    cycles: float
    event: SafetyEvent | None
    stop_motion: bool  # the cell should brake now (a trip without back-off)
    run_finished: bool  # an autonomous run reached its end this tick
    warnings: tuple[SafetyEvent, ...] = ()  # events that latch nothing


class _AutoStep(NamedTuple):
    """One tick of an autonomous run."""

    v: np.ndarray  # (3,) velocity before safety
    f_ref: np.ndarray  # (3,)
    f_delta: np.ndarray  # (3,) exactly what went into the admittance (zero where nothing did)
    finished: bool


class Controller:
    def __init__(self, config: ControllerConfig, info: CellInfo) -> None:
        self.config = config
        self.info = info
        period = config.period_s
        validate_params(
            config.admittance,
            payload_kg=info.payload_flange_kg,
            contact_stiffness_n_per_m=config.contact_stiffness_n_per_m,
            period_s=period,
            limits=config.admittance_limits,
        )
        self.period_s = period
        self.admittance = Admittance(config.admittance, period)
        self.wrench = WrenchProcessor(
            config.wrench, period, info.payload_handle_kg, info.payload_flange_kg
        )
        self.safety = SafetyMonitor(config.safety, info.handle_rate_hz, info.flange_rate_hz)
        self.modes = ModeMachine()
        self.phase = Phase.NONE
        self.contact_point: np.ndarray | None = None
        self.cycles = 0.0
        self.plan: AutonomousPlan | None = None
        self.source: ForceReferenceSource | None = None
        self._phase_t0 = 0.0
        self._theta_prev = 0.0
        self._theta_unwrapped = 0.0
        self._f_ref = np.zeros(3)
        self._f_ramp_from = np.zeros(3)
        self._approach_descending = False
        self._backoff_from_z: float | None = None
        self._brake_pending = False
        self._tare_acc: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._tare_pending = False
        self._tare_last_seq: tuple[int, int] = (-1, -1)
        self._last_wrench: Wrench | None = None
        self._t = 0.0
        self._v_sent: np.ndarray | None = None  # (3,) what the cell applied last tick
        self._surface_z = float(info.workpiece_origin_m[2])
        self._z: float | None = None  # the tool's height at the last tick
        self._lift_to_z: float | None = None  # a retract under way: the height it ends at
        self._jog_v: tuple[float, float, float] | None = None  # a jog under way: its velocity
        self._jog_until = 0.0  # cell time its last hold lasts to

    # --- commands (called by the loop between ticks) ---------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.modes.mode

    def set_admittance(self, params: AdmittanceParams) -> None:
        validate_params(
            params,
            payload_kg=self.info.payload_flange_kg,
            contact_stiffness_n_per_m=self.config.contact_stiffness_n_per_m,
            period_s=self.period_s,
            limits=self.config.admittance_limits,
        )
        self.admittance.set_params(params)

    def set_safety_limits(self, limits: SafetyLimits) -> None:
        self.safety.set_limits(limits)

    def start_demonstration(self) -> None:
        self._require_tared()
        self.modes.transition(Mode.DEMONSTRATION)
        self.phase = Phase.NONE
        self.contact_point = None
        self.cycles = 0.0
        self.admittance.reset()

    def start_autonomous(self, plan: AutonomousPlan, source: ForceReferenceSource) -> None:
        self._require_tared()
        if plan.direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {plan.direction}")
        self.modes.transition(Mode.AUTONOMOUS)
        self.plan = plan
        self.source = source
        source.reset()
        self.phase = Phase.APPROACH
        self._approach_descending = False
        self.contact_point = None
        self.cycles = 0.0
        self._f_ref = np.zeros(3)
        self._phase_t0 = self._t
        self.admittance.reset()

    def stop(self) -> None:
        """End a demonstration or an autonomous run; the robot holds still."""
        if self.mode in (Mode.DEMONSTRATION, Mode.AUTONOMOUS):
            self.modes.transition(Mode.IDLE)
        elif self.mode is Mode.FAULT:
            raise ModeError("the cell is in fault; reset it first")
        self._to_idle()

    def protective_stop(self, by: str = "") -> SafetyEvent:
        """The software protective stop (the emergency stop is the hard-wired one)."""
        detail = f"protective stop pressed by {by}" if by else "protective stop pressed"
        event = self.safety.trip(self._t, TripReason.PROTECTIVE_STOP, detail)
        self._brake_pending = True
        self._lift_to_z = None
        self._jog_v = None
        self.modes.fault()
        self.phase = Phase.NONE
        self._backoff_from_z = None
        return event

    def cell_fault(self, detail: str, reason: TripReason = TripReason.CELL) -> SafetyEvent:
        """The cell refused a command, or a tick failed (`TripReason.CONTROL`): trip, brake and
        hold."""
        event = self.safety.trip(self._t, reason, detail)
        self._brake_pending = True
        self.modes.fault()
        self.phase = Phase.NONE
        self._backoff_from_z = None
        return event

    def reset(self, blocked_by: list[str] | None = None) -> None:
        """Clear a latched fault. `blocked_by`: what would trip the cell again at once (faults a
        simulation still injects); the reset is refused, naming them."""
        if self.mode is not Mode.FAULT:
            raise ModeError(f"nothing to reset: the cell is {self.mode.name.lower()}")
        if blocked_by:
            raise ModeError(
                "reset refused: still injected, " + "; ".join(blocked_by) + ", which would trip "
                "the cell again at once; clear the injected faults first"
            )
        self.safety.reset()
        self.wrench.restart_filters()
        self.modes.reset()
        self._to_idle()

    def retract(self) -> None:
        """Lift the tool straight up, slowly, `RETRACT_M` above where it is (idle only)."""
        self._require_idle_motion("retract")
        z = self._z
        if z is None:
            raise ModeError("no reading yet: the cell's position is not known")
        self._jog_v = None
        self._lift_to_z = z + RETRACT_M
        self.phase = Phase.LIFT

    def jog(self, direction: tuple[float, float, float]) -> None:
        """Start a jog along a unit axis, or hold the one under way (idle only)."""
        self._require_idle_motion("jog")
        d = tuple(float(c) for c in direction)
        if len(d) != 3 or sorted(abs(c) for c in d) != [0.0, 0.0, 1.0]:
            raise ConfigError(f"a jog's direction is one axis, +1 or -1 on it: not {direction}")
        self._lift_to_z = None
        self._jog_v = (d[0] * JOG_SPEED_M_S, d[1] * JOG_SPEED_M_S, d[2] * JOG_SPEED_M_S)
        self._jog_until = self._t + JOG_HOLD_S
        self.phase = Phase.JOG

    def jog_hold(self) -> None:
        if self.phase is not Phase.JOG or self.mode is not Mode.IDLE:
            raise ModeError("no jog under way to hold: it stopped (start it again)")
        self._jog_until = self._t + JOG_HOLD_S

    def jog_stop(self) -> None:
        """End a jog or a retract: the tool holds where it is."""
        if self.mode is Mode.IDLE and self.phase in (Phase.JOG, Phase.LIFT):
            self._end_idle_motion()

    def _require_idle_motion(self, what: str) -> None:
        if self.mode is Mode.FAULT:
            raise ModeError(f"cannot {what}: a stop is latched, reset it first")
        if self.mode is not Mode.IDLE:
            raise ModeError(f"cannot {what} during {self.mode.name.lower()}; stop the run first")
        if self._tare_pending:
            raise ModeError(f"cannot {what} while taring")

    def _end_idle_motion(self) -> None:
        self._lift_to_z = None
        self._jog_v = None
        self.phase = Phase.NONE

    def request_tare(self) -> None:
        if self._last_wrench is not None and self._last_wrench.in_contact:
            raise ModeError("cannot tare in contact: lift the tool off the workpiece first")
        if self.mode in (Mode.DEMONSTRATION, Mode.AUTONOMOUS):
            raise ModeError(f"cannot tare during {self.mode.name.lower()}; stop the run first")
        self._tare_acc = []
        self._tare_pending = True

    @property
    def tare_pending(self) -> bool:
        return self._tare_pending

    def _require_tared(self) -> None:
        if not self.wrench.tared or self._tare_pending:
            raise ModeError("sensors are not tared yet")

    def _to_idle(self) -> None:
        self.phase = Phase.NONE
        self._lift_to_z = None
        self._jog_v = None
        self.plan = None
        self.source = None
        self._backoff_from_z = None
        self.admittance.reset()

    def command_sent(self, v_applied: np.ndarray) -> None:
        """What the cell applied of this tick's command (3,), for the next tick's following
        check."""
        self._v_sent = v_applied

    # --- the tick ---
    def update(self, r: CellReading) -> TickOutput:
        self._t = r.t_s
        safety = self.safety
        event: SafetyEvent | None = None
        warnings: tuple[SafetyEvent, ...] = ()
        # The reading as lists, once: the safety checks and the wrench read the same lists.
        h, f = r.handle.wrench.tolist(), r.flange.wrench.tolist()
        pos, vel = r.tcp_pos_m.tolist(), r.tcp_vel_m_s.tolist()
        self._z = pos[2]
        if not safety.latched:
            event, warning = safety.check_tick(r, h, f, pos, vel, self._v_sent, self.period_s)
            if warning is not None:
                warnings = (warning,)
        if self._tare_pending:
            self._collect_tare(r)
        w = self.wrench.update_lists(h, f, r.sensor_rot, vel)
        self._last_wrench = w
        if event is None and not safety.latched and self.wrench.tared:
            event = safety.check_forces(r.t_s, w.max_force_n, w.max_force_label)
            z = pos[2]
            if event is None and self.modes.mode is not Mode.IDLE:
                cp = self.contact_point
                event = safety.check_travel(r.t_s, z, None if cp is None else float(cp[2]))
            if event is None and not self._tare_pending:
                height = z - self._surface_z
                event, warning = safety.check_drift(r.t_s, w.f_env, height, self.period_s)
                if warning is not None:
                    warnings = (*warnings, warning)
        if event is not None and self.modes.mode is not Mode.FAULT:
            self._brake_pending = True
            self._lift_to_z = None
            self._jog_v = None
            self.modes.fault()
            self.phase = Phase.BACKOFF if event.backoff else Phase.NONE
            self._backoff_from_z = float(r.tcp_pos_m[2]) if event.backoff else None
            self.admittance.reset()

        mode = self.modes.mode
        f_ref = _ZERO3
        finished = False
        stop_motion = False
        if mode is Mode.DEMONSTRATION:
            if w.in_contact and self.contact_point is None:
                self.contact_point = r.tcp_pos_m.copy()
            f_delta = w.f_int
            # Floats from the wrench through the admittance to the clamp (the same arithmetic as
            # on arrays, without an array between them).
            fx, fy, fz = f_delta.tolist()
            vx, vy, vz = self.admittance.update_xyz(fx, fy, fz)
        else:
            if mode is Mode.FAULT:
                v = self._fault_motion(r)
                # Brake once, when the motion of the fault ends; then the robot holds where it is.
                stop_motion = self._brake_pending and not v.any()
                if stop_motion:
                    self._brake_pending = False
                    safety.restart_following()  # the brake resets the servo's set-point
                f_delta = _ZERO3
            elif mode is Mode.IDLE:
                v = self._idle_motion(r.t_s, pos[2], w.in_contact)
                f_delta = _ZERO3
            else:
                v, f_ref, f_delta, finished = self._autonomous(r, w)
            vx, vy, vz = v.tolist()
        v_cmd = safety.clamp_xyz(vx, vy, vz, pos)
        return TickOutput(
            v_cmd,
            f_ref,
            f_delta,
            w,
            self.mode,
            self.phase,
            self.cycles,
            event,
            stop_motion,
            finished,
            warnings,
        )

    def _idle_motion(self, t: float, z: float, in_contact: bool) -> np.ndarray:
        """The operator's retract or jog, or nothing: the robot holds still."""
        if self.phase is Phase.LIFT:
            assert self._lift_to_z is not None
            if z < self._lift_to_z:
                return np.array([0.0, 0.0, RETRACT_SPEED_M_S])
            self._end_idle_motion()
        elif self.phase is Phase.JOG:
            assert self._jog_v is not None
            if t <= self._jog_until:
                vx, vy, vz = self._jog_v
                if in_contact and vz < 0.0:
                    # A jog never presses: toward the part it ends at contact.
                    self._end_idle_motion()
                    return _ZERO3
                return np.array([vx, vy, vz])
            self._end_idle_motion()  # the holds lapsed: the button was let go, or the link lost
        return _ZERO3

    def _collect_tare(self, r: CellReading) -> None:
        # Only fresh samples count: a register read twice, or before the first sample, is not data.
        seqs = (r.handle.seq, r.flange.seq)
        if seqs == self._tare_last_seq:
            return
        self._tare_last_seq = seqs
        self._tare_acc.append((r.handle.wrench, r.flange.wrench, r.sensor_rot))
        if len(self._tare_acc) >= self.config.tare_ticks:
            h = np.mean([a[0] for a in self._tare_acc], axis=0)
            f = np.mean([a[1] for a in self._tare_acc], axis=0)
            rot = self._tare_acc[-1][2]
            self.wrench.tare(h, f, rot)
            self.safety.restart_drift()
            self._tare_acc = []
            self._tare_pending = False

    def _fault_motion(self, r: CellReading) -> np.ndarray:
        lim = self.safety.limits
        if self._backoff_from_z is not None:
            if float(r.tcp_pos_m[2]) < self._backoff_from_z + lim.backoff_m:
                return np.array([0.0, 0.0, lim.backoff_speed_m_s])
            self._backoff_from_z = None
            self.phase = Phase.NONE
        return np.zeros(3)

    def _angle(self, pos: np.ndarray) -> float:
        assert self.plan is not None
        c = self.plan.circle_center_m
        return math.atan2(float(pos[1]) - c[1], float(pos[0]) - c[0])

    @staticmethod
    def _path_force(pos: np.ndarray, vel: np.ndarray, plan: AutonomousPlan) -> np.ndarray:
        """The path guide, in the surface plane only: a radial spring toward the circle, and a
        damper toward the demonstrated speed along it.

        A learned force reference sets how hard and how fast. Nothing in it holds the pad on the
        circle (the expert's own radial corrections are millimetres, too few to learn a restoring
        force from): a pass faster than the expert's lacks centripetal force and spirals out. And
        nothing in it answers friction it did not expect: where a person's push raises the normal
        force on a rough spot, friction can exceed the learned tangential force and the pass
        stalls. The damper adds k_v·(v_demo − v_t) along the path, so the net damping there is
        b_t + k_v and a stall gets k_v·v_demo to break free with.
        """
        kr, kv = plan.path_stiffness_n_per_m, plan.speed_gain_n_s_per_m
        c = plan.circle_center_m
        dx, dy = float(pos[0]) - c[0], float(pos[1]) - c[1]
        rho = math.hypot(dx, dy)
        if rho < 1e-6 or (kr <= 0.0 and (kv <= 0.0 or plan.speed_m_s is None)):
            return _ZERO3
        ux, uy = dx / rho, dy / rho
        f_r = -kr * (rho - plan.radius_m)
        fx, fy = f_r * ux, f_r * uy
        if kv > 0.0 and plan.speed_m_s is not None:
            tx, ty = -uy * plan.direction, ux * plan.direction  # along the path
            v_t = float(vel[0]) * tx + float(vel[1]) * ty
            f_t = kv * (plan.speed_m_s - v_t)
            fx += f_t * tx
            fy += f_t * ty
        return np.array([fx, fy, 0.0])

    # --- autonomous mode: one method per phase ---------------------------------------------------
    def _autonomous(self, r: CellReading, w: Wrench) -> _AutoStep:
        plan = self.plan
        source = self.source
        if plan is None or source is None:
            raise ModeError("autonomous mode without a plan")
        if self.phase is Phase.APPROACH:
            return self._approach(r, w, plan)
        self._track_cycles(r.tcp_pos_m, plan)
        # A phase that ends hands over within the same tick: touchdown → polish → retract.
        f_ref = self._f_ref
        path = _ZERO3
        if self.phase is Phase.TOUCHDOWN:
            f_ref = self._touchdown(r.t_s, plan)
        if self.phase is Phase.POLISH:
            f_ref, path = self._polish(r, w, plan, source)
        if self.phase is Phase.RETRACT:
            retract = self._retract(r, plan)
            if retract is None:
                return _AutoStep(np.zeros(3), np.zeros(3), np.zeros(3), True)
            f_ref = retract
        return self._admit(f_ref, f_ref + w.f_int + path)

    def _admit(self, f_ref: np.ndarray, f_delta: np.ndarray) -> _AutoStep:
        """Drive the admittance with F_Δ; the step records exactly that F_Δ."""
        return _AutoStep(self.admittance.update(f_delta), f_ref, f_delta, False)

    def _approach(self, r: CellReading, w: Wrench, plan: AutonomousPlan) -> _AutoStep:
        """Servo to the point above the start; once there and at rest, descend under admittance
        until contact, which begins the touchdown."""
        pos = r.tcp_pos_m
        if not self._approach_descending:
            above = np.array(plan.start_point_m) + np.array([0.0, 0.0, plan.approach_height_m])
            err = above - pos
            arrived = float(np.linalg.norm(err)) < APPROACH_ARRIVED_M
            if arrived and float(np.linalg.norm(r.tcp_vel_m_s)) < APPROACH_AT_REST_M_S:
                self._approach_descending = True
                self.admittance.reset()
            else:
                v = err * APPROACH_GAIN_PER_S
                n = float(np.linalg.norm(v))
                if n > plan.approach_speed_m_s:
                    v *= plan.approach_speed_m_s / n
                # A position servo: nothing goes into the admittance.
                return _AutoStep(v, np.zeros(3), np.zeros(3), False)
        b_z = self._b_z
        f_ref = np.array([0.0, 0.0, -b_z * plan.descent_speed_m_s])
        if w.in_contact:
            self.contact_point = pos.copy()
            self.phase = Phase.TOUCHDOWN
            self._phase_t0 = r.t_s
            self._theta_prev = self._angle(pos)
            self._theta_unwrapped = 0.0
            f_ref = np.array([0.0, 0.0, -min(plan.touch_force_n, b_z * plan.descent_speed_m_s)])
            self._f_ref = f_ref
        return self._admit(f_ref, f_ref + w.f_int)

    def _touchdown(self, t: float, plan: AutonomousPlan) -> np.ndarray:
        """Hold the touch force for a while, then begin polishing from it."""
        f_ref = self._f_ref
        if t - self._phase_t0 >= plan.touchdown_s:
            self._ramp_into(Phase.POLISH, t, f_ref)
        return f_ref

    def _polish(
        self, r: CellReading, w: Wrench, plan: AutonomousPlan, source: ForceReferenceSource
    ) -> tuple[np.ndarray, np.ndarray]:
        """F_ref ramps from the touch force to the source's; the path guide ramps in with it.
        Returns (F_ref, path guide force)."""
        assert self.contact_point is not None
        t, pos = r.t_s, r.tcp_pos_m
        x = ReferenceInput(
            t, pos - self.contact_point, r.tcp_vel_m_s, w.f_env, w.mu, self._theta_unwrapped
        )
        target = np.asarray(source.reference(x), dtype=float)
        k = self._ramp(t, plan)
        f_ref = self._f_ramp_from + k * (target - self._f_ramp_from)
        self._f_ref = f_ref
        path = k * self._path_force(pos, r.tcp_vel_m_s, plan)
        if self.cycles >= plan.cycles:
            self._ramp_into(Phase.RETRACT, t, f_ref)
        return f_ref, path

    def _retract(self, r: CellReading, plan: AutonomousPlan) -> np.ndarray | None:
        """F_ref ramps to zero, then lifts; None once the tool is clear (the run is over)."""
        assert self.contact_point is not None
        k = self._ramp(r.t_s, plan)
        f_ref = (1 - k) * self._f_ramp_from
        if k >= 1.0:
            f_ref = np.array([0.0, 0.0, self._b_z * plan.retract_speed_m_s])
        if float(r.tcp_pos_m[2]) >= float(self.contact_point[2]) + plan.retract_height_m:
            self.modes.transition(Mode.IDLE)
            self._to_idle()
            return None
        return f_ref

    def _ramp_into(self, phase: Phase, t: float, f_ref: np.ndarray) -> None:
        self.phase = phase
        self._phase_t0 = t
        self._f_ramp_from = f_ref.copy()

    def _ramp(self, t: float, plan: AutonomousPlan) -> float:
        """How far the current phase's ramp has come, 0 to 1."""
        return 1.0 if plan.ramp_s <= 0 else min((t - self._phase_t0) / plan.ramp_s, 1.0)

    def _track_cycles(self, pos: np.ndarray, plan: AutonomousPlan) -> None:
        """In contact phases: the unwrapped angle about the circle's centre, and cycles done."""
        theta = self._angle(pos)
        d = theta - self._theta_prev
        if d > math.pi:
            d -= 2 * math.pi
        elif d < -math.pi:
            d += 2 * math.pi
        self._theta_prev = theta
        self._theta_unwrapped += d * plan.direction
        self.cycles = max(self._theta_unwrapped, 0.0) / (2 * math.pi)

    @property
    def _b_z(self) -> float:
        return self.admittance.params.damping_n_s_per_m[2]
