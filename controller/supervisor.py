"""The stack controller's policy (docs/method.md §4): a :class:`Snapshot` of one cycle ->
a :class:`Decision` (push, remove, re-insert, hold/resume, or nothing).

The supervisor sees what the controller measured (V(q), the prediction V(q + Δt q̇)
of eq. 20, the speeds, the removal criteria of eq. 21-27, the stack's content) and keeps
the memory of the policy (the gradient direction that made each task leave, the widened
avoidance band, the stamp of the last event, whether it holds).  It never edits the
stack: the controller applies the decision (:mod:`controller.servo`) and reports each
applied action back (:meth:`Supervisor.record`).

The policy is a set of small named rules, each switched on or off by name
(``Supervisor(rules=...)``, ``ServoConfig.rules``; :data:`RULE_NAMES`):

- ``push``: the next pending task (or the online order's choice) when no task is removed
  and ‖q̇_new‖ < the push threshold (every task of the stack is done as well as it can be;
  ``push_rule`` "stack": ‖q̇‖ of the stack alone, without the avoidance term);
- ``remove``: the prediction of eq. 20 calls for it (:attr:`SupervisorSettings.trigger`):
  with "stop" (the default) the law's own prediction q + Δt q̇_new (stack + avoidance, Δt
  the look-ahead horizon, 3/μ by default) reaches ``removal_depth`` of a joint's avoidance
  band, 1 = its limit: the projected gradient cannot stop the approach; with "cost" (the
  paper's reading) V(q + Δt q̇) > the removal threshold.  Optionally (``null_gradient`` < 1,
  the paper's mode) only while ‖P_k g‖ <= ``null_gradient`` · ‖g‖.  The task with the largest
  combined score (:func:`controller.law.removal_scores`) among those not ``protected``
  leaves; see :class:`Remove`;
  With "stall" (the ``hqp+stack`` variant, whose law never reaches a limit) a damped bound
  of the HQP is active, nothing is pending, and the stack's error ‖e‖ has not fallen by
  ``stall_progress`` over ``stall_window``; the criteria are then computed against the
  active bounds' normal;
- ``rising``: ... only while the cost rises, V(q(t + Δt)) > V(q);
- ``reinsert``: the last removed task goes back at its level once the danger has passed
  and the remaining stack has converged (its own ‖q̇‖, without the avoidance term, while a
  band is widened): with "stop", the law with the task back does not reach
  ``reinsert_depth`` of a band within the re-insertion horizon H (q + H q̇_with); with
  "cost", V(q) <= the re-insertion threshold;
- ``lookahead``: ... only if the law with it back, q + H q̇_with (H = the re-insertion
  horizon), keeps V — counted on the joints and sides whose limit made it leave — under
  the re-insertion threshold;
- ``band_growth``: while that look-ahead fails, the avoidance band of the joint that caused
  the removal (the largest term of g) widens (rate, up to ``max_rho``), so the projected
  gradient moves the robot further from the limit until the look-ahead passes (checked
  every ``check_period``);
- ``exchange``: if the re-inserted task's level would be nearly singular (σ_min of its J̃
  below ``exchange_sigma``: it conflicts with the stack), it goes back in exchange for
  the stack task that blocks the least of the limit direction (largest C2 of eq. 23
  against the removal's gradient); that task goes back later by the plain rule;
- ``min_interval``: an automatic stack event waits ``min_interval`` after the previous
  event, so the continuity transient has decayed before the next decision;
- ``hold``: when the features are lost the command ramps to zero ("hold", with the
  reason) and the law resumes continuously when they come back ("resume"); without it a
  lost target is an error (:class:`~controller.tasks.FeaturesUnavailable` propagates).

:data:`PAPER_RULES` is the paper's plain policy: push, remove, re-insert when the danger
has passed, hold; :data:`DEFAULT_RULES` adds the band growth.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from controller.avoidance import JointLimitCost
from controller.decisions import NOTHING, Action, Decision, Probe, Snapshot  # the policy's inputs and outputs, re-exported
from controller.events import EventKind
from controller.exceptions import ConfigError
from controller.law import (
    DEFAULT_DAMPING_THRESHOLD,
    DEFAULT_RANK_TOLERANCE,
    removal_criteria,
)
from controller.tasks import FeaturesUnavailable


@dataclass(frozen=True)
class SupervisorSettings:
    """Thresholds of the rules (units in brackets; :class:`controller.servo.ServoConfig`
    documents each): ``push_speed`` [rad/s], ``removal_cost``, ``reinsert_cost`` [units
    of V], ``reinsert_speed`` [rad/s], ``min_interval`` [s], ``reinsert_horizon`` H [s],
    ``band_growth_rate`` [1/s], ``rho``/``max_rho``, ``exchange_sigma`` [units of J],
    ``check_period`` [s] of the look-ahead while the band grows, ``speed_scale`` v_ref
    [rad/s], ``null_gradient`` (a fraction of ‖g‖: the projected gradient counts as null,
    the avoidance unable to act, when ‖P_k g‖ <= it · ‖g‖; 1 or more: the removal ignores
    P_k g), ``removal_rule`` (for the reasons), the pseudo-inverse's ``damping_threshold``
    and ``rank_tolerance``, ``record_directions``: remember the gradient direction of
    each removal (the look-ahead, the band and the exchange need it); ``trigger``
    (:data:`TRIGGERS`): "stop", remove when the law's prediction reaches ``removal_depth``
    of the avoidance band (1 = the joint limit) and re-insert once the law with the task
    back predicts at most ``reinsert_depth``; "cost", remove when the predicted V exceeds
    ``removal_cost`` and re-insert once V <= ``reinsert_cost``; ``protected``: the tasks
    never removed (the centre keeps the target in the image)."""

    push_speed: float = 0.01
    removal_cost: float = 2e-3
    reinsert_cost: float = 5e-4
    reinsert_speed: float = 0.01
    min_interval: float = 1.0
    reinsert_horizon: float = 1.0
    band_growth_rate: float = 0.02
    rho: float = 0.1
    max_rho: float = 0.45
    exchange_sigma: float = 0.05
    check_period: float = 0.1
    speed_scale: float = 0.01
    null_gradient: float = 1e-6
    removal_rule: str = "sum"
    damping_threshold: float = DEFAULT_DAMPING_THRESHOLD
    rank_tolerance: float = DEFAULT_RANK_TOLERANCE
    record_directions: bool = True
    trigger: str = "stop"
    removal_depth: float = 1.0
    reinsert_depth: float = 1.0
    protected: frozenset[str] = frozenset()
    push_rule: str = "law"
    stall_window: float = 1.0
    stall_progress: float = 0.05
    stall_residual: float = 1e-3


@dataclass
class SupervisorState:
    """The policy's memory: ``directions`` task -> unit cost gradient (n,) at its removal;
    ``exchanged`` tasks that left by exchange; the widened band ``band_rho`` (n,) of the
    joints ``band_joints`` (None: the fixed ρ), ``band_growing``; stamps [s] of the last
    stack event, of the last look-ahead and of the last cycle; ``holding``/``hold_reason``;
    ``stall_since`` (stamp [s], ‖e‖) when the "stall" trigger's window began."""

    directions: dict[str, np.ndarray] = field(default_factory=dict)
    exchanged: set[str] = field(default_factory=set)
    band_rho: np.ndarray | None = None
    band_joints: np.ndarray | None = None
    band_growing: bool = False
    last_event: float = -math.inf
    last_check: float = -math.inf
    last_stamp: float | None = None
    holding: bool = False
    hold_reason: str | None = None
    stall_since: tuple[float, float] | None = None


# ----------------------------------------------------------------------------- rules
class Rule:
    """A named part of the policy (module doc); stateless, it reads the supervisor."""

    name: ClassVar[str]


class Push(Rule):
    name = "push"

    def propose(self, sup: Supervisor, snap: Snapshot) -> Decision | None:
        s = sup.settings
        speed, what = (snap.stack_speed, " of the stack") if s.push_rule == "stack" else (snap.speed, "")
        if snap.pending and not snap.removed and speed < s.push_speed:
            reason = f"‖q̇{what}‖={speed:.4g} < push threshold {s.push_speed:.4g}"
            chosen = snap.choose(snap.pending) if snap.choose is not None and len(snap.pending) > 1 else None
            if chosen is None:
                return Decision((Action(EventKind.PUSH, snap.pending[0], reason),))
            return Decision((Action(EventKind.PUSH, chosen[0], f"{reason}; {chosen[1]}"),))
        return None


class Rising(Rule):
    name = "rising"

    def allows(self, snap: Snapshot) -> bool:
        """The cost rises: V(q(t + Δt)) > V(q)."""
        return snap.predicted_cost > snap.cost


class Remove(Rule):
    """The paper's removal (section 4.1, eq. 20): a task leaves when the prediction
    V(q + Δt q̇) exceeds the removal threshold *and* the projected gradient can no longer
    act, ‖P_k g‖ <= ``null_gradient`` · ‖g‖.

    The second condition is the purpose the paper gives the stack controller: the projected
    gradient keeps the robot off the obstacles "tant que cela est possible", and the stack
    is modified "lorsque la méthode du gradient projeté n'est pas suffisante" (end of its
    section 3), i.e. when the stack leaves no degree of freedom to the avoidance; at its
    removal (Fig. 7, event 4) "à cause du manque de ddl, le gradient projeté est nul".
    V above a threshold alone also fires while P_k g still has freedom: from a start inside
    the avoidance zones (V above the threshold from the first cycle) it removes the only
    task of the stack, and after a push it removes a task that the projected gradient
    would have kept off the limit (docs/controller.md, "When to remove")."""

    name = "remove"

    def blocked(self, sup: Supervisor, snap: Snapshot) -> bool:
        """The stack leaves the avoidance no freedom: ‖P_k g‖ <= ``null_gradient`` · ‖g‖."""
        return snap.projected_gradient <= sup.settings.null_gradient * snap.criteria.gradient_norm

    def danger(self, sup: Supervisor, snap: Snapshot) -> str | None:
        """The prediction of eq. 20 in words when it calls for a removal, else None."""
        s = sup.settings
        if s.trigger == STALL:
            return self.stall(sup, snap)
        if s.trigger == "stop":
            if not snap.depth_ahead >= s.removal_depth:
                return None
            return (
                f"the law's prediction q+Δt·q̇ reaches {snap.depth_ahead:.3g} of joint {snap.depth_joint}'s "
                f"avoidance band (>= {s.removal_depth:g}; 1 = its limit)"
            )
        if not snap.predicted_cost > s.removal_cost:
            return None
        return f"V(q+Δt·q̇)={snap.predicted_cost:.4g} > threshold {s.removal_cost:.4g} (V(q)={snap.cost:.4g})"

    @staticmethod
    def stall(sup: Supervisor, snap: Snapshot) -> str | None:
        """The "stall" trigger in words when it fires, else None (its window restarts
        whenever ‖e‖ falls by ``stall_progress``, no bound is active or a task is pending)."""
        s, st = sup.settings, sup.state
        if snap.bound_joint < 0 or snap.pending or not snap.residual > s.stall_residual:
            st.stall_since = None
            return None
        since = st.stall_since
        if since is None or snap.residual < (1.0 - s.stall_progress) * since[1]:
            st.stall_since = (snap.stamp, snap.residual)
            return None
        if snap.stamp - since[0] < s.stall_window:
            return None
        return (
            f"stall: ‖e‖={snap.residual:.3g} has not fallen by {s.stall_progress:.0%} in {snap.stamp - since[0]:.3g} s "
            f"(from {since[1]:.3g}) while joint {snap.bound_joint}'s damped bound is active"
        )

    def propose(self, sup: Supervisor, snap: Snapshot) -> Decision | None:
        s = sup.settings
        if not (snap.stack and snap.criteria is not None):
            return None
        danger = self.danger(sup, snap)
        if danger is None:
            return None
        if s.null_gradient < 1.0 and not self.blocked(sup, snap):
            return None
        rising = sup.rules.get("rising")
        if rising is not None and not rising.allows(snap):
            return None
        level = snap.criteria.culprit(skip=[i for i, name in enumerate(snap.stack) if name in s.protected])
        if level is None:
            return None
        culprit = snap.stack[level]
        word = ", rising" if rising is not None else ""
        gate = ""
        if s.null_gradient < 1.0:
            gnorm = snap.criteria.gradient_norm
            gate = f", projected gradient null: ‖P_k g‖={snap.projected_gradient:.3g} <= {s.null_gradient:g}·‖g‖ ({gnorm:.3g})"
        kept = f" (never {', '.join(sorted(s.protected))})" if s.protected else ""
        reason = f"{danger}{word}{gate}; largest {s.removal_rule} score{kept}"
        return Decision((Action(EventKind.REMOVE, culprit, reason),))


class LookAhead(Rule):
    name = "lookahead"

    def climb(self, sup: Supervisor, snap: Snapshot, probe: Probe, direction: np.ndarray) -> float:
        """V at q + H q̇_with counted on the joints and sides of ``direction`` [units of V]."""
        return sup.cost.directed_value(snap.q + sup.settings.reinsert_horizon * probe.qdot_new, direction)


class BandGrowth(Rule):
    name = "band_growth"

    def grow(self, sup: Supervisor, dt: float) -> None:
        """Widen the band of the joints that caused the removal by rate · ``dt`` [s]."""
        st, s = sup.state, sup.settings
        st.band_rho = np.where(st.band_joints, np.minimum(st.band_rho + s.band_growth_rate * dt, s.max_rho), st.band_rho)


class Exchange(Rule):
    name = "exchange"

    def partner(self, sup: Supervisor, task: str, probe: Probe, direction: np.ndarray):
        """(partner, its C2, σ_min of the task's level) when ``task`` must go back in
        exchange, else None."""
        s = sup.settings
        sigma = probe.sigma_min[probe.level]
        if sigma >= s.exchange_sigma or task in sup.state.exchanged or len(probe.stack) < 2:
            return None
        others = [i for i in range(len(probe.stack)) if i != probe.level]
        crit = removal_criteria(
            np.concatenate([probe.jacobians[i] for i in others]),
            [probe.errors[i].shape[0] for i in others],
            np.concatenate([probe.errors[i] for i in others]),
            direction,
            [probe.gains[i] for i in others],
            speed_scale=s.speed_scale,
            damping_threshold=s.damping_threshold,
            rank_tolerance=s.rank_tolerance,
        )
        k = int(np.argmax(crit.c2))
        return probe.stack[others[k]], float(crit.c2[k]), sigma


class Reinsert(Rule):
    name = "reinsert"

    def propose(self, sup: Supervisor, snap: Snapshot) -> Decision | None:
        s, st = sup.settings, sup.state
        if not snap.removed:
            return None
        remaining = snap.stack_speed if st.band_rho is not None else snap.speed
        if not remaining < s.reinsert_speed:
            return None
        task = snap.removed[-1]
        if s.trigger != "cost":
            return self._stop_passed(sup, snap, task, remaining)
        if not snap.cost <= s.reinsert_cost:
            return None
        direction = st.directions.get(task)
        partner = None
        if direction is None:
            detail = "no limit direction to check"
        else:
            check = sup.look_ahead(snap)
            if check is None:
                return None  # not now: it would climb back, or it cannot be evaluated
            climb, probe = check
            detail = "no look-ahead" if climb is None else (
                f"look-ahead with it back: V(q+{s.reinsert_horizon:g}s·q̇_with) towards the limit it left "
                f"= {climb:.3g} <= {s.reinsert_cost:.3g}"
            )
            exchange = sup.rules.get("exchange")
            found = exchange.partner(sup, task, probe, direction) if exchange is not None else None
            if found is not None:
                partner, c2, sigma = found
                detail += (
                    f"; σ_min(J̃_{task})={sigma:.3g} < {s.exchange_sigma:.3g}: exchanged with "
                    f"{partner}, the task blocking the least of the limit direction (C2={c2:.3g})"
                )
        reason = (
            f"danger passed: V(q)={snap.cost:.4g} <= {s.reinsert_cost:.4g} and "
            f"‖q̇‖={remaining:.4g} < {s.reinsert_speed:.4g}; {detail}"
        )
        back = Action(EventKind.REINSERT, task, reason)
        if partner is None:
            return Decision((back,))
        return Decision((Action(EventKind.REMOVE, partner, f"exchange with {task}: {detail}", exchange_for=task), back))

    @staticmethod
    def _stop_passed(sup: Supervisor, snap: Snapshot, task: str, remaining: float) -> Decision | None:
        """The "stop" trigger's re-insertion: the remaining stack has converged and the law
        with ``task`` back predicts at most ``reinsert_depth`` of a band over the re-insertion
        horizon (:meth:`Supervisor.look_ahead`; while it does not, the band grows with ``band_growth``)."""
        s = sup.settings
        check = sup.look_ahead(snap)
        if check is None:
            return None
        depth, _ = check
        reason = (
            f"danger passed: the rest of the stack has converged (‖q̇‖={remaining:.4g} < {s.reinsert_speed:.4g}) "
            f"and the law with {task} back predicts {depth:.3g} of a band <= {s.reinsert_depth:g} "
            f"over {s.reinsert_horizon:.3g} s"
        )
        return Decision((Action(EventKind.REINSERT, task, reason),))


class MinInterval(Rule):
    name = "min_interval"

    def allows(self, sup: Supervisor, snap: Snapshot) -> bool:
        """At least ``min_interval`` [s] since the last stack event."""
        return snap.stamp - sup.state.last_event >= sup.settings.min_interval - 1e-12


class Hold(Rule):
    name = "hold"

    def decide(self, sup: Supervisor, snap: Snapshot) -> Decision:
        st = sup.state
        if snap.lost is not None:
            if not st.holding or snap.lost != st.hold_reason:
                return Decision((Action(EventKind.HOLD, "", snap.lost),))
            return NOTHING  # still holding, for the same reason
        if st.holding:
            return Decision((Action(EventKind.RESUME, "", "features available again"),))
        return NOTHING


#: every rule, by name (module doc)
RULES: dict[str, type[Rule]] = {
    r.name: r for r in (Push, Remove, Rising, Reinsert, LookAhead, BandGrowth, Exchange, MinInterval, Hold)
}
RULE_NAMES: tuple[str, ...] = tuple(RULES)
#: the paper's plain policy: no "rising" condition, no look-ahead, band growth, exchange or
#: minimum interval between events (each an extension, an option)
PAPER_RULES: tuple[str, ...] = ("push", "remove", "reinsert", "hold")
#: the default policy (``ServoConfig.rules``): the paper's plain rules with the band growth
#: (a joint's band widens while the task it left for waits, so that it can come back)
DEFAULT_RULES: tuple[str, ...] = ("push", "remove", "reinsert", "hold", "band_growth")
#: when a task leaves (:attr:`SupervisorSettings.trigger`): "stop" (the law's prediction
#: reaches a joint limit) or "cost" (the predicted V exceeds a threshold)
TRIGGERS: tuple[str, ...] = ("stop", "cost")
#: the ``hqp+stack`` variant's trigger: a stall against a bound of its hard level
STALL = "stall"
#: the rules that propose a stack event, in the order they are tried
_PROPOSERS = ("remove", "reinsert", "push")


def check_rules(rules: Iterable[str]) -> frozenset[str]:
    """``rules`` as a frozenset of known names; ConfigError naming the unknown ones."""
    names = frozenset(rules)
    unknown = sorted(names - set(RULES))
    if unknown:
        raise ConfigError("rules", sorted(names), f"unknown rule(s) {unknown}; known: {list(RULES)}")
    return names


class Supervisor:
    """The policy (module doc): ``settings`` (:class:`SupervisorSettings`), ``cost`` the
    joint-limit cost (for the look-ahead), ``rules`` the names switched on (default all).

    Per cycle the controller calls :meth:`advance`, reads :meth:`law_band` for its
    avoidance gradient, calls :meth:`decide` and reports every action it applied with
    :meth:`record`."""

    def __init__(self, settings: SupervisorSettings, cost: JointLimitCost, rules: Iterable[str] = RULE_NAMES) -> None:
        if settings.trigger not in (*TRIGGERS, STALL):
            raise ConfigError("trigger", settings.trigger, f"one of {(*TRIGGERS, STALL)}")
        self.settings = settings
        self.cost = cost
        names = check_rules(rules)
        self.rules: dict[str, Rule] = {name: cls() for name, cls in RULES.items() if name in names}
        self._proposers = [self.rules[name] for name in _PROPOSERS if name in self.rules]
        self._interval = self.rules.get("min_interval")
        looks = "lookahead" in names or settings.trigger != "cost"  # the "stop"/"stall" re-insertion always looks ahead
        self._grows = "band_growth" in names and looks and settings.band_growth_rate > 0.0
        self.state = SupervisorState()

    def enabled(self, name: str) -> bool:
        return name in self.rules

    def reset(self) -> None:
        self.state = SupervisorState()

    @property
    def holding(self) -> bool:
        return self.state.holding

    @property
    def hold_reason(self) -> str | None:
        return self.state.hold_reason

    # ------------------------------------------------------------------ every cycle
    def advance(self, t: float, any_removed: bool) -> np.ndarray | None:
        """A new cycle at ``t`` [s]: the band grows while it must (``band_growth``); returns
        :meth:`law_band` for this cycle's law."""
        st = self.state
        last, st.last_stamp = st.last_stamp, t
        if st.band_rho is None:
            return None
        if st.band_growing and any_removed and last is not None:
            self.rules["band_growth"].grow(self, max(t - last, 0.0))
        return self.law_band()

    def law_band(self) -> np.ndarray | None:
        """The per-joint ρ (n,) of the law's avoidance gradient while the band is widened,
        None for the fixed ρ."""
        st = self.state
        if st.band_rho is None or not st.band_growing and not np.any(st.band_rho != self.settings.rho):
            return None
        return st.band_rho

    def band_after_reinsert(self, still_removed: int) -> np.ndarray | None:
        """The ρ (n,) of the avoidance gradient a re-inserted task's law would have (its probe):
        the fixed ρ (None) once no task is out (``still_removed`` = 0), else :meth:`law_band`."""
        return None if still_removed == 0 else self.law_band()

    def resume(self, snap: Snapshot) -> Decision:
        """At the start of a cycle whose features are usable: the "resume" of a hold (the law
        restarts continuously from the velocity sent), nothing when not holding."""
        return self.decide(snap) if self.state.holding else NOTHING

    def decide(self, snap: Snapshot) -> Decision:
        """The decision for ``snap``: hold/resume while the features are lost or were,
        else at most one stack event (an exchange is two actions)."""
        if snap.lost is not None or self.state.holding:
            hold = self.rules.get("hold")
            if hold is None:
                raise FeaturesUnavailable(snap.lost or "features lost")
            return hold.decide(self, snap)
        st, s = self.state, self.settings
        if st.band_growing and snap.removed and snap.stamp - st.last_check >= s.check_period - 1e-12:
            self.look_ahead(snap)  # stops the growth as soon as it passes
        interval = self._interval
        if interval is not None and not interval.allows(self, snap):
            return NOTHING
        for rule in self._proposers:
            decision = rule.propose(self, snap)
            if decision is not None:
                return decision
        return NOTHING

    def look_ahead(self, snap: Snapshot) -> tuple[float | None, Probe] | None:
        """The look-ahead of the last removed task: None when it would drive back into
        the limit it left (the band then grows) or cannot be evaluated now, else (what
        it predicts, or None without the ``lookahead`` rule; the probe).  With the "stop"
        trigger the prediction is the depth of q + Δt q̇_with in the bands (it must stay
        <= ``reinsert_depth``), with "cost" V ahead on the limit's side (<= the
        re-insertion threshold)."""
        st = self.state
        task = snap.removed[-1]
        stop = self.settings.trigger != "cost"
        direction = st.directions.get(task)
        probe = snap.probe(task) if (stop or direction is not None) and snap.probe is not None else None
        if probe is None:
            return None
        st.last_check = st.last_stamp if st.last_stamp is not None else 0.0
        if stop:
            climb = self.cost.depth_ahead(snap.q, probe.qdot_new, self.settings.reinsert_horizon)[0]
            limit = self.settings.reinsert_depth
        else:
            rule = self.rules.get("lookahead")
            climb = None if rule is None else rule.climb(self, snap, probe, direction)
            limit = self.settings.reinsert_cost
        if climb is not None and climb > limit:
            st.band_growing = self._grows and st.band_rho is not None
            return None
        st.band_growing = False
        return climb, probe

    # ------------------------------------------------------------------ feedback
    def record(self, action: Action, stamp: float, gradient: np.ndarray, any_removed: bool) -> None:
        """The controller applied ``action`` at ``stamp`` [s]; ``gradient`` the cost
        gradient g (n,) of eq. 38 at that cycle, ``any_removed`` whether tasks are still out."""
        st = self.state
        kind = action.kind
        if kind is EventKind.HOLD:
            st.holding, st.hold_reason = True, action.reason
            return
        if kind is EventKind.RESUME:
            st.holding, st.hold_reason = False, None
            return
        st.last_event = stamp
        st.stall_since = None  # a new stack: a new window
        if kind is EventKind.REMOVE:
            gn = math.sqrt(float(gradient.dot(gradient)))
            if gn > 0.0 and self.settings.record_directions:
                st.directions[action.task] = gradient / gn
                if st.band_rho is None:
                    st.band_rho = np.full(gradient.shape[0], self.settings.rho)
                    st.band_joints = np.abs(gradient) == np.max(np.abs(gradient))  # the joint that caused it
                st.band_growing = self._grows  # until the law with it back no longer climbs
            if action.exchange_for is not None:  # goes back by the plain rule
                st.directions.pop(action.task, None)
                st.band_growing = False
                st.exchanged.add(action.task)
        elif kind is EventKind.REINSERT:
            st.directions.pop(action.task, None)
            st.exchanged.discard(action.task)
            if not any_removed:  # every task back: the band of the paper again
                st.band_rho = st.band_joints = None
                st.band_growing = False
