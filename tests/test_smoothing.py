"""Ruckig velocity stage: limits respected, target reached, cut before joint limits."""

import numpy as np
import pytest
import ruckig

from controller.exceptions import ConfigError, ShapeError
from hal.arm.errors import InvalidLimits
from hal.arm.limits import JointLimits
from hal.tools.bench.control import LIMITS  # the Afma6 limits of the paper, the control bench's
from controller.smoothing import (
    JointLimits,
    VelocitySmoother,
    braking_distance,
    stoppable_speed,
)

DT = 0.004


def run_targets(smoother, targets, cycles_each, q=None):
    v = [smoother.velocity.copy()]
    a = [smoother.acceleration.copy()]
    for target in targets:
        for _ in range(cycles_each):
            v.append(smoother.step(target, q).copy())
            a.append(smoother.acceleration.copy())
    return np.array(v), np.array(a)


@pytest.mark.parametrize("sync", ["time", "phase", "none"])
def test_velocity_acceleration_and_jerk_limits_are_respected(sync):
    rng = np.random.default_rng(1)
    smoother = VelocitySmoother(LIMITS, DT, synchronization=sync)
    targets = rng.uniform(-1.5, 1.5, size=(12, 6)) * LIMITS.v_max  # some beyond v_max: clipped
    v, a = run_targets(smoother, targets, 60)
    tol = 1e-9
    assert np.all(np.abs(v) <= LIMITS.v_max + tol)
    assert np.all(np.abs(a) <= LIMITS.a_max * (1 + 1e-6))
    acc_fd = np.diff(v, axis=0) / DT
    assert np.all(np.abs(acc_fd) <= LIMITS.a_max * (1 + 1e-6))
    jerk_fd = np.diff(a, axis=0) / DT
    assert np.all(np.abs(jerk_fd) <= LIMITS.j_max * (1 + 1e-6))
    assert smoother.fallbacks == 0


def test_target_velocity_is_reached_and_held():
    smoother = VelocitySmoother(LIMITS, DT)
    target = np.array([0.2, -0.1, 0.05, 0.5, -0.8, 0.3])
    v, _ = run_targets(smoother, [target], 500)  # 2 s: far more than needed
    np.testing.assert_allclose(v[-1], target, atol=1e-12)
    assert smoother.result == ruckig.Result.Finished
    np.testing.assert_allclose(smoother.acceleration, 0.0, atol=1e-12)


def test_reset_starts_from_a_measured_velocity():
    smoother = VelocitySmoother(LIMITS, DT)
    smoother.reset(np.array([0.1, 0, 0, 0, 0, 5.0]))
    np.testing.assert_allclose(smoother.velocity, [0.1, 0, 0, 0, 0, 1.0])  # clipped to v_max
    v = smoother.step(np.array([0.1, 0, 0, 0, 0, 1.0]))
    np.testing.assert_allclose(v, [0.1, 0, 0, 0, 0, 1.0], atol=1e-12)


def test_braking_distance_and_stoppable_speed_are_inverse():
    a, j = np.full(200, 2.0), np.full(200, 20.0)
    v = np.linspace(0.0, 3.0, 200)  # both sides of the knee a²/j = 0.2
    np.testing.assert_allclose(stoppable_speed(braking_distance(v, a, j), a, j), v, atol=1e-9)


def test_braking_distance_matches_ruckig_stopping():
    for v0 in (0.05, 0.3):  # below and above the knee a²/j = 0.1
        smoother = VelocitySmoother(LIMITS, 0.0005)
        smoother.reset(np.array([v0, 0, 0, 0, 0, 0]))
        travelled = 0.0
        for _ in range(4000):
            v = smoother.step(np.zeros(6))
            travelled += v[0] * 0.0005
        expected = braking_distance(np.array([v0]), LIMITS.a_max[:1], LIMITS.j_max[:1])[0]
        assert travelled == pytest.approx(expected, rel=0.02)


@pytest.mark.parametrize("joint,sign", [(0, 1), (2, -1), (3, 1), (4, -1)])
def test_target_crossing_a_limit_within_braking_distance_is_cut(joint, sign):
    smoother = VelocitySmoother(LIMITS, DT, margin=1e-3)
    q = 0.5 * (LIMITS.q_min + LIMITS.q_max)
    target = np.zeros(6)
    target[joint] = sign * LIMITS.v_max[joint]
    cut_seen = False
    for _ in range(int(20.0 / DT)):
        v = smoother.step(target, q)
        cut_seen |= bool(smoother.cut[joint])
        q = q + DT * v
        assert LIMITS.q_min[joint] <= q[joint] <= LIMITS.q_max[joint]
    assert cut_seen
    # it stopped close to the limit (within a few braking steps), not far before it
    limit = LIMITS.q_max[joint] if sign > 0 else LIMITS.q_min[joint]
    assert abs(q[joint] - limit) < 0.02 * (LIMITS.q_max[joint] - LIMITS.q_min[joint])
    assert abs(v[joint]) < 1e-6
    # moving away from the limit is never cut
    target[joint] = -target[joint]
    smoother.step(target, q)
    assert not smoother.cut[joint]


def test_bad_limits_and_arguments():
    with pytest.raises(InvalidLimits, match="q_max"):
        JointLimits(np.zeros(2), np.zeros(2), np.ones(2), np.ones(2), np.ones(2))
    with pytest.raises(InvalidLimits, match="v_max"):
        JointLimits(-np.ones(2), np.ones(2), np.array([1.0, -1.0]), np.ones(2), np.ones(2))
    with pytest.raises(InvalidLimits, match="q_max"):
        JointLimits(-np.ones(2), np.ones(3), np.ones(2), np.ones(2), np.ones(2))
    with pytest.raises(InvalidLimits, match="j_max"):
        VelocitySmoother(JointLimits(-np.ones(2), np.ones(2), np.ones(2), np.ones(2)), DT)
    with pytest.raises(ConfigError):
        VelocitySmoother(LIMITS, 0.0)
    with pytest.raises(ConfigError):
        VelocitySmoother(LIMITS, DT, synchronization="bogus")


def test_from_robot_duck_typing():
    class Robot:
        q_min, q_max = LIMITS.q_min, LIMITS.q_max
        v_max, a_max, j_max = LIMITS.v_max, LIMITS.a_max, LIMITS.j_max

    lim = JointLimits.from_robot(Robot())
    np.testing.assert_allclose(lim.j_max, LIMITS.j_max)


def test_non_finite_target_brakes_instead_of_propagating():
    smoother = VelocitySmoother(LIMITS, DT)
    smoother.reset(np.array([0.2, 0, 0, 0.5, 0, 0]))
    for _ in range(200):
        v = smoother.step(np.array([np.nan, 0, 0, np.inf, 0, 0]))
        assert np.all(np.isfinite(v))
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    assert smoother.rejected == 200
