"""Pure parts of the arm interface: the braking envelope and position guard of JointLimits,
the exception data, and the backend registry."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.arm.backends import available_backends, backend_class, register_backend
from hal.arm.errors import CommandRejected, LifecycleError, UnknownBackend
from hal.arm.interface import ArmInterface
from hal.arm.limits import JointLimits
from hal.errors import VservoError

LIMITS = JointLimits(
    q_min=[-1.0, -2.0, 0.3], q_max=[1.0, 0.5, 2.8], v_max=[1.0, 2.0, 3.0], a_max=[2.0, 4.0, 6.0], position_margin=0.01
)


def test_envelope_solves_hold_then_brake():
    d = np.array([0.0, 0.05, 0.5])
    T = 0.1
    v = LIMITS.braking_envelope(d, T)
    # holding v for T then braking at a_max covers exactly d
    np.testing.assert_allclose(v * T + v**2 / (2 * LIMITS.a_max), d, atol=1e-12)
    assert np.all(LIMITS.braking_envelope(-d - 1, T) == 0.0)


@settings(max_examples=200, deadline=None)
@given(
    q=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    v=st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    lookahead=st.floats(0.0, 0.5),
)
def test_guard_never_speeds_up_nor_reverses_and_is_safe(q, v, lookahead):
    q, v = np.array(q), np.array(v)
    out = LIMITS.guard(q, v, lookahead)
    assert np.all(np.abs(out) <= np.abs(v) + 1e-15)
    assert np.all(out * v >= 0)
    # what is left towards a limit can stop before (limit - margin)
    up = np.maximum(out, 0)
    room = LIMITS.q_max - LIMITS.position_margin - q
    assert np.all((up == 0) | (up * lookahead + up**2 / (2 * LIMITS.a_max) <= room + 1e-9))
    down = np.maximum(-out, 0)
    room = q - LIMITS.q_min - LIMITS.position_margin
    assert np.all((down == 0) | (down * lookahead + down**2 / (2 * LIMITS.a_max) <= room + 1e-9))


def test_guard_leaves_motion_away_from_limits():
    q = np.array([0.995, -1.995, 0.31])  # each inside its margin of a limit
    np.testing.assert_array_equal(LIMITS.guard(q, [-1.0, 1.0, 1.0], 0.1), [-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(LIMITS.guard(q, [1.0, -1.0, -1.0], 0.1), [0.0, 0.0, 0.0])


def test_limits_validation():
    with pytest.raises(ValueError):
        JointLimits([0.0], [0.001], [1.0], [1.0])  # range smaller than twice the margin
    with pytest.raises(ValueError):
        JointLimits([0.0], [1.0], [0.0], [1.0])
    assert LIMITS.q_min.flags.writeable is False


def test_exceptions_carry_their_data():
    e = CommandRejected(2, float("nan"), None, "not finite", "elbow")
    assert isinstance(e, VservoError) and e.joint == 2 and "elbow" in str(e) and "nan" in str(e)
    e = LifecycleError("stopped", "write", ["active"])
    assert e.state == "stopped" and e.allowed == ("active",) and "write()" in str(e)


def test_registry():
    assert available_backends()["mujoco"] == "sim.mujoco_arm:MujocoArm"
    with pytest.raises(UnknownBackend) as err:
        backend_class("no-such-arm")
    assert "mujoco" in err.value.known

    class Dummy(ArmInterface):
        def _read_state(self):
            raise NotImplementedError

        def _send_velocity(self, qdot):
            raise NotImplementedError

    register_backend("dummy-test", Dummy)
    with pytest.raises(TypeError):
        register_backend("bad", int)


def test_envelope_is_exactly_zero_at_or_beyond_the_limit_for_any_lookahead():
    """At d <= 0 no speed towards the limit is allowed, also with a lookahead whose square is
    subnormal (sqrt(t^2) - t then rounds above zero): the case Hypothesis found."""
    for lookahead in (0.0, 3.625783876120241e-159, 1e-300, 0.1):
        v = LIMITS.braking_envelope(np.array([0.0, -0.31, -1e-300]), lookahead)
        assert np.all(v == 0.0), (lookahead, v)
    guarded = LIMITS.guard(np.zeros(3), np.array([0.0, 0.0, -1.0]), 3.625783876120241e-159)
    assert guarded[2] == 0.0
