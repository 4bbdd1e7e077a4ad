"""The Afma6 gantry model (sim/models/afma6.xml) against the paper's published kinematics.

The paper publishes the forward kinematics of the effector in the gantry's base frame (coded below);
the model's camera optical frame coincides with that effector frame (identity eMc, see the
comment at the top of afma6.xml), so MuJoCo's site ``camera_optical`` expressed in the base
body frame must equal the published pose at every configuration.  The q5-q6 coupling of the
real robot is omitted by the model (documented there).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from hal.robot import RobotModel, robot_path, scene_path

#: published Afma6 offset [m] and joint limits (m, m, m, rad, rad, rad)
L_OFFSET = -0.06924
Q_MIN = np.array([-0.7501, -0.6501, -0.5001, -2.7301, -0.3001, -1.5901])
Q_MAX = np.array([0.6001, 0.6701, 0.4601, 2.7301, 2.4801, 1.5901])


def published_effector_pose(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Afma6 forward kinematics: (R, p [m]) of the effector in the base frame."""
    q1, q2, q3, q4, q5, q6 = q
    c4, s4, c5, s5, c6, s6 = np.cos(q4), np.sin(q4), np.cos(q5), np.sin(q5), np.cos(q6), np.sin(q6)
    R = np.array(
        [
            [s4 * s5 * c6 + c4 * s6, -s4 * s5 * s6 + c4 * c6, -s4 * c5],
            [-c4 * s5 * c6 + s4 * s6, c4 * s5 * s6 + s4 * c6, c4 * c5],
            [c5 * c6, -c5 * s6, s5],
        ]
    )
    p = np.array([q1 + L_OFFSET * c4, q2 + L_OFFSET * s4, q3])
    return R, p


def random_configurations(n: int, seed: int = 5) -> np.ndarray:
    return np.random.default_rng(seed).uniform(Q_MIN, Q_MAX, size=(n, 6))


@pytest.fixture(scope="module")
def mj_robot():
    model = mujoco.MjModel.from_xml_path(str(robot_path("afma6")))
    return model, mujoco.MjData(model)


def test_joint_limits_and_kinds_are_the_published_ones(mj_robot):
    model, _ = mj_robot
    assert model.njnt == 6 and model.nu == 6
    np.testing.assert_allclose(model.jnt_range[:, 0], Q_MIN, atol=0)
    np.testing.assert_allclose(model.jnt_range[:, 1], Q_MAX, atol=0)
    slide, hinge = int(mujoco.mjtJoint.mjJNT_SLIDE), int(mujoco.mjtJoint.mjJNT_HINGE)
    assert [int(t) for t in model.jnt_type] == [slide] * 3 + [hinge] * 3
    # one velocity actuator per joint, named like it, in joint order
    assert [model.actuator(i).name for i in range(6)] == [model.joint(i).name for i in range(6)]
    assert list(model.actuator_trnid[:, 0]) == list(range(6))


def test_mujoco_camera_site_matches_published_forward_kinematics(mj_robot):
    model, data = mj_robot
    base = model.body("afma6_base").id
    site = model.site("camera_optical").id
    worst = 0.0
    for q in random_configurations(300):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        R_base, p_base = data.xmat[base].reshape(3, 3), data.xpos[base]
        R_site, p_site = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
        R_pub, p_pub = published_effector_pose(q)
        worst = max(worst, np.abs(R_base.T @ R_site - R_pub).max(), np.abs(R_base.T @ (p_site - p_base) - p_pub).max())
    assert worst < 1e-9


def test_mujoco_camera_is_the_optical_site_turned_about_x(mj_robot):
    model, data = mj_robot
    site, cam = model.site("camera_optical").id, model.camera("eye_in_hand").id
    flip = np.diag([1.0, -1.0, -1.0])  # 180 deg about x: MuJoCo cameras look along -z, y up
    for q in random_configurations(20, seed=6):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        np.testing.assert_allclose(data.cam_xpos[cam], data.site_xpos[site], atol=1e-12)
        np.testing.assert_allclose(
            data.cam_xmat[cam].reshape(3, 3), data.site_xmat[site].reshape(3, 3) @ flip, atol=1e-12
        )


def test_pinocchio_robot_model_matches_published_kinematics_and_jacobian():
    robot = RobotModel.load("afma6")
    assert robot.n == 6
    np.testing.assert_allclose(robot.q_min, Q_MIN)
    np.testing.assert_allclose(robot.q_max, Q_MAX)
    T_wb = robot.world_from_universe
    eps = 1e-7
    for q in random_configurations(50, seed=7):
        R, p = robot.camera_pose(q)
        R_pub, p_pub = published_effector_pose(q)
        np.testing.assert_allclose(T_wb.rotation.T @ R, R_pub, atol=1e-9)
        np.testing.assert_allclose(T_wb.rotation.T @ (p - T_wb.translation), p_pub, atol=1e-9)
        # camera Jacobian (camera twist in the camera frame) against finite differences of
        # the published kinematics
        J = robot.camera_jacobian(q)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = eps
            Rp, pp = published_effector_pose(q + dq)
            Rm, pm = published_effector_pose(q - dq)
            v = R_pub.T @ (pp - pm) / (2 * eps)
            W = R_pub.T @ (Rp - Rm) / (2 * eps)
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            np.testing.assert_allclose(J[:, j], np.r_[v, w], atol=1e-6)


@pytest.mark.sim
def test_scene_home_view_is_the_documented_desired_view():
    """At the home keyframe the target is centred at 0.55 m, tilted 20 deg about its long side
    (the long side stays in the image plane: the tilt axis is the target's x axis)."""
    model = mujoco.MjModel.from_xml_path(str(scene_path("afma6")))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.keyframe("home").id)
    mujoco.mj_kinematics(model, data)
    R_c, p_c = data.site_xmat[model.site("camera_optical").id].reshape(3, 3), data.site_xpos[model.site("camera_optical").id]
    R_t, p_t = data.site_xmat[model.site("target").id].reshape(3, 3), data.site_xpos[model.site("target").id]
    np.testing.assert_allclose(R_c.T @ (p_t - p_c), [0.0, 0.0, 0.55], atol=1e-5)
    R_ct = R_c.T @ R_t
    assert abs(R_ct[2, 0]) < 1e-6  # the long side (target x) is parallel to the image plane
    assert np.degrees(np.arccos(np.clip(R_ct[2, 2], -1, 1))) == pytest.approx(20.0, abs=1e-3)
    from vision.target import TargetModel

    points = TargetModel().points
    for k in range(4):
        sid = model.site(f"target_dot{k}").id
        np.testing.assert_allclose(R_t.T @ (data.site_xpos[sid] - p_t), points[k], atol=1e-9)


@pytest.mark.sim
def test_scene_compiles_and_steps_with_random_commands_without_warnings():
    model = mujoco.MjModel.from_xml_path(str(scene_path("afma6")))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.keyframe("home").id)
    rng = np.random.default_rng(8)
    v_max = model.actuator_ctrlrange[:, 1]
    for step in range(int(3.0 / model.opt.timestep)):
        if step % 50 == 0:
            data.ctrl[:] = rng.uniform(-v_max, v_max)
        mujoco.mj_step(model, data)
    assert all(data.warning[i].number == 0 for i in range(len(data.warning)))
    assert np.all(np.isfinite(data.qpos))
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    assert np.all(data.qpos >= lo - 0.01) and np.all(data.qpos <= hi + 0.01)
