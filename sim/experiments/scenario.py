"""The scenarios of the experiments (``vservo reproduce``, ``vservo demo``): a robot, a start
and a goal, and why they were chosen.  One type, :class:`Scenario`, for both."""

from __future__ import annotations

from dataclasses import dataclass

from sim.experiments.gantry import DISPLACEMENT_T as AFMA6_DISPLACEMENT_T
from sim.experiments.gantry import DISPLACEMENT_UTHETA_DEG as AFMA6_DISPLACEMENT_UTHETA_DEG

__all__ = [
    "AFMA6", "AFMA6_DISPLACEMENT_T", "AFMA6_DISPLACEMENT_UTHETA_DEG", "DEMO_SCENARIOS", "SCENARIOS", "UR5E",
    "UR5E_GOAL", "UR5E_OFFSET", "UR5E_START_OFFSET", "Scenario",
]


@dataclass(frozen=True)
class Scenario:
    """A start and a goal for one robot.

    ``robot``: model name in sim/models; ``q_start``, ``q_goal`` (6,) [rad or m]; ``duration``
    [s] of simulated time before a run is a timeout; ``description``: what was chosen and why;
    ``scene``: another scene file with this robot (default ``sim/models/<robot>_scene.xml``).
    """

    robot: str
    q_start: tuple[float, ...]
    q_goal: tuple[float, ...]
    duration: float
    description: str
    scene: str | None = None


AFMA6 = Scenario(
    robot="afma6",
    # both by the rule of sim/experiments/gantry.py (python -m sim.experiments.gantry writes the
    # scene's target and home keyframe; tests/test_reproduce.py checks that they agree)
    q_start=(0.09459279, -0.48212782, 0.14588967, -2.3065083, 2.40230727, 0.14711011),
    q_goal=(-0.24330791, 0.06571331, 0.00306461, 1.24872963, 1.89130107, -1.26850974),
    duration=90.0,
    description=(
        "Afma6 gantry. Goal: target centred on the optical axis at 0.55 m, tilted 20 deg about its long "
        "side. Start: the goal camera displaced by the paper's sMd, t = (+491, -120, 340) mm, u.theta = "
        "(-70, -35, 110) deg: the published values with one sign fix, t_x negated (read literally the "
        "target is 60 deg off the start camera's axis; of the four sign patterns that keep it in view "
        "this is the only one that changes a single sign); the image turns by about 128 deg. Goal "
        "joints: among 20000 goals drawn uniformly inside the ranges (seed 0), the one whose start is "
        "farthest in the joint space (sum of |dq| in fractions of each range: corner to corner), with "
        "the start 2 % and the goal 10 % (outside the avoidance zones) inside every limit and the "
        "target 0.1-1.2 m above the floor; nothing in the rule looks at a controller's behaviour. The "
        "start has q4 and q5 inside their avoidance zones, as in the paper's Fig. 7."
    ),
)

UR5E = Scenario(
    robot="ur5e",
    q_start=(-1.0009, -3.0539, 2.5216, -1.6909, -2.0075, -1.3257),
    # camera above the ur5e scene's target, centred at 0.45 m, tilted 20 deg about its long side
    q_goal=(-1.4984653252, -0.8746139102, 0.5411396626, -0.8899343048, -1.6056976788, -0.0960773751),
    duration=90.0,
    description=(
        "UR5e with the cell-restricted joint ranges of sim/models/ur5e.xml. Goal: target centred "
        "at 0.45 m, tilted 20 deg about its long side. Start: the target seen obliquely in the upper "
        "right of the image, turned by about 85 deg, the shoulder lift 3 % of its range from its "
        "lower limit (inside its avoidance zone); chosen among random starts that see the target "
        "so that the full method has to remove and re-insert a task and classical servoing fails."
    ),
)

#: the reproduction's scenarios, by robot (``vservo reproduce --robot``)
SCENARIOS: dict[str, Scenario] = {"afma6": AFMA6, "ur5e": UR5E}

#: The demo's UR5e goal [rad]: the home pose (the target centred in view).
UR5E_GOAL = (-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
#: The demo's simple start: the goal offset on every joint [rad], so that the four tasks
#: have work to do, with the target still in view.
UR5E_START_OFFSET = (0.3, 0.15, -0.25, 0.2, -0.15, 0.8)

UR5E_OFFSET = Scenario(
    robot="ur5e",
    q_start=tuple(g + o for g, o in zip(UR5E_GOAL, UR5E_START_OFFSET)),
    q_goal=UR5E_GOAL,
    duration=90.0,
    description="UR5e home pose as the goal, the start offset on every joint: the four tasks are pushed, no removal.",
)

#: ``vservo demo --scenario``: "joint-limits" (the default: the reproduction's UR5e start and
#: goal, the shoulder lift in its avoidance zone, so the stack controller removes a task and
#: puts it back on the way) or "offset" (:data:`UR5E_OFFSET`).
DEMO_SCENARIOS: dict[str, Scenario] = {"joint-limits": UR5E, "offset": UR5E_OFFSET}
