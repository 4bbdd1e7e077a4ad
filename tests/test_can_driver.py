"""Hardware-in-the-loop style tests: the CAN arm driver (hal.can.driver.CanArm) against
emulated arms (sim.can_emulator) whose joints are the MuJoCo UR5e, on python-can's
``virtual`` bus in one process, both on the stepped clock (deterministic: each driver
cycle's SYNC advances the emulated physics by one period).

Every fault test asserts how far the arm moved after the fault, against the bound
``|v| (latency + 2 periods) + v^2 / (2 a_max) + tolerance`` per joint.

The tests at the end run the emulator as a separate process (``vservo emulate-arm``) and the
driver here, on the shared virtual bus of ``vservo can-bus`` (and on SocketCAN as well where
``VSERVO_CAN_CHANNEL`` names a channel, e.g. ``vcan0``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from hal.arm.errors import ArmCommunicationError, ArmFault, LifecycleError
from hal.arm.interface import LifecycleState
from hal.can import cia402 as co
from hal.can.protocol import BringUpError, CanLink
from hal.robot import RobotModel
from sim.can_emulator.setup import EmulatedCanSetup, unique_virtual_channel

pytestmark = pytest.mark.hil

RATE = 250.0
T = 1.0 / RATE
DIRECTIONS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


@pytest.fixture
def cia402():
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE)
    yield pair
    pair.close()


@pytest.fixture
def piper():
    pair = EmulatedCanSetup("piper", "ur5e", clock="stepped", rate=RATE)
    yield pair
    pair.close()


def start_moving(pair: EmulatedCanSetup, fraction: float = 0.2, duration: float = 0.4) -> np.ndarray:
    """Configure (if needed), activate and run at ``fraction`` v_max until at speed; the command."""
    arm = pair.arm
    if arm.state is LifecycleState.UNCONFIGURED:
        arm.configure()
    arm.activate()
    cmd = DIRECTIONS * fraction * arm.limits.v_max
    run(pair, cmd, duration)
    assert np.all(np.abs(pair.emulator.velocities()) > 0.8 * np.abs(cmd))
    return cmd


def run(pair: EmulatedCanSetup, cmd, duration: float, period: float = 0.01) -> None:
    """Write ``cmd`` every ``period`` for ``duration`` [s] while ACTIVE (then just cycle)."""
    for _ in range(int(round(duration / period))):
        if pair.arm.state is LifecycleState.ACTIVE:
            pair.arm.write(cmd)
        pair.advance(period)


def stopping_bound(pair: EmulatedCanSetup, cmd, latency: float, tolerance: float = 0.01) -> np.ndarray:
    """How far [rad] each joint may move after a fault detected ``latency`` [s] late."""
    v = np.abs(cmd)
    a = pair.arm.limits.a_max
    return v * (latency + 2 * T) + v**2 / (2 * a) + tolerance


def fault_while_moving(pair: EmulatedCanSetup, inject, latency: float, duration: float = 0.6,
                       tolerance: float = 0.01, **moving) -> np.ndarray:
    """Move, ``inject()`` a fault, keep commanding for ``duration`` [s]; assert the arm
    FAULTED and came to rest within the stopping bound of the fault. The command."""
    cmd = start_moving(pair, **moving)
    q0 = pair.emulator.positions()
    inject()
    run(pair, cmd, duration)
    assert pair.arm.state is LifecycleState.FAULTED
    moved = np.abs(pair.emulator.positions() - q0)
    assert np.all(moved <= stopping_bound(pair, cmd, latency, tolerance)), moved
    assert np.all(np.abs(pair.emulator.velocities()) < 2e-3)
    return cmd


def assert_at_rest(pair: EmulatedCanSetup, q_before: np.ndarray, duration: float = 0.3) -> None:
    pair.advance(duration)
    assert np.all(np.abs(pair.emulator.velocities()) < 2e-3)
    np.testing.assert_allclose(pair.emulator.positions(), q_before, atol=2e-3)


# ------------------------------------------------------------------ bring-up
def test_bringup_configures_every_drive_by_sdo(cia402):
    arm, emu = cia402.arm, cia402.emulator
    arm.configure()
    lim = arm.limits
    for i, d in enumerate(emu.drives):
        c = d.scaling.counts_per_unit
        assert d.node.nmt.state == "OPERATIONAL"
        assert d.get(co.OD_MODES_OF_OPERATION) == co.MODE_CSV
        assert d.get(co.OD_PRODUCER_HEARTBEAT) == 20
        assert co.split_consumer_heartbeat_entry(d.get(co.OD_CONSUMER_HEARTBEAT, 1)) == (0x7F, 80)
        assert d.get(co.OD_RPDO1_COMM, 5) == 50  # RPDO deadline [ms]
        assert d.get(co.OD_ABORT_CONNECTION) == co.ABORT_FAULT
        assert d.get(co.OD_SOFTWARE_POSITION_LIMIT, 1) == round(lim.q_min[i] * c)
        assert d.get(co.OD_SOFTWARE_POSITION_LIMIT, 2) == round(lim.q_max[i] * c)
        assert d.get(co.OD_MAX_MOTOR_SPEED) == round(lim.v_max[i] * c)
        assert d.get(co.OD_QUICK_STOP_DECELERATION) == round(lim.a_max[i] * c)
        assert d.mapping(0x1600) == [(0x6040, 0, 16), (0x60FF, 0, 32)]
        assert d.mapping(0x1A00) == [(0x6064, 0, 32), (0x606C, 0, 32)]
        assert d.mapping(0x1A01) == [(0x6041, 0, 16), (0x6061, 0, 8)]
        assert d.state is co.DriveState.SWITCH_ON_DISABLED  # configured: not enabled
    np.testing.assert_allclose(arm.read().positions, emu.positions(), atol=1e-5)
    arm.activate()
    assert emu.states() == ["operation enabled"] * 6
    assert arm.diagnostics()["drive_states"] == ["operation enabled"] * 6


def test_bringup_without_drives_fails_with_the_step_and_node():
    from hal.can.driver import CanArm

    arm = CanArm("ur5e", interface="virtual", channel=unique_virtual_channel(), clock="stepped",
                 protocol_options={"sdo_timeout": 0.05})
    with pytest.raises(BringUpError) as err:
        arm.configure()
    assert err.value.step == "SDO configuration" and err.value.node == 1
    assert arm.state is LifecycleState.UNCONFIGURED
    arm.shutdown()


def test_a_drive_refusing_the_mode_is_not_enabled(cia402):
    """A drive whose mode is not CSV refuses operation enabled: activate() faults."""
    arm, emu = cia402.arm, cia402.emulator
    arm.configure()
    emu.drives[4].put(co.OD_MODES_OF_OPERATION, 0, 0)  # someone changed the mode
    with pytest.raises(ArmFault) as err:
        arm.activate()
    assert "operation enabled" in str(err.value)
    assert arm.state is LifecycleState.FAULTED


# ------------------------------------------------------------------ closed loop
def test_same_commands_move_the_emulated_arm_like_the_direct_mujoco_arm(cia402):
    """A velocity profile through CAN (250 Hz CSV) and straight to the MuJoCo arm."""
    from sim.mujoco_arm import MujocoArm

    direct = MujocoArm("ur5e", clock="stepped")
    direct.configure()
    direct.activate()
    can_arm = cia402.arm
    can_arm.configure()
    can_arm.activate()
    v_max = direct.limits.v_max
    q_direct, q_can = [], []
    for k in range(150):  # 1.5 s, a command every 10 ms
        t = k * 0.01
        cmd = 0.3 * v_max * np.sin(2 * np.pi * 0.8 * t + np.arange(6)) * DIRECTIONS
        direct.write(cmd)
        can_arm.write(cmd)
        direct.advance(0.01)
        cia402.advance(0.01)
        q_direct.append(direct.read().positions)
        q_can.append(can_arm.read().positions)
    q_direct, q_can = np.array(q_direct), np.array(q_can)
    travel = np.ptp(q_direct, axis=0)
    assert np.all(travel > 0.2)  # the profile really moved every joint
    err = np.abs(q_can - q_direct).max(axis=0)
    assert np.all(err < 0.01), err  # [rad] over ~0.3-0.5 rad of travel
    np.testing.assert_allclose(q_can[-1], cia402.emulator.positions(), atol=1e-5)  # feedback = physics
    direct.shutdown()


def test_watchdog_brakes_when_commands_stop_and_nothing_resumes(cia402):
    arm = cia402.arm
    cmd = start_moving(cia402)
    cia402.advance(arm.command_timeout + np.max(np.abs(cmd) / arm.limits.a_max) + 0.2)  # no write
    assert np.all(np.abs(cia402.emulator.velocities()) < 2e-3)
    assert arm.counters.extra["watchdog"] == 1
    assert arm.state is LifecycleState.ACTIVE  # braked, not faulted: a new write() moves again
    q = cia402.emulator.positions()
    cia402.advance(0.5)
    np.testing.assert_allclose(cia402.emulator.positions(), q, atol=1e-3)  # nothing resumed


def test_limits_enforced_before_encoding_seen_on_the_wire():
    """Sniff the RPDOs: target velocities never exceed v_max and brake into a limit."""
    lim_pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE,
                                q_initial=[-1.57, -1.57, 2.6, -1.57, -1.57, 0.0])
    sniffer = can.Bus(interface="virtual", channel=lim_pair.channel)
    try:
        arm = lim_pair.arm
        arm.configure()
        arm.activate()
        cmd = np.zeros(6)
        cmd[2] = arm.limits.v_max[2]  # full speed into the elbow's upper limit (2.8 rad)
        cmd[0] = -arm.limits.v_max[0]
        run(lim_pair, cmd, 1.0)
        q = lim_pair.emulator.positions()
        assert q[2] <= arm.limits.q_max[2] and q[2] > arm.limits.q_max[2] - 0.05
        counts = lim_pair.emulator.drives[0].scaling.counts_per_unit
        targets = []
        while (m := sniffer.recv(timeout=0)) is not None:
            if m.arbitration_id & 0x780 == co.RPDO1_BASE:
                targets.append((m.arbitration_id & 0x7F, co.decode_rpdo1(m.data)[1] / counts))
        elbow = np.array([v for node, v in targets if node == 3])
        base = np.array([v for node, v in targets if node == 1])
        assert len(elbow) > 200
        assert np.all(np.abs(base) <= arm.limits.v_max[0] + 1e-5)
        assert np.all(np.abs(elbow) <= arm.limits.v_max[2] + 1e-5)
        assert np.max(elbow) > 0.5  # [rad/s] it did go fast towards the limit
        assert np.all(np.abs(elbow[-20:]) < 0.05)  # and braked to (near) zero at the limit
        dv = np.abs(np.diff(base))
        assert np.all(dv <= arm.limits.a_max[0] * T + 1e-5)  # ramped within a_max per cycle
    finally:
        sniffer.shutdown()
        lim_pair.close()


# ------------------------------------------------------------------ faults: the driver stops and latches
def test_emcy_latches_a_fault_and_every_drive_stops(cia402):
    arm, emu = cia402.arm, cia402.emulator
    cmd = fault_while_moving(cia402, lambda: emu.inject_emcy(3, co.EMCY_CONTINUOUS_OVERCURRENT), latency=T)
    assert arm.fault.joint == 3 and "0x2310" in str(arm.fault)
    assert emu.states()[3] == "fault" and set(emu.states()[:3] + emu.states()[4:]) == {"switch on disabled"}
    with pytest.raises(LifecycleError):
        arm.write(cmd)
    assert_at_rest(cia402, emu.positions())  # latched: nothing moves by itself
    arm.reset()  # fault reset (controlword bit 7 edge) clears the drive's fault
    assert emu.states() == ["switch on disabled"] * 6 and arm.state is LifecycleState.CONFIGURED
    arm.activate()
    run(cia402, cmd, 0.3)
    assert np.all(np.abs(emu.velocities()) > 0.5 * np.abs(cmd))


def test_drive_heartbeat_loss_latches_until_it_comes_back(cia402):
    arm, emu = cia402.arm, cia402.emulator
    timeout = arm.protocol.liveness_timeout + arm.protocol.heartbeat_period
    fault_while_moving(cia402, lambda: emu.silence_heartbeat(1), latency=timeout)
    assert isinstance(arm.fault, ArmCommunicationError) and arm.fault.joint == 1
    assert "heartbeat" in str(arm.fault)
    arm.reset()  # the heartbeat is still missing: the fault comes back at once
    cia402.advance(0.02)
    assert arm.state is LifecycleState.FAULTED
    emu.silence_heartbeat(1, False)
    cia402.advance(0.1)
    arm.reset()
    cia402.advance(0.1)
    assert arm.state is LifecycleState.CONFIGURED
    arm.activate()


def test_one_percent_dropped_feedback_tolerated_a_burst_beyond_the_stale_limit_stops(cia402):
    arm, emu = cia402.arm, cia402.emulator
    arm.feedback_timeout = 0.02  # a dropped TPDO costs this wait per cycle
    rng = np.random.default_rng(7)
    tpdo1 = set(range(co.TPDO1_BASE + 1, co.TPDO1_BASE + 7))
    emu.drop_filter = lambda cob: cob in tpdo1 and rng.random() < 0.01
    cmd = start_moving(cia402, fraction=0.1, duration=2.0)
    assert arm.state is LifecycleState.ACTIVE  # isolated losses: counted, not a fault
    assert emu.frames_dropped > 10 and arm.counters.extra["stale_cycles"] >= emu.frames_dropped
    q0 = emu.positions()
    emu.drop_filter = lambda cob: cob == co.TPDO1_BASE + 4  # drive 4's feedback disappears
    run(cia402, cmd, 0.5)
    assert arm.state is LifecycleState.FAULTED and arm.fault.joint == 3
    assert f"for {arm.stale_limit} cycles" in str(arm.fault)
    moved = np.abs(emu.positions() - q0)
    assert np.all(moved <= stopping_bound(cia402, cmd, latency=arm.stale_limit * T)), moved
    assert np.all(np.abs(emu.velocities()) < 2e-3)


def test_error_frame_on_the_bus_latches_a_fault(cia402):
    arm, emu = cia402.arm, cia402.emulator
    fault_while_moving(cia402, emu.send_error_frame, latency=T)
    assert "error frame" in str(arm.fault) and arm.counters.extra["error_frames"] == 1


def test_controller_reporting_bus_off_latches_a_fault(cia402, monkeypatch):
    arm = cia402.arm

    def inject():
        monkeypatch.setattr(type(arm.link.bus), "state", property(lambda self: can.BusState.ERROR))

    fault_while_moving(cia402, inject, latency=T)
    assert "bus-off" in str(arm.fault)


def test_bus_off_stops_the_driver_and_the_drives_stop_on_their_own(cia402, monkeypatch):
    """Sends fail (bus-off): the driver latches; no SYNC/RPDO reaches the drives any
    more, so their RPDO deadline makes them stop by themselves."""
    arm, emu = cia402.arm, cia402.emulator
    cmd = start_moving(cia402)
    q0 = emu.positions()

    def bus_off(msg, timeout=None):
        raise can.CanOperationError("Transmit buffer full / bus-off")

    monkeypatch.setattr(arm.link.bus, "send", bus_off)
    cia402.advance(T)
    assert arm.state is LifecycleState.FAULTED and "send failed" in str(arm.fault)
    emu.advance(0.6)  # the drives' own time goes on without any frame from the driver
    assert [d.fault_code for d in emu.drives] == [co.EMCY_RPDO_TIMEOUT] * 6
    moved = np.abs(emu.positions() - q0)
    assert np.all(moved <= stopping_bound(cia402, cmd, latency=arm.protocol.rpdo_deadline)), moved
    assert np.all(np.abs(emu.velocities()) < 2e-3)


# ------------------------------------------------------------------ the drives stop on their own
def test_drives_stop_on_rpdo_deadline_when_the_driver_dies(cia402):
    arm, emu = cia402.arm, cia402.emulator
    cmd = start_moving(cia402)
    q0 = emu.positions()
    arm.link, link = None, arm.link  # the driver process "dies": not a frame more
    emu.advance(0.6)
    assert [d.fault_code for d in emu.drives] == [co.EMCY_RPDO_TIMEOUT] * 6
    assert emu.states() == ["fault"] * 6
    moved = np.abs(emu.positions() - q0)
    assert np.all(moved <= stopping_bound(cia402, cmd, latency=arm.protocol.rpdo_deadline)), moved
    assert np.all(np.abs(emu.velocities()) < 2e-3)
    arm.link = link


def test_drives_stop_on_consumer_heartbeat_when_the_driver_dies():
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE,
                            driver_options={"protocol_options": {"rpdo_deadline": 1.0}})
    try:
        arm, emu = pair.arm, pair.emulator
        cmd = start_moving(pair)
        q0 = emu.positions()
        arm.link, link = None, arm.link
        emu.advance(0.6)
        assert [d.fault_code for d in emu.drives] == [co.EMCY_HEARTBEAT_ERROR] * 6
        timeout = arm.protocol.heartbeat_timeout + arm.protocol.heartbeat_period
        moved = np.abs(emu.positions() - q0)
        assert np.all(moved <= stopping_bound(pair, cmd, latency=timeout)), moved
        assert np.all(np.abs(emu.velocities()) < 2e-3)
        arm.link = link
    finally:
        pair.close()


# ------------------------------------------------------------------ PiPER
def test_piper_bringup_sets_joint_limits_and_moves(piper):
    arm, emu = piper.arm, piper.emulator
    arm.configure()
    np.testing.assert_allclose(emu.q_max, arm.limits.q_max, atol=2e-3)  # 0.1 deg resolution
    np.testing.assert_allclose(emu.v_max, arm.limits.v_max, atol=0.01)
    assert not emu.enabled.any()
    cmd = start_moving(piper)
    assert emu.enabled.all() and emu.ctrl_mode == 0x01


def test_piper_arm_status_error_latches_and_the_arm_stops(piper):
    arm, emu = piper.arm, piper.emulator
    fault_while_moving(piper, lambda: emu.inject_joint_error(2), latency=T, tolerance=0.03)
    assert arm.fault.joint == 2
    assert emu.emergency_stop  # the driver sent the quick stop 0x150


def test_piper_status_loss_latches(piper):
    arm, emu = piper.arm, piper.emulator
    cmd = start_moving(piper)
    emu.status_silenced = True
    run(piper, cmd, 0.4)
    assert arm.state is LifecycleState.FAULTED and "heartbeat" in str(arm.fault)


def test_piper_arm_holds_when_the_driver_dies(piper):
    """Position targets: a silent driver leaves the arm at its last target, one lead away."""
    arm, emu = piper.arm, piper.emulator
    cmd = start_moving(piper)
    q0 = emu.positions()
    arm.link, link = None, arm.link
    emu.advance(0.6)
    moved = np.abs(emu.positions() - q0)
    lead = arm.protocol.max_lead + 3 * np.abs(cmd) * T
    assert np.all(moved <= lead + stopping_bound(piper, cmd, latency=2 * T)), moved
    assert np.all(np.abs(emu.velocities()) < 2e-3)
    arm.link = link



def test_send_many_hands_a_cycle_to_every_receiver_as_python_can_would():
    """The virtual bus's fast path: each other bus of the channel gets every frame, in
    order, with python-can's fields (timestamp, channel, is_rx), all queued at once; a bus
    whose send is replaced on the instance gets bus.send per frame."""
    channel = unique_virtual_channel("send-many")
    sender, first, second = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    link = CanLink(sender)
    try:
        frames = [(0x201 + k, bytes([k] * 6)) for k in range(6)] + [co.sync_frame()]
        before = time.time()
        link.send_many(iter(frames))  # any iterable
        for bus in (first, second):
            got = [bus.recv(0.5) for _ in frames]
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames
            assert all(m.is_rx and m.channel == channel and not m.is_extended_id for m in got)
            assert all(before <= m.timestamp <= time.time() for m in got)
            assert bus.recv(0.0) is None
        assert link.frames_out == len(frames)
        sent = []
        sender.send = sent.append  # e.g. a test's failing bus: honoured, no fast path
        link.send_many(frames[:2])
        assert [(m.arbitration_id, bytes(m.data)) for m in sent] == frames[:2] and first.recv(0.05) is None
    finally:
        link.close()
        first.shutdown()
        second.shutdown()


# ------------------------------------------------------------------ real-time clocks (threads)
@pytest.mark.parametrize("protocol", ["cia402", "piper"])
def test_realtime_driver_and_emulator_on_the_virtual_bus(protocol):
    # in one process, the pair loosens the supervision deadlines to ~0.25 s (the threads of
    # both sides share the interpreter and two busy cores): this checks the threaded path
    pair = EmulatedCanSetup(protocol, "ur5e", clock="realtime", rate=RATE)
    assert pair.arm.stale_limit == 25
    try:
        arm, emu = pair.arm, pair.emulator
        arm.configure()
        arm.activate()
        cmd = DIRECTIONS * 0.1 * arm.limits.v_max
        q0 = emu.positions()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.6:
            arm.write(cmd)
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        moved = emu.positions() - q0
        assert arm.state is LifecycleState.ACTIVE, arm.fault
        # generous: the machine is shared; the ramp costs |v| / a_max / 2 of travel
        np.testing.assert_allclose(moved, cmd * elapsed, rtol=0.35, atol=0.01)
        np.testing.assert_allclose(arm.read().positions, emu.positions(), atol=0.02)
        arm.stop()
        time.sleep(0.3)
        assert np.all(np.abs(emu.velocities()) < 5e-3)
        assert np.median(arm.cycle_times) < 2e-3  # work per cycle [s], not the wait
    finally:
        pair.close()


# ------------------------------------------------------------------ two processes
# On the shared virtual bus of `vservo can-bus` (python-can's remote interface) always, and on
# SocketCAN where VSERVO_CAN_CHANNEL names one (e.g. vcan0: modprobe vcan; ip link add dev vcan0
# type vcan; ip link set up vcan0). tests/test_can_two_process.py has the fault drills.
CHANNEL = os.environ.get("VSERVO_CAN_CHANNEL")
BUSES = ["remote"] + (["socketcan"] if CHANNEL else [])


@pytest.fixture(params=BUSES)
def two_process_bus(request):
    """(interface, channel, CanArm options) of a bus another process can reach (through the
    virtual bus's server, at 100 Hz with the relaxed deadlines: the machine is shared)."""
    from hal.can.supervision import relaxed_supervision

    if request.param == "socketcan":
        yield "socketcan", CHANNEL, {"rate": RATE}
        return
    server = subprocess.Popen([sys.executable, "-m", "hal.tools.cli", "can-bus", "--port", "0"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    first = server.stdout.readline()
    assert first.startswith("# vservo can-bus"), first
    yield "remote", first.split()[3], {"rate": 100.0, **relaxed_supervision("cia402")}
    server.terminate()
    server.wait(timeout=5)


@pytest.fixture
def emulator_process(two_process_bus):
    interface, channel, _ = two_process_bus
    proc = subprocess.Popen(
        [sys.executable, "-m", "hal.tools.cli", "emulate-arm", "--can-protocol", "cia402", "--can-interface", interface,
         "--can-channel", channel, "--kinematic", "--q-start", *map(str, RobotModel.load("ur5e").q_home),
         "--rate", str(two_process_bus[2]["rate"])],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    first = proc.stdout.readline()  # "# emulated cia402 arm on ..." once the drives booted
    assert first.startswith("# emulated"), first
    yield proc
    if proc.poll() is None:
        proc.terminate()
        proc.wait(timeout=5)


@pytest.mark.multiproc
def test_two_processes_move_and_emulator_death_latches(two_process_bus, emulator_process):
    from hal.can.driver import CanArm

    interface, channel, options = two_process_bus
    arm = CanArm("ur5e", interface=interface, channel=channel, clock="realtime", **options)
    try:
        arm.configure()
        arm.activate()
        cmd = DIRECTIONS * 0.1 * arm.limits.v_max
        q0 = arm.read().positions
        for _ in range(50):
            arm.write(cmd)
            time.sleep(0.01)
        assert arm.state is LifecycleState.ACTIVE, arm.fault
        assert np.all(np.sign(arm.read().positions - q0) == np.sign(cmd))
        emulator_process.kill()  # the arm disappears from the bus
        time.sleep(1.0)
        assert arm.state is LifecycleState.FAULTED
        assert "heartbeat" in str(arm.fault) or "no feedback" in str(arm.fault), arm.fault
    finally:
        arm.shutdown()


@pytest.mark.multiproc
def test_two_processes_drives_stop_when_the_driver_process_dies(two_process_bus, emulator_process):
    interface, channel, options = two_process_bus
    code = (
        "import numpy as np, time, os\n"
        "from hal.can.driver import CanArm\n"
        f"arm = CanArm('ur5e', interface={interface!r}, channel={channel!r}, **{options!r})\n"
        "arm.configure(); arm.activate()\n"
        "for _ in range(50):\n"
        "    arm.write(0.1 * arm.limits.v_max); time.sleep(0.01)\n"
        "os._exit(0)\n"  # dies without stop or shutdown
    )
    sniffer = can.Bus(interface=interface, channel=channel)
    try:
        driver = subprocess.Popen([sys.executable, "-c", code])
        emcy = set()
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:  # read all along (the socket buffer is finite)
            m = sniffer.recv(timeout=0.05)
            if m is not None and m.arbitration_id & 0x780 == co.EMCY_BASE and m.arbitration_id != co.SYNC_ID:
                emcy.add(co.decode_emcy(m.arbitration_id & 0x7F, m.data).error_code)
            if driver.poll() is not None and t_end > time.monotonic() + 1.0:
                t_end = time.monotonic() + 1.0  # one more second after the driver died
        assert driver.returncode == 0
        assert emcy & {co.EMCY_RPDO_TIMEOUT, co.EMCY_HEARTBEAT_ERROR}
    finally:
        sniffer.shutdown()
