"""The settings of :class:`controller.servo.ServoController`: :class:`Variant` and
:class:`ServoConfig`."""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum

from controller.exceptions import ConfigError
from controller.law import (
    DEFAULT_DAMPING_THRESHOLD,
    DEFAULT_RANK_TOLERANCE,
    REMOVAL_RULES,
)
from controller.alpha_branch import BRANCH_RULES
from controller.hqp import SOLVERS
from controller.avoidance import AVOIDANCE_RULES
from controller.supervisor import DEFAULT_RULES, PAPER_RULES, RULE_NAMES, TRIGGERS, SupervisorSettings, check_rules
from controller.tasks import Task


#: the orders of the pushes (``ServoConfig.push_order``)
PUSH_ORDERS: tuple[str, ...] = ("fixed", "online")
#: what the push rule reads (``ServoConfig.push_rule``)
PUSH_RULES: tuple[str, ...] = ("stack", "law")
#: the task gains (``ServoConfig.gain_rule``)
GAIN_RULES: tuple[str, ...] = ("adaptive", "fixed")
#: the "stop" trigger's default horizon, in time constants 1/μ of the continuity term
STOP_HORIZON_TIME_CONSTANTS = 3.0


class Variant(str, Enum):
    """The four controllers of the paper's experiment (section 5), and the hierarchical QP
    with the joint limits as hard bounds, alone and under the stack controller
    (:mod:`controller.hqp`)."""

    CLASSICAL = "classical"  #: every task in the stack from the start, no avoidance
    STACK = "stack"  #: tasks pushed one by one, no avoidance
    STACK_GRADIENT = "stack+gradient"  #: pushed one by one + projected gradient
    FULL = "full"  #: + stack controller: removal and re-insertion
    HQP = "hqp"  #: pushed one by one, the limits hard (velocity damper) in a hierarchical QP
    HQP_STACK = "hqp+stack"  #: + the stack controller on a stall against a bound

    @property
    def pushes(self) -> bool:
        return self is not Variant.CLASSICAL

    @property
    def avoids(self) -> bool:
        """The law adds the projected gradient -κ P_k g (eq. 19)."""
        return self in (Variant.STACK_GRADIENT, Variant.FULL)

    @property
    def removes(self) -> bool:
        return self in (Variant.FULL, Variant.HQP_STACK)

    @property
    def bounded(self) -> bool:
        """The law is the hierarchical QP with the limits as hard bounds (:mod:`controller.hqp`)."""
        return self in (Variant.HQP, Variant.HQP_STACK)

    @property
    def rules(self) -> frozenset[str]:
        """The supervisor rules this variant allows (:mod:`controller.supervisor`)."""
        if self.removes:
            return frozenset(RULE_NAMES)
        if self.pushes:
            return frozenset(("push", "min_interval", "hold"))
        return frozenset(("hold",))


@dataclass(frozen=True)
class ServoConfig:
    """Parameters of :class:`~controller.servo.ServoController` (units in brackets).

    - ``variant``: "classical", "stack", "stack+gradient" or "full" (:class:`Variant`).
    - ``control_period`` [s]: the period of :meth:`~controller.servo.ServoController.step`
      calls (Ruckig's step).
    - ``gain`` λ [1/s] and ``gains`` (task name -> λ): used by the task builders
      (:meth:`~controller.servo.ServoController.for_features`).
    - ``continuity_rate`` μ [1/s] of the continuity term (default 10 × the largest λ).
    - ``avoidance_gain`` κ [rad/s]: q̇ += -κ P_k g (g is dimensionless).
    - ``avoidance_rule`` (:data:`controller.avoidance.AVOIDANCE_RULES`): "fixed" κ (the
      paper's mode), or "cancel" (the default): κ raised, joint by joint, to the gain that
      turns back a joint heading for its limit when the projected gradient can act on it
      (:func:`controller.avoidance.cancelling_gain`, Chaumette & Marchand 2001), with
      ``avoidance_tune`` (the joint then moves away at that fraction of its approach speed),
      ``avoidance_ramp`` (the fraction of the band over which the gain ramps up from κ) and
      ``avoidance_gain_max`` (its ceiling).
    - ``rho``: fraction of each joint range where avoidance acts (eq. 37).
    - ``push_speed_threshold`` [rad/s, ‖q̇‖ over all joints]: push when the law is slower.
    - ``removal_trigger`` (:data:`controller.supervisor.TRIGGERS`): when a task leaves.
      "stop" (the default): the law's prediction q + Δt q̇_new (eq. 20; q̇_new the stack and
      the projected gradient, so it fires only when the projected gradient cannot stop the
      approach) reaches ``removal_depth`` of a joint's avoidance band, 1 = the joint limit
      itself; the removed task goes back once the rest of the stack has converged and the
      law with it back, over the longer ``reinsert_horizon``, predicts at most
      ``reinsert_depth`` of a band (default 1: the limit; the longer horizon is the
      hysteresis, and a goal inside a band does not forbid the re-insertion).  A limit is beyond any
      goal inside the ranges, so the condition never holds at rest at the goal, however
      deep in a band the goal lies.  "cost" (the paper's mode): V(q + Δt q̇_sent) exceeds
      ``removal_cost_threshold``, re-inserted once V <= ``reinsert_cost_threshold``.
    - ``removal_cost_threshold`` [rad or m, units of V] ("cost" trigger): one joint a
      fraction f of its range Δq past its avoidance threshold gives V = ½ f² Δq: the
      default 2e-3 is f ≈ 6 % for Δq = 1 (the band is ρ = 10 %).
    - ``removal_null_gradient`` (a fraction of ‖g‖; 1, the default, disables it): a task is
      removed only while ‖P_k g‖ <= this · ‖g‖, the projected gradient null (the paper's
      mode uses 1e-6: the reading of its Fig. 7, "le gradient projeté est nul").
    - ``prediction_horizon`` Δt [s] of eq. 20 (default 3/μ, μ the continuity rate: after a
      removal the old velocity fades as e^{-μt}, so the new law holds the velocity after
      about three of its time constants, 0.6 s at λ = 0.5; the paper's mode uses one control
      period; docs/reproduction.md has the ablation).
    - ``protected_tasks``: task names never removed (default the centre: without it the
      target leaves the image; the paper's mode: none).
    - ``alpha_branch`` (:data:`controller.alpha_branch.BRANCH_RULES`): "shortest" wraps the
      error of α to (-π, π] (the paper's mode); "joint_ranges" picks, when α enters the
      stack, the way round that the joints turning the camera about its optical axis can go
      (:mod:`controller.alpha_branch`).
    - ``reinsert_cost_threshold`` [units of V] (default ¼ of the removal threshold) and
      ``reinsert_speed_threshold`` [rad/s] (default the push threshold): the
      re-insertion rule.
    - ``min_event_interval`` [s]: minimum time between two stack events (default 5/μ).
    - ``removal_rule``: "sum" (default), "c1", "c2" or "lowest" (:func:`controller.law.removal_scores`);
      ``criterion_speed_scale`` v_ref [rad/s] of the "sum" rule (default the push
      threshold).
    - ``damping_threshold`` σ_d and ``rank_tolerance`` of the pseudo-inverse
      (:mod:`controller.law`).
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
      below it) goes back in exchange for another task; 0 disables.
    - ``hqp_horizon`` T [s] and ``hqp_margin`` m [a fraction of each joint's range] of the
      velocity damper q_min + m <= q + T q̇ <= q_max - m of the HQP variants' level 0
      (:func:`controller.hqp.damper_bounds`); ``hqp_solver``: a name of
      :data:`controller.hqp.SOLVERS`.  ``hqp+stack`` removes on a stall (trigger "stall",
      whatever ``removal_trigger`` says: its law never predicts a limit): a damped bound
      is active, nothing is pending and the stack's error ‖e‖ (above ``stall_residual``) has
      not fallen by ``stall_progress`` (a fraction) over ``stall_window`` [s]; the culprit is
      chosen by ``stall_removal_rule`` (a :func:`controller.law.removal_scores` rule, default
      "lowest": the lowest-priority task, the one the bound stops while the levels above hold
      what they achieved; "sum", "c1", "c2": the criteria against the active bounds' normal
      instead of g; docs/reproduction.md has the ablation), and while a task is out the avoidance -κ g acts as the HQP's last level, in what the tasks leave
      free (with the band growth of ``band_growth_rate``).
    - ``push_rule``: "stack" (the default) pushes when ‖q̇‖ of the stack alone is below
      ``push_speed_threshold``, ignoring the avoidance term -κ P_k g (which decays slowly and
      would hold the push back); "law" (the paper's) reads the whole law's ‖q̇_new‖.  The
      HQP variants read their own velocity (they have no avoidance term).
    - ``gain_rule``: "adaptive" (the default) λ_i(x) = λ_i (1 + (r - 1) e^{-x / x_0}), x =
      max |e_i| (ViSP's ``vpAdaptiveGain`` with λ(0) = r λ_i, λ(∞) = λ_i, λ'(0) = (r - 1) λ_i
      / x_0): ``adaptive_gain_ratio`` r and ``adaptive_gain_scale`` x_0 [units of e]; the
      last part of each phase converges r times faster; "fixed" (the paper's) λ_i.
    - ``push_order``: "fixed" (the paper's: the tasks' order) or "online": at each push the
      pending task whose law, pushed, predicts the smallest V(q + H q̇_with) over the
      re-insertion horizon H (ties keep the fixed order; docs/controller.md).
    - ``rules``: the names of the stack controller's rules switched on (among
      :data:`controller.supervisor.RULE_NAMES`; the default
      :data:`controller.supervisor.DEFAULT_RULES`;
      :data:`controller.supervisor.PAPER_RULES` for the paper's plain policy); the
      variant allows a subset of them (:attr:`Variant.rules`), see :attr:`active_rules`.
    """

    variant: Variant | str = Variant.FULL
    control_period: float = 0.01
    gain: float = 0.5
    gains: Mapping[str, float] = field(default_factory=dict)
    continuity_rate: float | None = None
    avoidance_gain: float = 1.0
    avoidance_rule: str = "cancel"
    avoidance_tune: float = 0.5
    avoidance_ramp: float = 0.5
    avoidance_gain_max: float = 20.0
    rho: float = 0.1
    push_speed_threshold: float = 0.01
    removal_trigger: str = "stop"
    removal_depth: float = 1.0
    reinsert_depth: float = 1.0
    removal_cost_threshold: float = 2e-3
    removal_null_gradient: float = 1.0
    prediction_horizon: float | None = None
    protected_tasks: Collection[str] = ("centre",)
    alpha_branch: str = "joint_ranges"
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
    hqp_horizon: float = 3.0
    hqp_margin: float = 0.01
    hqp_solver: str = "quadprog"
    stall_window: float = 1.0
    stall_progress: float = 0.05
    stall_residual: float = 1e-3
    stall_removal_rule: str = "lowest"
    push_order: str = "fixed"
    push_rule: str = "stack"
    gain_rule: str = "adaptive"
    adaptive_gain_ratio: float = 4.0
    adaptive_gain_scale: float = 0.02
    rules: Collection[str] = DEFAULT_RULES

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "variant", Variant(self.variant))
        except ValueError:
            raise ConfigError("variant", self.variant, f"one of {[v.value for v in Variant]}") from None
        if isinstance(self.rules, str):
            raise ConfigError("rules", self.rules, "a collection of rule names, not one string")
        object.__setattr__(self, "rules", check_rules(self.rules))
        positive = ("control_period", "gain", "push_speed_threshold", "removal_cost_threshold", "damping_threshold",
                    "hqp_horizon", "stall_window", "stall_residual", "adaptive_gain_scale")
        for name in positive:
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, "must be positive and finite")
        optional = ("continuity_rate", "prediction_horizon", "reinsert_cost_threshold", "reinsert_speed_threshold", "criterion_speed_scale")
        for name in optional:
            v = getattr(self, name)
            if v is not None and not (v > 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, "must be positive and finite (or None for the default)")
        if self.min_event_interval is not None and not (self.min_event_interval >= 0.0):
            raise ConfigError("min_event_interval", self.min_event_interval, "must be >= 0 [s]")
        for name in ("avoidance_tune", "avoidance_ramp", "avoidance_gain_max"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, "must be >= 0 and finite")
        if isinstance(self.protected_tasks, str):
            raise ConfigError("protected_tasks", self.protected_tasks, "a collection of task names, not one string")
        object.__setattr__(self, "protected_tasks", tuple(self.protected_tasks))
        if not (self.removal_depth > 0.0 and math.isfinite(self.removal_depth)):
            raise ConfigError("removal_depth", self.removal_depth, "must be positive and finite (a fraction of the band)")
        if not (0.0 <= self.reinsert_depth <= self.removal_depth):
            raise ConfigError("reinsert_depth", self.reinsert_depth, f"must lie in [0, removal_depth = {self.removal_depth}]")
        if not (0.0 <= self.removal_null_gradient <= 1.0):
            raise ConfigError("removal_null_gradient", self.removal_null_gradient, "must lie in [0, 1] (a fraction of ‖g‖)")
        for name, unit in (("avoidance_gain", ""), ("band_growth_rate", " [1/s]"), ("exchange_sigma", ""), ("reinsert_horizon", " [s]")):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ConfigError(name, v, f"must be >= 0 and finite{unit}")
        if not 0.0 <= self.rho <= 0.5:
            raise ConfigError("rho", self.rho, "must lie in [0, 0.5]")
        if not self.rho <= self.max_rho <= 0.5:
            raise ConfigError("max_rho", self.max_rho, "must lie in [rho, 0.5]")
        if not 0.0 <= self.hqp_margin < 0.5:
            raise ConfigError("hqp_margin", self.hqp_margin, "must lie in [0, 0.5) (a fraction of each range)")
        if not 0.0 < self.stall_progress < 1.0:
            raise ConfigError("stall_progress", self.stall_progress, "must lie in (0, 1) (a fraction of ‖e‖)")
        if not (self.adaptive_gain_ratio >= 1.0 and math.isfinite(self.adaptive_gain_ratio)):
            raise ConfigError("adaptive_gain_ratio", self.adaptive_gain_ratio, "must be >= 1 and finite")
        choices = (
            ("avoidance_rule", AVOIDANCE_RULES), ("removal_trigger", TRIGGERS), ("alpha_branch", BRANCH_RULES),
            ("hqp_solver", tuple(sorted(SOLVERS))), ("push_rule", PUSH_RULES), ("gain_rule", GAIN_RULES),
            ("push_order", PUSH_ORDERS), ("stall_removal_rule", REMOVAL_RULES), ("removal_rule", REMOVAL_RULES),
        )  # fmt: skip
        for name, allowed in choices:
            if getattr(self, name) not in allowed:
                raise ConfigError(name, getattr(self, name), f"one of {allowed}")
        for name, g in self.gains.items():
            if not (g > 0.0 and math.isfinite(g)):
                raise ConfigError(f"gains[{name!r}]", g, "must be positive and finite [1/s]")

    @property
    def trigger(self) -> str:
        """The removal trigger in force: "stall" for ``hqp+stack``, else ``removal_trigger``."""
        return "stall" if Variant(self.variant).bounded else self.removal_trigger

    @property
    def resolved_removal_rule(self) -> str:
        """The rule that picks the task to remove: ``stall_removal_rule`` for the HQP variants
        (their trigger is the stall), else ``removal_rule``."""
        return self.stall_removal_rule if Variant(self.variant).bounded else self.removal_rule

    @property
    def active_rules(self) -> frozenset[str]:
        """The rules in force: ``rules`` among those the variant allows."""
        return self.rules & self.variant.rules

    def resolved_continuity_rate(self, tasks: Sequence[Task]) -> float:
        """μ [1/s]: the configured one, else 10 × the largest task gain."""
        if self.continuity_rate is not None:
            return float(self.continuity_rate)
        return 10.0 * max((t.gain for t in tasks), default=self.gain)

    def resolved_prediction_horizon(self, tasks: Sequence[Task]) -> float:
        """Δt [s] of eq. 20: the configured one, else one control period for the "cost"
        trigger (the paper's) and :data:`STOP_HORIZON_TIME_CONSTANTS` / μ for the "stop" one
        (μ the continuity rate: the time a stack event takes to act on the velocity)."""
        if self.prediction_horizon is not None:
            return float(self.prediction_horizon)
        if self.trigger == "cost":
            return float(self.control_period)
        return STOP_HORIZON_TIME_CONSTANTS / self.resolved_continuity_rate(tasks)

    def supervisor_settings(self, mu: float) -> SupervisorSettings:
        """The thresholds of the supervisor's rules, the defaults resolved (μ [1/s] the
        continuity rate: the minimum interval defaults to 5/μ)."""
        return SupervisorSettings(
            push_speed=self.push_speed_threshold,
            removal_cost=self.removal_cost_threshold,
            reinsert_cost=self.reinsert_cost_threshold or 0.25 * self.removal_cost_threshold,
            reinsert_speed=self.reinsert_speed_threshold or self.push_speed_threshold,
            min_interval=5.0 / mu if self.min_event_interval is None else self.min_event_interval,
            reinsert_horizon=self.reinsert_horizon,
            band_growth_rate=self.band_growth_rate,
            rho=self.rho,
            max_rho=self.max_rho,
            exchange_sigma=self.exchange_sigma,
            check_period=10.0 * self.control_period,  # the look-ahead while the band grows
            speed_scale=self.criterion_speed_scale or self.push_speed_threshold,
            null_gradient=self.removal_null_gradient,
            removal_rule=self.resolved_removal_rule,
            damping_threshold=self.damping_threshold,
            rank_tolerance=self.rank_tolerance,
            record_directions=self.variant.removes,
            trigger=self.trigger,
            push_rule="law" if Variant(self.variant).bounded else self.push_rule,
            stall_window=self.stall_window,
            stall_progress=self.stall_progress,
            stall_residual=self.stall_residual,
            removal_depth=self.removal_depth,
            reinsert_depth=self.reinsert_depth,
            protected=frozenset(self.protected_tasks),
        )


#: The paper's mode of the stack controller (docs/reproduction.md): the reading of section 4
#: before the predictive trigger: eq. 20 over one control period against a fixed threshold of
#: V, only once the projected gradient is null, any task removable, α the short way round,
#: the plain policy.  ``replace(config, **PAPER_MODE)``.
PAPER_MODE: dict = {
    "removal_trigger": "cost",
    "prediction_horizon": None,
    "removal_null_gradient": 1e-6,
    "protected_tasks": (),
    "alpha_branch": "shortest",
    "avoidance_rule": "fixed",
    "rules": PAPER_RULES,
    "push_order": "fixed",
    "push_rule": "law",
    "gain_rule": "fixed",
}
