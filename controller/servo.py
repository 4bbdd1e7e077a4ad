"""The visual servoing controller: stack of tasks, continuity, avoidance, stack controller.

Usage (one object, used identically by the in-process simulation loop and the
controller node; no I/O, no clock of its own: time comes with the inputs)::

    from controller.servo import ControlInputs, ServoConfig, ServoController
    from hal.arm.limits import JointLimits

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
            log(event.as_record())
        # out.stack, out.tasks (errors, σ_min of J̃_i, C1, C2, score), out.cost, out.converged

:class:`ServoController` composes one object per concern:

- :class:`controller.task_stack.TaskStack`: the tasks in the stack, removed, pending;
- :func:`controller.law.solve_stack` / :func:`controller.law.removal_criteria`: the
  stack law (eq. 6-8, ė_i* = -λ_i e_i) and the criteria (eq. 21-27);
- :class:`controller.avoidance.JointLimitCost`: V and g of eq. 37-38; the law adds
  -κ P_k g (eq. 19) in the variants with avoidance;
- :class:`controller.continuity.ContinuityTerm`: q̇(t) = q̇_new(t) + e^{-μ(t-τ)}
  (q̇(τ⁻) - q̇_new(τ)) after the last stack event at τ (section 2);
- :class:`controller.smoothing.VelocitySmoother`: Ruckig (jerk-limited, cut before the
  joint limits): that is ``out.qdot``, the velocity to send;
- :class:`controller.supervisor.Supervisor`: from a snapshot of the cycle (V(q), the
  prediction V(q + Δt q̇_sent) of eq. 20, the speeds, the criteria, the stack), at most
  one stack event per cycle — push, remove, re-insert (with the look-ahead, the band
  growth and the exchange), the minimum interval — and hold/resume when the features
  are lost; each rule can be switched off (``ServoConfig.rules``).

A stack event takes effect from its stamp, continuously.  Operator requests
(:meth:`ServoController.request_push` / ``request_remove`` / ``request_reinsert``) act at
the next step, before (and instead of) the supervisor's decision.  When the features are
invalid (target lost) the command ramps to zero through the smoother and the output says
why (``holding``, ``hold_reason``, a "hold" event); when they come back, a "resume" event
restarts the law continuously from the current velocity.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import numpy as np

from controller.alpha_branch import AlphaBranch
from controller.avoidance import JointLimitCost, cancelling_gain
from controller.config import ServoConfig, Variant
from controller.continuity import ContinuityTerm
from controller.cycle import AvoidanceReadout, Cycle, Law
from controller.events import ControlOutput, EventKind, StackEvent, TaskStatus
from controller.exceptions import NonFiniteInput, ShapeError, StackError
from controller.hqp import HierarchicalQP, HQPFailure, damper_bounds
from controller.inputs import ControlInputs
from controller.law import RemovalCriteria, removal_criteria, solve_stack
from controller.smoothing import VelocitySmoother
from controller.supervisor import (
    PAPER_RULES,
    RULE_NAMES,
    Action,
    Decision,
    Probe,
    Snapshot,
    Supervisor,
)
from controller.task_stack import TaskStack
from controller.tasks import (
    ALPHA_INDEX,
    FeaturesUnavailable,
    FeatureTask,
    StackedTasks,
    Task,
    classical_task,
    feature_arrays,
    paper_tasks,
)
from hal.arm.limits import JointLimits
from vision.features import wrap_alpha

__all__ = [
    "PAPER_RULES", "RULE_NAMES", "AvoidanceReadout", "ControlInputs", "ControlOutput", "EventKind", "ServoConfig",
    "ServoController", "StackEvent", "TaskStatus", "Variant",
]  # fmt: skip


#: (depth, joint) of a look-ahead not computed: nothing in a band (Snapshot.depth_ahead)
_NO_DEPTH = (0.0, -1)

class ServoController:
    """Stack-of-tasks visual servoing with a stack controller (module doc).

    ``config``: :class:`ServoConfig`; ``limits``: :class:`hal.arm.limits.JointLimits` of the
    n joints; ``tasks``: the tasks in push (= priority) order.  Build the paper's
    controllers with :meth:`for_features`.
    """

    def __init__(self, config: ServoConfig, limits: JointLimits, tasks: Sequence[Task]) -> None:
        self.config = config
        self.limits = limits
        self.n = limits.n
        self.task_stack = TaskStack(tasks)  # ConfigError: no task, or duplicate names
        self.tasks: tuple[Task, ...] = self.task_stack.tasks
        self._has_feature_tasks = any(isinstance(t, FeatureTask) for t in self.tasks)
        self._no_transient = np.zeros(self.n)
        self._no_transient.flags.writeable = False
        self._q_shape = (self.n,)
        self.mu = config.resolved_continuity_rate(self.tasks)
        #: Δt [s] of eq. 20 (:meth:`ServoConfig.resolved_prediction_horizon`)
        self.horizon = config.resolved_prediction_horizon(self.tasks)
        settings = config.supervisor_settings(self.mu)
        self.speed_scale = settings.speed_scale
        self.cost = JointLimitCost(limits.q_min, limits.q_max, config.rho)
        self.smoother = VelocitySmoother(limits, config.control_period, margin=config.limit_margin, synchronization=config.synchronization)
        self.supervisor = Supervisor(settings, self.cost, config.active_rules)
        #: the supervisor removes on the law's look-ahead (the "stop" trigger of a variant that removes)
        self._stop_trigger = config.variant.removes and config.trigger == "stop"
        #: the HQP variants' solver and level 0's damper margin m (n,) [rad or m] (controller.hqp)
        self._hqp = HierarchicalQP(config.hqp_solver) if config.variant.bounded else None
        margin = config.hqp_margin * limits.range
        self._damped_range = (limits.q_min + margin, limits.q_max - margin)  # [q_min + m, q_max - m]
        #: the rule of the removal's scores (ServoConfig.resolved_removal_rule)
        self._removal_rule = config.resolved_removal_rule
        #: (ratio, scale) of the adaptive gain (ServoConfig.gain_rule), None for fixed gains
        self._adaptive = (config.adaptive_gain_ratio, config.adaptive_gain_scale) if config.gain_rule == "adaptive" else None
        #: the online push order's look-ahead (ServoConfig.push_order), None for the fixed order
        self._online = config.push_order == "online" and config.variant.pushes
        # α's branch (controller.alpha_branch): None for the wrapped error of the tasks
        alpha_tasks = [t for t in self.tasks if isinstance(t, FeatureTask) and ALPHA_INDEX in t.rows]
        self._alpha_tasks = frozenset(t.name for t in alpha_tasks)
        self._alpha_star = float(alpha_tasks[0].s_star[ALPHA_INDEX]) if alpha_tasks else 0.0
        self.alpha_branch = (
            AlphaBranch(config.alpha_branch, self.cost.lower, self.cost.upper)
            if alpha_tasks and config.alpha_branch != "shortest" else None
        )  # fmt: skip
        self.continuity = ContinuityTerm(self.mu, config.continuity)
        self._kappa = config.avoidance_gain if config.variant.avoids and config.avoidance_gain > 0.0 else None
        #: the "cancel" rule's settings (controller.avoidance.cancelling_gain), None for a fixed κ
        self._cancel = None if config.avoidance_rule == "fixed" else {
            "tune": config.avoidance_tune, "ramp": config.avoidance_ramp, "ceiling": config.avoidance_gain_max,
        }  # fmt: skip
        self._layouts: dict[tuple[str, ...], StackedTasks] = {}
        self._requests: list[tuple[EventKind, str | None, str]] = []
        #: every event since the start (or the last reset), in order.
        self.events: list[StackEvent] = []
        self.reset()

    @classmethod
    def for_features(cls, config: ServoConfig, limits: JointLimits, s_star: Sequence[float]) -> ServoController:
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
        self.task_stack.reset()
        self.supervisor.reset()
        self.continuity.clear()
        self._q = np.zeros(self.n)
        self._g_cost = np.zeros(self.n)
        self._g_removal = self._g_cost  # what a removal's direction is: g, or the active bounds' normal
        self._started = False
        self._readout: tuple | None = None  # (law, g, ρ or None) of the last cycle, for `avoidance`
        self._requests.clear()
        if self.alpha_branch is not None:
            self.alpha_branch.reset()
        self.events = []

    # ------------------------------------------------------------------ queries
    @property
    def stack(self) -> tuple[str, ...]:
        """Names of the tasks in the stack, in priority order."""
        return self.task_stack.stack

    @property
    def removed(self) -> tuple[str, ...]:
        """Names of the tasks removed by the stack controller (last removed last)."""
        return self.task_stack.removed

    @property
    def pending(self) -> tuple[str, ...]:
        """Names of the tasks not pushed yet, in push order."""
        return self.task_stack.pending

    @property
    def avoidance(self) -> AvoidanceReadout | None:
        """g, P_k g and the band ρ of the last cycle's law (:class:`AvoidanceReadout`); None
        before the first cycle and while holding (no law).  Built on access: the cycle only
        keeps references."""
        if self._readout is None:
            return None
        law, g, rho = self._readout
        sol = law.solution
        band = np.full(self.n, self.cost.rho) if rho is None else np.array(rho, dtype=float)
        return AvoidanceReadout(g.copy(), g.copy() if sol is None else sol.projected_gradient.copy(), band)

    # ------------------------------------------------------------------ operator requests
    def request_push(self, name: str | None = None) -> None:
        """Push task ``name`` (default: the next pending one) at the next step.

        Raises StackError if there is no such pending task now."""
        if name is None:
            if not self.pending:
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
    def step(self, inputs: ControlInputs, on_velocity: Callable[[np.ndarray], None] | None = None) -> ControlOutput:
        """One control cycle (module doc). Raises ShapeError only for a q of wrong shape;
        unusable features or non-finite values make the controller hold (ramp to zero).

        ``on_velocity(qdot)``, optional: called with the velocity to send [rad/s] as soon as it
        is known, before the cycle's bookkeeping (removal criteria, the stack's decisions for
        the next cycles, statuses), so that a program can send the command first; not called
        when the cycle holds (the returned output then carries the velocity)."""
        t = float(inputs.stamp)
        q = np.asarray(inputs.q, dtype=float)
        if q.shape != self._q_shape:
            raise ShapeError("inputs.q", f"({self.n},)", q.shape)
        if not self._started:
            self._start(inputs)
        ql = q.tolist()
        if not math.isfinite(sum(ql) + t):
            try:
                return self._hold(t, None, "non-finite joint positions or stamp")
            except FeaturesUnavailable:  # the supervisor does not hold (no "hold" rule): say which values
                raise NonFiniteInput("inputs.q", tuple(np.flatnonzero(~np.isfinite(q))) or (-1,)) from None
        cost, g_cost = self.cost(ql)
        self._q, self._g_cost = q, g_cost
        ts, sup, continuity = self.task_stack, self.supervisor, self.continuity
        rho = sup.advance(t, bool(ts.removed))  # None, or the widened band while a task is out
        g = g_cost if rho is None else self.cost.gradient(q, rho)
        cycle = Cycle(self, inputs)
        try:
            cycle.shared = self._shared_features(inputs)
            law = self._law(ts.levels, cycle, g, ts.stack)
        except FeaturesUnavailable as exc:
            return self._hold(t, q, exc.reason)
        self._readout = (law, g, rho)
        events: list[StackEvent] = []
        for action in sup.resume(Snapshot(t, cost=cost)).actions:  # features back: resume continuously from the velocity sent
            sup.record(action, t, g_cost, bool(ts.removed))
            continuity.start(t, self.smoother.velocity, law.qdot_new)
            events.append(self._record(StackEvent(t, action.kind, "", action.reason, cost=cost)))
        qdot_law, transient = law.qdot_new, self._no_transient
        if continuity.offset is not None:
            qdot_law = continuity.apply(t, law.qdot_new)
            if continuity.offset is not None:
                transient = qdot_law - law.qdot_new
        qdot = self.smoother.step(qdot_law, q)
        if on_velocity is not None:
            on_velocity(qdot)
        sol, cfg = law.solution, self.config  # the rest decides for the next cycles
        g_crit, jg, bound_joint = g, (None if sol is None else sol.jg), -1
        if law.bounded is not None and law.bounded.active.any():  # the criteria against the bounds' normal
            g_crit, jg = law.bounded.bound_normal, None
            bound_joint = int(np.flatnonzero(law.bounded.active)[0])
        self._g_removal = g_cost if bound_joint < 0 else g_crit
        criteria = None if sol is None else removal_criteria(
            law.jacobian, law.layout.sizes, law.error, g_crit, law.layout.gains, gram=sol.gram, jg=jg,
            speed_scale=self.speed_scale, rule=self._removal_rule, damping_threshold=cfg.damping_threshold,
            rank_tolerance=cfg.rank_tolerance,
        )  # fmt: skip
        cost_pred = self.cost.value_ahead(ql, qdot.tolist(), self.horizon)  # eq. 20
        # eq. 20 against the limits, for the "stop" trigger's removal only
        depth = self.cost.depth_ahead(ql, law.qdot_new.tolist(), self.horizon) if self._stop_trigger else _NO_DEPTH
        statuses = self._statuses(law, criteria)
        speed = math.hypot(*law.qdot_new.tolist())
        self._decide(t, cycle, law, qdot_law, cost, cost_pred, criteria, speed, events, depth, bound_joint)
        # a law with no task (the first cycle, before the initial pushes apply) has q̇_new = 0
        # but has converged to nothing: convergence needs the stack this law was made of
        converged = bool(statuses) and not ts.pending and not ts.removed and speed < self.config.push_speed_threshold
        converged = converged and bound_joint < 0  # at rest against a bound of the HQP: a stall, not the goal
        gnorm = criteria.gradient_norm if criteria is not None else math.hypot(*g.tolist())
        fields = (
            t, qdot.copy(), qdot_law, ts.stack, ts.removed, ts.pending, statuses, tuple(events), cost, cost_pred,
            gnorm, False, None, converged, self.smoother.cut_joints, transient,
        )  # fmt: skip
        return ControlOutput(*fields)

    # ------------------------------------------------------------------ the law
    def _start(self, inputs: ControlInputs) -> None:
        self._started = True
        v0 = inputs.qdot_measured
        if v0 is not None:
            v0 = np.asarray(v0, dtype=float)
            if v0.shape != (self.n,) or not np.all(np.isfinite(v0)):
                v0 = None
        self.smoother.reset(v0)
        # The initial pushes are requests of the first step (continuous from q̇ measured).
        count = 1 if self.config.variant.pushes else len(self.tasks)
        self._requests[:0] = [(EventKind.PUSH, None, "start")] * count

    def _shared_features(self, inputs: ControlInputs):
        """(s, L @ camera_jacobian) once per cycle for the feature tasks (or None), and α's
        error on its branch when the controller chooses it (:mod:`controller.alpha_branch`)."""
        if not self._has_feature_tasks:
            return None
        s, lmat, jc = feature_arrays(inputs)
        if jc.shape[1] != self.n:
            raise FeaturesUnavailable(f"camera_jacobian has {jc.shape[1]} columns for {self.n} joints")
        fj = lmat.dot(jc)  # (.dot: the same BLAS call as @, less overhead)
        if not math.isfinite(sum(s.tolist()) + sum(fj.ravel().tolist())):
            raise FeaturesUnavailable("non-finite features, interaction matrix or camera Jacobian")
        if self.alpha_branch is None:
            return s, fj
        return s, fj, self.alpha_branch.error(wrap_alpha(float(s[ALPHA_INDEX]) - self._alpha_star))

    def _choose_alpha_branch(self, cycle: Cycle) -> str | None:
        """α enters the stack: choose its branch now, once (the reason, else None)."""
        branch = self.alpha_branch
        if branch is None or branch.chosen is not None or cycle.shared is None:
            return None
        chosen = branch.choose(np.asarray(cycle.inputs.camera_jacobian, dtype=float), self._q)
        if chosen is None:
            return None
        cycle.shared = (*cycle.shared[:2], branch.current)
        for name in self._alpha_tasks:
            cycle.cache.pop(name, None)
        return chosen[1]

    def _evaluate(self, task: Task, cycle: Cycle) -> tuple[np.ndarray, np.ndarray]:
        """(e, J) of ``task`` this cycle; FeaturesUnavailable if impossible."""
        found = cycle.cache.get(task.name)
        if found is not None:
            return found
        if cycle.shared is not None and isinstance(task, FeatureTask):
            e, j = task.error_and_jacobian(*cycle.shared)
        else:
            e, j = task.evaluate(cycle.inputs)
            e = np.asarray(e, dtype=float).reshape(-1)
            j = np.asarray(j, dtype=float).reshape(e.shape[0], -1)
            if j.shape[1] != self.n:
                raise ShapeError(f"task {task.name} Jacobian", f"({e.shape[0]}, {self.n})", j.shape)
            if not math.isfinite(float(e.sum()) + float(j.sum())):
                raise FeaturesUnavailable(f"non-finite error or Jacobian in task {task.name!r}")
        cycle.cache[task.name] = (e, j)
        return e, j

    def _prepare(self, task: Task, cycle: Cycle) -> bool:
        """Can ``task`` enter the stack this cycle (its e and J evaluated)?"""
        try:
            self._evaluate(task, cycle)
        except FeaturesUnavailable:
            return False
        return True

    def _law(
        self, levels: Sequence[Task], cycle: Cycle, g: np.ndarray, names: tuple[str, ...] | None = None, bounded: bool = True
    ) -> Law:
        """The law of the stack ``levels`` (``names``) this cycle, with the avoidance gradient
        ``g``: the stack law (eq. 6-8, 19), or for the HQP variants (unless ``bounded`` is
        False: the probes' unbounded prediction) the hierarchical QP (:mod:`controller.hqp`)."""
        key = tuple(t.name for t in levels) if names is None else names
        layout = self._layouts.get(key)
        if layout is None:
            layout = self._layouts[key] = StackedTasks(levels)
        if not levels:
            qdot = -self._kappa * g if self._kappa is not None else np.zeros(self.n)
            if self._hqp is not None and bounded:
                qdot = np.clip(qdot, *self._damper()[:2])
            return Law(layout, qdot, None, None, None)
        if layout.features and cycle.shared is not None:  # one gather from the features
            err, jac = layout.gather(*cycle.shared)
        else:
            pairs = [self._evaluate(task, cycle) for task in levels]
            if tuple(e.shape[0] for e, _ in pairs) != layout.sizes:
                raise ShapeError("task errors", f"rows {layout.sizes} (the tasks' dim)", tuple(e.shape[0] for e, _ in pairs))
            err = np.concatenate([e for e, _ in pairs])
            jac = np.concatenate([j for _, j in pairs])
        cfg = self.config
        rates = layout.neg_row_gains * err if self._adaptive is None else layout.adaptive_rates(err, *self._adaptive)
        sol = solve_stack(jac, layout.sizes, rates, g, damping_threshold=cfg.damping_threshold, rank_tolerance=cfg.rank_tolerance)
        kappa = self._kappa
        if kappa is None:
            qdot = sol.qdot
        else:  # eq. 19: q̇ = q̇_k - κ P_k g
            if self._cancel is not None:  # κ that turns back a joint heading for its limit, when P_k g can
                kappa = cancelling_gain(sol.qdot.tolist(), sol.projected_gradient.tolist(), g.tolist(), self.cost.rho, base=kappa, **self._cancel)
            qdot = sol.qdot - (sol.projected_gradient if kappa == 1.0 else kappa * sol.projected_gradient)
        if self._hqp is None or not bounded:
            return Law(layout, qdot, sol, jac, err, None)
        # the HQP: while a task is out (hqp+stack) the avoidance acts in what the tasks leave free
        posture = -cfg.avoidance_gain * g if self.task_stack.removed else None
        try:
            hqp = self._hqp.solve(jac, layout.sizes, rates, self._damper(), posture, stack_qdot=sol.qdot if sol.fast else None)
        except HQPFailure as exc:  # never crashes the loop: the command ramps to zero, with the reason
            raise FeaturesUnavailable(f"no command: {exc}") from None
        return Law(layout, hqp.qdot, sol, jac, err, hqp)

    def _damper(self):
        """Level 0's bounds at the current q (:func:`controller.hqp.damper_bounds`)."""
        lim, cfg = self.limits, self.config
        return damper_bounds(self._q, *self._damped_range, lim.v_max, cfg.hqp_horizon)

    def _law_gradient(self, q: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The avoidance gradient of the law: g of eq. 38, or while a task is out that of
        the widened band (:meth:`controller.supervisor.Supervisor.law_band`)."""
        rho = self.supervisor.law_band()
        return g if rho is None else self.cost.gradient(q, rho)

    @staticmethod
    def _statuses(law: Law, crit: RemovalCriteria | None) -> tuple[TaskStatus, ...]:
        if crit is None:
            return ()
        sol, layout = law.solution, law.layout
        errors = map(law.error.__getitem__, layout.bounds)  # e_i: views of the stacked e
        return tuple(TaskStatus(*fields) for fields in zip(layout.names, errors, sol.sigma_min, sol.rank, *crit.lists()))

    # ------------------------------------------------------------------ decisions
    def _decide(self, t, cycle, law, qdot_law, cost, cost_pred, crit, speed, events, depth, bound_joint=-1) -> None:
        """Operator requests, else the supervisor's decision; then the continuity term."""
        ts, sup = self.task_stack, self.supervisor
        facts = (t, cost, cost_pred, crit, law.layout.names)  # what the events of this cycle report
        if not (self._requests and self._serve_requests(cycle, facts, events)):
            sol = law.solution
            stack_speed = math.hypot(*sol.qdot.tolist()) if sol is not None else 0.0
            # ‖P_k g‖: what of the avoidance gradient the stack leaves free (the removal's gate)
            free = math.hypot(*sol.projected_gradient.tolist()) if sol is not None else math.inf
            residual = math.sqrt(float(law.error.dot(law.error))) if law.error is not None else 0.0
            choose = functools.partial(self._choose_next, cycle) if self._online else None
            fields = (
                t, cost, cost_pred, speed, stack_speed, crit, ts.stack, ts.removed, ts.pending, self._q, None, cycle.probe,
                free, *depth, residual, bound_joint, choose,
            )  # fmt: skip
            snap = Snapshot(*fields)
            decision = sup.decide(snap)
            if not decision.actions or not self._apply(decision, cycle, facts, events):
                return
        # Continuity: the law of the new stack at τ = t, offset from the law just used.
        new_law = self._law(ts.levels, cycle, self._law_gradient(self._q, self._g_cost), ts.stack)
        self.continuity.start(t, qdot_law, new_law.qdot_new)

    def _serve_requests(self, cycle: Cycle, facts, events: list[StackEvent]) -> bool:
        """Apply the operator requests that can be (a task entering the stack must be
        evaluable now, else the request waits); True if the stack changed."""
        changed = False
        while self._requests:
            kind, name, reason = self._requests[0]
            task = self._resolve_request(kind, name)
            if task is not None and kind is not EventKind.REMOVE and not self._prepare(task, cycle):
                break  # retried at the next cycle
            self._requests.pop(0)
            if task is not None:  # else the state changed since the request: nothing to do
                self._apply(Decision((Action(kind, task.name, reason),)), cycle, facts, events)
                changed = True
        return changed

    def _resolve_request(self, kind: EventKind, name: str | None) -> Task | None:
        ts = self.task_stack
        pool = {EventKind.PUSH: ts.pending, EventKind.REMOVE: ts.stack, EventKind.REINSERT: ts.removed}[kind]
        if name is None:
            name = pool[0] if pool and kind is EventKind.PUSH else None
        return ts.task(name) if name in pool else None

    def _apply(self, decision: Decision, cycle: Cycle, facts, events: list[StackEvent]) -> bool:
        """Apply the stack actions of ``decision``; False (and nothing more done) when a
        task to enter the stack cannot be evaluated now.  ``facts``: (t, V(q), V ahead,
        the criteria, the names of the stack they were computed on) for the events."""
        t, cost, cost_pred, crit, names = facts
        ts = self.task_stack
        for action in decision.actions:
            why_branch = None
            if action.kind is not EventKind.REMOVE and action.task in self._alpha_tasks:
                why_branch = self._choose_alpha_branch(cycle)
            if action.kind is not EventKind.REMOVE and not self._prepare(ts.task(action.task), cycle):
                return False
            if why_branch is not None:
                action = action._replace(reason=f"{action.reason}; {why_branch}")
            if action.kind is EventKind.PUSH:
                level = ts.push(action.task)
            elif action.kind is EventKind.REMOVE:
                level = ts.remove(action.task)
            else:
                level = ts.reinsert(action.task)
            self.supervisor.record(action, t, self._g_removal, bool(ts.removed))
            criteria = {} if crit is None else {
                name: {"c1": c1, "c2": c2, "score": sc}
                for name, c1, c2, sc in zip(names, *crit.lists())
            }  # fmt: skip
            events.append(self._record(StackEvent(t, action.kind, action.task, action.reason, level, cost, cost_pred, criteria)))
        return True

    def _probe(self, name: str, cycle: Cycle) -> Probe | None:
        ts = self.task_stack
        if not self._prepare(ts.task(name), cycle):
            return None
        levels, level = ts.with_task(name)
        rho = self.supervisor.band_after_reinsert(len(ts.removed) - 1)
        g = self._g_cost if rho is None else self.cost.gradient(self._q, rho)
        law = self._law(levels, cycle, g, bounded=False)  # the HQP's bounds would hide the danger
        arrays = law.task_arrays()
        return Probe(
            law.layout.names, level, law.qdot_new, law.solution.sigma_min,
            tuple(j for _, j in arrays), tuple(e for e, _ in arrays), law.layout.gains,
        )  # fmt: skip

    def _choose_next(self, cycle: Cycle, pending: tuple[str, ...]) -> tuple[str, str] | None:
        """The online push order (``ServoConfig.push_order``): the pending task whose law,
        pushed now, predicts the smallest V(q + H q̇_with) over the re-insertion horizon H
        (the law without the HQP's bounds, which would hide the danger); ties (V within
        1e-12, e.g. every joint outside its band) keep the fixed order.  None when no
        candidate can be evaluated now."""
        ts, scores = self.task_stack, []
        horizon = self.config.reinsert_horizon
        for name in pending:
            task = ts.task(name)
            if not self._prepare(task, cycle):
                continue
            levels, _ = ts.with_task(name)  # at its priority level: the order of addition changes, not the priorities
            law = self._law(levels, cycle, self._law_gradient(self._q, self._g_cost), bounded=False)
            scores.append((self.cost.value(self._q + horizon * law.qdot_new), name))
        if not scores:
            return None
        best = min(v for v, _ in scores)
        name = next(n for v, n in scores if v <= best + 1e-12)
        listed = ", ".join(f"{n} {v:.3g}" for v, n in scores)
        return name, f"online order: smallest V(q+{horizon:g}s·q̇_with) among {listed}"

    def _record(self, event: StackEvent) -> StackEvent:
        self.events.append(event)
        return event

    def _hold(self, t: float, q: np.ndarray | None, reason: str) -> ControlOutput:
        """Target lost / unusable input: ramp the command to zero and say why (the
        supervisor's "hold" rule; without it the supervisor raises FeaturesUnavailable)."""
        sup = self.supervisor
        self._readout = None  # no law this cycle
        events: list[StackEvent] = []
        for action in sup.decide(Snapshot(t, lost=reason)).actions:
            sup.record(action, t, self._g_cost, bool(self.task_stack.removed))
            events.append(self._record(StackEvent(t, action.kind, "", action.reason)))
        self.continuity.clear()
        zeros = np.zeros(self.n)
        qdot = self.smoother.step(zeros, q)
        cost = pred = gnorm = 0.0
        if q is not None:
            cost, g = self.cost(q)
            gnorm = math.sqrt(float(g.dot(g)))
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
            cut=self.smoother.cut_joints,
            transient=zeros,
        )
