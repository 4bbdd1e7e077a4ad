"""Safe point-to-point joint moves, for the calibration's stations: transport-free.

:class:`JointMove` computes, from the measured joint state, the velocity command that takes the arm
to ``q_goal`` along the straight line in joint space (which stays inside the joint ranges when both
ends do: the ranges are a box), at no more than ``speed_fraction`` of every joint's v_max, slowing
down so as to stop at the goal within ``decel_fraction`` of a_max, and says when the arm is there
and at rest. A goal outside the ranges (minus ``margin``) is refused before anything moves
(:class:`MoveRefused`).

:func:`move_arm` drives an :class:`hal.arm.interface.ArmInterface` with it (every command through
``arm.write``: validated, guarded against the limits); the calibration's Zenoh client drives a
running ``vservo hal`` with the same object (:mod:`hal.tools.calibrate_hand_eye`). Any fault, a
rejected command, a stop request or a time-out brakes the arm and raises :class:`MoveAborted`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.arm.errors import ArmError, ArmFault, CommandRejected
from hal.arm.limits import JointLimits


class MoveRefused(ArmError):
    """A move that is not started: ``reason`` (a goal outside the joint ranges...)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class MoveAborted(ArmError):
    """A move stopped on the way (the arm braked): ``reason``, the joint positions ``q`` [rad or m]."""

    def __init__(self, reason: str, q=None) -> None:
        self.reason = reason
        self.q = None if q is None else np.asarray(q, dtype=float)
        super().__init__(reason)


@dataclass(frozen=True)
class MoveSettings:
    """speed_fraction: of each joint's v_max; decel_fraction: of a_max, for the stop at the goal;
    gain [1/s]: the last part of the approach is proportional (speed = gain x distance, where
    that is below the braking speed), so the arm settles instead of chattering about the goal;
    tolerance [rad or m]: the goal is reached within it; settle_speed [rad/s or m/s]: and the
    arm at rest below it; margin [rad or m]: a goal must be this far inside the ranges;
    timeout [s]: per move."""

    speed_fraction: float = 0.2
    decel_fraction: float = 0.25
    gain: float = 3.0
    tolerance: float = 5e-4
    settle_speed: float = 2e-3
    margin: float = 0.02
    timeout: float = 60.0

    def __post_init__(self) -> None:
        for name in ("speed_fraction", "decel_fraction"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise MoveRefused(f"{name} must be in (0, 1], got {value}")


class JointMove:
    """The command law of one move from the current joint state to ``q_goal`` (see the module docstring)."""

    def __init__(self, limits: JointLimits, q_goal, settings: MoveSettings = MoveSettings()) -> None:
        q_goal = np.asarray(q_goal, dtype=float)
        if q_goal.shape != (limits.n,) or not np.all(np.isfinite(q_goal)):
            raise MoveRefused(f"a goal needs {limits.n} finite joint positions, got {q_goal.tolist()}")
        lo, hi = limits.q_min + settings.margin, limits.q_max - settings.margin
        outside = np.flatnonzero((q_goal < lo) | (q_goal > hi))
        if outside.size:
            i = int(outside[0])
            raise MoveRefused(f"joint {i} goal {q_goal[i]:.4f} is not inside its range [{lo[i]:.4f}, {hi[i]:.4f}] (limits minus {settings.margin:g})")
        self.limits = limits
        self.q_goal = q_goal
        self.settings = settings
        self._v_cap = settings.speed_fraction * limits.v_max
        self._a = settings.decel_fraction * limits.a_max

    def reached(self, q, qdot) -> bool:
        s = self.settings
        return bool(np.max(np.abs(self.q_goal - np.asarray(q))) < s.tolerance and np.max(np.abs(qdot)) < s.settle_speed)

    def command(self, q) -> np.ndarray:
        """The velocity [rad/s or m/s] to command at joint positions ``q``: along the line to the
        goal, its speed the largest that stays under the per-joint cap and lets every joint stop at
        the goal at the reduced deceleration (v^2 = 2 a d), all joints scaled together."""
        e = self.q_goal - np.asarray(q, dtype=float)
        d = np.abs(e)
        if not np.any(d > 0):
            return np.zeros_like(e)
        direction = e / np.max(d / self._v_cap)  # the fastest straight-line velocity under the caps
        # slow down near the goal: joint i may go at sqrt(2 a_i d_i) at distance d_i, and at
        # gain d_i in the end (the square root's slope is infinite at the goal)
        brake = np.minimum(np.sqrt(2.0 * self._a * d), self.settings.gain * d)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(np.abs(direction) > 0, brake / np.abs(direction), np.inf)
        return direction * float(min(1.0, np.min(scale)))


def move_arm(arm, q_goal, *, wait: Callable[[float], None], clock: Callable[[], float],
             settings: MoveSettings = MoveSettings(), period: float = 0.01,
             should_stop: Callable[[], bool] | None = None) -> np.ndarray:  # fmt: skip
    """Move ``arm`` (ACTIVE) to ``q_goal`` with :class:`JointMove`, a command every ``period`` [s]
    (``wait(period)`` between: a sleep, or a simulated arm's advance); returns the joint positions
    at rest. Raises :class:`MoveRefused` before moving, :class:`MoveAborted` after braking the arm."""
    move = JointMove(arm.limits, q_goal, settings)
    start = clock()
    while True:
        state = arm.read()
        if arm.state.value == "faulted":
            raise MoveAborted(f"the arm faulted: {arm.fault}", state.positions)
        if move.reached(state.positions, state.velocities):
            return state.positions
        if should_stop is not None and should_stop():
            arm.stop()
            raise MoveAborted("stop requested", state.positions)
        if clock() - start > settings.timeout:
            arm.stop()
            raise MoveAborted(f"the goal was not reached within {settings.timeout:g} s", state.positions)
        try:
            arm.write(move.command(state.positions))
        except (CommandRejected, ArmFault) as exc:
            arm.stop()
            raise MoveAborted(f"the arm refused the command: {exc}", state.positions) from None
        except ArmError as exc:  # not ACTIVE (stopped or faulted meanwhile)
            arm.stop()
            raise MoveAborted(str(exc), state.positions) from None
        wait(period)
