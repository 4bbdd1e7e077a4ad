"""ServoController: the stack controller end to end on a synthetic plant (pure math).

The plant (tests/control_plant.py) reads six joints as features through a polar map,
so that turning θ at a fixed radius drives joint 2 across its avoidance band: the
situation of the paper's fourth task.
"""

import math

import control_plant as plant
import numpy as np
import pytest

from controller.exceptions import ConfigError, ShapeError, StackError
from controller.servo import (
    ControlInputs,
    EventKind,
    ServoConfig,
    ServoController,
    Variant,
)
from controller.supervisor import RULE_NAMES
from hal.arm.limits import JointLimits
from controller.tasks import Task

#: the paper's removal mechanism on the plant: the cost trigger, a fixed avoidance gain, no
#: protected task, α's wrapped error, the push on the whole law and fixed gains (the defaults'
#: stop trigger, push rule and adaptive gain have their own tests below)
BASE = dict(control_period=0.01, gain=1.0, push_speed_threshold=0.02, removal_cost_threshold=2e-4, avoidance_gain=10.0,
            removal_trigger="cost", avoidance_rule="fixed", protected_tasks=(), alpha_branch="shortest",
            removal_null_gradient=1e-6, rules=RULE_NAMES, push_rule="law", gain_rule="fixed")


def make(variant="full", **overrides):
    cfg = ServoConfig(variant=variant, **{**BASE, **overrides})
    return ServoController.for_features(cfg, plant.LIMITS, plant.S_STAR)


@pytest.fixture(scope="module")
def full_run():
    controller = make("full")
    return controller, *plant.run(controller, duration=25.0)


@pytest.fixture(scope="module")
def gradient_run():
    controller = make("stack+gradient")
    return controller, *plant.run(controller, duration=25.0)


def stack_events(controller):
    return [(e.kind, e.task) for e in controller.events if e.kind.is_stack_event]


def test_full_pushes_in_order_removes_and_reinserts_then_converges(full_run):
    controller, times, qs, outs = full_run
    P, R, I = EventKind.PUSH, EventKind.REMOVE, EventKind.REINSERT
    assert stack_events(controller) == [
        (P, "centre"), (P, "alpha"), (P, "area"), (P, "third_order"), (R, "area"), (I, "area"),
    ]
    removal = next(e for e in controller.events if e.kind is R)
    assert removal.predicted_cost > BASE["removal_cost_threshold"]
    assert set(removal.criteria) == {"centre", "alpha", "area", "third_order"}
    assert max(removal.criteria, key=lambda k: removal.criteria[k]["score"]) == "area"
    assert "V(q+Δt·q̇)" in removal.reason
    reinsertion = next(e for e in controller.events if e.kind is I)
    assert "look-ahead with it back" in reinsertion.reason  # the law with area back leaves the limit
    final = outs[-1]
    assert final.converged and final.stack == ("centre", "alpha", "area", "third_order")
    for status in final.tasks:
        assert np.linalg.norm(status.error) < 0.02, status
    np.testing.assert_allclose(qs[-1][2:4], plant.polar(0.85, 70.0), atol=0.02)


def test_removal_keeps_the_robot_out_of_the_band_better_than_the_gradient_alone(full_run, gradient_run):
    _, _, _, outs_full = full_run
    ctrl_g, _, _, outs_g = gradient_run
    assert not any(e.kind is EventKind.REMOVE for e in ctrl_g.events)
    assert outs_g[-1].converged
    worst_full = max(o.cost for o in outs_full)
    worst_grad = max(o.cost for o in outs_g)
    assert worst_full < 0.75 * worst_grad


def test_prediction_uses_the_velocity_sent(full_run):
    controller, times, qs, outs = full_run
    for k in range(0, len(outs), 97):
        o = outs[k]
        assert o.predicted_cost == pytest.approx(controller.cost.value(qs[k] + controller.horizon * o.qdot))


def test_status_reports_criteria_and_singular_values(full_run):
    _, _, _, outs = full_run
    o = outs[-1]
    assert [t.name for t in o.tasks] == list(o.stack)
    assert all(t.sigma_min > 0 and t.rank == t.error.shape[0] for t in o.tasks)
    assert set(o.errors) == set(o.stack)
    mid = next(o for o in outs if o.cost > 0 and len(o.tasks) == 4)
    assert all(math.isfinite(t.c1) and t.c2 >= 0 for t in mid.tasks)


def _event_steps(outs):
    """Per stack event after the start: (change of q̇_law into the event cycle k,
    change from k to k+1, when the new stack takes over)."""
    law = np.array([o.qdot_law for o in outs])
    steps = np.linalg.norm(np.diff(law, axis=0), axis=1)
    cycles = [k for k, o in enumerate(outs) if o.stack_events and o.stamp > 0]
    return [(steps[k - 1], steps[k]) for k in cycles]


def test_continuity_at_push_removal_and_reinsertion(full_run):
    controller, _, _, outs = full_run
    with_c = _event_steps(outs)
    assert len(with_c) == 5  # 3 pushes after the first, 1 removal, 1 re-insertion
    ctrl_nc = make("full", continuity=False)
    _, _, outs_nc = plant.run(ctrl_nc, duration=25.0)
    assert stack_events(ctrl_nc)[:4] == stack_events(controller)[:4]
    without = _event_steps(outs_nc)
    mu_dt = controller.mu * controller.config.control_period
    for (into, after), (_, jump) in zip(with_c[:3], without[:3]):  # the pushes: same states
        assert into < 0.02  # the event cycle itself sends the old law (exact continuity at τ)
        # afterwards the law moves at the rate μ of the transient: a fraction μ·Δt of the
        # jump that the stack change alone would cause (→ 0 with the period)
        assert after <= 1.1 * mu_dt * jump + 0.02
    assert max(jump for _, jump in without) > 1.0  # [rad/s]: what continuity removes
    for into, after in with_c:
        assert into < 0.02 and after < 0.25


def test_transient_decays_at_rate_mu(full_run):
    controller, _, _, outs = full_run
    mu, dt = controller.mu, controller.config.control_period
    assert mu == pytest.approx(10 * BASE["gain"])
    k0 = next(k for k, o in enumerate(outs) if any(e.kind is EventKind.REMOVE for e in o.events))
    norms = [np.linalg.norm(outs[k].transient) for k in range(k0 + 1, k0 + 40)]
    assert norms[0] > 1e-3
    ratios = np.array(norms[1:]) / np.array(norms[:-1])
    np.testing.assert_allclose(ratios, math.exp(-mu * dt), rtol=1e-9)
    # much shorter than the convergence (1/λ): gone long before the next event
    assert 5.0 / mu < 1.0 / BASE["gain"]


def test_classical_variant_pushes_everything_at_once():
    controller = make("classical")
    _, qs, outs = plant.run(controller, duration=12.0)
    assert stack_events(controller) == [(EventKind.PUSH, "all_features")]
    assert outs[-1].converged
    np.testing.assert_allclose(qs[-1][2:4], plant.polar(0.85, 70.0), atol=0.02)


@pytest.mark.parametrize("variant", ["classical", "stack", "full"])
def test_not_converged_before_any_task_has_acted(variant):
    """The first cycle's law has no task yet (q̇_new = 0): that is not convergence."""
    controller = make(variant)
    _, _, outs = plant.run(controller, duration=0.05)
    assert not any(out.converged for out in outs)


def test_stack_variant_has_no_avoidance():
    q = plant.Q_START.copy()
    q[4] = 0.95  # joint 4 deep in its band; it is free until the last task is pushed
    a = make("stack").step(plant.inputs(0.0, q, np.zeros(6)))
    b = make("stack+gradient").step(plant.inputs(0.0, q, np.zeros(6)))
    # the first cycle's law equals the measured velocity (continuity); q̇_new = law - transient
    np.testing.assert_allclose(a.qdot_law, 0.0, atol=1e-12)
    assert (b.qdot_law - b.transient)[4] < -0.5  # pushed back from the limit: -κ P g
    assert abs((a.qdot_law - a.transient)[4]) < 1e-12


def test_requests_act_at_any_level_with_continuity():
    controller = make("stack")
    q, qdot = plant.Q_START.copy(), np.zeros(6)
    dt = controller.config.control_period
    t = 0.0
    for _ in range(700):  # until centre, alpha and area are in
        out = controller.step(plant.inputs(t, q, qdot))
        qdot = out.qdot
        q = q + dt * qdot
        t += dt
        if len(controller.stack) == 3:
            break
    assert controller.stack == ("centre", "alpha", "area")
    controller.request_remove("alpha")  # a middle level
    prev = out.qdot_law
    out = controller.step(plant.inputs(t, q, qdot))
    assert [(e.kind, e.task, e.level) for e in out.events] == [(EventKind.REMOVE, "alpha", 1)]
    assert controller.stack == ("centre", "area") and controller.removed == ("alpha",)
    assert np.linalg.norm(out.qdot_law - prev) < 0.05
    controller.request_reinsert("alpha")
    out = controller.step(plant.inputs(t + dt, q, qdot))
    assert [(e.kind, e.task, e.level) for e in out.events] == [(EventKind.REINSERT, "alpha", 1)]
    assert controller.stack == ("centre", "alpha", "area")
    with pytest.raises(StackError):
        controller.request_remove("third_order")
    with pytest.raises(StackError):
        controller.request_reinsert("centre")
    controller.request_push("third_order")
    out = controller.step(plant.inputs(t + 2 * dt, q, qdot))
    assert controller.stack[-1] == "third_order" and controller.pending == ()


def test_lost_target_ramps_to_zero_then_resumes_continuously():
    controller = make("full")
    times, qs, outs = plant.run(controller, duration=8.0, lost=(2.0, 4.0))
    lost = [o for o in outs if o.holding]
    assert lost and all(o.hold_reason == "target occluded" for o in lost)
    holds = [e for e in controller.events if e.kind is EventKind.HOLD]
    assert len(holds) == 1 and holds[0].reason == "target occluded" and holds[0].stamp == pytest.approx(2.0)
    speeds = np.array([np.linalg.norm(o.qdot) for o in lost])
    assert speeds[0] > 0.05 and np.all(speeds[-50:] < 1e-9)  # ramped down to rest
    acc = np.abs(np.diff(np.array([o.qdot for o in outs]), axis=0)) / controller.config.control_period
    assert np.all(acc <= plant.LIMITS.a_max * (1 + 1e-6))  # no step, even when the target is lost
    resume = [e for e in controller.events if e.kind is EventKind.RESUME]
    assert len(resume) == 1 and resume[0].stamp == pytest.approx(4.0)
    k = next(i for i, o in enumerate(outs) if o.stamp >= 4.0 - 1e-9)
    assert np.linalg.norm(outs[k].qdot_law - outs[k - 1].qdot) < 1e-9  # law restarts from the sent velocity


def test_bad_inputs_hold_or_raise_specific_errors():
    controller = make("full")
    with pytest.raises(ShapeError):
        controller.step(ControlInputs(0.0, np.zeros(5)))
    out = controller.step(ControlInputs(0.0, np.full(6, np.nan)))
    assert out.holding and "non-finite" in out.hold_reason and np.all(out.qdot == 0.0)
    f = plant.features(plant.Q_START)
    bad = plant.Features(f.s, f.L * np.nan)
    out = controller.step(ControlInputs(0.01, plant.Q_START, features=bad, camera_jacobian=np.eye(6)))
    assert out.holding and "non-finite" in out.hold_reason
    out = controller.step(ControlInputs(0.02, plant.Q_START, features=f, camera_jacobian=np.eye(6)[:, :5]))
    assert out.holding and "columns" in out.hold_reason


@pytest.mark.parametrize(
    "field,value",
    [("variant", "bogus"), ("control_period", 0.0), ("rho", 0.8), ("removal_rule", "max"), ("gains", {"alpha": -1.0}), ("avoidance_gain", -1.0),
     ("band_growth_rate", -0.1), ("max_rho", 0.6), ("exchange_sigma", -1.0), ("reinsert_horizon", -1.0)],
)
def test_bad_config_raises_config_error(field, value):
    with pytest.raises(ConfigError) as err:
        ServoConfig(**{field: value})
    assert field in err.value.field


def test_variant_flags():
    assert not Variant.CLASSICAL.pushes and Variant.STACK.pushes
    assert Variant.STACK_GRADIENT.avoids and not Variant.STACK.avoids
    assert Variant.FULL.removes and not Variant.STACK_GRADIENT.removes


class LinearTask(Task):
    """e = a·q - b (one row), J = a: a joint-space task for constructed situations."""

    def __init__(self, name, a, b, gain=1.0):
        super().__init__(name, gain)
        self.a = np.asarray(a, dtype=float).reshape(1, -1)
        self.b = float(b)

    @property
    def dim(self):
        return 1

    def evaluate(self, inputs):
        return self.a @ inputs.q - self.b, self.a


@pytest.mark.parametrize("rule,expected", [("sum", "e3"), ("c1", "e3"), ("c2", "e1")])
def test_controller_removes_the_task_driving_into_the_limit_like_fig_1(rule, expected):
    """Three tasks, the robot inside joint 1's avoidance band (g along +q1, "obstacle
    above").  e1 is nearly along g and almost done, drifting away from the obstacle; e2
    is nearly orthogonal to g; e3 drives into it, and so does the whole stack (q̇_1 > 0).
    C2 alone would blame e1 (more aligned with g); the controller's combined rule removes
    e3, the task driving into the obstacle."""
    limits = JointLimits(-np.ones(3), np.ones(3), np.ones(3), np.full(3, 10.0), np.full(3, 100.0))
    q = np.array([0.0, 0.85, 0.0])  # q1 past its threshold 0.8
    a1, a2, a3 = (0.2, 1.0, 0.0), (1.0, 0.0, 0.05), (0.25, 1.0, 1.0)
    tasks = [
        LinearTask("e1", a1, np.dot(a1, q) - 0.001),  # e1 = +0.001: drifts down (-q1)
        LinearTask("e2", a2, np.dot(a2, q) - 0.02),
        LinearTask("e3", a3, np.dot(a3, q) + 0.3),  # e3 = -0.3: moves up, into the limit
    ]
    cfg = ServoConfig(
        variant="full", control_period=0.01, gain=1.0, removal_cost_threshold=1e-4, push_speed_threshold=1e-3, removal_rule=rule,
        removal_trigger="cost", protected_tasks=(), avoidance_rule="fixed", removal_null_gradient=1e-6, rules=RULE_NAMES,
    )
    controller = ServoController(cfg, limits, tasks)
    controller.request_push("e2")
    controller.request_push("e3")
    removed = None
    for k in range(200):  # the robot held still: only the decision is under test
        out = controller.step(ControlInputs(k * 0.01, q, np.zeros(3)))
        for e in out.events:
            if e.kind is EventKind.REMOVE:
                removed = e
        if removed:
            break
    assert removed is not None and removed.task == expected
    crit = removed.criteria
    assert min(crit, key=lambda name: crit[name]["c2"]) == "e1"  # C2 alone: the wrong one
    assert max(crit, key=lambda name: crit[name]["c1"]) == "e3"
    assert crit["e1"]["c1"] < 0


def test_target_lost_from_the_start_then_found():
    controller = make("full")
    _, _, outs = plant.run(controller, duration=1.0, lost=(0.0, 0.5))
    assert outs[0].holding and outs[0].stack == () and outs[0].pending[0] == "centre"
    kinds = [(e.kind, e.task) for e in controller.events]
    assert kinds[:3] == [(EventKind.HOLD, ""), (EventKind.RESUME, ""), (EventKind.PUSH, "centre")]
    resume = controller.events[1]
    assert resume.stamp == pytest.approx(0.5)
    assert not outs[-1].holding and outs[-1].stack == ("centre",)


def test_reset_starts_afresh():
    controller = make("stack")
    plant.run(controller, duration=4.0)
    assert len(controller.stack) >= 2
    controller.reset()
    assert controller.stack == () and controller.events == [] and len(controller.pending) == 4
    out = controller.step(plant.inputs(100.0, plant.Q_START, np.zeros(6)))
    assert out.stack == ("centre",) and out.events[0].reason == "start"


class FlakyTask(LinearTask):
    """A task that cannot be evaluated while ``available`` is False."""

    available = False

    def evaluate(self, inputs):
        if not self.available:
            from controller.tasks import FeaturesUnavailable

            raise FeaturesUnavailable("sensor not ready")
        return super().evaluate(inputs)


def test_a_task_that_cannot_be_evaluated_waits_to_enter_the_stack():
    limits = JointLimits(-np.ones(2), np.ones(2), np.ones(2), np.full(2, 10.0), np.full(2, 100.0))
    first = LinearTask("first", (1.0, 0.0), 0.0)
    flaky = FlakyTask("flaky", (0.0, 1.0), 0.0)
    cfg = ServoConfig(variant="stack", control_period=0.01, gain=1.0, push_speed_threshold=0.05)
    controller = ServoController(cfg, limits, [first, flaky])
    q = np.array([0.02, 0.3])
    for k in range(100):  # 'first' converges quickly; 'flaky' cannot be pushed yet
        out = controller.step(ControlInputs(k * 0.01, q, np.zeros(2)))
        q = q + 0.01 * out.qdot
    assert controller.stack == ("first",) and controller.pending == ("flaky",) and not out.holding
    flaky.available = True
    out = controller.step(ControlInputs(1.0, q, np.zeros(2)))
    assert controller.stack == ("first", "flaky") and out.events[0].task == "flaky"


def test_event_records_round_trip(full_run):
    """StackEvent.as_record is the one record format (logs, status messages, results)."""
    controller, *_ = full_run
    from controller.servo import StackEvent

    removal = next(e for e in controller.events if e.kind is EventKind.REMOVE)
    record = removal.as_record()
    assert set(record) == {"time_s", "kind", "task", "level", "reason", "cost", "predicted_cost", "criteria"}
    assert record["kind"] == "remove" and record["task"] == "area" and record["time_s"] == pytest.approx(removal.stamp, abs=1e-6)
    back = StackEvent.from_record({"index": 7, **record})  # extra keys (the node's index) ignored
    assert back.kind is EventKind.REMOVE and back.task == removal.task and back.criteria == record["criteria"]
    assert back.as_record() == record
