"""Joint models behind emulated CAN drives: what moves when a drive applies a velocity.

A joint model takes velocity set-points [rad/s or m/s] and advances in time; the emulated
drives own the protocol, the state machine and the supervision.  Two models:

- :class:`MujocoJoints`: the joints of a :class:`sim.mujoco_arm.MujocoArm` (stepped clock),
  so the emulated arm's motion is real physics (velocity actuators, inertia, a_max ramp,
  position guard, simulator-health faults);
- :class:`KinematicJoints`: ideal drives (velocity follows the set-point within an
  acceleration bound), no MuJoCo needed.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class JointModel(Protocol):
    n: int

    def positions(self) -> np.ndarray: ...  # (n,) [rad or m]

    def velocities(self) -> np.ndarray: ...  # (n,) [rad/s or m/s]

    def command(self, velocities: np.ndarray) -> None: ...  # set-points (n,)

    def advance(self, dt: float) -> None: ...  # [s]

    def fault(self) -> str | None: ...  # why the physics cannot go on (None: healthy)


class KinematicJoints:
    """Ideal joints: velocity tracks the set-point with |acceleration| <= ``a_max``."""

    def __init__(self, q0, a_max=50.0, q_min=None, q_max=None) -> None:
        self.q = np.array(q0, dtype=float)
        self.n = self.q.size
        self.v = np.zeros(self.n)
        self.a_max = np.broadcast_to(np.asarray(a_max, dtype=float), (self.n,)).copy()
        self.q_min = None if q_min is None else np.asarray(q_min, dtype=float)
        self.q_max = None if q_max is None else np.asarray(q_max, dtype=float)
        self._setpoint = np.zeros(self.n)

    def positions(self) -> np.ndarray:
        return self.q.copy()

    def velocities(self) -> np.ndarray:
        return self.v.copy()

    def command(self, velocities) -> None:
        self._setpoint = np.array(velocities, dtype=float)

    def advance(self, dt: float) -> None:
        dv = np.clip(self._setpoint - self.v, -self.a_max * dt, self.a_max * dt)
        v_new = self.v + dv
        self.q += 0.5 * (self.v + v_new) * dt
        self.v = v_new
        if self.q_min is not None:  # mechanical stops
            hit = (self.q < self.q_min) | (self.q > self.q_max)
            self.q = np.clip(self.q, self.q_min, self.q_max)
            self.v[hit] = 0.0

    def fault(self) -> str | None:
        return None


class MujocoJoints:
    """The joints of a stepped :class:`sim.mujoco_arm.MujocoArm` (activated here).

    ``command`` writes the set-point through the arm interface (validated, guarded,
    ramped at a_max by the MuJoCo arm's own simulated drive); ``advance`` steps physics.
    Set-points over the arm's v_max are clipped to it (a drive clamps at 0x6080 too).
    The arm's ``command_timeout`` should be short (:meth:`for_robot`: 20 ms): it is the
    look-ahead of its position guard, and the emulator writes at every physics step.
    """

    def __init__(self, arm) -> None:
        from hal.arm.interface import LifecycleState

        if getattr(arm, "clock", None) != "stepped":
            raise ValueError("MujocoJoints needs a MujocoArm with clock='stepped'")
        self.arm = arm
        self.n = arm.n
        if arm.state is LifecycleState.UNCONFIGURED:
            arm.configure()
        if arm.state is LifecycleState.CONFIGURED:
            arm.activate()
        self._v_max = np.asarray(arm.limits.v_max, dtype=float)
        self._pending = np.zeros(self.n)
        self._leftover = 0.0

    @classmethod
    def for_robot(cls, robot: str = "ur5e", q_initial=None, command_timeout: float = 0.02, rendering: bool = False,
                  scene=None) -> MujocoJoints:
        """``rendering``: load the world for offscreen rendering (a rendered camera); ``scene``
        another scene file of the robot (default sim/models/<robot>_scene.xml)."""
        from sim.mujoco_arm import MujocoArm

        return cls(MujocoArm(robot, clock="stepped", q_initial=q_initial, command_timeout=command_timeout,
                             rendering=rendering, scene=scene))

    def positions(self) -> np.ndarray:
        return self.arm.world.joint_positions()

    def velocities(self) -> np.ndarray:
        return self.arm.world.joint_velocities()

    def command(self, velocities) -> None:
        self._pending = np.clip(np.asarray(velocities, dtype=float), -self._v_max, self._v_max)

    def advance(self, dt: float) -> None:
        from hal.arm.interface import LifecycleState

        if self.arm.state is LifecycleState.ACTIVE:
            self.arm.write(self._pending)
        # whole physics steps; the remainder carries over so long runs keep time exactly
        h = self.arm.world.timestep
        total = dt + self._leftover
        steps = int(total / h + 1e-9)
        self._leftover = total - steps * h
        if steps:
            self.arm.advance(steps * h)

    def fault(self) -> str | None:
        f = self.arm.fault
        return None if f is None else str(f)

    def close(self) -> None:
        self.arm.shutdown()
