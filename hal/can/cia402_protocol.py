"""CANopen CiA 402 drives in cyclic synchronous velocity (mode 9), one drive per joint.

Bring-up (:meth:`Cia402Protocol.configure`, blocking, through the ``canopen`` library and
each drive's EDS, :mod:`hal.can.cia402_bringup`):

1. every EDS loaded and checked (the objects below, the mapped objects' types);
2. per drive: NMT "enter pre-operational" (canopen's ``node.nmt``); device type 0x1000 must
   be profile 402; by SDO: producer heartbeat 0x1017, consumer heartbeat 0x1016:01
   (watching the master's heartbeat), abort-connection reaction 0x6007 (fault), quick-stop
   option 0x605A (ramp then switch on disabled), quick-stop deceleration 0x6085, software
   position limits 0x607D, max speed 0x6080, mode 0x6060 = 9;
3. PDO mapping with canopen's ``read()`` / ``save()`` (see :mod:`hal.can.cia402`): RPDO1 =
   controlword + target velocity, synchronous, with the RPDO deadline 0x1400:05; TPDO1 =
   position + velocity actual, synchronous; TPDO2 = statusword + mode display, on change +
   event timer;
4. NMT start of every node (canopen's ``network.nmt``, a broadcast), then SYNCs until every
   drive's TPDOs and heartbeat arrived.

The 402 state machine is walked by the cyclic RPDOs (controlword), not by SDO.  The cyclic
exchange builds and decodes its frames itself (:meth:`encode`, :meth:`decode`): the CAN
cycle's work, which ``vservo bench can`` measures (target: <= 150 µs at 500 Hz, six axes).
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Sequence

import can
import numpy as np

from hal.can import cia402 as co
from hal.can.cia402_bringup import configure_drive, drive_node, eds_paths
from hal.can.protocol import (
    BadFrame,
    BringUpError,
    CanLink,
    CanProtocol,
    CycleCommand,
    Intent,
    ProtocolFault,
    frame_flaw,
)

log = logging.getLogger(__name__)

#: the frames a drive transmits, by service, and their length [bytes] with this mapping
#: (EMCY: 8, a shorter one is a fault of its own, not a bad frame)
DRIVE_FRAME_DLC = {"tpdo1": 8, "tpdo2": 3, "heartbeat": 1, "emcy": 8}
_TPDO1 = struct.Struct("<ii")
_RPDO1 = struct.Struct("<Hi")
_SYNC = co.sync_frame()


class Cia402Protocol(CanProtocol):
    """CiA 402 CSV over raw PDO frames.

    ``node_ids``: one CANopen node id per joint, in joint order (default 1..n).
    ``scaling``: :class:`~hal.can.cia402.AxisScaling` per joint (or one for all).
    ``master_node_id``: node id of this driver's heartbeat (watched by the drives).
    ``heartbeat_period`` [s]: drives' and master's heartbeat producer time;
    ``heartbeat_timeout`` [s]: consumer time on both sides (default 4 periods).
    ``rpdo_deadline`` [s]: 0x1400:05 event timer, the drive's reaction to a silent driver.
    ``statusword_event_timer`` [s]: TPDO2 repetition when the statusword does not change.
    ``eds``: the drives' EDS, one path for all or one per joint (default: the shipped
    :data:`~hal.can.cia402_bringup.DEFAULT_EDS`); it must have the objects the bring-up uses.
    """

    name = "cia402"
    supervises_liveness = True

    def __init__(
        self,
        n_joints: int = 6,
        node_ids: Sequence[int] | None = None,
        scaling: co.AxisScaling | Sequence[co.AxisScaling] | None = None,
        master_node_id: int = 0x7F,
        heartbeat_period: float = 0.02,
        heartbeat_timeout: float | None = None,
        rpdo_deadline: float = 0.05,
        statusword_event_timer: float = 0.1,
        sdo_timeout: float = 0.3,
        bringup_timeout: float = 2.0,
        eds: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
    ) -> None:
        super().__init__(n_joints)
        self.node_ids = tuple(int(i) for i in (node_ids if node_ids is not None else range(1, self.n + 1)))
        if len(self.node_ids) != self.n or len(set(self.node_ids)) != self.n:
            raise ValueError(f"need {self.n} distinct node ids, got {self.node_ids}")
        if not all(1 <= i <= 127 for i in self.node_ids) or not 1 <= master_node_id <= 127:
            raise ValueError("CANopen node ids are 1..127")
        if master_node_id in self.node_ids:
            raise ValueError(f"master node id {master_node_id} collides with a drive")
        if scaling is None:
            scaling = co.AxisScaling()
        self.scaling = tuple(scaling) if isinstance(scaling, Sequence) else (scaling,) * self.n
        if len(self.scaling) != self.n:
            raise ValueError(f"need {self.n} axis scalings, got {len(self.scaling)}")
        #: signed drive counts per joint rad (direction * gear ratio * counts per motor rad)
        self.counts = np.array([s.counts_per_joint_unit for s in self.scaling], dtype=float)
        self.position_resolution = 1.0 / np.abs(self.counts)
        self.master_node_id = int(master_node_id)
        self.heartbeat_period = float(heartbeat_period)
        self.heartbeat_timeout = float(heartbeat_timeout if heartbeat_timeout is not None else 4 * heartbeat_period)
        self.liveness_timeout = self.heartbeat_timeout
        self.rpdo_deadline = float(rpdo_deadline)
        self.statusword_event_timer = float(statusword_event_timer)
        self.sdo_timeout = float(sdo_timeout)
        self.bringup_timeout = float(bringup_timeout)
        self.eds_paths = eds_paths(eds, self.n)
        self._axis_of_node = {node: i for i, node in enumerate(self.node_ids)}
        self._counts = self.counts.tolist()  # Python floats: numpy scalars cost µs each per frame
        self._offsets = [float(s.offset) for s in self.scaling]  # [rad] at 0 counts
        self._rpdo1_ids = [co.RPDO1_BASE + node for node in self.node_ids]
        self._master_heartbeat = co.heartbeat_frame(self.master_node_id, 0x05)
        #: decode's dispatch table: a drive's transmit COB-ID -> (service, joint, node id, DLC;
        #: None: any length, the EMCY's is checked as a fault of its own)
        self._drive_frames = {
            base + node: (service, axis, node, None if service == "emcy" else DRIVE_FRAME_DLC[service])
            for axis, node in enumerate(self.node_ids)
            for service, base in (("tpdo1", co.TPDO1_BASE), ("tpdo2", co.TPDO2_BASE),
                                  ("heartbeat", co.HEARTBEAT_BASE), ("emcy", co.EMCY_BASE))
        }  # fmt: skip
        self.drive_states = [co.DriveState.NOT_READY_TO_SWITCH_ON] * self.n
        self.statuswords = np.zeros(self.n, dtype=int)
        self.nmt_states = [None] * self.n
        self._controlwords = [0] * self.n  # the last controlword sent to each drive
        self._encoded_states = [None] * self.n  # the drive states they were computed for (RUN)
        self._last_master_heartbeat = -np.inf
        self._intent = Intent.HOLD
        self._was_enabled = np.zeros(self.n, dtype=bool)
        self._operational = False

    # ------------------------------------------------------------------ bring-up
    def configure(self, link: CanLink, limits, period: float, clock=None) -> None:
        import canopen

        network = link.network
        nodes = [drive_node(node_id, path) for node_id, path in zip(self.node_ids, self.eds_paths)]  # every EDS checked first
        for axis, node in enumerate(nodes):
            if node.id in network:
                del network[node.id]
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
            node.nmt.state = "PRE-OPERATIONAL"
            try:
                configure_drive(node, self, axis, limits)
            except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
                raise BringUpError("SDO configuration", str(exc), node.id) from exc
        network.nmt.state = "OPERATIONAL"  # node id 0: every node
        self._operational = True
        self._wait_first_feedback(link, period, clock)

    def _wait_first_feedback(self, link: CanLink, period: float, clock) -> None:
        """SYNC (and the master's heartbeat) until each drive sent TPDO1, TPDO2 and a heartbeat."""
        got_status = np.zeros(self.n, dtype=bool)

        def note_status(msg: can.Message) -> None:
            if msg.arbitration_id & 0x780 == co.TPDO2_BASE and msg.arbitration_id & 0x7F in self._axis_of_node:
                got_status[self._axis_of_node[msg.arbitration_id & 0x7F]] = True

        def ready() -> bool:
            return bool(self.cache.received.all() and got_status.all() and np.isfinite(self.cache.alive).all())

        if self.await_first_feedback(
            link,
            period,
            clock,
            frames=lambda: [co.heartbeat_frame(self.master_node_id, 0x05), co.sync_frame()],
            ready=ready,
            timeout=self.bringup_timeout,
            on_frame=note_status,
        ):
            return
        missing = [self.node_ids[i] for i in range(self.n) if not (self.cache.received[i] and got_status[i])]
        missing += [self.node_ids[i] for i in range(self.n) if not np.isfinite(self.cache.alive[i])]
        raise BringUpError("first feedback", f"no TPDO / heartbeat within {self.bringup_timeout} s", sorted(set(missing))[0])

    # ------------------------------------------------------------------ cyclic
    def encode(self, command: CycleCommand, now: float) -> list[tuple[int, bytes]]:
        intent = self._intent = command.intent
        S = co.DriveState
        states = self.drive_states
        controlwords = self._controlwords  # the last controlword sent to each drive
        pack = _RPDO1.pack
        frames = []
        if intent is Intent.RUN:
            enabled = S.OPERATION_ENABLED
            towards = co.controlword_towards_enabled
            # whole velocity units [counts/s]: round() rounds half to even, as np.rint
            targets = [round(v * c) for v, c in zip(np.asarray(command.velocities, dtype=float).tolist(), self._counts)]
            last_states = self._encoded_states
            for i, cob_id in enumerate(self._rpdo1_ids):
                state = states[i]
                if state is not last_states[i] or state is S.FAULT:  # else: the same controlword again
                    controlwords[i] = towards(state, controlwords[i])  # (it depends on the last one in FAULT only)
                    last_states[i] = state
                frames.append((cob_id, pack(controlwords[i], targets[i] if state is enabled else 0)))
        else:
            self._encoded_states = [None] * self.n
            for i, cob_id in enumerate(self._rpdo1_ids):
                state = states[i]
                if intent is Intent.QUICK_STOP:
                    cw = co.CW_QUICK_STOP
                elif intent is Intent.FAULT_RESET:  # rising edge of bit 7 while in FAULT
                    cw = (co.CW_DISABLE_VOLTAGE if controlwords[i] & 0x80 else co.CW_FAULT_RESET) if state is S.FAULT \
                        else co.CW_DISABLE_VOLTAGE
                else:  # HOLD: voltage on, no torque (brakes hold)
                    cw = co.CW_SHUTDOWN if state is not S.FAULT else co.CW_DISABLE_VOLTAGE
                controlwords[i] = cw
                frames.append((cob_id, pack(cw, 0)))
        if now - self._last_master_heartbeat >= self.heartbeat_period - 1e-9:
            frames.append(self._master_heartbeat)
            self._last_master_heartbeat = now
        frames.append(_SYNC)
        return frames

    def decode(self, msg: can.Message, now: float) -> bool:
        cid = msg.arbitration_id
        entry = self._drive_frames.get(cid & 0x7FF)
        if entry is None:
            return self._decode_other(msg)
        # a frame on a drive's transmit ids: it must be one
        service, axis, node_id, dlc = entry
        data = msg.data
        if msg.is_extended_id or msg.is_fd or msg.is_remote_frame or (dlc is not None and len(data) != dlc):
            raise BadFrame(cid, f"{frame_flaw(msg, dlc)} on drive {node_id}'s {service.upper()} id", axis)
        cache = self.cache
        cache.frames_in += 1
        if service == "tpdo1":
            pos, vel = _TPDO1.unpack(data)
            counts = self._counts[axis]
            cache.positions[axis] = pos / counts + self._offsets[axis]
            cache.velocities[axis] = vel / counts
            cache.mark_fresh(axis, now)
        elif service == "tpdo2":
            self._decode_statusword(axis, node_id, data)
        elif service == "heartbeat":
            nmt_state = data[0] & 0x7F
            self.nmt_states[axis] = nmt_state
            cache.alive[axis] = now
            if self._operational and nmt_state != 0x05:
                name = co.NMT_STATE_NAMES.get(nmt_state, str(nmt_state))
                cache.faults.append(ProtocolFault("nmt", axis, f"drive {node_id} reports NMT state {name}", nmt_state))
        elif len(data) < 8:  # EMCY, CiA 301: 8 bytes; a drive that cannot say what is wrong is faulty
            cache.faults.append(ProtocolFault(
                "emcy", axis, f"{'empty' if not data else 'short'} EMCY ({len(data)} bytes, expected 8) "
                f"from node {node_id}: an error that cannot be read", None))
        else:
            emcy = co.decode_emcy(node_id, data)
            if not emcy.is_reset:
                cache.faults.append(ProtocolFault("emcy", axis, emcy.describe(), emcy.error_code))
        return True

    def _decode_statusword(self, axis: int, node_id: int, data) -> None:
        """TPDO2: the drive's statusword -> its 402 state, and the faults of a change."""
        cache = self.cache
        statusword, _mode = co.decode_tpdo2(data)
        state = co.drive_state_from_statusword(statusword)
        previous = self.drive_states[axis]
        self.statuswords[axis] = statusword
        self.drive_states[axis] = state
        cache.states[axis] = state.value
        enabled = state is co.DriveState.OPERATION_ENABLED
        faulted = (co.DriveState.FAULT, co.DriveState.FAULT_REACTION_ACTIVE)
        if state in faulted and previous not in faulted:
            cache.faults.append(ProtocolFault("drive fault", axis, f"drive {node_id} entered {state.value}", statusword))
        elif self._was_enabled[axis] and not enabled and self._intent is Intent.RUN:
            cache.faults.append(
                ProtocolFault("drive disabled", axis, f"drive {node_id} left operation enabled ({state.value})", statusword)
            )
        self._was_enabled[axis] = enabled and self._intent is Intent.RUN
        cache.enabled[axis] = enabled

    def _decode_other(self, msg: can.Message) -> bool:
        """A frame on none of the drives' transmit ids: the master's own services (SYNC,
        NMT, its heartbeat), a drive's SDO and RPDO ids (another master's), or foreign."""
        if msg.is_extended_id:
            return False
        service, node_id = co.classify(msg.arbitration_id & 0x7FF)
        if node_id not in self._axis_of_node:
            return service in ("sync", "nmt") or node_id == self.master_node_id
        self.cache.frames_in += 1
        return service in ("sdo_tx", "sdo_rx", "rpdo1")

    def shutdown(self, link: CanLink) -> None:
        try:
            for node_id in self.node_ids:
                link.send(*co.rpdo1_frame(node_id, co.CW_DISABLE_VOLTAGE, 0))
            link.send(*co.sync_frame())
            link.network.nmt.state = "PRE-OPERATIONAL"  # node id 0: every node
        except Exception as exc:  # best effort
            log.warning("CiA 402 shutdown frames not sent: %s", exc)
        self._operational = False

    def describe(self) -> dict:
        return {
            "protocol": self.name,
            "joints": self.n,
            "node_ids": list(self.node_ids),
            "master_node_id": self.master_node_id,
            "heartbeat_period_s": self.heartbeat_period,
            "heartbeat_timeout_s": self.heartbeat_timeout,
            "rpdo_deadline_s": self.rpdo_deadline,
            "eds": sorted(set(self.eds_paths)),
        }
