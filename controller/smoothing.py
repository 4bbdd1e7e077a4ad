"""Jerk-limited joint velocities at the control rate (Ruckig, velocity interface).

:class:`VelocitySmoother` turns the control law's joint velocity into the velocity to
send, cycle after cycle: Ruckig's velocity control interface plans, per joint, a
jerk-limited transition to the target velocity within the velocity, acceleration
and jerk limits, and the smoother advances it by one control period
(``OutputParameter.pass_to_input``, as in ruckig's ``examples/05_velocity.py``).

Before that, a target velocity that would carry a joint across its position limit
within its braking distance is cut (:meth:`VelocitySmoother.braking_speed_limits`):
moving towards a limit at distance d, with acceleration a and jerk j limits, the
joint may go at most as fast as the speed from which it can still stop in d::

    d(v) = v²/(2a) + v a/(2j)      (v >= a²/j: trapezoidal deceleration)
    d(v) = v sqrt(v/j)             (v <  a²/j: triangular deceleration)

with d reduced by the distance covered during one period and by a safety margin;
and a joint whose current velocity and acceleration already need the whole remaining
distance to stop is given a zero target (full braking) in that direction.  With the
command held constant over each period (zero-order hold) a joint may still overshoot
by a fraction of one period's motion: ``margin`` should cover that.

Example::

    limits = JointLimits.from_robot(robot)        # q_min, q_max, v_max, a_max, j_max
    smoother = VelocitySmoother(limits, period=0.01)
    qdot_sent = smoother.step(qdot_law, q)         # (n,), every cycle
"""

from __future__ import annotations

import math

import numpy as np
import ruckig

from controller.exceptions import ConfigError
from hal.arm.limits import JointLimits


_SYNC = {
    "time": ruckig.Synchronization.Time,
    "phase": ruckig.Synchronization.Phase,
    "none": ruckig.Synchronization.No,
}


def braking_distance(speed: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> np.ndarray:
    """Distance [rad or m] to stop from ``speed`` >= 0 at zero acceleration (module doc)."""
    v = np.asarray(speed, dtype=float)
    knee = a_max * a_max / j_max
    trapezoid = v * v / (2.0 * a_max) + v * a_max / (2.0 * j_max)
    triangle = v * np.sqrt(np.maximum(v, 0.0) / j_max)
    return np.where(v >= knee, trapezoid, triangle)


def stoppable_speed(distance: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> np.ndarray:
    """Largest speed >= 0 from which a joint stops within ``distance`` (inverse of braking_distance)."""
    d = np.maximum(np.asarray(distance, dtype=float), 0.0)
    knee_distance = a_max**3 / (j_max * j_max)
    b = a_max * a_max / j_max
    trapezoid = 0.5 * (-b + np.sqrt(b * b + 8.0 * a_max * d))
    triangle = np.cbrt(d * d * j_max)
    return np.where(d >= knee_distance, trapezoid, triangle)


def stopping_distance(speed: np.ndarray, acceleration: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> np.ndarray:
    """Distance to stop from ``speed`` >= 0 with ``acceleration`` (signed, > 0 speeding up):
    an acceleration first takes a/j to cancel (gaining a²/2j of speed), then
    :func:`braking_distance`.  A deceleration already under way is ignored (conservative)."""
    a = np.maximum(acceleration, 0.0)
    t1 = a / j_max
    d1 = speed * t1 + 0.5 * a * t1 * t1 - j_max * t1**3 / 6.0
    return d1 + braking_distance(speed + a * a / (2.0 * j_max), a_max, j_max)


def _stoppable_speed_1(d: float, a: float, j: float) -> float:
    """Scalar :func:`stoppable_speed`."""
    if d <= 0.0:
        return 0.0
    if d >= a * a * a / (j * j):
        b = a * a / j
        return 0.5 * (-b + math.sqrt(b * b + 8.0 * a * d))
    return (d * d * j) ** (1.0 / 3.0)


def _stopping_distance_1(v: float, acc: float, a: float, j: float) -> float:
    """Scalar :func:`stopping_distance` (v >= 0)."""
    if acc > 0.0:
        t1 = acc / j
        d1 = v * t1 + 0.5 * acc * t1 * t1 - j * t1 * t1 * t1 / 6.0
        v = v + acc * acc / (2.0 * j)
    else:
        d1 = 0.0
    if v >= a * a / j:
        return d1 + v * v / (2.0 * a) + v * a / (2.0 * j)
    return d1 + v * math.sqrt(v / j)


class VelocitySmoother:
    """Jerk-limited velocity command at a fixed period (module doc).

    ``limits``: :class:`hal.arm.limits.JointLimits` (with ``j_max``); ``period`` [s] the control period; ``margin``
    [rad or m] kept between a joint and its limit when cutting; ``synchronization``
    "time" (Ruckig's default: all joints reach their target velocity together),
    "phase" or "none".

    After each :meth:`step`, ``velocity`` and ``acceleration`` (n,) are the state sent,
    ``cut_joints`` lists the joints whose target was cut by the braking rule (``cut``:
    the same as an (n,) bool mask), ``result``
    is the last ``ruckig.Result``, ``fallbacks`` counts the cycles where Ruckig
    failed and a plain acceleration clamp was used instead, and ``rejected`` the cycles
    whose target had non-finite entries (those joints get a zero target).
    """

    def __init__(self, limits: JointLimits, period: float, *, margin: float = 0.0, synchronization: str = "time") -> None:
        if not (period > 0.0 and math.isfinite(period)):
            raise ConfigError("period", period, "the control period must be positive [s]")
        if synchronization not in _SYNC:
            raise ConfigError("synchronization", synchronization, f"one of {sorted(_SYNC)}")
        if margin < 0.0:
            raise ConfigError("margin", margin, "must be >= 0")
        j_max = limits.jerk()  # InvalidLimits when the arm states no jerk limit
        self.limits = limits
        self.period = float(period)
        self.margin = float(margin)
        n = limits.n
        self._ruckig = ruckig.Ruckig(n, self.period)
        self._input = ruckig.InputParameter(n)
        self._output = ruckig.OutputParameter(n)
        inp = self._input
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.synchronization = _SYNC[synchronization]
        inp.max_velocity = limits.v_max.tolist()
        inp.max_acceleration = limits.a_max.tolist()
        inp.max_jerk = j_max.tolist()
        inp.target_acceleration = [0.0] * n
        self.cut_joints: tuple[int, ...] = ()
        # Joints farther than this from both limits can never need a cut this cycle.
        worst = limits.v_max + limits.a_max * self.period
        reach = stopping_distance(worst, limits.a_max, limits.a_max, j_max) + limits.v_max * self.period + self.margin
        self._centre = 0.5 * (limits.q_min + limits.q_max)
        self._free_half_width = 0.5 * (limits.q_max - limits.q_min) - reach
        self._q_min, self._q_max = limits.q_min.tolist(), limits.q_max.tolist()
        self._a_max, self._j_max = limits.a_max.tolist(), j_max.tolist()
        self._v_max = limits.v_max.tolist()
        self._centre_list, self._free_list = self._centre.tolist(), self._free_half_width.tolist()
        self.result = ruckig.Result.Finished
        self.fallbacks = 0
        self.rejected = 0
        self.reset()

    @property
    def n(self) -> int:
        return self.limits.n

    def reset(self, velocity: np.ndarray | None = None, acceleration: np.ndarray | None = None) -> None:
        """Restart from this state (default at rest); velocity is clipped to ±v_max."""
        n = self.n
        v = np.zeros(n) if velocity is None else np.clip(np.asarray(velocity, dtype=float).reshape(n), -self.limits.v_max, self.limits.v_max)
        a = np.zeros(n) if acceleration is None else np.clip(np.asarray(acceleration, dtype=float).reshape(n), -self.limits.a_max, self.limits.a_max)
        self.velocity = v
        self.acceleration = a
        self._input.current_position = [0.0] * n
        self._input.current_velocity = v.tolist()
        self._input.current_acceleration = a.tolist()
        self._ruckig.reset()

    def _near_joints(self, qs: list[float]) -> list[int]:
        """Joints close enough to a limit that a cut may be needed this cycle."""
        c, w = self._centre_list, self._free_list
        return [i for i in range(self.n) if abs(qs[i] - c[i]) >= w[i]]

    def _caps(self, qs: list[float], joints: list[int]) -> list[tuple[int, float, float]]:
        """(joint, v_low <= 0, v_high >= 0) for ``joints`` (see braking_speed_limits)."""
        dt = self.period
        vs, accs = self.velocity.tolist(), self.acceleration.tolist()
        out = []
        for i in joints:
            a_max, j_max = self._a_max[i], self._j_max[i]
            v, acc = vs[i], accs[i]
            step = abs(v) * dt
            caps = []
            for sign, room in ((1.0, self._q_max[i] - qs[i]), (-1.0, qs[i] - self._q_min[i])):
                room -= self.margin
                toward, acc_toward = max(sign * v, 0.0), max(sign * acc, 0.0)
                a_next = min(acc_toward + j_max * dt, a_max)
                need = _stopping_distance_1(toward + a_next * dt, a_next, a_max, j_max) + step
                caps.append(0.0 if room <= need else _stoppable_speed_1(room - step, a_max, j_max))
            out.append((i, -caps[1], caps[0]))
        return out

    def braking_speed_limits(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(v_low <= 0, v_high >= 0) (n,): the velocity range that lets each joint stop
        before its limits from position ``q`` (module doc).

        Two rules, per direction: the speed is capped at the stoppable speed of the
        remaining distance (less one period of motion and the margin), and a joint
        whose current state (velocity and acceleration, assuming the worst for the cycle
        about to run: the acceleration first grows by j·dt) already needs all the
        remaining distance to stop gets a zero target in that direction (full braking).
        Joints far from both limits get ±inf."""
        qs = np.asarray(q, dtype=float).tolist()
        low = [-math.inf] * self.n
        high = [math.inf] * self.n
        for i, lo, hi in self._caps(qs, self._near_joints(qs)):
            low[i], high[i] = lo, hi
        return np.array(low), np.array(high)

    @property
    def cut(self) -> np.ndarray:
        """(n,) bool: joints whose target was cut by the braking rule at the last step."""
        mask = np.zeros(self.n, dtype=bool)
        mask[list(self.cut_joints)] = True
        return mask

    def step(self, target_velocity: np.ndarray, q: np.ndarray | None = None) -> np.ndarray:
        """Advance one period towards ``target_velocity`` (n,); returns the velocity to send.

        ``q`` (n,) [rad or m]: when given, the target is first cut so that no joint
        crosses its limit within its braking distance (``cut_joints`` lists them).
        """
        vmax = self._v_max
        raw = np.asarray(target_velocity, dtype=float).reshape(self.n).tolist()
        if not math.isfinite(sum(raw)):  # never pass NaN/inf on: brake those joints
            self.rejected += 1
            raw = [x if math.isfinite(x) else 0.0 for x in raw]
        target = [min(max(x, -m), m) for x, m in zip(raw, vmax)]
        cut_joints = ()
        if q is not None:
            qs = np.asarray(q, dtype=float).tolist()
            near = self._near_joints(qs)
            if near:
                cut_list = []
                for i, lo, hi in self._caps(qs, near):
                    x = target[i]
                    if x < lo or x > hi:
                        target[i] = min(max(x, lo), hi)
                        cut_list.append(i)
                cut_joints = tuple(cut_list)
        self.cut_joints = cut_joints
        inp = self._input
        inp.target_velocity = target
        result = self._ruckig.update(inp, self._output)
        self.result = result
        if result == ruckig.Result.Working or result == ruckig.Result.Finished:
            out = self._output
            self.velocity = np.array(out.new_velocity)
            self.acceleration = np.array(out.new_acceleration)
            out.pass_to_input(inp)
        else:
            # Ruckig refused the input: clamp the acceleration instead (never move wildly).
            self.fallbacks += 1
            lim = self.limits
            dv = np.clip(np.array(target) - self.velocity, -lim.a_max * self.period, lim.a_max * self.period)
            self.acceleration = dv / self.period
            self.velocity = self.velocity + dv
            inp.current_velocity = self.velocity.tolist()
            inp.current_acceleration = self.acceleration.tolist()
        return self.velocity
