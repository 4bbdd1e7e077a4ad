"""The arm interface: one lifecycle and one set of limit rules for every arm backend.

Modelled on ros2_control's hardware-component lifecycle and python-can's ``BusABC``: the
base class :class:`ArmInterface` owns the lifecycle, the validation of commands and the
position-limit guard; a backend (the MuJoCo arm in :mod:`sim.mujoco_arm`, the CAN arm in
:mod:`hal.can`) implements a few small hooks (``_read_state``, ``_send_velocity``, ...).

Lifecycle (:class:`LifecycleState`)::

    UNCONFIGURED --configure()--> CONFIGURED --activate()--> ACTIVE
                                     ^                         |  stop()        -> STOPPED
                                     |                         |  fault/e-stop  -> FAULTED
                                     +--------- reset() -------+-- from STOPPED or FAULTED
    any state --shutdown()--> FINALIZED (idempotent)

- UNCONFIGURED: nothing open; ``read()`` refused.
- CONFIGURED: communication open, ``read()`` works, the arm is held at rest (target
  velocity zero); ``write()`` refused.
- ACTIVE: ``write()`` accepted.
- STOPPED: after ``stop()``: braking to rest; ``write()`` refused until ``reset()`` +
  ``activate()``.
- FAULTED: after a backend fault or :meth:`ArmInterface.emergency_stop`: braking to rest;
  ``write()`` refused; recovery only through ``reset()`` (then ``activate()``).

Command rules, enforced by :meth:`ArmInterface.write` before anything reaches the backend:

- REJECTED (raises :class:`~hal.arm.errors.CommandRejected`, the arm brakes to rest at
  ``a_max`` and stays ACTIVE, so a loop that catches the error can go on with the next good
  command): a command of the wrong shape, with a NaN or infinite entry, or with any
  ``|qdot_i| > v_max_i`` (over-speed is never silently clipped: it is a bug upstream).
- CLIPPED (silently, per joint, the returned array says what was applied): the speed of a
  joint moving TOWARDS one of its position limits is reduced to the braking envelope
  ``v_allowed(d) = a (-T + sqrt(T^2 + 2 d / a))``, with ``d`` the distance [rad or m] to the
  limit minus ``limits.position_margin``, ``a = a_max`` and ``T`` the command look-ahead
  (``command_timeout``: the longest a command persists before the watchdog brakes). Within
  ``position_margin`` of a limit the motion towards it is zero; motion away is untouched.
  Backends that servo faster than ``write()`` is called re-apply :meth:`JointLimits.guard`
  at their own period (the MuJoCo arm does at every physics step).
- The backend ramps its velocity towards the target at no more than ``a_max``; a backend
  brakes on its own when no command arrived for ``command_timeout`` [s] (watchdog).
"""

from __future__ import annotations

import abc
import enum
import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from hal.arm.errors import ArmFault, CommandRejected, LifecycleError
from hal.arm.limits import JointLimits

if TYPE_CHECKING:  # pinocchio is only needed by backends that build a RobotModel
    from hal.robot import RobotModel

log = logging.getLogger(__name__)

#: relative tolerance on v_max before a command is rejected (rounding of a clipped command)
VELOCITY_TOLERANCE = 1e-9


class LifecycleState(enum.Enum):
    """States of an arm (see the module docstring for the transitions)."""

    UNCONFIGURED = "unconfigured"
    CONFIGURED = "configured"
    ACTIVE = "active"
    STOPPED = "stopped"
    FAULTED = "faulted"
    FINALIZED = "finalized"

    def __str__(self) -> str:
        return self.value


def _as_vector(name: str, value, n: int) -> np.ndarray:
    a = np.array(value, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got shape {np.shape(value)}")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class JointState:
    """Measured joint state.

    positions (n,) [rad or m], velocities (n,) [rad/s or m/s], stamp [s] on a monotonic
    clock (the simulated clock for a stepped simulation), seq: increases by one per read().
    """

    positions: np.ndarray
    velocities: np.ndarray
    stamp: float
    seq: int


@dataclass
class _Counters:
    reads: int = 0
    writes: int = 0
    rejected: int = 0
    clipped: int = 0
    faults: int = 0
    extra: dict = field(default_factory=dict)


class ArmInterface(abc.ABC):
    """One six-axis (or n-axis) arm driven by joint velocity commands.

    Subclasses implement the hooks ``_read_state`` and ``_send_velocity`` (required) and
    optionally ``_open``, ``_enable``, ``_brake``, ``_clear_fault``, ``_close``. The hooks
    are called with the instance lock held, in a lifecycle state where they make sense;
    a backend that detects a fault on its own (in a thread, in ``_read_state``, ...) calls
    :meth:`_enter_fault` or raises :class:`~hal.arm.errors.ArmFault` from a hook.

    Use as a context manager: ``with make_arm(...) as arm:``; leaving the block (also on an
    exception) stops the arm before anything else and shuts it down.
    """

    #: registry name of the backend (see :mod:`hal.arm.backends`)
    backend_name: ClassVar[str] = ""

    def __init__(
        self,
        robot: RobotModel,
        limits: JointLimits | None = None,
        *,
        command_timeout: float = 0.1,
    ) -> None:
        """``robot``: the kinematic model this arm is an instance of; ``limits`` default to
        the robot's; ``command_timeout`` [s]: the watchdog brakes when no command came for
        this long, and it is the look-ahead of the position guard."""
        if command_timeout <= 0:
            raise ValueError(f"command_timeout must be > 0 s, got {command_timeout}")
        self._robot = robot
        self._limits = limits if limits is not None else JointLimits.from_robot(robot)
        if self._limits.n != len(robot.joint_names):
            raise ValueError(f"limits for {self._limits.n} joints, robot has {len(robot.joint_names)}")
        self.command_timeout = float(command_timeout)
        self._state = LifecycleState.UNCONFIGURED
        self._lock = threading.RLock()
        self._seq = 0
        self._fault: ArmFault | None = None
        self._last_rejection: CommandRejected | None = None
        self._last_command = np.zeros(self._limits.n)
        self.counters = _Counters()

    # ------------------------------------------------------------------ properties
    @property
    def robot(self) -> RobotModel:
        return self._robot

    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self._robot.joint_names)

    @property
    def n(self) -> int:
        return self._limits.n

    @property
    def state(self) -> LifecycleState:
        return self._state

    @property
    def fault(self) -> ArmFault | None:
        """The fault that put the arm in FAULTED (None otherwise)."""
        return self._fault if self._state is LifecycleState.FAULTED else None

    @property
    def last_rejection(self) -> CommandRejected | None:
        """The most recent rejected command's error (None if none since configure)."""
        return self._last_rejection

    @property
    def last_command(self) -> np.ndarray:
        """The last velocity target sent to the backend (after clipping) [rad/s or m/s]."""
        return self._last_command.copy()

    # ------------------------------------------------------------------ lifecycle
    def _require(self, attempted: str, *allowed: LifecycleState) -> None:
        if self._state not in allowed:
            detail = str(self._fault) if self._state is LifecycleState.FAULTED and self._fault else ""
            raise LifecycleError(self._state.value, attempted, [s.value for s in allowed], detail)

    def configure(self) -> None:
        """UNCONFIGURED -> CONFIGURED: open the communication; the state becomes readable."""
        with self._lock:
            self._require("configure", LifecycleState.UNCONFIGURED)
            self._open()
            self._last_rejection = None
            self._state = LifecycleState.CONFIGURED

    def activate(self) -> None:
        """CONFIGURED -> ACTIVE: enable the drives with a zero velocity target."""
        with self._lock:
            self._require("activate", LifecycleState.CONFIGURED)
            self._last_command = np.zeros(self.n)
            try:
                self._enable()
            except ArmFault as exc:
                self._enter_fault_locked(exc)
                raise
            self._state = LifecycleState.ACTIVE

    def read(self) -> JointState:
        """The measured joint state (any state but UNCONFIGURED / FINALIZED)."""
        with self._lock:
            self._require(
                "read",
                LifecycleState.CONFIGURED,
                LifecycleState.ACTIVE,
                LifecycleState.STOPPED,
                LifecycleState.FAULTED,
            )
            try:
                q, qd, stamp = self._read_state()
            except ArmFault as exc:
                self._enter_fault_locked(exc)
                raise
            self._seq += 1
            self.counters.reads += 1
            return JointState(
                _as_vector("positions", q, self.n), _as_vector("velocities", qd, self.n), float(stamp), self._seq
            )

    def validate(self, qdot) -> np.ndarray:
        """Check a velocity command (shape, finite, |qdot| <= v_max) without sending it.

        Returns it as a float array (n,); raises CommandRejected otherwise."""
        try:
            cmd = np.array(qdot, dtype=float)
        except (TypeError, ValueError) as exc:
            raise CommandRejected(None, None, None, f"not a numeric vector ({exc})") from None
        if cmd.shape != (self.n,):
            raise CommandRejected(None, None, None, f"expected shape ({self.n},), got {cmd.shape}")
        bad = np.flatnonzero(~np.isfinite(cmd))
        if bad.size:
            i = int(bad[0])
            raise CommandRejected(i, float(cmd[i]), None, "not finite", self.joint_names[i])
        over = np.flatnonzero(np.abs(cmd) > self._limits.v_max * (1.0 + VELOCITY_TOLERANCE))
        if over.size:
            i = int(over[0])
            raise CommandRejected(
                i, float(cmd[i]), float(self._limits.v_max[i]), "exceeds the velocity limit", self.joint_names[i]
            )
        return cmd

    def write(self, qdot) -> np.ndarray:
        """Send a joint velocity target [rad/s or m/s] (ACTIVE only).

        Returns the target actually sent (after the position guard). A rejected command
        raises CommandRejected and makes the arm brake to rest (it stays ACTIVE)."""
        with self._lock:
            self._require("write", LifecycleState.ACTIVE)
            try:
                cmd = self.validate(qdot)
            except CommandRejected as exc:
                self.counters.rejected += 1
                self._last_rejection = exc
                self._safe_brake()
                raise
            try:
                q = self._current_positions()
                safe = self._limits.guard(q, cmd, self.command_timeout)
                if not np.array_equal(safe, cmd):
                    self.counters.clipped += 1
                self._send_velocity(safe)
            except ArmFault as exc:
                self._enter_fault_locked(exc)
                raise
            self._last_command = safe
            self.counters.writes += 1
            return safe.copy()

    def stop(self) -> None:
        """Brake to rest within a_max; ACTIVE -> STOPPED. Never raises.

        In CONFIGURED / STOPPED / FAULTED the arm is already held or braking: the brake is
        re-issued and the state is kept. A brake that fails puts the arm in FAULTED."""
        try:
            with self._lock:
                if self._state in (LifecycleState.UNCONFIGURED, LifecycleState.FINALIZED):
                    return
                self._safe_brake()
                if self._state is LifecycleState.ACTIVE:
                    self._state = LifecycleState.STOPPED
        except Exception:  # pragma: no cover - defensive: stop() must never raise
            log.exception("stop() failed")

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Brake to rest and enter FAULTED with ``reason`` (like an e-stop button): the arm
        needs reset() + activate() to move again. Never raises."""
        try:
            with self._lock:
                if self._state in (LifecycleState.UNCONFIGURED, LifecycleState.FINALIZED):
                    return
                self._enter_fault_locked(ArmFault(reason))
        except Exception:  # pragma: no cover
            log.exception("emergency_stop() failed")

    def reset(self) -> None:
        """STOPPED or FAULTED -> CONFIGURED: clear the fault (the arm keeps braking / held)."""
        with self._lock:
            self._require("reset", LifecycleState.STOPPED, LifecycleState.FAULTED)
            self._clear_fault()
            self._fault = None
            self._state = LifecycleState.CONFIGURED

    def shutdown(self) -> None:
        """Brake, close the communication, FINALIZED. Idempotent, never raises."""
        with self._lock:
            if self._state is LifecycleState.FINALIZED:
                return
            if self._state is not LifecycleState.UNCONFIGURED:
                self._safe_brake()
            try:
                self._close()
            except Exception:
                log.exception("closing the %s arm failed", self.backend_name)
            self._state = LifecycleState.FINALIZED

    def __enter__(self) -> ArmInterface:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.stop()
        self.shutdown()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self._robot.name!r} {self._state.value}>"

    # ------------------------------------------------------------------ faults
    def _enter_fault(self, reason: str, joint: int | None = None) -> None:
        """For backends: the arm faulted; brake and enter FAULTED (thread-safe)."""
        with self._lock:
            self._enter_fault_locked(ArmFault(reason, joint))

    def _enter_fault_locked(self, fault: ArmFault) -> None:
        if self._state is LifecycleState.FINALIZED:
            return
        if self._state is not LifecycleState.FAULTED:
            self.counters.faults += 1
            self._fault = fault
            log.warning("%s arm: %s", self.backend_name or type(self).__name__, fault)
        self._state = LifecycleState.FAULTED
        self._safe_brake()

    def _safe_brake(self) -> None:
        self._last_command = np.zeros(self.n)
        try:
            self._brake()
        except Exception as exc:
            log.exception("brake failed")
            if self._state is not LifecycleState.FAULTED:
                self.counters.faults += 1
                self._fault = exc if isinstance(exc, ArmFault) else ArmFault(f"brake failed: {exc!r}")
                self._state = LifecycleState.FAULTED

    # ------------------------------------------------------------------ backend hooks
    def _open(self) -> None:
        """Open the communication (configure). Raise ArmError if it cannot."""

    def _enable(self) -> None:
        """Enable the drives, velocity target zero (activate)."""

    @abc.abstractmethod
    def _read_state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Return (positions (n,), velocities (n,), stamp [s monotonic])."""

    def _current_positions(self) -> np.ndarray:
        """Positions used by the position guard in write() (default: a fresh _read_state)."""
        return np.asarray(self._read_state()[0], dtype=float)

    @abc.abstractmethod
    def _send_velocity(self, qdot: np.ndarray) -> None:
        """Send a validated velocity target; the drive ramps to it within a_max."""

    def _brake(self) -> None:
        """Bring the arm to rest within a_max (default: a zero velocity target)."""
        self._send_velocity(np.zeros(self.n))

    def _clear_fault(self) -> None:
        """Clear a latched fault on the backend side (reset)."""

    def _close(self) -> None:
        """Release the communication (shutdown)."""

