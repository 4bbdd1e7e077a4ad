"""A synthetic 6-joint plant for the controller tests (no vision, no robot model).

Joints q (6,) are read directly as "features" through a smooth nonlinear map::

    s = (q0, q1, q5, r, θ, q4),   r = hypot(q2, q3),   θ = atan2(q3, q2)

with L = ∂s/∂q and a camera Jacobian equal to the identity, so FeatureTask rows act
as in the paper's push order: centre (q0, q1), alpha (q5), area (r), third_order
(θ, q4).  Turning θ at a fixed radius moves (q2, q3) along an arc that can cross the
avoidance band of joint 2 while both ends are inside it: the situation where the
full stack drives into a joint limit and the stack controller must remove a task.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.inputs import ControlInputs
from hal.arm.limits import JointLimits

LIMITS = JointLimits(
    q_min=np.array([-1.0, -1.0, -1.0, -2.0, -1.0, -1.0]),
    q_max=np.array([1.0, 1.0, 1.0, 2.0, 1.0, 1.0]),
    v_max=np.full(6, 1.0),
    a_max=np.full(6, 4.0),
    j_max=np.full(6, 40.0),
)


@dataclass(frozen=True)
class Features:
    s: np.ndarray
    L: np.ndarray
    valid: bool = True
    lost_reason: str | None = None


def features(q: np.ndarray) -> Features:
    r = math.hypot(q[2], q[3])
    s = np.array([q[0], q[1], q[5], r, math.atan2(q[3], q[2]), q[4]])
    lmat = np.zeros((6, 6))
    lmat[0, 0] = lmat[1, 1] = lmat[2, 5] = lmat[5, 4] = 1.0
    lmat[3, 2], lmat[3, 3] = q[2] / r, q[3] / r
    lmat[4, 2], lmat[4, 3] = -q[3] / (r * r), q[2] / (r * r)
    return Features(s, lmat)


def polar(r: float, theta_deg: float) -> tuple[float, float]:
    th = math.radians(theta_deg)
    return r * math.cos(th), r * math.sin(th)


Q_START = np.array([0.3, -0.2, *polar(0.8, -75.0), 0.1, 0.2])
S_STAR = np.array([0.0, 0.0, 0.0, 0.85, math.radians(70.0), 0.0])


def inputs(t: float, q: np.ndarray, qdot: np.ndarray, valid: bool = True) -> ControlInputs:
    f = features(q)
    if not valid:
        f = Features(f.s, f.L, False, "target occluded")
    return ControlInputs(stamp=t, q=q.copy(), qdot_measured=qdot.copy(), features=f, camera_jacobian=np.eye(6))


def run(controller, q0: np.ndarray = Q_START, duration: float = 30.0, lost=None):
    """Closed loop with perfect velocity tracking; returns (times, qs, outputs)."""
    dt = controller.config.control_period
    q = q0.astype(float).copy()
    qdot = np.zeros(6)
    times, qs, outs = [], [], []
    for k in range(int(round(duration / dt))):
        t = k * dt
        valid = not (lost and lost[0] <= t < lost[1])
        out = controller.step(inputs(t, q, qdot, valid))
        qdot = out.qdot
        times.append(t)
        qs.append(q.copy())
        outs.append(out)
        q = q + dt * qdot
    return np.array(times), np.array(qs), outs
