"""Joint-limit cost V and gradient g (eq. 37-38): pure math."""

import math

import numpy as np
import pytest

from controller.avoidance import JointLimitCost, joint_limit_cost
from controller.exceptions import ConfigError, ShapeError

# The paper's Afma6 limits (m, m, m, rad, rad, rad)
Q_MIN = np.array([-0.7501, -0.6501, -0.5001, -2.7301, -0.3001, -1.5901])
Q_MAX = np.array([0.6001, 0.6701, 0.4601, 2.7301, 2.4801, 1.5901])


def random_configurations(rng, count, spread=0.2):
    width = Q_MAX - Q_MIN
    return Q_MIN - spread * width + rng.uniform(size=(count, 6)) * (1 + 2 * spread) * width


@pytest.mark.parametrize("rho", [0.0, 0.1, 0.25, 0.5])
def test_gradient_matches_finite_differences(rho):
    rng = np.random.default_rng(int(rho * 100))
    h = 1e-6
    for q in random_configurations(rng, 50):
        v, g = joint_limit_cost(q, Q_MIN, Q_MAX, rho)
        fd = np.array([(joint_limit_cost(q + h * ei, Q_MIN, Q_MAX, rho)[0] - joint_limit_cost(q - h * ei, Q_MIN, Q_MAX, rho)[0]) / (2 * h) for ei in np.eye(6)])
        np.testing.assert_allclose(g, fd, atol=1e-7)
        assert v >= 0.0


def test_value_is_the_formula():
    q = Q_MAX.copy()  # every joint at its upper limit: δ_i = ρ Δq_i
    rho = 0.1
    width = Q_MAX - Q_MIN
    v, g = joint_limit_cost(q, Q_MIN, Q_MAX, rho)
    assert v == pytest.approx(0.5 * np.sum((rho * width) ** 2 / width))
    np.testing.assert_allclose(g, rho * np.ones(6))
    v, g = joint_limit_cost(Q_MIN, Q_MIN, Q_MAX, rho)
    np.testing.assert_allclose(g, -rho * np.ones(6))


def test_zero_inside_the_thresholds():
    rng = np.random.default_rng(7)
    rho = 0.1
    width = Q_MAX - Q_MIN
    lower, upper = Q_MIN + rho * width, Q_MAX - rho * width
    for _ in range(200):
        q = lower + rng.uniform(size=6) * (upper - lower)
        v, g = joint_limit_cost(q, Q_MIN, Q_MAX, rho)
        assert v == 0.0 and np.all(g == 0.0)
    # exactly on the thresholds, still zero; just beyond, not
    assert joint_limit_cost(upper, Q_MIN, Q_MAX, rho)[0] == 0.0
    v, g = joint_limit_cost(upper + 1e-3 * np.eye(6)[2], Q_MIN, Q_MAX, rho)
    assert v > 0.0 and g[2] > 0.0 and np.count_nonzero(g) == 1


def test_class_and_function_agree_and_value_shortcut():
    rng = np.random.default_rng(8)
    cost = JointLimitCost(Q_MIN, Q_MAX, 0.15)
    for q in random_configurations(rng, 20):
        v, g = cost(q)
        v2, g2 = joint_limit_cost(q, Q_MIN, Q_MAX, 0.15)
        assert v == pytest.approx(v2) and cost.value(q) == pytest.approx(v)
        np.testing.assert_allclose(g, g2)


def test_bad_arguments_raise_specific_errors():
    with pytest.raises(ConfigError) as err:
        joint_limit_cost(np.zeros(6), Q_MIN, Q_MAX, rho=0.7)
    assert err.value.field == "rho"
    with pytest.raises(ConfigError):
        joint_limit_cost(np.zeros(6), Q_MAX, Q_MIN)
    with pytest.raises(ShapeError):
        joint_limit_cost(np.zeros(5), Q_MIN, Q_MAX)


def test_non_finite_positions_propagate():
    cost = JointLimitCost(Q_MIN, Q_MAX, 0.1)
    q = 0.5 * (Q_MIN + Q_MAX)
    q[3] = np.nan
    v, g = cost(q)
    assert np.isnan(v) and np.isnan(g[3]) and np.all(g[[0, 1, 2, 4, 5]] == 0.0)
    assert np.isnan(cost.value(q))


def test_band_gradient_and_directed_value_are_eq_37_38():
    """The widened band of the stack controller and the look-ahead's one-sided cost use the
    same formula: a band of ρ everywhere is g itself; the directed value counts only the
    sides the direction points to."""
    rng = np.random.default_rng(9)
    cost = JointLimitCost(Q_MIN, Q_MAX, 0.1)
    for q in random_configurations(rng, 30):
        v, g = cost(q)
        np.testing.assert_allclose(cost.gradient(q, np.full(6, 0.1)), g, atol=1e-15)
        assert cost.directed_value(q, g) == pytest.approx(v)  # g points to the sides q is beyond
        assert cost.directed_value(q, -g) == 0.0
        wide = cost.gradient(q, np.full(6, 0.3))
        assert np.all(np.abs(wide) >= np.abs(g) - 1e-15)


def test_depth_ahead_is_the_predicted_depth_in_the_band():
    """d = |δ(q + Δt q̇)| / (ρ Δq): 0 inside the thresholds, 1 at the limit, its joint."""
    cost = JointLimitCost(Q_MIN, Q_MAX, 0.1)
    width = Q_MAX - Q_MIN
    q = (Q_MIN + Q_MAX) / 2
    assert cost.depth_ahead(q, np.zeros(6), 1.0) == (0.0, -1)
    q = q.copy()
    q[4] = Q_MAX[4] - 0.05 * width[4]  # half-way into the upper band of joint 4
    qdot = np.zeros(6)
    qdot[4] = 0.05 * width[4]  # reaches the limit in 1 s
    d, joint = cost.depth_ahead(q, qdot, 0.0)
    assert joint == 4 and d == pytest.approx(0.5)
    d, joint = cost.depth_ahead(q, qdot, 1.0)
    assert joint == 4 and d == pytest.approx(1.0)
    assert cost.depth_ahead(q.tolist(), (-qdot).tolist(), 2.0) == (0.0, -1)  # heading back inside


def test_cancelling_gain_turns_back_a_joint_heading_for_its_limit():
    """With κ from cancelling_gain, q̇ = q̇_k - κ P_k g moves the deepest approaching joint
    away from its limit at ``tune`` times its approach speed, once past the ramp."""
    from controller.avoidance import cancelling_gain

    rho = 0.1
    rng = np.random.default_rng(3)
    for _ in range(50):
        v = rng.normal(size=6)
        p = rng.normal(size=6)
        g = np.zeros(6)
        i = int(rng.integers(6))
        g[i] = math.copysign(rho, v[i])  # deep in the band (past the ramp), on the side v approaches
        p[i] = math.copysign(abs(p[i]) + 0.1, g[i])  # P g can act on it
        kappa = cancelling_gain(v.tolist(), p.tolist(), g.tolist(), rho, base=1.0, tune=0.5, ramp=0.5, ceiling=1e9)
        qdot = v - kappa * p
        if kappa > 1.0:
            assert qdot[i] == pytest.approx(-0.5 * v[i])
        else:
            assert abs(qdot[i]) <= abs(v[i]) * 1.0 + abs(p[i])
    # nothing approaches: the base gain; a joint moving away: the base gain; the ceiling holds
    assert cancelling_gain([0.0] * 6, [1.0] * 6, [0.1] * 6, rho, base=1.0, tune=0.5, ramp=0.5, ceiling=20) == 1.0
    assert cancelling_gain([-1.0] + [0.0] * 5, [1.0] * 6, [0.1] + [0.0] * 5, rho, base=1.0, tune=0.5, ramp=0.5, ceiling=20) == 1.0
    assert cancelling_gain([100.0] + [0.0] * 5, [0.1] * 6, [0.1] + [0.0] * 5, rho, base=1.0, tune=0.5, ramp=0.5, ceiling=20) == 20
    # at the band's edge (depth 0) the ramp gives the base gain: κ continuous on entering the band
    assert cancelling_gain([1.0] + [0.0] * 5, [0.1] * 6, [1e-9] + [0.0] * 5, rho, base=1.0, tune=0.5, ramp=0.5, ceiling=20) == pytest.approx(1.0)
