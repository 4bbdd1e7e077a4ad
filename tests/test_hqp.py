"""The hierarchical QP (controller/hqp.py) and the HQP variants on the synthetic plant.

Pure math (seeded): the damper's bounds, the cascade against the stack law of eq. 6-8 when
no bound is active, strict priority and the bounds when some are, every solver against
the others, the fast path against the cascade.  Closed loop (tests/control_plant.py with
the area's goal beyond the radius the arc can turn at: the third-order task must cross
joint 2's limit): ``hqp`` stalls on the bound, ``hqp+stack`` removes the task that blocks
the way round (the area), re-inserts it and converges.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import control_plant as plant
from controller.config import ServoConfig
from controller.exceptions import ConfigError
from controller.hqp import SOLVERS, HierarchicalQP, damper_bounds
from controller.law import solve_stack
from controller.servo import ServoController
from controller.supervisor import Snapshot, Supervisor
from controller.avoidance import JointLimitCost

SIZES = (2, 1, 1, 2)
Q_MIN, Q_MAX, V_MAX = -np.ones(6), np.ones(6), np.full(6, 2.0)


def random_problem(rng, rows=6):
    jac = rng.normal(size=(rows, 6))
    rates = 0.3 * rng.normal(size=rows)
    return jac, rates


def test_damper_bounds_follow_the_formula_and_never_cross():
    q = np.array([0.0, 0.97, -0.97, 1.2, -1.3, 0.5])
    b = damper_bounds(q, Q_MIN, Q_MAX, V_MAX, 2.0, 0.05)
    np.testing.assert_allclose(b.upper[:3], np.minimum(V_MAX[:3], (Q_MAX[:3] - 0.05 - q[:3]) / 2.0))
    np.testing.assert_allclose(b.lower[:3], np.maximum(-V_MAX[:3], (Q_MIN[:3] + 0.05 - q[:3]) / 2.0))
    assert np.all(b.lower <= b.upper)
    assert b.upper[3] < 0.0 and b.lower[4] > 0.0  # past the margin: the damper brings it back
    assert b.damped_upper[1] and b.upper[1] < V_MAX[1]
    far = damper_bounds(np.array([5.0, 0, 0, 0, 0, 0]), Q_MIN, Q_MAX, V_MAX, 1.0, 0.0)
    assert far.lower[0] == far.upper[0] == -V_MAX[0]  # faster than v_max needed: v_max inward


@pytest.mark.parametrize("seed", range(5))
def test_without_active_bounds_the_cascade_is_the_stack_law(seed):
    rng = np.random.default_rng(seed)
    jac, rates = random_problem(rng)
    wide = damper_bounds(np.zeros(6), -1e3 * np.ones(6), 1e3 * np.ones(6), np.full(6, 1e4), 1.0, 0.0)
    expected = solve_stack(jac, SIZES, rates, np.zeros(6)).qdot
    for name in SOLVERS:
        got = HierarchicalQP(name).solve(jac, SIZES, rates, wide)
        np.testing.assert_allclose(got.qdot, expected, rtol=1e-3, atol=2e-5, err_msg=name)  # ε biases ill-conditioned J
        assert not got.active.any()


@pytest.mark.parametrize("seed", range(5))
def test_active_bounds_hold_and_priorities_are_strict(seed):
    rng = np.random.default_rng(100 + seed)
    jac, rates = random_problem(rng)
    rates *= 10.0  # fast enough to meet the bounds
    q = rng.uniform(-0.9, 0.9, size=6)
    bounds = damper_bounds(q, Q_MIN, Q_MAX, V_MAX, 0.5, 0.02)
    hqp = HierarchicalQP()
    full = hqp.solve(jac, SIZES, rates, bounds)
    assert np.all(full.qdot <= bounds.upper + 1e-9) and np.all(full.qdot >= bounds.lower - 1e-9)
    # strict priority: what the first level achieves does not depend on the levels below it
    first = hqp.solve(jac[:2], SIZES[:1], rates[:2], bounds)
    np.testing.assert_allclose(jac[:2] @ full.qdot, jac[:2] @ first.qdot, atol=1e-6)
    # and it is the best level 1 can do inside the bounds: no feasible step improves it
    best = np.linalg.norm(jac[:2] @ first.qdot - rates[:2])
    for _ in range(200):
        trial = np.clip(first.qdot + 0.05 * rng.normal(size=6), bounds.lower, bounds.upper)
        assert np.linalg.norm(jac[:2] @ trial - rates[:2]) >= best - 1e-7


@pytest.mark.parametrize("seed", range(5))
def test_every_solver_gives_the_same_velocity(seed):
    rng = np.random.default_rng(200 + seed)
    jac, rates = random_problem(rng)
    bounds = damper_bounds(rng.uniform(-0.95, 0.95, size=6), Q_MIN, Q_MAX, V_MAX, 1.0, 0.02)
    results = {name: HierarchicalQP(name).solve(jac, SIZES, 10.0 * rates, bounds).qdot for name in SOLVERS}
    for name, qdot in results.items():
        np.testing.assert_allclose(qdot, results["quadprog"], atol=1e-4, err_msg=name)


@pytest.mark.parametrize("seed", range(5))
def test_the_fast_path_is_the_cascade(seed):
    rng = np.random.default_rng(300 + seed)
    jac, rates = random_problem(rng)
    bounds = damper_bounds(rng.uniform(-0.5, 0.5, size=6), Q_MIN, Q_MAX, V_MAX, 1.0, 0.02)
    sol = solve_stack(jac, SIZES, rates, np.zeros(6))
    hqp = HierarchicalQP()
    cascade = hqp.solve(jac, SIZES, rates, bounds)
    fast = hqp.solve(jac, SIZES, rates, bounds, stack_qdot=sol.qdot)
    inside = np.all(sol.qdot <= bounds.upper) and np.all(sol.qdot >= bounds.lower)
    if inside:
        assert fast.qdot is sol.qdot
    np.testing.assert_allclose(fast.qdot, cascade.qdot, atol=2e-5)


def test_a_rank_deficient_stack_is_solved_level_by_level():
    rng = np.random.default_rng(7)
    jac, rates = random_problem(rng)
    jac[3] = jac[0]  # the area row repeats a centre row: J loses rank
    bounds = damper_bounds(np.zeros(6), Q_MIN, Q_MAX, V_MAX, 1.0, 0.0)
    out = HierarchicalQP().solve(jac, SIZES, rates, bounds)
    np.testing.assert_allclose(jac[:2] @ out.qdot, rates[:2], atol=1e-6)  # the first level exact
    assert np.all(np.isfinite(out.qdot))


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError):
        HierarchicalQP("gurobi")
    for field, value in (("stall_removal_rule", "x"), ("hqp_horizon", 0.0), ("hqp_margin", 0.6), ("hqp_solver", "x"), ("stall_progress", 1.0),
                         ("push_order", "random"), ("push_rule", "x"), ("gain_rule", "x"), ("adaptive_gain_ratio", 0.5)):
        with pytest.raises(ConfigError):
            ServoConfig(**{field: value})


# ----------------------------------------------------------------------------- the stall rule
def stall_supervisor(**overrides):
    cfg = ServoConfig(variant="hqp+stack", **overrides)
    return Supervisor(cfg.supervisor_settings(mu=5.0), JointLimitCost(Q_MIN, Q_MAX), cfg.active_rules)


def test_a_stall_against_a_bound_removes_after_the_window_only():
    sup = stall_supervisor(stall_window=1.0, protected_tasks=())
    from controller.law import removal_criteria

    jac = np.eye(6)[:3]
    crit = removal_criteria(jac, (2, 1), np.array([0.1, 0.1, 0.2]), np.eye(6)[2], (0.5, 0.5))
    base = Snapshot(0.0, stack=("a", "b"), criteria=crit, residual=0.2, bound_joint=2, q=np.zeros(6))
    assert not sup.decide(base)
    assert not sup.decide(base._replace(stamp=0.5))
    assert not sup.decide(base._replace(stamp=0.9, residual=0.185))  # 7.5 % lower: progress, a new window
    assert not sup.decide(base._replace(stamp=1.5, residual=0.185))
    decision = sup.decide(base._replace(stamp=1.95, residual=0.185))
    assert decision.actions and decision.actions[0].kind.value == "remove" and "stall" in decision.actions[0].reason
    other = stall_supervisor(stall_window=1.0, protected_tasks=())
    for t in (0.0, 1.0, 2.0):  # no bound active, or a task pending (it is pushed instead): never a stall
        assert not other.decide(base._replace(stamp=t, bound_joint=-1))
        assert [a.kind.value for a in other.decide(base._replace(stamp=t, pending=("c",))).actions] == ["push"]


# ----------------------------------------------------------------------------- closed loop
#: the area's goal radius 1.05: turning θ at it crosses joint 2's limit (q2 <= 1)
S_STAR_BEYOND = plant.S_STAR.copy()
S_STAR_BEYOND[3] = 1.05


def run_plant(variant, **config):
    controller = ServoController.for_features(ServoConfig(variant=variant, hqp_horizon=1.0, **config), plant.LIMITS, S_STAR_BEYOND)
    _, qs, outs = plant.run(controller, duration=60.0)
    error = np.abs(plant.features(qs[-1]).s - S_STAR_BEYOND)
    error[4] = abs(math.remainder(error[4], 2 * math.pi))
    return controller, qs, outs, float(error.max())


def test_hqp_keeps_the_bounds_and_stalls_where_the_way_crosses_a_limit():
    controller, qs, outs, error = run_plant("hqp")
    assert qs[:, 2].max() <= 1.0 - 0.01 * 2.0 + 1e-6  # the damper's margin: 1 % of the range
    assert error > 0.5 and not outs[-1].converged
    assert not any(e.kind.value == "remove" for e in controller.events)


def test_hqp_stack_removes_the_blocking_task_and_converges():
    """With the criteria against the bound's normal (``stall_removal_rule="sum"``) the area,
    which holds the radius the arc cannot turn at, leaves; the default rule ("lowest",
    chosen on the visual-servoing family, docs/reproduction.md) removes the third-order task
    instead, which never comes back here: the plant is the case where the criteria matter."""
    lowest, _, _, stuck = run_plant("hqp+stack")
    assert [e.task for e in lowest.events if e.kind.value == "remove"][:1] == ["third_order"] and stuck > 0.5
    controller, qs, outs, error = run_plant("hqp+stack", stall_removal_rule="sum")
    kinds = [(e.kind.value, e.task) for e in controller.events if e.kind.is_stack_event]
    assert ("remove", "area") in kinds and ("reinsert", "area") in kinds
    assert error < 1e-6 and outs[-1].converged
    assert qs[:, 2].max() <= 1.0 - 0.01 * 2.0 + 1e-6
    removal = next(e for e in controller.events if e.kind.value == "remove")
    assert "stall" in removal.reason


def test_the_online_order_pushes_every_task_and_says_why():
    controller, _, outs, error = run_plant("full", push_order="online")
    pushes = [e for e in controller.events if e.kind.value == "push"]
    assert sorted(e.task for e in pushes) == sorted(("centre", "alpha", "area", "third_order"))
    assert any("online order" in e.reason for e in pushes[1:])


def test_adaptive_rates_follow_the_formula():
    from controller.tasks import StackedTasks, paper_tasks

    layout = StackedTasks(paper_tasks(plant.S_STAR, 0.5, {}))
    err = np.array([0.1, -0.3, 0.01, 0.0, 0.05, -0.02])
    got = layout.adaptive_rates(err, 4.0, 0.02)
    x = np.array([0.3, 0.3, 0.01, 0.0, 0.05, 0.05])
    np.testing.assert_allclose(got, -0.5 * (1 + 3 * np.exp(-x / 0.02)) * err)
    np.testing.assert_allclose(layout.adaptive_rates(err, 1.0, 0.02), layout.neg_row_gains * err)
