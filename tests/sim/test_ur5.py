"""The UR5 model agrees with its published DH kinematics and carries its masses and limits."""

import math

import mujoco
import numpy as np
import pytest

from sim import scene
from sim.cell import MujocoCell
from sim.ur5 import UR5_DH, UR5_LINK_MASS_KG, forward_kinematics


def test_mujoco_flange_pose_equals_dh_forward_kinematics() -> None:
    model = scene.build_model()
    data = mujoco.MjData(model)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "flange")
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        data.qpos[:6] = q
        mujoco.mj_kinematics(model, data)
        t = forward_kinematics(q)
        np.testing.assert_allclose(data.site_xpos[site], t[:3, 3], atol=1e-9)
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), t[:3, :3], atol=1e-9)


def test_published_dh_parameters_masses_and_joint_limits() -> None:
    assert [r.d_m for r in UR5_DH] == [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
    assert [r.a_m for r in UR5_DH] == [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
    model = scene.build_model()
    for i, mass in enumerate(UR5_LINK_MASS_KG, start=1):
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{i}")
        assert model.body_mass[body] == mass
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}")
        np.testing.assert_allclose(model.jnt_range[j], [-2 * math.pi, 2 * math.pi])
    polisher = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "polisher")
    assert model.body_subtreemass[polisher] == pytest.approx(1.9)  # housing, pad, handle


def test_home_pose_points_the_tool_down_above_the_circle_start() -> None:
    cell = MujocoCell()
    r = cell.read()
    np.testing.assert_allclose(r.tcp_pos_m, cell.home_tcp, atol=3e-3)
    # The sensor frame's z axis (the tool axis) points down.
    assert r.sensor_rot[2, 2] < -0.999


def test_motion_controller_tracks_a_cartesian_velocity_with_the_tool_down() -> None:
    from controller.cell import CellCommand

    cell = MujocoCell()
    cell.connect(0.002)
    v = np.array([0.05, -0.03, 0.02])
    for _ in range(300):
        cell.send(CellCommand(v))
        cell.step()
    r = cell.read()
    np.testing.assert_allclose(r.tcp_vel_m_s, v, atol=1e-3)
    assert r.sensor_rot[2, 2] < -0.999
    applied = cell.send(CellCommand(np.array([1.0, 0.0, 0.0])))  # beyond the robot's speed
    assert np.linalg.norm(applied.vel_m_s) <= cell.info.max_tcp_speed_m_s + 1e-12
