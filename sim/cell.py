"""`MujocoCell`: the simulated polishing cell behind the `Cell` protocol.

The only module that steps MuJoCo. Each control period it applies the hand's force to the handle,
sets the local friction of the pad's pair, runs the physics steps, feeds both F/T sensors every step
and removes ink under the pad. Readouts are copies.

What runs at which rate (500 Hz control): physics every 1 ms and both sensors' sums with it; the
joint servo inside MuJoCo (an `intvelocity` and a `velocity` actuator per joint, one set-point each
period); the hand's force and the local friction at about 125 Hz; the Jacobian's inverse every
4 ticks; ink removal every `ink_update_period_s` (20 ms: the pad moves ~2 mm, a 30th of its
radius); the 3D view's scene at about 30 Hz. Both sensors are fed in one call while they sample
together (`FTSensorPair`), and the hand's update reuses the tick's reading of the tool.

The tick is Python-bound: two `mj_step` calls take about 9 µs of a ~95 µs tick on an idle
machine, and 40–50 µs of a ~213 µs tick (CPU time, `bench sim`) on a loaded 2-core one, where
84f6e1e measures ~274 µs and 3b762cf ~226 µs; so the tick avoids small numpy operations and
Python calls where plain floats do.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.cell import (
    CellCommand,
    CellInfo,
    CellReading,
    ContactTruth,
    SceneView,
    SensorSample,
    SimTruth,
)
from controller.commands import Extension
from controller.errors import CellError, ModeError
from controller.modes import Mode
from sim import scene
from sim.commands import (
    InjectedTickError,
    SimAttachOperator,
    SimClearFaults,
    SimDetachOperator,
    SimInjectFault,
    SimPush,
    SimSensorFault,
    SimSetWorkpiece,
    SimTickError,
)
from sim.faults import (
    ActiveFault,
    ControlError,
    Dropout,
    Fault,
    FaultInjector,
    NanValues,
    WorkpieceRemoved,
    Yank,
    describe,
)
from sim.ink import InkMap, InkSpec
from sim.operators import (
    OPERATORS,
    Circle,
    HumanPush,
    InkSight,
    OperatorPhase,
    ToolState,
    VirtualOperator,
)
from sim.sensors import FTSensor, FTSensorPair, FTSensorSpec
from sim.servo import effective_mass, tune_servo, wrap_angles
from sim.surfaces import WHITEBOARD, FrictionField, SurfaceSpec

_HOME_SEED_Q = np.array([3.1, -1.4, 2.1, -2.25, -1.5708, -1.6])
_SITE = mujoco.mjtObj.mjOBJ_SITE


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    surface: SurfaceSpec = WHITEBOARD
    ink: InkSpec = InkSpec()
    handle_sensor: FTSensorSpec = FTSensorSpec()
    flange_sensor: FTSensorSpec = FTSensorSpec()
    seed: int = 0
    orbit_speed_m_s: float = Field(default=2.0, ge=0.0, le=10.0, description="pad's own motion")
    home_height_m: float = Field(default=0.04, gt=0.005, le=0.3)
    max_tcp_speed_m_s: float = Field(default=0.25, gt=0.0, le=1.0)
    servo_bandwidth_rad_s: float = Field(default=200.0, ge=20.0, le=1000.0)
    servo_damping_ratio: float = Field(default=1.0, ge=0.3, le=10.0)
    servo_feedforward: bool = Field(default=True, description="velocity feed-forward in the servo")
    sensor_tick_average: bool = Field(
        default=True, description="a sample averages the whole control period, not only its own"
    )
    interpolate_from_steps: int = Field(
        default=1000,
        ge=2,
        le=1000,
        description="interpolate commands over periods of this many steps (measured: worse)",
    )
    ink_update_period_s: float = Field(default=0.02, gt=0.0, le=0.05)


class MujocoCell:
    """A UR5 polishing cell simulated in MuJoCo."""

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config or SimConfig()
        self.model = scene.build_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self._ft_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ft_flange")
        self._handle_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "handle")
        self._polisher_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "polisher")
        self._pair = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, "pad_workpiece")
        self._pad_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "pad")
        # Views into MjData's buffers (never reallocated), read every tick and copied out.
        d = self.data
        self._tcp_xpos = d.site_xpos[self._tcp]
        self._tcp_xmat = d.site_xmat[self._tcp]
        self._ft_xmat = d.site_xmat[self._ft_site].reshape(3, 3)
        self._polisher_cfrc = d.cfrc_ext[self._polisher_body, 3:6]
        self._handle_xfrc = d.xfrc_applied[self._handle_body, :3]
        self._pair_mu = m.pair_friction[self._pair, :2]
        self._sensordata = d.sensordata  # (12,): handle sensor's six, then the flange's
        self._ctrl = d.ctrl
        self.workpiece_origin = np.array(scene.WORKPIECE_CENTER_M, dtype=float)
        self.circle_center_world = self.workpiece_origin + np.array(
            [self.config.ink.center_m[0], self.config.ink.center_m[1], 0.0]
        )
        start = self.circle_center_world + np.array([self.config.ink.radius_m, 0.0, 0.0])
        self.home_tcp = start + np.array([0.0, 0.0, self.config.home_height_m])
        self.home_q = wrap_angles(scene.solve_home_pose_seeded(m, self.home_tcp, _HOME_SEED_Q))
        self.effective_mass_kg = effective_mass(m, self.home_q, self._polisher_body)
        tune_servo(
            m,
            self.home_q,
            self.config.servo_bandwidth_rad_s,
            self.config.servo_damping_ratio,
            self.config.servo_feedforward,
        )
        self._jac = np.zeros((6, m.nv))
        # The inverse Jacobian stacked twice (12, 6): one product gives the set-point of both
        # actuators of every joint (servo_p1..6 and servo_d1..6 take the same joint velocity).
        self._jinv2: np.ndarray = np.vstack((np.eye(6), np.eye(6)))
        self._jinv_age = 0
        self._qdot_cmd = np.zeros(12)
        self._qdot_prev = np.zeros(12)
        self._steps_per_sample = (1, 1)
        self._average_whole_tick = True
        self._jinv_refresh = 4
        self._orient_gain = 5.0
        self._sensor_sum = np.zeros(12)
        self._sum_handle = self._sensor_sum[0:6]  # views, so a tick slices nothing
        self._sum_flange = self._sensor_sum[6:12]
        self._vel6 = np.zeros(6)
        self._zero3 = np.zeros(3)
        self._vel_read = np.zeros(6)
        self._read: tuple[float, np.ndarray, np.ndarray] | None = None  # (t, pos, vel) read last
        self._view: SceneView | None = None
        self._view_count = 0
        self._body_names = tuple(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(m.nbody)
        )
        self._hand_age = 0
        self._mu = 1.0
        self._hand_every = 1
        self._period = 0.002
        self._nsub = 2
        self._spindle = False
        self._pushes: list[HumanPush] = []
        self.operator: VirtualOperator | None = None
        self._hand_force = np.zeros(3)
        self._ink_dt = 0.0
        self._truth = ContactTruth(np.zeros(3), 0.0, 0)
        self._rng = np.random.default_rng(self.config.seed)
        self._info = CellInfo(
            backend="mujoco",
            simulated=True,
            workpiece_origin_m=self.workpiece_origin.copy(),
            payload_flange_kg=scene.HOUSING_MASS_KG + scene.PAD_MASS_KG + scene.HANDLE_MASS_KG,
            payload_handle_kg=scene.HANDLE_MASS_KG,
            max_tcp_speed_m_s=self.config.max_tcp_speed_m_s,
            handle_rate_hz=self.config.handle_sensor.rate_hz,
            flange_rate_hz=self.config.flange_sensor.rate_hz,
        )
        self._vmax = self._info.max_tcp_speed_m_s
        self.faults = FaultInjector(self.config.seed)
        # An injected control error: (what it says, the cell time from which a reading raises).
        self._raise_at: tuple[str, float] | None = None
        self._workpiece_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "workpiece")
        self._workpiece_pos = m.geom_pos[self._workpiece_geom].copy()
        self.handle_sensor = FTSensor(
            self.config.handle_sensor, self._rng, self.faults.sensors["handle"]
        )
        self.flange_sensor = FTSensor(
            self.config.flange_sensor, self._rng, self.faults.sensors["flange"]
        )
        self._sensors = FTSensorPair(self.handle_sensor, self.flange_sensor)
        self.set_workpiece(self.config.surface, self.config.ink)
        self._reset_state()

    # --- Cell protocol ---------------------------------------------------------------------------
    @property
    def info(self) -> CellInfo:
        return self._info

    def connect(self, control_period_s: float) -> None:
        nsub = control_period_s / self.model.opt.timestep
        if nsub < 1 - 1e-9 or abs(nsub - round(nsub)) > 1e-6:
            raise CellError(
                f"control period must be a whole number of {self.model.opt.timestep * 1e3:g} ms "
                f"physics steps, got {control_period_s * 1e3:g} ms"
            )
        self._period = control_period_s
        self._nsub = int(round(nsub))
        dt = self.model.opt.timestep
        self._steps_per_sample = (
            max(1, int(round(1.0 / (self.config.handle_sensor.rate_hz * dt)))),
            max(1, int(round(1.0 / (self.config.flange_sensor.rate_hz * dt)))),
        )
        # The hand is updated at about 125 Hz whatever the control rate (a hand is far slower).
        self._hand_every = max(1, int(round(0.008 / control_period_s)))
        self._average_whole_tick = (
            self.config.sensor_tick_average and self._nsub < self.config.interpolate_from_steps
        )

    def read(self) -> CellReading:
        d = self.data
        if self._raise_at is not None and float(d.time) >= self._raise_at[1] - 1e-9:
            # Inside the control tick, as a driver's bug would: the tick's guard latches.
            detail, self._raise_at = self._raise_at[0], None
            raise InjectedTickError(detail)
        vel = self._vel_read
        mujoco.mj_objectVelocity(self.model, d, _SITE, self._tcp, vel, 0)
        hs, fs = self.handle_sensor, self.flange_sensor
        op = self.operator
        self._view_count -= 1  # the scene view is rebuilt at about 30 Hz of cell time
        view = self._view
        if self._view_count <= 0 or view is None:
            view = self._scene_view()
        t = float(d.time)
        pos = self._tcp_xpos.copy()
        lin_vel = vel[3:].copy()
        # The tool's state as read, until the physics steps again: the hand's update in `step`
        # sees the same state and takes it from here instead of reading it anew.
        self._read = (t, pos, lin_vel)
        # Sensor values and the hand force are replaced by new arrays, never written in place,
        # so handing them out without a copy is safe. Positional arguments: this runs every tick.
        return CellReading(
            t,
            pos,
            lin_vel,
            self._ft_xmat.copy(),
            SensorSample(hs.value, hs.seq, hs.t_sample_s),
            SensorSample(fs.value, fs.seq, fs.t_sample_s),
            self._spindle,
            SimTruth(
                self._hand_force,
                self._truth,
                self.ink.removed_fraction,
                int(op.phase) if op is not None else None,
                op.cycles_done if op is not None else 0.0,
                bool(self._pushes),
                view,
            ),
        )

    def send(self, command: CellCommand) -> CellCommand:
        """Resolve a TCP velocity into joint velocities for the arm's servo (tool kept down).

        The Jacobian's inverse is refreshed every few ticks: over 8 ms the arm's configuration
        changes by well under 0.1 %, and a 6×6 solve costs more than the rest of the command.
        """
        v = command.vel_m_s
        vx, vy, vz = v.tolist()
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz)) or v.shape != (3,):
            self.stop_motion()
            raise CellError(f"velocity command must be 3 finite numbers, got {v!r}")
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        vmax = self._vmax
        k = vmax / speed if speed > vmax else 1.0
        if self._jinv_age <= 0:
            jac = self._jac
            mujoco.mj_jacSite(self.model, self.data, jac[:3], jac[3:], self._tcp)
            jinv: np.ndarray
            try:
                jinv = np.linalg.inv(jac[:, :6])
            except np.linalg.LinAlgError:
                j = jac[:, :6]
                jinv = np.linalg.solve(j.T @ j + 1e-4 * np.eye(6), j.T)
            jinv2 = self._jinv2  # written in place (measured: 1.5 us; a new stack, 5.1)
            jinv2[0:6] = jinv
            jinv2[6:12] = jinv
            self._jinv_age = self._jinv_refresh
        self._jinv_age -= 1
        ex, ey, ez = scene.tool_down_error(self._tcp_xmat)
        g = self._orient_gain
        qdot = self._jinv2 @ np.array((vx * k, vy * k, vz * k, g * ex, g * ey, g * ez))
        limit = max(map(abs, qdot.tolist())) * (1.0 / math.pi)  # both halves are the same
        if limit > 1.0:
            qdot *= 1.0 / limit
            k /= limit
        # A lost command: the servo keeps its last set-point, and the driver is none the wiser.
        if self.faults.lost is None or not self.faults.command_lost():
            self._qdot_prev = self._qdot_cmd
            self._qdot_cmd = qdot
        return CellCommand(v * k if k != 1.0 else v)

    def step(self) -> None:
        m, d = self.model, self.data
        if self.faults.active and self.faults.waiting:
            for fault in self.faults.due(float(d.time)):
                self._switched_on(fault)
        hand = self._hand_force
        self._hand_age -= 1
        if self._hand_age <= 0 or self._pushes:
            # A hand's force changes slowly: it is recomputed at the hand rate, not every tick.
            self._hand_age = self._hand_every
            tool = self._tool_state()
            hand = self.operator.force(tool) if self.operator is not None else self._zero3
            hand = self._add_pushes(hand, tool)
            self._hand_force = hand
            self._handle_xfrc[:] = hand
            # Local friction under the pad: it varies over centimetres, the pad moves < 1 mm here.
            rel = tool.pos_m - self.workpiece_origin
            self._mu = self.friction.at(float(rel[0]), float(rel[1]))
            self._pair_mu[:] = self._mu
        mu = self._mu
        acc = self._sensor_sum
        sd = self._sensordata
        nsub = self._nsub
        q1 = self._qdot_cmd
        step = mujoco.mj_step
        if self._average_whole_tick:
            # The common case: both sensors average every physics step of the period, and the
            # servo holds one set-point over it.
            np.copyto(self._ctrl, q1)
            step(m, d)
            np.copyto(acc, sd)
            for _ in range(nsub - 1):
                step(m, d)
                acc += sd
            k_h = k_f = nsub
        else:
            k_h, k_f = self._substeps_general(q1)
        self._qdot_prev = q1
        t = float(d.time)
        if k_h == k_f:
            self._sensors.accumulate(acc, k_h, t)  # both sensors in one pass when it can
        else:
            self.handle_sensor.accumulate(self._sum_handle, k_h, t)
            self.flange_sensor.accumulate(self._sum_flange, k_f, t)
        # The pad's external force is its contact force (the hand pushes on the handle body).
        self._truth = ContactTruth(-self._polisher_cfrc, mu, d.ncon)
        self._ink_dt += self._period
        if self._ink_dt >= self.config.ink_update_period_s:
            self._remove_ink(self._ink_dt)
            self._ink_dt = 0.0
        if self.faults.active or self.faults.restore_pending:
            self._faults_stepped(t)

    def _substeps_general(self, q1: np.ndarray) -> tuple[int, int]:
        """The period's physics steps when a sensor averages only its own sample period, or the
        command is interpolated. Returns how many steps each sensor's sum holds."""
        m, d = self.model, self.data
        acc = self._sensor_sum
        acc[:] = 0.0
        sd = d.sensordata
        nsub = self._nsub
        # Each sensor's sample averages the physics steps of its own sample period (a DAQ's
        # anti-alias average), so a fast sensor read by a slower loop gives its latest sample.
        if self.config.sensor_tick_average:
            k_h = k_f = nsub
        else:
            k_h = min(self._steps_per_sample[0], nsub)
            k_f = min(self._steps_per_sample[1], nsub)
        first = nsub - max(k_h, k_f)
        same = k_h == k_f
        # The robot's controller interpolates the velocity command over the period (as a UR's
        # does between speedL set-points), so a slow control rate does not jerk the joints.
        q0 = self._qdot_prev
        ctrl = d.ctrl
        interpolate = nsub >= self.config.interpolate_from_steps
        if not interpolate:
            ctrl[:] = q1
        for j in range(1, nsub + 1):
            if interpolate:
                ctrl[:] = q0 + (q1 - q0) * (j / nsub) if j < nsub else q1
            mujoco.mj_step(m, d)
            if j > first:
                if same:
                    acc += sd
                else:
                    if j > nsub - k_h:
                        acc[0:6] += sd[0:6]
                    if j > nsub - k_f:
                        acc[6:12] += sd[6:12]
        return k_h, k_f

    def _scene_view(self) -> SceneView | None:
        """Body poses and the ink left, refreshed at about 30 Hz of cell time (for 3D views)."""
        self._view_count = max(1, int(1 / (30 * self._period)))
        d = self.data
        t = float(d.time)
        if self._view is None or t >= self._view.t_s:
            ink = self.ink
            self._view = SceneView(
                t_s=t,
                body_names=self._body_names,
                xpos=d.xpos.copy(),
                xquat=d.xquat.copy(),
                ink_xy=ink.ring_xy,
                ink_left=ink.left_fraction(),
                workpiece_origin=self.workpiece_origin,
                ink_cell_m=ink.cell_m,
            )
        return self._view

    def _add_pushes(self, hand: np.ndarray, tool: ToolState) -> np.ndarray:
        if not self._pushes:
            return hand
        angle = self.pad_angle_deg(tool.pos_m)
        for push in self._pushes:
            f = push.force_at(tool.t_s, angle)
            if f is not None:
                hand = hand + f
        self._pushes = [p for p in self._pushes if not p.expired(tool.t_s)]
        return hand

    def set_spindle(self, on: bool) -> bool:
        self._spindle = bool(on)
        return self._spindle

    def stop_motion(self) -> None:
        self._qdot_cmd = np.zeros(12)
        self._qdot_prev = np.zeros(12)
        self.data.ctrl[:12] = 0.0
        self.data.act[:6] = self.data.qpos[:6]

    def close(self) -> None:
        self.operator = None
        self._pushes.clear()

    # --- the simulation's own commands (sim/commands.py), from the loop -------------------------
    def apply_extension(self, command: Extension, mode: Mode) -> Any:
        """Carry out one of the simulation's commands between ticks; a `CellError` refuses a
        kind this cell does not know, a `ModeError` a new workpiece during a run."""
        match command:
            case SimAttachOperator(kind=kind, cycles=cycles, seed=seed):
                return self.attach_operator(kind, cycles, seed)
            case SimDetachOperator():
                self.detach_operator()
                return None
            case SimPush(force_n=f, duration_s=dur, sector_deg=sector):
                return self.push(np.asarray(f, dtype=float), dur, sector)
            case SimSetWorkpiece(surface=surface, ink=ink):
                if mode in (Mode.DEMONSTRATION, Mode.AUTONOMOUS):
                    raise ModeError("cannot change the workpiece during a run")
                self.set_workpiece(surface, ink)
                return None
            case SimSensorFault(which=which, fault=fault):
                self.sensor_fault(which, fault)
                return None
            case SimTickError(detail=detail, after_s=after_s):
                # From the next reading's time: the physics has stepped to it already.
                self._raise_at = (detail, float(self.data.time) + after_s)
                return None
            case SimInjectFault(fault=fault):
                return self.inject_fault(fault)
            case SimClearFaults():
                self._raise_at = None
                return self.clear_faults()
        raise CellError(
            f"{type(command).__name__} is not a command the simulated cell knows "
            "(its own are in sim/commands.py)"
        )

    @property
    def extension_busy(self) -> bool:
        """A person's push still acts, or a fault is injected (or still to come)."""
        return bool(self._pushes) or self._raise_at is not None or bool(self.active_faults)

    def reset_blockers(self) -> list[str]:
        return self.faults_blocking_reset()

    @property
    def injected_tick_error(self) -> tuple[str, float] | None:
        """A control error still to come: (what it says, the cell time from which a tick
        raises)."""
        return self._raise_at

    # --- simulation controls (only a simulated cell has these) -----------------------------------
    def attach_operator(self, kind: str, cycles: int, seed: int) -> VirtualOperator:
        try:
            profile = OPERATORS[kind]
        except KeyError:
            raise CellError(
                f"unknown virtual operator {kind!r}; expected one of {sorted(OPERATORS)}"
            ) from None
        scale = WHITEBOARD.ink_removal_per_pa / self.surface.ink_removal_per_pa
        circle = Circle(center_m=self.circle_center_world.copy(), radius_m=self.config.ink.radius_m)
        self.operator = VirtualOperator(
            profile,
            circle,
            cycles=cycles,
            seed=seed,
            surface_scale=scale,
            friction_hint=self.surface.friction_mean,
        )
        # The person sees the ink on this workpiece, in every demonstration (server or headless).
        self.operator.sight = InkSight(
            self.ink, self.info.workpiece_origin_m, self.ink.spec.center_m, scene.PAD_RADIUS_M
        )
        return self.operator

    def detach_operator(self) -> None:
        self.operator = None

    def push(
        self, force_n: np.ndarray, duration_s: float, sector_deg: tuple[float, float] | None = None
    ) -> HumanPush:
        f = np.asarray(force_n, dtype=float)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise CellError(f"push force must be 3 finite numbers, got {force_n!r}")
        if not (0.0 < duration_s <= 3600.0):
            raise CellError(f"push duration must be in (0, 3600] s, got {duration_s}")
        p = HumanPush(f.copy(), float(self.data.time), float(duration_s), sector_deg)
        self._pushes.append(p)
        return p

    def set_workpiece(self, surface: SurfaceSpec, ink: InkSpec | None = None) -> None:
        self.surface = surface
        placement = tuple(np.random.default_rng(self.config.seed).uniform(-0.1, 0.1, 2).tolist())
        self.friction = FrictionField(
            surface, scene.WORKPIECE_HALF_M, placement_m=(placement[0], placement[1])
        )
        self.ink = InkMap(ink or self.config.ink, scene.WORKPIECE_HALF_M)
        self._view_count = 0  # the next reading's scene shows the new part's ink
        self.recipe = scene.contact_recipe(
            surface.contact_stiffness_n_per_m, self.effective_mass_kg, n_contacts=4
        )
        self.model.pair_solref[self._pair] = self.recipe.solref

    def sensor_fault(self, which: str, fault: str) -> None:
        """Fault injection by name: "freeze" (a sensor stops sending), "nan" (it sends garbage),
        "none" (clear that sensor's faults)."""
        if which not in ("handle", "flange") or fault not in ("none", "freeze", "nan"):
            raise CellError(
                f"sensor fault must name handle|flange and none|freeze|nan, "
                f"got {which!r}, {fault!r}"
            )
        if fault == "none":
            for f in self.faults.active:
                if getattr(f.spec, "sensor", None) == which:
                    self.faults.remove(f)
            return
        body = {"fault": "dropout" if fault == "freeze" else "nan", "sensor": which}
        self.inject_fault(
            Dropout.model_validate(body) if fault == "freeze" else NanValues.model_validate(body)
        )

    # --- fault injection (sim/faults.py) ---------------------------------------------------------
    def inject_fault(self, spec: Fault) -> ActiveFault:
        """Switch a fault on, now or `after_s` of cell time from now; returns it as held."""
        if isinstance(spec, ControlError):
            raise CellError("a control error is injected into the control loop, not the cell")
        fault = self.faults.add(spec, float(self.data.time))
        if fault.on:
            self._switched_on(fault)
        return fault

    def _switched_on(self, fault: ActiveFault) -> None:
        """What a fault does to the cell itself when it is switched on."""
        spec = fault.spec
        if isinstance(spec, Yank):
            self.push(np.asarray(spec.direction) * spec.magnitude_n, spec.duration_s)
            self.faults.acted(fault.id)  # the push acts from the next step on
        elif isinstance(spec, WorkpieceRemoved):
            self.faults.restore_pending = False
            self.model.geom_pos[self._workpiece_geom] = self._workpiece_pos + [0.0, 0.0, -1.0]
            self.faults.acted(fault.id)

    def clear_faults(self) -> tuple[ActiveFault, ...]:
        """Switch every fault off. The workpiece comes back once the pad is above its top (at
        once if it is); a yank already under way runs its course."""
        gone = self.faults.clear()
        if any(isinstance(f.spec, WorkpieceRemoved) for f in gone):
            self.faults.restore_pending = True
            self._restore_workpiece()
        return gone

    @property
    def active_faults(self) -> tuple[ActiveFault, ...]:
        """The faults injected now (safe to read from any thread: replaced whole, never changed)."""
        faults = self.faults.active
        if self.faults.restore_pending:
            note = "cleared: the workpiece returns once the pad is above it"
            gone = ActiveFault(
                0, WorkpieceRemoved(fault="workpiece_removed"), 0.0, 0.0, None, True, note=note
            )
            return (*faults, gone)
        return faults

    def faults_blocking_reset(self) -> list[str]:
        """The injected faults that would trip the cell again at once after a reset."""
        return [describe(f.spec) for f in self.faults.blocking_reset()]

    def _faults_stepped(self, t_s: float) -> None:
        self.faults.stepped(t_s)
        self.faults.expire(t_s)
        if self.faults.restore_pending:
            self._restore_workpiece()

    def _restore_workpiece(self) -> None:
        pad_z = float(self.data.site_xpos[self._tcp][2])
        if pad_z >= float(self.workpiece_origin[2]) + 0.001:
            self.model.geom_pos[self._workpiece_geom] = self._workpiece_pos
            self.faults.restore_pending = False

    @property
    def contact(self) -> ContactTruth:
        return self._truth

    def pad_angle_deg(self, tcp_pos_m: np.ndarray) -> float:
        rel = tcp_pos_m - self.circle_center_world
        return math.degrees(math.atan2(float(rel[1]), float(rel[0]))) % 360.0

    @property
    def operator_finished(self) -> bool:
        return self.operator is not None and self.operator.phase is OperatorPhase.DONE

    # --- internals ---
    def _reset_state(self) -> None:
        d = self.data
        mujoco.mj_resetData(self.model, d)
        self._read = None
        d.qpos[:6] = self.home_q
        d.act[:6] = self.home_q
        mujoco.mj_forward(self.model, d)
        # Let the servo settle the tool's weight so sensors start at rest.
        for _ in range(300):
            mujoco.mj_step(self.model, d)
        d.time = 0.0
        self.handle_sensor.restart(0.0)
        self.flange_sensor.restart(0.0)
        # A first sample, so the very first read is a measurement rather than an empty register.
        self.handle_sensor.accumulate(d.sensordata[0:6].copy(), 1, 0.0)
        self.flange_sensor.accumulate(d.sensordata[6:12].copy(), 1, 0.0)

    def _tool_state(self) -> ToolState:
        d = self.data
        t = float(d.time)
        read = self._read
        if read is not None and read[0] == t:
            # Read this tick and the physics has not stepped since: the same state (arrays that
            # nothing writes in place), without a second velocity readout and copies (measured:
            # the tool's state 8.4 -> 3.7 us, every 4 ticks).
            _, pos, vel3 = read
        else:
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tcp, vel, 0)
            pos = d.site_xpos[self._tcp].copy()
            vel3 = vel[3:].copy()
        return ToolState(
            t_s=t,
            pos_m=pos,
            vel_m_s=vel3,
            pad_height_m=float(pos[2] - self.workpiece_origin[2]),
            contact_normal_n=-float(self._truth.force_n[2]),
        )

    def _remove_ink(self, dt_s: float) -> None:
        fn = -float(self._truth.force_n[2])
        if fn <= 0.0:
            return
        d = self.data
        pos = d.site_xpos[self._tcp]
        vel = self._vel6
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._tcp, vel, 0)
        v_t = math.hypot(vel[3], vel[4])
        orbit = self.config.orbit_speed_m_s if self._spindle else 0.0
        slide = math.sqrt(orbit * orbit + v_t * v_t)
        area = math.pi * scene.PAD_RADIUS_M**2
        rel_x = float(pos[0] - self.workpiece_origin[0])
        rel_y = float(pos[1] - self.workpiece_origin[1])
        self.ink.apply(
            rel_x,
            rel_y,
            scene.PAD_RADIUS_M,
            fn / area,
            slide,
            dt_s,
            self.surface.ink_removal_per_pa,
        )
