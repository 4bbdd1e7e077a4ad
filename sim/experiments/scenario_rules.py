"""Scenario rules stated before any compared controller runs on them (docs/reproduction.md).

Two rules live here; the Afma6 gantry's nominal scenario has its own (:mod:`sim.experiments.gantry`).

**The UR5e's scenario** (:func:`ur5e_scenario`), the gantry's rule on the UR5e's cell.  The
target stays where the cell has it (``sim/models/ur5e_scene.xml``); the desired view is the
target centred on the optical axis at :data:`UR5E_GOAL_DEPTH`, tilted
:data:`GOAL_TILT_DEG` about its long side, at an angle γ about the optical axis (the image's
in-plane orientation, free: drawn uniformly).  The goal joints are the inverse-kinematics
solutions of that view at least ρ = 10 % inside every range (outside the avoidance bands), the
start the goal camera displaced by the paper's sMd (:mod:`sim.experiments.gantry`), its joints
at least 2 % inside every range.  Among the candidates, corner to corner (the largest sum of
|Δq| in fractions of each range), the first one from which the servo **with the joint limits
ignored** (:attr:`~sim.experiments.reproduce.ReproduceSettings.ignore_limits`: the plain stack,
nothing stops or avoids) reaches the true pose: a scenario the method can solve when the
limits are not in the way.  That servo is none of the compared controllers.

**The near-limit family** (:func:`near_limit_family`), the paper's situation: the goal near a
stop, the start the paper's displacement near the limits.  Each member is drawn by the
robot's scenario rule with three more conditions, all on the start and the goal:

- at least one goal joint inside its avoidance band (the goal is at least 2 % inside its
  limits instead of 10 %), with V(q*) below :data:`GOAL_COST_MAX` (the removal threshold of the
  paper's mode: a goal in a band, not at a stop);
- at least one start joint inside its avoidance band;
- on the UR5e, the servo with the limits ignored reaches the true pose (as its scenario
  rule asks).  Not on the gantry: with the paper's displacement that servo leaves the
  gantry's workspace behind the target from nearly every start (it needs the limits to stay
  in front of the plate), so the condition would leave no member.

Member k of seed S is drawn from numpy's generator seeded with (S, k): the family is
deterministic for a seed, and member k does not depend on the number of members asked for.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from sim.experiments.scenario import UR5E_REPRODUCE_SCENE, Scenario

#: the desired view on the UR5e: the target centred at this depth [m] (GOAL_TILT_DEG as the gantry's)
UR5E_GOAL_DEPTH = 0.45
#: a family's goal cost V(q*) stays below this [units of V]: the removal threshold of the
#: paper's mode (``ServoConfig.removal_cost_threshold``), one joint 6 % of a unit range past its band
GOAL_COST_MAX = 2e-3
#: the avoidance band ρ of the rules (``ServoConfig.rho``'s default)
RHO = 0.1
#: a start at least this fraction of each range inside the limits
START_MARGIN = 0.02
#: a family's goal at least this fraction of each range inside the limits (the default scenario: ρ)
FAMILY_GOAL_MARGIN = 0.02

FAMILY_RULE = (
    "near-limit family: the robot's scenario rule (afma6: sim/experiments/gantry.py, corner to corner over "
    "2000 goals per member; ur5e: sim/experiments/scenario_rules.py) with at least one goal joint inside its "
    f"avoidance band (goal >= {FAMILY_GOAL_MARGIN:g} of each range inside its limits), V(q*) < {GOAL_COST_MAX:g}, "
    "and at least one start joint inside its band; on the ur5e also: the servo with the joint limits "
    "ignored reaches the true pose; member k of seed S drawn from numpy's generator seeded (S, k)"
)


def in_band(robot, q, rho: float = RHO) -> bool:
    """Is a joint of ``q`` inside its avoidance band (the outer ρ of its range at either end)?"""
    qn = (np.asarray(q, dtype=float) - robot.q_min) / (robot.q_max - robot.q_min)
    return bool(np.any((qn < rho) | (qn > 1.0 - rho)))


def _goal_near_limit(robot, cost):
    def accept(q_goal) -> bool:
        return in_band(robot, q_goal) and cost.value(q_goal) < GOAL_COST_MAX

    return accept


def reaches_true_pose_with_limits_ignored(scenario: Scenario) -> bool:
    """The servo with the joint limits ignored (the plain stack, ranges widened, nothing
    avoided or stopped) converges at the true pose from ``scenario``'s start."""
    from sim.experiments.reproduce import ReproduceSettings, run_variant

    return run_variant(scenario, "stack", ReproduceSettings(ignore_limits=True)).outcome == "converged"


# ------------------------------------------------------------------------------------ ur5e
#: the target's centre lies between these heights above the floor [m] (a stand in the cell)
UR5E_TARGET_HEIGHT = (0.2, 1.0)
#: and at least this far from the base's vertical axis [m] (outside the arm's own column)
UR5E_TARGET_MIN_REACH = 0.3


def ur5e_candidates(rng, samples: int, *, goal_margin: float, accept_goal=None, accept_start=None):
    """(score, q_goal, q_start, target pose (R, p)) of the UR5e rule (module doc) over
    ``samples`` goals drawn uniformly from ``rng``, best (corner to corner) first."""
    from hal.robot import RobotModel
    from sim.experiments.gantry import start_from_goal, target_in_camera

    robot = RobotModel.load("ur5e")
    width = robot.q_max - robot.q_min
    lo, hi = robot.q_min + START_MARGIN * width, robot.q_max - START_MARGIN * width
    R_ct, t_ct = target_in_camera(UR5E_GOAL_DEPTH)
    out = []
    for q_goal in rng.uniform(robot.q_min + goal_margin * width, robot.q_max - goal_margin * width, size=(samples, 6)):
        if accept_goal is not None and not accept_goal(q_goal):
            continue
        R_g, p_g = robot.camera_pose(q_goal)
        target_p = p_g + R_g @ t_ct
        if not UR5E_TARGET_HEIGHT[0] <= target_p[2] <= UR5E_TARGET_HEIGHT[1]:
            continue
        if math.hypot(target_p[0], target_p[1]) < UR5E_TARGET_MIN_REACH:
            continue
        # the start on the goal's branch: inverse kinematics from the goal joints
        q_start = robot.solve_camera_pose(*start_from_goal(R_g, p_g), q_goal, iterations=300, max_step=0.05)
        if q_start is None or np.any(q_start < lo) or np.any(q_start > hi):
            continue
        if accept_start is not None and not accept_start(q_start):
            continue
        score = float(np.sum(np.abs(q_start - q_goal) / width))
        out.append((score, q_goal.copy(), q_start, (R_g @ R_ct, target_p)))
    out.sort(key=lambda c: -c[0])
    return out


def _ur5e_pick(candidates, description: str, duration: float = 90.0) -> Scenario | None:
    from sim.experiments.gantry import _quat_wxyz

    for _, q_goal, q_start, (R_t, p_t) in candidates:
        scenario = Scenario(
            robot="ur5e", q_start=tuple(float(v) for v in q_start), q_goal=tuple(float(v) for v in q_goal),
            duration=duration, description=description,
            target=(tuple(float(v) for v in p_t), tuple(float(v) for v in _quat_wxyz(R_t))),
        )  # fmt: skip
        if reaches_true_pose_with_limits_ignored(scenario):
            return scenario
    return None


UR5E_RULE = (
    "UR5e: the cell's target centred at 0.45 m, tilted 20 deg about its long side, the image turned by an angle "
    "drawn uniformly; goal joints by inverse kinematics 10 % inside every range, start the goal camera displaced "
    "by the paper's sMd, 2 % inside; corner to corner, the first candidate from which the servo with the joint "
    "limits ignored reaches the true pose"
)


def ur5e_scenario(seed: int = 0, samples: int = 2000) -> Scenario:
    """The UR5e's scenario by the rule of the module doc (``python -m sim.experiments.scenario_rules``
    prints it; :data:`sim.experiments.scenario.UR5E` holds the result).  ValueError if none."""
    candidates = ur5e_candidates(np.random.default_rng(seed), samples, goal_margin=RHO)
    found = _ur5e_pick(candidates, UR5E_RULE)
    if found is None:
        raise ValueError(f"no UR5e scenario among {len(candidates)} candidates (seed {seed})")
    return found


# ------------------------------------------------------------------------------------ family
def _afma6_member(seed: int, k: int, samples: int = 2000) -> Scenario | None:
    from controller.avoidance import JointLimitCost
    from hal.robot import RobotModel
    from sim.experiments.gantry import _quat_wxyz, choose_goal
    from sim.experiments.scenario import AFMA6

    robot = RobotModel.load("afma6")
    cost = JointLimitCost(robot.q_min, robot.q_max, RHO)
    try:
        q_goal, q_start, (R_t, p_t), _ = choose_goal(
            robot.q_min, robot.q_max, seed=(seed, k), samples=samples, margin=START_MARGIN,
            goal_band=FAMILY_GOAL_MARGIN, accept_goal=_goal_near_limit(robot, cost),
            accept_start=lambda q: in_band(robot, q),
        )  # fmt: skip
    except ValueError:
        return None
    return replace(
        AFMA6, q_start=tuple(float(v) for v in q_start), q_goal=tuple(float(v) for v in q_goal),
        target=(tuple(float(v) for v in p_t), tuple(float(v) for v in _quat_wxyz(R_t))),
        description=f"afma6 near-limit family, seed {seed}, member {k}: {FAMILY_RULE}",
    )  # fmt: skip


def _ur5e_member(seed: int, k: int, samples: int = 500) -> Scenario | None:
    from controller.avoidance import JointLimitCost
    from hal.robot import RobotModel

    robot = RobotModel.load("ur5e")
    cost = JointLimitCost(robot.q_min, robot.q_max, RHO)
    candidates = ur5e_candidates(
        np.random.default_rng((seed, k)), samples, goal_margin=FAMILY_GOAL_MARGIN,
        accept_goal=_goal_near_limit(robot, cost), accept_start=lambda q: in_band(robot, q),
    )  # fmt: skip
    return _ur5e_pick(candidates[:4], f"ur5e near-limit family, seed {seed}, member {k}: {FAMILY_RULE}")


def near_limit_family(robot: str, n: int, seed: int = 0, *, max_draws: int | None = None) -> list[Scenario]:
    """The first ``n`` members of the near-limit family of ``robot`` for ``seed`` (module doc): a
    draw that yields no member is skipped (``max_draws`` draws at most, default 8 n; ValueError
    when fewer than ``n`` members came out)."""
    member = {"afma6": _afma6_member, "ur5e": _ur5e_member}.get(robot)
    if member is None:
        raise ValueError(f"no near-limit family for robot {robot!r}")
    draws = 8 * n if max_draws is None else max_draws
    out: list[Scenario] = []
    k = 0
    while len(out) < n and k < draws:
        found = member(seed, k)
        k += 1
        if found is not None:
            out.append(found)
    if len(out) < n:
        raise ValueError(f"only {len(out)} near-limit {robot} scenarios in {draws} draws (seed {seed})")
    return out


def crosses_a_limit_in_the_last_phase(scenario: Scenario) -> bool:
    """The paper's situation (its Fig. 6): the plain stack with the joint limits ignored crosses
    a limit after its last push (all six rows stacked, nothing left for the avoidance)."""
    from sim.experiments.reproduce import ReproduceSettings, run_variant

    run = run_variant(scenario, "stack", ReproduceSettings(ignore_limits=True))
    pushes = [e["time_s"] for e in run.events if e["kind"] == "push"]
    return len(pushes) == 4 and any(c["time_s"] >= pushes[-1] for c in run.limit_crossings)


#: how the figures' scenario of the family is chosen (``vservo reproduce --goal-near-limits``)
SITUATION_RULE = (
    "the first member of the near-limit family (seed S) from which the plain stack with the joint limits "
    "ignored crosses a limit after its last push (the paper's Fig. 6 situation); no compared controller runs"
)


def situation_member(robot: str, seed: int = 0, max_members: int = 20) -> tuple[int, Scenario]:
    """(k, member k) of :data:`SITUATION_RULE`; ValueError if none among ``max_members``."""
    for k, member in enumerate(near_limit_family(robot, max_members, seed)):
        if crosses_a_limit_in_the_last_phase(member):
            return k, member
    raise ValueError(f"no {robot} member of seed {seed} in the paper's situation among the first {max_members}")


def write_ur5e_scene(target, path=None) -> None:
    """Write the UR5e reproduction's scene: sim/models/ur5e_scene.xml with the target body at
    ``target`` = (pos (3,) [m], quat (w, x, y, z)), to ``path`` (default
    :data:`UR5E_REPRODUCE_SCENE` in the models directory)."""
    import re

    from hal.robot import MODELS_DIR, scene_path

    text = scene_path("ur5e").read_text()
    fmt = lambda a: " ".join(f"{v:.7g}" for v in a)  # noqa: E731
    text, n = re.subn(r'(<body name="target" pos=")[^"]*(" quat=")[^"]*(")',
                      lambda m: f"{m.group(1)}{fmt(target[0])}{m.group(2)}{fmt(target[1])}{m.group(3)}", text)
    if n != 1:
        raise ValueError(f"ur5e_scene.xml: expected one target body, found {n}")
    header = (
        "<!--\n  Written by `python -m sim.experiments.scenario_rules` (do not edit): the UR5e cell of\n"
        "  ur5e_scene.xml with the target placed by the UR5e scenario rule (sim/experiments/scenario_rules.py),\n"
        "  on a stand, for `vservo reproduce` and `vservo demo`.\n-->\n"
    )
    (MODELS_DIR / UR5E_REPRODUCE_SCENE if path is None else path).write_text(header + text)


if __name__ == "__main__":  # python -m sim.experiments.scenario_rules: the UR5e scenario by its rule
    found = ur5e_scenario()
    write_ur5e_scene(found.target)
    print("q_start =", tuple(round(v, 8) for v in found.q_start))
    print("q_goal  =", tuple(round(v, 8) for v in found.q_goal))
    print("target  =", tuple(tuple(round(v, 7) for v in a) for a in found.target))
