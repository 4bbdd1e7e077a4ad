"""Frame-level tests of the CAN protocols against hand-checked byte tables (no bus).

CiA 301/402 frames are little-endian (CANopen); the PiPER's are big-endian (AgileX
piper_sdk protocol V2).  Each expected byte string below was written out by hand from the
layouts documented in hal/can/cia402.py and hal/can/piper.py.
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from hal.can import cia402 as co
from hal.can import piper as pp
from hal.can.cia402_protocol import Cia402Protocol
from hal.can.piper_protocol import PiperProtocol
from hal.can.protocol import (
    BadFrame,
    CanProtocol,
    CycleCommand,
    Intent,
    UnknownProtocol,
    available_protocols,
    make_protocol,
    protocol_class,
    register_protocol,
)

S = co.DriveState


def msg(arbitration_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)


# ---------------------------------------------------------------- CiA 301 / 402 frames
@pytest.mark.parametrize(
    "frame, expected",
    [
        (co.sync_frame(), (0x080, b"")),
        (co.sync_frame(7), (0x080, b"\x07")),
        (co.rpdo1_frame(3, 0x000F, 1000), (0x203, bytes.fromhex("0f00e8030000"))),
        (co.rpdo1_frame(1, 0x0006, -2), (0x201, bytes.fromhex("0600feffffff"))),
        (co.tpdo1_frame(1, 0x12345678, -1), (0x181, bytes.fromhex("78563412ffffffff"))),
        (co.tpdo2_frame(6, 0x0237, 9), (0x286, bytes.fromhex("370209"))),
        (co.emcy_frame(2, 0x2310, 0x01), (0x082, bytes.fromhex("1023010000000000"))),
        (co.heartbeat_frame(0x7F, 0x05), (0x77F, b"\x05")),
        (co.heartbeat_frame(2, 0x00), (0x702, b"\x00")),
    ],
)
def test_cia402_frame_bytes(frame, expected):
    assert frame == expected


def test_cia402_emcy_with_vendor_bytes_and_decode():
    cob, data = co.emcy_frame(4, 0x8130, 0x11, b"\xaa")
    assert (cob, data) == (0x084, bytes.fromhex("308111aa00000000"))
    e = co.decode_emcy(4, data)
    assert (e.node_id, e.error_code, e.error_register, e.is_reset) == (4, 0x8130, 0x11, False)
    assert "0x8130" in e.describe() and "Monitoring" in e.describe()
    assert co.decode_emcy(4, bytes(8)).is_reset


def test_cia402_decoders_invert_encoders():
    assert co.decode_rpdo1(bytes.fromhex("0f00e8030000")) == (0x000F, 1000)
    assert co.decode_tpdo1(bytes.fromhex("78563412ffffffff")) == (0x12345678, -1)
    assert co.decode_tpdo2(bytes.fromhex("370209")) == (0x0237, 9)


def test_cia402_object_entries():
    assert co.pdo_mapping_entry(0x6040, 0, 16) == 0x60400010
    assert co.pdo_mapping_entry(0x60FF, 0, 32) == 0x60FF0020
    assert co.pdo_mapping_entry(0x6061, 0, 8) == 0x60610008
    assert co.consumer_heartbeat_entry(0x7F, 80) == 0x007F0050
    assert co.split_consumer_heartbeat_entry(0x007F0050) == (0x7F, 80)


@pytest.mark.parametrize(
    "cob, service, node",
    [(0x000, "nmt", 0), (0x080, "sync", 0), (0x085, "emcy", 5), (0x183, "tpdo1", 3), (0x203, "rpdo1", 3),
     (0x286, "tpdo2", 6), (0x581, "sdo_tx", 1), (0x601, "sdo_rx", 1), (0x77F, "heartbeat", 127), (0x300, "other", 0)],
)
def test_cia402_classify(cob, service, node):
    assert co.classify(cob) == (service, node)


@pytest.mark.parametrize(
    "statusword, state",
    [
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x0237, S.OPERATION_ENABLED),
        (0x1637, S.OPERATION_ENABLED),  # + remote, target reached, bit 12
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x021F, S.FAULT_REACTION_ACTIVE),
        (0x0218, S.FAULT),
        (0x0608, S.FAULT),
    ],
)
def test_statusword_decoding(statusword, state):
    assert co.drive_state_from_statusword(statusword) is state


def test_statusword_of_each_state_decodes_to_it():
    for state, sw in co.STATUSWORD_OF_STATE.items():
        assert co.drive_state_from_statusword(sw | co.SW_REMOTE) is state


@pytest.mark.parametrize(
    "controlword, previous, command",
    [
        (0x0006, 0, co.ControlCommand.SHUTDOWN),
        (0x000E, 0, co.ControlCommand.SHUTDOWN),
        (0x0007, 0, co.ControlCommand.SWITCH_ON),
        (0x000F, 0, co.ControlCommand.ENABLE_OPERATION),
        (0x001F, 0, co.ControlCommand.ENABLE_OPERATION),
        (0x0002, 0, co.ControlCommand.QUICK_STOP),
        (0x000B, 0, co.ControlCommand.QUICK_STOP),
        (0x0000, 0, co.ControlCommand.DISABLE_VOLTAGE),
        (0x000D, 0, co.ControlCommand.DISABLE_VOLTAGE),
        (0x0080, 0x0000, co.ControlCommand.FAULT_RESET),
        (0x0080, 0x0080, co.ControlCommand.NONE),
    ],
)
def test_controlword_decoding(controlword, previous, command):
    assert co.control_command(controlword, previous) is command


def test_state_machine_walk_to_operation_enabled_and_back():
    C = co.ControlCommand
    s = S.SWITCH_ON_DISABLED
    s = co.next_drive_state(s, C.SHUTDOWN)
    assert s is S.READY_TO_SWITCH_ON  # transition 2
    s = co.next_drive_state(s, C.SWITCH_ON)
    assert s is S.SWITCHED_ON  # 3
    s = co.next_drive_state(s, C.ENABLE_OPERATION)
    assert s is S.OPERATION_ENABLED  # 4
    assert co.next_drive_state(s, C.SWITCH_ON) is S.SWITCHED_ON  # 5
    assert co.next_drive_state(s, C.SHUTDOWN) is S.READY_TO_SWITCH_ON  # 8
    assert co.next_drive_state(s, C.DISABLE_VOLTAGE) is S.SWITCH_ON_DISABLED  # 9
    assert co.next_drive_state(s, C.QUICK_STOP) is S.QUICK_STOP_ACTIVE  # 11
    assert co.next_drive_state(S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE) is S.SWITCH_ON_DISABLED  # 12
    assert co.next_drive_state(S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, 2) is S.QUICK_STOP_ACTIVE
    assert co.next_drive_state(S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION, 6) is S.OPERATION_ENABLED  # 16
    assert co.next_drive_state(S.FAULT, C.ENABLE_OPERATION) is S.FAULT
    assert co.next_drive_state(S.FAULT, C.FAULT_RESET) is S.SWITCH_ON_DISABLED  # 15
    assert co.next_drive_state(S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION) is S.OPERATION_ENABLED  # 3 + 4
    assert co.next_drive_state(S.SWITCH_ON_DISABLED, C.ENABLE_OPERATION) is S.SWITCH_ON_DISABLED


def test_master_controlwords_reach_operation_enabled_from_every_state():
    for start in S:
        if start in (S.NOT_READY_TO_SWITCH_ON, S.FAULT_REACTION_ACTIVE):
            continue  # the drive leaves these on its own
        state, cw = start, 0x0080 if start is S.FAULT else 0
        for _ in range(6):
            nxt = co.controlword_towards_enabled(state, cw)
            state = co.next_drive_state(state, co.control_command(nxt, cw))
            cw = nxt
        assert state is S.OPERATION_ENABLED, start


def test_axis_scaling():
    s = co.AxisScaling()
    assert s.to_counts(math.pi) == 2**19
    assert s.from_counts(2**20) == pytest.approx(2 * math.pi)
    assert co.AxisScaling(1000.0).to_counts(-0.0015) == -2


# ---------------------------------------------------------------- PiPER frames
def test_piper_joint_frames_big_endian_millidegrees():
    frames = pp.joint_ctrl_frames([math.pi / 2, -math.pi / 2, 0.0, math.radians(0.001), math.radians(-0.001), 1.0])
    assert frames[0] == (0x155, bytes.fromhex("00015f90fffea070"))  # +90000, -90000 mdeg
    assert frames[1] == (0x156, bytes.fromhex("0000000000000001"))
    assert frames[2] == (0x157, bytes.fromhex("ffffffff0000dfd0"))  # -1, 57296 mdeg = 1 rad
    assert pp.decode_joint_pair(frames[0][1]) == pytest.approx((math.pi / 2, -math.pi / 2))
    fb = pp.joint_feedback_frames([0.0] * 6)
    assert [cid for cid, _ in fb] == [0x2A5, 0x2A6, 0x2A7]
    with pytest.raises(ValueError):
        pp.joint_ctrl_frames([0.0] * 5)


@pytest.mark.parametrize(
    "frame, expected",
    [
        (pp.motion_ctrl_2_frame(100), (0x151, bytes.fromhex("0101640000000000"))),
        (pp.motion_ctrl_2_frame(30), (0x151, bytes.fromhex("01011e0000000000"))),
        (pp.motion_ctrl_1_frame(pp.EMERGENCY_STOP), (0x150, bytes.fromhex("0100000000000000"))),
        (pp.motion_ctrl_1_frame(pp.EMERGENCY_RESUME), (0x150, bytes.fromhex("0200000000000000"))),
        (pp.motor_enable_frame(pp.MOTOR_ALL, True), (0x471, bytes.fromhex("ff02000000000000"))),
        (pp.motor_enable_frame(3, False), (0x471, bytes.fromhex("0301000000000000"))),
        (pp.motor_limit_frame(1, -2.6179, 2.6179, 3.0), (0x474, bytes.fromhex("0105dcfa24012c00"))),
        (pp.low_speed_frame(3, True), (0x263, bytes.fromhex("00f0001e1e400000"))),
        (pp.high_speed_frame(2, -1.0, 0.1, 10), (0x252, bytes.fromhex("fc180064" "0000000a"))),
    ],
)
def test_piper_frame_bytes(frame, expected):
    assert frame == expected


def test_piper_decoders():
    assert pp.decode_high_speed(bytes.fromhex("03e800640000000a")) == pytest.approx((1.0, 0.1, 10))
    assert pp.decode_motor_limit(bytes.fromhex("0105dcfa24012c00")) == pytest.approx(
        (1, -1500 * math.pi / 1800, 1500 * math.pi / 1800, 3.0)
    )
    assert pp.decode_low_speed(bytes.fromhex("00f0001e1e400000")) == (24.0, 30, 30, 0x40)
    st = pp.decode_status(bytes.fromhex("0100010000000204"))
    assert (st.ctrl_mode, st.arm_status, st.mode_feed, st.error_code) == (0x01, 0x00, 0x01, 0x0204)
    assert st.communication_error_joints == (2,)  # bit 2 of the low byte (byte 7)
    assert st.angle_limit_joints == (1,)  # bit 9 = bit 1 of the high byte (byte 6)
    assert st.is_fault
    assert pp.status_frame(st) == (0x2A1, bytes.fromhex("0100010000000204"))
    assert not pp.decode_status(bytes.fromhex("0100010000000000")).is_fault


# ---------------------------------------------------------------- protocols (no bus)
def test_registry():
    assert {"cia402", "piper"} <= set(available_protocols())
    assert protocol_class("cia402") is Cia402Protocol
    assert isinstance(make_protocol("piper"), PiperProtocol)
    with pytest.raises(UnknownProtocol) as err:
        make_protocol("canfd-magic")
    assert "cia402" in err.value.known

    class Dummy(CanProtocol):
        name = "dummy"

        def configure(self, link, limits, period, clock=None):
            pass

        def encode(self, command, now):
            return []

        def decode(self, msg, now):
            return False

    register_protocol("dummy", Dummy)
    try:
        assert protocol_class("dummy") is Dummy
    finally:
        from hal.can import protocol

        protocol.PROTOCOLS.pop("dummy")
    with pytest.raises(TypeError):
        register_protocol("bad", int)


def test_cia402_protocol_validates_node_ids():
    with pytest.raises(ValueError):
        Cia402Protocol(node_ids=[1, 2, 3])
    with pytest.raises(ValueError):
        Cia402Protocol(node_ids=[1, 1, 2, 3, 4, 5])
    with pytest.raises(ValueError):
        Cia402Protocol(master_node_id=3)


def test_cia402_encode_walks_state_machine_and_ends_with_sync():
    proto = Cia402Protocol(scaling=co.AxisScaling(1000.0))
    v = np.array([0.5, -0.25, 0, 0, 0, 1e-3])
    frames = proto.encode(CycleCommand(Intent.RUN, v, 0.004), now=0.0)
    assert frames[-1] == (0x080, b"")  # SYNC last
    assert frames[-2] == (0x77F, b"\x05")  # master heartbeat (first cycle)
    # drives in NOT READY -> disable voltage; velocity 0 until operation enabled
    assert frames[0] == (0x201, bytes.fromhex("000000000000"))
    proto.drive_states = [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON] + [S.OPERATION_ENABLED] * 3
    frames = proto.encode(CycleCommand(Intent.RUN, v, 0.004), now=0.001)
    assert len(frames) == 7  # no heartbeat: not due yet
    assert frames[0] == (0x201, bytes.fromhex("060000000000"))
    assert frames[1] == (0x202, bytes.fromhex("070000000000"))
    assert frames[2] == (0x203, bytes.fromhex("0f0000000000"))
    assert frames[5] == (0x206, bytes.fromhex("0f0001000000"))  # 1e-3 rad/s x 1000 counts/rad
    proto.drive_states = [S.OPERATION_ENABLED] * 6
    frames = proto.encode(CycleCommand(Intent.RUN, v, 0.004), now=0.02)
    assert frames[0] == (0x201, bytes.fromhex("0f00f4010000"))  # 500 counts/s
    assert frames[1] == (0x202, bytes.fromhex("0f0006ffffff"))  # -250
    assert frames[-2] == (0x77F, b"\x05")
    frames = proto.encode(CycleCommand(Intent.QUICK_STOP, v, 0.004), now=0.021)
    assert frames[0] == (0x201, bytes.fromhex("020000000000"))
    proto.drive_states = [S.FAULT] * 6
    reset1 = proto.encode(CycleCommand(Intent.FAULT_RESET, v, 0.004), now=0.022)
    reset2 = proto.encode(CycleCommand(Intent.FAULT_RESET, v, 0.004), now=0.023)
    assert reset1[0][1][:2] == b"\x80\x00" and reset2[0][1][:2] == b"\x00\x00"  # edge, then low


def test_cia402_decode_updates_cache_and_reports_faults():
    proto = Cia402Protocol(scaling=co.AxisScaling(1000.0))
    cache = proto.cache
    assert proto.decode(msg(*co.tpdo1_frame(2, 1500, -250)), now=1.0)
    assert cache.positions[1] == pytest.approx(1.5) and cache.velocities[1] == pytest.approx(-0.25)
    assert cache.fresh[1] and not cache.fresh[0] and cache.stamp[1] == 1.0
    proto.decode(msg(*co.tpdo2_frame(2, 0x0237, 9)), now=1.0)
    assert proto.drive_states[1] is S.OPERATION_ENABLED and cache.enabled[1]
    proto.decode(msg(*co.heartbeat_frame(2, 0x05)), now=1.1)
    assert cache.alive[1] == 1.1 and not cache.faults
    proto.decode(msg(*co.emcy_frame(2, 0x2310, 1)), now=1.2)
    proto.decode(msg(*co.emcy_frame(2, 0x0000, 0)), now=1.2)  # error reset: not a fault
    proto.decode(msg(*co.tpdo2_frame(2, 0x0218, 9)), now=1.2)
    faults = cache.take_faults()
    assert [(f.kind, f.joint, f.code) for f in faults] == [("emcy", 1, 0x2310), ("drive fault", 1, 0x0218)]
    assert not proto.decode(msg(0x123, b"\x00"), now=1.3)  # foreign frame
    assert not proto.decode(msg(*co.tpdo1_frame(9, 0, 0)), now=1.3)  # not one of our drives
    cache.begin_cycle()
    assert not cache.fresh.any() and not proto.feedback_complete()



def test_feedback_complete_counts_each_joint_once_per_cycle():
    proto = Cia402Protocol(scaling=co.AxisScaling(1000.0))
    cache = proto.cache
    cache.begin_cycle()
    for node in (1, 2, 2, 3, 4, 5):  # joint 2 twice: still one joint missing
        proto.decode(msg(*co.tpdo1_frame(node, 1000 * node, 0)), now=0.5)
    assert cache.missing == 1 and not proto.feedback_complete()
    assert cache.fresh.tolist() == [True] * 5 + [False] and cache.received.tolist() == [True] * 5 + [False]
    proto.decode(msg(*co.tpdo1_frame(6, 0, 0)), now=0.6)
    assert cache.missing == 0 and proto.feedback_complete() and cache.stamp[5] == 0.6
    cache.begin_cycle()
    assert cache.missing == 6 and not proto.feedback_complete() and cache.received.all()


def test_cia402_run_controlwords_follow_each_state_change():
    """Every RUN cycle's controlword is the state machine's (controlword_towards_enabled),
    whatever the sequence of drive states, with other intents in between."""
    rng = np.random.default_rng(3)
    proto = Cia402Protocol()
    states = list(S)
    previous = [0] * 6
    v = np.full(6, 0.1)
    for k in range(400):
        proto.drive_states = [states[i] for i in rng.integers(0, len(states), 6)] if rng.random() < 0.3 else proto.drive_states
        intent = Intent.RUN if rng.random() < 0.8 else Intent(rng.choice(["hold", "quick stop", "fault reset"]))
        frames = proto.encode(CycleCommand(intent, v, 0.002), now=0.002 * k)
        words = [co.decode_rpdo1(data)[0] for _cob, data in frames[:6]]
        if intent is Intent.RUN:
            assert words == [co.controlword_towards_enabled(s, p) for s, p in zip(proto.drive_states, previous)], k
        previous = words


def test_cia402_decode_rejects_frames_on_drive_ids_and_ignores_others():
    proto = Cia402Protocol()
    for bad in (
        can.Message(arbitration_id=0x1ABCD000 | 0x181, data=bytes(8), is_extended_id=True),
        can.Message(arbitration_id=0x282, data=bytes(12), is_extended_id=False, is_fd=True),
        can.Message(arbitration_id=0x703, data=b"", is_extended_id=False, is_remote_frame=True),
        msg(0x184, bytes(5)),
    ):
        with pytest.raises(BadFrame) as info:
            proto.decode(bad, now=0.0)
        assert info.value.joint == (bad.arbitration_id & 0x7F) - 1
    assert not proto.cache.fresh.any() and proto.cache.frames_in == 0
    extended_sdo = can.Message(arbitration_id=0x1ABCD000 | 0x581, data=bytes(8), is_extended_id=True)
    assert proto.decode(msg(0x581, bytes(8)), 0.0) and not proto.decode(extended_sdo, 0.0)
    assert proto.decode(msg(*co.sync_frame()), 0.0) and proto.decode(msg(*co.heartbeat_frame(0x7F, 5)), 0.0)
    assert not proto.decode(msg(0x7E6, bytes(6)), 0.0)  # no node of this arm: foreign


def test_piper_encode_integrates_velocity_into_targets():
    proto = PiperProtocol()
    proto.cache.positions[:] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    v = np.array([1.0, 0, 0, 0, 0, -0.5])
    frames = proto.encode(CycleCommand(Intent.RUN, v, 0.01), now=0.0)
    assert frames == [pp.motor_enable_frame(pp.MOTOR_ALL, True), pp.motion_ctrl_2_frame(100)]
    proto.driver_enabled[:] = True
    proto.status = pp.PiperStatus(1, 0, 1, 0, 0, 0, 0)
    proto._update_enabled()
    frames = proto.encode(CycleCommand(Intent.RUN, v, 0.01), now=0.01)
    assert [cid for cid, _ in frames] == [0x155, 0x156, 0x157, 0x151]
    # 0.11 rad = 6302.5 mdeg -> 6303 = 0x189F; 0.2 rad = 11459.2 mdeg -> 11459 = 0x2CC3
    assert frames[0][1] == bytes.fromhex("0000189f00002cc3")
    targets = [pp.decode_joint_pair(d) for _, d in frames[:3]]
    q = np.ravel(targets)
    np.testing.assert_allclose(q, [0.11, 0.2, 0.3, 0.4, 0.5, 0.595], atol=1e-5)
    frames = proto.encode(CycleCommand(Intent.QUICK_STOP, v, 0.01), now=0.02)
    assert frames[0] == pp.motion_ctrl_1_frame(pp.EMERGENCY_STOP)


def test_piper_decode_status_faults_and_liveness():
    proto = PiperProtocol()
    proto.decode(msg(*pp.joint_feedback_frames([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])[1]), now=0.5)
    np.testing.assert_allclose(proto.cache.positions[2:4], [0.3, 0.4], atol=1e-5)
    assert proto.cache.fresh.tolist() == [False, False, True, True, False, False]
    proto.decode(msg(*pp.high_speed_frame(6, -0.25, 0.0)), now=0.5)
    assert proto.cache.velocities[5] == pytest.approx(-0.25)
    proto.decode(msg(*pp.status_frame(pp.PiperStatus(1, 0, 1, 0, 0, 0, 0))), now=0.6)
    assert np.all(proto.cache.alive == 0.6) and not proto.cache.faults
    proto.decode(msg(*pp.status_frame(pp.PiperStatus(1, 0x05, 1, 0, 0, 0, 1 << 4))), now=0.7)
    (fault,) = proto.cache.take_faults()
    assert fault.kind == "arm status" and fault.joint == 4
    assert not proto.faults_cleared()
