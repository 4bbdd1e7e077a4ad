"""The HAL's command gate and watchdogs, in one process with fake inputs and a fake clock."""

import numpy as np
import pytest

from hal.messages import ArmRequest, JointVelocityCommand
from hal.node_logic import HalLogic

N = 6
DT = 0.01


def cmd(v, cid="A", seq=1):
    return JointVelocityCommand(seq, 0.0, cid, np.full(N, v) if np.isscalar(v) else np.asarray(v))


def armed_gate(t=0.0):
    g = HalLogic(v_max=np.full(N, 1.0), decel=np.full(N, 2.0), command_timeout=0.2)
    g.on_controller_liveliness(True, t)
    assert g.on_arm_request(ArmRequest(1, 0.0, "A"), t)
    return g


def run(g, t0, t1, command=None):
    t, out = t0, None
    while t < t1 - 1e-12:
        if command is not None:
            g.on_command(command, t)
        out = g.step(t)
        t += DT
    return t, out


def test_starts_disarmed_and_refuses_commands():
    g = HalLogic(np.full(N, 1.0), np.full(N, 2.0))
    assert g.gate == "disarmed"
    assert not g.on_command(cmd(0.5), 0.0)
    assert not g.step(0.0).any() and not g.step(0.5).any()
    assert g.rejected_commands == 1


def test_arm_request_needs_a_live_controller():
    g = HalLogic(np.full(N, 1.0), np.full(N, 2.0))
    assert not g.on_arm_request(ArmRequest(1, 0.0, "A"), 0.0)
    assert g.gate == "disarmed" and "no live controller" in g.stop_reason


def test_armed_follows_commands_with_rate_limited_target():
    g = armed_gate()
    g.step(0.0)
    _, out = run(g, 0.0, 0.1, cmd(0.5))
    assert np.all(out > 0) and np.all(out <= 0.5)
    _, out = run(g, 0.1, 0.5, cmd(0.5))
    np.testing.assert_allclose(out, 0.5)


def test_command_timeout_stops_with_controlled_deceleration_and_stays_disarmed():
    g = armed_gate()
    t, out = run(g, 0.0, 0.5, cmd(0.5))
    np.testing.assert_allclose(out, 0.5)
    previous = out.copy()
    steps = []
    while t < 2.0:
        out = g.step(t)
        steps.append(np.abs(out - previous).max())
        previous = out
        t += DT
    assert g.gate == "disarmed" and "no command" in g.stop_reason
    assert not out.any()
    assert max(steps) <= 2.0 * DT + 1e-12  # never faster than decel
    # commands after the stop do not move it: it waits for a new arm request
    assert not g.on_command(cmd(0.5, seq=2), t)
    assert not g.step(t + DT).any()


def test_liveliness_loss_stops():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_controller_liveliness(False, t)
    assert g.gate == "stopping" and "liveliness" in g.stop_reason
    run(g, t, t + 1.0)
    assert g.gate == "disarmed"


def test_restarted_controller_is_ignored_until_it_re_arms():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_controller_liveliness(False, t)
    t, _ = run(g, t, t + 1.0)
    g.on_controller_liveliness(True, t)
    t, out = run(g, t, t + 0.5, cmd(0.3, cid="B"))
    assert not out.any() and g.gate == "disarmed"
    assert g.on_arm_request(ArmRequest(2, 0.0, "B"), t)
    t, out = run(g, t, t + 0.5, cmd(0.3, cid="B"))
    np.testing.assert_allclose(out, 0.3)
    assert g.arm_count == 2 and g.controller_id == "B"


def test_commands_of_another_controller_are_refused_while_armed():
    g = armed_gate()
    assert not g.on_command(cmd(0.3, cid="intruder"), 0.0)
    assert g.gate == "armed"
    _, out = run(g, 0.0, 0.5, cmd(0.3, cid="intruder"))
    assert not out.any()
    assert g.gate == "disarmed" and "no command" in g.stop_reason  # the armed one fell silent


@pytest.mark.parametrize("bad", [np.full(5, 0.1), np.array([0.1, 2.0, 0, 0, 0, 0])])
def test_bad_commands_stop(bad):
    g = armed_gate()
    run(g, 0.0, 0.2, cmd(0.2))
    assert not g.on_command(JointVelocityCommand(5, 0.0, "A", bad), 0.2)
    assert g.gate == "stopping"


def test_arm_request_refused_while_stopping():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.8))
    g.request_stop("test")
    g.step(t)
    assert g.gate == "stopping"
    assert not g.on_arm_request(ArmRequest(2, 0.0, "A"), t)
