"""Faults injected into the simulated cell, one model per fault, and the injector that applies them.

An engineer switches them on through `POST /api/v1/sim/faults` or `polishcell demo --fault`; the
controller knows nothing of them and meets each as it would meet the real thing:

- `dropout`: a sensor sends no new samples (its sequence number stays);
- `spikes`: one-sample outliers of `magnitude_n` along an axis, one every `interval_s`;
- `drift`: the sensor's bias grows by `rate_n_per_s`;
- `frozen`: the same sample again and again, under new sequence numbers;
- `nan`: the sensor sends NaN;
- `lost_commands`: the servo ignores the velocity commands it receives (all, or a `fraction`)
  and keeps its last set-point; the driver is not told;
- `workpiece_removed`: the workpiece is taken away from under the pad;
- `yank`: a person yanks the handle, `magnitude_n` (150 N) for `duration_s` (50 ms);
- `control_error`: the next control tick raises (the cell's reading raises inside it, as a
  driver's bug would).

Each may wait `after_s` before it starts; sensor faults and lost commands may last `duration_s`.
The reactions (tests/controller/test_fault_reactions.py), in ticks from the first tick whose reading
carries the fault to the tick that latches, at 500 Hz with the default 1 kHz sensors:

| fault               | reaction                     | event reason           | tool    | ticks  |
|---------------------|------------------------------|------------------------|---------|--------|
| `dropout`           | protective stop, latched     | `sensor_watchdog`      | holds   | 1 (a)  |
| `spikes`            | held back; a warning (b)     | `sensor_spike`         | goes on | 1      |
| `drift`             | warning at 3 N (c)           | `sensor_drift_warning` | goes on | (d)    |
|                     | protective stop at 10 N (c)  | `sensor_drift`         | holds   | (d)    |
| `frozen`            | protective stop, latched     | `sensor_frozen`        | holds   | 1 (e)  |
| `nan`               | protective stop, latched     | `nan`                  | holds   | 0      |
| `lost_commands`     | protective stop, latched (f) | `following_error`      | holds   | 19 (f) |
| `workpiece_removed` | latched 4 mm below contact   | `travel_below_contact` | up 5 mm | 61 (g) |
| `yank`              | force limit, latched         | `force_limit`          | up 5 mm | 1 (h)  |
| `control_error`     | the tick's guard latches     | `control_error`        | holds   | 0      |

(a) At the first tick its last new sample is more than 3 of its periods old: never more than 3
    sensor periods after the first tick without one (0 ticks at 125 Hz, 3 at 1 kHz).
(b) The wrench's spike gate holds back any one-sample jump; an outlier of 20 N or more (over the
    force limit too: it lasts one sample) is a warning, at most one a second per sensor, counting
    the rest. A jump still there at the next sample is a force, and the force limit judges it.
(c) The tare-relative bias is seen where nothing can touch the pad: F_env = F_h − F_int with the
    pad at least 5 mm above the workpiece, low-passed over 0.5 s. In contact the estimate holds
    and the force limit (80 N) is the guard.
(d) Within the low-pass's 0.5 s of the bias crossing 3 N and 10 N.
(e) The second sample in a row repeated exactly: a live sensor's noise never repeats six channels.
(f) Once the tool is 2 mm from where its commands put it (the velocity sent minus the velocity
    measured, integrated and forgotten over 0.2 s): 19 ticks after a 15 N push asks a robot at
    rest for 0.15 m/s. A `fraction` of 0.5 keeps it within 1 mm: it goes on.
(g) When the pad pressing 15 N into nothing has fallen 4 mm below the first contact (0.12 s).
    In a demonstration the person guides the tool: no contact is no hazard, and nothing trips.
(h) The spike gate holds the first sample of the step; at most 2 control periods (2 at 1 kHz).

Every stop switches the spindle off. Where the force readings are still trusted (a force limit,
the workpiece missing, a yank) the tool retracts 5 mm in +z through the safety layer's speed clamp
before it holds: a pad that stopped pressing with its spindle running burns a spot. Where they are
not (NaN, stale, frozen, drifting) it holds where it is. A warning latches nothing. Each is a safety
event, stored with its run; a faulted run keeps its samples up to the tick that latched.

A frozen sensor repeats its last sample under new sequence numbers: that is what an F/T sensor's
network board does when its measurement path hangs (an ATI Net F/T numbers its RDT packets itself
and goes on streaming them with the values stuck). A stream that stops keeps the old number: that
is a `dropout`.

A reset is refused (409) while a `dropout`, `frozen`, `nan` or `drift` fault is still on: the
readings it corrupts would trip the cell again at once. Any other fault still injected is named in
the reset's answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated, Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from controller.json_input import JsonInput

Sensor = Literal["handle", "flange"]
Axis = Literal["x", "y", "z"]
AXES: dict[str, int] = {"x": 0, "y": 1, "z": 2}
Component = Annotated[float, Field(ge=-1e3, le=1e3, allow_inf_nan=False)]
Duration = Annotated[
    float | None,
    Field(default=None, gt=0.0, le=3600.0, description="s of cell time; none: until cleared"),
]


class _Fault(JsonInput):
    model_config = ConfigDict(extra="forbid", frozen=True)

    after_s: float = Field(
        default=0.0,
        ge=0.0,
        le=3600.0,
        allow_inf_nan=False,
        description="switch it on this long after the request (s of cell time)",
    )


class Dropout(_Fault):
    """A sensor sends no new samples (its sequence number stays)."""

    fault: Literal["dropout"]
    sensor: Sensor
    duration_s: Duration = None


class Spikes(_Fault):
    """One-sample outliers of `magnitude_n` along a sensor axis, one every `interval_s`."""

    fault: Literal["spikes"]
    sensor: Sensor
    magnitude_n: float = Field(gt=0.0, le=1000.0, allow_inf_nan=False)
    axis: Axis = "z"
    interval_s: float = Field(default=0.25, ge=0.01, le=60.0, allow_inf_nan=False)
    duration_s: Duration = None


class Drift(_Fault):
    """The sensor's bias grows at `rate_n_per_s` along an axis (thermal drift, a loose cable)."""

    fault: Literal["drift"]
    sensor: Sensor
    rate_n_per_s: float = Field(
        ge=-100.0,
        le=100.0,
        allow_inf_nan=False,
        description="non-zero",
        json_schema_extra={"not": {"const": 0}},  # the schema says what the validator refuses
    )
    axis: Axis = "z"
    duration_s: Duration = None

    @field_validator("rate_n_per_s")
    @classmethod
    def _nonzero(cls, v: float) -> float:
        if v == 0.0:
            raise ValueError("a drift needs a non-zero rate (N/s)")
        return v


class Frozen(_Fault):
    """The same sample repeated under new sequence numbers."""

    fault: Literal["frozen"]
    sensor: Sensor
    duration_s: Duration = None


class NanValues(_Fault):
    """A sensor sends NaN."""

    fault: Literal["nan"]
    sensor: Sensor
    duration_s: Duration = None


class LostCommands(_Fault):
    """The servo ignores the velocity commands it receives (each one with probability `fraction`)
    and keeps its last set-point; the driver is not told."""

    fault: Literal["lost_commands"]
    fraction: float = Field(default=1.0, gt=0.0, le=1.0, allow_inf_nan=False)
    duration_s: Duration = None


class WorkpieceRemoved(_Fault):
    """The workpiece is taken away from under the pad (until cleared)."""

    fault: Literal["workpiece_removed"]


class Yank(_Fault):
    """A person yanks the handle: a sudden large force for a short time."""

    fault: Literal["yank"]
    magnitude_n: float = Field(default=150.0, gt=0.0, le=500.0, allow_inf_nan=False)
    direction: tuple[Component, Component, Component] = Field(
        default=(1.0, 0.0, 0.0),
        description="world frame, not all zero; scaled to unit length",
        json_schema_extra={"not": {"prefixItems": [{"const": 0}, {"const": 0}, {"const": 0}]}},
    )
    duration_s: float = Field(default=0.05, gt=0.0, le=2.0, allow_inf_nan=False)

    @field_validator("direction")
    @classmethod
    def _unit(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        # Scaled by its largest component first, so that a tiny direction (down to the smallest
        # float) is still a direction: its squares would underflow to a zero length.
        big = max(abs(c) for c in v)
        if big == 0.0:
            raise ValueError(f"direction must not be the zero vector, got {list(v)}")
        x, y, z = v[0] / big, v[1] / big, v[2] / big
        n = math.sqrt(x * x + y * y + z * z)
        return (x / n, y / n, z / n)


class ControlError(_Fault):
    """The next control tick raises: the cell's reading raises inside it (`SimTickError`), and
    the tick's guard latches a fault."""

    fault: Literal["control_error"]


class NoFault(JsonInput):
    """Clear every injected fault."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fault: Literal["none"]


SensorFault = Dropout | Spikes | Drift | Frozen | NanValues
Fault = SensorFault | LostCommands | WorkpieceRemoved | Yank | ControlError
InjectableFault = Annotated[Fault, Field(discriminator="fault")]
FaultRequest = Annotated[Fault | NoFault, Field(discriminator="fault")]
SENSOR_FAULTS = (Dropout, Spikes, Drift, Frozen, NanValues)
# Sensor faults that corrupt every reading while injected: a reset would trip again at once.
BLOCKS_RESET = (Dropout, Frozen, NanValues, Drift)


def describe(spec: Fault) -> str:
    """A fault in a few words, for messages."""
    where = f" on the {spec.sensor} sensor" if isinstance(spec, SENSOR_FAULTS) else ""
    match spec:
        case Spikes():
            what = f"spikes of {spec.magnitude_n:g} N every {spec.interval_s:g} s"
        case Drift():
            what = f"drift of {spec.rate_n_per_s:g} N/s along {spec.axis}"
        case LostCommands():
            what = f"lost commands ({spec.fraction:.0%})" if spec.fraction < 1 else "lost commands"
        case Yank():
            what = f"a yank of {spec.magnitude_n:g} N for {spec.duration_s * 1e3:g} ms"
        case _:
            what = spec.fault.replace("_", " ")
    return what + where


@dataclass(frozen=True)
class ActiveFault:
    """A fault as the cell holds it (times in cell time, s)."""

    id: int
    spec: Fault
    injected_t_s: float
    start_t_s: float  # switched on from here (`after_s` after the request)
    until_t_s: float | None  # None: until cleared (a yank: until its push ends)
    on: bool = False  # switched on already
    onset_t_s: float | None = None  # the first reading that carries it; None: not yet
    note: str = ""  # what it is doing now, where that is not obvious


class SensorFaults:
    """What is injected into one sensor; the sensor asks it about each sample it emits."""

    def __init__(self, on_acted: _Acted) -> None:
        self._acted = on_acted
        self.any = False
        self.dropout: ActiveFault | None = None
        self.frozen: ActiveFault | None = None
        self.nan: ActiveFault | None = None
        self.spikes: ActiveFault | None = None
        self.drift: ActiveFault | None = None
        self._next_spike_t = -math.inf

    def set(self, kind: str, fault: ActiveFault | None) -> None:
        setattr(self, kind, fault)
        if kind == "spikes":
            self._next_spike_t = -math.inf
        self.any = any(getattr(self, k) is not None for k in _SENSOR_KINDS)

    def drops(self, t_s: float) -> bool:
        """No new sample now."""
        f = self.dropout
        if f is None:
            return False
        self._acted(f.id)
        return True

    def apply(self, sample: np.ndarray, previous: np.ndarray, t_s: float) -> np.ndarray:
        """The sample (6,) as the faulty sensor emits it (`previous`: the last one emitted)."""
        if self.frozen is not None:
            self._acted(self.frozen.id)
            return previous  # the same values under a new sequence number
        if self.drift is not None:
            spec = self.drift.spec
            assert isinstance(spec, Drift)
            sample[AXES[spec.axis]] += spec.rate_n_per_s * (t_s - self.drift.start_t_s)
            self._acted(self.drift.id)
        if self.spikes is not None and t_s >= self._next_spike_t:
            spec = self.spikes.spec
            assert isinstance(spec, Spikes)
            sample[AXES[spec.axis]] += spec.magnitude_n
            self._next_spike_t = t_s + spec.interval_s
            self._acted(self.spikes.id)
        if self.nan is not None:
            sample[:] = math.nan
            self._acted(self.nan.id)
        return sample


_SENSOR_KINDS = ("dropout", "frozen", "nan", "spikes", "drift")
_KIND = {
    Dropout: "dropout",
    Frozen: "frozen",
    NanValues: "nan",
    Spikes: "spikes",
    Drift: "drift",
}


class _Acted:
    """Marks faults that acted during a step; their onset is that step's end."""

    def __init__(self) -> None:
        self.ids: set[int] = set()

    def __call__(self, fault_id: int) -> None:
        self.ids.add(fault_id)


class FaultInjector:
    """The faults injected into one simulated cell. Changed only from the loop's thread (through
    the cell); `active` is replaced whole, so other threads read a consistent tuple."""

    def __init__(self, seed: int) -> None:
        self.acted = _Acted()
        self.sensors = {"handle": SensorFaults(self.acted), "flange": SensorFaults(self.acted)}
        self.active: tuple[ActiveFault, ...] = ()
        self._next_id = 1
        self._rng = np.random.default_rng(seed + 7919)  # lost commands, apart from sensor noise
        self.lost: ActiveFault | None = None
        self.workpiece_removed: ActiveFault | None = None
        self.restore_pending = False  # cleared while the pad was below the workpiece top
        self.onsets: dict[int, float] = {}  # fault id → its onset, kept after it ends

    def add(self, spec: Fault, t_s: float) -> ActiveFault:
        """Hold a new fault, switched on at once unless it waits `after_s` (one of each kind
        per sensor: a new one replaces the old)."""
        start = t_s + spec.after_s
        duration = getattr(spec, "duration_s", None)
        fault = ActiveFault(
            self._next_id, spec, t_s, start, None if duration is None else start + duration
        )
        self._next_id += 1
        for old in self.active:
            if _same_slot(old.spec, spec):
                self.remove(old)
        self.active = (*self.active, fault)
        if spec.after_s <= 0.0:
            fault = self._switch_on(fault)
        return fault

    @property
    def waiting(self) -> bool:
        return any(not f.on for f in self.active)

    def due(self, t_s: float) -> list[ActiveFault]:
        """Switch on the faults whose time has come; returns them (switched on)."""
        due = [f for f in self.active if not f.on and t_s >= f.start_t_s]
        return [self._switch_on(f) for f in due]

    def _switch_on(self, fault: ActiveFault) -> ActiveFault:
        on = replace(fault, on=True)
        self.active = tuple(on if f.id == fault.id else f for f in self.active)
        self._wire(on)
        return on

    def remove(self, fault: ActiveFault) -> None:
        self.active = tuple(f for f in self.active if f.id != fault.id)
        if fault.on:
            self._unwire(fault.spec)

    def clear(self) -> tuple[ActiveFault, ...]:
        gone = self.active
        for f in gone:
            if f.on:
                self._unwire(f.spec)
        self.active = ()
        return gone

    def command_lost(self) -> bool:
        """Whether the servo ignores the command it is receiving now."""
        f = self.lost
        if f is None:
            return False
        spec = f.spec
        assert isinstance(spec, LostCommands)
        if spec.fraction < 1.0 and self._rng.random() >= spec.fraction:
            return False
        self.acted(f.id)
        return True

    def expire(self, t_s: float) -> list[ActiveFault]:
        """Drop faults whose time is up; returns them."""
        done = [f for f in self.active if f.until_t_s is not None and t_s >= f.until_t_s]
        for f in done:
            self.remove(f)
        return done

    def stepped(self, t_s: float) -> None:
        """A step ended at cell time t_s: faults that acted in it for the first time have their
        onset at t_s (the next reading carries them)."""
        if not self.acted.ids:
            return
        ids, self.acted.ids = self.acted.ids, set()
        for i in ids:
            self.onsets.setdefault(i, t_s)
        if any(f.id in ids and f.onset_t_s is None for f in self.active):
            self.active = tuple(
                replace(f, onset_t_s=t_s) if f.id in ids and f.onset_t_s is None else f
                for f in self.active
            )

    def blocking_reset(self) -> list[ActiveFault]:
        return [f for f in self.active if f.on and isinstance(f.spec, BLOCKS_RESET)]

    def _wire(self, fault: ActiveFault) -> None:
        spec = fault.spec
        if isinstance(spec, SENSOR_FAULTS):
            self.sensors[spec.sensor].set(_KIND[type(spec)], fault)
        elif isinstance(spec, LostCommands):
            self.lost = fault
        elif isinstance(spec, WorkpieceRemoved):
            self.workpiece_removed = fault

    def _unwire(self, spec: Fault) -> None:
        if isinstance(spec, SENSOR_FAULTS):
            self.sensors[spec.sensor].set(_KIND[type(spec)], None)
        elif isinstance(spec, LostCommands):
            self.lost = None
        elif isinstance(spec, WorkpieceRemoved):
            self.workpiece_removed = None


def _same_slot(a: Fault, b: Fault) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, SENSOR_FAULTS) and isinstance(b, SENSOR_FAULTS):
        return a.sensor == b.sensor
    return True
