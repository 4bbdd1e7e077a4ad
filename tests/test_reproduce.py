"""`vservo reproduce`: the paper's experiment on the simulator (issue 8).

The outcomes asserted are those the command prints (same scenarios, same settings, same
code path: sim.experiments.reproduce.run_variant on the MuJoCo arm with the stepped clock, the analytic
camera and the vision pipeline, and the controller's ServoController).
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from hal.arm.limits import JointLimits
from hal.robot import RobotModel, scene_path
from sim.experiments.reproduce import VARIANTS, ReproduceSettings, format_table, run_variant
from sim.experiments.trace import OUTCOMES
from sim.experiments.scenario import AFMA6, AFMA6_DISPLACEMENT_T, AFMA6_DISPLACEMENT_UTHETA_DEG, SCENARIOS, UR5E


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return angle * w / (2.0 * np.sin(angle))


def test_afma6_start_is_the_documented_displacement_from_the_goal():
    """sMd (goal camera in the start camera frame) = (uθ, t) of AFMA6_DISPLACEMENT_*."""
    robot = RobotModel.load("afma6")
    R_s, p_s = robot.camera_pose(np.array(AFMA6.q_start))
    R_d, p_d = robot.camera_pose(np.array(AFMA6.q_goal))
    R = R_s.T @ R_d
    t = R_s.T @ (p_d - p_s)
    np.testing.assert_allclose(t, AFMA6_DISPLACEMENT_T, atol=1e-6)
    np.testing.assert_allclose(np.degrees(_rotation_vector(R)), AFMA6_DISPLACEMENT_UTHETA_DEG, atol=1e-4)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_goal_and_start_are_within_limits_and_see_the_target(name):
    scenario = SCENARIOS[name]
    robot = RobotModel.load(scenario.robot)
    model = mujoco.MjModel.from_xml_path(str(scene_path(scenario.robot)))
    data = mujoco.MjData(model)
    for q in (scenario.q_start, scenario.q_goal):
        q = np.asarray(q)
        assert np.all(q > robot.q_min) and np.all(q < robot.q_max)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        cam = model.site("camera_optical").id
        R, p = data.site_xmat[cam].reshape(3, 3), data.site_xpos[cam]
        for k in range(4):
            X = R.T @ (data.site_xpos[model.site(f"target_dot{k}").id] - p)
            assert X[2] > 0.1
            fy = 0.5 * 480 / np.tan(np.radians(model.cam_fovy[model.camera("eye_in_hand").id] / 2))
            u, v = 320 + fy * X[0] / X[2], 240 + fy * X[1] / X[2]
            assert 0 < u < 640 and 0 < v < 480


def test_afma6_goal_is_the_scene_home_keyframe():
    np.testing.assert_allclose(RobotModel.load("afma6").q_home, AFMA6.q_goal, atol=1e-6)


def test_afma6_scenario_and_scene_follow_the_stated_rule():
    """The goal joints, the start and the target's placement come from sim/experiments/gantry.py's
    rule (corner to corner, feasibility only), not from a hand pick."""
    from sim.experiments.gantry import scene_values

    values = scene_values()
    np.testing.assert_allclose(values["q_goal"], AFMA6.q_goal, atol=1e-7)
    np.testing.assert_allclose(values["q_start"], AFMA6.q_start, atol=1e-7)
    model = mujoco.MjModel.from_xml_path(str(scene_path("afma6")))
    np.testing.assert_allclose(model.body("target").pos, values["pos"], atol=1e-6)
    np.testing.assert_allclose(np.abs(model.body("target").quat @ values["quat"]), 1.0, atol=1e-6)
    robot = RobotModel.load("afma6")
    qn_start = (np.asarray(AFMA6.q_start) - robot.q_min) / (robot.q_max - robot.q_min)
    qn_goal = (np.asarray(AFMA6.q_goal) - robot.q_min) / (robot.q_max - robot.q_min)
    assert np.all((qn_goal > 0.1) & (qn_goal < 0.9)) and np.all((qn_start > 0.02) & (qn_start < 0.98))


@pytest.mark.slow
def test_ur5e_start_is_the_unique_displaced_solution_inside_the_ranges():
    from sim.experiments.scenario import ur5e_start_by_rule

    starts = ur5e_start_by_rule()
    assert len(starts) == 1
    np.testing.assert_allclose(starts[0], UR5E.q_start, atol=1e-4)


def test_gantry_inverse_kinematics_inverts_the_model():
    from sim.experiments.gantry import inverse_kinematics

    robot = RobotModel.load("afma6")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(robot.q_min, robot.q_max)
        R, p = robot.camera_pose(q)
        solutions = inverse_kinematics(R, p)
        assert any(np.allclose(s, q, atol=1e-7) for s in solutions)
        for s in solutions:
            R_s, p_s = robot.camera_pose(s)
            np.testing.assert_allclose(R_s, R, atol=1e-8)
            np.testing.assert_allclose(p_s, p, atol=1e-8)


@pytest.fixture(scope="module")
def gantry_runs():
    return {v: run_variant(AFMA6, v) for v in VARIANTS}


@pytest.mark.sim
@pytest.mark.slow
def test_gantry_nominal_outcomes_are_the_documented_ones(gantry_runs):
    """docs/reproduction.md, "The nominal start": the paper's results 1 and 2 appear, 3 and 4
    do not (an honest negative: the stack with the gradient converges, the full method with
    the paper's plain policy removes the centre task at the start and loses the target)."""
    classical, stack, gradient, full = (gantry_runs[v] for v in VARIANTS)
    assert classical.outcome == "joint_limit", classical.detail
    assert stack.outcome == "joint_limit" and stack.failed_task == "alpha", stack.detail
    assert [e["task"] for e in stack.events if e["kind"] == "push"] == ["centre", "alpha"]
    assert gradient.outcome == "converged", gradient.detail
    assert gradient.pose_error_m < 5e-3 and gradient.pose_error_rad < 0.02
    assert not any(e["kind"] == "remove" for e in stack.events + gradient.events)
    assert full.outcome == "target_lost", full.detail
    assert (full.events[1]["kind"], full.events[1]["task"]) == ("remove", "centre")
    assert full.events[1]["time_s"] < 0.1


@pytest.mark.sim
@pytest.mark.slow
def test_gantry_full_method_removes_the_task_of_the_largest_score_above_the_threshold(gantry_runs):
    full = gantry_runs["full"]
    removed = [e for e in full.events if e["kind"] == "remove"]
    assert removed and any(e["kind"] == "reinsert" for e in full.events)
    threshold = ReproduceSettings().controller.removal_cost_threshold
    for e in removed:
        # the paper's plain rule: the predicted cost over the threshold (no "rising" condition)
        assert e["predicted_cost"] > threshold
        assert e["task"] in e["criteria"]
        assert e["criteria"][e["task"]]["score"] == max(c["score"] for c in e["criteria"].values())


@pytest.mark.sim
@pytest.mark.slow
def test_gantry_velocity_sent_is_continuous_at_the_events(gantry_runs):
    full = gantry_runs["full"]
    robot = RobotModel.load("afma6")
    period = ReproduceSettings().period
    jump = full.continuity["qdot_jump_at_events"]
    assert jump is not None
    # the velocity sent changes by at most a_max · period over the cycle of an event
    assert jump <= float(np.max(robot.a_max)) * period * (1 + 1e-6)
    assert full.continuity["qdot_law_jump_at_events"] < 0.2


@pytest.mark.sim
@pytest.mark.slow
def test_ur5e_runs_never_converge_at_a_wrong_pose():
    results = [run_variant(UR5E, v, duration=30.0) for v in ("classical", "full")]
    assert results[0].outcome == "joint_limit", results[0].detail
    assert all(r.outcome != "wrong_pose" for r in results)
    table = format_table(results)
    assert "ur5e" in table


@pytest.mark.sim
def test_cli_json_report_and_figures(tmp_path, capsys):
    from hal.tools.cli import main

    code = main(["reproduce", "--robot", "ur5e", "--variant", "classical", "--variant", "stack",
                 "--json", "--run-dir", str(tmp_path)])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    runs = data["runs"]
    assert [r["variant"] for r in runs] == ["classical", "stack"]
    for r in runs:
        assert {"robot", "variant", "outcome", "failed_task", "events", "final_error", "converge_time_s",
                "min_limit_margin"} <= set(r)
        assert r["outcome"] in OUTCOMES
        assert r["pose_error_m"] >= 0.0 and r["pose_error_rad"] >= 0.0
        assert set(r["min_limit_margin"]) == set(RobotModel.load("ur5e").joint_names)
    assert json.loads((tmp_path / "results.json").read_text())["runs"] == runs
    for name in ("ur5e_joints.png", "ur5e_errors.png"):
        assert (tmp_path / name).stat().st_size > 10_000
