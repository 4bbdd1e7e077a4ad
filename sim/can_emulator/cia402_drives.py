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
  as CiA 301 says (a mapping written only while its PDO is invalid, entries only while
  sub-index 0 is 0: abort 0x06010000; mappable objects, at most 64 bits; the COB-ID changed
  only while the PDO is invalid, no reserved transmission type: abort 0x06090030), so the
  driver's bring-up (canopen's ``save()``) is checked by them; no SDO in NMT STOPPED;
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
with the wall clock and SYNC only latches RPDOs and samples feedback.  With the real-time
clock the supervision deadlines run on the wall clock in that thread, so they fire when
the bus, its server or the master dies (no frame at all), less the intervals the emulator
itself was not scheduled (:attr:`~sim.can_emulator.base.EmulatedCanArm.supervision_time`).

Fault injection for tests: :meth:`inject_emcy`, :meth:`silence_heartbeat`,
``drop_filter`` (drop outgoing frames), :meth:`send_error_frame`.
"""

from __future__ import annotations

import logging
import struct

import numpy as np

from hal.can import cia402 as co
from sim.can_emulator.cia402_od import (
    ABORT_NOT_MAPPABLE,
    ABORT_PDO_LENGTH,
    ABORT_UNSUPPORTED_ACCESS,
    ABORT_VALUE_RANGE,
    EMCY_SYNC_LOSS,
    MAPPABLE,
    MODES,
    NMT_BOOT,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    RPDOS,
    TPDOS,
    _CANOPEN_NMT,
    _Pdo,
    _STRUCT_OF_TYPE,
    _variables,
    drive_object_dictionary,
)

log = logging.getLogger(__name__)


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
            return self.scaling.position_to_counts(self.emulator.joints.positions()[self.axis])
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
            vmax = abs(from_counts(values[(0x6080, 0)]))
            target = min(max(from_counts(values[(0x60FF, 0)]), -vmax), vmax)
            q = self.emulator.joints_q[self.axis]
            position = self.scaling.position_from_counts  # a reversed axis swaps the limits
            lo, hi = sorted((position(values[(0x607D, 1)]), position(values[(0x607D, 2)])))
            self.internal_limit = (q >= hi and target > 0) or (q <= lo and target < 0)
            if self.internal_limit:
                target = 0.0
            self.setpoint = target  # CSV: the drive follows the target velocity
        elif self.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            step = abs(from_counts(values[(0x6085, 0)])) * dt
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
