"""``vservo reproduce --sweep N``: every variant from N starts around a scenario's start.

One hand-picked start proves little (README "Reproducing the paper"): the sweep draws N starts
near the scenario's, deterministically from ``--seed``, and runs every controller from each.

A start (:func:`draw_starts`): the nominal start camera pose, rotated about a random axis
through the target's centre by an angle uniform in [R/2, R] and translated by a vector
uniform in [-T, T] on each world axis; its joints by inverse kinematics from the nominal
start joints (:meth:`hal.robot.RobotModel.solve_camera_pose`, Pinocchio).  A start is drawn again when the
inverse kinematics does not converge, when the joints land on another branch of the solutions
(a joint more than a quarter of its range from the nominal start's), when a joint is
outside its limits (or within 1 % of its range of one), when a dot is out of the image, or, with ``near_limits``, when
no joint lies inside its avoidance zone (the band ρ of eq. 37 at either end of its range,
as in the paper's Fig. 7).

The runs are independent and deterministic; they are spread over ``workers`` processes.
"""

from __future__ import annotations

import math
import os
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context

import numpy as np

from hal.errors import VservoError
from sim.experiments.reproduce import run_variant
from sim.experiments.scenario import Scenario
from sim.experiments.scenario_rules import in_band
from sim.experiments.trace import OUTCOMES


#: a start whose joints differ from the nominal start's by more than this fraction of a
#: joint's range is on another branch of the inverse kinematics (not "near" it): drawn again
MAX_BRANCH_JUMP = 0.25


class StartsUnavailable(VservoError):
    """No valid start could be drawn: ``attempts`` tries around ``scenario``, ``reasons``
    counts why each was refused."""

    def __init__(self, scenario: str, attempts: int, reasons: dict[str, int]) -> None:
        self.scenario = scenario
        self.attempts = attempts
        self.reasons = dict(reasons)
        super().__init__(
            f"no valid start around the {scenario} scenario in {attempts} draws (refused: {self.reasons}); "
            "use a smaller --rotation-deg / --translation-m"
        )


@dataclass(frozen=True)
class SweepSettings:
    """``n`` starts, drawn from ``seed``; rotation magnitude uniform in [``rotation_deg``/2,
    ``rotation_deg``] [deg] about a random axis through the target's centre; translation
    uniform in ±``translation_m`` [m] on each axis; ``near_limits``: every start has a joint
    in its avoidance zone; ``workers``: processes running the runs."""

    n: int = 20
    seed: int = 0
    rotation_deg: float = 20.0
    translation_m: float = 0.05
    near_limits: bool = False
    workers: int = 2

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ValueError(f"--sweep needs at least one start, got {self.n}")
        if not (self.rotation_deg >= 0.0 and self.translation_m >= 0.0):
            raise ValueError("--rotation-deg and --translation-m must be >= 0")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    import pinocchio as pin

    return pin.exp3(np.asarray(axis, dtype=float) * angle)


def draw_starts(
    scenario: Scenario, settings: SweepSettings, *, rho: float, stop_distance: np.ndarray | None = None,
    max_attempts_per_start: int = 200,
) -> list[tuple[float, ...]]:
    """``settings.n`` start joint vectors around ``scenario.q_start`` (module doc), in draw order.

    ``rho``: the avoidance band (fraction of each range) for ``near_limits``;
    ``stop_distance`` (n,) [rad or m]: how far inside its limits a start joint must be
    (default 1 % of each range).  Raises :class:`StartsUnavailable`."""
    from sim.camera import SimCamera
    from sim.world import SimWorld

    world = SimWorld(scenario.robot, scenario.scene, target_pose=scenario.target)
    robot = world.robot
    camera = SimCamera(world, "analytic")
    q_nominal = np.asarray(scenario.q_start, dtype=float)
    width = robot.q_max - robot.q_min
    stop = 0.01 * width if stop_distance is None else np.asarray(stop_distance, dtype=float)
    world.reset(q=q_nominal)
    world.sync_kinematics()
    centre = world.dot_positions().mean(axis=0)
    R0, p0 = robot.camera_pose(q_nominal)
    rng = np.random.default_rng(settings.seed)
    starts: list[tuple[float, ...]] = []
    refused: Counter = Counter()
    attempts = 0
    while len(starts) < settings.n:
        attempts += 1
        if attempts > max_attempts_per_start * settings.n:
            camera.close()
            raise StartsUnavailable(scenario.robot, attempts - 1, refused)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = math.radians(rng.uniform(settings.rotation_deg / 2.0, settings.rotation_deg))
        shift = rng.uniform(-settings.translation_m, settings.translation_m, size=3)
        Rd = _rotation(axis, angle)
        pose = (Rd @ R0, Rd @ (p0 - centre) + centre + shift)
        q = robot.solve_camera_pose(*pose, q_nominal)  # None when it does not converge
        if q is None:
            refused["no inverse kinematics"] += 1
            continue
        if np.max(np.abs(q - q_nominal) / width) > MAX_BRANCH_JUMP:
            refused["another inverse-kinematics branch"] += 1
            continue
        if np.any(q < robot.q_min + stop) or np.any(q > robot.q_max - stop):
            refused["outside the joint limits"] += 1
            continue
        if settings.near_limits and not in_band(robot, q, rho):
            refused["no joint in its avoidance zone"] += 1
            continue
        world.reset(q=q)
        dots = camera.project()
        if not dots.all_visible:
            refused["a dot out of view"] += 1
            continue
        starts.append(tuple(float(v) for v in q))
    camera.close()
    return starts


#: a target lost this soon [s] after a removal counts against the removal (issue 22's target)
LOST_AFTER_REMOVAL_S = 2.0


def _one_run(args) -> dict:
    """Worker: one run, as its JSON record (``label`` names the controller: the variant, or
    an ablation's name for the variant with other settings)."""
    index, scenario, variant, settings, label = args
    result = run_variant(scenario, variant, settings)
    kinds = [e["kind"] for e in result.events]
    return {
        "start_index": index,
        "variant": label,
        "outcome": result.outcome,
        "final_error": result.final_error,
        "pose_error_m": result.pose_error_m,
        "pose_error_rad": result.pose_error_rad,
        "converge_time_s": result.converge_time_s,
        "duration_s": result.duration_s,
        "limit_joint": result.limit_joint,
        "failed_task": result.failed_task,
        "detail": result.detail,
        "removals": kinds.count("remove"),
        "reinsertions": kinds.count("reinsert"),
        "events": result.events,
        "limit_crossings": result.limit_crossings,
        "wall_time_s": result.wall_time_s,
    }


def run_jobs(jobs: Sequence[tuple], workers: int, progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Every job (start index, scenario, variant, ReproduceSettings, label) run, on ``workers``
    processes, as records in job order."""
    runs: list[dict] = []
    if workers == 1:
        for job in jobs:
            runs.append(_one_run(job))
            if progress:
                progress(runs[-1])
        return runs
    # spawn: a fresh interpreter per worker (MuJoCo and threads do not like fork)
    env_threads = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            for record in pool.map(_one_run, jobs):
                runs.append(record)
                if progress:
                    progress(record)
    finally:
        for k, v in env_threads.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return runs


def lost_after_removal(record: dict, within: float = LOST_AFTER_REMOVAL_S) -> bool:
    """Did the run end with the target lost within ``within`` [s] of a removal?"""
    if record["outcome"] != "target_lost":
        return False
    end = record["duration_s"]
    return any(e["kind"] == "remove" and 0.0 <= end - e["time_s"] <= within for e in record["events"])


def summarise(runs: Sequence[dict], variants: Sequence[str]) -> dict:
    """Per controller: the count of each outcome, the removals and re-insertions per run (mean
    and max), the median time to the goal [s] of the converged runs, and the runs that lost
    the target within :data:`LOST_AFTER_REMOVAL_S` of a removal."""
    out = {}
    for v in variants:
        mine = [r for r in runs if r["variant"] == v]
        times = sorted(r["converge_time_s"] for r in mine if r["converge_time_s"] is not None)
        removals = [r["removals"] for r in mine]
        out[v] = {
            **{o: sum(r["outcome"] == o for r in mine) for o in OUTCOMES},
            "runs": len(mine),
            "removals_per_run": round(float(np.mean(removals)), 3) if mine else 0.0,
            "max_removals": max(removals, default=0),
            "runs_with_removal": sum(n > 0 for n in removals),
            "median_time_to_goal_s": round(float(np.median(times)), 2) if times else None,
            "lost_after_removal": sum(lost_after_removal(r) for r in mine),
        }
    return out


def run_sweep(
    scenario: Scenario,
    sweep: SweepSettings,
    variants: Sequence[str],
    settings,
    *,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Every variant from every start (module doc); the ``{"sweep": {...}}`` report of
    ``vservo reproduce --sweep --json``.  ``settings``: the runs' ReproduceSettings."""
    starts = draw_starts(scenario, sweep, rho=settings.controller.rho)
    jobs = [(i, replace(scenario, q_start=q), v, settings, v) for i, q in enumerate(starts) for v in variants]
    runs = run_jobs(jobs, sweep.workers, progress)
    return {
        "sweep": {
            **{k: v for k, v in asdict(sweep).items() if k != "workers"},
            "robot": scenario.robot,
            "starts": [list(q) for q in starts],
            "summary": summarise(runs, variants),
            "runs": runs,
        }
    }


def run_family(
    scenarios: Sequence[Scenario], variants: Sequence[str], settings, *, rule: str, seed: int, workers: int = 2,
    progress: Callable[[dict], None] | None = None,
) -> dict:
    """Every variant on every scenario of a family (``vservo reproduce --goal-near-limits``):
    the ``{"sweep": {...}}`` report, with the ``rule`` that made the scenarios and each one's
    start, goal and target."""
    jobs = [(i, sc, v, settings, v) for i, sc in enumerate(scenarios) for v in variants]
    runs = run_jobs(jobs, workers, progress)
    return {
        "sweep": {
            "family": "goal-near-limits", "rule": rule, "n": len(scenarios), "seed": seed,
            "robot": scenarios[0].robot if scenarios else None,
            "scenarios": [{"q_start": list(sc.q_start), "q_goal": list(sc.q_goal),
                           "target": [list(sc.target[0]), list(sc.target[1])] if sc.target else None}
                          for sc in scenarios],
            "summary": summarise(runs, variants),
            "runs": runs,
        }
    }


def format_sweep(report: dict) -> str:
    """The table of outcome counts per variant of a sweep report."""
    s = report["sweep"]
    header = ("variant", *OUTCOMES, "removals/run", "median t [s]", "lost<2s")
    rows = [
        (v, *(str(c[o]) for o in OUTCOMES), f"{c['removals_per_run']:g}",
         "-" if c["median_time_to_goal_s"] is None else f"{c['median_time_to_goal_s']:g}", str(c["lost_after_removal"]))
        for v, c in s["summary"].items()
    ]  # fmt: skip
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    title = f"{s['n']} {s['robot']} scenarios of the near-limit family, seed {s['seed']} ({s['rule']})" if "family" in s else (
        f"sweep: {s['n']} starts around the {s['robot']} start, seed {s['seed']}, rotation "
        f"[{s['rotation_deg'] / 2:g}, {s['rotation_deg']:g}] deg about a random axis through the target, "
        f"translation ±{s['translation_m']:g} m" + (", a joint in its avoidance zone" if s["near_limits"] else "")
    )
    return "\n".join([title, line(header), line(tuple("-" * w for w in widths)), *(line(r) for r in rows)])
