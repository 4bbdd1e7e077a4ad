"""The HAL program's command gate: which commands reach the arm, who owns it, the
watchdogs, and the recovery from transient stops.

Transport-free (no I/O, no clock of its own: every call gets ``now`` [s, monotonic]),
so the safety logic is tested in one process with fake inputs.

States (:data:`hal.messages.GATE_STATES`)::

    disarmed --ArmRequest from a live controller (its own token)--> armed
    disarmed --recovery rule, after a transient stop, same owner--> armed
    armed --no command for command_timeout / the owner's token gone      (transient)
          --bad command / over v_max / arm fault / too many transients   (fault: latched)
          --shutdown                                                      (requested)
          --> stopping
    stopping --velocity target ramped to zero--> disarmed

**Ownership.** The *owner* is the controller the gate was last armed for (its id, the
Zenoh session id, named by its liveliness token ``alive/controller/<id>``). While the
owner's token is present, an arm request from any other id is refused (counted and
reported), unless it is a deliberate handover (``takeover``) and takeovers are allowed.
Commands of any other id are counted (``foreign_commands``) and dropped, never a reason
to stop. The owner's token disappearing stops the arm, whatever other controllers are alive.

**Stops.** A *transient* stop (the owner's commands stopped for ``command_timeout``, or its
token disappeared — a loaded machine, a network partition) can end by itself, by the
recovery rule below.

**Command freshness** runs on each command's *receive* time (``received``, taken when the
message arrived, not when the loop got round to it): the timeout is checked before any
queued command is applied, a command received more than ``command_timeout`` before ``now``
never refreshes the gate, and a command received more than ``command_timeout`` after the
previous accepted one reveals a gap the loop did not see (a frozen or late HAL) and stops
the arm like the timeout would have. So a HAL that was itself frozen always sees the
freeze as a stop, whichever of its threads wakes first. A *fault* latches until an explicit arm request: a command of the
wrong size, a speed over v_max, a command the arm rejected, an arm fault, or more
transient stops than the rule allows.

**Recovery rule** (:class:`RecoveryRule`). After a transient stop the gate re-arms by
itself, for the same owner only, when all of these hold at once:

1. the arm is at rest: the velocity target is zero and every measured joint speed is
   under ``rest_speed``;
2. the owner's liveliness token is present;
3. the owner's commands flow again: at least ``commands`` of them received since the stop,
   none more than ``command_timeout`` after the previous one, the last one fresh;
4. the back-off has passed: ``backoff · 2^(k-1)`` after the stop (at most ``max_backoff``),
   k the number of transient stops within the last ``window`` seconds;
5. k ≤ ``max_resumes``: one transient stop more within the window latches the stop (an
   explicit re-arm is needed).

A command of the owner (a controller sends zeros while the gate is not armed for it)
counts for rule 3; the first target after a resume ramps from rest at ``decel``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.throttled_log import short_id

#: kinds of stop
TRANSIENT = "transient"
FAULT = "fault"
REQUESTED = "requested"


@dataclass(frozen=True)
class RecoveryRule:
    """When a transient stop ends by itself (see the module docstring).

    :param rest_speed: [rad/s or m/s] every measured joint speed under this = at rest.
    :param commands: owner commands to receive after the stop, without a gap over the
        command timeout, before resuming.
    :param backoff: [s] wait after the first transient stop; doubled for each further one
        within ``window``.
    :param max_backoff: [s] the longest wait.
    :param max_resumes: transient stops within ``window`` that may still resume; one more latches.
    :param window: [s] how far back transient stops count.
    """

    rest_speed: float = 0.02
    commands: int = 10
    backoff: float = 0.5
    max_backoff: float = 8.0
    max_resumes: int = 5
    window: float = 60.0

    def __post_init__(self) -> None:
        if not (self.rest_speed > 0 and self.commands >= 1 and self.backoff >= 0 and self.max_backoff >= self.backoff and self.max_resumes >= 0 and self.window > 0):
            raise ValueError(f"inconsistent recovery rule: {self}")

    def describe(self, command_timeout: float) -> str:
        """The rule in one line, for the log."""
        return (
            f"after a transient stop (command timeout {command_timeout:g} s, owner's token lost) the same owner resumes when the arm is at rest "
            f"(|qdot| < {self.rest_speed:g}), its token is present, {self.commands} of its commands came with no gap over {command_timeout:g} s, "
            f"and {self.backoff:g} s x 2^(k-1) (at most {self.max_backoff:g} s) passed since the stop; more than {self.max_resumes} "
            f"transient stops within {self.window:g} s latch; faults (a bad command, a speed over v_max, a backend fault) always latch until an explicit re-arm"
        )


@dataclass(frozen=True)
class GateStatus:
    gate: str
    controller_id: str
    stop_reason: str
    rejected_commands: int
    arm_count: int
    last_stop: str = ""
    latched: bool = False
    recovery: str = ""
    owner_alive: bool = False
    foreign_commands: int = 0
    refused_requests: int = 0
    resumes: int = 0


@dataclass(frozen=True)
class Transition:
    """One change of the gate: at ``stamp`` [s, monotonic] from ``before`` to ``after``,
    because of ``reason``; ``kind`` is the stop's kind (:data:`TRANSIENT`, :data:`FAULT`,
    :data:`REQUESTED`), ``"arm"``, ``"takeover"`` or ``"resume"``."""

    stamp: float
    before: str
    after: str
    reason: str
    controller_id: str
    kind: str

    def __str__(self) -> str:
        who = f" [owner {self.controller_id}]" if self.controller_id else ""
        return f"gate {self.before} -> {self.after} ({self.kind}): {self.reason}{who}"


@dataclass(frozen=True)
class Refusal:
    """An arm request refused at ``stamp`` [s] from ``controller_id``, and why."""

    stamp: float
    controller_id: str
    reason: str


class HalLogic:
    """The command gate of :mod:`hal.logic`.

    :param v_max: per-joint velocity limits (n,) [rad/s or m/s].
    :param decel: per-joint deceleration (n,) [rad/s² or m/s²] of a watchdog stop, also
        the largest change of the velocity target per second when armed.
    :param command_timeout: [s] an armed gate stops when no accepted command came for this long
        (default the HAL's: 5 periods of a 100 Hz controller, :mod:`hal.runtime.staleness`).
    :param recovery: the recovery rule after transient stops (None: every stop latches).
    """

    def __init__(self, v_max: np.ndarray, decel: np.ndarray, command_timeout: float = 0.05, recovery: RecoveryRule | None = RecoveryRule()) -> None:
        self.v_max = np.asarray(v_max, dtype=float)
        self.decel = np.broadcast_to(np.asarray(decel, dtype=float), self.v_max.shape).copy()
        if not (self.v_max > 0).all() or not (self.decel > 0).all():
            raise ValueError("v_max and decel must be positive")
        if not command_timeout > 0:
            raise ValueError(f"command_timeout must be > 0 s, got {command_timeout}")
        self.n = self.v_max.size
        self.command_timeout = float(command_timeout)
        self.recovery = recovery
        self.gate = "disarmed"
        self.controller_id = ""
        self.stop_reason = "waiting for a controller to arm"
        self.last_stop = ""
        self.stop_kind = ""
        self.latched = False
        self.rejected_commands = 0
        self.foreign_commands = 0
        self.refused_requests = 0
        self.arm_count = 0
        self.resumes = 0
        self.live: set[str] = set()
        self.target = np.zeros(self.n)
        self.transitions: deque[Transition] = deque(maxlen=256)
        self.refusals: deque[Refusal] = deque(maxlen=256)
        self.recovery_state = ""
        self._commanded = np.zeros(self.n)
        self._last_command_rx = -np.inf
        self._last_step: float | None = None
        self._stop_time = -np.inf
        self._transient_stops: deque[float] = deque()
        self._flow = 0
        self._last_owner_rx = -np.inf

    # ------------------------------------------------------------------ queries
    @property
    def controller_alive(self) -> bool:
        """Some controller's token is present."""
        return bool(self.live)

    @property
    def owner_alive(self) -> bool:
        return bool(self.controller_id) and self.controller_id in self.live

    # ------------------------------------------------------------------ inputs
    def on_liveliness(self, controller_id: str, alive: bool, now: float) -> None:
        """Controller ``controller_id``'s token appeared (True) or disappeared (False)."""
        if alive:
            self.live.add(controller_id)
            return
        self.live.discard(controller_id)
        if controller_id == self.controller_id and self.gate == "armed":
            self._stop(now, f"the owner's liveliness token alive/controller/{controller_id} disappeared", TRANSIENT)

    def on_arm_request(self, request: ArmRequest, now: float, *, takeover: bool = False, takeover_allowed: bool = True, blocked: str = "") -> bool:
        """Arm for ``request.controller_id`` if the rules allow it (module docstring);
        ``takeover``: the request came as a deliberate handover; ``blocked``: a reason the
        HAL cannot arm now (e.g. the arm is faulted). Returns whether the gate is armed for it."""
        cid = request.controller_id
        if blocked:
            return self._refuse(now, cid, blocked)
        if cid not in self.live:
            return self._refuse(now, cid, f"no liveliness token alive/controller/{short_id(cid)}")
        owner = self.controller_id
        handover = bool(owner) and owner != cid and owner in self.live
        if handover and not takeover:
            return self._refuse(now, cid, f"the arm is owned by controller {owner}, which is alive; a deliberate handover needs --takeover")
        if handover and not takeover_allowed:
            return self._refuse(now, cid, f"takeover from {owner} refused: the access rules do not allow takeovers")
        if self.gate == "stopping":
            return self._refuse(now, cid, "still stopping")
        if self.gate == "armed" and cid == owner:
            return True
        before = self.gate
        kind = "takeover" if handover else "arm"
        reason = f"takeover from controller {owner} by {cid}" if handover else f"arm request from controller {cid}" + (" (clears the latched stop)" if self.latched else "")
        self.gate = "armed"
        self.controller_id = cid
        self.stop_reason = ""
        self.stop_kind = ""
        self.latched = False
        self.arm_count += 1
        self._commanded = np.zeros(self.n)
        self._last_command_rx = now  # the timeout runs from the arming
        self._transient_stops.clear()
        self.transitions.append(Transition(now, before, "armed", reason, cid, kind))
        return True

    def on_command(self, command: JointVelocityCommand, now: float, count: int = 1, received: float | None = None) -> bool:
        """Offer a command (the latest of ``count`` from its sender since the last cycle),
        ``received`` [s, monotonic] when it arrived (default ``now``); returns whether it was
        accepted. The command timeout is checked first (:meth:`check_command_timeout`, at
        ``received`` if that is later than ``now``), so a command received more than
        ``command_timeout`` after the previous accepted one stops the arm (the gap the loop
        did not see: module docstring); one received more than ``command_timeout`` before
        ``now`` is refused."""
        rx = now if received is None else float(received)
        cid = command.controller_id
        if cid != self.controller_id or not cid:
            self.rejected_commands += count
            self.foreign_commands += count
            return False
        self.check_command_timeout(max(now, rx))  # received after ``now`` was read: time has reached rx
        if self.gate == "armed" and now - rx > self.command_timeout:
            self.rejected_commands += count
            return False
        if self.gate != "armed":
            self.rejected_commands += count
            if rx - self._last_owner_rx > self.command_timeout:
                self._flow = 0
            self._flow += count
            self._last_owner_rx = max(self._last_owner_rx, rx)
            return False
        v = command.velocities
        if v.shape != (self.n,):
            self.rejected_commands += count
            self._stop(now, f"command with {v.size} joint velocities, the arm has {self.n}", FAULT)
            return False
        if not np.all(np.isfinite(v)):
            self.rejected_commands += count
            self._stop(now, "command with non-finite joint velocities", FAULT)
            return False
        over = np.flatnonzero(np.abs(v) > self.v_max)
        if over.size:
            i = int(over[0])
            self.rejected_commands += count
            self._stop(now, f"command over the velocity limit on joint {i}: {v[i]:.3g} > {self.v_max[i]:.3g}", FAULT)
            return False
        self._commanded = v.copy()
        self._last_command_rx = max(self._last_command_rx, rx)
        return True

    def check_command_timeout(self, now: float) -> None:
        """Stop an armed gate whose last accepted command was received more than
        ``command_timeout`` before ``now`` [s]; :meth:`on_command` and :meth:`step` call it first."""
        silent = now - self._last_command_rx
        if self.gate != "armed" or silent <= self.command_timeout:
            return
        reason = f"no command for {silent:.3f} s (timeout {self.command_timeout:g} s)"
        if self._last_step is not None and now - self._last_step > self.command_timeout:
            reason += f"; the HAL itself ran no cycle for {now - self._last_step:.3f} s (frozen or starved)"
        self._stop(now, reason, TRANSIENT)

    def request_stop(self, reason: str, now: float | None = None, kind: str = FAULT) -> None:
        """Stop now (an arm fault, a rejected command: ``FAULT``; shutting down: ``REQUESTED``).
        A fault arriving while already stopped latches too."""
        t = self._last_step if now is None else now
        t = 0.0 if t is None else t
        if self.gate == "armed":
            self._stop(t, reason, kind)
        elif kind == FAULT and not self.latched:
            self.latched = True
            self.stop_kind = FAULT
            self.stop_reason = self.last_stop = reason
            self.transitions.append(Transition(t, self.gate, self.gate, f"latched: {reason}", self.controller_id, FAULT))

    # ------------------------------------------------------------------ step
    def step(self, now: float, measured_velocity: np.ndarray | None = None) -> np.ndarray:
        """Velocity target to send to the arm now (n,) [rad/s or m/s]; ``measured_velocity``
        (n,) [rad/s or m/s] tells the recovery rule whether the arm is at rest."""
        dt = 0.0 if self._last_step is None else max(now - self._last_step, 0.0)
        self.check_command_timeout(now)
        self._last_step = now
        wanted = self._commanded if self.gate == "armed" else np.zeros(self.n)
        step = self.decel * dt
        self.target = self.target + np.clip(wanted - self.target, -step, step)
        if self.gate == "stopping" and not self.target.any():
            self.gate = "disarmed"
            self.transitions.append(Transition(now, "stopping", "disarmed", f"at rest after: {self.stop_reason}", self.controller_id, self.stop_kind))
        self.recovery_state = self._recovery(now, measured_velocity)
        return self.target.copy()

    def _recovery(self, now: float, measured_velocity: np.ndarray | None) -> str:
        """Resume if the recovery rule allows it; returns what it waits for ("" if nothing will come)."""
        rule = self.recovery
        if rule is None or self.stop_kind != TRANSIENT or self.latched or not self.controller_id:
            return ""
        if self.gate == "stopping":
            return "stopping"
        if self.gate != "disarmed":
            return ""
        waits = []
        if self.target.any() or (measured_velocity is not None and float(np.max(np.abs(measured_velocity), initial=0.0)) >= rule.rest_speed):
            waits.append("the arm at rest")
        if not self.owner_alive:
            waits.append(f"the owner's token alive/controller/{self.controller_id}")
        fresh = now - self._last_owner_rx <= self.command_timeout
        if self._flow < rule.commands or not fresh:
            waits.append(f"{rule.commands} commands from the owner ({self._flow if fresh else 0} so far)")
        k = len(self._transient_stops)
        resume_at = self._stop_time + min(rule.backoff * 2 ** max(k - 1, 0), rule.max_backoff)
        if now < resume_at:
            waits.append(f"the back-off ({resume_at - now:.2f} s left, stop {k} of at most {rule.max_resumes} in {rule.window:g} s)")
        if waits:
            return "resume waits for " + ", ".join(waits)
        self.gate = "armed"
        self.resumes += 1
        self._commanded = np.zeros(self.n)
        self._last_command_rx = now
        reason = f"recovered from: {self.stop_reason} ({self._flow} commands received, at rest, owner alive; resume {self.resumes})"
        self.stop_reason = ""
        self.stop_kind = ""
        self.transitions.append(Transition(now, "disarmed", "armed", reason, self.controller_id, "resume"))
        return ""

    def _stop(self, now: float, reason: str, kind: str) -> None:
        before = self.gate
        self.gate = "stopping"
        self.stop_reason = self.last_stop = reason
        self.stop_kind = kind
        self._commanded = np.zeros(self.n)
        self._flow = 0
        self._stop_time = now
        if kind == FAULT:
            self.latched = True
        elif kind == TRANSIENT and self.recovery is not None:
            window = self.recovery.window
            while self._transient_stops and now - self._transient_stops[0] > window:
                self._transient_stops.popleft()
            self._transient_stops.append(now)
            if len(self._transient_stops) > self.recovery.max_resumes:
                self.latched = True
                self.stop_reason = self.last_stop = f"{reason}; {len(self._transient_stops)} transient stops within {window:g} s: latched, an explicit re-arm is needed"
        elif kind == TRANSIENT:
            self.latched = True
        self.transitions.append(Transition(now, before, "stopping", self.stop_reason, self.controller_id, kind))
        if not self.target.any():
            self.gate = "disarmed"
            self.transitions.append(Transition(now, "stopping", "disarmed", f"at rest after: {self.stop_reason}", self.controller_id, kind))

    def _refuse(self, now: float, cid: str, reason: str) -> bool:
        self.refused_requests += 1
        text = f"arm request from {short_id(cid)} refused: {reason}"
        self.refusals.append(Refusal(now, cid, text))
        return False

    def drain_transitions(self) -> list[Transition]:
        out = list(self.transitions)
        self.transitions.clear()
        return out

    def drain_refusals(self) -> list[Refusal]:
        out = list(self.refusals)
        self.refusals.clear()
        return out

    def status(self) -> GateStatus:
        return GateStatus(
            self.gate, self.controller_id, self.stop_reason, self.rejected_commands, self.arm_count,
            self.last_stop, self.latched, self.recovery_state, self.owner_alive, self.foreign_commands,
            self.refused_requests, self.resumes,
        )  # fmt: skip
