"""Emulated CiA 402 drives: six CANopen nodes on a python-can bus whose joints are a
:class:`~sim.can_emulator.joints.JointModel` (the MuJoCo arm for real physics).

Each drive answers a generic CANopen master as a CiA 402 servo drive in cyclic synchronous
velocity (mode 9) would.  Its object dictionary is the shipped EDS
(:data:`EDS_PATH`, ``cia402_drive.eds``; units: counts, counts/s, ms), so what a master
reads there is what the drive does:

- SDO server (``canopen`` :class:`~canopen.LocalNode`): reads of 0x6041 (statusword),
  0x6061 (mode display), 0x6064 / 0x606C (position / velocity actual), 0x6040, 0x1001,
  0x603F give the live values; a controlword written by SDO walks the state machine at
  once; 0x6060 only accepts 0 or 9 (0x6502 = 0x100: CSV only); PDO mappings are checked
  (mappable object, at most 64 bits, entries written while sub-index 0 is 0, COB-ID changed
  only while the PDO is invalid); no SDO in NMT STOPPED;
- NMT slave (start, stop, pre-operational, reset node, reset communication): the resets
  restore the EDS defaults (reset node: every object; reset communication: 0x1000-0x1FFF)
  and send the boot-up message; leaving OPERATIONAL while the drive is enabled (NMT stop,
  pre-operational, reset communication) is a loss of communication: the reaction of 0x6007;
- PDOs, four of each, with every transmission type of CiA 301: RPDOs 0-240 latched at the
  next SYNC, 254/255 applied at reception; TPDOs 0 (at SYNC when changed), 1-240 (every
  n-th SYNC), 254/255 (on change, after the inhibit time 0x180n:03 [100 µs], and at the
  event timer 0x180n:05 [ms]);
- the CiA 402 state machine (:func:`hal.can.cia402.next_drive_state`), CSV: target
  velocity 0x60FF applied at each step, clamped to 0x6080, stopped at the 0x607D limits;
  quick stop (ramp at 0x6085, then 0x605A) and fault reaction (same ramp, then FAULT, EMCY);
- supervision, each loss reported by ONE EMCY until the source comes back, then the
  reaction of 0x6007 (0: none, 1: fault, 2: disable voltage, 3: quick stop): RPDO deadline
  (RPDO event timer 0x140n:05, armed at the first reception; EMCY 0x8250), consumer
  heartbeat 0x1016 (armed at the first heartbeat; EMCY 0x8130), SYNC loss (0x1006 ≠ 0, no
  SYNC for ``sync_loss_periods`` cycle periods, armed at the first SYNC; EMCY 0x8100);
- heartbeat producer 0x1017 driven by the emulator's own clock (canopen's producer is a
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
import time
from collections.abc import Sequence
from pathlib import Path

import can
import numpy as np

from hal.can import cia402 as co
from sim.can_emulator.base import EmulatedCanArm

log = logging.getLogger(__name__)

#: the EDS of the emulated drive (CiA 306), the source of its object dictionary
EDS_PATH = Path(__file__).with_name("cia402_drive.eds")
#: CiA 301 EMCY "communication, generic": here the SYNC was lost (0x1006 supervision)
EMCY_SYNC_LOSS = 0x8100
#: CiA 301 SDO abort codes used by the drive
ABORT_UNSUPPORTED_ACCESS = 0x06010000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_VALUE_RANGE = 0x06090030
ABORT_WRONG_STATE = 0x08000022  # data cannot be stored because of the present device state
#: objects a PDO may map (the EDS's PDOMapping=1), with their size [bits]
MAPPABLE = {
    (0x1001, 0): 8,
    (0x603F, 0): 16,
    (0x6040, 0): 16,
    (0x6041, 0): 16,
    (0x6060, 0): 8,
    (0x6061, 0): 8,
    (0x6064, 0): 32,
    (0x606C, 0): 32,
    (0x60FF, 0): 32,
}
#: the modes of operation this drive accepts in 0x6060 (0: no mode)
MODES = (0, co.MODE_CSV)
#: PDO parameter indices: (communication, mapping) of RPDO1..4 and TPDO1..4
RPDOS = tuple((0x1400 + k, 0x1600 + k) for k in range(4))
TPDOS = tuple((0x1800 + k, 0x1A00 + k) for k in range(4))
_STRUCT_OF_TYPE = {0x1: "?", 0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I"}
#: NMT states (heartbeat byte)
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
_NMT_NAME = {NMT_BOOT: "INITIALISING", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL", NMT_PRE_OPERATIONAL: "PRE-OPERATIONAL"}
_CANOPEN_NMT = {NMT_BOOT: 0, NMT_STOPPED: 4, NMT_OPERATIONAL: 5, NMT_PRE_OPERATIONAL: 127}


def drive_object_dictionary(node_id: int | None = None):
    """The object dictionary of an emulated CiA 402 CSV drive, from :data:`EDS_PATH`
    (``$NODEID`` in the defaults resolved with ``node_id``)."""
    import canopen

    return canopen.import_od(str(EDS_PATH), node_id)


def _variables(od):
    """Every (index, subindex) -> ODVariable of ``od``."""
    from canopen import objectdictionary as odm

    out = {}
    for index in od:
        obj = od[index]
        if isinstance(obj, odm.ODVariable):
            out[(index, 0)] = obj
        else:
            for sub in obj:
                out[(index, sub)] = obj[sub]
    return out


class _Pdo:
    """One PDO's compiled mapping: ``objects`` ((index, sub) each), ``codec`` (a Struct)."""

    __slots__ = ("objects", "codec")

    def __init__(self, objects: list[tuple[int, int]], codec: struct.Struct) -> None:
        self.objects = objects
        self.codec = codec


class EmulatedDrive:
    """One CiA 402 drive (node ``node_id``) driving joint ``axis`` of the joint model.

    ``values`` holds every object of the EDS as a Python value (ints, strings), the drive's
    state; :meth:`get` / :meth:`put` read and write it (no checks: the test's hand).
    """

    def __init__(self, emulator: EmulatedCia402Arm, node_id: int, axis: int, scaling: co.AxisScaling) -> None:
        import canopen

        self.emulator = emulator
        self.node_id = node_id
        self.axis = axis
        self.scaling = scaling
        od = drive_object_dictionary(node_id)
        self.objects = _variables(od)
        self.defaults = {key: var.default for key, var in self.objects.items()}
        self.defaults[(0x1018, 4)] = node_id  # serial number: one per device
        self.values: dict = dict(self.defaults)
        self.node = canopen.LocalNode(node_id, od)
        # canopen's NMT slave and its wall-clock heartbeat are replaced by the drive's own
        self.node._write_callbacks.clear()
        self.node.add_write_callback(self._on_sdo_write)
        self.node.add_read_callback(self._on_sdo_read)
        self.nmt = NMT_BOOT
        self.node.nmt._state = 0  # INITIALISING until the emulator starts
        self.state = co.DriveState.NOT_READY_TO_SWITCH_ON
        self.setpoint = 0.0  # velocity set-point sent to the joint [rad/s]
        self.fault_code = 0
        self.heartbeat_silenced = False
        self.internal_limit = False
        self.emcy_sent: list[int] = []  # codes of the EMCYs this drive sent, in order (inspection)
        self._reset_communication_state()

    def _reset_communication_state(self) -> None:
        self._pending: dict[tuple[int, int], int] = {}  # from synchronous RPDOs, for the next SYNC
        self._last_heartbeat_sent = -np.inf
        self._last_rpdo: float | None = None
        self._last_master_heartbeat: float | None = None
        self._last_sync: float | None = None
        self._lost: set[str] = set()  # supervisions whose loss was reported ("rpdo", "heartbeat", "sync")
        self._tpdo_last: dict[int, bytes | None] = {}
        self._tpdo_time: dict[int, float] = {}
        self._tpdo_syncs: dict[int, int] = {}
        self._pdos: dict[int, _Pdo] = {}

    # ------------------------------------------------------------------ OD access
    def get(self, index: int, sub: int = 0):
        return self.values[(index, sub)]

    def put(self, index: int, sub: int, value) -> None:
        self.values[(index, sub)] = value
        if index in (0x1600, 0x1601, 0x1602, 0x1603, 0x1A00, 0x1A01, 0x1A02, 0x1A03):
            self._pdos.pop(index, None)

    @property
    def controlword(self) -> int:
        return self.values[(0x6040, 0)]

    @property
    def target_velocity(self) -> int:
        """[counts/s]"""
        return self.values[(0x60FF, 0)]

    def _on_sdo_read(self, index: int, subindex: int, od):
        return self.value_of(index, subindex)

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """An SDO download (lock held: see :meth:`EmulatedCia402Arm._on_sdo_request`):
        checked, then stored in ``values`` with its effect; a refusal raises
        ``SdoAbortedError`` (the master gets the abort code)."""
        from canopen.sdo import SdoAbortedError

        value = od.decode_raw(data)
        key = (index, subindex)
        if index in (0x1400, 0x1401, 0x1402, 0x1403, 0x1800, 0x1801, 0x1802, 0x1803):
            if subindex == 1:
                old = self.values[key]
                if not old & 0x80000000 and not value & 0x80000000 and (old & 0x7FF) != (value & 0x7FF):
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: the COB-ID changes only while invalid
                if value & 0x20000000:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)  # no 29-bit PDOs
            elif subindex == 2 and not (value <= 240 or value in (254, 255)):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # 241-251 reserved; 252/253 (RTR) not supported
        elif index in (0x1600, 0x1601, 0x1602, 0x1603, 0x1A00, 0x1A01, 0x1A02, 0x1A03):
            self._check_mapping_write(index, subindex, value)
        elif index == 0x6060 and value not in MODES:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # only CSV is emulated (0x6502)
        elif index == 0x6007 and value not in (co.ABORT_NO_ACTION, co.ABORT_FAULT, co.ABORT_DISABLE_VOLTAGE, co.ABORT_QUICK_STOP):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == 0x6040:
            self.apply_controlword(value)
            return
        self.put(index, subindex, value)
        if index in (0x1800, 0x1801, 0x1802, 0x1803):
            self._tpdo_last.pop(index, None)  # a reconfigured TPDO starts afresh

    def _check_mapping_write(self, index: int, subindex: int, value: int) -> None:
        from canopen.sdo import SdoAbortedError

        comm = index - 0x200
        if not self.values[(comm, 1)] & 0x80000000:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # CiA 301: map only an invalid PDO
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            bits = 0
            for k in range(1, value + 1):
                entry = self.values[(index, k)]
                size = MAPPABLE.get(((entry >> 16) & 0xFFFF, (entry >> 8) & 0xFF))
                if size is None or size != entry & 0xFF:
                    raise SdoAbortedError(ABORT_NOT_MAPPABLE)
                bits += size
            if bits > 64:
                raise SdoAbortedError(ABORT_PDO_LENGTH)
            return
        if self.values[(index, 0)] != 0:
            raise SdoAbortedError(ABORT_UNSUPPORTED_ACCESS)  # CiA 301: sub-index 0 must be 0 first
        obj, bits = ((value >> 16) & 0xFFFF, (value >> 8) & 0xFF), value & 0xFF
        if value and MAPPABLE.get(obj) != bits:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        """(index, sub-index, bits) of each object mapped by ``map_index`` (0x1600..., 0x1A00...)."""
        out = []
        for k in range(1, self.values[(map_index, 0)] + 1):
            entry = self.values[(map_index, k)]
            out.append(((entry >> 16) & 0xFFFF, (entry >> 8) & 0xFF, entry & 0xFF))
        return out

    def compiled(self, map_index: int) -> _Pdo:
        pdo = self._pdos.get(map_index)
        if pdo is None:
            objects, fmt = [], "<"
            for index, sub, _bits in self.mapping(map_index):
                objects.append((index, sub))
                fmt += _STRUCT_OF_TYPE[self.objects[(index, sub)].data_type]
            pdo = self._pdos[map_index] = _Pdo(objects, struct.Struct(fmt))
        return pdo

    def pdo_enabled(self, comm_index: int) -> tuple[bool, int]:
        cob = self.values[(comm_index, 1)]
        return not cob & 0x80000000, cob & 0x7FF

    # ------------------------------------------------------------------ objects
    def statusword(self) -> int:
        sw = co.STATUSWORD_OF_STATE[self.state] | co.SW_REMOTE
        if self.internal_limit:
            sw |= co.SW_INTERNAL_LIMIT
        return sw

    def value_of(self, index: int, sub: int):
        """The live value of an object (what an SDO upload or a TPDO carries)."""
        if index == 0x6041:
            return self.statusword()
        if index == 0x6064:
            return self.scaling.to_counts(self.emulator.joints.positions()[self.axis])
        if index == 0x606C:
            return self.scaling.to_counts(self.emulator.joints.velocities()[self.axis])
        if index == 0x6061:
            return self.values[(0x6060, 0)]
        if index == 0x603F:
            return self.fault_code
        return self.values[(index, sub)]

    def pack_pdo(self, map_index: int) -> bytes:
        pdo = self.compiled(map_index)
        value_of = self.value_of
        return pdo.codec.pack(*[value_of(i, s) for i, s in pdo.objects])

    # ------------------------------------------------------------------ state machine
    def apply_controlword(self, cw: int) -> None:
        """A new controlword (by RPDO at SYNC or at reception, or by SDO): the state machine."""
        previous = self.values[(0x6040, 0)]
        command = co.control_command(cw, previous)
        self.values[(0x6040, 0)] = cw
        new = co.next_drive_state(self.state, command, self.values[(0x605A, 0)])
        if new is co.DriveState.OPERATION_ENABLED and self.values[(0x6060, 0)] != co.MODE_CSV:
            new = self.state  # no mode selected: refuse to enable (a real drive would too)
        if new is co.DriveState.SWITCH_ON_DISABLED and self.state is co.DriveState.FAULT:
            self.fault_code = 0
            self.values[(0x1001, 0)] = 0
            self.emcy(co.EMCY_NO_ERROR)
        self.state = new

    def apply_values(self, values: dict[tuple[int, int], int]) -> None:
        """Objects received by RPDO (the mode and the target before the controlword)."""
        for key, value in values.items():
            if key == (0x6040, 0):
                continue
            if key == (0x6060, 0) and value not in MODES:
                continue  # an RPDO cannot be refused: an unsupported mode is not taken
            self.values[key] = value
        if (0x6040, 0) in values:
            self.apply_controlword(values[(0x6040, 0)])

    def emcy(self, code: int, register: int | None = None) -> None:
        """Send an EMCY (not in NMT STOPPED, where only NMT and heartbeats pass)."""
        if self.nmt == NMT_STOPPED or self.nmt == NMT_BOOT:
            return
        self.emcy_sent.append(code)
        self.emulator.send(*co.emcy_frame(self.node_id, code, self.values[(0x1001, 0)] if register is None else register))

    # ------------------------------------------------------------------ reception
    def on_rpdo(self, comm_index: int, map_index: int, data: bytes, now: float) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        pdo = self.compiled(map_index)
        if len(data) < pdo.codec.size:
            return  # short frame: ignored (a drive would signal a PDO length error)
        values = dict(zip(pdo.objects, pdo.codec.unpack_from(data)))
        if self.values[(comm_index, 2)] <= 240:
            self._pending.update(values)  # synchronous: applied at the next SYNC
        else:
            self.apply_values(values)
        if self.values[(comm_index, 5)]:
            self._last_rpdo = now
            self._lost.discard("rpdo")

    def on_master_heartbeat(self, now: float) -> None:
        self._last_master_heartbeat = now
        self._lost.discard("heartbeat")

    def on_sync(self, now: float) -> None:
        self._last_sync = now
        self._lost.discard("sync")

    def latch(self) -> None:
        """At SYNC: apply what the synchronous RPDOs brought since the previous SYNC."""
        if self._pending:
            values, self._pending = self._pending, {}
            self.apply_values(values)

    # ------------------------------------------------------------------ NMT
    def set_nmt(self, state: int) -> None:
        self.nmt = state
        self.node.nmt._state = _CANOPEN_NMT[state]

    def on_nmt(self, command: int) -> None:
        """An NMT command addressed to this node."""
        enabled = self.state in (co.DriveState.OPERATION_ENABLED, co.DriveState.QUICK_STOP_ACTIVE)
        if command == co.NMT_START:
            if self.nmt in (NMT_PRE_OPERATIONAL, NMT_STOPPED):
                self.set_nmt(NMT_OPERATIONAL)
        elif command == co.NMT_STOP:
            self.set_nmt(NMT_STOPPED)
            if enabled:
                self.communication_lost(EMCY_SYNC_LOSS, "NMT stopped")
        elif command == co.NMT_PRE_OPERATIONAL:
            was = self.nmt
            self.set_nmt(NMT_PRE_OPERATIONAL)
            if enabled and was == NMT_OPERATIONAL:
                self.communication_lost(EMCY_SYNC_LOSS, "NMT pre-operational")
        elif command == co.NMT_RESET_NODE:
            self.reset(application=True)
        elif command == co.NMT_RESET_COMMUNICATION:
            if enabled:
                self.communication_lost(EMCY_SYNC_LOSS, "NMT reset communication")
            self.reset(application=False)

    def reset(self, application: bool) -> None:
        """NMT reset node (``application``: every object back to the EDS defaults, the power
        stage off) or reset communication (0x1000-0x1FFF only); then boot-up, PRE-OPERATIONAL."""
        self.set_nmt(NMT_BOOT)
        for key, value in self.defaults.items():
            if application or key[0] < 0x2000:
                self.values[key] = value
        if application:
            self.state = co.DriveState.SWITCH_ON_DISABLED
            self.setpoint = 0.0
            self.fault_code = 0
        self._reset_communication_state()
        self.emulator.send(*co.heartbeat_frame(self.node_id, NMT_BOOT))
        self.set_nmt(NMT_PRE_OPERATIONAL)

    # ------------------------------------------------------------------ time
    def supervise(self, now: float) -> None:
        values = self.values
        if self._last_rpdo is not None and "rpdo" not in self._lost:
            deadline_ms = max((values[(c, 5)] for c, _m in RPDOS if not values[(c, 1)] & 0x80000000), default=0)
            if deadline_ms and now - self._last_rpdo > deadline_ms / 1000.0:
                self._lost.add("rpdo")
                self.communication_lost(co.EMCY_RPDO_TIMEOUT, "RPDO deadline")
        if self._last_master_heartbeat is not None and "heartbeat" not in self._lost:
            _producer, timeout_ms = co.split_consumer_heartbeat_entry(values[(0x1016, 1)])
            if timeout_ms and now - self._last_master_heartbeat > timeout_ms / 1000.0:
                self._lost.add("heartbeat")
                self.communication_lost(co.EMCY_HEARTBEAT_ERROR, "consumer heartbeat")
        if self._last_sync is not None and "sync" not in self._lost and self.nmt == NMT_OPERATIONAL:
            cycle_us = values[(0x1006, 0)]
            if cycle_us and now - self._last_sync > self.emulator.sync_loss_periods * cycle_us / 1e6:
                self._lost.add("sync")
                self.communication_lost(EMCY_SYNC_LOSS, "SYNC")

    def communication_lost(self, code: int, what: str) -> None:
        """One loss of communication: one EMCY, then the reaction of 0x6007 if enabled."""
        log.info("drive %d: %s lost", self.node_id, what)
        self.emcy(code, self.values[(0x1001, 0)] | 0x11)
        if self.state not in (co.DriveState.OPERATION_ENABLED, co.DriveState.QUICK_STOP_ACTIVE):
            return
        option = self.values[(0x6007, 0)]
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
        self.values[(0x1001, 0)] = 0x01 | (0x10 if code & 0xFF00 == 0x8100 or code in (co.EMCY_RPDO_TIMEOUT, co.EMCY_HEARTBEAT_ERROR) else 0)
        self.state = co.DriveState.FAULT_REACTION_ACTIVE
        if send_emcy:
            self.emcy(code)

    def velocity_setpoint(self, dt: float) -> float:
        """The velocity [rad/s] the drive applies for the next ``dt`` [s]."""
        S = co.DriveState
        values = self.values
        from_counts = self.scaling.from_counts
        if self.state is S.OPERATION_ENABLED:
            vmax = from_counts(values[(0x6080, 0)])
            target = min(max(from_counts(values[(0x60FF, 0)]), -vmax), vmax)
            q = self.emulator.joints_q[self.axis]
            lo = from_counts(values[(0x607D, 1)])
            hi = from_counts(values[(0x607D, 2)])
            self.internal_limit = (q >= hi and target > 0) or (q <= lo and target < 0)
            if self.internal_limit:
                target = 0.0
            self.setpoint = target  # CSV: the drive follows the target velocity
        elif self.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            step = from_counts(values[(0x6085, 0)]) * dt
            s = self.setpoint
            self.setpoint = s - step if s > step else (s + step if s < -step else 0.0)
            if self.setpoint == 0.0:
                self.state = S.SWITCH_ON_DISABLED if self.state is S.QUICK_STOP_ACTIVE else S.FAULT
        else:
            self.setpoint = 0.0  # motor off: the brake holds
        return self.setpoint

    def heartbeat_due(self, now: float) -> bool:
        period_ms = self.values[(0x1017, 0)]
        if not period_ms or self.heartbeat_silenced or self.nmt == NMT_BOOT:
            return False
        if now - self._last_heartbeat_sent >= period_ms / 1000.0 - 1e-9:
            self._last_heartbeat_sent = now
            return True
        return False

    def tpdos_due(self, now: float, sync: bool) -> list[tuple[int, bytes]]:
        """(COB-ID, data) of the TPDOs to send now: at a SYNC (``sync``) the synchronous
        ones due, otherwise the event-driven ones due (change / event timer)."""
        out = []
        values = self.values
        for comm, mapping in TPDOS:
            cob = values[(comm, 1)]
            if cob & 0x80000000:
                continue
            ttype = values[(comm, 2)]
            if sync != (ttype <= 240):
                continue
            data = self.pack_pdo(mapping)
            last = self._tpdo_last.get(comm)
            if ttype == 0:
                due = data != last
            elif sync:
                n = self._tpdo_syncs.get(comm, 0) + 1
                self._tpdo_syncs[comm] = n
                due = n % ttype == 0
            else:
                t_last = self._tpdo_time.get(comm, -np.inf)
                inhibit = values[(comm, 3)] * 1e-4
                timer_ms = values[(comm, 5)]
                due = (data != last and now - t_last >= inhibit - 1e-9) or (
                    timer_ms and now - t_last >= timer_ms / 1000.0 - 1e-9)
            if due:
                self._tpdo_last[comm] = data
                self._tpdo_time[comm] = now
                out.append((cob & 0x7FF, data))
        return out


class EmulatedCia402Arm(EmulatedCanArm):
    """Six (n) emulated CiA 402 drives on one bus, joints = ``joints``.

    ``bus``: the emulator's own python-can bus (shut down by :meth:`close`);
    ``node_ids`` per joint (default 1..n); ``scaling`` per joint (as the driver's);
    ``clock``: "stepped" or "realtime"; ``period`` [s]: physics advanced per SYNC
    (stepped); ``physics_dt`` [s]: physics sub-step; ``sync_loss_periods``: SYNC loss
    after this many communication cycle periods (0x1006) without a SYNC.
    See :class:`EmulatedCanArm`.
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
        sync_loss_periods: float = 3.0,
    ) -> None:
        super().__init__(bus, joints, clock, period, physics_dt)
        node_ids = tuple(node_ids if node_ids is not None else range(1, self.n + 1))
        if len(node_ids) != self.n:
            raise ValueError(f"{len(node_ids)} node ids for {self.n} joints")
        if not sync_loss_periods > 0:
            raise ValueError(f"sync_loss_periods must be > 0, got {sync_loss_periods}")
        self.sync_loss_periods = float(sync_loss_periods)
        scaling = scaling if scaling is not None else co.AxisScaling()
        scalings = tuple(scaling) if isinstance(scaling, Sequence) else (scaling,) * self.n
        self.syncs = 0
        #: the most a SYNC waited [s] between its stamp at the bus and its handling here
        #: (buses that stamp on the wall clock, e.g. `vservo can-bus`); reset by the reader
        self.sync_late_max = 0.0
        self.joints_q = self.joints.positions()
        self.drives = [EmulatedDrive(self, node, i, scalings[i]) for i, node in enumerate(node_ids)]
        self._drive_of_node = {d.node_id: d for d in self.drives}
        self._rpdo_of_cob: dict[int, tuple[EmulatedDrive, int, int]] = {}
        for d in self.drives:
            self.network.add_node(d.node)
            # the drive's own NMT slave (the emulator's listener), and no SDO in STOPPED
            self.network.unsubscribe(0, d.node.nmt.on_command)
            self.network.unsubscribe(d.node.sdo.rx_cobid, d.node.sdo.on_request)
            self.network.subscribe(d.node.sdo.rx_cobid, self._sdo_handler(d))

    def _sdo_handler(self, drive: EmulatedDrive):
        def on_request(can_id, data, timestamp) -> None:
            with self.lock:
                if drive.nmt in (NMT_STOPPED, NMT_BOOT):
                    return  # CiA 301: SDO is not available in STOPPED
                drive.node.sdo.on_request(can_id, data, timestamp)

        return on_request

    def boot(self) -> None:
        """Boot-up message, NMT pre-operational, 402 state switch on disabled."""
        for d in self.drives:
            self.send(*co.heartbeat_frame(d.node_id, NMT_BOOT))
            d.set_nmt(NMT_PRE_OPERATIONAL)
            d.state = co.DriveState.SWITCH_ON_DISABLED

    def on_frame(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        if msg.is_extended_id:
            return
        if cob == co.SYNC_ID and msg.timestamp > 1e9:  # stamped by the bus (wall clock): how late is it handled
            late = time.time() - msg.timestamp
            if late > self.sync_late_max:
                self.sync_late_max = late
        with self.lock:
            if cob == co.SYNC_ID:
                self._on_sync()
                return
            now = self.time
            if cob == co.NMT_ID:
                if len(msg.data) >= 2:
                    command, target = msg.data[0], msg.data[1]
                    for d in self.drives:
                        if target in (0, d.node_id):
                            d.on_nmt(command)
                return
            rpdo = self._rpdo_target(cob)
            if rpdo is not None:
                drive, comm, mapping = rpdo
                drive.on_rpdo(comm, mapping, msg.data, now)
            elif cob & 0x780 == co.HEARTBEAT_BASE:
                node_id = cob & 0x7F
                for d in self.drives:
                    producer, timeout_ms = co.split_consumer_heartbeat_entry(d.values[(0x1016, 1)])
                    if timeout_ms and producer == node_id:
                        d.on_master_heartbeat(now)

    def _rpdo_target(self, cob: int):
        """(drive, RPDO communication index, mapping index) of an enabled RPDO on ``cob``."""
        for d in self.drives:
            for comm, mapping in RPDOS:
                value = d.values[(comm, 1)]
                if not value & 0x80000000 and value & 0x7FF == cob:
                    return d, comm, mapping
        return None

    def _on_sync(self) -> None:
        self.syncs += 1
        for d in self.drives:
            if d.nmt == NMT_OPERATIONAL:
                d.on_sync(self.time)
                d.latch()
        if self.clock == "stepped":
            self.advance_locked(self.period)
        elif self._started:
            self.catch_up_locked()
        self._send_tpdos(sync=True)

    def _send_tpdos(self, sync: bool) -> None:
        """Event-driven TPDOs (changed / event timer) first, then at SYNC the synchronous
        ones: a master that has every synchronous TPDO also has the fresh statuswords."""
        now = self.time
        self.joints_q = self.joints.positions()
        operational = [d for d in self.drives if d.nmt == NMT_OPERATIONAL]
        for d in operational:
            for cob, data in d.tpdos_due(now, sync=False):
                self.send(cob, data)
        if sync:
            for d in operational:
                for cob, data in d.tpdos_due(now, sync=True):
                    self.send_feedback_frame(cob, data)

    def physics_step(self, h: float) -> None:
        now = self.time
        fault = self.joints.fault()
        self.joints_q = self.joints.positions()
        for d in self.drives:
            if fault is not None:
                d.enter_fault(co.EMCY_FOLLOWING_ERROR)
            d.supervise(now)
        self.joints.command([d.velocity_setpoint(h) for d in self.drives])
        self.joints.advance(h)
        self.time = now + h
        for d in self.drives:
            if d.heartbeat_due(self.time):
                self.send(*co.heartbeat_frame(d.node_id, d.nmt))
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

    def nmt_states(self) -> list[str]:
        with self.lock:
            return [_NMT_NAME[d.nmt] for d in self.drives]
