"""The visual servoing controller: stack of tasks, continuity, avoidance, stack controller.

Usage (one object, used identically by the in-process simulation loop and the
controller node; no I/O, no clock of its own: time comes with the inputs)::

    import numpy as np
    from controller.servo import ControlInputs, ServoConfig, ServoController
    from controller.smoothing import JointLimits

    limits = JointLimits.from_robot(robot)          # hal.robot.RobotModel (or any q/v/a/j limits)
    config = ServoConfig(variant="full", control_period=0.01, gain=0.5)
    controller = ServoController.for_features(config, limits, s_star)   # paper's 4 tasks

    while running:
        q, qdot = ...                               # joint state
        features = pipeline.process_image(...)      # .s (6,), .L (6, 6), .valid, .lost_reason
        out = controller.step(ControlInputs(stamp=t, q=q, qdot_measured=qdot,
                                            features=features,
                                            camera_jacobian=robot.camera_jacobian(q)))
        arm.write(out.qdot)                         # jerk-limited joint velocity to send
        for event in out.events:                    # push / remove / reinsert (hold / resume)
            log(event)
        # out.stack, out.tasks (errors, σ_min of J̃_i, C1, C2, score), out.cost, out.converged

What one :meth:`ServoController.step` does (sections 1-4 of METHOD.md):

1. evaluates the tasks of the stack (e_i, J_i) and solves the stack, eq. 6-8, with
   ė_i* = -λ_i e_i (:func:`controller.stack.solve_stack_gram`: the same result as the
   recursion :func:`controller.stack.solve_stack`, computed in task space when the stack
   is well conditioned);
2. adds the projected gradient -κ P_k g of the joint-limit cost (eq. 19, 37-38) in the
   variants with avoidance, and the continuity term of the last stack event at τ, in
   joint space: q̇(t) = q̇_new(t) + e^{-μ(t-τ)} (q̇(τ⁻) - q̇_new(τ)) (section 2);
3. smooths the result with Ruckig (jerk-limited, cut before the joint limits):
   that is ``out.qdot``, the velocity to send;
4. predicts q(t + Δt) = q + Δt q̇_sent (eq. 20) and, as the stack controller, decides at
   most one stack event, which takes effect from this stamp (continuously):

   - **remove** (variant "full"): V(q(t + Δt)) > ``removal_cost_threshold`` and rising
     (V(q(t + Δt)) > V(q)); the task removed has the largest combined score
     (:func:`controller.stack.removal_scores`);
   - **reinsert** (variant "full"): the last removed task goes back at its priority
     level when the danger has passed — V(q) <= ``reinsert_cost_threshold`` — the
     remaining stack has converged, ‖q̇_new‖ < ``reinsert_speed_threshold`` (while a
     band is widened: the stack's own motion, without the avoidance term), and a
     look-ahead of the law *with the task back*, q + H q̇_with (H =
     ``reinsert_horizon``), keeps V — counted on the joints and sides whose limit made
     the task leave — under the re-insertion threshold.  While that look-ahead fails,
     the avoidance band of the joint that caused the removal (the largest term of g)
     widens at ``band_growth_rate`` (up to ``max_rho``): the projected gradient moves
     the robot further from the limit along the free directions until putting the
     task back no longer drives into it.  If the task's level would then be nearly
     singular (σ_min of its J̃ < ``exchange_sigma``: it conflicts with the stack), it
     goes back *in exchange* for the stack task that blocks the least of the limit
     direction (largest C2 of eq. 23 against the removal's gradient): a "remove" event
     (reason "exchange with ...") and the "reinsert" event at the same stamp, with one
     continuity term; the exchanged task goes back by the plain rule.  Every task
     back, the band of ``rho`` applies again;
   - **push** (variants other than "classical"): the next task of the push order, when
     no task is removed and ‖q̇_new‖ < ``push_speed_threshold`` (every task of the stack
     is done as well as it can be).

   Each kind waits a minimum interval after the previous event (default 5/μ) so that
   the continuity transient has decayed before the next decision.

When the features are invalid (target lost) the command ramps to zero through the
smoother and the output says why (``holding``, ``hold_reason``, a "hold" event); when
they come back, a "resume" event restarts the law continuously from the current velocity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

import numpy as np

from controller.avoidance import JointLimitCost
from controller.exceptions import ConfigError, ShapeError, StackError
from controller.inputs import ControlInputs
from controller.smoothing import JointLimits, VelocitySmoother
from controller.stack import (
    DEFAULT_DAMPING_THRESHOLD,
    DEFAULT_RANK_TOLERANCE,
    REMOVAL_RULES,
    GramSolution,
    RemovalCriteria,
    compute_criteria,
    criteria_from_gram,
    solve_stack_gram,
)
from controller.tasks import (
    ALPHA_ROW,
    FeaturesUnavailable,
    FeatureTask,
    Task,
    _feature_arrays,
    classical_task,
    paper_tasks,
    wrap_half_turn,
)

__all__ = [
    "ControlInputs",
    "ControlOutput",
    "EventKind",
    "ServoConfig",
    "ServoController",
    "StackEvent",
    "TaskStatus",
    "Variant",
]


class Variant(str, Enum):
    """The four controllers of the paper's experiment (section 5)."""

    CLASSICAL = "classical"  #: every task in the stack from the start, no avoidance
    STACK = "stack"  #: tasks pushed one by one, no avoidance
    STACK_GRADIENT = "stack+gradient"  #: pushed one by one + projected gradient
    FULL = "full"  #: + stack controller: removal and re-insertion

    @property
    def pushes(self) -> bool:
        return self is not Variant.CLASSICAL

    @property
    def avoids(self) -> bool:
        return self in (Variant.STACK_GRADIENT, Variant.FULL)

    @property
    def removes(self) -> bool:
        return self is Variant.FULL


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
    ``predicted_cost`` V(q(t + Δt)) (eq. 20); ``criteria``: task name -> {"c1", "c2",
    "score"} of the tasks in the stack at the decision (empty if not computed).
    """

    stamp: float
    kind: EventKind
    task: str
    reason: str
    level: int = -1
    cost: float = 0.0
    predicted_cost: float = 0.0
    criteria: Mapping[str, Mapping[str, float]] = field(default_factory=dict)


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
    """Result of one :meth:`ServoController.step`.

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


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of :class:`ServoController` (units in brackets).

    - ``variant``: "classical", "stack", "stack+gradient" or "full" (:class:`Variant`).
    - ``control_period`` [s]: the period of :meth:`~ServoController.step` calls
      (Ruckig's step).
    - ``gain`` λ [1/s] and ``gains`` (task name -> λ): used by the task builders
      (:meth:`ServoController.for_features`).
    - ``continuity_rate`` μ [1/s] of the continuity term (default 10 × the largest λ).
    - ``avoidance_gain`` κ [rad/s]: q̇ += -κ P_k g (g is dimensionless).
    - ``rho``: fraction of each joint range where avoidance acts (eq. 37).
    - ``push_speed_threshold`` [rad/s, ‖q̇‖ over all joints]: push when the law is slower.
    - ``removal_cost_threshold`` [rad or m, units of V]: remove when V(q(t+Δt)) exceeds it
      (and rises).  One joint a fraction f of its range Δq past its avoidance threshold
      gives V = ½ f² Δq: the default 2e-3 is f ≈ 6 % for Δq = 1 (the band is ρ = 10 %);
      much lower values remove tasks while the projected gradient still copes.
    - ``prediction_horizon`` Δt [s] of eq. 20 (default ``control_period``).
    - ``reinsert_cost_threshold`` [units of V] (default ¼ of the removal threshold) and
      ``reinsert_speed_threshold`` [rad/s] (default the push threshold): the
      re-insertion rule.
    - ``min_event_interval`` [s]: minimum time between two stack events (default 5/μ).
    - ``removal_rule``: "sum" (default), "c1" or "c2" (:func:`controller.stack.removal_scores`);
      ``criterion_speed_scale`` v_ref [rad/s] of the "sum" rule (default the push
      threshold).
    - ``damping_threshold`` σ_d and ``rank_tolerance`` of the pseudo-inverse
      (:mod:`controller.stack`).
    - ``limit_margin`` [rad or m]: the smoother stops this far before a joint limit;
      ``synchronization``: Ruckig's ("time", "phase", "none").
    - ``continuity``: add the continuity term at stack events (section 2); False only
      to show the jumps it removes.
    - ``band_growth_rate`` [fraction of the joint range per s], ``max_rho``: while a
      removed task would drive back into the limit it left if re-inserted, the avoidance
      threshold of the joint that caused the removal moves inward at this rate (from
      ``rho`` up to ``max_rho``); 0 disables.  ``reinsert_horizon`` H [s]: the
      look-ahead q + H q̇_with of the re-insertion test.  ``exchange_sigma`` [units of
      J]: a task whose level would be nearly singular when re-inserted (σ_min of J̃
      below it) goes back in exchange for another task (module doc); 0 disables.
    """

    variant: Variant | str = Variant.FULL
    control_period: float = 0.01
    gain: float = 0.5
    gains: Mapping[str, float] = field(default_factory=dict)
    continuity_rate: float | None = None
    avoidance_gain: float = 1.0
    rho: float = 0.1
    push_speed_threshold: float = 0.01
    removal_cost_threshold: float = 2e-3
    prediction_horizon: float | None = None
    reinsert_cost_threshold: float | None = None
    reinsert_speed_threshold: float | None = None
    min_event_interval: float | None = None
    removal_rule: str = "sum"
    criterion_speed_scale: float | None = None
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE
    limit_margin: float = 0.0
    synchronization: str = "time"
    continuity: bool = True
    band_growth_rate: float = 0.02
    reinsert_horizon: float = 1.0
    max_rho: float = 0.45
    exchange_sigma: float = 0.05

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "variant", Variant(self.variant))
        except ValueError:
            raise ConfigError("variant", self.variant, f"one of {[v.value for v in Variant]}") from None
        positive = ("control_period", "gain", "push_speed_threshold", "removal_cost_threshold", "damping_threshold")
        for name in positive:
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, "must be positive and finite")
        optional_positive = (
            "continuity_rate",
            "prediction_horizon",
            "reinsert_cost_threshold",
            "reinsert_speed_threshold",
            "criterion_speed_scale",
        )
        for name in optional_positive:
            v = getattr(self, name)
            if v is not None and not (v > 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, "must be positive and finite (or None for the default)")
        if self.min_event_interval is not None and not (self.min_event_interval >= 0.0):
            raise ConfigError("min_event_interval", self.min_event_interval, "must be >= 0 [s]")
        if not (self.avoidance_gain >= 0.0 and math.isfinite(self.avoidance_gain)):
            raise ConfigError("avoidance_gain", self.avoidance_gain, "must be >= 0 and finite")
        if not 0.0 <= self.rho <= 0.5:
            raise ConfigError("rho", self.rho, "must lie in [0, 0.5]")
        if not (self.band_growth_rate >= 0.0 and math.isfinite(self.band_growth_rate)):
            raise ConfigError("band_growth_rate", self.band_growth_rate, "must be >= 0 and finite [1/s]")
        if not self.rho <= self.max_rho <= 0.5:
            raise ConfigError("max_rho", self.max_rho, "must lie in [rho, 0.5]")
        if not (self.exchange_sigma >= 0.0 and math.isfinite(self.exchange_sigma)):
            raise ConfigError("exchange_sigma", self.exchange_sigma, "must be >= 0 and finite")
        if not (self.reinsert_horizon >= 0.0 and math.isfinite(self.reinsert_horizon)):
            raise ConfigError("reinsert_horizon", self.reinsert_horizon, "must be >= 0 and finite [s]")
        if self.removal_rule not in REMOVAL_RULES:
            raise ConfigError("removal_rule", self.removal_rule, f"one of {REMOVAL_RULES}")
        for name, g in self.gains.items():
            if not (g > 0.0 and math.isfinite(g)):
                raise ConfigError(f"gains[{name!r}]", g, "must be positive and finite [1/s]")

    def resolved_continuity_rate(self, tasks: Sequence[Task]) -> float:
        """μ [1/s]: the configured one, else 10 × the largest task gain."""
        if self.continuity_rate is not None:
            return float(self.continuity_rate)
        return 10.0 * max((t.gain for t in tasks), default=self.gain)


@dataclass(slots=True)
class _Law:
    """The law at one stamp for one stack."""

    errors: list  # e_i (m_i,) per task
    jacobians: list  # J_i (m_i, n) per task
    qdot_new: np.ndarray  # stack + gradient, without the continuity term
    sigma_min: tuple
    rank: tuple
    solution: GramSolution | None = None  # None for an empty stack
    jacobian: np.ndarray | None = None  # stacked J (M, n)
    error: np.ndarray | None = None  # stacked e (M,)
    sizes: tuple = ()


class ServoController:
    """Stack-of-tasks visual servoing with a stack controller (module doc).

    ``config``: :class:`ServoConfig`; ``limits``: :class:`~controller.smoothing.JointLimits`
    of the n joints; ``tasks``: the tasks in push (= priority) order.  Build the paper's
    controllers with :meth:`for_features`.
    """

    def __init__(self, config: ServoConfig, limits: JointLimits, tasks: Sequence[Task]) -> None:
        if not tasks:
            raise ConfigError("tasks", tasks, "at least one task is needed")
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            raise ConfigError("tasks", names, "task names must be unique")
        self.config = config
        self.limits = limits
        self.n = limits.n
        self.tasks: tuple[Task, ...] = tuple(tasks)
        self._priority = {t.name: i for i, t in enumerate(self.tasks)}
        self._has_feature_tasks = any(isinstance(t, FeatureTask) for t in self.tasks)
        self._no_transient = np.zeros(self.n)
        self._no_transient.flags.writeable = False
        self.mu = config.resolved_continuity_rate(self.tasks)
        self.horizon = config.prediction_horizon or config.control_period
        self.min_interval = 5.0 / self.mu if config.min_event_interval is None else config.min_event_interval
        self.reinsert_cost = config.reinsert_cost_threshold or 0.25 * config.removal_cost_threshold
        self.reinsert_speed = config.reinsert_speed_threshold or config.push_speed_threshold
        self.speed_scale = config.criterion_speed_scale or config.push_speed_threshold
        #: while a band grows, the re-insertion look-ahead runs every 10 cycles (0.1 s at 100 Hz)
        self._check_period = 10.0 * config.control_period
        self.cost = JointLimitCost(limits.q_min, limits.q_max, config.rho)
        self.smoother = VelocitySmoother(
            limits, config.control_period, margin=config.limit_margin, synchronization=config.synchronization
        )
        self._requests: list[tuple[EventKind, str | None, str]] = []
        #: every event since the start (or the last reset), in order.
        self.events: list[StackEvent] = []
        self.reset()

    # ------------------------------------------------------------------ building
    @classmethod
    def for_features(
        cls, config: ServoConfig, limits: JointLimits, s_star: Sequence[float]
    ) -> "ServoController":
        """The paper's controller for desired features ``s_star`` (6,): one six-row task
        for the "classical" variant, else the four tasks centre, alpha, area,
        third_order (gains from ``config.gain``/``config.gains``)."""
        if Variant(config.variant) is Variant.CLASSICAL:
            tasks = [classical_task(s_star, config.gains.get("all_features", config.gain))]
        else:
            tasks = paper_tasks(s_star, config.gain, dict(config.gains))
        return cls(config, limits, tasks)

    def reset(self) -> None:
        """Forget the stack and the history; the next step starts afresh."""
        self._stack: list[Task] = []
        self._removed: list[Task] = []
        self._pending: list[Task] = list(self.tasks)
        self._stack_changed()
        self._offset: np.ndarray | None = None
        # Stack controller state while tasks are out (variant full, see _reinsertion):
        # the direction of the cost gradient that made each task leave (unit, (n,)),
        # whether a task left by exchange, and the avoidance band of the joints that
        # caused the first removal, widened while re-inserting would drive back.
        self._removal_direction: dict[str, np.ndarray] = {}
        self._exchanged: set[str] = set()
        self._band_rho: np.ndarray | None = None  # per joint, (n,)
        self._band_joints: np.ndarray | None = None  # bool (n,): joints whose band grows
        self._band_growing = False
        self._q = np.zeros(self.n)
        self._g_cost = np.zeros(self.n)
        self._last_stamp: float | None = None
        self._last_check = -math.inf
        self._tau = 0.0
        self._last_event = -math.inf
        self._last_law = np.zeros(self.n)
        self._started = False
        self._holding = False
        self._hold_reason: str | None = None
        self._requests.clear()
        self.events = []

    # ------------------------------------------------------------------ queries
    @property
    def stack(self) -> tuple[str, ...]:
        """Names of the tasks in the stack, in priority order."""
        return self._names[0]

    @property
    def removed(self) -> tuple[str, ...]:
        """Names of the tasks removed by the stack controller (last removed last)."""
        return self._names[1]

    @property
    def pending(self) -> tuple[str, ...]:
        """Names of the tasks not pushed yet, in push order."""
        return self._names[2]

    def _stack_changed(self) -> None:
        self._names = (
            tuple(t.name for t in self._stack),
            tuple(t.name for t in self._removed),
            tuple(t.name for t in self._pending),
        )
        self._gains = [t.gain for t in self._stack]
        sizes = [t.dim for t in self._stack]
        self._row_gains = np.repeat(self._gains, sizes) if self._stack else np.zeros(0)
        # When every task of the stack is a FeatureTask, the stacked e and J are one
        # gather from the features (see _law): rows, s* rows, α positions, slices.
        self._feature_stack = None
        if self._stack and all(isinstance(t, FeatureTask) for t in self._stack):
            rows = [r for t in self._stack for r in t.rows]
            s_star = np.concatenate([t.s_star[list(t.rows)] for t in self._stack])
            alpha = [k for k, r in enumerate(rows) if r == ALPHA_ROW]
            bounds, start = [], 0
            for m in sizes:
                bounds.append(slice(start, start + m))
                start += m
            self._feature_stack = (rows, s_star, alpha, bounds, tuple(sizes))

    # ------------------------------------------------------------------ operator requests
    def request_push(self, name: str | None = None) -> None:
        """Push task ``name`` (default: the next pending one) at the next step.

        Raises StackError if there is no such pending task now."""
        if name is None:
            if not self._pending:
                raise StackError("<next>", "no pending task to push")
        elif name not in self.pending:
            raise StackError(name, "not pending (in the stack, removed, or unknown)")
        self._requests.append((EventKind.PUSH, name, "requested"))

    def request_remove(self, name: str) -> None:
        """Remove task ``name`` (any level) from the stack at the next step."""
        if name not in self.stack:
            raise StackError(name, "cannot remove: not in the stack")
        self._requests.append((EventKind.REMOVE, name, "requested"))

    def request_reinsert(self, name: str) -> None:
        """Put removed task ``name`` back at its priority level at the next step."""
        if name not in self.removed:
            raise StackError(name, "cannot reinsert: not removed")
        self._requests.append((EventKind.REINSERT, name, "requested"))

    # ------------------------------------------------------------------ the cycle
    def step(self, inputs: ControlInputs) -> ControlOutput:
        """One control cycle (module doc). Raises ShapeError only for a q of wrong shape;
        unusable features or non-finite values make the controller hold (ramp to zero)."""
        t = float(inputs.stamp)
        q = np.asarray(inputs.q, dtype=float)
        if q.shape != (self.n,):
            raise ShapeError("inputs.q", f"({self.n},)", q.shape)
        if not self._started:
            self._start(inputs)
        if not math.isfinite(float(q.sum()) + t):
            return self._hold(t, None, "non-finite joint positions or stamp")
        cost, g = self.cost(q)
        self._q, self._g_cost = q, g
        self._grow_band(t)
        g = self._law_gradient(q, g)  # g, or that of the widened band while a task is out
        try:
            shared = self._shared_features(inputs)
            law = self._law(self._stack, inputs, shared, g)
        except FeaturesUnavailable as exc:
            return self._hold(t, q, exc.reason)
        events: list[StackEvent] = []
        if self._holding:
            self._holding = False
            self._hold_reason = None
            self._set_offset(t, self.smoother.velocity, law.qdot_new)
            events.append(self._record(StackEvent(t, EventKind.RESUME, "", "features available again", cost=cost)))
        qdot_law = self._with_transient(t, law.qdot_new)
        transient = qdot_law - law.qdot_new if self._offset is not None else self._no_transient
        criteria = self._criteria(law, g)
        qdot = self.smoother.step(qdot_law, q)
        q_pred = q + self.horizon * qdot
        cost_pred = self.cost.value(q_pred)
        statuses = self._statuses(law, criteria)
        speed = math.sqrt(float(law.qdot_new @ law.qdot_new))
        self._decide(t, inputs, shared, g, law, qdot_law, cost, cost_pred, criteria, events, speed)
        self._last_law = qdot_law
        # a law with no task (the first cycle, before the initial pushes apply) has q̇_new = 0
        # but has converged to nothing: convergence needs the stack this law was made of
        converged = bool(statuses) and not self._pending and not self._removed and speed < self.config.push_speed_threshold
        return ControlOutput(
            stamp=t,
            qdot=qdot.copy(),
            qdot_law=qdot_law,
            stack=self.stack,
            removed=self.removed,
            pending=self.pending,
            tasks=statuses,
            events=tuple(events),
            cost=cost,
            predicted_cost=cost_pred,
            gradient_norm=math.sqrt(float(g @ g)),
            holding=False,
            hold_reason=None,
            converged=converged,
            cut=self._cut_joints(),
            transient=transient,
        )

    # ------------------------------------------------------------------ internals
    def _start(self, inputs: ControlInputs) -> None:
        self._started = True
        v0 = inputs.qdot_measured
        if v0 is not None:
            v0 = np.asarray(v0, dtype=float)
            if v0.shape != (self.n,) or not np.all(np.isfinite(v0)):
                v0 = None
        self.smoother.reset(v0)
        self._last_law = self.smoother.velocity.copy()
        # The initial pushes are requests of the first step (continuous from q̇ measured).
        count = 1 if self.config.variant.pushes else len(self.tasks)
        self._requests[:0] = [(EventKind.PUSH, None, "start")] * count

    def _shared_features(self, inputs: ControlInputs):
        """(s, L @ camera_jacobian) once per cycle for the feature tasks (or None)."""
        if not self._has_feature_tasks:
            return None
        s, lmat, jc = _feature_arrays(inputs)
        if jc.shape[1] != self.n:
            raise FeaturesUnavailable(f"camera_jacobian has {jc.shape[1]} columns for {self.n} joints")
        fj = lmat @ jc
        if not math.isfinite(float(s.sum()) + float(fj.sum())):
            raise FeaturesUnavailable("non-finite features, interaction matrix or camera Jacobian")
        return s, fj

    def _evaluate(self, task: Task, inputs: ControlInputs, shared) -> tuple[np.ndarray, np.ndarray]:
        if shared is not None and isinstance(task, FeatureTask):
            e, j = task.error_and_jacobian(*shared)
        else:
            e, j = task.evaluate(inputs)
            e = np.asarray(e, dtype=float).reshape(-1)
            j = np.asarray(j, dtype=float).reshape(e.shape[0], -1)
            if j.shape[1] != self.n:
                raise ShapeError(f"task {task.name} Jacobian", f"({e.shape[0]}, {self.n})", j.shape)
            if not math.isfinite(float(e.sum()) + float(j.sum())):
                raise FeaturesUnavailable(f"non-finite error or Jacobian in task {task.name!r}")
        return e, j

    def _law(self, stack: Sequence[Task], inputs, shared, g, cache: dict | None = None) -> _Law:
        if stack is self._stack and self._feature_stack is not None and shared is not None:
            return self._feature_law(shared, g)
        errors, jacobians = [], []
        for task in stack:
            if cache is not None and task.name in cache:
                e, j = cache[task.name]
            else:
                e, j = self._evaluate(task, inputs, shared)
            errors.append(e)
            jacobians.append(j)
        cfg = self.config
        avoid = cfg.variant.avoids and cfg.avoidance_gain > 0.0
        if not stack:
            qdot = -cfg.avoidance_gain * g if avoid else np.zeros(self.n)
            return _Law(errors, jacobians, qdot, (), ())
        sizes = tuple(e.shape[0] for e in errors)
        jac = np.concatenate(jacobians) if len(jacobians) > 1 else jacobians[0]
        err = np.concatenate(errors) if len(errors) > 1 else errors[0]
        if stack is self._stack and self._row_gains.shape[0] == err.shape[0]:
            gains = self._row_gains
        else:
            gains = np.repeat([t.gain for t in stack], sizes)
        sol = solve_stack_gram(
            jac,
            sizes,
            -gains * err,
            g,
            damping_threshold=cfg.damping_threshold,
            rank_tolerance=cfg.rank_tolerance,
        )
        qdot = sol.qdot - cfg.avoidance_gain * sol.projected_gradient if avoid else sol.qdot
        return _Law(errors, jacobians, qdot, sol.sigma_min, sol.rank, sol, jac, err, sizes)

    def _feature_law(self, shared, g) -> _Law:
        """_law for a stack of FeatureTasks: one gather of the stacked e and J."""
        s, fj = shared
        rows, s_star, alpha, bounds, sizes = self._feature_stack
        err = s[rows] - s_star
        for k in alpha:
            err[k] = wrap_half_turn(float(err[k]))
        jac = fj[rows]
        cfg = self.config
        sol = solve_stack_gram(
            jac,
            sizes,
            -self._row_gains * err,
            g,
            damping_threshold=cfg.damping_threshold,
            rank_tolerance=cfg.rank_tolerance,
        )
        if cfg.variant.avoids and cfg.avoidance_gain > 0.0:
            qdot = sol.qdot - cfg.avoidance_gain * sol.projected_gradient
        else:
            qdot = sol.qdot
        errors = [err[b] for b in bounds]
        jacobians = [jac[b] for b in bounds]
        return _Law(errors, jacobians, qdot, sol.sigma_min, sol.rank, sol, jac, err, sizes)

    def _with_transient(self, t: float, qdot_new: np.ndarray) -> np.ndarray:
        if self._offset is None:
            return qdot_new
        decay = math.exp(-self.mu * max(t - self._tau, 0.0))
        if decay < 1e-12:
            self._offset = None
            return qdot_new
        return qdot_new + decay * self._offset

    def _set_offset(self, t: float, qdot_before: np.ndarray, qdot_new: np.ndarray) -> None:
        """Continuity at a stack event at τ = t: q̇(τ⁻) - q̇_new(τ) decays at rate μ."""
        if not self.config.continuity:
            self._offset = None
            return
        self._offset = np.asarray(qdot_before, dtype=float) - qdot_new
        self._tau = t

    def _criteria(self, law: _Law, g: np.ndarray) -> RemovalCriteria | None:
        if law.solution is None:
            return None
        cfg = self.config
        return criteria_from_gram(
            law.jacobian,
            law.sizes,
            law.error,
            g,
            self._gains,
            law.solution.gram,
            law.solution.jg,
            speed_scale=self.speed_scale,
            rule=cfg.removal_rule,
            damping_threshold=cfg.damping_threshold,
            rank_tolerance=cfg.rank_tolerance,
        )

    def _statuses(self, law: _Law, crit: RemovalCriteria | None) -> tuple[TaskStatus, ...]:
        out = []
        for i, task in enumerate(self._stack):
            c1, c2, score = (float(crit.c1[i]), float(crit.c2[i]), float(crit.score[i])) if crit else (0.0, 0.0, 0.0)
            out.append(TaskStatus(task.name, law.errors[i], law.sigma_min[i], law.rank[i], c1, c2, score))
        return tuple(out)

    def _criteria_map(self, crit: RemovalCriteria | None, names: Sequence[str]) -> dict[str, dict[str, float]]:
        """Task name -> {"c1", "c2", "score"} for the tasks ``names`` the criteria were computed on."""
        if crit is None:
            return {}
        return {
            name: {"c1": float(crit.c1[i]), "c2": float(crit.c2[i]), "score": float(crit.score[i])}
            for i, name in enumerate(names)
        }

    def _cut_joints(self) -> tuple[int, ...]:
        return self.smoother.cut_joints

    def _record(self, event: StackEvent) -> StackEvent:
        self.events.append(event)
        return event

    def _decide(self, t, inputs, shared, g, law, qdot_law, cost, cost_pred, crit, events, speed) -> None:
        """Operator requests, then at most one automatic stack event (module doc).

        A task entering the stack is evaluated before the stack changes; if it cannot be
        evaluated now (FeaturesUnavailable) the change waits for a later cycle."""
        cfg = self.config
        stack_before = self.stack
        crit_map = self._criteria_map(crit, stack_before)
        # (e, J) of every task the new law needs: those of this cycle's law, plus entrants.
        cache = {name: (law.errors[i], law.jacobians[i]) for i, name in enumerate(stack_before)}
        changed = False
        while self._requests:
            kind, name, reason = self._requests[0]
            task = self._resolve_request(kind, name)
            if task is not None and not self._prepare(kind, task, inputs, shared, cache):
                break  # retried at the next cycle
            self._requests.pop(0)
            if task is None:  # the state changed since the request: nothing to do
                continue
            level = self._level(task, kind)
            self._apply(kind, task)
            events.append(self._record(StackEvent(t, kind, task.name, reason, level, cost, cost_pred, crit_map)))
            changed = True
        if not changed and self._band_growing and self._removed and t - self._last_check >= self._check_period - 1e-12:
            # while the band grows, the look-ahead every few cycles (it stops the growth)
            self._direction_check(inputs, shared, cache)
        if not changed:
            waited = t - self._last_event >= self.min_interval - 1e-12
            kind = task = None
            reason = ""
            if (
                cfg.variant.removes
                and self._stack
                and waited
                and cost_pred > cfg.removal_cost_threshold
                and cost_pred > cost
                and crit is not None
            ):
                kind, task = EventKind.REMOVE, self._stack[crit.culprit()]
                reason = (
                    f"V(q+Δt·q̇)={cost_pred:.4g} > threshold {cfg.removal_cost_threshold:.4g} and rising "
                    f"(V(q)={cost:.4g}); largest {cfg.removal_rule} score"
                )
            elif (
                cfg.variant.removes
                and self._removed
                and waited
                and cost <= self.reinsert_cost
                and (remaining := self._stack_speed(law) if self._band_rho is not None else speed) < self.reinsert_speed
            ):
                found = self._reinsertion(inputs, shared, cache)
                if found is None:
                    return
                task, partner, detail = found
                kind = EventKind.REINSERT
                reason = (
                    f"danger passed: V(q)={cost:.4g} <= {self.reinsert_cost:.4g} and "
                    f"‖q̇‖={remaining:.4g} < {self.reinsert_speed:.4g}; {detail}"
                )
                if partner is not None:  # exchange: the partner leaves, the task goes back
                    level = self._level(partner, EventKind.REMOVE)
                    self._apply(EventKind.REMOVE, partner)
                    # the partner goes back by the plain rule (its removal is not the limit's)
                    self._removal_direction.pop(partner.name, None)
                    self._band_growing = False
                    events.append(self._record(StackEvent(
                        t, EventKind.REMOVE, partner.name, f"exchange with {task.name}: {detail}",
                        level, cost, cost_pred, crit_map)))
            elif cfg.variant.pushes and self._pending and not self._removed and waited and speed < cfg.push_speed_threshold:
                kind, task = EventKind.PUSH, self._pending[0]
                reason = f"‖q̇‖={speed:.4g} < push threshold {cfg.push_speed_threshold:.4g}"
            if kind is None or not self._prepare(kind, task, inputs, shared, cache):
                return
            level = self._level(task, kind)
            self._apply(kind, task)
            events.append(self._record(StackEvent(t, kind, task.name, reason, level, cost, cost_pred, crit_map)))
        # Continuity: the law of the new stack at τ = t, offset from the law just used.
        new_law = self._law(self._stack, inputs, shared, self._law_gradient(self._q, self._g_cost), cache)
        self._set_offset(t, qdot_law, new_law.qdot_new)
        self._last_event = t

    def _prepare(self, kind: EventKind, task: Task, inputs, shared, cache: dict) -> bool:
        """Evaluate a task about to enter the stack into ``cache``; False if impossible now."""
        if kind is EventKind.REMOVE or task.name in cache:
            return True
        try:
            cache[task.name] = self._evaluate(task, inputs, shared)
        except FeaturesUnavailable:
            return False
        return True

    def _resolve_request(self, kind: EventKind, name: str | None) -> Task | None:
        if kind is EventKind.PUSH:
            pool = self._pending
            if name is None:
                return pool[0] if pool else None
        else:
            pool = self._stack if kind is EventKind.REMOVE else self._removed
        return next((task for task in pool if task.name == name), None)

    def _level(self, task: Task, kind: EventKind) -> int:
        if kind is EventKind.REMOVE:
            return self._stack.index(task)
        return self._insertion_index(task)

    def _insertion_index(self, task: Task) -> int:
        p = self._priority[task.name]
        for i, other in enumerate(self._stack):
            if self._priority[other.name] > p:
                return i
        return len(self._stack)

    def _law_gradient(self, q: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The avoidance gradient of the law: g of eq. 38, or while a task is out that of
        the band of ``_band_rho`` (the same g until the band has grown)."""
        if self._band_rho is None or not self._band_growing and not np.any(self._band_rho != self.config.rho):
            return g
        c = self.cost
        lower = c.q_min + self._band_rho * c.width
        upper = c.q_max - self._band_rho * c.width
        return (np.minimum(q - lower, 0.0) + np.maximum(q - upper, 0.0)) * c.inv_width

    def _grow_band(self, t: float) -> None:
        """Widen the band of the joints that caused the removal while re-inserting the
        task would drive them back (``band_growth_rate``, up to ``max_rho``)."""
        last, self._last_stamp = self._last_stamp, t
        if not (self._band_growing and self._removed and self._band_rho is not None and last is not None):
            return
        cfg = self.config
        step = cfg.band_growth_rate * max(t - last, 0.0)
        self._band_rho = np.where(self._band_joints, np.minimum(self._band_rho + step, cfg.max_rho), self._band_rho)

    @staticmethod
    def _stack_speed(law: _Law) -> float:
        """‖q̇‖ of the stack alone (without the avoidance term): the remaining tasks' own motion."""
        if law.solution is None:
            return 0.0
        v = law.solution.qdot
        return math.sqrt(float(v @ v))

    def _direction_check(self, inputs, shared, cache: dict):
        """Test 1 of :meth:`_reinsertion` for the last removed task: None if the law with
        it back would drive into the limit it left (the band then grows, until it does
        not) or the task cannot be evaluated now, else (V ahead, stack_with, level,
        law_with).  Run every cycle while the band grows, so that it stops growing as
        soon as the look-ahead passes."""
        cfg = self.config
        task = self._removed[-1]
        direction = self._removal_direction.get(task.name)
        if direction is None or not self._prepare(EventKind.REINSERT, task, inputs, shared, cache):
            return None
        stack_with = list(self._stack)
        level = self._insertion_index(task)
        stack_with.insert(level, task)
        g_after = self._g_cost if len(self._removed) == 1 else self._law_gradient(self._q, self._g_cost)
        law_with = self._law(stack_with, inputs, shared, g_after, cache)
        self._last_check = self._last_stamp if self._last_stamp is not None else 0.0
        # V of eq. 37 restricted to the joints and sides that made the task leave, at the
        # look-ahead q + H q̇_with
        q_ahead = self._q + cfg.reinsert_horizon * law_with.qdot_new
        c = self.cost
        over = np.where(direction > 0.0, np.maximum(q_ahead - c.upper, 0.0), 0.0) + np.where(
            direction < 0.0, np.minimum(q_ahead - c.lower, 0.0), 0.0)
        climb = 0.5 * float(over @ (over * c.inv_width))
        if climb > self.reinsert_cost:
            self._band_growing = cfg.band_growth_rate > 0.0 and self._band_rho is not None
            return None
        self._band_growing = False
        return climb, stack_with, level, law_with

    def _reinsertion(self, inputs, shared, cache: dict):
        """The re-insertion test of the last removed task (the remaining stack has
        converged and V(q) is low; module doc): ``None`` (not now) or
        ``(task, partner, detail)``, ``partner`` the task to exchange it with (or None).

        1. *Look-ahead*: the law with the task back, q̇_with, must not drive back into
           the limit that made it leave: V at q + H q̇_with, counted on the joints and
           sides of ĝ_removal (the unit cost gradient at the removal), stays <= the
           re-insertion threshold.  Otherwise the band of the joint that caused the
           removal widens (``band_growth_rate``): the projected gradient moves the robot
           further from the limit, along the free directions, until it does not.
        2. *Exchange*: if the task's level would then be near an algorithmic singularity
           (σ_min of its J̃ < ``exchange_sigma``: it conflicts with the stack), it goes
           back in exchange for the stack task that blocks the least of the limit
           direction (largest C2 = ‖(I − J_k⁺ J_k) ĝ_removal‖, eq. 23): the freedom given
           to the re-inserted task does not reopen the way into the limit.
        """
        cfg = self.config
        task = self._removed[-1]
        if self._removal_direction.get(task.name) is None:
            return task, None, "no limit direction to check"
        check = self._direction_check(inputs, shared, cache)
        if check is None:
            return None
        climb, stack_with, level, law_with = check
        direction = self._removal_direction[task.name]
        detail = (
            f"look-ahead with it back: V(q+{cfg.reinsert_horizon:g}s·q̇_with) towards the limit it left "
            f"= {climb:.3g} <= {self.reinsert_cost:.3g}"
        )
        sigma = law_with.sigma_min[level]
        if sigma >= cfg.exchange_sigma or task.name in self._exchanged or len(stack_with) < 2:
            return task, None, detail
        others = [i for i in range(len(stack_with)) if i != level]
        crit = compute_criteria(
            [law_with.jacobians[i] for i in others],
            [law_with.errors[i] for i in others],
            direction,
            [stack_with[i].gain for i in others],
            speed_scale=self.speed_scale,
            damping_threshold=cfg.damping_threshold,
            rank_tolerance=cfg.rank_tolerance,
        )
        k = int(np.argmax(crit.c2))
        partner = stack_with[others[k]]
        self._exchanged.add(partner.name)
        detail += (
            f"; σ_min(J̃_{task.name})={sigma:.3g} < {cfg.exchange_sigma:.3g}: exchanged with "
            f"{partner.name}, the task blocking the least of the limit direction (C2={float(crit.c2[k]):.3g})"
        )
        return task, partner, detail

    def _apply(self, kind: EventKind, task: Task) -> None:
        if kind is EventKind.REMOVE:
            g = self._g_cost
            gn = math.sqrt(float(g @ g))
            if gn > 0.0 and self.config.variant.removes:
                self._removal_direction[task.name] = g / gn
                if self._band_rho is None:
                    self._band_rho = np.full(self.n, self.config.rho)
                    # the joint that triggered the removal: the largest term of g
                    self._band_joints = np.abs(g) == np.max(np.abs(g))
                # until the law with it back no longer climbs (checked every cycle)
                self._band_growing = self.config.band_growth_rate > 0.0
            self._stack.remove(task)
            self._removed.append(task)
        else:
            if task in self._pending:
                self._pending.remove(task)
            if task in self._removed:
                self._removed.remove(task)
                self._removal_direction.pop(task.name, None)
                self._exchanged.discard(task.name)
                if not self._removed:  # every task back: the band of the paper again
                    self._band_rho = self._band_joints = None
                    self._band_growing = False
            self._stack.insert(self._insertion_index(task), task)
        self._stack_changed()

    def _hold(self, t: float, q: np.ndarray | None, reason: str) -> ControlOutput:
        """Target lost / unusable input: ramp the command to zero and say why."""
        events: list[StackEvent] = []
        if not self._holding or reason != self._hold_reason:
            events.append(self._record(StackEvent(t, EventKind.HOLD, "", reason)))
        self._holding = True
        self._hold_reason = reason
        self._offset = None
        zeros = np.zeros(self.n)
        qdot = self.smoother.step(zeros, q)
        self._last_law = qdot.copy()
        cost = pred = gnorm = 0.0
        if q is not None:
            cost, g = self.cost(q)
            gnorm = math.sqrt(float(g @ g))
            pred = self.cost.value(q + self.horizon * qdot)
        return ControlOutput(
            stamp=t,
            qdot=qdot.copy(),
            qdot_law=zeros,
            stack=self.stack,
            removed=self.removed,
            pending=self.pending,
            tasks=(),
            events=tuple(events),
            cost=cost,
            predicted_cost=pred,
            gradient_norm=gnorm,
            holding=True,
            hold_reason=reason,
            converged=False,
            cut=self._cut_joints(),
            transient=zeros,
        )
