"""The HAL program's command gate: which commands reach the arm, and the watchdogs.

Transport-free (no I/O, no clock of its own: every call gets ``now`` [s, monotonic]),
so the safety logic is tested in one process with fake inputs.

States (:data:`hal.messages.GATE_STATES`)::

    disarmed --ArmRequest from a live controller--> armed
    armed --no command for command_timeout / controller's token gone / bad command /
            controller asked to stop--> stopping
    stopping --velocity target ramped to zero--> disarmed

- **disarmed**: the velocity target is zero; commands are refused (counted). The HAL starts
  here, and comes back here after every stop: only an explicit :class:`ArmRequest` from a
  controller whose liveliness token is present re-arms it.
- **armed**: the target follows the latest command of the controller that armed it
  (``controller_id``), rate-limited to ``decel`` per second per joint; commands of any
  other controller are refused.
- **stopping**: the target ramps to zero at ``decel`` [rad/s² or m/s²] per joint (a
  controlled deceleration, never above the arm's a_max); then disarmed.

A command is refused (and, when armed, triggers a stop) if it has the wrong number of
joints or a speed over v_max. (NaN / inf never get this far: the codec refuses them.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.messages import ArmRequest, JointVelocityCommand


@dataclass(frozen=True)
class GateStatus:
    gate: str
    controller_id: str
    stop_reason: str
    rejected_commands: int
    arm_count: int


class HalLogic:
    """The command gate of :mod:`hal.node_logic`.

    :param v_max: per-joint velocity limits (n,) [rad/s or m/s].
    :param decel: per-joint deceleration (n,) [rad/s² or m/s²] of a watchdog stop, also
        the largest change of the velocity target per second when armed.
    :param command_timeout: [s] an armed gate stops when no accepted command came for this long.
    """

    def __init__(self, v_max: np.ndarray, decel: np.ndarray, command_timeout: float = 0.2) -> None:
        self.v_max = np.asarray(v_max, dtype=float)
        self.decel = np.broadcast_to(np.asarray(decel, dtype=float), self.v_max.shape).copy()
        if not (self.v_max > 0).all() or not (self.decel > 0).all():
            raise ValueError("v_max and decel must be positive")
        if command_timeout <= 0:
            raise ValueError(f"command_timeout must be > 0 s, got {command_timeout}")
        self.n = self.v_max.size
        self.command_timeout = float(command_timeout)
        self.gate = "disarmed"
        self.controller_id = ""
        self.stop_reason = "waiting for a controller to arm"
        self.rejected_commands = 0
        self.arm_count = 0
        self.controller_alive = False
        self.target = np.zeros(self.n)
        self._commanded = np.zeros(self.n)
        self._last_command_rx = -np.inf
        self._last_step: float | None = None

    # ------------------------------------------------------------------ inputs
    def on_controller_liveliness(self, alive: bool, now: float) -> None:
        """The controller's liveliness token appeared (True) or disappeared (False)."""
        self.controller_alive = bool(alive)
        if not alive and self.gate == "armed":
            self._stop("the controller's liveliness token disappeared")

    def on_arm_request(self, request: ArmRequest, now: float) -> bool:
        """Arm for ``request.controller_id`` if the controller is alive and the gate is at rest."""
        if not self.controller_alive:
            self.stop_reason = f"arm request from {request.controller_id} refused: no live controller token"
            return False
        if self.gate == "stopping":
            self.stop_reason = f"arm request from {request.controller_id} refused: still stopping"
            return False
        if self.gate == "armed" and request.controller_id == self.controller_id:
            return True
        self.gate = "armed"
        self.controller_id = request.controller_id
        self.stop_reason = ""
        self.arm_count += 1
        self._commanded = np.zeros(self.n)
        self._last_command_rx = now  # the timeout runs from the arming
        return True

    def on_command(self, command: JointVelocityCommand, now: float) -> bool:
        """Offer a command; returns whether it was accepted."""
        if self.gate != "armed" or command.controller_id != self.controller_id:
            self.rejected_commands += 1
            return False
        v = command.velocities
        if v.shape != (self.n,):
            self.rejected_commands += 1
            self._stop(f"command with {v.size} joint velocities, the arm has {self.n}")
            return False
        over = np.flatnonzero(np.abs(v) > self.v_max)
        if over.size:
            i = int(over[0])
            self.rejected_commands += 1
            self._stop(f"command over the velocity limit on joint {i}: {v[i]:.3g} > {self.v_max[i]:.3g}")
            return False
        self._commanded = v.copy()
        self._last_command_rx = now
        return True

    def request_stop(self, reason: str) -> None:
        """Stop now (e.g. the HAL is shutting down)."""
        if self.gate == "armed":
            self._stop(reason)

    # ------------------------------------------------------------------ step
    def step(self, now: float) -> np.ndarray:
        """Velocity target to send to the arm now (n,) [rad/s or m/s]."""
        dt = 0.0 if self._last_step is None else max(now - self._last_step, 0.0)
        self._last_step = now
        if self.gate == "armed" and now - self._last_command_rx > self.command_timeout:
            self._stop(f"no command for {now - self._last_command_rx:.3f} s (timeout {self.command_timeout} s)")
        wanted = self._commanded if self.gate == "armed" else np.zeros(self.n)
        step = self.decel * dt
        self.target = self.target + np.clip(wanted - self.target, -step, step)
        if self.gate == "stopping" and not self.target.any():
            self.gate = "disarmed"
        return self.target.copy()

    def _stop(self, reason: str) -> None:
        self.gate = "stopping"
        self.stop_reason = reason
        self._commanded = np.zeros(self.n)
        if not self.target.any():
            self.gate = "disarmed"

    def status(self) -> GateStatus:
        return GateStatus(self.gate, self.controller_id, self.stop_reason, self.rejected_commands, self.arm_count)
