"""The camera mount as data (hal/mount.py), loaded over the MJCF's site by the robot model and the
simulator, ``--model`` values (hal.robot.resolve_model), the model's inverse kinematics, and the
safe joint moves of the calibration (hal/arm/moves.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from hal.arm.moves import JointMove, MoveAborted, MoveRefused, MoveSettings, move_arm
from hal.errors import ModelError
from hal.mount import CameraMount, matrix_to_quat, quat_to_matrix
from hal.robot import RobotModel, resolve_model


def _mount_file(tmp_path, mount: CameraMount, name="mount.json"):
    path = tmp_path / name
    mount.save(path)
    return path


@pytest.fixture(scope="module")
def ur5e():
    return RobotModel.load("ur5e")


def test_quaternions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        assert np.allclose(matrix_to_quat(quat_to_matrix(q)), q)


def test_the_mjcf_mount_and_a_mount_file_over_it(tmp_path, ur5e):
    assert ur5e.flange_frame == "camera_link"
    assert np.allclose(ur5e.mount.translation, [0, 0, 0.06]) and np.allclose(ur5e.mount.rotation, np.eye(3))
    moved = ur5e.mount.perturbed(0.02, 5.0, seed=3)
    dt, dr = moved.difference(ur5e.mount)
    assert dt == pytest.approx(0.02) and dr == pytest.approx(math.radians(5.0))
    path = _mount_file(tmp_path, CameraMount(moved.parent, moved.rotation, moved.translation, "ur5e", {"method": "park"}))
    measured = RobotModel.load(path)
    q = ur5e.q_home
    # the flange is where it was; the camera is where the mount puts it
    R_f, p_f = measured.flange_pose(q)
    assert np.allclose(R_f, ur5e.flange_pose(q)[0]) and np.allclose(p_f, ur5e.flange_pose(q)[1])
    R_c, p_c = measured.camera_pose(q)
    assert np.allclose(R_c, R_f @ moved.rotation) and np.allclose(p_c, R_f @ moved.translation + p_f)
    # and the camera Jacobian follows (what the controller uses)
    assert not np.allclose(measured.camera_jacobian(q), ur5e.camera_jacobian(q))
    assert measured.mount.measured == {"method": "park"}


def test_mount_files_refused_saying_why(tmp_path, ur5e):
    m = ur5e.mount
    with pytest.raises(ModelError, match="is on 'wrist_3_link'"):
        ur5e.__class__.load("ur5e").set_mount(CameraMount("wrist_3_link", m.rotation, m.translation, "ur5e"))
    no_robot = _mount_file(tmp_path, CameraMount(m.parent, m.rotation, m.translation, ""), "norobot.json")
    with pytest.raises(ModelError, match="which robot"):
        resolve_model(no_robot)
    (tmp_path / "other.json").write_text(json.dumps({"width": 640}))
    with pytest.raises(ModelError, match="not a camera mount file"):
        resolve_model(tmp_path / "other.json")
    bad = m.to_dict()
    bad["rotation_quat_wxyz"] = [2.0, 0.0, 0.0, 0.0]
    (tmp_path / "badq.json").write_text(json.dumps(bad))
    with pytest.raises(ModelError, match="unit quaternion"):
        RobotModel.load(tmp_path / "badq.json")
    with pytest.raises(ModelError, match="available"):
        resolve_model("nosuchrobot")
    with pytest.raises(ModelError, match="not found"):
        resolve_model(tmp_path / "robot.xml")


def test_a_model_given_as_a_path(ur5e):
    spec = resolve_model(str(ur5e.path))
    assert spec.path == ur5e.path and spec.scene is not None and spec.scene.name == "ur5e_scene.xml"
    assert RobotModel.load(str(ur5e.path)).n == 6


def test_inverse_kinematics_of_the_camera(ur5e):
    rng = np.random.default_rng(1)
    for _ in range(10):
        q_goal = ur5e.q_home + rng.uniform(-0.3, 0.3, 6)
        R, p = ur5e.camera_pose(q_goal)
        q = ur5e.solve_camera_pose(R, p, ur5e.q_home)
        assert q is not None
        R2, p2 = ur5e.camera_pose(q)
        assert np.allclose(R2, R, atol=1e-6) and np.allclose(p2, p, atol=1e-6)
    assert ur5e.solve_camera_pose(np.eye(3), np.array([5.0, 0.0, 0.0]), ur5e.q_home) is None  # out of reach


@pytest.mark.sim
def test_the_simulated_camera_sits_at_the_mount(tmp_path, ur5e):
    from sim.world import SimWorld

    moved = ur5e.mount.perturbed(0.03, 8.0, seed=1)
    path = _mount_file(tmp_path, CameraMount(moved.parent, moved.rotation, moved.translation, "ur5e"))
    world = SimWorld(str(path))
    for q in (ur5e.q_home, ur5e.q_home + 0.2):
        world.reset(q=q)
        world.sync_kinematics()
        R_sim, p_sim = world.camera_pose()
        R_mod, p_mod = world.robot.camera_pose(q)
        assert np.allclose(R_sim, R_mod, atol=1e-9) and np.allclose(p_sim, p_mod, atol=1e-9)
        assert not np.allclose(p_sim, ur5e.camera_pose(q)[1], atol=1e-3)
    cam = world.model.camera("eye_in_hand").id
    # MuJoCo's camera looks along its -z: the optical site's z, rotated 180 deg about x
    assert np.allclose(world.data.cam_xmat[cam].reshape(3, 3)[:, 2], -world.camera_pose()[0][:, 2], atol=1e-9)


# ------------------------------------------------------------------ moves
def test_joint_move_law(ur5e):
    limits = ur5e.limits
    q0 = ur5e.q_home
    goal = q0 + np.array([0.3, -0.2, 0.1, 0.0, 0.5, -0.4])
    move = JointMove(limits, goal, MoveSettings(speed_fraction=0.2))
    v = move.command(q0)
    assert np.all(np.abs(v) <= 0.2 * limits.v_max + 1e-12)
    d = goal - q0
    assert np.allclose(v / np.linalg.norm(v), d / np.linalg.norm(d))  # along the straight line
    assert np.allclose(move.command(goal), 0.0)
    near = goal - 1e-4 * np.sign(d)
    assert np.all(np.abs(move.command(near)) <= 3.0 * 1e-4 + 1e-12)  # proportional at the end
    with pytest.raises(MoveRefused, match="not inside its range"):
        JointMove(limits, np.where(np.arange(6) == 2, limits.q_max[2], q0))
    with pytest.raises(MoveRefused, match="finite"):
        JointMove(limits, np.full(6, np.nan))


@pytest.mark.sim
def test_move_arm_reaches_the_goal_and_stops_on_a_fault():
    from sim.mujoco_arm import MujocoArm

    arm = MujocoArm("ur5e", clock="stepped")
    arm.configure()
    arm.activate()
    q0 = arm.read().positions
    goal = q0 + np.array([0.2, -0.1, 0.15, 0.1, -0.2, 0.3])
    peak = []

    def wait(dt):
        arm.advance(dt)
        peak.append(np.max(np.abs(arm.read().velocities) / arm.limits.v_max))

    q = move_arm(arm, goal, wait=wait, clock=arm.now, settings=MoveSettings(speed_fraction=0.2))
    assert np.max(np.abs(q - goal)) < 1e-3 and max(peak) <= 0.2 + 0.01
    calls = []

    def faulting_wait(dt):
        arm.advance(dt)
        calls.append(dt)
        if len(calls) == 20:
            arm.emergency_stop("test e-stop")

    with pytest.raises(MoveAborted, match="faulted: .*test e-stop"):
        move_arm(arm, q0, wait=faulting_wait, clock=arm.now)
    arm.reset()
    arm.activate()
    with pytest.raises(MoveAborted, match="stop requested"):
        move_arm(arm, q0, wait=arm.advance, clock=arm.now, should_stop=lambda: True)
    assert arm.state.value == "stopped"
    arm.shutdown()
