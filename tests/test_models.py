"""The MJCF models of sim/models, for every robot whose robot and scene files exist:
scenes compile and step with random commands without simulator warnings; MuJoCo and
Pinocchio (hal.robot.RobotModel) agree on the camera pose and Jacobian (the gantry's
published forward kinematics: tests/test_afma6_model.py)."""

from __future__ import annotations

import numpy as np
import pytest

from hal.robot import RobotModel, available_robots
from sim.world import SimWorld

ROBOTS = available_robots()
pytestmark = pytest.mark.sim


def test_expected_models_present():
    assert "ur5e" in ROBOTS


@pytest.fixture(params=ROBOTS, scope="module")
def world(request) -> SimWorld:
    return SimWorld(request.param)


def random_configurations(robot: RobotModel, count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    margin = 0.02 * (robot.q_max - robot.q_min)
    return rng.uniform(robot.q_min + margin, robot.q_max - margin, size=(count, robot.n))


def mujoco_camera_pose(world: SimWorld, q) -> tuple[np.ndarray, np.ndarray]:
    world.data.qpos[world.qpos_adr] = q
    world.sync_kinematics()
    return world.camera_pose()


def log3(R: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a rotation matrix (angle < pi)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    return angle / (2.0 * np.sin(angle)) * w


def test_scene_steps_with_random_commands_without_warnings(world):
    world.reset()
    m, d = world.model, world.data
    rng = np.random.default_rng(1)
    lo, hi = m.actuator_ctrlrange[world.actuator_ids].T
    steps_per_hold = int(0.25 / world.timestep)
    for _ in range(int(5.0 / 0.25)):  # 5 s of random velocity set-points, limits hit
        world.set_velocity_targets(rng.uniform(lo, hi))
        world.step(steps_per_hold)
        assert not world.warnings(), world.warnings()
        assert np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))
    q = world.joint_positions()
    robot = world.robot
    # the model's joint limits hold (MuJoCo limits are soft: a small penetration is allowed)
    assert np.all(q >= robot.q_min - 0.05) and np.all(q <= robot.q_max + 0.05)
    world.reset()


def test_robot_model_follows_conventions(world):
    robot = world.robot
    m = world.model
    assert robot.n == 6 == len(robot.joint_names)
    ids = [m.joint(n).id for n in robot.joint_names]
    np.testing.assert_array_equal(robot.q_min, m.jnt_range[ids, 0])
    np.testing.assert_array_equal(robot.q_max, m.jnt_range[ids, 1])
    for values in (robot.v_max, robot.a_max, robot.j_max):
        assert values.shape == (6,) and np.all(values > 0)
    # RobotModel reads the MJCF without MuJoCo: the same numerics and home keyframe as MuJoCo's
    for values, name in ((robot.v_max, "velocity_limit"), (robot.a_max, "acceleration_limit"), (robot.j_max, "jerk_limit")):
        np.testing.assert_array_equal(values, m.numeric(f"vservo/{name}").data)
    np.testing.assert_allclose(robot.q_home, m.keyframe("home").qpos[[m.jnt_qposadr[i] for i in ids]], atol=1e-12)
    assert np.all(robot.q_home >= robot.q_min) and np.all(robot.q_home <= robot.q_max)
    np.testing.assert_allclose(world.joint_positions(), robot.q_home)  # world starts at home
    # the actuators cover the velocity limits
    lo, hi = m.actuator_ctrlrange[world.actuator_ids].T
    assert np.all(hi >= robot.v_max - 1e-9) and np.all(lo <= -robot.v_max + 1e-9)
    # MuJoCo's camera is the optical site turned 180 deg about x
    world.sync_kinematics()
    R_site, p_site = world.camera_pose()
    R_cam = world.data.cam_xmat[world.camera_id].reshape(3, 3)
    np.testing.assert_allclose(world.data.cam_xpos[world.camera_id], p_site, atol=1e-9)
    np.testing.assert_allclose(R_cam, R_site @ np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def test_home_view_sees_all_dots(world):
    from sim.camera import SimCamera

    world.reset()
    camera = SimCamera(world, "analytic", 640, 480)
    dots = camera.project()
    assert dots.all_visible, dots.uv
    assert np.all(camera.intrinsics.contains(dots.uv, margin=20.0)), dots.uv
    assert np.all(dots.depths > 0.1)


def test_camera_pose_mujoco_equals_pinocchio(world):
    robot = RobotModel.load(world.robot_name)
    # the fixed base placement is the same in the scene and in the robot model
    base = world.data.body(robot.base_body)
    np.testing.assert_allclose(robot.world_from_base.translation, base.xpos, atol=1e-12)
    np.testing.assert_allclose(robot.world_from_base.rotation, base.xmat.reshape(3, 3), atol=1e-12)
    for q in random_configurations(robot, 25, seed=2):
        R_mj, p_mj = mujoco_camera_pose(world, q)
        R_pin, p_pin = robot.camera_pose(q)
        np.testing.assert_allclose(p_pin, p_mj, atol=1e-9)
        np.testing.assert_allclose(R_pin, R_mj, atol=1e-9)
    world.reset()


def test_camera_jacobian_matches_mujoco_finite_differences(world):
    robot = RobotModel.load(world.robot_name)
    h = 1e-6
    for q in random_configurations(robot, 15, seed=3):
        J = robot.camera_jacobian(q)
        assert J.shape == (6, robot.n)
        R0, _ = mujoco_camera_pose(world, q)
        J_fd = np.zeros((6, robot.n))
        for i in range(robot.n):
            dq = np.zeros(robot.n)
            dq[i] = h
            Rp, pp = mujoco_camera_pose(world, q + dq)
            Rm, pm = mujoco_camera_pose(world, q - dq)
            J_fd[:3, i] = R0.T @ (pp - pm) / (2 * h)  # linear velocity in the camera frame
            J_fd[3:, i] = (log3(R0.T @ Rp) - log3(R0.T @ Rm)) / (2 * h)  # angular, camera frame
        np.testing.assert_allclose(J, J_fd, atol=1e-6)
    world.reset()
