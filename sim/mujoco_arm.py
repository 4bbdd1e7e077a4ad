"""MujocoArm: the arm interface implemented on a simulated arm (backend name ``"mujoco"``).

The simulated drive, run at every physics step (dt = the model's timestep, 2 ms):

1. target = the last accepted command while ACTIVE and not older than ``command_timeout``
   (watchdog), else zero (CONFIGURED, STOPPED, FAULTED, or no fresh command);
2. the set-point ramps towards the target by at most ``a_max · dt`` per step (so the arm
   accelerates and brakes within a_max);
3. the position guard (:meth:`hal.arm.interface.JointLimits.guard` with a one-step look-ahead)
   clips the set-point of a joint heading into a position limit;
4. the set-point goes to the MuJoCo velocity actuator of the joint (torque
   kv (set-point - qdot), saturated; gravity compensated by the model), and mj_step.

A simulator instability (a MuJoCo warning such as bad qacc) or a joint found past its
range faults the arm (checked after every advance() / real-time batch of steps).

Clocks:

- ``clock="stepped"``: nothing moves until :meth:`MujocoArm.advance` is called, so runs are
  deterministic and as fast as the machine allows; stamps are the simulated time [s].
- ``clock="realtime"``: a background thread steps the physics to follow the wall clock
  (times ``realtime_factor``) from construction to shutdown; stamps are
  ``time.monotonic()`` values. The thread and every method share ``world.lock``.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from hal.arm.errors import ArmError
from hal.arm.watchdog import CommandWatchdog
from hal.arm.interface import ArmInterface, LifecycleState
from hal.arm.limits import JointLimits
from sim.world import SimWorld

log = logging.getLogger(__name__)

CLOCKS = ("stepped", "realtime")
#: a joint this far past its range [rad or m] means the simulation went wrong: fault
RANGE_FAULT_TOLERANCE = 0.02
#: the real-time thread drops lag beyond this [s] instead of catching up (counted)
MAX_REALTIME_LAG = 0.25


class MujocoArm(ArmInterface):
    """A simulated arm. ``robot``: model name (sim/models), or pass a ready ``world``.

    ``clock``: "stepped" or "realtime" (see the module docstring); ``command_timeout`` [s]:
    watchdog and guard look-ahead; ``limits``: default the robot's; ``q_initial``: start
    joint positions (default the ``home`` keyframe); ``board``: a calibration board on the
    target (:class:`vision.calibration.CalibrationBoard`, :mod:`sim.board`)."""

    backend_name = "mujoco"

    def __init__(
        self,
        robot: str = "ur5e",
        *,
        world: SimWorld | None = None,
        clock: str = "stepped",
        command_timeout: float = 0.1,
        limits: JointLimits | None = None,
        q_initial=None,
        realtime_factor: float = 1.0,
        rendering: bool = False,
        scene=None,
        board=None,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        if realtime_factor <= 0:
            raise ValueError(f"realtime_factor must be > 0, got {realtime_factor}")
        self.world = world if world is not None else SimWorld(robot, scene, rendering=rendering, board=board)
        super().__init__(self.world.robot, limits, command_timeout=command_timeout)
        self._lock = self.world.lock  # one lock for the arm, the physics thread and the camera
        self.clock = clock
        self.realtime_factor = float(realtime_factor)
        self._dt = self.world.timestep
        self._target = np.zeros(self.n)
        self._setpoint = np.zeros(self.n)
        self._zeros = np.zeros(self.n)
        self.counters.extra.update(watchdog=0, realtime_overruns=0)
        self._watchdog = CommandWatchdog(self.command_timeout, self.counters.extra, logger=log, name="mujoco arm")
        if q_initial is not None:
            self.world.reset(q=np.asarray(q_initial, dtype=float))
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0_monotonic = time.monotonic()
        self._t0_sim = self.world.time
        if clock == "realtime":
            self._thread = threading.Thread(target=self._realtime_loop, name="mujoco-arm-physics", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ time
    @property
    def sim_time(self) -> float:
        """Simulated time [s]."""
        return self.world.time

    def now(self) -> float:
        """The arm's clock [s]: simulated time (stepped) or time.monotonic() (realtime)."""
        return self._stamp()

    def _stamp(self) -> float:
        if self.clock == "stepped":
            return self.world.time
        return self._t0_monotonic + (self.world.time - self._t0_sim) / self.realtime_factor

    def advance(self, duration: float) -> int:
        """Stepped clock: simulate ``duration`` [s] (rounded to whole physics steps, at
        least one); returns the number of steps. Works in every lifecycle state (the
        world exists even when the arm is not configured: the drives hold it at rest)."""
        if self.clock != "stepped":
            raise ArmError(f"advance() needs clock='stepped' (this arm runs clock={self.clock!r})")
        steps = max(1, int(round(duration / self._dt)))
        with self._lock:
            done = 0
            while done < steps:
                if self._steady_for(steps - done):
                    self.world.step(steps - done)  # the drive would change nothing: batch
                    done = steps
                else:
                    self._servo_step()
                    done += 1
            self._check_health()
        return steps

    def _steady_for(self, steps: int) -> bool:
        """Would ``steps`` servo steps leave the set-point unchanged? (then mj_step can run
        them in one call, with bitwise the same result): the target stays the same (no
        watchdog expiry inside), the ramp is done, and every joint is so far from its
        limits that the guard cannot act (conservatively: 2x the distance it covers)."""
        horizon = steps * self._dt
        active = self._state is LifecycleState.ACTIVE
        if active and not self._watchdog.fresh(self.world.time + horizon):
            return False
        target = self._target if active else self._zeros
        sp = self._setpoint
        if not np.array_equal(sp, target):
            return False
        speed = np.abs(sp)
        if not speed.any():
            return True
        q = self.world.data.qpos[self.world.qpos_adr]
        lim = self.limits
        room = np.minimum(lim.q_max - lim.position_margin - q, q - lim.q_min - lim.position_margin)
        need = 2.0 * speed * (horizon + self._dt) + speed * speed / lim.a_max
        return bool(np.all(need < room))

    def _realtime_loop(self) -> None:
        period = self._dt / self.realtime_factor
        while not self._stop_event.is_set():
            with self._lock:
                due = self._t0_sim + (time.monotonic() - self._t0_monotonic) * self.realtime_factor
                lag = due - self.world.time
                if lag > MAX_REALTIME_LAG:
                    self.counters.extra["realtime_overruns"] += 1
                    self._t0_monotonic += (lag - self._dt) / self.realtime_factor
                    lag = self._dt
                while lag >= self._dt * 0.5 and not self._stop_event.is_set():
                    self._servo_step()
                    lag -= self._dt
                self._check_health()
            self._stop_event.wait(period)

    # ------------------------------------------------------------------ the simulated drive
    def _servo_step(self) -> None:
        w = self.world
        t = w.time
        if self._state is LifecycleState.ACTIVE:
            target = self._watchdog.command(t, self._target)
        else:
            target = np.zeros(self.n)
        sp = self.limits.next_setpoint(self._setpoint, target, w.data.qpos[w.qpos_adr], self._dt)
        self._setpoint = sp
        w.data.ctrl[w.actuator_ids] = sp
        w.step(1)

    def _check_health(self) -> None:
        """Fault on simulator warnings or a joint past its range (after each advance /
        real-time batch of steps: MuJoCo's warning counters accumulate)."""
        w = self.world
        if self._state in (LifecycleState.FAULTED, LifecycleState.FINALIZED):
            return
        warnings = w.warnings()
        if warnings:
            self._enter_fault(f"simulator warnings {warnings}")
            return
        q = w.data.qpos[w.qpos_adr]
        bad = np.flatnonzero(~self.limits.contains(q, RANGE_FAULT_TOLERANCE))
        if bad.size:
            i = int(bad[0])
            self._enter_fault(f"joint {self.joint_names[i]} at {q[i]:.4f} is past its range", i)

    # ------------------------------------------------------------------ simulation-only helpers
    def set_joint_positions(self, q, keyframe: str | None = "home") -> None:
        """Teleport the arm to joint positions ``q`` at rest (simulation only; not while
        ACTIVE). Resets the simulated time of a stepped arm to zero."""
        with self._lock:
            if self._state is LifecycleState.ACTIVE:
                raise ArmError("set_joint_positions() is refused while the arm is ACTIVE: stop() first")
            q = np.asarray(q, dtype=float)
            if q.shape != (self.n,) or not np.all(self.limits.contains(q)):
                raise ArmError(f"q must be ({self.n},) within the joint limits, got {q}")
            self.world.reset(keyframe, q=q)
            self._setpoint = np.zeros(self.n)
            self._target = np.zeros(self.n)
            self._watchdog.forget()
            self._t0_monotonic = time.monotonic()
            self._t0_sim = self.world.time

    # ------------------------------------------------------------------ backend hooks
    def _read_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        return self.world.joint_positions(), self.world.joint_velocities(), self._stamp()

    def _current_positions(self) -> np.ndarray:
        return self.world.joint_positions()

    def _enable(self) -> None:
        self._target = np.zeros(self.n)
        self._watchdog.feed(self.world.time)

    def _send_velocity(self, qdot: np.ndarray) -> None:
        self._target = np.array(qdot, dtype=float)
        self._watchdog.feed(self.world.time)

    def _brake(self) -> None:
        self._target = np.zeros(self.n)

    def _clear_fault(self) -> None:
        w = self.world
        for i in range(len(w.data.warning)):
            w.data.warning[i].number = 0

    def _close(self) -> None:
        self._stop_event.set()  # the physics thread exits; shutdown() joins it

    def shutdown(self) -> None:
        """Brake, stop the real-time physics thread, FINALIZED (idempotent)."""
        super().shutdown()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
