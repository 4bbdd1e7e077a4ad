"""The stack controller's policy, rule by rule, on synthetic snapshots (controller.supervisor).

Each rule has a test that passes with the default rules and fails when that rule is
switched off (or neutralised in the code): the exchange, the band growth, the
re-insertion look-ahead and the "rising" condition of the removal among them, which the
closed-loop runs of test_servo.py do not all exercise.
"""

import control_plant as plant
import numpy as np
import pytest

from controller.avoidance import JointLimitCost
from controller.events import EventKind
from controller.exceptions import ConfigError, NonFiniteInput
from controller.law import RemovalCriteria
from controller.servo import ControlInputs, ServoConfig, ServoController
from controller.supervisor import (
    DEFAULT_RULES,
    NOTHING,
    PAPER_RULES,
    RULE_NAMES,
    Action,
    Probe,
    Snapshot,
    Supervisor,
)
from controller.tasks import FeaturesUnavailable, PostureTask
from hal.arm.limits import JointLimits

P, R, I, H, U = EventKind.PUSH, EventKind.REMOVE, EventKind.REINSERT, EventKind.HOLD, EventKind.RESUME
#: three joints on [-1, 1], avoidance thresholds at ±0.8 (ρ = 0.1), Δq = 2
COST = JointLimitCost(-np.ones(3), np.ones(3), 0.1)
#: the thresholds: removal 1e-3, re-insertion 2.5e-4 (¼), speeds 0.01, interval 0.5 s,
#: look-ahead every 0.1 s; the band growth (0.02 /s), the re-insertion horizon (1 s) and
#: the exchange threshold (σ 0.05) are ServoConfig's defaults
#: the cost trigger (the paper's) and no protected task: the stop trigger has its own tests below
BASE = dict(control_period=0.01, push_speed_threshold=0.01, removal_cost_threshold=1e-3, min_event_interval=0.5,
            removal_trigger="cost", protected_tasks=())
Q = np.array([0.7, 0.0, 0.0])  # back inside the band of joint 0
G_AT_REMOVAL = np.array([0.05, 0.0, 0.0])  # joint 0 was past its upper threshold


def supervisor(rules=RULE_NAMES, **config) -> Supervisor:
    """The supervisor a ServoController builds from this configuration."""
    cfg = ServoConfig(**{**BASE, **config}, rules=rules)
    return Supervisor(cfg.supervisor_settings(mu=10.0), COST, cfg.active_rules)


def without(*names):
    return [r for r in RULE_NAMES if r not in names]


def criteria(scores, gnorm=0.05):
    k = len(scores)
    return RemovalCriteria(np.zeros(k), np.zeros(k), np.array(scores, dtype=float), np.zeros(k), gnorm)


def probe(qdot0=-0.1, sigma_b=1.0, stack=("a", "b", "c")):
    """The law with "b" back at level 1: joint 0 moves at ``qdot0``; "a" acts along joint 0
    (it blocks the limit direction: C2 = 0), "c" along joint 2 (C2 = ‖ĝ‖ = 1)."""
    rows = {"a": [[1.0, 0.0, 0.0]], "b": [[0.0, 1.0, 0.0]], "c": [[0.0, 0.0, 1.0]]}
    jacs = tuple(np.array(rows[n]) for n in stack)
    sigma = tuple(sigma_b if n == "b" else 1.0 for n in stack)
    return Probe(stack, stack.index("b"), np.array([qdot0, 0.0, 0.0]), sigma, jacs, tuple(np.array([0.1]) for _ in stack), (1.0,) * len(stack))


def removed_b(sup: Supervisor, t: float = 0.0) -> Supervisor:
    """"b" removed at ``t`` because joint 0 was past its upper threshold."""
    sup.advance(t, True)
    sup.record(Action(R, "b", "limit"), t, G_AT_REMOVAL, True)
    return sup


def back_snapshot(t=1.0, p=None, **fields):
    """Danger passed (V = 0), the remaining stack has converged: "b" may go back."""
    p = probe() if p is None else p
    base = dict(cost=0.0, predicted_cost=0.0, speed=0.5, stack_speed=0.001, stack=("a", "c"), removed=("b",), q=Q, probe=lambda name: p)
    return Snapshot(t, **{**base, **fields})


def kinds(decision):
    return [(a.kind, a.task) for a in decision.actions]


# ----------------------------------------------------------------------------- push
def test_push_the_next_pending_task_when_the_stack_has_converged():
    snap = Snapshot(1.0, speed=0.005, stack=("a",), pending=("b", "c"))
    assert kinds(supervisor().decide(snap)) == [(P, "b")]
    assert not supervisor().decide(snap._replace(speed=0.02, stack_speed=0.02))  # still moving
    assert not supervisor(without("reinsert")).decide(snap._replace(removed=("x",)))  # a task is out
    assert not supervisor(without("push")).decide(snap)


# ----------------------------------------------------------------------------- remove
def test_remove_the_culprit_when_the_predicted_cost_exceeds_the_threshold():
    snap = Snapshot(1.0, cost=1e-3, predicted_cost=2e-3, stack=("a", "b", "c"), criteria=criteria([0.1, 1.2, 0.4]))
    decision = supervisor().decide(snap)
    assert kinds(decision) == [(R, "b")]  # the largest score
    assert "> threshold" in decision.actions[0].reason and "rising" in decision.actions[0].reason
    assert not supervisor().decide(snap._replace(predicted_cost=5e-4))  # under the threshold
    assert not supervisor(without("remove")).decide(snap)


def test_rising_no_removal_while_the_cost_already_falls():
    """V(q + Δt q̇) above the threshold but below V(q): the avoidance already copes."""
    falling = Snapshot(1.0, cost=3e-3, predicted_cost=2e-3, stack=("a", "b"), criteria=criteria([0.1, 1.2]))
    assert not supervisor().decide(falling)
    assert kinds(supervisor(without("rising")).decide(falling)) == [(R, "b")]


def test_remove_only_once_the_projected_gradient_is_null():
    """The paper removes a task when the projected gradient can no longer act (its Fig. 7:
    "à cause du manque de ddl, le gradient projeté est nul"); V above the threshold while
    the stack leaves most of g free (‖P_k g‖ = 0.04 of ‖g‖ = 0.05) removes nothing."""
    free = Snapshot(1.0, cost=1e-3, predicted_cost=2e-3, stack=("a", "b"), criteria=criteria([0.1, 1.2]), projected_gradient=0.04)
    gated = dict(removal_null_gradient=1e-6)  # the paper's mode's gate (off by default)
    assert not supervisor(**gated).decide(free)
    assert kinds(supervisor(**gated).decide(free._replace(projected_gradient=1e-12))) == [(R, "b")]  # null, to rounding
    assert kinds(supervisor().decide(free)) == [(R, "b")]  # the threshold alone


def test_controller_keeps_its_only_task_when_it_starts_inside_an_avoidance_zone():
    """Joint 0 starts past its threshold (V = 5.6e-3 > 1e-3) and the one task acts on joint
    1 only, so P_k g = g: the projected gradient has all its freedom and the task stays (the
    rule on the threshold alone removed it at the first cycle, as from the afma6 starts)."""
    limits = JointLimits(-np.ones(3), np.ones(3), np.ones(3), np.full(3, 10.0), np.full(3, 100.0))
    q = np.array([0.95, 0.0, 0.0])

    def removals(**config):
        cfg = ServoConfig(variant="full", rules=PAPER_RULES, **{**BASE, **config})
        controller = ServoController(cfg, limits, [PostureTask("a", [0.0, 0.5, 0.0], joints=(1,))])
        for k in range(50):  # the robot held still: only the decision is under test
            controller.step(ControlInputs(k * 0.01, q, np.zeros(3)))
        return [e.task for e in controller.events if e.kind is R]

    assert removals(removal_null_gradient=1e-6) == []
    assert removals() == ["a"]  # the gate off (the default), the cost trigger removes it


def test_stop_trigger_removes_when_the_look_ahead_reaches_a_limit_and_never_a_protected_task():
    """The "stop" trigger (the default): a task leaves when the law's prediction q + Δt·q̇
    reaches ``removal_depth`` (1 = the limit) of a joint's band, whatever V; the largest score
    among the tasks not protected (the centre by default: its removal loses the target)."""
    stop = dict(removal_trigger="stop", protected_tasks=("a",))
    near = Snapshot(1.0, cost=1e-5, predicted_cost=1e-5, stack=("a", "b", "c"), criteria=criteria([2.0, 0.4, 1.2]),
                    depth_ahead=1.02, depth_joint=0)
    decision = supervisor(DEFAULT_RULES, **stop).decide(near)
    assert kinds(decision) == [(R, "c")]  # "a" scores highest but is protected
    assert "reaches 1.02 of joint 0's avoidance band" in decision.actions[0].reason
    assert not supervisor(DEFAULT_RULES, **stop).decide(near._replace(depth_ahead=0.98))  # the prediction stops short
    assert kinds(supervisor(DEFAULT_RULES, removal_trigger="stop", protected_tasks=()).decide(near)) == [(R, "a")]
    only_protected = near._replace(stack=("a",), criteria=criteria([2.0]))
    assert not supervisor(DEFAULT_RULES, **stop).decide(only_protected)


# ----------------------------------------------------------------------------- reinsert
def test_reinsert_the_last_removed_task_once_the_danger_has_passed():
    decision = removed_b(supervisor()).decide(back_snapshot())
    assert kinds(decision) == [(I, "b")]
    assert "look-ahead with it back" in decision.actions[0].reason
    assert not removed_b(supervisor()).decide(back_snapshot(cost=1e-3))  # V still high
    assert not removed_b(supervisor()).decide(back_snapshot(stack_speed=0.05))  # the rest still moving
    assert not removed_b(supervisor(without("reinsert"))).decide(back_snapshot())


def test_reinsert_without_a_limit_direction_goes_back_by_the_plain_rule():
    sup = supervisor()
    sup.record(Action(R, "b", "requested"), 0.0, np.zeros(3), True)  # g = 0: no direction
    decision = sup.decide(back_snapshot(p=probe(qdot0=0.5), speed=0.001))
    assert kinds(decision) == [(I, "b")] and "no limit direction" in decision.actions[0].reason


def test_lookahead_no_reinsertion_while_the_law_with_it_back_drives_into_the_limit():
    """q + H q̇_with = 0.7 + 0.3 is past the threshold 0.8 of the joint that made it leave."""
    climbing = back_snapshot(p=probe(qdot0=0.3))
    assert not removed_b(supervisor()).decide(climbing)
    assert kinds(removed_b(supervisor(without("lookahead"))).decide(climbing)) == [(I, "b")]
    # the look-ahead counts only the side the removal came from: moving away is fine
    assert kinds(removed_b(supervisor()).decide(back_snapshot(p=probe(qdot0=-0.5)))) == [(I, "b")]


# ----------------------------------------------------------------------------- band growth
def _grow(sup: Supervisor, p: Probe, until: float, start: float = 0.01):
    for t in np.arange(start, until + 1e-9, 0.01):
        sup.advance(float(t), True)
        sup.decide(back_snapshot(float(t), p=p, cost=1e-3))  # not yet time to re-insert
    return sup


def test_band_growth_widens_the_band_of_the_joint_that_caused_the_removal():
    sup = _grow(removed_b(supervisor()), probe(qdot0=0.3), until=1.0)
    band = sup.law_band()
    assert band is not None and band[0] == pytest.approx(0.1 + 0.02 * 1.0, abs=0.001)
    np.testing.assert_array_equal(band[1:], 0.1)  # only the joint of the largest |g|
    # the law's avoidance gradient follows the band: at 0.78 joint 0 is inside it (0.76)
    q = np.array([0.78, 0.0, 0.0])
    assert COST.gradient(q, band)[0] > 0.0 and COST(q)[1][0] == 0.0
    off = _grow(removed_b(supervisor(without("band_growth"))), probe(qdot0=0.3), until=1.0)
    assert off.law_band() is None and off.state.band_rho[0] == 0.1


def test_band_growth_stops_as_soon_as_the_lookahead_passes_and_ends_when_every_task_is_back():
    sup = _grow(removed_b(supervisor()), probe(qdot0=0.3), until=0.5)
    grown = sup.state.band_rho[0]
    _grow(sup, probe(qdot0=-0.1), until=1.5, start=0.51)  # checked every check_period
    assert grown > 0.1 and sup.state.band_rho[0] == pytest.approx(grown, abs=0.0021) and not sup.state.band_growing
    sup.record(Action(I, "b"), 1.6, np.zeros(3), False)
    assert sup.law_band() is None and sup.state.band_rho is None


# ----------------------------------------------------------------------------- exchange
def test_exchange_a_nearly_singular_task_for_the_one_blocking_the_least():
    """"b" would be nearly singular back in the stack (σ_min < exchange_sigma): it goes
    back in exchange for "c", whose null space keeps the limit direction (largest C2)."""
    decision = removed_b(supervisor()).decide(back_snapshot(p=probe(sigma_b=1e-4)))
    assert kinds(decision) == [(R, "c"), (I, "b")]
    assert decision.actions[0].exchange_for == "b" and "exchanged with c" in decision.actions[1].reason
    plain = removed_b(supervisor(without("exchange"))).decide(back_snapshot(p=probe(sigma_b=1e-4)))
    assert kinds(plain) == [(I, "b")]
    assert kinds(removed_b(supervisor()).decide(back_snapshot(p=probe(sigma_b=0.5)))) == [(I, "b")]


def test_an_exchanged_task_goes_back_by_the_plain_rule():
    sup = removed_b(supervisor())
    for action in sup.decide(back_snapshot(p=probe(sigma_b=1e-4))).actions:
        sup.record(action, 1.0, np.zeros(3), True)
    assert sup.state.exchanged == {"c"} and "c" not in sup.state.directions
    decision = sup.decide(back_snapshot(2.0, removed=("c",), stack=("a", "b"), p=probe(qdot0=0.5)))
    assert kinds(decision) == [(I, "c")] and "no limit direction" in decision.actions[0].reason


# ----------------------------------------------------------------------------- min interval
def test_min_interval_between_stack_events():
    def at(sup, t):
        return sup.decide(Snapshot(t, speed=0.0, stack=("a",), pending=("b",)))

    sup = supervisor()
    sup.record(Action(P, "a"), 1.0, np.zeros(3), False)
    assert not at(sup, 1.1) and kinds(at(sup, 1.5)) == [(P, "b")]
    off = supervisor(without("min_interval"))
    off.record(Action(P, "a"), 1.0, np.zeros(3), False)
    assert kinds(at(off, 1.1)) == [(P, "b")]


# ----------------------------------------------------------------------------- hold
def test_hold_while_the_features_are_lost_then_resume():
    sup = supervisor()
    decision = sup.decide(Snapshot(1.0, lost="target occluded"))
    assert kinds(decision) == [(H, "")] and decision.actions[0].reason == "target occluded"
    sup.record(decision.actions[0], 1.0, np.zeros(3), False)
    assert sup.holding and sup.decide(Snapshot(1.01, lost="target occluded")) is NOTHING
    assert kinds(sup.decide(Snapshot(1.02, lost="too_few_dots"))) == [(H, "")]  # a new reason
    assert kinds(sup.decide(Snapshot(1.03))) == [(U, "")]
    with pytest.raises(FeaturesUnavailable):
        supervisor(without("hold")).decide(Snapshot(1.0, lost="target occluded"))


# ----------------------------------------------------------------------------- configuration
def test_rules_are_configured_from_servo_config():
    assert ServoConfig().rules == frozenset(DEFAULT_RULES)
    with pytest.raises(ConfigError) as err:
        ServoConfig(rules=("push", "bogus"))
    assert err.value.field == "rules"
    assert ServoConfig(variant="stack", rules=RULE_NAMES).active_rules == {"push", "min_interval", "hold"}
    assert ServoConfig(variant="stack").active_rules == {"push", "hold"}
    assert ServoConfig(rules=PAPER_RULES).active_rules == set(PAPER_RULES)
    controller = ServoController.for_features(ServoConfig(rules=without("exchange")), plant.LIMITS, plant.S_STAR)
    assert not controller.supervisor.enabled("exchange") and controller.supervisor.enabled("lookahead")


def test_controller_without_push_stays_with_the_first_task():
    cfg = dict(control_period=0.01, gain=4.0, push_speed_threshold=0.05)
    with_push = ServoController.for_features(ServoConfig(variant="stack", **cfg), plant.LIMITS, plant.S_STAR)
    no_push = ServoController.for_features(ServoConfig(variant="stack", rules=without("push"), **cfg), plant.LIMITS, plant.S_STAR)
    plant.run(with_push, duration=0.8)
    plant.run(no_push, duration=0.8)
    assert with_push.stack == ("centre", "alpha") and no_push.stack == ("centre",)


def test_controller_without_hold_raises_on_a_lost_target():
    controller = ServoController.for_features(ServoConfig(rules=without("hold")), plant.LIMITS, plant.S_STAR)
    with pytest.raises(FeaturesUnavailable):
        plant.run(controller, duration=0.1, lost=(0.05, 1.0))
    q = plant.Q_START.copy()
    q[2] = np.nan
    with pytest.raises(NonFiniteInput) as err:
        controller.step(plant.inputs(1.0, q, np.zeros(6)))
    assert err.value.indices == (2,)
