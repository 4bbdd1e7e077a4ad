"""Emulated CiA 402 drives: six CANopen nodes on a python-can bus whose joints are a
:class:`~sim.can_emulator.joints.JointModel` (the MuJoCo arm for real physics).

Each drive is a ``canopen`` :class:`~canopen.LocalNode` (SDO server, NMT slave, EMCY
producer) over an object dictionary built here (:func:`drive_object_dictionary`), plus
what LocalNode does not do, written here:

- PDOs: at SYNC, latch the RPDOs received since the previous SYNC (unpacked with the
  RPDO mapping the master configured by SDO), then answer with the synchronous TPDOs
  (packed with the configured TPDO mapping); event-driven TPDOs on change + event timer;
- the CiA 402 state machine (:func:`hal.can.cia402.next_drive_state`), CSV mode 9:
  target velocity 0x60FF applied at SYNC, clamped to 0x6080, stopped at 0x607D limits;
- quick stop (ramp at 0x6085, then switch on disabled, 0x605A = 2) and fault reaction
  (same ramp, then FAULT, EMCY sent);
- supervision: RPDO deadline 0x1400:05 and consumer heartbeat 0x1016 (both armed at the
  first reception, CiA 301), reaction 0x6007;
- heartbeat producer 0x1017 driven by the emulator's own clock (LocalNode's producer is a
  wall-clock thread, which would not follow a stepped emulation).

Clocks (``clock=``): "stepped": the physics advances by one ``period`` per SYNC before
the TPDOs answer it (so a driver that cycles at its own pace sees exactly the arm it
commands, deterministically) and by :meth:`EmulatedCia402Arm.advance` (time passing
without a master, e.g. after the driver died); "realtime": a thread advances the physics
with the wall clock and SYNC only latches RPDOs and samples feedback.

Fault injection for tests: :meth:`inject_emcy`, :meth:`silence_heartbeat`,
``drop_filter`` (drop outgoing frames), :meth:`send_error_frame`.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence

import can
import numpy as np

from hal.can import cia402 as co
from sim.can_emulator.base import EmulatedCanArm

log = logging.getLogger(__name__)

#: (index, subindex) -> (name, data type, access, default)
_OBJECTS: dict[tuple[int, int], tuple[str, str, str, int]] = {
    (0x1000, 0): ("device type", "U32", "ro", 0x00020192),  # profile 402, servo drive
    (0x1001, 0): ("error register", "U8", "ro", 0),
    (0x1016, 1): ("consumer heartbeat time 1", "U32", "rw", 0),
    (0x1017, 0): ("producer heartbeat time", "U16", "rw", 0),
    (0x1400, 1): ("RPDO1 COB-ID", "U32", "rw", 0x80000000),
    (0x1400, 2): ("RPDO1 transmission type", "U8", "rw", 1),
    (0x1400, 5): ("RPDO1 event timer (deadline)", "U16", "rw", 0),
    (0x1800, 1): ("TPDO1 COB-ID", "U32", "rw", 0x80000000),
    (0x1800, 2): ("TPDO1 transmission type", "U8", "rw", 1),
    (0x1800, 3): ("TPDO1 inhibit time", "U16", "rw", 0),
    (0x1800, 5): ("TPDO1 event timer", "U16", "rw", 0),
    (0x1801, 1): ("TPDO2 COB-ID", "U32", "rw", 0x80000000),
    (0x1801, 2): ("TPDO2 transmission type", "U8", "rw", 255),
    (0x1801, 3): ("TPDO2 inhibit time", "U16", "rw", 0),
    (0x1801, 5): ("TPDO2 event timer", "U16", "rw", 0),
    (0x6007, 0): ("abort connection option code", "I16", "rw", co.ABORT_FAULT),
    (0x6040, 0): ("controlword", "U16", "rw", 0),
    (0x6041, 0): ("statusword", "U16", "ro", 0),
    (0x605A, 0): ("quick stop option code", "I16", "rw", 2),
    (0x6060, 0): ("modes of operation", "I8", "rw", 0),
    (0x6061, 0): ("modes of operation display", "I8", "ro", 0),
    (0x6064, 0): ("position actual value", "I32", "ro", 0),
    (0x606C, 0): ("velocity actual value", "I32", "ro", 0),
    (0x607D, 1): ("min position limit", "I32", "rw", -(2**31)),
    (0x607D, 2): ("max position limit", "I32", "rw", 2**31 - 1),
    (0x6080, 0): ("max motor speed", "U32", "rw", 2**31 - 1),
    (0x6085, 0): ("quick stop deceleration", "U32", "rw", 2**31 - 1),
    (0x60FF, 0): ("target velocity", "I32", "rw", 0),
}
for _k in range(1, 9):
    for _idx, _name in ((0x1600, "RPDO1"), (0x1A00, "TPDO1"), (0x1A01, "TPDO2")):
        _OBJECTS[(_idx, _k)] = (f"{_name} mapping {_k}", "U32", "rw", 0)
for _idx, _name in ((0x1600, "RPDO1"), (0x1A00, "TPDO1"), (0x1A01, "TPDO2")):
    _OBJECTS[(_idx, 0)] = (f"{_name} number of mapped objects", "U8", "rw", 0)
_OBJECTS[(0x1016, 0)] = ("consumer heartbeat entries", "U8", "ro", 1)

_TYPES = {"U8": ("B", 0x5), "U16": ("<H", 0x6), "U32": ("<L", 0x7), "I8": ("b", 0x2), "I16": ("<h", 0x3), "I32": ("<l", 0x4)}
#: objects a PDO may map, with their size [bits]
MAPPABLE = {
    (0x6040, 0): 16,
    (0x6041, 0): 16,
    (0x6060, 0): 8,
    (0x6061, 0): 8,
    (0x6064, 0): 32,
    (0x606C, 0): 32,
    (0x60FF, 0): 32,
}
_RECORDS = {0x1016, 0x1400, 0x1600, 0x1800, 0x1801, 0x1A00, 0x1A01, 0x607D}


def drive_object_dictionary():
    """The object dictionary of an emulated CiA 402 CSV drive (built in code)."""
    import canopen
    from canopen import objectdictionary as od

    d = canopen.ObjectDictionary()
    records: dict[int, od.ODRecord] = {}
    for (index, sub), (name, typ, access, default) in sorted(_OBJECTS.items()):
        var = od.ODVariable(name, index, sub)
        var.data_type = _TYPES[typ][1]
        var.access_type = access
        var.default = default
        var.pdo_mappable = (index, sub) in MAPPABLE
        if index in _RECORDS:
            if index not in records:
                records[index] = od.ODRecord(f"0x{index:04X}", index)
                d.add_object(records[index])
            records[index].add_member(var)
        else:
            d.add_object(var)
    return d


class EmulatedDrive:
    """One CiA 402 drive (node ``node_id``) driving joint ``axis`` of the joint model."""

    def __init__(self, emulator: EmulatedCia402Arm, node_id: int, axis: int, scaling: co.AxisScaling) -> None:
        import canopen

        self.emulator = emulator
        self.node_id = node_id
        self.axis = axis
        self.scaling = scaling
        self.node = canopen.LocalNode(node_id, drive_object_dictionary())
        # heartbeats come from the emulator clock, not LocalNode's wall-clock thread
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_sdo_write)
        self.state = co.DriveState.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self._pending: tuple[int, int] | None = None  # (controlword, target velocity) from the last RPDO
        self.target_velocity = 0  # [counts/s]
        self.setpoint = 0.0  # velocity set-point sent to the joint [rad/s]
        self.fault_code = 0
        self.heartbeat_silenced = False
        self._last_heartbeat_sent = -np.inf
        self._last_rpdo: float | None = None
        self._last_master_heartbeat: float | None = None
        self._loss_reported = False
        self._last_statusword: int | None = None
        self._last_tpdo2_time = -np.inf
        self.internal_limit = False
        self.node.nmt._state = 0  # INITIALISING until the emulator starts

    # ------------------------------------------------------------------ OD access
    def get(self, index: int, sub: int = 0) -> int:
        typ = _TYPES[_OBJECTS[(index, sub)][1]][0]
        return struct.unpack(typ, self.node.get_data(index, sub))[0]

    def put(self, index: int, sub: int, value: int) -> None:
        typ = _TYPES[_OBJECTS[(index, sub)][1]][0]
        self.node.data_store.setdefault(index, {})[sub] = struct.pack(typ, int(value))

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes) -> None:
        from canopen.sdo import SdoAbortedError

        if index in (0x1600, 0x1A00, 0x1A01) and subindex >= 1:
            entry = struct.unpack("<L", data)[0]
            obj, bits = ((entry >> 16) & 0xFFFF, (entry >> 8) & 0xFF), entry & 0xFF
            if entry and MAPPABLE.get(obj) != bits:
                raise SdoAbortedError(0x06040041)  # object cannot be mapped to the PDO
        if index == 0x6060 and struct.unpack("b", data)[0] not in (0, co.MODE_CSV):
            raise SdoAbortedError(0x06090030)  # value range exceeded: only CSV is emulated

    def mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        count = self.get(map_index, 0)
        out = []
        for k in range(1, count + 1):
            entry = self.get(map_index, k)
            out.append(((entry >> 16) & 0xFFFF, (entry >> 8) & 0xFF, entry & 0xFF))
        return out

    def pdo_enabled(self, comm_index: int) -> tuple[bool, int]:
        cob = self.get(comm_index, 1)
        return not cob & 0x80000000, cob & 0x7FF

    # ------------------------------------------------------------------ objects
    def statusword(self) -> int:
        sw = co.STATUSWORD_OF_STATE[self.state] | co.SW_REMOTE
        if self.internal_limit:
            sw |= co.SW_INTERNAL_LIMIT
        return sw

    def value_of(self, index: int, sub: int) -> int:
        joints = self.emulator.joints
        if index == 0x6041:
            return self.statusword()
        if index == 0x6061:
            return self.get(0x6060)
        if index == 0x6064:
            return self.scaling.to_counts(joints.positions()[self.axis])
        if index == 0x606C:
            return self.scaling.to_counts(joints.velocities()[self.axis])
        return self.get(index, sub)

    def pack_pdo(self, map_index: int) -> bytes:
        out = bytearray()
        for index, sub, bits in self.mapping(map_index):
            value = self.value_of(index, sub)
            out += int(value).to_bytes(bits // 8, "little", signed=value < 0)
        return bytes(out)

    # ------------------------------------------------------------------ reception
    def on_rpdo(self, data: bytes, now: float) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        values = {}
        offset = 0
        for index, sub, bits in self.mapping(0x1600):
            raw = bytes(data[offset : offset + bits // 8])
            offset += bits // 8
            if len(raw) < bits // 8:
                return  # short frame: ignored (a drive would signal a PDO length error)
            signed = _TYPES[_OBJECTS[(index, sub)][1]][0].strip("<").islower()
            values[(index, sub)] = int.from_bytes(raw, "little", signed=signed)
        self._pending = (values.get((0x6040, 0), self.controlword), values.get((0x60FF, 0), self.target_velocity))
        self._last_rpdo = now
        self._loss_reported = False

    def on_master_heartbeat(self, now: float) -> None:
        self._last_master_heartbeat = now
        self._loss_reported = False

    # ------------------------------------------------------------------ SYNC
    def latch(self) -> None:
        """At SYNC: apply the last RPDO (controlword through the state machine)."""
        if self._pending is None:
            return
        cw, velocity = self._pending
        self._pending = None
        command = co.control_command(cw, self.controlword)
        self.controlword = cw
        self.put(0x6040, 0, cw)
        self.target_velocity = int(velocity)
        self.put(0x60FF, 0, velocity)
        new = co.next_drive_state(self.state, command, self.get(0x605A))
        if new is co.DriveState.OPERATION_ENABLED and self.get(0x6060) != co.MODE_CSV:
            new = self.state  # no mode selected: refuse to enable (a real drive would too)
        if new is co.DriveState.SWITCH_ON_DISABLED and self.state is co.DriveState.FAULT:
            self.fault_code = 0
            self.put(0x1001, 0, 0)
            self.emulator.send(*co.emcy_frame(self.node_id, co.EMCY_NO_ERROR))
        self.state = new

    # ------------------------------------------------------------------ time
    def supervise(self, now: float) -> None:
        deadline_ms = self.get(0x1400, 5)
        if self._last_rpdo is not None and deadline_ms and now - self._last_rpdo > deadline_ms / 1000.0:
            self._communication_lost(co.EMCY_RPDO_TIMEOUT, "RPDO deadline")
        entry = self.get(0x1016, 1)
        _producer, timeout_ms = co.split_consumer_heartbeat_entry(entry)
        if self._last_master_heartbeat is not None and timeout_ms and now - self._last_master_heartbeat > timeout_ms / 1000.0:
            self._communication_lost(co.EMCY_HEARTBEAT_ERROR, "consumer heartbeat")

    def _communication_lost(self, code: int, what: str) -> None:
        if self._loss_reported:
            return
        self._loss_reported = True
        log.info("drive %d: %s lost", self.node_id, what)
        self.emulator.send(*co.emcy_frame(self.node_id, code, 0x11))
        if self.state not in (co.DriveState.OPERATION_ENABLED, co.DriveState.QUICK_STOP_ACTIVE):
            return
        option = self.get(0x6007)
        if option == co.ABORT_FAULT:
            self.enter_fault(code, send_emcy=False)
        elif option == co.ABORT_QUICK_STOP:
            self.state = co.DriveState.QUICK_STOP_ACTIVE
        elif option == co.ABORT_DISABLE_VOLTAGE:
            self.state = co.DriveState.SWITCH_ON_DISABLED

    def enter_fault(self, code: int, send_emcy: bool = True) -> None:
        if self.state in (co.DriveState.FAULT, co.DriveState.FAULT_REACTION_ACTIVE):
            return
        self.fault_code = code
        self.put(0x1001, 0, 0x01)
        self.state = co.DriveState.FAULT_REACTION_ACTIVE
        if send_emcy:
            self.emulator.send(*co.emcy_frame(self.node_id, code, 0x01))

    def velocity_setpoint(self, dt: float) -> float:
        """The velocity [rad/s] the drive applies for the next ``dt`` [s]."""
        S = co.DriveState
        qs_decel = self.scaling.from_counts(self.get(0x6085))
        if self.state is S.OPERATION_ENABLED:
            vmax = self.scaling.from_counts(self.get(0x6080))
            target = float(np.clip(self.scaling.from_counts(self.target_velocity), -vmax, vmax))
            q = self.emulator.joints.positions()[self.axis]
            lo = self.scaling.from_counts(self.get(0x607D, 1))
            hi = self.scaling.from_counts(self.get(0x607D, 2))
            self.internal_limit = (q >= hi and target > 0) or (q <= lo and target < 0)
            if self.internal_limit:
                target = 0.0
            self.setpoint = target  # CSV: the drive follows the target velocity
        elif self.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            step = qs_decel * dt
            self.setpoint = float(np.sign(self.setpoint) * max(abs(self.setpoint) - step, 0.0))
            if self.setpoint == 0.0:
                self.state = S.SWITCH_ON_DISABLED if self.state is S.QUICK_STOP_ACTIVE else S.FAULT
        else:
            self.setpoint = 0.0  # motor off: the brake holds
        return self.setpoint

    def heartbeat_due(self, now: float) -> bool:
        period_ms = self.get(0x1017)
        if not period_ms or self.heartbeat_silenced:
            return False
        if now - self._last_heartbeat_sent >= period_ms / 1000.0 - 1e-9:
            self._last_heartbeat_sent = now
            return True
        return False

    def tpdo2_due(self, now: float) -> bool:
        enabled, _ = self.pdo_enabled(0x1801)
        if not enabled or self.node.nmt.state != "OPERATIONAL":
            return False
        sw = self.statusword()
        timer_ms = self.get(0x1801, 5)
        if sw != self._last_statusword or (timer_ms and now - self._last_tpdo2_time >= timer_ms / 1000.0 - 1e-9):
            self._last_statusword = sw
            self._last_tpdo2_time = now
            return True
        return False


class EmulatedCia402Arm(EmulatedCanArm):
    """Six (n) emulated CiA 402 drives on one bus, joints = ``joints``.

    ``bus``: the emulator's own python-can bus (shut down by :meth:`close`);
    ``node_ids`` per joint (default 1..n); ``scaling`` per joint (as the driver's);
    ``clock``: "stepped" or "realtime"; ``period`` [s]: physics advanced per SYNC
    (stepped); ``physics_dt`` [s]: physics sub-step.  See :class:`EmulatedCanArm`.
    """

    def __init__(
        self,
        bus: can.BusABC,
        joints,
        node_ids: Sequence[int] | None = None,
        scaling: co.AxisScaling | Sequence[co.AxisScaling] | None = None,
        clock: str = "stepped",
        period: float = 0.004,
        physics_dt: float = 0.002,
    ) -> None:
        super().__init__(bus, joints, clock, period, physics_dt)
        node_ids = tuple(node_ids if node_ids is not None else range(1, self.n + 1))
        if len(node_ids) != self.n:
            raise ValueError(f"{len(node_ids)} node ids for {self.n} joints")
        scaling = scaling if scaling is not None else co.AxisScaling()
        scalings = tuple(scaling) if isinstance(scaling, Sequence) else (scaling,) * self.n
        self.syncs = 0
        self.drives = [EmulatedDrive(self, node, i, scalings[i]) for i, node in enumerate(node_ids)]
        self._drive_of_node = {d.node_id: d for d in self.drives}
        for d in self.drives:
            self.network.add_node(d.node)

    def boot(self) -> None:
        """Boot-up message, NMT pre-operational, 402 state switch on disabled."""
        for d in self.drives:
            self.send(*co.heartbeat_frame(d.node_id, 0x00))
            d.node.nmt._state = 127
            d.state = co.DriveState.SWITCH_ON_DISABLED

    def on_frame(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        with self.lock:
            if cob == co.SYNC_ID:
                self._on_sync()
                return
            now = self.time
            base, node_id = cob & 0x780, cob & 0x7F
            if base == co.RPDO1_BASE and node_id in self._drive_of_node:
                drive = self._drive_of_node[node_id]
                enabled, cob_id = drive.pdo_enabled(0x1400)
                if enabled and cob_id == cob:
                    drive.on_rpdo(msg.data, now)
            elif base == co.HEARTBEAT_BASE:
                for d in self.drives:
                    producer, timeout_ms = co.split_consumer_heartbeat_entry(d.get(0x1016, 1))
                    if timeout_ms and producer == node_id:
                        d.on_master_heartbeat(now)
            elif cob == co.NMT_ID:
                self._after_nmt()

    def _after_nmt(self) -> None:
        for d in self.drives:
            if d.node.nmt._state == 0:  # reset node / communication: boot again
                d.node.nmt._state = 127
                d.state = co.DriveState.SWITCH_ON_DISABLED
                d._last_rpdo = d._last_master_heartbeat = None
                self.send(*co.heartbeat_frame(d.node_id, 0x00))

    def _on_sync(self) -> None:
        self.syncs += 1
        for d in self.drives:
            if d.node.nmt.state == "OPERATIONAL":
                d.latch()
        if self.clock == "stepped":
            self.advance_locked(self.period)
        elif self._started:
            self.catch_up_locked()
        self._send_tpdos(sync=True)

    def _send_tpdos(self, sync: bool) -> None:
        """Event TPDO2s (statusword changed / event timer) first, then at SYNC the
        synchronous TPDO1s: a master that has every TPDO1 also has the fresh statuswords."""
        now = self.time
        operational = [d for d in self.drives if d.node.nmt.state == "OPERATIONAL"]
        for d in operational:
            if d.tpdo2_due(now):
                self.send(d.pdo_enabled(0x1801)[1], d.pack_pdo(0x1A01))
        if sync:
            for d in operational:
                enabled, cob = d.pdo_enabled(0x1800)
                if enabled and d.get(0x1800, 2) in range(1, 241):
                    self.send_feedback_frame(cob, d.pack_pdo(0x1A00))

    def physics_step(self, h: float) -> None:
        now = self.time
        fault = self.joints.fault()
        for d in self.drives:
            if fault is not None:
                d.enter_fault(co.EMCY_FOLLOWING_ERROR)
            d.supervise(now)
        setpoints = np.array([d.velocity_setpoint(h) for d in self.drives])
        self.joints.command(setpoints)
        self.joints.advance(h)
        self.time = now + h
        for d in self.drives:
            if d.heartbeat_due(self.time):
                self.send(*co.heartbeat_frame(d.node_id, d.node.nmt._state & 0x7F))
        self._send_tpdos(sync=False)

    # ------------------------------------------------------------------ fault injection
    def feedback_axes(self, arbitration_id: int) -> tuple[int, ...]:
        drive = self._drive_of_node.get(arbitration_id - co.TPDO1_BASE)
        return (drive.axis,) if drive is not None and arbitration_id & 0x780 == co.TPDO1_BASE else ()

    def send_empty_emcy(self, axis: int) -> None:
        """Drive ``axis`` sends an EMCY frame without data (a drive that signals an error it
        cannot describe; CiA 301 EMCY frames are 8 bytes)."""
        self.send_frame(can.Message(arbitration_id=co.EMCY_BASE + self.drives[axis].node_id, is_extended_id=False, data=b""))

    def inject_emcy(self, axis: int, code: int = co.EMCY_CONTINUOUS_OVERCURRENT) -> None:
        """Drive ``axis`` faults with EMCY ``code`` (fault reaction: quick-stop ramp, FAULT)."""
        with self.lock:
            self.drives[axis].enter_fault(code)

    def silence_heartbeat(self, axis: int, silent: bool = True) -> None:
        """Drive ``axis`` stops (or resumes) producing its heartbeat."""
        with self.lock:
            self.drives[axis].heartbeat_silenced = silent

    # ------------------------------------------------------------------ inspection
    def states(self) -> list[str]:
        with self.lock:
            return [d.state.value for d in self.drives]
