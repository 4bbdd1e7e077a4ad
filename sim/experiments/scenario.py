"""The scenarios of the experiments (``vservo reproduce``, ``vservo demo``): a robot, a start
and a goal, and why they were chosen.  One type, :class:`Scenario`, for both."""

from __future__ import annotations

from dataclasses import dataclass

from hal.robot import MODELS_DIR
from sim.experiments.gantry import DISPLACEMENT_T as AFMA6_DISPLACEMENT_T
from sim.experiments.gantry import DISPLACEMENT_UTHETA_DEG as AFMA6_DISPLACEMENT_UTHETA_DEG

__all__ = [
    "AFMA6", "AFMA6_DISPLACEMENT_T", "AFMA6_DISPLACEMENT_UTHETA_DEG", "DEMO_SCENARIOS", "SCENARIOS", "UR5E",
    "UR5E_DEMO", "UR5E_DEMO_GOAL", "UR5E_GOAL", "UR5E_OFFSET", "UR5E_START_OFFSET", "Scenario", "UR5E_REPRODUCE_SCENE",
]


@dataclass(frozen=True)
class Scenario:
    """A start and a goal for one robot.

    ``robot``: model name in sim/models; ``q_start``, ``q_goal`` (6,) [rad or m]; ``duration``
    [s] of simulated time before a run is a timeout; ``description``: what was chosen and why;
    ``scene``: another scene file with this robot (default ``sim/models/<robot>_scene.xml``);
    ``target``: (pos (3,) [m], quat (w, x, y, z)) of the target in the world, in place of the
    scene's (a scenario whose goal was drawn with the target placed to match it).
    """

    robot: str
    q_start: tuple[float, ...]
    q_goal: tuple[float, ...]
    duration: float
    description: str
    scene: str | None = None
    target: tuple[tuple[float, ...], tuple[float, ...]] | None = None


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

#: the UR5e reproduction's scene: the cell of sim/models/ur5e_scene.xml with the target where
#: the UR5e rule put it (sim.experiments.scenario_rules.write_ur5e_scene)
UR5E_REPRODUCE_SCENE = "ur5e_reproduce_scene.xml"

UR5E = Scenario(
    robot="ur5e",
    # by the UR5e rule of sim/experiments/scenario_rules.py (python -m sim.experiments.scenario_rules
    # prints them and writes the scene; tests/test_reproduce.py checks that the rule gives them)
    q_start=(-0.10836603, -1.02734467, 1.38094958, -0.44217992, -2.93946902, 2.59489532),
    q_goal=(-2.42208501, -2.31654279, 1.74295392, -0.85950873, -0.43166013, 0.29120392),
    duration=90.0,
    description=(
        "UR5e with the cell-restricted joint ranges of sim/models/ur5e.xml, by the gantry's rule "
        "(sim/experiments/scenario_rules.py): among 2000 goals drawn uniformly 10 % inside every range "
        "(seed 0), the target placed in front of the goal camera (centred at 0.45 m, tilted 20 deg about "
        "its long side, 0.2-1.0 m above the floor, 0.3 m or more from the base's axis), the start the goal "
        "camera displaced by the paper's sMd (t_x negated, as on the gantry) on the goal's inverse-kinematics "
        "branch, 2 % inside every range; corner to corner, the first from which the servo with the joint "
        "limits ignored reaches the true pose. Nothing in the rule looks at a compared controller."
    ),
    scene=str(MODELS_DIR / UR5E_REPRODUCE_SCENE),
)

#: The demo's joint-limits scenario (``vservo demo``, the default), in the UR5e's own cell: the
#: goal the target centred at 0.45 m and tilted 20 deg, the start seeing the target obliquely,
#: turned by about 85 deg, the shoulder lift 3 % of its range from its lower limit; picked for the
#: demo among random starts that see the target (a demonstration of the programs, not evidence
#: about the method: that is the sweeps').  Not the reproduction's UR5e scenario: from that one
#: the distributed demo (30 Hz frames over Zenoh) loses the target when third_order is pushed
#: (at about 42 s, on the sim and CAN paths), where the in-process reproduction converges
#: (docs/reproduction.md).
UR5E_DEMO_GOAL = (-1.4984653252, -0.8746139102, 0.5411396626, -0.8899343048, -1.6056976788, -0.0960773751)
UR5E_DEMO = Scenario(
    robot="ur5e",
    q_start=(-1.0009, -3.0539, 2.5216, -1.6909, -2.0075, -1.3257),
    q_goal=UR5E_DEMO_GOAL,
    duration=90.0,
    description="UR5e demo start: the target seen obliquely and turned by about 85 deg, the shoulder lift in its avoidance zone.",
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

#: ``vservo demo --scenario``: "joint-limits" (the default, :data:`UR5E_DEMO`: the shoulder lift
#: in its avoidance zone, which the projected gradient keeps off its
#: limit; a task leaves only if the law, the avoidance included, still reaches a limit, and then goes
#: back) or "offset" (:data:`UR5E_OFFSET`).
DEMO_SCENARIOS: dict[str, Scenario] = {"joint-limits": UR5E_DEMO, "offset": UR5E_OFFSET}
