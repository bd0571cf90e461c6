"""The UR5's joint servos in simulation: tuned from the arm's inertia at a pose, and the tool's
effective mass there (what MuJoCo's contact stiffness is scaled by)."""

from __future__ import annotations

import mujoco
import numpy as np


def effective_mass(model: mujoco.MjModel, q: np.ndarray, body: int) -> float:
    """1 / MuJoCo's translational inverse weight of a body, evaluated at pose q (not qpos0)."""
    d = mujoco.MjData(model)
    d.qpos[:6] = q
    mujoco.mj_forward(model, d)
    jp = np.zeros((3, model.nv))
    mujoco.mj_jacBodyCom(model, d, jp, None, body)
    x = np.zeros((3, model.nv))
    mujoco.mj_solveM(model, d, x, jp)
    a = jp @ x.T
    return 1.0 / (float(np.trace(a)) / 3.0)


def tune_servo(
    model: mujoco.MjModel,
    q: np.ndarray,
    bandwidth_rad_s: float,
    damping_ratio: float,
    feedforward: bool,
) -> None:
    """Set each joint servo's stiffness and damping from the joint's inertia at pose q."""
    d = mujoco.MjData(model)
    d.qpos[:6] = q
    mujoco.mj_forward(model, d)
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, d, full)
    for i in range(6):
        inertia = float(full[i, i])
        kp = bandwidth_rad_s**2 * inertia
        kv = 2.0 * damping_ratio * bandwidth_rad_s * inertia
        model.actuator_gainprm[i, 0] = kp
        model.actuator_biasprm[i, 1] = -kp
        # With feed-forward the damping acts on the velocity error, else on the velocity itself.
        model.actuator_biasprm[i, 2] = 0.0 if feedforward else -kv
        model.actuator_gainprm[6 + i, 0] = kv if feedforward else 0.0
        model.actuator_biasprm[6 + i, 2] = -kv if feedforward else 0.0


def wrap_angles(q: np.ndarray) -> np.ndarray:
    """Joint angles into [−π, π)."""
    return (q + np.pi) % (2 * np.pi) - np.pi
