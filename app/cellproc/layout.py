"""The latest snapshot as one float64 vector in shared memory, and the names of the cell's
segments.

The cell writes the vector after every tick (a seqlock, `ring.Vector`); the server rebuilds a
`controller.snapshot.Snapshot` from it without asking the cell anything. What changes rarely (the
latched trip, the admittance, the limits) comes as a `state` message instead, and the scene (body
poses, the ink map) has a slot of its own.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.cellproc.ring import segment_name
from controller.cell import ContactTruth, SimTruth
from controller.modes import Mode, Phase
from controller.record import COL, N_COLUMNS
from controller.snapshot import LoopTiming, Snapshot

HEAD = (
    "beat_ns",  # time.monotonic_ns() each time the cell's loop comes round
    "tick_ns",  # time.monotonic_ns() of the last tick that read the cell
    "seq",
    "t_s",
    "in_contact",
    "cp_x", "cp_y", "cp_z",  # the contact point (NaN before the first contact)
    "spindle",
    *LoopTiming._fields,
    "state_version",  # bumped with each `state` message the cell sends
    "stop_taken",  # the STOP slot's version that the cell has taken
    "stop_row",  # the ring row of the tick that took it
    "written",  # rows in the ring
    "operator_phase",  # the virtual operator's phase (NaN: none, or hardware)
    "operator_cycles",
    "pushing",
    "n_contacts",
    "simulated",
    "failed_ticks",
    "failing",  # ticks are tried and fail
)  # fmt: skip
H = {name: i for i, name in enumerate(HEAD)}
N_HEAD = len(HEAD)
N_VECTOR = N_HEAD + N_COLUMNS

# Segments: /dev/shm/polishcell-<cell id>-<pid>-<part>; the pid makes a restarted cell's
# segments new ones, whatever the old cell's resource tracker removes later.
PARTS = ("ring", "snap", "scene", "stop")


def segments(cell_id: str, pid: int) -> dict[str, str]:
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in cell_id)[:40]
    return {p: segment_name(safe, f"{pid}-{p}") for p in PARTS}


def pack(snap: Snapshot, beat_ns: int, tick_ns: int, extra: dict[str, float]) -> np.ndarray:
    v = np.full(N_VECTOR, math.nan)
    v[H["beat_ns"]] = beat_ns
    v[H["tick_ns"]] = tick_ns
    v[H["seq"]] = snap.seq
    v[H["t_s"]] = snap.t_s
    v[H["in_contact"]] = 1.0 if snap.in_contact else 0.0
    if snap.contact_point_m is not None:
        v[H["cp_x"] : H["cp_x"] + 3] = snap.contact_point_m
    v[H["spindle"]] = 1.0 if snap.spindle_on else 0.0
    for name, value in zip(LoopTiming._fields, snap.timing, strict=True):
        v[H[name]] = value
    truth = snap.truth
    v[H["simulated"]] = 0.0 if truth is None else 1.0
    if truth is not None:
        if truth.operator_phase is not None:
            v[H["operator_phase"]] = truth.operator_phase
        v[H["operator_cycles"]] = truth.operator_cycles
        v[H["pushing"]] = 1.0 if truth.pushing else 0.0
        v[H["n_contacts"]] = truth.contact.n_contacts
    for name, value in extra.items():
        v[H[name]] = value
    v[N_HEAD:] = snap.row
    return v


def unpack(v: np.ndarray, origin_m: np.ndarray, tripped: Any) -> Snapshot:
    """The snapshot the vector holds; `tripped` from the latest state message. Its truth has no
    scene: that is read from the scene's own slot."""
    row = v[N_HEAD:]
    row.flags.writeable = False
    cp = None if math.isnan(v[H["cp_x"]]) else v[H["cp_x"] : H["cp_x"] + 3].copy()
    timing = LoopTiming(
        int(v[H["ticks"]]),
        float(v[H["tick_compute_us_last"]]),
        float(v[H["tick_compute_us_mean"]]),
        float(v[H["achieved_hz"]]),
        float(v[H["lag_ms"]]),
        float(v[H["lag_p99_ms"]]),
        int(v[H["late_ticks"]]),
        float(v[H["rtf"]]),
    )
    truth = None
    if v[H["simulated"]] == 1.0:
        phase = v[H["operator_phase"]]
        truth = SimTruth(
            hand_force_n=row[COL["hand_x"] : COL["hand_x"] + 3],
            contact=ContactTruth(
                row[COL["contact_fx"] : COL["contact_fx"] + 3],
                float(row[COL["local_mu"]]),
                int(v[H["n_contacts"]]),
            ),
            ink_removed=float(row[COL["ink_removed"]]),
            operator_phase=None if math.isnan(phase) else int(phase),
            operator_cycles=float(v[H["operator_cycles"]]),
            pushing=v[H["pushing"]] == 1.0,
            scene=None,
        )
    return Snapshot(
        int(v[H["seq"]]),
        float(v[H["t_s"]]),
        Mode(int(row[COL["mode"]])),
        Phase(int(row[COL["phase"]])),
        row,
        origin_m,
        v[H["in_contact"]] == 1.0,
        cp,
        v[H["spindle"]] == 1.0,
        tripped,
        timing,
        truth,
    )
