"""CANopen CiA 301 / CiA 402 frames and the CiA 402 drive state machine, as pure functions.

No I/O here: every function maps numbers to ``(arbitration_id, data)`` pairs or back, so
the byte layouts are checked against hand-written tables (tests/test_can_protocols.py)
and shared by the driver (:mod:`hal.can.cia402_protocol`), the emulated drives
(:mod:`sim.can_emulator.cia402_drives`) and the bus monitor (:mod:`hal.can.monitor`).

CANopen is little-endian.  The predefined connection set (CiA 301) gives the COB-IDs:

========================  ===================  ======================================
service                   COB-ID               data
========================  ===================  ======================================
NMT command               0x000                [command, node id (0 = all)] (sent by ``canopen``)
SYNC                      0x080                empty (or 1 counter byte)
EMCY                      0x080 + node         <H error code, B error register, 5 bytes
TPDO1 (drive -> master)   0x180 + node         <i position actual 0x6064, <i velocity
                                               actual 0x606C   (every SYNC, type 1)
RPDO1 (master -> drive)   0x200 + node         <H controlword 0x6040, <i target
                                               velocity 0x60FF (applied at SYNC, type 1)
TPDO2 (drive -> master)   0x280 + node         <H statusword 0x6041, <b modes display
                                               0x6061 (on change + event timer, type 255)
SDO request / response    0x600 / 0x580 + node (served by ``canopen``)
heartbeat                 0x700 + node         [NMT state]
========================  ===================  ======================================

This PDO layout keeps the cyclic traffic to SYNC + 6 RPDO (6 bytes) + 6 TPDO (8 bytes) a
cycle for six axes; the statusword travels on change (and every event-timer period), and
faults also arrive as EMCY.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

# --- COB-ID bases (CiA 301 predefined connection set) -----------------------------------
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700

# --- object indices (CiA 301 / CiA 402) -------------------------------------------------
OD_ERROR_REGISTER = 0x1001
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_RPDO1_COMM = 0x1400
OD_RPDO1_MAP = 0x1600
OD_TPDO1_COMM = 0x1800
OD_TPDO2_COMM = 0x1801
OD_TPDO1_MAP = 0x1A00
OD_TPDO2_MAP = 0x1A01
OD_ABORT_CONNECTION = 0x6007
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES_OF_OPERATION = 0x6060
OD_MODES_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_SOFTWARE_POSITION_LIMIT = 0x607D
OD_MAX_MOTOR_SPEED = 0x6080
OD_QUICK_STOP_DECELERATION = 0x6085
OD_TARGET_VELOCITY = 0x60FF

#: Mode of operation 0x6060 value of cyclic synchronous velocity.
MODE_CSV = 9

#: 0x6007 abort connection option codes (reaction to heartbeat / RPDO loss).
ABORT_NO_ACTION = 0
ABORT_FAULT = 1
ABORT_DISABLE_VOLTAGE = 2
ABORT_QUICK_STOP = 3

# --- NMT ---------------------------------------------------------------------------------
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

#: Heartbeat state byte -> name.
NMT_STATE_NAMES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}
NMT_COMMAND_NAMES = {
    NMT_START: "start",
    NMT_STOP: "stop",
    NMT_PRE_OPERATIONAL: "enter pre-operational",
    NMT_RESET_NODE: "reset node",
    NMT_RESET_COMMUNICATION: "reset communication",
}

# --- EMCY error codes used here (CiA 301 / CiA 402 tables) ------------------------------
EMCY_NO_ERROR = 0x0000
EMCY_CONTINUOUS_OVERCURRENT = 0x2310
EMCY_HEARTBEAT_ERROR = 0x8130  # life guard / heartbeat consumer error
EMCY_RPDO_TIMEOUT = 0x8250  # RPDO deadline (event timer) elapsed
EMCY_FOLLOWING_ERROR = 0x8611
EMCY_POSITION_LIMIT = 0x8612  # reference limit


class DriveState(enum.Enum):
    """The CiA 402 power drive system states (statusword bits 0-3, 5, 6)."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value, state) in the order they must be tested (CiA 402 statusword table).
_STATUSWORD_PATTERNS = (
    (0x004F, 0x0000, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x004F, 0x0040, DriveState.SWITCH_ON_DISABLED),
    (0x006F, 0x0021, DriveState.READY_TO_SWITCH_ON),
    (0x006F, 0x0023, DriveState.SWITCHED_ON),
    (0x006F, 0x0027, DriveState.OPERATION_ENABLED),
    (0x006F, 0x0007, DriveState.QUICK_STOP_ACTIVE),
    (0x004F, 0x000F, DriveState.FAULT_REACTION_ACTIVE),
    (0x004F, 0x0008, DriveState.FAULT),
)

#: Statusword bits 0-6 a drive reports in each state (bit 4 "voltage enabled" and bit 5
#: "quick stop" set where the state has them).
STATUSWORD_OF_STATE = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x0000,
    DriveState.SWITCH_ON_DISABLED: 0x0040,
    DriveState.READY_TO_SWITCH_ON: 0x0031,
    DriveState.SWITCHED_ON: 0x0033,
    DriveState.OPERATION_ENABLED: 0x0037,
    DriveState.QUICK_STOP_ACTIVE: 0x0017,
    DriveState.FAULT_REACTION_ACTIVE: 0x001F,
    DriveState.FAULT: 0x0018,
}
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11

# Controlword commands (CiA 402): bit0 switch on, bit1 enable voltage, bit2 quick stop
# (active low), bit3 enable operation, bit7 fault reset (rising edge).
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_DISABLE_OPERATION = 0x0007
CW_FAULT_RESET = 0x0080


def drive_state_from_statusword(statusword: int) -> DriveState:
    """The CiA 402 state a statusword reports."""
    for mask, value, state in _STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    # bits 0-3 = 0b0xxx with bit 6 combinations not in the table: treat as not ready
    return DriveState.NOT_READY_TO_SWITCH_ON


class ControlCommand(enum.Enum):
    """A controlword decoded as one of the CiA 402 device-control commands."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"
    NONE = "none"


def control_command(controlword: int, previous_controlword: int = 0) -> ControlCommand:
    """Decode a controlword (``previous_controlword`` detects the fault-reset rising edge)."""
    if controlword & 0x80 and not previous_controlword & 0x80:
        return ControlCommand.FAULT_RESET
    if controlword & 0x80:
        return ControlCommand.NONE  # bit 7 held high: no new command
    if controlword & 0x02 == 0:
        return ControlCommand.DISABLE_VOLTAGE
    if controlword & 0x06 == 0x02:
        return ControlCommand.QUICK_STOP
    if controlword & 0x07 == 0x06:
        return ControlCommand.SHUTDOWN
    if controlword & 0x0F == 0x07:
        return ControlCommand.SWITCH_ON
    if controlword & 0x0F == 0x0F:
        return ControlCommand.ENABLE_OPERATION
    return ControlCommand.NONE


def next_drive_state(state: DriveState, command: ControlCommand, quick_stop_option: int = 2) -> DriveState:
    """CiA 402 device-control transition taken by a drive in ``state`` on ``command``.

    Transition numbers of CiA 402 in the comments.  Transitions that need time (13-14:
    fault reaction, the end of a quick stop ramp) are done by the drive itself, not here.
    ``quick_stop_option`` is 0x605A: values 5-8 keep the drive in quick stop active after
    the ramp, so that "enable operation" resumes it (transition 16).
    """
    S, C = DriveState, ControlCommand
    if state is S.NOT_READY_TO_SWITCH_ON:
        return state  # transition 1 is automatic once the drive initialised
    if state is S.SWITCH_ON_DISABLED:
        return S.READY_TO_SWITCH_ON if command is C.SHUTDOWN else state  # 2
    if state is S.READY_TO_SWITCH_ON:
        if command is C.SWITCH_ON:
            return S.SWITCHED_ON  # 3
        if command is C.ENABLE_OPERATION:
            return S.OPERATION_ENABLED  # 3 + 4
        if command in (C.DISABLE_VOLTAGE, C.QUICK_STOP):
            return S.SWITCH_ON_DISABLED  # 7
        return state
    if state is S.SWITCHED_ON:
        if command is C.ENABLE_OPERATION:
            return S.OPERATION_ENABLED  # 4
        if command is C.SHUTDOWN:
            return S.READY_TO_SWITCH_ON  # 6
        if command in (C.DISABLE_VOLTAGE, C.QUICK_STOP):
            return S.SWITCH_ON_DISABLED  # 10
        return state
    if state is S.OPERATION_ENABLED:
        if command is C.SWITCH_ON:
            return S.SWITCHED_ON  # 5 (disable operation)
        if command is C.SHUTDOWN:
            return S.READY_TO_SWITCH_ON  # 8
        if command is C.DISABLE_VOLTAGE:
            return S.SWITCH_ON_DISABLED  # 9
        if command is C.QUICK_STOP:
            return S.QUICK_STOP_ACTIVE  # 11
        return state
    if state is S.QUICK_STOP_ACTIVE:
        if command is C.DISABLE_VOLTAGE:
            return S.SWITCH_ON_DISABLED  # 12
        if command is C.ENABLE_OPERATION and 5 <= quick_stop_option <= 8:
            return S.OPERATION_ENABLED  # 16
        return state
    if state is S.FAULT:
        return S.SWITCH_ON_DISABLED if command is C.FAULT_RESET else state  # 15
    return state  # FAULT_REACTION_ACTIVE: the drive finishes its reaction first


def controlword_towards_enabled(state: DriveState, previous_controlword: int) -> int:
    """The controlword a master sends to move a drive in ``state`` one step towards
    operation enabled (and keep it there).

    A fault is reset with a rising edge of bit 7, so from FAULT the master first sends
    0x0000 when its previous controlword already had bit 7 set.
    """
    S = DriveState
    if state is S.FAULT:
        return CW_DISABLE_VOLTAGE if previous_controlword & 0x80 else CW_FAULT_RESET
    if state is S.SWITCH_ON_DISABLED:
        return CW_SHUTDOWN
    if state is S.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    if state in (S.SWITCHED_ON, S.OPERATION_ENABLED):
        return CW_ENABLE_OPERATION
    # not ready / fault reaction / quick stop active: leave through switch on disabled
    return CW_DISABLE_VOLTAGE


# --- frames ----------------------------------------------------------------------------
_RPDO1 = struct.Struct("<Hi")
_TPDO1 = struct.Struct("<ii")
_TPDO2 = struct.Struct("<Hb")
_EMCY = struct.Struct("<HB5s")


def sync_frame(counter: int | None = None) -> tuple[int, bytes]:
    """SYNC, without counter (CiA 301 0x1019 = 0) or with a counter byte 1..240."""
    return SYNC_ID, b"" if counter is None else bytes((counter,))


def rpdo1_frame(node_id: int, controlword: int, target_velocity: int) -> tuple[int, bytes]:
    """RPDO1: controlword 0x6040 (U16) + target velocity 0x60FF (I32, velocity units)."""
    return RPDO1_BASE + node_id, _RPDO1.pack(controlword & 0xFFFF, int(target_velocity))


def decode_rpdo1(data: bytes) -> tuple[int, int]:
    """-> (controlword, target velocity)."""
    return _RPDO1.unpack_from(bytes(data))


def tpdo1_frame(node_id: int, position: int, velocity: int) -> tuple[int, bytes]:
    """TPDO1: position actual 0x6064 (I32, position units) + velocity actual 0x606C (I32)."""
    return TPDO1_BASE + node_id, _TPDO1.pack(int(position), int(velocity))


def decode_tpdo1(data: bytes) -> tuple[int, int]:
    """-> (position actual, velocity actual)."""
    return _TPDO1.unpack_from(bytes(data))


def tpdo2_frame(node_id: int, statusword: int, mode_display: int) -> tuple[int, bytes]:
    """TPDO2: statusword 0x6041 (U16) + modes of operation display 0x6061 (I8)."""
    return TPDO2_BASE + node_id, _TPDO2.pack(statusword & 0xFFFF, int(mode_display))


def decode_tpdo2(data: bytes) -> tuple[int, int]:
    """-> (statusword, modes of operation display)."""
    return _TPDO2.unpack_from(bytes(data))


def emcy_frame(node_id: int, error_code: int, error_register: int = 0, vendor: bytes = b"") -> tuple[int, bytes]:
    """EMCY: error code (U16), error register 0x1001 (U8), 5 vendor-specific bytes."""
    return EMCY_BASE + node_id, _EMCY.pack(error_code, error_register, bytes(vendor)[:5].ljust(5, b"\0"))


@dataclass(frozen=True)
class Emergency:
    """A decoded EMCY: ``error_code`` 0x0000 means "error reset / no error"."""

    node_id: int
    error_code: int
    error_register: int
    vendor: bytes

    @property
    def is_reset(self) -> bool:
        return self.error_code & 0xFF00 == 0

    def describe(self) -> str:
        from canopen.emcy import EmcyError

        text = EmcyError(self.error_code, self.error_register, self.vendor, 0.0).get_desc()
        return f"EMCY 0x{self.error_code:04X} ({text}) register 0x{self.error_register:02X} from node {self.node_id}"


def decode_emcy(node_id: int, data: bytes) -> Emergency:
    code, register, vendor = _EMCY.unpack_from(bytes(data).ljust(8, b"\0"))
    return Emergency(node_id, code, register, vendor)


def heartbeat_frame(node_id: int, nmt_state: int) -> tuple[int, bytes]:
    """Heartbeat: one byte, the NMT state (0x00 boot-up, 0x04, 0x05, 0x7F)."""
    return HEARTBEAT_BASE + node_id, bytes((nmt_state & 0x7F,))


def consumer_heartbeat_entry(producer_node_id: int, timeout_ms: int) -> int:
    """A 0x1016 sub-entry: bits 16-23 producer node id, bits 0-15 consumer time [ms]."""
    return ((producer_node_id & 0x7F) << 16) | (int(timeout_ms) & 0xFFFF)


def split_consumer_heartbeat_entry(entry: int) -> tuple[int, int]:
    """-> (producer node id, consumer time [ms])."""
    return (entry >> 16) & 0x7F, entry & 0xFFFF


def pdo_mapping_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (0x16xx/0x1Axx sub 1..8): index << 16 | subindex << 8 | length."""
    return (index << 16) | (subindex << 8) | bits


#: COB-ID base (bits 7-10) -> CiA 301 service, in the predefined connection set
SERVICE_OF_BASE = {
    EMCY_BASE: "emcy",
    TPDO1_BASE: "tpdo1",
    RPDO1_BASE: "rpdo1",
    TPDO2_BASE: "tpdo2",
    SDO_TX_BASE: "sdo_tx",
    SDO_RX_BASE: "sdo_rx",
    HEARTBEAT_BASE: "heartbeat",
}


def classify(arbitration_id: int) -> tuple[str, int]:
    """The CiA 301 service and node id of a COB-ID in the predefined connection set."""
    if arbitration_id == NMT_ID:
        return "nmt", 0
    if arbitration_id == SYNC_ID:
        return "sync", 0
    return SERVICE_OF_BASE.get(arbitration_id & 0x780, "other"), arbitration_id & 0x7F


@dataclass(frozen=True)
class AxisScaling:
    """Conversion between joint units and drive units for one axis.

    ``counts_per_unit``: the drive's position units (encoder counts) per rad (or per m) of the
    motor; ``gear_ratio``: motor rad per joint rad (> 0); ``direction``: +1 when the motor turns
    the joint's positive way, -1 otherwise; ``offset``: the joint position [rad] at which the
    drive reads 0 counts.  Positions: ``counts = direction * gear_ratio * counts_per_unit *
    (q - offset)``; velocities [counts/s] and accelerations [counts/s^2] (the drive's 0x60FF /
    0x606C / 0x6085 units once its factor group is set so) without the offset.  Default: a
    20-bit encoder per revolution, direct drive.  The drive file (:mod:`hal.can.drive_file`)
    holds one per joint.
    """

    counts_per_unit: float = 2**20 / (2 * 3.141592653589793)
    gear_ratio: float = 1.0
    direction: int = 1
    offset: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.counts_per_unit) and self.counts_per_unit > 0):
            raise ValueError(f"counts per unit must be finite and > 0, got {self.counts_per_unit!r}")
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ValueError(f"the gear ratio must be finite and > 0, got {self.gear_ratio!r}")
        if self.direction not in (1, -1):
            raise ValueError(f"the direction must be 1 or -1, got {self.direction!r}")
        if not math.isfinite(self.offset):
            raise ValueError(f"the offset must be finite, got {self.offset!r}")

    @property
    def counts_per_joint_unit(self) -> float:
        """Signed drive counts per joint rad (or m): direction * gear ratio * counts per unit."""
        return self.direction * self.gear_ratio * self.counts_per_unit

    def to_counts(self, value: float) -> int:
        """A joint velocity [rad/s] (or acceleration, or position difference) in drive counts."""
        return int(round(value * self.counts_per_joint_unit))

    def from_counts(self, counts: int) -> float:
        """The inverse of :meth:`to_counts`."""
        return counts / self.counts_per_joint_unit

    def position_to_counts(self, q: float) -> int:
        """A joint position [rad] as the drive's position (0x6064, 0x607D) [counts]."""
        return int(round((q - self.offset) * self.counts_per_joint_unit))

    def position_from_counts(self, counts: int) -> float:
        """The joint position [rad] of a drive position [counts]."""
        return counts / self.counts_per_joint_unit + self.offset
