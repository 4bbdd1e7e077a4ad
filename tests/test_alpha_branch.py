"""The branch of the α error (controller.alpha_branch): pure math."""

import math

import numpy as np
import pytest

from controller.alpha_branch import AlphaBranch, available_rotation
from controller.exceptions import ConfigError


def jacobian(rates):
    """A camera Jacobian (6, n) whose ω_z row is ``rates`` (the only row the choice reads)."""
    J = np.zeros((6, len(rates)))
    J[5] = rates
    return J


def test_shortest_is_the_wrapped_error_and_never_chooses():
    branch = AlphaBranch("shortest", [-3.0], [3.0])
    for e in (3.1, -3.1, 0.2):
        assert branch.error(e) == e
    assert branch.choose(jacobian([1.0]), [0.0]) is None


def test_joint_ranges_follows_the_error_through_plus_minus_pi():
    """The unwrapped error never jumps by 2π when the image rotation passes ±π."""
    branch = AlphaBranch("joint_ranges", [-10.0], [10.0])
    errors = [branch.error(math.remainder(e, 2 * math.pi)) for e in np.linspace(2.8, 3.6, 9)]
    np.testing.assert_allclose(errors, np.linspace(2.8, 3.6, 9), atol=1e-12)


@pytest.mark.parametrize("q, expected", [(2.5, "long"), (-2.5, "short")])
def test_the_branch_is_the_way_the_joints_can_turn(q, expected):
    """One joint turns the camera about its axis (a = 1: α changes by -Δq).  e = +2 rad asks
    for Δq = +2 the short way, Δq = 2π - 2 = -4.28 the long way; the thresholds at ±3."""
    branch = AlphaBranch("joint_ranges", [-3.0], [3.0])
    branch.error(2.0)
    chosen, reason = branch.choose(jacobian([1.0]), [q])
    if expected == "long":  # 0.5 rad left upwards: the short way is blocked, 5.5 rad downwards
        assert chosen == pytest.approx(2.0 - 2 * math.pi) and "the longer" in reason
    else:  # 5.5 rad upwards: the short way
        assert chosen == pytest.approx(2.0) and "the shorter" in reason
    # once chosen, the error stays on its branch as it decays
    assert branch.error(1.5) == pytest.approx(chosen - 0.5)
    assert branch.choose(jacobian([1.0]), [0.0])[0] == chosen  # chosen once
    branch.reset()
    assert branch.chosen is None and branch.current is None


def test_available_rotation_sums_each_joints_room_towards_the_turn():
    # α must decrease by 1 (turn +1): joints with a > 0 move up, a < 0 down
    assert available_rotation(1.0, [1.0, -2.0, 0.0], [0.0, 0.0, 0.0], [-1.0, -0.5, -1.0], [0.25, 1.0, 1.0]) == pytest.approx(0.25 + 2 * 0.5)
    assert available_rotation(1.0, [1.0], [0.5], [-1.0], [0.25]) == 0.0  # already past its threshold


def test_unknown_rule_is_refused():
    with pytest.raises(ConfigError):
        AlphaBranch("nearest", [0.0], [1.0])
