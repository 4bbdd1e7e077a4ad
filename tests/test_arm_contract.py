"""Contract of hal.arm.interface.ArmInterface, run against every backend of tests/arm_backends.py.

Lifecycle (no motion before ACTIVE, refused after stop, reset required after a fault),
limits (random command streams never pass the position limits; NaN / inf / oversized /
misshapen commands refused with the offending data and the arm brakes; stop() within
a_max), velocity tracking of a step within the stated time.
"""

from __future__ import annotations

import numpy as np
import pytest
from arm_backends import BACKENDS, ArmHarness, backend_params

from hal.arm.errors import ArmError, CommandRejected, LifecycleError
from hal.arm.interface import JointState, LifecycleState


@pytest.fixture(params=backend_params())
def harness(request) -> ArmHarness:
    h = BACKENDS[request.param].factory()
    yield h
    h.arm.shutdown()
    h.close()


def active(h: ArmHarness) -> ArmHarness:
    h.arm.configure()
    h.arm.activate()
    return h


def run_command(h: ArmHarness, cmd, duration: float) -> list[JointState]:
    """Write ``cmd`` every control period for ``duration`` [s]; the states read after each."""
    states = []
    for _ in range(int(round(duration / h.control_period))):
        h.arm.write(cmd)
        h.advance(h.control_period)
        states.append(h.arm.read())
    return states


def idle(h: ArmHarness, duration: float) -> list[JointState]:
    states = []
    for _ in range(int(round(duration / h.control_period))):
        h.advance(h.control_period)
        states.append(h.arm.read())
    return states


def safe_command(h: ArmHarness, fraction: float) -> np.ndarray:
    """A velocity of ``fraction`` v_max per joint, each towards its farther limit."""
    q = h.arm.read().positions
    lim = h.arm.limits
    direction = np.where(lim.q_max - q >= q - lim.q_min, 1.0, -1.0)
    return direction * fraction * lim.v_max


class TestArmContract:
    # ------------------------------------------------------------------ lifecycle
    def test_starts_unconfigured_and_refuses_io(self, harness):
        arm = harness.arm
        assert arm.state is LifecycleState.UNCONFIGURED
        with pytest.raises(LifecycleError) as err:
            arm.read()
        assert err.value.state == "unconfigured" and err.value.attempted == "read"
        with pytest.raises(LifecycleError):
            arm.write(np.zeros(arm.n))
        assert len(arm.joint_names) == arm.n == arm.robot.n
        assert arm.limits.q_min.shape == (arm.n,)

    def test_state_readable_and_no_motion_before_active(self, harness):
        arm = harness.arm
        arm.configure()
        s0 = arm.read()
        with pytest.raises(LifecycleError) as err:
            arm.write(0.2 * arm.limits.v_max)
        assert err.value.state == "configured" and "active" in err.value.allowed
        states = idle(harness, 0.5)
        assert np.allclose(states[-1].positions, s0.positions, atol=1e-6)
        assert np.all(np.abs([s.velocities for s in states]) < 1e-4)
        seqs = [s.seq for s in [s0, *states]]
        assert seqs == list(range(s0.seq, s0.seq + len(seqs)))
        stamps = np.array([s.stamp for s in [s0, *states]])
        assert np.all(np.diff(stamps) > 0)

    def test_commands_refused_after_stop_until_reset(self, harness):
        h = active(harness)
        arm = h.arm
        run_command(h, safe_command(h, 0.2), 0.3)
        arm.stop()
        assert arm.state is LifecycleState.STOPPED
        with pytest.raises(LifecycleError) as err:
            arm.write(np.zeros(arm.n))
        assert err.value.state == "stopped"
        with pytest.raises(LifecycleError):
            arm.activate()
        arm.stop()  # idempotent, never raises
        arm.reset()
        assert arm.state is LifecycleState.CONFIGURED
        arm.activate()
        arm.write(np.zeros(arm.n))

    def test_stop_brakes_to_rest_within_a_max(self, harness):
        h = active(harness)
        arm = h.arm
        cmd = safe_command(h, 0.25)
        moving = run_command(h, cmd, h.tracking_time(cmd))[-1]
        assert np.all(np.abs(moving.velocities) > 0.5 * np.abs(cmd))
        arm.stop()
        braking = [moving, *idle(h, float(np.max(np.abs(cmd) / arm.limits.a_max)) + h.settle_time)]
        v = np.array([s.velocities for s in braking])
        t = np.array([s.stamp for s in braking])
        decel = np.abs(np.diff(v, axis=0)) / np.diff(t)[:, None]
        assert np.all(decel <= arm.limits.a_max * 1.1 + 0.05), decel.max(axis=0)
        assert np.all(np.abs(v[-1]) < 1e-3 + 0.01 * np.abs(cmd))

    def test_fault_requires_reset(self, harness):
        h = active(harness)
        arm = h.arm
        run_command(h, safe_command(h, 0.2), 0.2)
        arm.emergency_stop("test e-stop")
        assert arm.state is LifecycleState.FAULTED
        assert arm.fault is not None and "test e-stop" in str(arm.fault)
        with pytest.raises(LifecycleError) as err:
            arm.write(np.zeros(arm.n))
        assert "test e-stop" in str(err.value)
        with pytest.raises(LifecycleError):
            arm.activate()
        rest = idle(h, 0.5)[-1]
        assert np.all(np.abs(rest.velocities) < 1e-3)  # state still readable, arm braked
        arm.reset()
        assert arm.state is LifecycleState.CONFIGURED and arm.fault is None
        arm.activate()
        cmd = safe_command(h, 0.1)
        assert np.any(np.abs(run_command(h, cmd, 0.3)[-1].velocities) > 0.05 * np.abs(cmd).max())

    def test_shutdown_idempotent_and_context_manager(self, harness):
        arm = active(harness).arm
        with arm:
            arm.write(np.zeros(arm.n))
        assert arm.state is LifecycleState.FINALIZED
        arm.shutdown()
        arm.stop()
        with pytest.raises(LifecycleError):
            arm.read()

    # ------------------------------------------------------------------ limits
    @pytest.mark.parametrize(
        "kind", ["nan", "inf", "-inf", "oversized", "wrong_shape", "not_numeric"]
    )
    def test_bad_command_refused_and_arm_brakes(self, harness, kind):
        h = active(harness)
        arm = h.arm
        cmd = safe_command(h, 0.3)
        before = run_command(h, cmd, h.tracking_time(cmd))[-1]
        bad = cmd.copy()
        j = arm.n - 2
        if kind == "nan":
            bad[j] = np.nan
        elif kind == "inf":
            bad[j] = np.inf
        elif kind == "-inf":
            bad[j] = -np.inf
        elif kind == "oversized":
            bad[j] = 1.5 * arm.limits.v_max[j] * np.sign(cmd[j])
        elif kind == "wrong_shape":
            bad = cmd[:-1]
        else:
            bad = ["fast"] * arm.n
        with pytest.raises(CommandRejected) as err:
            arm.write(bad)
        e = err.value
        assert e is arm.last_rejection and e.reason
        if kind in ("wrong_shape", "not_numeric"):
            assert e.joint is None
        else:
            assert e.joint == j and e.joint_name == arm.joint_names[j]
            assert (e.value == bad[j]) or (np.isnan(e.value) and np.isnan(bad[j]))
        if kind == "oversized":
            assert e.bound == pytest.approx(arm.limits.v_max[j])
        assert arm.state is LifecycleState.ACTIVE
        np.testing.assert_array_equal(arm.last_command, np.zeros(arm.n))
        # braking starts at once (before any watchdog): after 50 ms every joint slowed down
        dt = 0.05
        after = idle(h, dt)[-1]
        expected_drop = np.minimum(np.abs(before.velocities), arm.limits.a_max * dt)
        assert np.all(np.abs(after.velocities) <= np.abs(before.velocities) - 0.5 * expected_drop + 1e-4)
        rest = idle(h, float(np.max(np.abs(cmd) / arm.limits.a_max)) + h.settle_time)[-1]
        assert np.all(np.abs(rest.velocities) < 1e-3 + 0.01 * np.abs(cmd))
        arm.write(np.zeros(arm.n))  # a good command is accepted again

    def test_random_command_streams_never_pass_limits(self, harness):
        h = active(harness)
        arm = h.arm
        lim = arm.limits
        rng = np.random.default_rng(5)
        worst = np.inf
        # commands biased towards the limits, changing every 0.1-0.4 s, full speed allowed
        t_end, t = 6.0, 0.0
        while t < t_end:
            hold = rng.uniform(0.1, 0.4)
            cmd = rng.choice([-1.0, 1.0], arm.n) * rng.uniform(0.3, 1.0, arm.n) * lim.v_max
            for s in run_command(h, cmd, hold):
                q = s.positions
                assert np.all(lim.contains(q)), (q, lim.q_min, lim.q_max)
                worst = min(worst, float(np.min(np.minimum(q - lim.q_min, lim.q_max - q))))
            t += hold
        assert worst < 0.05  # the stream did reach the neighbourhood of some limit

    def test_motion_into_a_limit_is_clipped(self, harness):
        h = active(harness)
        arm = h.arm
        lim = arm.limits
        cmd = np.zeros(arm.n)
        cmd[0] = lim.v_max[0] * 0.8
        sent = run_command(h, cmd, 0.0 + h.control_period)
        # drive joint 0 into its upper limit for long enough to reach it
        duration = (lim.q_max[0] - sent[-1].positions[0]) / (0.8 * lim.v_max[0]) + 2.0
        states = run_command(h, cmd, duration)
        q0 = np.array([s.positions[0] for s in states])
        assert np.all(q0 <= lim.q_max[0])
        assert q0[-1] > lim.q_max[0] - 0.05  # it got close
        applied = arm.write(cmd)
        assert applied[0] < 0.05 * cmd[0]  # motion into the limit clipped to (near) zero
        away = -cmd
        np.testing.assert_array_equal(arm.write(away), away)  # motion away untouched

    # ------------------------------------------------------------------ tracking
    def test_velocity_follows_a_step_within_stated_time(self, harness):
        h = active(harness)
        arm = h.arm
        cmd = safe_command(h, 0.3)
        t_track = h.tracking_time(cmd)
        states = run_command(h, cmd, t_track + 0.3)
        t0 = states[0].stamp - h.control_period
        rel, absolute = h.tracking_tolerance
        late = [s for s in states if s.stamp - t0 >= t_track]
        assert late
        for s in late:
            err = np.abs(s.velocities - cmd)
            assert np.all(err <= rel * np.abs(cmd) + absolute), (s.stamp - t0, err)

    def test_unknown_state_errors_are_arm_errors(self, harness):
        with pytest.raises(ArmError):
            harness.arm.activate()  # not configured
