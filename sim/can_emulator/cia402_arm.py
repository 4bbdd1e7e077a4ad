"""The emulated CiA 402 arm: one :class:`~sim.can_emulator.cia402_drives.EmulatedDrive` per
joint on one bus, driven by SYNC (the protocol of :mod:`sim.can_emulator.cia402_drives`)."""

from __future__ import annotations

import time
from collections.abc import Sequence
import can
from hal.can import cia402 as co
from sim.can_emulator.base import EmulatedCanArm, LatenessLog
from sim.can_emulator.cia402_od import (
    NMT_BOOT,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_STOPPED,
    RPDOS,
    _NMT_NAME,
)
from sim.can_emulator.cia402_drives import EmulatedDrive


class EmulatedCia402Arm(EmulatedCanArm):
    """Six (n) emulated CiA 402 drives on one bus, joints = ``joints``.

    ``bus``: the emulator's own python-can bus (shut down by :meth:`close`);
    ``node_ids`` per joint (default 1..n); ``scaling`` per joint (as the driver's);
    ``clock``: "stepped" or "realtime"; ``period`` [s]: physics advanced per SYNC
    (stepped); ``physics_dt`` [s]: physics sub-step; ``sync_loss_periods``: SYNC loss
    after this many communication cycle periods (0x1006) without a SYNC; ``priority``: of
    its threads (:class:`EmulatedCanArm`).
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
        priority: str = "none",
    ) -> None:
        super().__init__(bus, joints, clock, period, physics_dt, priority)
        node_ids = tuple(node_ids if node_ids is not None else range(1, self.n + 1))
        if len(node_ids) != self.n:
            raise ValueError(f"{len(node_ids)} node ids for {self.n} joints")
        if not sync_loss_periods > 0:
            raise ValueError(f"sync_loss_periods must be > 0, got {sync_loss_periods}")
        self.sync_loss_periods = float(sync_loss_periods)
        scaling = scaling if scaling is not None else co.AxisScaling()
        scalings = tuple(scaling) if isinstance(scaling, Sequence) else (scaling,) * self.n
        self.syncs = 0
        #: how long each SYNC waited [s] between its stamp at the bus and its handling here
        #: (buses that stamp on the wall clock, e.g. `vservo can-bus`)
        self.sync_lateness = LatenessLog()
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
        with self.lock:
            if cob == co.SYNC_ID:
                if msg.timestamp > 1e9:  # stamped by the bus (wall clock): how late is it handled, the lock held
                    self.sync_lateness.add(time.time() - msg.timestamp)
                self._on_sync()
                return
            now = self.supervision_time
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
                d.on_sync(self.supervision_time)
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
            d.supervise(self.supervision_time)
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
