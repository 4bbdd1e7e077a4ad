"""A generic CANopen master against one emulated CiA 402 axis: python-canopen's own
client (``canopen.Network``, ``canopen.BaseNode402`` built from the drive's shipped EDS),
with no vservo code on the master side.

The master uses only its own means: SDO, the standard PDO configuration (``node.tpdo`` /
``node.rpdo`` read and saved by SDO), NMT, SYNC (``network.sync``) and BaseNode402's state
machine (``node.op_mode``, ``node.state``).  It brings the axis up to OPERATION ENABLED in
cyclic synchronous velocity (mode 9), commands a target velocity (0x60FF, a synchronous
RPDO), sees position (0x6064) and velocity (0x606C) actual follow (by TPDO and by SDO), an
event-timer TPDO and NMT reset node; then cuts the connection five ways (NMT
pre-operational, NMT stop, SYNC loss, RPDO deadline, master heartbeat loss) and checks the
drive's abort-connection reaction (0x6007): the axis stops and enters the state the option
code prescribes, and one EMCY reports the loss (none in NMT STOPPED).  A last test checks
the emulated drive's own clock: a stall of the emulator does not count against a deadline.

The emulated drive is the device side (sim.can_emulator, real-time clock, ideal joint) on
a python-can ``virtual`` bus shared by the two ends in this process.  Units are the EDS's:
counts, counts/s, ms (0x1006: µs).
"""

from __future__ import annotations

import time
import uuid

import can
import canopen
import pytest

from sim.can_emulator.cia402_arm import EmulatedCia402Arm
from sim.can_emulator.cia402_od import EDS_PATH
from sim.can_emulator.joints import KinematicJoints

pytestmark = pytest.mark.hil

NODE_ID = 5
#: the master's SYNC period [s], written to 0x1006 [µs]
SYNC_PERIOD = 0.01
#: the emulated drive declares SYNC lost after this many 0x1006 periods without one (1 s)
#: and RPDO2's deadline (0x1401:05) [ms]: loose, as the master's senders are python-can
#: threads of this process, which a loaded 2-core machine was seen to hold up for 0.55 s
SYNC_LOSS_PERIODS = 100.0
RPDO_DEADLINE_MS = 1000
#: the master's own node id and heartbeat period [s]; the drive consumes it (0x1016:01)
#: with a time-out of HEARTBEAT_TIMEOUT_MS [ms] (loose, as above)
MASTER_ID = 0x7F
HEARTBEAT_PERIOD = 0.05
HEARTBEAT_TIMEOUT_MS = 1000
#: TPDO3: event-driven (transmission type 254), error code only (unchanging), event timer [ms]
EVENT_TIMER_MS = 50
#: the commanded target velocity [counts/s] (2^20 counts per revolution: ~0.5 rad/s)
TARGET_VELOCITY = 80_000
#: CiA 402 abort connection option codes (0x6007)
ABORT_FAULT, ABORT_DISABLE_VOLTAGE, ABORT_QUICK_STOP = 1, 2, 3
#: CiA 301 emergency error codes the drive reports the loss with
EMCY_COMMUNICATION, EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT = 0x8100, 0x8130, 0x8250
#: 0x1000's low 16 bits: the device profile
DEVICE_PROFILE_402 = 402
#: NMT state byte of a heartbeat: operational
NMT_OPERATIONAL = 0x05


class Bench:
    """The emulated axis (device side) and canopen's master on one virtual channel."""

    def __init__(self) -> None:
        channel = f"canopen-master-{uuid.uuid4().hex[:8]}"
        self.emulator = EmulatedCia402Arm(
            can.Bus(interface="virtual", channel=channel), KinematicJoints([0.0]), node_ids=[NODE_ID],
            clock="realtime", period=SYNC_PERIOD, sync_loss_periods=SYNC_LOSS_PERIODS,
        ).start()
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = canopen.BaseNode402(NODE_ID, str(EDS_PATH))
        # canopen's own time-outs, for a loaded 2-core machine (defaults 0.3-0.8 s)
        self.node.sdo.RESPONSE_TIMEOUT = 2.0
        self.node.TIMEOUT_CHECK_TPDO = 1.0
        self.node.TIMEOUT_SWITCH_OP_MODE = 2.0
        self.node.TIMEOUT_SWITCH_STATE_SINGLE = 1.0
        self.node.TIMEOUT_SWITCH_STATE_FINAL = 3.0
        self.network.add_node(self.node)
        self.master_heartbeat = None

    def start_master_heartbeat(self) -> None:
        """The master's heartbeat (CiA 301: 0x700 + id, its NMT state), sent periodically."""
        self.master_heartbeat = self.network.send_periodic(0x700 + MASTER_ID, bytes([NMT_OPERATIONAL]), HEARTBEAT_PERIOD)

    def stop_master_heartbeat(self) -> None:
        if self.master_heartbeat is not None:
            self.master_heartbeat.stop()
            self.master_heartbeat = None

    def device_side(self) -> str:
        """What the emulated drive itself says (for failure messages)."""
        drive = self.emulator.drives[0]
        return (f"drive: state {drive.state.value}, NMT {self.emulator.nmt_states()[0]}, "
                f"EMCYs sent {[hex(code) for code in drive.emcy_sent]}, t {self.emulator.time:.3f} s")

    def close(self) -> None:
        for pdo in self.node.rpdo.values():
            pdo.stop()
        self.network.sync.stop()
        self.stop_master_heartbeat()
        self.network.disconnect()
        self.emulator.close()


@pytest.fixture
def bench():
    bench = Bench()
    yield bench
    bench.close()


def configure_pdos(node: canopen.BaseNode402, statusword_by_pdo: bool) -> None:
    """The standard PDO configuration by SDO: read the node's maps, remap, save.

    TPDO1 (synchronous, every SYNC): statusword + mode display (``statusword_by_pdo``);
    TPDO2 (every SYNC): position + velocity actual; TPDO3 (event-driven, event timer): error
    code; RPDO1 (applied at reception): controlword + mode (``statusword_by_pdo``; otherwise
    BaseNode402 falls back to SDO); RPDO2 (synchronous, with a deadline): target velocity.
    """
    node.tpdo.read()
    node.rpdo.read()
    layout = {
        (node.tpdo[1], 1): ["Statusword", "Modes of operation display"] if statusword_by_pdo else [],
        (node.tpdo[2], 1): ["Position actual value", "Velocity actual value"],
        (node.tpdo[3], 254): ["Error code"],
        (node.rpdo[1], 255): ["Controlword", "Modes of operation"] if statusword_by_pdo else [],
        (node.rpdo[2], 1): ["Target velocity"],
    }
    for (pdo, transmission_type), names in layout.items():
        pdo.clear()
        for name in names:
            pdo.add_variable(name)
        pdo.trans_type = transmission_type
        pdo.enabled = bool(names)
    node.rpdo[2].event_timer = RPDO_DEADLINE_MS
    node.tpdo[3].event_timer = EVENT_TIMER_MS
    node.tpdo.save()
    node.rpdo.save()


def bring_up(bench: Bench, statusword_by_pdo: bool = True, abort_option: int = ABORT_QUICK_STOP) -> None:
    """NMT, SDO, PDO configuration, SYNC and BaseNode402's state machine: OPERATION ENABLED
    in cyclic synchronous velocity, target velocity 0, sent at every SYNC."""
    node, network = bench.node, bench.network
    node.nmt.state = "PRE-OPERATIONAL"
    assert node.sdo["Device type"].raw & 0xFFFF == DEVICE_PROFILE_402
    assert node.sdo["Supported drive modes"].raw & 0x100  # CSV
    node.sdo["Communication cycle period"].raw = round(SYNC_PERIOD * 1e6)
    node.sdo["Abort connection option code"].raw = abort_option
    node.sdo["Consumer heartbeat time"][1].raw = MASTER_ID << 16 | HEARTBEAT_TIMEOUT_MS
    bench.start_master_heartbeat()
    configure_pdos(node, statusword_by_pdo)
    node.setup_402_state_machine(read_pdos=True)  # reads back what was saved
    assert (0x6041 in node.tpdo_values) is statusword_by_pdo
    network.sync.start(SYNC_PERIOD)
    node.nmt.state = "OPERATIONAL"
    node.rpdo[2]["Target velocity"].raw = 0
    node.rpdo[2].start(SYNC_PERIOD)
    node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"  # checks 0x6502, writes 0x6060, waits for 0x6061
    assert node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY"
    assert node.sdo["Modes of operation display"].raw == 9
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    assert state_by_sdo(node) == "OPERATION ENABLED"


def state_by_sdo(node: canopen.BaseNode402) -> str:
    """The CiA 402 state of a fresh statusword upload (canopen's masks)."""
    statusword = node.sdo["Statusword"].raw
    for state, (mask, bits) in canopen.profiles.p402.State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    raise AssertionError(f"statusword 0x{statusword:04X} is no CiA 402 state")


def feedback(node: canopen.BaseNode402) -> tuple[float, int, int]:
    """(timestamp [s], position actual [counts], velocity actual [counts/s]) of the next TPDO2."""
    tpdo = node.tpdo[2]
    assert tpdo.wait_for_reception(timeout=1.0) is not None, "no TPDO2 within 1 s"
    return tpdo.timestamp, tpdo["Position actual value"].raw, tpdo["Velocity actual value"].raw


def move(bench: Bench, velocity: int, duration: float = 0.6) -> None:
    """Command ``velocity`` [counts/s] and check 0x6064 / 0x606C follow it (TPDO2 and SDO)."""
    node = bench.node
    node.rpdo[2]["Target velocity"].raw = velocity
    node.rpdo[2].update()
    # the next SYNC latches it, the joint ramps up (about 10 ms), then the TPDO2s show it
    wait_for(lambda: feedback(node)[2] == pytest.approx(velocity, rel=0.01),
             what=lambda: f"velocity actual {velocity} counts/s ({bench.device_side()})")
    t0, p0, v0 = feedback(node)
    time.sleep(duration)
    t1, p1, v1 = feedback(node)
    assert v0 == pytest.approx(velocity, rel=0.01) and v1 == pytest.approx(velocity, rel=0.01), (v0, v1, bench.device_side())
    # position integrates the velocity: over the TPDOs' bus time stamps, at the commanded rate,
    # or slower if the emulated drive was not scheduled for over 0.25 s (its real-time clock
    # then drops the lag, sim.can_emulator.base.MAX_REALTIME_LAG: seen on a loaded machine)
    rate = (p1 - p0) / (t1 - t0)
    assert 0.5 <= rate / velocity <= 1.15, (p0, p1, t1 - t0)
    assert node.sdo["Velocity actual value"].raw == pytest.approx(velocity, rel=0.01)
    assert abs(node.sdo["Position actual value"].raw - p1) <= abs(velocity) * 0.5  # live, not a default
    assert state_by_sdo(node) == "OPERATION ENABLED"


def wait_for(predicate, timeout: float = 2.0, what=lambda: "condition"):
    """``predicate()``'s first true value within ``timeout`` [s]; else AssertionError(``what()``)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"{what()}: not within {timeout} s")


def at_rest_by_sdo(node: canopen.BaseNode402) -> int:
    """The position [counts] once two uploads a cycle apart show velocity 0 and no travel."""
    def still():
        p0 = node.sdo["Position actual value"].raw
        time.sleep(2 * SYNC_PERIOD)
        return node.sdo["Velocity actual value"].raw == 0 and node.sdo["Position actual value"].raw == p0 and [p0]

    return wait_for(still, what=lambda: "the axis at rest")[0]


def event_timer_period(node: canopen.BaseNode402, receptions: int = 8) -> float:
    """The mean interval [s] between TPDO3's receptions (an unchanging value: the event timer)."""
    tpdo = node.tpdo[3]
    stamps = []
    for _ in range(receptions + 1):
        assert tpdo.wait_for_reception(timeout=1.0) is not None, "no TPDO3 within 1 s"
        stamps.append(tpdo.timestamp)
    return (stamps[-1] - stamps[0]) / receptions


@pytest.mark.parametrize("statusword_by_pdo", [True, False], ids=["state-machine-by-pdo", "state-machine-by-sdo"])
def test_base_node_402_brings_up_drives_and_stops_the_axis(bench, statusword_by_pdo):
    node = bench.node
    bring_up(bench, statusword_by_pdo)
    move(bench, TARGET_VELOCITY)
    move(bench, -TARGET_VELOCITY)
    assert event_timer_period(node) == pytest.approx(EVENT_TIMER_MS / 1000, rel=0.3)
    assert node.tpdo[3]["Error code"].raw == 0
    node.state = "SWITCH ON DISABLED"
    assert state_by_sdo(node) == "SWITCH ON DISABLED"
    at_rest_by_sdo(node)
    # NMT reset node: every object back to the EDS default, boot-up, PRE-OPERATIONAL
    node.nmt.state = "RESET"
    node.nmt.wait_for_bootup(timeout=1.0)
    assert node.sdo["Abort connection option code"].raw == node.object_dictionary["Abort connection option code"].default
    assert node.sdo[0x1A01][0].raw == 0  # TPDO2's mapping: empty again
    assert node.sdo[0x1801][1].raw & 0x80000000  # and the PDO invalid
    assert state_by_sdo(node) == "SWITCH ON DISABLED"


#: trigger -> (0x6007 option, state after the reaction, EMCY code the drive reports or None)
ABORTS = {
    "nmt-pre-operational": (ABORT_QUICK_STOP, "SWITCH ON DISABLED", EMCY_COMMUNICATION),
    "nmt-stop": (ABORT_FAULT, "FAULT", None),  # no EMCY in STOPPED (CiA 301)
    "sync-loss": (ABORT_DISABLE_VOLTAGE, "SWITCH ON DISABLED", EMCY_COMMUNICATION),
    "rpdo-deadline": (ABORT_FAULT, "FAULT", EMCY_RPDO_TIMEOUT),
    "master-heartbeat-loss": (ABORT_QUICK_STOP, "SWITCH ON DISABLED", EMCY_HEARTBEAT),
}


@pytest.mark.parametrize("trigger", list(ABORTS))
def test_loss_of_connection_stops_the_axis_as_0x6007_says(bench, trigger):
    option, state_after, emcy_code = ABORTS[trigger]
    bring_up(bench, abort_option=option)
    move(bench, TARGET_VELOCITY, duration=0.3)
    node = bench.node
    node.emcy.reset()
    t_trigger = time.time()  # the bus's time stamps are wall-clock
    if trigger == "nmt-pre-operational":
        node.nmt.state = "PRE-OPERATIONAL"
    elif trigger == "nmt-stop":
        node.nmt.state = "STOPPED"
    elif trigger == "sync-loss":
        bench.network.sync.stop()
    elif trigger == "rpdo-deadline":
        node.rpdo[2].stop()
    else:
        bench.stop_master_heartbeat()
    if emcy_code is not None:
        emcy = wait_for(lambda: next((e for e in node.emcy.log if e.code == emcy_code), None), timeout=3.0,
                        what=lambda: f"EMCY 0x{emcy_code:04X} (received: {node.emcy.log}; {bench.device_side()})")
        print(f"\n{trigger}: EMCY 0x{emcy_code:04X} {(emcy.timestamp - t_trigger) * 1e3:.0f} ms after the trigger")
    if trigger == "nmt-stop":
        time.sleep(0.1)
        node.nmt.state = "PRE-OPERATIONAL"  # SDO is not served in STOPPED
    rest = at_rest_by_sdo(node)
    assert wait_for(lambda: state_by_sdo(node) == state_after, what=lambda: f"state {state_after} (now {state_by_sdo(node)}; {bench.device_side()})")
    if state_after == "FAULT":
        assert node.sdo["Error code"].raw == (emcy_code or EMCY_COMMUNICATION)
    time.sleep(0.2)
    assert node.sdo["Position actual value"].raw == rest  # it stays stopped
    assert state_by_sdo(node) == state_after


# ------------------------------------------------------------------ the device side's clock
def test_a_stalled_drive_reads_the_waiting_frames_before_judging_its_deadlines():
    """Real-time clock: an interval the emulator itself was not scheduled (beyond
    STALL_TOLERANCE) does not count against the master's RPDO deadline, since its frames may
    wait in the reader's queue; time the emulator runs without frames does (deterministic:
    the wall clock's lag is set by hand, the physics thread is not started)."""
    from sim.can_emulator.base import STALL_TOLERANCE

    bus = can.Bus(interface="virtual", channel=f"canopen-master-{uuid.uuid4().hex[:8]}")
    emulator = EmulatedCia402Arm(bus, KinematicJoints([0.0]), node_ids=[NODE_ID], clock="realtime", period=SYNC_PERIOD)
    drive = emulator.drives[0]
    deadline = 0.05  # [s]
    drive.put(0x1600, 1, 0x60FF << 16 | 32)  # RPDO1: target velocity, applied at reception
    drive.put(0x1600, 0, 1)
    drive.put(0x1400, 2, 255)
    drive.put(0x1400, 5, round(deadline * 1000))
    drive.put(0x1400, 1, 0x200 + NODE_ID)
    with emulator.lock:
        emulator.boot()  # boot-up, PRE-OPERATIONAL
        drive.on_nmt(0x01)  # NMT start: OPERATIONAL
    assert emulator.nmt_states() == ["OPERATIONAL"]
    rpdo = can.Message(arbitration_id=0x200 + NODE_ID, is_extended_id=False, data=bytes(4))

    def behind_by(lag: float) -> None:
        emulator._t0 = time.monotonic() - emulator.time - lag
        with emulator.lock:
            emulator.catch_up_locked()

    try:
        emulator.on_frame(rpdo)  # arms the deadline
        behind_by(0.2)  # stalled 200 ms: four deadlines of wall time, the RPDO queued meanwhile
        assert emulator.time == pytest.approx(0.2, abs=0.005)
        assert emulator.supervision_time == pytest.approx(STALL_TOLERANCE, abs=0.005)
        assert drive.emcy_sent == []
        emulator.on_frame(rpdo)  # the waiting frame, read once the emulator runs again
        for _ in range(int(1.5 * deadline / 0.01)):  # now it runs, and no RPDO comes
            behind_by(0.01)
        assert drive.emcy_sent == [EMCY_RPDO_TIMEOUT]
    finally:
        bus.shutdown()
