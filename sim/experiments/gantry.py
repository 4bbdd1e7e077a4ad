"""The Afma6 gantry's scenario by a stated rule: its closed-form inverse kinematics, the paper's
displacement with one sign fix, and the choice of the desired joints "from one corner of the
joint space to the other" (docs/reproduction.md; README "Reproducing the paper").

The rule, :func:`choose_goal`: the desired camera sees the target centred on its optical axis at
``GOAL_DEPTH`` and tilted ``GOAL_TILT_DEG`` about the target's long side (the desired image of
the paper's Fig. 4b); the start camera is the desired one displaced by the paper's
displacement (:data:`DISPLACEMENT_T`, :data:`DISPLACEMENT_UTHETA_DEG`).  The desired joints are
the ones, among ``samples`` drawn uniformly inside the joint ranges from ``seed``, that put the
start farthest from the goal in the joint space (the sum over joints of |Δq| in fractions of
each range: "corner to corner"), subject only to feasibility: the start at least 2 % and the
goal at least ρ = 10 % (outside the avoidance zones) of each range inside the limits, on the same wrist branch, and the target between
``TARGET_HEIGHT`` above the floor.  Nothing in the rule looks at how a controller behaves.

Model (sim/models/afma6.xml): world_from_camera = T_base · (q1, q2, q3) · Rz(q4) · (L, 0, 0) ·
Rx(q5) · R_c · Rz(q6), with R_c Rz(q6) R_c^T = Ry(q6), so the rotation is a Z-X-Y Euler
product, solved in closed form with its two branches of q5.
"""

from __future__ import annotations

import math

import numpy as np

#: The paper's displacement (section 5), sMd: the goal camera pose in the start camera frame,
#: translation [m] and rotation vector u·θ [deg].  Read literally, the target is 60 deg off the
#: start camera's axis (out of view).  The one-sign fix used here negates t_x: of the four sign
#: patterns that put the four dots in view (docs/reproduction.md) it is the only one that changes
#: a single sign (the others change two or three); the target is then 11.5 deg off axis at
#: the start and the image turns by about 128 deg between start and goal.
DISPLACEMENT_T = (0.491, -0.120, 0.340)
DISPLACEMENT_UTHETA_DEG = (-70.0, -35.0, 110.0)
#: the published translation, before the sign fix
PUBLISHED_T = (-0.491, -0.120, 0.340)

#: the desired view: target centred on the optical axis at this depth [m], tilted [deg] about
#: its long side (about the short side the stacked interaction matrix is singular near 20.8 deg)
GOAL_DEPTH = 0.55
GOAL_TILT_DEG = 20.0
#: the target's centre lies between these heights above the floor [m] (a stand under the gantry)
TARGET_HEIGHT = (0.1, 1.2)

L = -0.06924  # [m] offset of the wrist along the rotated x axis (the published kinematics)


def _rotation(u_theta_rad) -> np.ndarray:
    import pinocchio as pin

    return pin.exp3(np.asarray(u_theta_rad, dtype=float))


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


BASE_R = np.diag([1.0, -1.0, -1.0])  # afma6_base quat (0 1 0 0)
BASE_P = np.array([0.0, 0.0, 1.6])
CAMERA_R = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # afma6_camera quat (.5 -.5 -.5 -.5)


def inverse_kinematics(R: np.ndarray, p: np.ndarray) -> list[np.ndarray]:
    """Every joint vector (q1 q2 q3 [m], q4 q5 q6 [rad]) putting the camera optical frame at
    world pose (R, p); limits not applied (two wrist branches, fewer near cos q5 = 0)."""
    M = BASE_R.T @ np.asarray(R, dtype=float) @ CAMERA_R.T  # = Rz(q4) Rx(q5) Ry(q6)
    sb = float(np.clip(M[2, 1], -1.0, 1.0))
    solutions = []
    for b in (math.asin(sb), math.pi - math.asin(sb)):
        cb = math.cos(b)
        if abs(cb) < 1e-9:
            continue
        a = math.atan2(-M[0, 1] / cb, M[1, 1] / cb)
        c = math.atan2(-M[2, 0] / cb, M[2, 2] / cb)
        b = math.atan2(math.sin(b), math.cos(b))
        xyz = BASE_R.T @ (np.asarray(p, dtype=float) - BASE_P) - np.array([L * math.cos(a), L * math.sin(a), 0.0])
        solutions.append(np.array([*xyz, a, b, c]))
    return solutions


def target_in_camera(depth: float = GOAL_DEPTH) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-target pose (R, t) of the desired view (module doc), the target centred at
    ``depth`` [m]: the target frame's z is the plate normal pointing away from the camera
    (sim/models/README.md)."""
    R = _rotation(np.radians([GOAL_TILT_DEG, 0.0, 0.0]))  # about the target's long side (its x)
    return R, np.array([0.0, 0.0, depth])


def start_from_goal(R_goal: np.ndarray, p_goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The start camera pose, world-from-camera, from the goal one and sMd (module doc)."""
    R_sd = _rotation(np.radians(DISPLACEMENT_UTHETA_DEG))
    t_sd = np.asarray(DISPLACEMENT_T, dtype=float)
    R_s = R_goal @ R_sd.T
    return R_s, p_goal - R_s @ t_sd


def _fk(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = BASE_R @ _rz(q[3]) @ np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(q[4]), -math.sin(q[4])], [0.0, math.sin(q[4]), math.cos(q[4])]]
    ) @ CAMERA_R @ _rz(q[5])
    p = BASE_P + BASE_R @ (q[:3] + np.array([L * math.cos(q[3]), L * math.sin(q[3]), 0.0]))
    return R, p


def choose_goal(
    q_min, q_max, *, seed=0, samples: int = 20000, margin: float = 0.02, goal_band: float = 0.1,
    accept_goal=None, accept_start=None,
):
    """(q_goal, q_start, target world pose (R, p), score) by the rule of the module doc, or
    ValueError if no sample is feasible.  ``q_min``/``q_max``: the joint limits; the start is
    at least ``margin`` and the goal at least ``goal_band`` (the avoidance band ρ: a goal inside
    it would be fought by the avoidance) of each range inside the limits; ``seed`` an int or a
    sequence of ints (numpy's seed); ``accept_goal(q_goal)`` / ``accept_start(q_start)``: further
    conditions of a family of scenarios (:mod:`sim.experiments.scenario_rules`)."""
    q_min, q_max = np.asarray(q_min, dtype=float), np.asarray(q_max, dtype=float)
    width = q_max - q_min
    lo, hi = q_min + margin * width, q_max - margin * width
    rng = np.random.default_rng(seed)
    R_ct, t_ct = target_in_camera()
    best = None
    for q_goal in rng.uniform(q_min + goal_band * width, q_max - goal_band * width, size=(samples, 6)):
        if accept_goal is not None and not accept_goal(q_goal):
            continue
        R_g, p_g = _fk(q_goal)
        target_p = p_g + R_g @ t_ct
        if not TARGET_HEIGHT[0] <= target_p[2] <= TARGET_HEIGHT[1]:
            continue
        R_s, p_s = start_from_goal(R_g, p_g)
        for q_start in inverse_kinematics(R_s, p_s):
            if np.any(q_start < lo) or np.any(q_start > hi):
                continue
            if (q_start[4] > math.pi / 2) != (q_goal[4] > math.pi / 2):  # another wrist branch
                continue
            if accept_start is not None and not accept_start(q_start):
                continue
            score = float(np.sum(np.abs(q_start - q_goal) / width))
            if best is None or score > best[3]:
                best = (q_goal.copy(), q_start, (R_g @ R_ct, target_p), score)
    if best is None:
        raise ValueError(f"no feasible goal among {samples} samples (seed {seed})")
    return best


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import pinocchio as pin

    q = pin.Quaternion(np.asarray(R, dtype=float))
    q.normalize()
    w, x, y, z = q.w, q.x, q.y, q.z
    return np.array([w, x, y, z]) * (1.0 if w >= 0 else -1.0)


def scene_values(seed: int = 0, samples: int = 20000) -> dict:
    """The values the rule puts in sim/models/afma6_scene.xml and the AFMA6 scenario:
    ``q_goal``, ``q_start`` (6,) and the target body's ``pos`` (3,) [m] and ``quat`` (w x y z)."""
    from hal.robot import RobotModel

    robot = RobotModel.load("afma6")
    q_goal, q_start, (R_t, p_t), score = choose_goal(robot.q_min, robot.q_max, seed=seed, samples=samples)
    return {"q_goal": q_goal, "q_start": q_start, "pos": p_t, "quat": _quat_wxyz(R_t), "score": score}


def write_scene(path, values: dict) -> None:
    """Put the rule's target placement and home keyframe into the scene file at ``path``."""
    import re
    from pathlib import Path

    path = Path(path)
    text = path.read_text()
    fmt = lambda a: " ".join(f"{v:.7g}" for v in a)  # noqa: E731
    text, n1 = re.subn(r'(<body name="target" pos=")[^"]*(" quat=")[^"]*(")',
                       lambda m: f'{m.group(1)}{fmt(values["pos"])}{m.group(2)}{fmt(values["quat"])}{m.group(3)}', text)
    text, n2 = re.subn(r'(<key name="home" qpos=")[^"]*(")', lambda m: f'{m.group(1)}{fmt(values["q_goal"])}{m.group(2)}', text)
    if (n1, n2) != (1, 1):
        raise ValueError(f"{path}: expected one target body and one home key, found {n1} and {n2}")
    path.write_text(text)


if __name__ == "__main__":  # python -m sim.experiments.gantry: apply the rule to the shipped scene
    from hal.robot import scene_path

    values = scene_values()
    write_scene(scene_path("afma6"), values)
    print("q_goal  =", tuple(round(float(v), 8) for v in values["q_goal"]))
    print("q_start =", tuple(round(float(v), 8) for v in values["q_start"]))
    print(f"corner-to-corner score {values['score']:.3f}; target at {values['pos'].round(4)}")
