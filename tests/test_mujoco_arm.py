"""MuJoCo-specific behaviour of the simulated arm (the generic part is the contract suite):
the watchdog, the real-time clock, teleporting, the registry entry."""

from __future__ import annotations

import time

import numpy as np
import pytest

from hal.arm.backends import make_arm
from hal.arm.errors import ArmError
from hal.arm.interface import LifecycleState
from sim.mujoco_arm import MujocoArm

pytestmark = pytest.mark.sim


def test_registry_builds_a_mujoco_arm():
    arm = make_arm("mujoco", robot="ur5e", clock="stepped")
    assert isinstance(arm, MujocoArm) and arm.robot.name == "ur5e"
    arm.shutdown()


def test_watchdog_brakes_without_fresh_commands():
    arm = MujocoArm("ur5e", command_timeout=0.1)
    arm.configure()
    arm.activate()
    cmd = np.array([-0.3, 0.0, 0.0, 0.0, 0.0, 0.3])
    for _ in range(30):
        arm.write(cmd)
        arm.advance(0.01)
    assert abs(arm.read().velocities[0] + 0.3) < 0.01
    arm.advance(0.09)  # still within the timeout: keeps going
    assert abs(arm.read().velocities[0] + 0.3) < 0.01
    arm.advance(0.3)  # timeout passed: braked (0.3 rad/s at 4 rad/s^2 takes 75 ms)
    assert np.all(np.abs(arm.read().velocities) < 1e-3)
    assert arm.counters.extra["watchdog"] == 1
    assert arm.state is LifecycleState.ACTIVE  # a fresh command moves it again
    arm.write(cmd)
    arm.advance(0.05)
    assert arm.read().velocities[0] < -0.1
    arm.shutdown()


def test_stepped_arm_is_deterministic():
    def run():
        arm = MujocoArm("ur5e")
        arm.configure()
        arm.activate()
        rng = np.random.default_rng(3)
        for _ in range(50):
            arm.write(rng.uniform(-0.5, 0.5, 6))
            arm.advance(0.01)
        s = arm.read()
        arm.shutdown()
        return s.positions

    np.testing.assert_array_equal(run(), run())


def test_batched_steps_equal_servo_steps(monkeypatch):
    """advance() batches physics steps when the drive would not change the set-point:
    the result must be bitwise that of running the drive at every step."""

    def run(batch: bool):
        arm = MujocoArm("ur5e")
        if not batch:
            monkeypatch.setattr(arm, "_steady_for", lambda steps: False)
        arm.configure()
        arm.activate()
        cmd = np.array([0.4, -0.3, 0.3, 0.5, -0.5, 1.0])
        for k in range(120):  # steady phases, a change, limits approached, watchdog expiry
            if k < 100:
                arm.write(cmd if k < 60 else -cmd)
            arm.advance(0.02)
        s = arm.read()
        arm.shutdown()
        return s.positions, s.velocities

    for a, b in zip(run(True), run(False)):
        np.testing.assert_array_equal(a, b)


def test_set_joint_positions_only_when_not_active():
    arm = MujocoArm("ur5e")
    q = arm.robot.q_home + 0.1
    arm.set_joint_positions(q)
    arm.configure()
    np.testing.assert_allclose(arm.read().positions, q)
    arm.activate()
    with pytest.raises(ArmError):
        arm.set_joint_positions(arm.robot.q_home)
    arm.stop()
    with pytest.raises(ArmError):
        arm.set_joint_positions(arm.robot.q_max + 1.0)
    arm.shutdown()


def test_realtime_clock_follows_the_wall_clock():
    arm = MujocoArm("ur5e", clock="realtime")
    try:
        with pytest.raises(ArmError):
            arm.advance(0.01)
        arm.configure()
        arm.activate()
        s0 = arm.read()
        assert abs(s0.stamp - time.monotonic()) < 0.1  # stamps on the monotonic clock
        t_end = time.monotonic() + 0.4
        cmd = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
        while time.monotonic() < t_end:
            arm.write(cmd)
            time.sleep(0.01)
        s1 = arm.read()
        elapsed_sim = arm.sim_time
        # the physics followed the wall clock (loosely: the machine is shared)
        assert 0.2 < elapsed_sim < 0.6, elapsed_sim
        assert s1.stamp > s0.stamp and s1.positions[5] > s0.positions[5] + 0.05
    finally:
        arm.shutdown()
    assert arm.state is LifecycleState.FINALIZED and arm._thread is None
