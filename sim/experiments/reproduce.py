"""``vservo reproduce``: the paper's experiment (docs/reproduction.md), measured on the simulator
(its command line: :mod:`sim.experiments.reproduce_cli`).

Four controllers, the same start, goal, gains and camera, on the Afma6 gantry and then on the
UR5e arm (:data:`SCENARIOS`):

1. ``classical``: the six features as one task from the start;
2. ``stack``: the tasks pushed one by one (centre, alpha, area, third_order), no avoidance;
3. ``stack+gradient``: + the projected gradient of the joint-limit cost;
4. ``full``: + the stack controller (removal and re-insertion of a task).

Everything runs in one process, stepped and deterministic, faster than real time:
:class:`sim.mujoco_arm.MujocoArm` with the stepped clock, :class:`sim.camera.SimCamera`
(analytic projection of the dots by default, rendered images with ``--camera rendered``),
:class:`vision.pipeline.VisionPipeline` from the dots' pixels (or the image) to the feature
set, and :class:`controller.servo.ServoController` for the law.  One control cycle::

    state = arm.read(); frame = camera.capture(); features = pipeline.process_*(frame)
    out = controller.step(ControlInputs(state.stamp, q, qdot, features, J_camera(q)))
    arm.write(out.qdot); arm.advance(control_period)

The goal features are taught by the pipeline itself from the camera's view at the goal
configuration (as an operator would teach them), then the arm is put at the start.

A run ends (:class:`RunResult` ``outcome``) when

- ``converged``: every task is in the stack (none pending or removed), every feature error
  is below ``convergence_tolerance`` AND the camera is at the taught pose: within
  ``pose_tolerance_m`` and ``pose_tolerance_rad`` of the camera pose at the goal joints
  (known in simulation).  Judged on what the user cares about, the arm at the goal;
- ``wrong_pose``: the features are at the goal but the camera is not (a pose that gives the
  same image, e.g. the twin turned 180 deg about the target normal);
- ``joint_limit``: a joint reaches one of its limits, where the arm's position guard stops it
  (``hal.arm.limits.JointLimits.position_margin`` inside the range, plus ``limit_tolerance`` of
  the range), as the real robot's stop would (``limit_joint``, ``limit_time_s`` say which and
  when);
- ``target_lost``: the target is out of sight for longer than ``lost_timeout`` (out of the
  image, degenerate view);
- ``diverged``: the arm faults (an arm error);
- ``timeout``: none of these within the scenario's duration.

Every run reports its final pose error (``pose_error_m``, ``pose_error_rad``).

Feature mode (``ReproduceSettings.features``, ``--features``): ``exact`` (default) gives the
controller the exact interaction matrices (the chain rule with the per-point depths of the
target's pose, by PnP); ``paper`` the paper's approximations (its eq. 31, 32, 35, exact only
for a target parallel to the image plane) with one a-priori depth for every dot, the desired
depth Z* (1/Z* = mean of 1/Z_k over the dots in the taught view), as the paper does: its
Z_g "is not known, and must be approximated by an a-priori value".  Only L changes: s and s*
are the same in both modes.  ``--features both`` runs every variant in both modes (the paper
rows are labelled "full (paper features)" etc.).

The displacement, the goal and the controller settings, and why they were chosen, are in the
README section "Reproducing the paper" and in :data:`SCENARIOS` / :class:`ReproduceSettings`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from controller.servo import PAPER_RULES, ControlInputs, ServoConfig, ServoController, Variant
from controller.tasks import CLASSICAL_TASK
from hal.arm.errors import ArmError
from hal.arm.limits import JointLimits
from sim.experiments.scenario import SCENARIOS, Scenario
from sim.experiments.trace import (
    LEVEL_NAMES,
    TASK_NAMES,
    CameraView,
    RunRecord,
    RunResult,
    pose_error,
    velocity_continuity,
)
from vision.features import METHODS as FEATURE_MODES

#: the four controllers, in the paper's order
VARIANTS: tuple[str, ...] = tuple(v.value for v in Variant)
__all__ = [
    "CLASSICAL_TASK", "FEATURE_MODES", "PAPER_POLICY", "VARIANTS", "ReproduceSettings", "format_table", "report",
    "run_all", "run_variant",
]  # fmt: skip
#: the stack controller's rules in the reproduction's ``full`` variant: the paper's plain policy
#: (:data:`controller.supervisor.PAPER_RULES`: push; remove when the predicted cost crosses the
#: threshold, the task of the largest score; re-insert when the danger has passed; hold when
#: the target is lost).  The extensions (``rising``, ``lookahead``, ``band_growth``,
#: ``exchange``, ``min_interval``) are options: ``--rules`` (docs/reproduction.md, the ablation).
PAPER_POLICY: tuple[str, ...] = PAPER_RULES
#: with ``ReproduceSettings.ignore_limits`` every range is widened by this many times its
#: width on each side (the arm never reaches the widened limits in a 90 s run)
IGNORED_LIMITS_WIDENING = 2.0


# ---------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ReproduceSettings:
    """Settings shared by every run (units in brackets).

    ``controller``: the stack controller's configuration, the same for the four variants
    (each run replaces only its ``variant`` and the control period); its defaults are the
    controller's own (:class:`controller.servo.ServoConfig`: λ = 0.5 /s, κ = 1, ρ = 0.1,
    removal when the predicted V exceeds 2e-3 — one joint of range Δq about 6 % of its
    range past its avoidance threshold — while the projected gradient is null, ‖P_k g‖ ≈ 0
    (the stack leaves the avoidance no freedom), re-insertion when the danger has passed,
    ...), with the paper's plain policy ``PAPER_POLICY``.

    Loop: ``control_period`` [s] (default 0.01 with the analytic camera, the frame period
    with the rendered one), ``camera`` "analytic" or "rendered", ``width``/``height`` [px],
    ``camera_rate`` [Hz] for the rendered camera.

    ``features``: the interaction matrices given to the controller, one of
    :data:`FEATURE_MODES`: "exact" (default; depths by PnP) or "paper" (the paper's
    approximations with the a-priori depth Z* of the taught view, module doc).

    Outcome: ``convergence_tolerance`` on max |e| (feature units), ``pose_tolerance_m`` [m] and
    ``pose_tolerance_rad`` [rad] on the camera pose at convergence, ``limit_tolerance``
    (fraction of each joint's range, beyond the arm's own stop margin), ``lost_timeout`` [s].

    ``ignore_limits``: the servo "with the joint limits ignored" of a scenario rule: the arm,
    MuJoCo and the controller get ranges widened by :data:`IGNORED_LIMITS_WIDENING` times each
    range on both sides, so nothing stops or avoids at the real limits; the run records where
    it crosses them (:attr:`RunResult.limit_crossings`) instead of ending there.
    """

    controller: ServoConfig = field(default_factory=ServoConfig)
    control_period: float | None = None
    camera: str = "analytic"
    width: int = 640
    height: int = 480
    camera_rate: float = 25.0
    features: str = "exact"
    convergence_tolerance: float = 1e-4
    pose_tolerance_m: float = 5e-3
    pose_tolerance_rad: float = 0.02
    limit_tolerance: float = 1e-3
    lost_timeout: float = 0.5
    ignore_limits: bool = False

    def __post_init__(self) -> None:
        if self.features not in FEATURE_MODES:
            raise ValueError(f"features must be one of {FEATURE_MODES}, got {self.features!r}")

    @property
    def period(self) -> float:
        """The control period [s] in use."""
        if self.control_period is not None:
            return float(self.control_period)
        return 0.01 if self.camera == "analytic" else 1.0 / self.camera_rate

    def servo_config(self, variant: str) -> ServoConfig:
        return replace(self.controller, variant=variant, control_period=self.period)


# ---------------------------------------------------------------------------- one run
class _Simulation:
    """The simulated arm, camera and vision pipeline of one scenario (built once per run)."""

    def __init__(self, scenario: Scenario, settings: ReproduceSettings) -> None:
        from sim.camera import SimCamera
        from sim.mujoco_arm import MujocoArm
        from sim.world import SimWorld
        from vision.pipeline import VisionPipeline
        from vision.target import TargetModel

        rendered = settings.camera == "rendered"
        self.world = SimWorld(
            scenario.robot, scenario.scene, rendering=rendered, target_pose=scenario.target,
            unlimited=settings.ignore_limits,
        )  # fmt: skip
        self.robot = self.world.robot
        #: the limits the arm and the controller obey: the robot's, or widened (ignore_limits)
        self.limits = JointLimits.from_robot(self.robot)
        if settings.ignore_limits:
            wide = IGNORED_LIMITS_WIDENING * self.limits.range
            self.limits = replace(self.limits, q_min=self.limits.q_min - wide, q_max=self.limits.q_max + wide)
        self.camera = SimCamera(
            self.world, settings.camera, settings.width, settings.height, rate=settings.camera_rate
        )
        self.pipeline = VisionPipeline(self.camera.intrinsics, TargetModel())
        # teach the goal from the camera's own view at the goal configuration
        self.world.reset(q=np.asarray(scenario.q_goal, dtype=float))
        frame = self.camera.capture()
        # the dots' identities come from the model (the simulator projects dots 0..3 in order)
        if self.camera.mode == "rendered":
            self.desired = self.pipeline.teach(image=frame.image, reference_uv=frame.dots.uv)
        else:
            self.desired = self.pipeline.teach(uv=frame.dots.uv, labelled=True)
        self.goal_view = self.view(frame)
        if settings.features == "paper":
            # the paper's interaction matrices, one a-priori depth for every dot: the desired
            # depth Z* of the view just taught (VisionPipeline's depth_prior defaults to it)
            self.pipeline = VisionPipeline(
                self.camera.intrinsics, TargetModel(), self.desired, depth_mode="prior", feature_method="paper"
            )
        self.arm = MujocoArm(
            world=self.world, clock="stepped", limits=self.limits, q_initial=np.asarray(scenario.q_start, dtype=float)
        )
        self.pipeline.reset()

    def view(self, frame) -> CameraView:
        """The camera's view in ``frame`` (the paper's Fig. 4): the dots' pixels from the camera
        model, and the rendered image when the camera renders."""
        return CameraView(frame.dots.uv.copy(), self.camera.width, self.camera.height, frame.image)

    def features(self, frame):
        if frame.image is not None:
            # labels fixed from the model at acquisition, then tracked in the image
            return self.pipeline.process_image(frame.image, frame.stamp, reference_uv=frame.dots.uv)
        return self.pipeline.process_pixels(frame.dots.uv, frame.stamp, labelled=True)

    def close(self) -> None:
        self.arm.shutdown()
        self.camera.close()


def _limit_side(robot, q: np.ndarray, j: int) -> str:
    """Which of joint ``j``'s limits ``q`` is nearer: "lower" or "upper"."""
    return "lower" if q[j] - robot.q_min[j] < robot.q_max[j] - q[j] else "upper"


def _task_rows(out) -> tuple[list, list, list, list]:
    """(C1, C2, score) per paper task (columns :data:`TASK_NAMES`, NaN when not in the stack
    or when the gradient is zero) and σ_min of J̃_i per task's level (columns
    :data:`LEVEL_NAMES`, NaN when not in the stack) of one cycle's output."""
    c1 = [math.nan] * len(TASK_NAMES)
    c2 = [math.nan] * len(TASK_NAMES)
    score = [math.nan] * len(TASK_NAMES)
    sigma = [math.nan] * len(LEVEL_NAMES)
    criteria = out.gradient_norm > 0.0
    for status in out.tasks:
        if status.name in LEVEL_NAMES:
            sigma[LEVEL_NAMES.index(status.name)] = status.sigma_min
        if criteria and status.name in TASK_NAMES:
            i = TASK_NAMES.index(status.name)
            c1[i], c2[i], score[i] = status.c1, status.c2, status.score
    return c1, c2, score, sigma


def run_variant(
    scenario: Scenario,
    variant: str,
    settings: ReproduceSettings | None = None,
    *,
    duration: float | None = None,
) -> RunResult:
    """One run of ``variant`` on ``scenario`` (module doc); returns its :class:`RunResult`."""
    settings = settings or ReproduceSettings()
    variant = Variant(variant).value
    duration = scenario.duration if duration is None else float(duration)
    wall0 = time.perf_counter()
    sim = _Simulation(scenario, settings)
    robot = sim.robot
    limits = sim.limits
    controller = ServoController.for_features(settings.servo_config(variant), limits, sim.desired.s_star)
    period = settings.period
    width = robot.q_max - robot.q_min
    record = RunRecord()
    outcome, detail = "timeout", f"not converged within {duration:g} s"
    limit_joint = limit_time = converge_time = None
    failed_task: str | None = None
    lost_since: float | None = None
    margin_min = np.full(robot.n, np.inf)
    # the arm's guard stops a joint position_margin inside its range: that is "at the limit"
    stop_distance = np.asarray(sim.arm.limits.position_margin) + settings.limit_tolerance * width
    crossings: list[dict] = []  # ignore_limits: where the run crosses the real limits
    beyond = np.zeros(robot.n, dtype=bool)
    last_error = np.full(6, np.nan)
    goal_pose = robot.camera_pose(np.asarray(scenario.q_goal, dtype=float))
    q = np.asarray(scenario.q_start, dtype=float)  # the last measured joints [rad or m]
    depth_fallbacks = 0  # frames whose depths fell back to the prior because PnP failed (vision.pose)
    start_view = None
    no_band = [math.nan] * robot.n
    try:
        sim.arm.configure()
        sim.arm.activate()
        steps = int(round(duration / period))
        for _ in range(steps + 1):
            state = sim.arm.read()
            q = np.asarray(state.positions)
            t = float(state.stamp)
            margin = np.minimum(q - robot.q_min, robot.q_max - q)
            margin_min = np.minimum(margin_min, margin)
            frame = sim.camera.capture()
            if start_view is None:
                start_view = sim.view(frame)
            features = sim.features(frame)
            out = controller.step(
                ControlInputs(
                    stamp=t,
                    q=q,
                    qdot_measured=np.asarray(state.velocities),
                    features=features,
                    camera_jacobian=robot.camera_jacobian(q),
                )
            )
            error = np.asarray(features.error, dtype=float) if features.valid else np.full(6, np.nan)
            if features.valid:
                last_error = error
                if features.depth_source == "prior_fallback":
                    depth_fallbacks += 1
            c1, c2, score, sigma = _task_rows(out)
            avoidance = controller.avoidance
            record.t.append(t)
            record.q.append(q.copy())
            record.qdot.append(out.qdot.copy())
            record.qdot_law.append(np.asarray(out.qdot_law, dtype=float).copy())
            record.error.append(error)
            record.cost.append(out.cost)
            record.c1.append(c1)
            record.c2.append(c2)
            record.score.append(score)
            record.sigma_min.append(sigma)
            if avoidance is None:  # holding: no law this cycle
                record.gradient_norm.append(math.nan)
                record.projected_gradient_norm.append(math.nan)
                record.band.append(no_band)
            else:
                record.gradient_norm.append(math.hypot(*avoidance.gradient.tolist()))
                record.projected_gradient_norm.append(math.hypot(*avoidance.projected_gradient.tolist()))
                record.band.append(avoidance.band)
            active = out.stack[-1] if out.stack else None

            at_stop = margin <= stop_distance
            if settings.ignore_limits:  # the run goes on: record each crossing of a real limit
                for j in np.flatnonzero(at_stop & ~beyond):
                    crossings.append({
                        "time_s": t, "joint": robot.joint_names[j], "side": _limit_side(robot, q, j), "stack": list(out.stack),
                        "pending": list(out.pending), "removed": list(out.removed),
                    })  # fmt: skip
                beyond = at_stop
            elif at_stop.any():
                at_limit = np.flatnonzero(at_stop)
                j = int(at_limit[np.argmin(margin[at_limit] / width[at_limit])])
                outcome, limit_joint, limit_time, failed_task = "joint_limit", robot.joint_names[j], t, active
                detail = f"{robot.joint_names[j]} at its {_limit_side(robot, q, j)} limit ({q[j]:.4f}) at t = {t:.2f} s"
                break
            if not features.valid:
                lost_since = t if lost_since is None else lost_since
                if t - lost_since >= settings.lost_timeout:
                    outcome, failed_task = "target_lost", active
                    detail = f"target lost for {t - lost_since:.2f} s: {features.lost_reason} ({features.lost_detail})"
                    break
            else:
                lost_since = None
                complete = not out.pending and not out.removed and len(out.stack) > 0
                if complete and np.max(np.abs(error)) < settings.convergence_tolerance:
                    dp, dr = pose_error(robot.camera_pose(q), goal_pose)
                    at_goal = dp <= settings.pose_tolerance_m and dr <= settings.pose_tolerance_rad
                    outcome, converge_time = ("converged", t) if at_goal else ("wrong_pose", None)
                    detail = (
                        f"max |e| = {np.max(np.abs(error)):.2e} < {settings.convergence_tolerance:g} at t = {t:.2f} s, "
                        f"camera {dp * 1e3:.1f} mm and {np.degrees(dr):.1f} deg from the taught pose"
                        + ("" if at_goal else " (another pose with the same image)")
                    )
                    break
            sim.arm.write(out.qdot)
            sim.arm.advance(period)
    except ArmError as exc:
        outcome, detail = "diverged", f"arm error: {exc}"
        failed_task = controller.stack[-1] if controller.stack else None
    finally:
        sim.close()

    final_pose_error = pose_error(robot.camera_pose(q), goal_pose)
    events = [e.as_record() for e in controller.events if e.kind.is_stack_event]
    continuity = velocity_continuity(record, events)
    names = robot.joint_names
    return RunResult(
        robot=scenario.robot,
        variant=variant,
        outcome=outcome,
        failed_task=failed_task,
        events=events,
        final_error=float(np.nanmax(np.abs(last_error))) if np.any(np.isfinite(last_error)) else math.nan,
        converge_time_s=converge_time,
        min_limit_margin={n: float(m) for n, m in zip(names, margin_min)},
        min_limit_margin_normalised={n: float(m / w) for n, m, w in zip(names, margin_min, width)},
        limit_joint=limit_joint,
        limit_time_s=limit_time,
        detail=detail,
        duration_s=float(record.t[-1]) if record.t else 0.0,
        wall_time_s=time.perf_counter() - wall0,
        continuity=continuity,
        depth_fallbacks=depth_fallbacks,
        pose_error_m=float(final_pose_error[0]),
        pose_error_rad=float(final_pose_error[1]),
        joint_names=tuple(names),
        q_min=robot.q_min.copy(),
        q_max=robot.q_max.copy(),
        rho=settings.controller.rho,
        record=record,
        features=settings.features,
        damping_threshold=settings.controller.damping_threshold,
        start_view=start_view,
        goal_view=sim.goal_view,
        limit_crossings=crossings,
    )


def run_all(
    robots: Sequence[str],
    variants: Sequence[str] = VARIANTS,
    settings: ReproduceSettings | None = None,
    *,
    features: Sequence[str] | None = None,
    progress: Callable[[RunResult], None] | None = None,
    scenarios: dict[str, Scenario] | None = None,
) -> list[RunResult]:
    """Every variant on every robot's scenario (``scenarios``, default :data:`SCENARIOS`), in
    order; with ``features`` (modes of :data:`FEATURE_MODES`, default the settings' one) every
    variant once per mode, the modes in the order given."""
    settings = settings or ReproduceSettings()
    modes = (settings.features,) if features is None else tuple(features)
    scenarios = SCENARIOS if scenarios is None else scenarios
    results = []
    for robot in robots:
        for mode in modes:
            for variant in variants:
                result = run_variant(scenarios[robot], variant, replace(settings, features=mode))
                if progress is not None:
                    progress(result)
                results.append(result)
    return results


# ---------------------------------------------------------------------------- reporting
def _event_sequence(events: Sequence[dict], limit: int = 7) -> str:
    short = {"push": "+", "remove": "-", "reinsert": "^"}
    later = [e for e in events if e["time_s"] > 0.0]
    text = " ".join(f"{short[e['kind']]}{e['task']}@{e['time_s']:.1f}" for e in later[:limit])
    return text + (f" ... (+{len(later) - limit} more)" if len(later) > limit else "")


def format_table(results: Sequence[RunResult]) -> str:
    """The terminal table of the runs."""
    header = ("robot", "variant", "outcome", "failed task", "final |e|", "conv. [s]", "min margin", "events")
    rows = []
    for r in results:
        outcome = r.outcome if r.outcome != "joint_limit" else f"joint_limit {r.limit_joint} @{r.limit_time_s:.1f}s"
        worst = min(r.min_limit_margin_normalised, key=r.min_limit_margin_normalised.get)
        rows.append(
            (
                r.robot,
                r.label,
                outcome,
                r.failed_task or "-",
                f"{r.final_error:.1e}",
                "-" if r.converge_time_s is None else f"{r.converge_time_s:.1f}",
                f"{100 * r.min_limit_margin_normalised[worst]:.1f}% {worst}",
                _event_sequence(r.events) or "-",
            )
        )
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    out = [line(header), line(tuple("-" * w for w in widths))]
    out += [line(row) for row in rows]
    out.append(
        "events: +push -remove ^reinsert task@time[s]; min margin: smallest distance to a limit over "
        "the run, in % of that joint's range"
    )
    return "\n".join(out)


def _jsonable(value):
    """Plain JSON types for a report: sets become sorted lists, enums their values."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (set, frozenset)):
        return sorted(_jsonable(v) for v in value)
    if hasattr(value, "value") and not isinstance(value, (int, float, str, bool)):
        return value.value
    return value


def report(results: Sequence[RunResult], settings: ReproduceSettings, scenarios: dict[str, Scenario] | None = None) -> dict:
    """The JSON report: {"runs": [...], "scenarios": {...}, "settings": {...}} (``scenarios``
    the ones run, default :data:`SCENARIOS`)."""
    scenarios = SCENARIOS if scenarios is None else scenarios
    robots = sorted({r.robot for r in results}, key=list(SCENARIOS).index)
    return _jsonable({
        "runs": [r.summary() for r in results],
        "scenarios": {name: asdict(scenarios[name]) for name in robots},
        # the feature modes of the runs ("exact", "paper" or "exact,paper" with --features both)
        "settings": {**asdict(settings), "control_period": settings.period,
                     "features": ",".join(dict.fromkeys(r.features for r in results)) or settings.features},
    })
