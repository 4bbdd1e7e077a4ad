"""`vservo reproduce`: the paper's experiment on the simulator (issue 8).

The outcomes asserted are those the command prints (same scenarios, same settings, same
code path: sim.experiments.reproduce.run_variant on the MuJoCo arm with the stepped clock, the analytic
camera and the vision pipeline, and the controller's ServoController).
"""

from __future__ import annotations

import json
import re

import mujoco
import numpy as np
import pytest

from hal.robot import RobotModel, scene_path
from sim.experiments.reproduce import VARIANTS, ReproduceSettings, format_table, run_variant
from sim.experiments.trace import OUTCOMES
from sim.experiments.scenario import AFMA6, AFMA6_DISPLACEMENT_T, AFMA6_DISPLACEMENT_UTHETA_DEG, SCENARIOS, UR5E, UR5E_DEMO_GOAL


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
    model = mujoco.MjModel.from_xml_path(str(scenario.scene or scene_path(scenario.robot)))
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
def test_ur5e_scenario_and_scene_follow_the_stated_rule():
    """The UR5e's start, goal and target placement come from the rule of
    sim/experiments/scenario_rules.py (the gantry's, on the UR5e), not from a hand pick."""
    from sim.experiments.scenario_rules import ur5e_scenario

    found = ur5e_scenario()
    np.testing.assert_allclose(found.q_goal, UR5E.q_goal, atol=1e-7)
    np.testing.assert_allclose(found.q_start, UR5E.q_start, atol=1e-7)
    model = mujoco.MjModel.from_xml_path(UR5E.scene)
    np.testing.assert_allclose(model.body("target").pos, found.target[0], atol=1e-6)
    np.testing.assert_allclose(np.abs(model.body("target").quat @ np.array(found.target[1])), 1.0, atol=1e-6)
    robot = RobotModel.load("ur5e")
    qn_start = (np.asarray(UR5E.q_start) - robot.q_min) / (robot.q_max - robot.q_min)
    qn_goal = (np.asarray(UR5E.q_goal) - robot.q_min) / (robot.q_max - robot.q_min)
    assert np.all((qn_goal > 0.1) & (qn_goal < 0.9)) and np.all((qn_start > 0.02) & (qn_start < 0.98))


def test_near_limit_family_is_deterministic_and_follows_its_rule():
    """Member k of seed S depends on (S, k) only; each has a goal joint and a start joint in
    their avoidance bands and V(q*) below the paper's removal threshold."""
    from controller.avoidance import JointLimitCost
    from sim.experiments.scenario_rules import GOAL_COST_MAX, in_band, near_limit_family

    first = near_limit_family("afma6", 3, seed=5)
    assert near_limit_family("afma6", 3, seed=5) == first
    assert near_limit_family("afma6", 2, seed=5) == first[:2]
    assert near_limit_family("afma6", 3, seed=6) != first
    robot = RobotModel.load("afma6")
    cost = JointLimitCost(robot.q_min, robot.q_max, 0.1)
    for member in first:
        assert in_band(robot, member.q_goal) and in_band(robot, member.q_start)
        assert cost.value(np.asarray(member.q_goal)) < GOAL_COST_MAX
        assert member.target is not None and "near-limit family" in member.description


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
    """docs/reproduction.md, "The nominal start": the paper's results 1 and 2 appear; the stack
    with the gradient converges at the taught pose, and so does the full method, with no
    removal (the projected gradient is never null on this start: the paper's result 4, a
    removal that saves the run, does not appear)."""
    classical, stack, gradient, full = (gantry_runs[v] for v in ("classical", "stack", "stack+gradient", "full"))
    assert classical.outcome == "joint_limit", classical.detail
    assert stack.outcome == "joint_limit" and stack.failed_task == "alpha", stack.detail
    assert [e["task"] for e in stack.events if e["kind"] == "push"] == ["centre", "alpha"]
    for run in (gradient, full):
        assert run.outcome == "converged", run.detail
        assert run.pose_error_m < 5e-3 and run.pose_error_rad < 0.02
    assert not any(e["kind"] == "remove" for e in stack.events + gradient.events + full.events)
    assert [e["task"] for e in full.events] == [e["task"] for e in gradient.events]
    for name in ("hqp", "hqp+stack"):  # the limits hard: the HQP converges at the pose too
        run = gantry_runs[name]
        assert run.outcome == "converged" and run.pose_error_m < 5e-3, run.detail


@pytest.mark.sim
@pytest.mark.slow
def test_gantry_removal_on_the_threshold_alone_gives_up_the_only_task_and_loses_the_target():
    """The paper's cost trigger without its gate (``removal_null_gradient=1``, the threshold
    alone, the rule before issue 12; the paper's mode otherwise): the start, inside the
    avoidance zones, makes the full method remove the centre task, the only one in the stack,
    at once, though the projected gradient still has freedom; the target is lost.  Each
    removal is the task of the largest score above the threshold.  (The default "stop"
    trigger and the protected centre exist because of this case.)"""
    from controller.config import PAPER_MODE
    from controller.servo import ServoConfig

    settings = ReproduceSettings(controller=ServoConfig(**{**PAPER_MODE, "removal_null_gradient": 1.0}))
    ungated = settings
    full = run_variant(AFMA6, "full", ungated)
    assert full.outcome == "target_lost", full.detail
    removed = [e for e in full.events if e["kind"] == "remove"]
    assert removed[0]["task"] == "centre" and removed[0]["time_s"] < 0.1
    for e in removed:
        assert e["predicted_cost"] > settings.controller.removal_cost_threshold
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
    assert results[0].outcome == "target_lost", results[0].detail  # docs/reproduction.md, the nominal table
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


# ---------------------------------------------------------------------------- issue 12: the paper's
# feature mode and the figures (short runs: the first second of the nominal start, which lies
# inside the avoidance zones of q4 and q5, so the gradient is non-zero from the first cycle)
SHORT_S = 1.0


@pytest.fixture(scope="module")
def short_runs():
    runs = [run_variant(AFMA6, v, duration=SHORT_S) for v in ("classical", "stack+gradient", "full")]
    runs.append(run_variant(AFMA6, "full", ReproduceSettings(features="paper"), duration=SHORT_S))
    return runs


def test_feature_mode_must_be_known():
    with pytest.raises(ValueError, match="features"):
        ReproduceSettings(features="approximate")


@pytest.mark.sim
def test_paper_feature_row_runs_reports_an_outcome_and_changes_the_law(short_runs):
    exact, paper = short_runs[2], short_runs[3]
    assert paper.features == "paper" and paper.label == "full (paper features)"
    assert paper.outcome in OUTCOMES
    assert paper.summary()["features"] == "paper" and exact.summary()["features"] == "exact"
    # the a-priori depth is the prior by design, not a PnP failure
    assert paper.depth_fallbacks == 0
    np.testing.assert_allclose(paper.record.arrays()["error"][0], exact.record.arrays()["error"][0], atol=1e-12)
    table = format_table(short_runs)
    assert "full (paper features)" in table and table.count("full") == 2


@pytest.mark.sim
def test_paper_feature_mode_gives_the_paper_matrices_at_the_desired_depth():
    """The same features s, the paper's L (eq. 31, 32, 35) with every depth = Z* of the taught view."""
    from sim.experiments.reproduce import _Simulation
    from vision.features import moment_features

    views = {}
    for mode in ("exact", "paper"):
        sim = _Simulation(AFMA6, ReproduceSettings(features=mode))
        try:
            views[mode] = (sim.features(sim.camera.capture()), sim.desired)
        finally:
            sim.close()
    (exact, desired), (paper, _) = views["exact"], views["paper"]
    np.testing.assert_allclose(paper.s, exact.s, atol=1e-12)
    np.testing.assert_allclose(paper.depths, desired.depth_ref)
    assert paper.depth_source == "prior" and exact.depth_source == "pnp"
    expected = moment_features(paper.xy, desired.depth_ref, area_ref=desired.area_ref, depth_ref=desired.depth_ref,
                               diagonal=desired.diagonal, method="paper")
    np.testing.assert_allclose(paper.L, expected.L, atol=1e-12)
    # the start view is tilted and far from Z*: the approximation is visibly off
    assert np.max(np.abs(paper.L - exact.L)) > 0.05 * np.max(np.abs(exact.L))


@pytest.mark.sim
def test_projected_gradient_never_exceeds_the_gradient(short_runs):
    for r in short_runs:
        a = r.record.arrays()
        g, pg = a["gradient_norm"], a["projected_gradient_norm"]
        assert g.shape == pg.shape == a["t"].shape
        law = np.isfinite(g)  # NaN only while the controller holds: when the target is lost
        np.testing.assert_array_equal(law, np.all(np.isfinite(a["error"]), axis=1), err_msg=r.label)
        assert law.sum() >= 20, r.label
        assert np.all(pg[law] <= g[law] * (1 + 1e-9) + 1e-12), r.label
        assert np.max(g[law]) > 0.0, r.label  # the start is inside avoidance zones: not vacuous
    classical, gradient = short_runs[0], short_runs[1]
    # six feature rows for six joints: nothing of g survives the full stack (after the first push)
    assert np.nanmax(classical.record.arrays()["projected_gradient_norm"][2:]) < 1e-9
    # the centre task alone leaves most of g free
    a = gradient.record.arrays()
    assert np.nanmin(a["projected_gradient_norm"][2:] / a["gradient_norm"][2:]) > 0.5


@pytest.mark.sim
def test_sigma_min_and_band_are_recorded_per_level_and_joint(short_runs):
    from sim.experiments.trace import LEVEL_NAMES

    classical, gradient = short_runs[0], short_runs[1]
    a = classical.record.arrays()
    sigma, seen = a["sigma_min"], np.all(np.isfinite(a["error"]), axis=1)  # no law while the target is lost
    assert sigma.shape[1] == len(LEVEL_NAMES) and seen.sum() >= 20
    assert np.all(np.isfinite(sigma[2:][seen[2:], LEVEL_NAMES.index("all_features")]))
    assert np.all(np.isnan(sigma[:, LEVEL_NAMES.index("centre")]))
    sigma = gradient.record.arrays()["sigma_min"]
    assert np.all(sigma[2:, LEVEL_NAMES.index("centre")] > 0.0)
    band = gradient.record.arrays()["band"]
    assert band.shape == (len(gradient.record.t), 6)
    np.testing.assert_allclose(band, ReproduceSettings().controller.rho)  # no band_growth in the paper's policy


def _figure_names(robot: str) -> list[str]:
    per_robot = ("joints", "errors", "gradient", "sigma_min", "images")
    per_full_run = ("criteria", "criteria_per_task", "bands", "velocities")
    return ([f"{robot}_{n}.png" for n in per_robot] + [f"{robot}_{n}.png" for n in per_full_run]
            + [f"{robot}_{n}_paper-features.png" for n in per_full_run])


@pytest.mark.sim
def test_every_figure_is_written_and_not_empty(short_runs, tmp_path):
    from sim.experiments.figures import draw_all

    paths = draw_all(short_runs, tmp_path)
    assert sorted(p.name for p in paths) == sorted(_figure_names("afma6"))
    for path in paths:
        assert path.stat().st_size > 10_000, path.name


@pytest.mark.sim
def test_images_figure_shows_the_start_and_goal_dots(short_runs):
    from sim.experiments import figures

    run = short_runs[0]
    assert run.start_view.uv.shape == (4, 2) and run.start_view.image is None  # analytic camera: no GL
    fig = figures.images_plot(run)
    start_ax, goal_ax = fig.axes[:2]
    for ax, view in ((start_ax, run.start_view), (goal_ax, run.goal_view)):
        dots = ax.collections[0].get_offsets()
        np.testing.assert_allclose(np.asarray(dots), view.uv)
    figures._pyplot().close(fig)


def _with_close_events(run):
    """``run`` with stack events 2 ms to 30 ms apart (closer than a label's thickness)."""
    from dataclasses import replace

    close = [(0.30, "remove", "centre"), (0.302, "reinsert", "centre"), (0.31, "push", "alpha"),
             (0.33, "remove", "alpha"), (0.6, "push", "area"), (0.61, "push", "third_order"), (0.9, "remove", "area")]
    events = [{"time_s": t, "kind": k, "task": task, "criteria": {}} for t, k, task in close]
    return replace(run, events=events)


@pytest.mark.sim
def test_event_labels_never_overlap_in_any_figure(short_runs):
    from sim.experiments import figures
    from sim.experiments.event_labels import EVENT_LABEL_GID

    run = _with_close_events(short_runs[2])
    builders = [figures.joints_plot, figures.errors_plot, figures.gradient_plot, figures.sigma_min_plot]
    figs = [build([run, run]) for build in builders]
    figs += [build(run) for build in (figures.criteria_plot, figures.criteria_per_task_plot, figures.bands_plot,
                                      figures.velocities_plot)]
    for fig in figs:
        renderer = fig.canvas.get_renderer()
        texts = [t for ax in fig.axes for t in ax.texts if t.get_gid() == EVENT_LABEL_GID]
        assert texts, fig
        boxes = [t.get_window_extent(renderer) for t in texts]
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                assert not boxes[i].overlaps(boxes[j]), (texts[i].get_text(), texts[j].get_text())
        # every event is labelled once per labelled axes: (1) to (7), alone or in a range
        per_axes: dict = {}
        for t in texts:
            per_axes.setdefault(id(t.axes), []).append(t.get_text())
        for labels in per_axes.values():
            numbers = []
            for text in labels:
                span = text.split(")")[0].strip("(").split("–")
                numbers += list(range(int(span[0]), int(span[-1]) + 1))
            assert numbers == list(range(1, 8)), labels
        figures._pyplot().close(fig)


@pytest.mark.sim
def test_report_names_the_feature_modes_of_its_runs(short_runs):
    from sim.experiments.reproduce import report

    data = report(short_runs, ReproduceSettings())
    assert data["settings"]["features"] == "exact,paper"
    assert [r["features"] for r in data["runs"]] == ["exact", "exact", "exact", "paper"]
    assert report(short_runs[:1], ReproduceSettings())["settings"]["features"] == "exact"


def test_cli_sweep_takes_one_feature_mode(capsys):
    from hal.tools.cli import main

    assert main(["reproduce", "--sweep", "2", "--features", "both"]) == 2
    assert "one feature mode" in capsys.readouterr().err


#: the UR5e case of issue 22: the former scenario, in the UR5e's own cell, where α's wrapped
#: error (+119.5 deg here) asks for the image turn the joints cannot make, while the joint
#: path from start to goal turns it the other way (about 235 deg)
FORMER_UR5E = dict(
    robot="ur5e", q_start=(-2.86469457, -1.55834042, 1.96424629, -1.33995331, -0.94002354, 2.52140806),
    q_goal=UR5E_DEMO_GOAL, duration=7.0, description="the former UR5e scenario (issue 22)",
)  # fmt: skip


@pytest.mark.sim
def test_alpha_branch_from_the_joint_ranges_turns_the_image_the_way_the_joints_can():
    """With alpha_branch="joint_ranges" the α task, once pushed, turns the image the longer way
    round (the joints' way, the reason said at the push); with "shortest" the other way."""
    from controller.servo import ServoConfig
    from sim.experiments.scenario import Scenario
    from vision.features import ALPHA_INDEX

    case = Scenario(**FORMER_UR5E)
    turns = {}
    for rule in ("shortest", "joint_ranges"):
        r = run_variant(case, "stack+gradient", ReproduceSettings(controller=ServoConfig(alpha_branch=rule)))
        push = next(e for e in r.events if e["kind"] == "push" and e["task"] == "alpha")
        t = np.array(r.record.t)
        alpha = np.unwrap(np.array(r.record.error)[:, ALPHA_INDEX])
        i0, i1 = np.searchsorted(t, push["time_s"]), np.searchsorted(t, push["time_s"] + 2.0)
        turns[rule] = alpha[i1] - alpha[i0]  # the change of the α error over 2 s after its push
        if rule == "joint_ranges":
            assert "the longer way round" in push["reason"]
            needed = float(re.search(r"α error (-?[0-9.]+) deg", push["reason"]).group(1))
            assert -245.0 < needed < -235.0  # the long way: about -240 deg (the state at the push sets the digits)
        else:
            assert "way round" not in push["reason"]
    assert turns["shortest"] < -0.1 and turns["joint_ranges"] > 0.1  # e_α → 0 from +119.5 vs from -240.5 deg


@pytest.mark.sim
@pytest.mark.slow
def test_in_the_papers_situation_full_removes_reinserts_and_converges_where_the_gradient_stops():
    """The family's figure scenario (the first member, seed 0, whose plain stack with the limits
    ignored crosses a limit in the last phase).  With the paper's fixed avoidance gain,
    stack+gradient ends at a joint limit and full reaches the true pose after removals, each
    followed by a re-insertion; with the default (cancelling) gain the projected gradient
    alone suffices there and full removes nothing."""
    from controller.servo import ServoConfig
    from sim.experiments.scenario_rules import situation_member

    k, member = situation_member("afma6", 0)
    assert k == 3
    fixed = ReproduceSettings(controller=ServoConfig(avoidance_rule="fixed"))
    assert run_variant(member, "stack+gradient", fixed).outcome == "joint_limit"
    full = run_variant(member, "full", fixed)
    assert full.outcome == "converged", full.detail
    kinds = [e["kind"] for e in full.events if e["kind"] in ("remove", "reinsert")]
    assert kinds and kinds[0] == "remove" and kinds.count("remove") == kinds.count("reinsert")
    assert all(e["task"] != "centre" for e in full.events if e["kind"] == "remove")  # protected
    default = run_variant(member, "full", ReproduceSettings())
    assert default.outcome == "converged" and not any(e["kind"] == "remove" for e in default.events)
