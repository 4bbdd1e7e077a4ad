"""What the controller reports: its events (:class:`StackEvent`), the status of each task
(:class:`TaskStatus`) and the result of one cycle (:class:`ControlOutput`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, NamedTuple

import numpy as np


class EventKind(str, Enum):
    """Kinds of :class:`StackEvent`; push/remove/reinsert are stack events (section 2)."""

    PUSH = "push"
    REMOVE = "remove"
    REINSERT = "reinsert"
    HOLD = "hold"  #: features lost: command ramps to zero (not a stack change)
    RESUME = "resume"  #: features back: the law restarts continuously

    @property
    def is_stack_event(self) -> bool:
        return self in (EventKind.PUSH, EventKind.REMOVE, EventKind.REINSERT)


@dataclass(frozen=True)
class StackEvent:
    """One decision of the controller.

    ``stamp`` [s]; ``kind``; ``task`` name ("" for hold/resume); ``level`` the task's
    index in the stack (after a push/reinsert, before a removal; -1 for hold/resume);
    ``reason`` in words with the values compared; ``cost`` V(q) and
    ``predicted_cost`` V(q(t + Δt)) (eq. 20) [units of V]; ``criteria``: task name ->
    {"c1", "c2", "score"} of the tasks in the stack at the decision (empty if not computed).
    """

    stamp: float
    kind: EventKind
    task: str
    reason: str
    level: int = -1
    cost: float = 0.0
    predicted_cost: float = 0.0
    criteria: Mapping[str, Mapping[str, float]] = field(default_factory=dict)

    def as_record(self) -> dict[str, Any]:
        """The event as plain JSON-able data: ``time_s`` (the stamp [s], to the µs),
        ``kind`` (its value), ``task``, ``level``, ``reason``, ``cost``,
        ``predicted_cost``, ``criteria`` (the one record format of logs, status
        messages and experiment results)."""
        return {
            "time_s": round(float(self.stamp), 6),
            "kind": self.kind.value,
            "task": self.task,
            "level": int(self.level),
            "reason": self.reason,
            "cost": float(self.cost),
            "predicted_cost": float(self.predicted_cost),
            "criteria": {name: {k: float(v) for k, v in values.items()} for name, values in self.criteria.items()},
        }

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> StackEvent:
        """The event of an :meth:`as_record` dictionary (other keys are ignored)."""
        return cls(
            stamp=float(record["time_s"]),
            kind=EventKind(record["kind"]),
            task=str(record["task"]),
            reason=str(record["reason"]),
            level=int(record.get("level", -1)),
            cost=float(record.get("cost", 0.0)),
            predicted_cost=float(record.get("predicted_cost", 0.0)),
            criteria={name: dict(values) for name, values in record.get("criteria", {}).items()},
        )


class TaskStatus(NamedTuple):
    """A task of the stack at this cycle: ``error`` e_i (m,), ``sigma_min`` the smallest
    singular value of J̃_i = J_i P_{i-1} and ``rank`` its numerical rank, ``c1``/``c2``
    the removal criteria (eq. 22, 23) and ``score`` the combined one."""

    name: str
    error: np.ndarray
    sigma_min: float
    rank: int
    c1: float
    c2: float
    score: float


class ControlOutput(NamedTuple):
    """Result of one :meth:`controller.servo.ServoController.step`.

    - ``qdot`` (n,): the jerk-limited joint velocity to send [rad/s or m/s];
    - ``qdot_law`` (n,): the control law before smoothing (stack + gradient +
      continuity; zeros while holding);
    - ``stack``: task names in priority order in force after this cycle's events;
      ``removed``: tasks taken out by the stack controller; ``pending``: not yet pushed;
    - ``tasks``: a :class:`TaskStatus` per task used by this cycle's law;
    - ``events``: the events decided at this cycle;
    - ``cost`` V(q), ``predicted_cost`` V(q + Δt q̇_sent), ``gradient_norm`` ‖g‖;
    - ``holding`` / ``hold_reason``: the target is lost and the command ramps to zero;
    - ``converged``: every task is in the stack (and this cycle's law was made of them),
      none removed, ‖q̇_new‖ under the push threshold;
    - ``cut``: joints whose velocity was cut before a joint limit;
    - ``transient`` (n,): the continuity term e^{-μ(t-τ)} (q̇(τ⁻) - q̇_new(τ)) included in
      ``qdot_law`` (zeros when none is active).
    """

    stamp: float
    qdot: np.ndarray
    qdot_law: np.ndarray
    stack: tuple[str, ...]
    removed: tuple[str, ...]
    pending: tuple[str, ...]
    tasks: tuple[TaskStatus, ...]
    events: tuple[StackEvent, ...]
    cost: float
    predicted_cost: float
    gradient_norm: float
    holding: bool
    hold_reason: str | None
    converged: bool
    cut: tuple[int, ...] = ()
    transient: np.ndarray | None = None

    @property
    def stack_events(self) -> tuple[StackEvent, ...]:
        """The push / remove / reinsert events of this cycle."""
        return tuple(e for e in self.events if e.kind.is_stack_event)

    @property
    def errors(self) -> dict[str, np.ndarray]:
        """Task name -> error e_i of this cycle."""
        return {t.name: t.error for t in self.tasks}
