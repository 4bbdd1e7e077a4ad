"""AgileX PiPER arm CAN frames, as pure functions (no I/O).

The PiPER (six joints + gripper, 1 Mbit/s classic CAN, standard 11-bit ids) is driven by
its own controller: the host sends joint position targets and mode frames, the arm
streams its joint feedback.  Frame ids and layouts are those of AgileX's ``piper_sdk``
(protocol V2: ``piper_sdk/piper_msgs/msg_v2/can_id.py``,
``piper_sdk/protocol/protocol_v2/piper_protocol_v2.py`` and the message classes in
``piper_msgs/msg_v2/{transmit,feedback}``).  All multi-byte fields are BIG-endian.

=====  ==================  ============================================================
id     direction           layout
=====  ==================  ============================================================
0x150  host -> arm         motion control 1: B emergency stop (0x01 quick stop, 0x02
                           resume), B trajectory ctrl, B drag-teach ctrl, 5 x 0
0x151  host -> arm         motion control 2: B ctrl mode (0x01 CAN command), B move mode
                           (0x01 MOVE J), B speed [%] 0..100, B mit mode (0x00
                           position-velocity), B residence time, B installation, 2 x 0
0x155  host -> arm         joint targets J1, J2: >i >i  [0.001 deg]
0x156  host -> arm         joint targets J3, J4
0x157  host -> arm         joint targets J5, J6
0x471  host -> arm         motor enable: B motor (1..6 joint, 7 gripper, 0xFF all),
                           B flag (0x01 disable, 0x02 enable), 6 x 0
0x2A1  arm -> host         status: B ctrl mode, B arm status (0x00 normal, 0x01
                           emergency stop, ...), B mode feed, B teach, B motion status,
                           B trajectory no., >H error code (bits 0-5 joint
                           communication error, bits 8-13 joint angle limit)
0x2A5  arm -> host         joint feedback J1, J2: >i >i  [0.001 deg]
0x2A6  arm -> host         joint feedback J3, J4
0x2A7  arm -> host         joint feedback J5, J6
0x251+ arm -> host         drive i (0x251..0x256) high-speed feedback: >h speed
                           [0.001 rad/s], >H current [0.001 A], >i position
=====  ==================  ============================================================
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

MOTION_CTRL_1_ID = 0x150
MOTION_CTRL_2_ID = 0x151
JOINT_CTRL_IDS = (0x155, 0x156, 0x157)
MOTOR_ENABLE_ID = 0x471
STATUS_FEEDBACK_ID = 0x2A1
JOINT_FEEDBACK_IDS = (0x2A5, 0x2A6, 0x2A7)
HIGH_SPEED_FEEDBACK_BASE = 0x250  # + joint number 1..6

CTRL_MODE_STANDBY = 0x00
CTRL_MODE_CAN = 0x01
MOVE_MODE_J = 0x01
MIT_MODE_POSITION_VELOCITY = 0x00
EMERGENCY_STOP = 0x01
EMERGENCY_RESUME = 0x02
MOTOR_ALL = 0xFF
MOTOR_DISABLE = 0x01
MOTOR_ENABLE = 0x02

ARM_STATUS_NORMAL = 0x00
ARM_STATUS_EMERGENCY_STOP = 0x01
ARM_STATUS_NAMES = {
    0x00: "normal",
    0x01: "emergency stop",
    0x02: "no solution",
    0x03: "singularity",
    0x04: "target exceeds limit",
    0x05: "joint communication error",
    0x06: "joint brake not released",
    0x07: "collision",
    0x08: "overspeed during drag teaching",
    0x09: "joint status error",
    0x0A: "other error",
    0x0E: "controller over temperature",
    0x0F: "release resistor over temperature",
}

#: joint feedback / target unit [rad] (0.001 deg)
MILLIDEGREE = math.pi / 180.0 / 1000.0
_PAIR = struct.Struct(">ii")
_HIGH_SPEED = struct.Struct(">hHi")


def rad_to_millidegrees(angle_rad: float) -> int:
    return int(round(angle_rad / MILLIDEGREE))


def millidegrees_to_rad(value: int) -> float:
    return value * MILLIDEGREE


def joint_ctrl_frames(q_rad) -> list[tuple[int, bytes]]:
    """Three frames 0x155..0x157 carrying the six joint targets [rad] as 0.001 deg."""
    md = [rad_to_millidegrees(float(v)) for v in q_rad]
    if len(md) != 6:
        raise ValueError(f"the PiPER has 6 joints, got {len(md)} targets")
    return [(JOINT_CTRL_IDS[k], _PAIR.pack(md[2 * k], md[2 * k + 1])) for k in range(3)]


def decode_joint_pair(data: bytes) -> tuple[float, float]:
    """Two joint angles [rad] from a 0x155..0x157 or 0x2A5..0x2A7 payload."""
    a, b = _PAIR.unpack_from(bytes(data))
    return millidegrees_to_rad(a), millidegrees_to_rad(b)


def joint_feedback_frames(q_rad) -> list[tuple[int, bytes]]:
    """Three frames 0x2A5..0x2A7 carrying the six joint angles [rad] (arm side)."""
    md = [rad_to_millidegrees(float(v)) for v in q_rad]
    return [(JOINT_FEEDBACK_IDS[k], _PAIR.pack(md[2 * k], md[2 * k + 1])) for k in range(3)]


def motion_ctrl_2_frame(
    speed_percent: int = 100,
    ctrl_mode: int = CTRL_MODE_CAN,
    move_mode: int = MOVE_MODE_J,
    mit_mode: int = MIT_MODE_POSITION_VELOCITY,
) -> tuple[int, bytes]:
    if not 0 <= speed_percent <= 100:
        raise ValueError(f"speed_percent must be in 0..100, got {speed_percent}")
    return MOTION_CTRL_2_ID, bytes((ctrl_mode, move_mode, speed_percent, mit_mode, 0, 0, 0, 0))


def motion_ctrl_1_frame(emergency_stop: int) -> tuple[int, bytes]:
    """0x150 with byte 0 = 0x01 (quick stop) or 0x02 (resume)."""
    return MOTION_CTRL_1_ID, bytes((emergency_stop, 0, 0, 0, 0, 0, 0, 0))


def motor_enable_frame(motor: int, enable: bool) -> tuple[int, bytes]:
    return MOTOR_ENABLE_ID, bytes((motor, MOTOR_ENABLE if enable else MOTOR_DISABLE, 0, 0, 0, 0, 0, 0))


def high_speed_frame(joint_number: int, speed_rad_s: float, current_a: float, position: int = 0) -> tuple[int, bytes]:
    """0x251..0x256 drive feedback (arm side): speed 0.001 rad/s, current 0.001 A."""
    speed = max(-32768, min(32767, int(round(speed_rad_s * 1000.0))))
    current = max(0, min(65535, int(round(abs(current_a) * 1000.0))))
    return HIGH_SPEED_FEEDBACK_BASE + joint_number, _HIGH_SPEED.pack(speed, current, int(position))


def decode_high_speed(data: bytes) -> tuple[float, float, int]:
    """-> (speed [rad/s], current [A], raw position)."""
    speed, current, position = _HIGH_SPEED.unpack_from(bytes(data))
    return speed / 1000.0, current / 1000.0, position


@dataclass(frozen=True)
class PiperStatus:
    """Decoded 0x2A1 status frame."""

    ctrl_mode: int
    arm_status: int
    mode_feed: int
    teach_status: int
    motion_status: int
    trajectory_number: int
    error_code: int

    @property
    def communication_error_joints(self) -> tuple[int, ...]:
        return tuple(j for j in range(6) if self.error_code & (1 << j))

    @property
    def angle_limit_joints(self) -> tuple[int, ...]:
        return tuple(j for j in range(6) if self.error_code & (1 << (8 + j)))

    @property
    def is_fault(self) -> bool:
        return self.arm_status not in (ARM_STATUS_NORMAL,) or self.error_code != 0

    def describe(self) -> str:
        name = ARM_STATUS_NAMES.get(self.arm_status, f"0x{self.arm_status:02X}")
        return f"arm status {name}, ctrl mode 0x{self.ctrl_mode:02X}, error code 0x{self.error_code:04X}"


def status_frame(status: PiperStatus) -> tuple[int, bytes]:
    s = status
    return STATUS_FEEDBACK_ID, struct.pack(
        ">BBBBBBH", s.ctrl_mode, s.arm_status, s.mode_feed, s.teach_status, s.motion_status, s.trajectory_number, s.error_code
    )


def decode_status(data: bytes) -> PiperStatus:
    return PiperStatus(*struct.unpack_from(">BBBBBBH", bytes(data)))


# --- limits and drive status (firmware V1.5+; piper_sdk msg_v2 transmit/
# arm_motor_angle_limit_max_spd_config.py, feedback/arm_feedback_low_spd.py) ------------
MOTOR_LIMIT_SET_ID = 0x474
LOW_SPEED_FEEDBACK_BASE = 0x260  # + joint number 1..6
#: low-speed feedback byte 5 (driver status) bit 6: driver enabled
FOC_STATUS_ENABLED = 1 << 6
_LIMITS = struct.Struct(">BhhHx")
_LOW_SPEED = struct.Struct(">HhbBH")


#: 0x474 max joint speed unit [rad/s]: 0.01 from firmware V1.5-8 on (0.001 before)
SPEED_LIMIT_UNIT = 0.01


def motor_limit_frame(
    joint_number: int, q_min_rad: float, q_max_rad: float, v_max_rad_s: float, speed_unit: float = SPEED_LIMIT_UNIT
) -> tuple[int, bytes]:
    """0x474: B motor 1..6, >h max angle [0.1 deg], >h min angle [0.1 deg], >H max joint
    speed [``speed_unit`` rad/s], 1 pad byte."""
    deci = 1800.0 / math.pi
    return MOTOR_LIMIT_SET_ID, _LIMITS.pack(
        joint_number,
        int(round(q_max_rad * deci)),
        int(round(q_min_rad * deci)),
        max(0, min(0x7FFE, int(round(v_max_rad_s / speed_unit)))),
    )


def decode_motor_limit(data: bytes, speed_unit: float = SPEED_LIMIT_UNIT) -> tuple[int, float, float, float]:
    """-> (joint number, q_min [rad], q_max [rad], v_max [rad/s])."""
    joint, hi, lo, v = _LIMITS.unpack_from(bytes(data))
    deci = math.pi / 1800.0
    return joint, lo * deci, hi * deci, v * speed_unit


def low_speed_frame(joint_number: int, enabled: bool, voltage_v: float = 24.0, temperature_c: int = 30) -> tuple[int, bytes]:
    """0x261..0x266: >H voltage [0.1 V], >h driver temperature [deg C], b motor
    temperature [deg C], B driver status (bit 6 enabled), >H bus current [0.001 A]."""
    status = FOC_STATUS_ENABLED if enabled else 0
    return LOW_SPEED_FEEDBACK_BASE + joint_number, _LOW_SPEED.pack(
        int(round(voltage_v * 10)), temperature_c, temperature_c, status, 0
    )


def decode_low_speed(data: bytes) -> tuple[float, int, int, int]:
    """-> (voltage [V], driver temperature, motor temperature, driver status byte)."""
    v, t_drv, t_mot, status, _current = _LOW_SPEED.unpack_from(bytes(data))
    return v / 10.0, t_drv, t_mot, status
