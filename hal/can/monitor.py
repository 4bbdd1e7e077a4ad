"""``vservo can-monitor``: decode a CAN arm's traffic live, for a person debugging a bus.

Every frame becomes one line (time, id, service, decoded fields in joint units); faults
(EMCY, drive fault states, PiPER error status, error frames, NMT changes away from
operational) are marked ``!!``.  Every ``--summary`` seconds a table per joint: state,
position, velocity, last command, frames seen.

    vservo can-monitor --can-interface socketcan --can-channel can0 --can-protocol cia402
    vservo can-monitor --can-channel vcan0 --can-protocol piper --faults-only

The frame decoder :class:`TrafficDecoder` is pure (a ``can.Message`` in, a
:class:`DecodedFrame` out) and shared with the tests.
"""

from __future__ import annotations

import argparse
import math
import struct
import sys
import time
from dataclasses import dataclass, field

import can

from hal.can import cia402 as co
from hal.can.logs import sigterm_as_interrupt
from hal.can import piper as pp

PROTOCOL_CHOICES = ("auto", "cia402", "piper")
_PIPER_IDS = {
    pp.MOTION_CTRL_1_ID,
    pp.MOTION_CTRL_2_ID,
    *pp.JOINT_CTRL_IDS,
    pp.MOTOR_ENABLE_ID,
    pp.MOTOR_LIMIT_SET_ID,
    pp.STATUS_FEEDBACK_ID,
    *pp.JOINT_FEEDBACK_IDS,
    *range(pp.HIGH_SPEED_FEEDBACK_BASE + 1, pp.HIGH_SPEED_FEEDBACK_BASE + 7),
    *range(pp.LOW_SPEED_FEEDBACK_BASE + 1, pp.LOW_SPEED_FEEDBACK_BASE + 7),
}
_SDO_COMMANDS = {0x20: "download", 0x40: "upload", 0x60: "download ok", 0x80: "abort"}


@dataclass(frozen=True)
class DecodedFrame:
    """One frame, decoded: ``service`` (e.g. "TPDO1", "EMCY"), ``joint`` index or None,
    ``text`` (human-readable fields), ``fault`` (a fault indication)."""

    service: str
    joint: int | None
    text: str
    fault: bool = False


@dataclass
class JointView:
    state: str = "?"
    position: float = math.nan
    velocity: float = math.nan
    command: float = math.nan
    frames: int = 0


@dataclass
class TrafficDecoder:
    """Decodes frames of ``protocol`` ("cia402", "piper", "auto": CANopen for the
    configured ``node_ids``, PiPER ids otherwise); ``counts_per_unit``: CiA 402 position
    units per rad (velocity units per rad/s), as configured on the drives."""

    protocol: str = "auto"
    node_ids: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
    counts_per_unit: float = co.AxisScaling().counts_per_unit
    joints: list[JointView] = field(default_factory=list)
    _last_controlword: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOL_CHOICES:
            raise ValueError(f"protocol must be one of {PROTOCOL_CHOICES}, got {self.protocol!r}")
        self.joints = [JointView() for _ in range(max(6, len(self.node_ids)))]

    def decode(self, msg: can.Message) -> DecodedFrame:
        if msg.is_error_frame:
            return DecodedFrame("ERROR", None, "error frame (bus error reported by a controller)", True)
        if self.protocol == "piper":
            return self._piper(msg)
        if self.protocol == "auto":
            cid = msg.arbitration_id
            if cid in _PIPER_IDS and (cid & 0x7F) not in self.node_ids:
                return self._piper(msg)
        return self._cia402(msg)

    # ------------------------------------------------------------------ CiA 402
    def _joint(self, node_id: int) -> int | None:
        try:
            return self.node_ids.index(node_id)
        except ValueError:
            return None

    def _cia402(self, msg: can.Message) -> DecodedFrame:
        service, node = co.classify(msg.arbitration_id)
        data = bytes(msg.data)
        j = self._joint(node)
        c = self.counts_per_unit
        view = self.joints[j] if j is not None else None
        if view is not None:
            view.frames += 1
        try:
            if service == "nmt":
                name = co.NMT_COMMAND_NAMES.get(data[0], f"0x{data[0]:02X}")
                return DecodedFrame("NMT", None, f"{name} -> {'all nodes' if data[1] == 0 else f'node {data[1]}'}")
            if service == "sync":
                return DecodedFrame("SYNC", None, f"counter {data[0]}" if data else "")
            if service == "rpdo1" and len(data) >= 6:
                cw, target = co.decode_rpdo1(data)
                cmd = co.control_command(cw, self._last_controlword.get(node, 0))
                self._last_controlword[node] = cw
                if view is not None:
                    view.command = target / c
                return DecodedFrame(
                    "RPDO1", j, f"node {node} controlword 0x{cw:04X} ({cmd.value}) target {target} = {target / c:+.4f} rad/s"
                )
            if service == "tpdo1" and len(data) >= 8:
                pos, vel = co.decode_tpdo1(data)
                if view is not None:
                    view.position, view.velocity = pos / c, vel / c
                return DecodedFrame("TPDO1", j, f"node {node} position {pos / c:+.5f} rad velocity {vel / c:+.4f} rad/s")
            if service == "tpdo2" and len(data) >= 2:
                sw = struct.unpack_from("<H", data)[0]
                state = co.drive_state_from_statusword(sw)
                if view is not None:
                    view.state = state.value
                mode = f" mode {struct.unpack_from('b', data, 2)[0]}" if len(data) >= 3 else ""
                fault = state in (co.DriveState.FAULT, co.DriveState.FAULT_REACTION_ACTIVE)
                return DecodedFrame("TPDO2", j, f"node {node} statusword 0x{sw:04X} ({state.value}){mode}", fault)
            if service == "emcy":
                e = co.decode_emcy(node, data)
                return DecodedFrame("EMCY", j, e.describe(), not e.is_reset)
            if service == "heartbeat" and data:
                state = co.NMT_STATE_NAMES.get(data[0] & 0x7F, f"0x{data[0]:02X}")
                return DecodedFrame("HEARTBEAT", j, f"node {node} {state}", data[0] & 0x7F not in (0x05, 0x7F, 0x00))
            if service in ("sdo_rx", "sdo_tx") and len(data) >= 4:
                index, sub = struct.unpack_from("<HB", data, 1)
                ccs = data[0] & 0xE0
                what = _SDO_COMMANDS.get(ccs, f"cmd 0x{data[0]:02X}")
                if ccs == 0x80:
                    code = struct.unpack_from("<L", data.ljust(8, b"\0"), 4)[0]
                    return DecodedFrame("SDO", j, f"node {node} abort 0x{index:04X}:{sub:02X} code 0x{code:08X}", True)
                tail = data[4:].hex(" ")
                arrow = "->" if service == "sdo_rx" else "<-"
                return DecodedFrame("SDO", j, f"node {node} {arrow} {what} 0x{index:04X}:{sub:02X} [{tail}]")
        except (IndexError, struct.error):
            pass
        return DecodedFrame("RAW", j, f"0x{msg.arbitration_id:03X} [{data.hex(' ')}]")

    # ------------------------------------------------------------------ PiPER
    def _piper(self, msg: can.Message) -> DecodedFrame:
        cid, data = msg.arbitration_id, bytes(msg.data)
        try:
            if cid in pp.JOINT_FEEDBACK_IDS:
                k = pp.JOINT_FEEDBACK_IDS.index(cid)
                a, b = pp.decode_joint_pair(data)
                self.joints[2 * k].position, self.joints[2 * k + 1].position = a, b
                return DecodedFrame("JOINTS", 2 * k, f"J{2 * k + 1} {a:+.5f} rad  J{2 * k + 2} {b:+.5f} rad")
            if cid in pp.JOINT_CTRL_IDS:
                k = pp.JOINT_CTRL_IDS.index(cid)
                a, b = pp.decode_joint_pair(data)
                self.joints[2 * k].command, self.joints[2 * k + 1].command = a, b
                return DecodedFrame("TARGETS", 2 * k, f"J{2 * k + 1} -> {a:+.5f} rad  J{2 * k + 2} -> {b:+.5f} rad")
            if cid == pp.STATUS_FEEDBACK_ID:
                st = pp.decode_status(data)
                for view in self.joints[:6]:
                    view.state = pp.ARM_STATUS_NAMES.get(st.arm_status, hex(st.arm_status))
                return DecodedFrame("STATUS", None, st.describe(), st.is_fault)
            if pp.HIGH_SPEED_FEEDBACK_BASE < cid <= pp.HIGH_SPEED_FEEDBACK_BASE + 6:
                j = cid - pp.HIGH_SPEED_FEEDBACK_BASE - 1
                speed, current, _ = pp.decode_high_speed(data)
                self.joints[j].velocity = speed
                self.joints[j].frames += 1
                return DecodedFrame("DRIVE", j, f"J{j + 1} speed {speed:+.3f} rad/s current {current:.3f} A")
            if pp.LOW_SPEED_FEEDBACK_BASE < cid <= pp.LOW_SPEED_FEEDBACK_BASE + 6:
                j = cid - pp.LOW_SPEED_FEEDBACK_BASE - 1
                volts, t_drv, t_mot, status = pp.decode_low_speed(data)
                enabled = "enabled" if status & pp.FOC_STATUS_ENABLED else "disabled"
                errors = status & 0x3F
                return DecodedFrame(
                    "DRIVE", j, f"J{j + 1} {enabled} {volts:.1f} V {t_drv} C / {t_mot} C status 0x{status:02X}", bool(errors)
                )
            if cid == pp.MOTION_CTRL_2_ID:
                return DecodedFrame("MODE", None, f"ctrl mode 0x{data[0]:02X} move mode 0x{data[1]:02X} speed {data[2]} %")
            if cid == pp.MOTION_CTRL_1_ID:
                what = {pp.EMERGENCY_STOP: "EMERGENCY STOP", pp.EMERGENCY_RESUME: "resume"}.get(data[0], f"0x{data[0]:02X}")
                return DecodedFrame("MOTION", None, what, data[0] == pp.EMERGENCY_STOP)
            if cid == pp.MOTOR_ENABLE_ID:
                who = "all" if data[0] == pp.MOTOR_ALL else f"motor {data[0]}"
                return DecodedFrame("ENABLE", None, f"{who} {'enable' if data[1] == pp.MOTOR_ENABLE else 'disable'}")
            if cid == pp.MOTOR_LIMIT_SET_ID:
                joint, lo, hi, vmax = pp.decode_motor_limit(data)
                return DecodedFrame("LIMITS", joint - 1, f"J{joint} [{lo:+.3f}, {hi:+.3f}] rad, {vmax:.2f} rad/s")
        except (IndexError, struct.error):
            pass
        return DecodedFrame("RAW", None, f"0x{cid:03X} [{data.hex(' ')}]")

    def summary(self) -> str:
        lines = ["joint  state                    position [rad]  velocity [rad/s]  command  frames"]
        for j, v in enumerate(self.joints[: len(self.node_ids) if self.protocol != "piper" else 6]):
            lines.append(
                f"{j:>5}  {v.state:<24} {v.position:>+14.5f}  {v.velocity:>+16.4f}  {v.command:>+7.4f}  {v.frames:>6}"
            )
        return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime import cli_args

    cli_args.add_can_bus_arguments(
        parser,
        interface=(None, "python-can interface (socketcan, pcan, remote, ...; default: python-can config)"),
        channel=(None, "channel (can0, vcan0, ws://127.0.0.1:54701/ ...; default: python-can config)"),
    )
    cli_args.add_can_protocol_argument(parser, PROTOCOL_CHOICES, default="auto", help="protocol to decode (auto: told by the frames)")
    parser.add_argument("--node-ids", type=cli_args.can_node_ids, default=[1, 2, 3, 4, 5, 6], help="CiA 402 node ids, joint order (default 1,2,3,4,5,6)")
    parser.add_argument("--counts-per-rad", type=cli_args.positive_float, default=co.AxisScaling().counts_per_unit,
                        help="CiA 402 position units per rad (default: 20-bit encoder per turn)")
    parser.add_argument("--faults-only", action="store_true", help="print only fault lines (and the summaries)")
    parser.add_argument("--no-sync", action="store_true", help="do not print SYNC frames")
    parser.add_argument("--summary", type=cli_args.nonnegative_float, default=1.0, help="joint table every this many seconds (0: never)")
    parser.add_argument("--duration", type=cli_args.positive_float, help="stop after this many seconds")
    parser.add_argument("--count", type=cli_args.positive_int, help="stop after this many frames")


def run(args: argparse.Namespace) -> int:
    from hal.arm.errors import ArmCommunicationError
    from hal.can.driver import open_bus

    try:
        decoder = TrafficDecoder(args.can_protocol, tuple(args.node_ids), args.counts_per_rad)
    except ValueError as exc:
        print(f"vservo can-monitor: {exc}", file=sys.stderr)
        return 2
    try:
        bus = open_bus(args.can_interface, args.can_channel, args.can_bitrate)
    except ArmCommunicationError as exc:
        print(f"vservo can-monitor: {exc}", file=sys.stderr)
        return 1
    sigterm_as_interrupt()
    t0 = time.monotonic()
    next_summary = t0 + args.summary if args.summary > 0 else math.inf
    frames = faults = 0
    print(f"# can-monitor on {bus.channel_info} ({args.can_protocol}); Ctrl-C to stop", flush=True)
    try:
        while True:
            now = time.monotonic()
            if args.duration is not None and now - t0 >= args.duration:
                break
            if args.count is not None and frames >= args.count:
                break
            msg = bus.recv(timeout=0.1)
            if msg is not None:
                frames += 1
                d = decoder.decode(msg)
                faults += d.fault
                if (d.fault or not args.faults_only) and not (args.no_sync and d.service == "SYNC"):
                    mark = "!!" if d.fault else "  "
                    print(f"{mark} {now - t0:9.4f} 0x{msg.arbitration_id:03X} {d.service:<9} {d.text}", flush=True)
            if now >= next_summary:
                print(decoder.summary(), flush=True)
                next_summary += args.summary
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    print(f"# {frames} frames, {faults} fault indications in {time.monotonic() - t0:.1f} s")
    return 0
