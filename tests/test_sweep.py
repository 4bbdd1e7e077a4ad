"""The reproduction judged on the pose, over many starts: the sweep is deterministic for a seed,
its starts follow the stated rules, and a 134° turn of the image is servoed to the true pose,
not to its twin."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hal.robot import RobotModel
from sim.experiments.reproduce import ReproduceSettings, run_variant
from sim.experiments.scenario import AFMA6, UR5E_DEMO_GOAL, Scenario
from sim.experiments.sweep import SweepSettings, draw_starts, run_sweep
from sim.experiments.trace import OUTCOMES


def test_starts_are_deterministic_inside_the_limits_and_near_the_nominal_start():
    settings = SweepSettings(n=4, seed=7, rotation_deg=20.0, translation_m=0.05)
    a = draw_starts(AFMA6, settings, rho=0.1)
    b = draw_starts(AFMA6, settings, rho=0.1)
    assert a == b and len(a) == 4
    robot = RobotModel.load("afma6")
    width = robot.q_max - robot.q_min
    for q in np.array(a):
        assert np.all(q > robot.q_min + 0.01 * width) and np.all(q < robot.q_max - 0.01 * width)
        assert np.max(np.abs(q - np.array(AFMA6.q_start)) / width) <= 0.25
    near = draw_starts(AFMA6, replace(settings, near_limits=True), rho=0.1)
    for q in np.array(near):
        qn = (q - robot.q_min) / width
        assert np.any((qn < 0.1) | (qn > 0.9))
    assert draw_starts(AFMA6, replace(settings, seed=8), rho=0.1) != a


@pytest.mark.sim
@pytest.mark.slow
def test_the_sweep_is_deterministic_for_a_seed():
    sweep = SweepSettings(n=2, seed=3, workers=1)
    settings = ReproduceSettings()
    short = replace(AFMA6, duration=3.0)
    first = run_sweep(short, sweep, ["classical", "stack"], settings)["sweep"]
    second = run_sweep(short, sweep, ["classical", "stack"], settings)["sweep"]
    assert first["starts"] == second["starts"]
    strip = lambda runs: [{k: v for k, v in r.items() if k != "wall_time_s"} for r in runs]  # noqa: E731
    assert strip(first["runs"]) == strip(second["runs"])
    assert set(first["summary"]) == {"classical", "stack"}
    assert all(set(OUTCOMES) <= set(counts) for counts in first["summary"].values())
    assert sum(c[o] for c in first["summary"].values() for o in OUTCOMES) == 4
    assert all(c["runs"] == 2 and c["removals_per_run"] == 0.0 for c in first["summary"].values())


@pytest.mark.sim
@pytest.mark.slow
def test_a_134_deg_turn_converges_to_the_true_pose_and_a_half_turn_wrap_to_the_twin(monkeypatch):
    """The start camera is the goal camera turned by 134° about the optical axis (the paper's
    image rotation); the twin pose, turned 180° more, gives the same image.  With the labels
    fixed from the model and α on (-π, π], classical servoing ends at the taught pose; with α
    wrapped to (-π/2, π/2] (the old error) it ends at the twin, which the pose judge calls
    ``wrong_pose``, not converged."""
    import pinocchio as pin

    import vision.features

    robot = RobotModel.load("ur5e")
    # the demo's goal (the former UR5e one), in the UR5e's own cell: wrist 3 has room for the twin's extra half turn
    q_goal = np.array(UR5E_DEMO_GOAL)
    R_goal, p_goal = robot.camera_pose(q_goal)
    q_start = robot.solve_camera_pose(R_goal @ pin.exp3(np.array([0.0, 0.0, np.radians(134.0)])), p_goal, q_goal)
    assert q_start is not None and np.all(q_start > robot.q_min) and np.all(q_start < robot.q_max)
    scenario = Scenario(robot="ur5e", q_start=tuple(q_start), q_goal=tuple(q_goal), duration=40.0, description="134 deg")
    result = run_variant(scenario, "classical", ReproduceSettings())
    assert result.outcome == "converged", result.detail
    assert result.pose_error_m < 5e-3 and result.pose_error_rad < 0.02
    monkeypatch.setattr(vision.features, "ALPHA_WRAP_PERIOD", np.pi)
    twin = run_variant(scenario, "classical", ReproduceSettings())
    assert twin.outcome == "wrong_pose", twin.detail
    assert twin.pose_error_rad > np.radians(150.0)


@pytest.mark.sim
@pytest.mark.slow
def test_goal_near_limits_sweeps_the_family_and_says_its_rule(tmp_path, capsys):
    """``vservo reproduce --goal-near-limits --sweep N``: the family's first N scenarios (their
    start, goal and target in the JSON) and the rule that made them."""
    import json

    from hal.tools.cli import main
    from sim.experiments.scenario_rules import FAMILY_RULE, near_limit_family

    code = main(["reproduce", "--goal-near-limits", "--robot-model", "afma6", "--sweep", "2", "--seed", "3",
                 "--variant", "stack", "--workers", "1", "--json", "--run-dir", str(tmp_path)])
    assert code == 0
    report = json.loads(capsys.readouterr().out)["sweep"]
    assert report["family"] == "goal-near-limits" and report["rule"] == FAMILY_RULE and report["seed"] == 3
    family = near_limit_family("afma6", 2, 3)
    assert [s["q_goal"] for s in report["scenarios"]] == [list(m.q_goal) for m in family]
    assert report["summary"]["stack"]["runs"] == 2 and len(report["runs"]) == 2
    assert report["controller"]["removal_trigger"] == "stop"
    assert (tmp_path / "sweep.json").exists()


def test_lost_after_removal_counts_a_loss_soon_after_a_removal():
    from sim.experiments.sweep import lost_after_removal

    run = {"outcome": "target_lost", "duration_s": 10.0, "events": [{"kind": "remove", "time_s": 8.5}]}
    assert lost_after_removal(run)
    assert not lost_after_removal({**run, "duration_s": 12.0})
    assert not lost_after_removal({**run, "outcome": "converged"})
