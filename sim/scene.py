"""The polishing cell's MuJoCo scene: UR5, polisher with pad and handle, two F/T sensors, workpiece.

Contact recipe (see FIELD-NOTES): MuJoCo's default soft contact adds a damping push to the normal
force of a sliding contact that is far larger than the load, so a sliding pad hops. The pad
therefore touches the workpiece only through an explicit pair with an elliptic cone, a high
impratio, a constant tiny impedance d, direct (negative) solref computed from the pad body's
effective mass and the contact count, and a sharp but lightly damped friction direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from sim.ur5 import arm_mjcf

TIMESTEP_S = 0.001
WORKPIECE_CENTER_M = (0.45, 0.10, 0.02)  # world position of the workpiece top centre
WORKPIECE_HALF_M = 0.2  # square board, 400 mm
PAD_RADIUS_M = 0.0625  # 125 mm pad (Bosch GEX 125)
PAD_HALF_THICK_M = 0.006
HOUSING_MASS_KG = 1.3
PAD_MASS_KG = 0.3
HANDLE_MASS_KG = 0.3
# Tool stack along the flange's z axis (which points down when the tool points down).
HOUSING_LEN_M = 0.12
PAD_FACE_Z_M = HOUSING_LEN_M + 2 * PAD_HALF_THICK_M  # pad face, flange frame
HANDLE_POS_M = (0.07, 0.0, 0.04)  # handle sensor position on the housing's side, flange frame

CONTACT_IMPEDANCE = 1e-3
CONTACT_DAMPING_RATIO = 0.7
FRICTION_DIR_DAMPING_PER_S = 100.0


def tool_mjcf() -> str:
    pad_z = HOUSING_LEN_M + PAD_HALF_THICK_M
    return (
        '<body name="polisher" pos="0 0 0">'
        '<site name="ft_flange" size="0.01" rgba="1 0.5 0 1"/>'
        f'<geom name="housing" type="cylinder" size="0.045 {HOUSING_LEN_M / 2}" '
        f'pos="0 0 {HOUSING_LEN_M / 2}" mass="{HOUSING_MASS_KG}" contype="0" conaffinity="0" '
        'rgba="0.1 0.35 0.6 1"/>'
        f'<geom name="pad" type="cylinder" size="{PAD_RADIUS_M} {PAD_HALF_THICK_M}" '
        f'pos="0 0 {pad_z}" mass="{PAD_MASS_KG}" contype="0" conaffinity="0" '
        'rgba="0.2 0.2 0.2 1"/>'
        f'<site name="tcp" pos="0 0 {PAD_FACE_Z_M}" size="0.005"/>'
        f'<body name="handle" pos="{HANDLE_POS_M[0]} {HANDLE_POS_M[1]} {HANDLE_POS_M[2]}">'
        '<site name="ft_handle" size="0.01" rgba="1 0.5 0 1"/>'
        f'<geom name="grip" type="capsule" fromto="0 0 0 0.06 0 -0.05" size="0.015" '
        f'mass="{HANDLE_MASS_KG}" contype="0" conaffinity="0" rgba="0.8 0.3 0.1 1"/>'
        "</body></body>"
    )


def scene_xml() -> str:
    bodies, actuators = arm_mjcf(tool_mjcf())
    wx, wy, wz = WORKPIECE_CENTER_M
    return f"""
<mujoco model="polishcell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="Euler" cone="elliptic" impratio="1e4"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0.4 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="box" size="0.6 0.6 0.005" pos="0.3 0 -0.005" contype="0"
          conaffinity="0" rgba="0.5 0.45 0.4 1"/>
    <geom name="workpiece" type="box" size="{WORKPIECE_HALF_M} {WORKPIECE_HALF_M} {wz / 2}"
          pos="{wx} {wy} {wz / 2}" contype="0" conaffinity="0" rgba="0.95 0.95 0.95 1"/>
    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="0.075 0.04" pos="0 0 0.04" contype="0" conaffinity="0"
            rgba="0.3 0.3 0.35 1"/>
      {bodies}
    </body>
  </worldbody>
  <contact>
    <pair name="pad_workpiece" geom1="pad" geom2="workpiece" condim="3"
          friction="1 1 0.005 0.0001 0.0001"
          solimp="{CONTACT_IMPEDANCE} {CONTACT_IMPEDANCE} 0.001 0.5 2"
          solref="-1000 -10" solreffriction="-1 -{FRICTION_DIR_DAMPING_PER_S * CONTACT_IMPEDANCE}"/>
  </contact>
  <actuator>{actuators}</actuator>
  <sensor>
    <force name="handle_force" site="ft_handle"/>
    <torque name="handle_torque" site="ft_handle"/>
    <force name="flange_force" site="ft_flange"/>
    <torque name="flange_torque" site="ft_flange"/>
  </sensor>
</mujoco>
"""


@dataclass(frozen=True)
class ContactRecipe:
    """Solver parameters of the pad–workpiece pair for a given stiffness (see module docstring)."""

    solref: tuple[float, float]
    effective_mass_kg: float
    n_contacts: int


def contact_recipe(
    stiffness_n_per_m: float, effective_mass_kg: float, n_contacts: int
) -> ContactRecipe:
    d = CONTACT_IMPEDANCE
    damping = 2.0 * CONTACT_DAMPING_RATIO * math.sqrt(stiffness_n_per_m * effective_mass_kg)
    scale = (1.0 - d) / (n_contacts * effective_mass_kg)
    return ContactRecipe(
        solref=(-stiffness_n_per_m * scale, -damping * scale),
        effective_mass_kg=effective_mass_kg,
        n_contacts=n_contacts,
    )


def build_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml())


def solve_home_pose_seeded(
    model: mujoco.MjModel, target_tcp_m: np.ndarray, seed_q: np.ndarray, iterations: int = 300
) -> np.ndarray:
    """Joint angles that put the TCP at target with the tool pointing straight down (DLS IK).

    The seed picks the arm's branch (elbow up, wrist down); the result is the solution nearest it.
    """
    data = mujoco.MjData(model)
    q = np.array(seed_q, dtype=float)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    r_des = tool_down_rotation()
    jp = np.zeros((3, model.nv))
    jr = np.zeros((3, model.nv))
    for _ in range(iterations):
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        pos = data.site_xpos[site]
        rot = data.site_xmat[site].reshape(3, 3)
        err = np.concatenate([target_tcp_m - pos, orientation_error(rot, r_des)])
        if np.linalg.norm(err) < 1e-10:
            break
        mujoco.mj_jacSite(model, data, jp, jr, site)
        j = np.vstack([jp[:, :6], jr[:, :6]])
        q = q + np.linalg.solve(j.T @ j + 1e-6 * np.eye(6), j.T @ err)
    if np.linalg.norm(err) > 1e-6:
        raise ValueError(f"no tool-down pose reaches {target_tcp_m.tolist()} (error {err})")
    return q


def tool_down_rotation() -> np.ndarray:
    """World-from-tool rotation with the tool's z axis pointing down and its x along world x."""
    return np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def orientation_error(rot: np.ndarray, rot_des: np.ndarray) -> np.ndarray:
    """Small-angle rotation vector (3,) that turns rot towards rot_des (world frame)."""
    return 0.5 * (
        np.cross(rot[:, 0], rot_des[:, 0])
        + np.cross(rot[:, 1], rot_des[:, 1])
        + np.cross(rot[:, 2], rot_des[:, 2])
    )


def tool_down_error(xmat9: np.ndarray) -> tuple[float, float, float]:
    """orientation_error(rot, tool_down_rotation()) for a flat row-major 3×3 rot, written out
    (this runs every tick; numpy cross products cost ~50 µs each here)."""
    _, r01, r02, r10, _, r12, r20, r21, _ = xmat9.tolist()
    # Σ c_i × target_i with targets (1,0,0), (0,-1,0), (0,0,-1), halved.
    return (0.5 * (r21 - r12), 0.5 * (r20 + r02), -0.5 * (r10 + r01))
