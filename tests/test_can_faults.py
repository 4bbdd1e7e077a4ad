"""Frame validation, frozen feedback and following error of the CAN driver, against the
emulated arms in one process on the stepped clock (deterministic), both protocols; and
the bus errors a command-line user sees (hal.can.bus, vservo can-bus)."""

from __future__ import annotations

import subprocess
import sys

import can
import numpy as np
import pytest

from hal.arm.interface import LifecycleState
from hal.can import cia402 as co
from hal.can import piper as pp
from hal.can.bus import CanBusError, open_bus
from hal.can.protocol import BadFrame, CycleCommand, Intent, make_protocol
from hal.can.supervision import BadFrames, FollowingError, FollowingMonitor, StalledFeedback
from sim.can_emulator.setup import EmulatedCanSetup

RATE = 250.0
T = 1.0 / RATE
DIRECTIONS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def msg(arbitration_id, data=b"", **flags) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=flags.pop("is_extended_id", False), **flags)


# ------------------------------------------------------------------ pure: the decoders reject
@pytest.mark.parametrize(
    "frame, reason",
    [
        (msg(0x1ABCD181, co.tpdo1_frame(1, 0, 0)[1], is_extended_id=True), "extended"),
        (msg(0x181, bytes(12), is_fd=True), "FD"),
        (msg(0x181, b"", is_remote_frame=True), "remote"),
        (msg(0x181, bytes(5)), "DLC 5, expected 8"),
        (msg(0x281, bytes(2)), "DLC 2, expected 3"),
        (msg(0x701, b""), "DLC 0, expected 1"),
        (msg(0x081, bytes(8), is_fd=True), "FD"),
    ],
)
def test_cia402_decode_rejects_frames_that_cannot_be_a_drives(frame, reason):
    proto = make_protocol("cia402")
    before = proto.cache.positions.copy()
    with pytest.raises(BadFrame) as err:
        proto.decode(frame, 0.0)
    assert reason in err.value.reason and err.value.joint == 0
    np.testing.assert_array_equal(proto.cache.positions, before)  # nothing taken as feedback
    assert not proto.cache.fresh.any()


def test_cia402_foreign_extended_frames_are_foreign_not_bad():
    proto = make_protocol("cia402")
    assert proto.decode(msg(0x18FF1234, bytes(8), is_extended_id=True), 0.0) is False  # J1939 traffic, not ours


@pytest.mark.parametrize("data", [b"", b"\x10\x23", bytes(7)])
def test_an_empty_or_short_emcy_is_a_fault(data):
    proto = make_protocol("cia402")
    assert proto.decode(msg(0x083, data), 0.0)
    (fault,) = proto.cache.take_faults()
    assert fault.kind == "emcy" and fault.joint == 2 and f"({len(data)} bytes, expected 8)" in fault.detail


def test_a_full_emcy_with_code_zero_is_the_error_reset():
    proto = make_protocol("cia402")
    proto.decode(msg(*co.emcy_frame(3, co.EMCY_NO_ERROR)), 0.0)
    assert proto.cache.take_faults() == []


@pytest.mark.parametrize(
    "frame",
    [
        msg(0x1ABCD2A5, bytes(8), is_extended_id=True),
        msg(pp.JOINT_FEEDBACK_IDS[1], bytes(12), is_fd=True),
        msg(pp.STATUS_FEEDBACK_ID, bytes(4)),
        msg(pp.HIGH_SPEED_FEEDBACK_BASE + 3, bytes(8), is_remote_frame=True),
    ],
)
def test_piper_decode_rejects_frames_on_its_feedback_ids(frame):
    proto = make_protocol("piper")
    with pytest.raises(BadFrame):
        proto.decode(frame, 0.0)
    assert not proto.cache.fresh.any() and proto.status is None


def test_following_monitor_window_and_timeout():
    mon = FollowingMonitor(1, window=0.05, timeout=0.02, resolution=1e-5, feedback_period=0.004)
    v = np.array([1.0])
    q = np.zeros(1)
    fresh = np.ones(1, dtype=bool)
    assert mon.update(0.0, q, v, fresh, v) is None  # anchors
    t = 0.0
    verdicts = []
    for k in range(40):  # the joint follows with a 10 ms lag: within the window
        t += 0.004
        verdicts.append(mon.update(t, np.array([t - 0.01]), v, fresh, v))
    assert verdicts == [None] * 40
    frozen_at = t
    q_frozen = np.array([t - 0.01 + 1e-4])  # feedback stops changing: moves by 0 per cycle
    hits = []
    for k in range(30):
        t += 0.004
        q_frozen = q_frozen + 1e-6 * (k % 2)  # not bit-identical: only the following error sees it
        hits.append(mon.update(t, q_frozen.copy(), v, fresh, v))
    first = next(i for i, h in enumerate(hits) if h is not None)
    assert hits[first].kind == "following error"
    # error grows at 1 rad/s from 0.01: over 0.05 after ~40 ms, plus the 20 ms time-out
    assert 0.04 <= (first + 1) * 0.004 <= 0.08, (first, frozen_at)
    assert hits[first].duration >= 0.02 - 1e-9


def test_following_monitor_stall_check_needs_a_reported_velocity():
    mon = FollowingMonitor(1, window=10.0, timeout=0.02, resolution=1e-5, feedback_period=0.004)
    fresh = np.ones(1, dtype=bool)
    q = np.array([0.5])
    mon.update(0.0, q, np.zeros(1), fresh, np.zeros(1))
    assert all(mon.update(0.004 * k, q, np.zeros(1), fresh, np.zeros(1)) is None for k in range(1, 10))  # at rest
    verdict = None
    for k in range(10, 14):
        verdict = verdict or mon.update(0.004 * k, q, np.array([0.3]), fresh, np.array([0.3]))
    assert verdict is not None and verdict.kind == "stalled feedback" and verdict.count == 3


# ------------------------------------------------------------------ the driver against the emulated arms
@pytest.fixture(params=["cia402", "piper"])
def pair(request):
    p = EmulatedCanSetup(request.param, "ur5e", clock="stepped", rate=RATE)
    yield p
    p.close()


def run(pair, cmd, duration: float, period: float = 0.01) -> None:
    for _ in range(int(round(duration / period))):
        if pair.arm.state is LifecycleState.ACTIVE:
            pair.arm.write(cmd)
        pair.advance(period)


def start_moving(pair, fraction: float = 0.2) -> np.ndarray:
    arm = pair.arm
    arm.configure()
    arm.activate()
    cmd = DIRECTIONS * fraction * arm.limits.v_max
    run(pair, cmd, 0.4)
    assert arm.state is LifecycleState.ACTIVE, arm.fault
    return cmd


def stopping_bound(pair, cmd, latency: float, tolerance: float = 0.03) -> np.ndarray:
    v = np.abs(cmd)
    return v * (latency + 2 * T) + v**2 / (2 * pair.arm.limits.a_max) + tolerance


@pytest.mark.hil
@pytest.mark.parametrize("kind", ["spoof", "fd"])
def test_spoofed_and_fd_feedback_is_rejected_and_faults_past_the_limit(pair, kind):
    arm, emu = pair.arm, pair.emulator
    cmd = start_moving(pair)
    q0 = emu.positions()
    emu.set_feedback_fault(kind, 2)
    run(pair, cmd, 0.3)
    assert arm.state is LifecycleState.FAULTED
    assert isinstance(arm.fault, BadFrames) and arm.fault.count == arm.bad_frames.limit + 1
    assert ("extended" if kind == "spoof" else "FD") in arm.fault.last
    # never taken as feedback: the driver's positions stayed the emulator's
    np.testing.assert_allclose(arm.read().positions, emu.positions(), atol=2e-3)
    moved = np.abs(emu.positions() - q0)
    feedback_period = arm.protocol.feedback_period or T
    assert np.all(moved <= stopping_bound(pair, cmd, latency=(arm.bad_frames.limit + 1) * max(T, feedback_period))), moved
    # latched until reset; the spoofer still there faults again after the limit
    emu.set_feedback_fault(kind, 2, False)
    arm.reset()
    arm.activate()
    run(pair, cmd, 0.2)
    assert arm.state is LifecycleState.ACTIVE


@pytest.mark.hil
def test_bad_frames_below_the_limit_are_counted_not_a_fault(pair):
    arm, emu = pair.arm, pair.emulator
    cmd = start_moving(pair)
    fid = co.TPDO1_BASE + 1 if pair.protocol == "cia402" else pp.JOINT_FEEDBACK_IDS[0]
    for _ in range(arm.bad_frames.limit):
        emu.send_frame(msg(fid, bytes(3)))  # wrong DLC
    run(pair, cmd, 0.1)
    assert arm.state is LifecycleState.ACTIVE
    assert arm.counters.extra["bad_frames"] == arm.bad_frames.limit
    assert "DLC 3, expected 8" in arm.diagnostics()["last_bad_frame"]


@pytest.mark.hil
def test_frozen_feedback_is_caught_within_a_few_cycles(pair):
    arm, emu = pair.arm, pair.emulator
    cmd = start_moving(pair)
    q0 = emu.positions()
    emu.set_feedback_fault("freeze", 2)
    run(pair, cmd, 0.3)
    assert arm.state is LifecycleState.FAULTED
    assert isinstance(arm.fault, StalledFeedback) and arm.fault.joint in (2, 3)
    moved = np.abs(emu.positions() - q0)
    period = arm.protocol.feedback_period if pair.protocol == "piper" else T
    assert np.all(moved <= stopping_bound(pair, cmd, latency=arm.following.stall_cycles * max(T, period))), moved


@pytest.mark.hil
def test_a_joint_that_stops_following_faults_with_a_following_error():
    """The feedback is live but wrong (a drive reporting a position that lags further and
    further behind): not a repeat, so the following-error window catches it."""
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE)
    try:
        arm, emu = pair.arm, pair.emulator
        cmd = start_moving(pair)
        drive = emu.drives[1]
        real = drive.value_of
        slow = {"q": None}

        def lagging(index, sub):
            if index == co.OD_POSITION_ACTUAL:
                q = emu.joints.positions()[1]
                slow["q"] = q if slow["q"] is None else slow["q"] + 0.25 * (q - slow["q"]) * 0.1
                return drive.scaling.to_counts(slow["q"] + 1e-5 * (emu.syncs % 2))
            return real(index, sub)

        drive.value_of = lagging
        run(pair, cmd, 0.5)
        assert arm.state is LifecycleState.FAULTED
        assert isinstance(arm.fault, FollowingError) and arm.fault.joint == 1
        assert abs(arm.fault.error) > arm.following.window[1]
    finally:
        pair.close()


@pytest.mark.hil
def test_piper_feedback_loss_faults(piper_pair=None):
    pair = EmulatedCanSetup("piper", "ur5e", clock="stepped", rate=RATE)
    try:
        arm, emu = pair.arm, pair.emulator
        cmd = start_moving(pair)
        q0 = emu.positions()
        emu.set_feedback_fault("drop", 4)
        run(pair, cmd, 0.3)
        assert arm.state is LifecycleState.FAULTED and "no feedback" in str(arm.fault) and arm.fault.joint in (4, 5)
        moved = np.abs(emu.positions() - q0)
        assert np.all(moved <= stopping_bound(pair, cmd, latency=arm.stale_limit * T, tolerance=0.05)), moved
    finally:
        pair.close()


@pytest.mark.hil
def test_bus_off_error_frame_is_reported_as_bus_off():
    pair = EmulatedCanSetup("cia402", None, clock="stepped", rate=RATE)
    try:
        pair.arm.configure()
        pair.arm.activate()
        pair.emulator.send_error_frame(bus_off=True)
        pair.advance(0.02)
        assert pair.arm.state is LifecycleState.FAULTED and "bus-off" in str(pair.arm.fault)
    finally:
        pair.close()


def test_the_realtime_arm_leaves_the_switch_interval_alone_unless_asked():
    from hal.can.clock import acquire_switch_interval as _acquire_switch_interval
    from hal.can.clock import release_switch_interval as _release_switch_interval

    before = sys.getswitchinterval()
    _acquire_switch_interval(0.0005)
    _acquire_switch_interval(0.001)
    assert sys.getswitchinterval() == 0.0005
    _release_switch_interval(0.0005)
    assert sys.getswitchinterval() == min(0.001, before)
    _release_switch_interval(0.001)
    assert sys.getswitchinterval() == before


@pytest.mark.hil
def test_realtime_arm_restores_the_switch_interval_on_shutdown():
    before = sys.getswitchinterval()
    pair = EmulatedCanSetup("cia402", None, clock="realtime", rate=RATE, driver_options={"switch_interval": 0.0005})
    try:
        pair.arm.configure()
        assert sys.getswitchinterval() == 0.0005
    finally:
        pair.close()
    assert sys.getswitchinterval() == before
    default = EmulatedCanSetup("cia402", None, clock="realtime", rate=RATE)
    try:
        default.arm.configure()
        assert sys.getswitchinterval() == before
    finally:
        default.close()


# ------------------------------------------------------------------ clear errors
@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({}, ["no CAN interface given", "vservo can-bus"]),
        ({"interface": "no-such"}, ["unknown python-can interface", "socketcan"]),
        ({"interface": "remote"}, ["needs the server's address"]),
        ({"interface": "remote", "channel": "ws://127.0.0.1:1/"}, ["connection refused", "vservo can-bus --port 1"]),
    ],
)
def test_bad_bus_options_give_one_clear_line(kwargs, words, monkeypatch):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", "/nonexistent")
    with pytest.raises(CanBusError) as err:
        open_bus(**kwargs)
    text = str(err.value)
    assert "\n" not in text and "reset()" not in text
    for w in words:
        assert w in text, text


def test_socketcan_without_kernel_support_says_what_to_do_instead():
    try:
        bus = open_bus("socketcan", "vservo-no-such-can")
    except CanBusError as exc:
        assert "\n" not in str(exc)
        assert "no SocketCAN" in str(exc) or "no such network interface" in str(exc)
        assert "vservo can-bus" in str(exc)
    else:  # pragma: no cover - a machine with an interface of that name
        bus.shutdown()
        pytest.fail("opened a SocketCAN interface that should not exist")


@pytest.mark.parametrize(
    "args, words",
    [
        (["emulate-arm"], ["no CAN interface given"]),
        (["emulate-arm", "--can-interface", "remote", "--can-channel", "ws://127.0.0.1:1/"], ["connection refused"]),
        (["can-monitor", "--can-interface", "remote"], ["needs the server's address"]),
        (["emulate-arm", "--node-ids", "1,x"], ["node ids"]),
    ],
)
def test_can_commands_fail_with_one_line(args, words, tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-m", "hal.tools.cli", *args], capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr and "reset()" not in out.stderr
    lines = out.stderr.strip().splitlines()
    if lines[0].startswith("usage:"):  # argparse: the usage, then one error line
        lines = lines[-1:]
    assert len(lines) == 1, out.stderr
    for w in words:
        assert w in lines[0], lines[0]


@pytest.mark.hil
def test_can_bus_relays_frames_with_their_flags_between_clients():
    from hal.can.virtual_bus import VirtualCanBus

    with VirtualCanBus(port=0) as server:
        a, b, c = (open_bus("remote", server.url) for _ in range(3))
        try:
            sent = [msg(0x181, bytes(range(8))), msg(0x1ABCD181, b"\x01", is_extended_id=True),
                    msg(0x181, bytes(12), is_fd=True), can.Message(is_error_frame=True, arbitration_id=0x40, data=bytes(8))]
            for m in sent:
                a.send(m)
            for bus in (b, c):
                got = [bus.recv(2.0) for _ in sent]
                assert [g.arbitration_id for g in got] == [m.arbitration_id for m in sent]
                assert [bytes(g.data) for g in got] == [bytes(m.data) for m in sent]
                assert [(g.is_extended_id, g.is_fd, g.is_error_frame) for g in got] == [
                    (m.is_extended_id, m.is_fd, m.is_error_frame) for m in sent]
            assert a.recv(0.2) is None  # not echoed to the sender
            assert server.clients == 3
        finally:
            for bus in (a, b, c):
                bus.shutdown()


def test_can_bus_port_in_use_is_one_clear_line():
    from hal.can.virtual_bus import VirtualBusError, VirtualCanBus

    with VirtualCanBus(port=0) as first:
        with pytest.raises(VirtualBusError) as err:
            VirtualCanBus(port=first.port)
    assert "in use" in str(err.value) and "--port 0" in str(err.value)


def test_encode_of_a_cycle_is_unchanged_by_validation():
    proto = make_protocol("cia402")
    proto.drive_states = [co.DriveState.OPERATION_ENABLED] * 6
    frames = proto.encode(CycleCommand(Intent.RUN, np.full(6, 0.1), T), 0.0)
    assert len(frames) == 6 + 1 + 1  # RPDO1 x 6, the master heartbeat, SYNC
