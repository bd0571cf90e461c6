"""The UR5 (CB3) arm, built from its published DH parameters and link masses.

The model is generated from these numbers, so it loads offline; geometry is primitive. Frames follow
standard DH: joint i turns about z of frame i-1, and frame i = frame i-1 · Rz(q_i) Tz(d_i) Tx(a_i)
Rx(alpha_i). Each MuJoCo body `link{i}` sits at frame i-1 with its hinge about local z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DHRow:
    d_m: float
    a_m: float
    alpha_rad: float


# Universal Robots, "DH parameters for calculations of kinematics and dynamics" (UR5, CB3).
UR5_DH: tuple[DHRow, ...] = (
    DHRow(0.089159, 0.0, math.pi / 2),
    DHRow(0.0, -0.425, 0.0),
    DHRow(0.0, -0.39225, 0.0),
    DHRow(0.10915, 0.0, math.pi / 2),
    DHRow(0.09465, 0.0, -math.pi / 2),
    DHRow(0.0823, 0.0, 0.0),
)
UR5_LINK_MASS_KG: tuple[float, ...] = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)
# Centres of mass in each link's DH frame (UR's published dynamics sheet).
UR5_LINK_COM_M: tuple[tuple[float, float, float], ...] = (
    (0.0, -0.02561, 0.00193),
    (0.2125, 0.0, 0.11336),
    (0.15, 0.0, 0.0265),
    (0.0, -0.0018, 0.01634),
    (0.0, 0.0018, 0.01634),
    (0.0, 0.0, -0.001159),
)
# Reflected rotor inertia of each joint's motor through its harmonic drive (ratio ~100): it makes
# the arm feel heavy to the contact, as a real geared arm does.
UR5_ROTOR_INERTIA_KGM2: tuple[float, ...] = (0.05,) * 6
UR5_JOINT_LIMIT_RAD = 2 * math.pi  # every CB3 joint turns ±360°
UR5_JOINT_SPEED_LIMIT_RAD_S: tuple[float, ...] = (math.pi,) * 6  # 180 °/s
UR5_JOINT_TORQUE_LIMIT_NM: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
# Joint servo (the robot's own motion controller): stiffness and damping of its velocity loop.
UR5_SERVO_KP: tuple[float, ...] = (6000.0, 6000.0, 4000.0, 1500.0, 1500.0, 800.0)
UR5_SERVO_KV: tuple[float, ...] = (150.0, 150.0, 100.0, 30.0, 30.0, 15.0)


def dh_transform(row: DHRow, q_rad: float) -> np.ndarray:
    """Homogeneous transform (4, 4) from frame i-1 to frame i."""
    ct, st = math.cos(q_rad), math.sin(q_rad)
    ca, sa = math.cos(row.alpha_rad), math.sin(row.alpha_rad)
    return np.array(
        [
            [ct, -st * ca, st * sa, row.a_m * ct],
            [st, ct * ca, -ct * sa, row.a_m * st],
            [0.0, sa, ca, row.d_m],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def forward_kinematics(q_rad: np.ndarray) -> np.ndarray:
    """Flange pose (4, 4) in the base frame for joint angles q (6,)."""
    t = np.eye(4)
    for row, q in zip(UR5_DH, q_rad, strict=True):
        t = t @ dh_transform(row, float(q))
    return t


def _fmt(v: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _quat_rx(angle_rad: float) -> tuple[float, float, float, float]:
    return (math.cos(angle_rad / 2), math.sin(angle_rad / 2), 0.0, 0.0)


def _link_inertia(mass_kg: float, length_m: float) -> tuple[float, float, float]:
    # A solid rod of radius 5 cm along its link, enough for dynamics that look right.
    r = 0.05
    axial = 0.5 * mass_kg * r * r
    transverse = mass_kg * (3 * r * r + length_m * length_m) / 12
    return (transverse, transverse, axial)


def arm_mjcf(flange_child: str) -> tuple[str, str]:
    """MJCF body tree of the arm (base to flange) and its actuators.

    `flange_child` is MJCF placed in the flange frame (the tool). Returns (bodies, actuators).
    """
    opened: list[str] = []
    prev_pos = (0.0, 0.0, 0.0)
    prev_quat = (1.0, 0.0, 0.0, 0.0)
    for i, (row, mass, com, armature) in enumerate(
        zip(UR5_DH, UR5_LINK_MASS_KG, UR5_LINK_COM_M, UR5_ROTOR_INERTIA_KGM2, strict=True),
        start=1,
    ):
        length = max(abs(row.a_m), abs(row.d_m), 0.06)
        inertia = _link_inertia(mass, length)
        # Visual geometry: a rod from this body's origin (frame i-1, after the hinge) to frame i.
        end = (row.a_m, 0.0, row.d_m)
        seg = (
            f'<geom type="capsule" fromto="0 0 0 {_fmt(end)}" size="0.045" '
            f'contype="0" conaffinity="0" group="1" rgba="0.6 0.65 0.7 1"/>'
            if math.hypot(row.a_m, row.d_m) > 1e-6
            else '<geom type="sphere" size="0.05" contype="0" conaffinity="0" group="1" '
            'rgba="0.6 0.65 0.7 1"/>'
        )
        # The link's DH frame is this body's frame moved by (a, 0, d) and turned by alpha; its COM
        # is given in that DH frame.
        com_in_body = np.array(end) + _rx(row.alpha_rad) @ np.array(com)
        opened.append(
            f'<body name="link{i}" pos="{_fmt(prev_pos)}" quat="{_fmt(prev_quat)}" gravcomp="1">'
            f'<joint name="joint{i}" type="hinge" axis="0 0 1" '
            f'range="{-UR5_JOINT_LIMIT_RAD} {UR5_JOINT_LIMIT_RAD}" armature="{armature}" '
            f'damping="0.5" ref="0"/>'
            f'<inertial pos="{_fmt(com_in_body)}" mass="{mass}" diaginertia="{_fmt(inertia)}"/>'
            f"{seg}"
        )
        prev_pos = end
        prev_quat = _quat_rx(row.alpha_rad)
    flange = (
        f'<body name="flange" pos="{_fmt(prev_pos)}" quat="{_fmt(prev_quat)}">'
        f'<site name="flange" size="0.005"/>{flange_child}</body>'
    )
    bodies = "".join(opened) + flange + "</body>" * len(opened)
    # The joint servo is a PD on the integrated velocity command with velocity feed-forward:
    # intvelocity gives kp·(∫q̇_cmd − q), velocity gives kv·(q̇_cmd − q̇); both take the same ctrl.
    acts = "".join(
        f'<intvelocity name="servo_p{i}" joint="joint{i}" kp="{kp}" kv="0" '
        f'actrange="{-UR5_JOINT_LIMIT_RAD} {UR5_JOINT_LIMIT_RAD}" '
        f'ctrlrange="{-vmax} {vmax}" forcerange="{-tau} {tau}"/>'
        for i, (kp, kv, vmax, tau) in enumerate(
            zip(
                UR5_SERVO_KP,
                UR5_SERVO_KV,
                UR5_JOINT_SPEED_LIMIT_RAD_S,
                UR5_JOINT_TORQUE_LIMIT_NM,
                strict=True,
            ),
            start=1,
        )
    ) + "".join(
        f'<velocity name="servo_d{i}" joint="joint{i}" kv="{kv}" '
        f'ctrlrange="{-vmax} {vmax}" forcerange="{-tau} {tau}"/>'
        for i, (kv, vmax, tau) in enumerate(
            zip(UR5_SERVO_KV, UR5_JOINT_SPEED_LIMIT_RAD_S, UR5_JOINT_TORQUE_LIMIT_NM, strict=True),
            start=1,
        )
    )
    return bodies, acts


def _rx(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
