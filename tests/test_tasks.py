"""Tasks: feature rows, α wrap, posture task."""

import math

import numpy as np
import pytest

from controller.exceptions import ConfigError
from controller.inputs import ControlInputs
from controller.tasks import (
    FeaturesUnavailable,
    FeatureTask,
    PostureTask,
    classical_task,
    paper_tasks,
)
from vision.features import wrap_alpha


class Feats:
    def __init__(self, s, L, valid=True, lost_reason=None):
        self.s, self.L, self.valid, self.lost_reason = s, L, valid, lost_reason


def test_wrap_alpha_range_and_identity():
    """The controller's α wrapping is vision's (one function): (-π, π] (the oriented diagonal)."""
    a = np.linspace(-10, 10, 4001)
    w = wrap_alpha(a)
    assert np.all(w > -math.pi - 1e-12) and np.all(w <= math.pi + 1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)  # the same angle mod 2π
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    assert wrap_alpha(math.pi) == pytest.approx(math.pi)
    assert wrap_alpha(-math.pi) == pytest.approx(math.pi)
    assert wrap_alpha(0.3) == pytest.approx(0.3)
    assert wrap_alpha(math.pi - 0.1) == pytest.approx(math.pi - 0.1)
    assert wrap_alpha(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)


def test_feature_task_error_and_jacobian():
    rng = np.random.default_rng(0)
    L = rng.normal(size=(6, 6))
    jc = rng.normal(size=(6, 7))
    s = rng.normal(size=6)
    s[2] = 3.5  # α beyond π: its error wraps
    s_star = rng.normal(size=6)
    s_star[2] = -0.1
    inputs = ControlInputs(0.0, np.zeros(7), features=Feats(s, L), camera_jacobian=jc)
    tasks = paper_tasks(s_star, gain=0.4)
    assert [t.name for t in tasks] == ["centre", "alpha", "area", "third_order"]
    rows = [(0, 1), (2,), (3,), (4, 5)]
    for task, r in zip(tasks, rows):
        e, J = task.evaluate(inputs)
        np.testing.assert_allclose(J, L[list(r)] @ jc)
        expected = s[list(r)] - s_star[list(r)]
        if 2 in r:
            expected = np.array([3.5 + 0.1 - 2 * math.pi])
        np.testing.assert_allclose(e, expected, atol=1e-12)
        assert task.gain == 0.4 and task.dim == len(r)
    e, J = classical_task(s_star).evaluate(inputs)
    assert e.shape == (6,) and J.shape == (6, 7) and abs(e[2]) <= math.pi
    # non-contiguous rows
    e, J = FeatureTask("odd", (0, 3), s_star).evaluate(inputs)
    np.testing.assert_allclose(J, L[[0, 3]] @ jc)


def test_feature_task_reports_lost_features():
    task = FeatureTask("centre", (0, 1), np.zeros(6))
    with pytest.raises(FeaturesUnavailable, match="no feature set"):
        task.evaluate(ControlInputs(0.0, np.zeros(6)))
    with pytest.raises(FeaturesUnavailable, match="occluded"):
        task.evaluate(ControlInputs(0.0, np.zeros(6), features=Feats(np.zeros(6), np.eye(6), False, "occluded"), camera_jacobian=np.eye(6)))
    with pytest.raises(FeaturesUnavailable, match="bad shapes"):
        task.evaluate(ControlInputs(0.0, np.zeros(6), features=Feats(np.zeros(4), np.eye(6)), camera_jacobian=np.eye(6)))


def test_posture_task():
    q_star = np.array([0.1, 0.2, 0.3, 0.4])
    task = PostureTask("posture", q_star, joints=(1, 3), gain=2.0)
    e, J = task.evaluate(ControlInputs(0.0, np.array([0.0, 1.0, 0.0, 1.0])))
    np.testing.assert_allclose(e, [0.8, 0.6])
    np.testing.assert_allclose(J, np.eye(4)[[1, 3]])


def test_bad_task_definitions():
    with pytest.raises(ConfigError):
        FeatureTask("x", (0, 0), np.zeros(6))
    with pytest.raises(ConfigError):
        FeatureTask("x", (6,), np.zeros(6))
    with pytest.raises(ConfigError):
        FeatureTask("x", (0,), np.zeros(6), gain=0.0)
    with pytest.raises(ConfigError):
        PostureTask("p", np.zeros(3), joints=(3,))


def test_feature_task_errors_match_vision_feature_error():
    """The controller's α wrap and vision's feature_error agree (one convention)."""
    from vision.features import feature_error

    rng = np.random.default_rng(5)
    tasks = paper_tasks(np.zeros(6))
    for _ in range(100):
        s = rng.uniform(-4, 4, size=6)
        s_star = rng.uniform(-4, 4, size=6)
        expected = feature_error(s, s_star)
        inputs = ControlInputs(0.0, np.zeros(6), features=Feats(s, np.eye(6)), camera_jacobian=np.eye(6))
        got = np.concatenate([FeatureTask(t.name, t.rows, s_star).evaluate(inputs)[0] for t in tasks])
        np.testing.assert_allclose(got, expected, atol=1e-12)
