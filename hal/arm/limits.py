"""The one joint-limit model of vservo: positions, velocity, acceleration, jerk, and the
rules every backend applies with them (braking envelope, position guard, ramp-and-guard).

Used by the arm interface (:mod:`hal.arm.interface`: command validation and the position
guard), by the arm backends (the ramp-and-guard step of :meth:`JointLimits.next_setpoint`,
in :mod:`sim.mujoco_arm` and :mod:`hal.can.driver`), by the controller (the avoidance band
of eq. 37 and the Ruckig stage of :mod:`controller.smoothing`) and by the experiments.
:meth:`JointLimits.from_robot` reads them from a :class:`hal.robot.RobotModel`.

Pure numpy: importing it loads neither the simulator nor the transport.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import sqrt

import numpy as np

from hal.arm.errors import InvalidLimits

#: default distance [rad or m] inside a position limit where the guard stops the motion
DEFAULT_POSITION_MARGIN = 2e-3


def _vector(name: str, value, n: int) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise InvalidLimits(name, np.shape(value), f"must have one value per joint ({n})")
    if not np.all(np.isfinite(a)):
        raise InvalidLimits(name, a.tolist(), "limits must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, all (n,): positions ``q_min``/``q_max`` [rad or m], velocity
    ``v_max`` [rad/s or m/s] (> 0), acceleration ``a_max`` [rad/s² or m/s²] (> 0), jerk
    ``j_max`` [rad/s³ or m/s³] (> 0; ``None`` for an arm that does not state it: the
    Ruckig stage then refuses it), and ``position_margin`` [rad or m]: the guard stops
    the motion this far inside the position limits (a scalar broadcasts).

    Raises :class:`~hal.arm.errors.InvalidLimits` (a ``ValueError``) naming the field.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray | None = None
    position_margin: np.ndarray | float = DEFAULT_POSITION_MARGIN

    def __post_init__(self) -> None:
        n = int(np.size(self.q_min))
        if n == 0:
            raise InvalidLimits("q_min", [], "at least one joint")
        for name in ("q_min", "q_max", "v_max", "a_max"):
            object.__setattr__(self, name, _vector(name, getattr(self, name), n))
        if self.j_max is not None:
            object.__setattr__(self, "j_max", _vector("j_max", self.j_max, n))
        margin = np.broadcast_to(np.asarray(self.position_margin, dtype=float), (n,))
        object.__setattr__(self, "position_margin", _vector("position_margin", margin, n))
        if np.any(self.position_margin < 0):
            raise InvalidLimits("position_margin", self.position_margin.tolist(), "must be >= 0")
        bad = np.flatnonzero(~(self.q_max - self.q_min > 2 * self.position_margin))
        if bad.size:
            raise InvalidLimits(
                "q_max", self.q_max.tolist(), f"must exceed q_min by more than twice the margin at joints {bad.tolist()}"
            )
        for name in ("v_max", "a_max", "j_max"):
            a = getattr(self, name)
            if a is None:
                continue
            bad = np.flatnonzero(~(a > 0.0))
            if bad.size:
                raise InvalidLimits(name, a.tolist(), f"must be positive at joints {bad.tolist()}")
        # next_setpoint's per-joint constants as Python floats: at n = 6 a scalar loop is
        # ~5x faster than numpy's per-call overhead (same IEEE operations, same results)
        object.__setattr__(self, "_step_constants", tuple(zip(
            (self.q_max - self.position_margin).tolist(), (self.q_min + self.position_margin).tolist(), self.a_max.tolist()
        )))  # fmt: skip

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.q_min.size)

    @property
    def range(self) -> np.ndarray:
        """q_max - q_min (n,) [rad or m]."""
        return self.q_max - self.q_min

    @classmethod
    def from_robot(cls, robot, position_margin: float | np.ndarray = DEFAULT_POSITION_MARGIN) -> JointLimits:
        """The limits of ``robot`` (anything with q_min, q_max, v_max, a_max, j_max, e.g. a
        :class:`hal.robot.RobotModel`)."""
        return cls(robot.q_min, robot.q_max, robot.v_max, robot.a_max, robot.j_max, position_margin)

    def jerk(self) -> np.ndarray:
        """``j_max``, or :class:`InvalidLimits` when the arm does not state it."""
        if self.j_max is None:
            raise InvalidLimits("j_max", None, "a jerk limit is needed here (the Ruckig stage)")
        return self.j_max

    # ------------------------------------------------------------------ rules
    def braking_envelope(self, distance: np.ndarray, lookahead: float) -> np.ndarray:
        """Largest speed [rad/s or m/s] towards a limit ``distance`` away [rad or m] such that
        holding it for ``lookahead`` [s] then braking at a_max stops before the limit:
        solves ``v T + v^2 / (2 a) = d`` for v (0 when d <= 0)."""
        d = np.maximum(np.asarray(distance, dtype=float), 0.0)
        a = self.a_max
        t = max(float(lookahead), 0.0)
        # exactly 0 at d <= 0: with a subnormal t * t, sqrt(t^2) - t can round to a tiny v > 0
        return np.where(d > 0.0, np.maximum(a * (np.sqrt(t * t + 2.0 * d / a) - t), 0.0), 0.0)

    def guard(self, q: np.ndarray, qdot: np.ndarray, lookahead: float) -> np.ndarray:
        """``qdot`` with, per joint, the speed towards a position limit clipped to the braking
        envelope (limit minus ``position_margin``). Motion away from a limit is never changed."""
        q = np.asarray(q, dtype=float)
        out = np.array(qdot, dtype=float)
        up = self.braking_envelope(self.q_max - self.position_margin - q, lookahead)
        down = self.braking_envelope(q - (self.q_min + self.position_margin), lookahead)
        np.minimum(out, up, out=out, where=out > 0)
        np.maximum(out, -down, out=out, where=out < 0)
        return out

    def next_setpoint(self, setpoint: np.ndarray, target: np.ndarray, q: np.ndarray, period: float) -> np.ndarray:
        """The ramp-and-guard step every backend runs once per servo period [s]: move the
        velocity set-point towards ``target`` by at most a_max·period, then clip it with
        :meth:`guard` (look-ahead one period) at the measured positions ``q``."""
        # the operations of ``guard(q, setpoint + clip(target - setpoint, ±a_max·period), period)``
        # in the same order, joint by joint (see _step_constants)
        t = max(float(period), 0.0)
        tt = t * t
        out = []
        for (hi, lo, a), s0, g, qi in zip(
            self._step_constants,
            np.asarray(setpoint, dtype=float).tolist(),
            np.asarray(target, dtype=float).tolist(),
            np.asarray(q, dtype=float).tolist(),
        ):
            dv = a * period
            s = s0 + min(max(g - s0, -dv), dv)
            if s > 0.0:
                d = hi - qi
                env = a * (sqrt(tt + 2.0 * (d if d > 0.0 else 0.0) / a) - t)
                if env < s:
                    s = env if env > 0.0 else 0.0
            elif s < 0.0:
                d = qi - lo
                env = a * (sqrt(tt + 2.0 * (d if d > 0.0 else 0.0) / a) - t)
                if -env > s:
                    s = -env if env > 0.0 else 0.0
            out.append(s)
        return np.array(out)

    def contains(self, q: np.ndarray, tolerance: float = 0.0) -> np.ndarray:
        """Per joint: is q within [q_min - tolerance, q_max + tolerance]?"""
        q = np.asarray(q, dtype=float)
        return (q >= self.q_min - tolerance) & (q <= self.q_max + tolerance)
