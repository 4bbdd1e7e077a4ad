"""The HAL's command gate and watchdogs, in one process with fake inputs and a fake clock."""

import numpy as np
import pytest

from hal.messages import ArmRequest, JointVelocityCommand
from hal.logic import FAULT, HalLogic, RecoveryRule

N = 6
DT = 0.01


def cmd(v, cid="A", seq=1):
    return JointVelocityCommand(seq, 0.0, cid, np.full(N, v) if np.isscalar(v) else np.asarray(v))


def armed_gate(t=0.0, recovery=RecoveryRule()):
    g = HalLogic(v_max=np.full(N, 1.0), decel=np.full(N, 2.0), command_timeout=0.2, recovery=recovery)
    g.on_liveliness("A", True, t)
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


def test_arm_request_needs_the_requesters_own_token():
    g = HalLogic(np.full(N, 1.0), np.full(N, 2.0))
    assert not g.on_arm_request(ArmRequest(1, 0.0, "A"), 0.0)
    g.on_liveliness("B", True, 0.0)  # somebody else's token does not count for A
    assert not g.on_arm_request(ArmRequest(1, 0.0, "A"), 0.0)
    assert g.gate == "disarmed" and g.refused_requests == 2
    refusals = g.drain_refusals()
    assert [r.controller_id for r in refusals] == ["A", "A"] and "alive/controller/A" in refusals[0].reason


def test_armed_follows_commands_with_rate_limited_target():
    g = armed_gate()
    g.step(0.0)
    _, out = run(g, 0.0, 0.1, cmd(0.5))
    assert np.all(out > 0) and np.all(out <= 0.5)
    _, out = run(g, 0.1, 0.5, cmd(0.5))
    np.testing.assert_allclose(out, 0.5)


def test_command_timeout_stops_with_controlled_deceleration_and_without_commands_stays_disarmed():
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
    assert g.gate == "disarmed" and "no command" in g.stop_reason and not g.latched
    assert not out.any()
    assert max(steps) <= 2.0 * DT + 1e-12  # never faster than decel
    # the owner is silent: the recovery rule waits for its commands, nothing moves
    t, out = run(g, t, t + 3.0)
    assert g.gate == "disarmed" and not out.any() and "commands from the owner" in g.recovery_state
    kinds = [(tr.after, tr.kind) for tr in g.drain_transitions()]
    assert kinds == [("armed", "arm"), ("stopping", "transient"), ("disarmed", "transient")]


def test_a_command_queued_during_a_freeze_of_the_hal_never_hides_the_freeze():
    """The HAL loop itself stalls 0.3 s (timeout 0.2 s) while the owner keeps sending: the
    first cycle after the stall sees the gap and stops, whatever the commands queued meanwhile."""
    for received in (0.79, 0.801):  # by a callback before the loop's clock read, or after it
        g = armed_gate()
        t, _ = run(g, 0.0, 0.5, cmd(0.4))  # last accepted command received at 0.49
        assert not g.on_command(cmd(0.4), 0.8, count=30, received=received)
        assert g.gate == "stopping" and g.stop_kind == "transient", received
        assert "no command for 0.31" in g.stop_reason and "the HAL itself ran no cycle for 0.3" in g.stop_reason
        out = g.step(0.8)
        assert np.all(out < 0.4) and np.all(out >= 0.4 - 2.0 * 0.31 - 1e-9)  # braking at decel from the last target


def test_a_command_received_longer_ago_than_the_timeout_does_not_refresh_the_gate():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.5, cmd(0.4))
    assert g.on_command(cmd(0.4), 0.5, received=0.499)  # received a moment ago: fresh
    # a command late in a queue: received 0.25 s before it is offered (timeout 0.2 s)
    assert not g.on_command(cmd(0.4), 0.75, received=0.5)
    assert g.gate == "stopping" and "no command for 0.251 s" in g.stop_reason
    # the recovery rule counts the owner's commands by their receive times too
    t, _ = run(g, 0.76, 2.0)  # silent: at rest
    for k in range(20):  # 20 commands, but every one received 0.3 s before it is seen
        g.on_command(cmd(0.0), 2.0 + 0.01 * k, received=1.7 + 0.01 * k)
        g.step(2.0 + 0.01 * k, np.zeros(N))
    assert g.gate == "disarmed" and "commands from the owner (0 so far)" in g.recovery_state


def test_commands_received_in_time_are_accepted_whatever_the_order_of_the_loop():
    g = armed_gate()
    t = 0.0
    while t < 1.0:
        assert g.on_command(cmd(0.3), t, received=t - 0.009)  # up to a loop period in the queue
        g.step(t)
        t += DT
    assert g.gate == "armed"
    np.testing.assert_allclose(g.step(t), 0.3)


def test_transient_stop_resumes_by_the_rule_at_rest_with_owner_alive_and_commands_flowing():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.5, cmd(0.4))
    t_stop = t
    t, out = run(g, t, t + 0.3)  # a 0.3 s gap: the watchdog stops
    assert g.gate in ("stopping", "disarmed") and "no command" in g.last_stop
    # commands again at once: the back-off (0.5 s) and the arm at rest come first
    moving = np.full(N, 0.05)
    t, out = run(g, t, t + 0.1, cmd(0.4))
    assert g.gate != "armed"
    out = g.step(t, measured_velocity=moving)  # still moving: no resume
    assert g.gate == "disarmed" and "at rest" in g.recovery_state
    while g.gate != "armed" and t < t_stop + 3.0:
        g.on_command(cmd(0.4), t)
        out = g.step(t, measured_velocity=np.zeros(N))
        t += DT
    assert g.gate == "armed" and g.resumes == 1 and g.arm_count == 1
    assert t - t_stop >= 0.5  # not before the back-off
    assert not out.any()  # resumes from rest...
    t, out = run(g, t, t + 0.05, cmd(0.4))
    assert 0 < out.max() <= 2.0 * 0.06 + 1e-9  # ...ramping at decel
    resume = [tr for tr in g.drain_transitions() if tr.kind == "resume"]
    assert len(resume) == 1 and "recovered from: no command" in resume[0].reason and g.last_stop.startswith("no command")


def test_liveliness_loss_is_transient_for_the_same_owner_only():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_liveliness("A", False, t)
    assert g.gate == "stopping" and "liveliness" in g.stop_reason
    t, _ = run(g, t, t + 1.0, cmd(0.3))  # its commands without its token: no resume
    assert g.gate == "disarmed" and "token" in g.recovery_state
    g.on_liveliness("A", True, t)  # the link heals, the same session is back
    t, out = run(g, t, t + 1.0, cmd(0.3))
    assert g.gate == "armed" and g.resumes == 1 and out.any()


def test_faults_latch_until_an_explicit_re_arm():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.2, cmd(0.2))
    assert not g.on_command(cmd(5.0), t)  # over v_max
    assert g.gate == "stopping" and g.latched
    t, out = run(g, t, t + 3.0, cmd(0.2))  # good commands flow again: still latched
    assert g.gate == "disarmed" and not out.any() and g.resumes == 0 and g.recovery_state == ""
    assert g.on_arm_request(ArmRequest(2, 0.0, "A"), t)
    assert not g.latched and g.arm_count == 2
    g.request_stop("arm faulted: test", t, FAULT)
    t, _ = run(g, t, t + 3.0, cmd(0.2))
    assert g.gate == "disarmed" and g.latched and "arm faulted" in g.last_stop


def test_transient_stops_back_off_and_latch_beyond_the_bound():
    rule = RecoveryRule(backoff=0.2, max_backoff=1.0, max_resumes=3, window=60.0)
    g = armed_gate(recovery=rule)
    t, waits = 0.0, []
    for _ in range(4):
        t, _ = run(g, t, t + 0.3, cmd(0.1))
        t_stop = t
        t, _ = run(g, t, t + 0.25)  # gap: transient stop
        start = t
        while g.gate != "armed" and t < start + 5.0:
            g.on_command(cmd(0.0), t)
            g.step(t, np.zeros(N))
            t += DT
        waits.append(t - t_stop if g.gate == "armed" else None)
    assert waits[3] is None and g.latched and "explicit re-arm" in g.last_stop
    assert all(w is not None for w in waits[:3]) and waits[0] < waits[1] < waits[2]  # 0.2, 0.4, 0.8 s back-off
    assert g.resumes == 3


def test_no_recovery_rule_latches_every_stop():
    g = armed_gate(recovery=None)
    t, _ = run(g, 0.0, 0.3, cmd(0.1))
    t, _ = run(g, t, t + 0.3)
    t, _ = run(g, t, t + 3.0, cmd(0.1))
    assert g.gate == "disarmed" and g.latched and g.resumes == 0


def test_another_id_cannot_arm_while_the_owner_is_alive_but_can_take_over_deliberately():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_liveliness("B", True, t)
    for _ in range(50):  # a flood of arm requests and commands from B
        assert not g.on_arm_request(ArmRequest(1, 0.0, "B"), t)
        assert not g.on_command(cmd(0.9, cid="B"), t)
    t, out = run(g, t, t + 0.5, cmd(0.3))
    np.testing.assert_allclose(out, 0.3)  # the owner still drives
    assert g.controller_id == "A" and g.gate == "armed" and g.refused_requests == 50 and g.foreign_commands == 50
    assert "owned by controller A" in g.drain_refusals()[0].reason
    # also while stopped after a transient: the owner is alive, so B is refused
    t, _ = run(g, t, t + 0.5)
    assert g.gate == "disarmed" and not g.on_arm_request(ArmRequest(2, 0.0, "B"), t)
    # a deliberate handover, not allowed (TLS without the rule) then allowed
    assert not g.on_arm_request(ArmRequest(3, 0.0, "B"), t, takeover=True, takeover_allowed=False)
    assert g.on_arm_request(ArmRequest(4, 0.0, "B"), t, takeover=True)
    assert g.controller_id == "B" and [tr.kind for tr in g.drain_transitions()][-1] == "takeover"


def test_owner_gone_stops_whatever_other_controllers_are_alive_and_then_another_may_arm():
    g = armed_gate()
    g.on_liveliness("B", True, 0.0)
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_liveliness("A", False, t)
    assert g.gate == "stopping" and g.controller_alive  # B is still alive
    t, _ = run(g, t, t + 1.0, cmd(0.3, cid="B"))
    assert g.gate == "disarmed"
    assert g.on_arm_request(ArmRequest(5, 0.0, "B"), t)  # the owner is gone: B may arm
    t, out = run(g, t, t + 0.5, cmd(0.3, cid="B"))
    np.testing.assert_allclose(out, 0.3)


def test_restarted_controller_is_ignored_until_it_re_arms():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.3))
    g.on_liveliness("A", False, t)
    t, _ = run(g, t, t + 1.0)
    g.on_liveliness("B", True, t)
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
    assert g.foreign_commands == 51


@pytest.mark.parametrize("bad", [np.full(5, 0.1), np.array([0.1, 2.0, 0, 0, 0, 0])])
def test_bad_commands_stop_and_latch(bad):
    g = armed_gate()
    run(g, 0.0, 0.2, cmd(0.2))
    assert not g.on_command(JointVelocityCommand(5, 0.0, "A", bad), 0.2)
    assert g.gate == "stopping" and g.latched


def test_arm_request_refused_while_stopping():
    g = armed_gate()
    t, _ = run(g, 0.0, 0.3, cmd(0.8))
    g.request_stop("test")
    g.step(t)
    assert g.gate == "stopping"
    assert not g.on_arm_request(ArmRequest(2, 0.0, "A"), t)


def test_recovery_rule_is_described_and_checked():
    text = RecoveryRule().describe(0.2)
    assert "at rest" in text and "latch" in text and "0.5 s" in text
    with pytest.raises(ValueError):
        RecoveryRule(commands=0)
