"""``vservo bench can``: the CAN arm driver's cyclic exchange for six axes.

For each protocol (CiA 402 CSV, PiPER) at 250 and 500 Hz, the real-time driver runs
against a real-time emulated arm (ideal joints: the physics is not what is measured) on
python-can's ``virtual`` bus (supervision deadlines loosened as for every in-process
real-time pair, see sim.can_emulator.setup), while a third bus instance records every frame:

- achieved period: median / p99 of the intervals between cycle starts [µs];
- work per cycle: the driver's CPU work of one cycle, waits excluded [µs], and the
  protocol's pure encode + decode of one cycle (``time_calls``) [µs];
- frames per cycle (sent, received) and bits per cycle on a real bus: exact stuffed
  length of the recorded frames, and the unstuffed / worst-case stuffing bounds;
- bus load at 1 Mbit/s, and the highest cycle rate at 100 % and at a sane 70 % load.
"""

from __future__ import annotations

import time

import can
import numpy as np

from hal.can.bits import frame_bits, frame_bits_unstuffed, frame_bits_worst_case
from hal.tools.bench import time_calls, timing_summary

BITRATE = 1_000_000
SANE_LOAD = 0.7


def _bus_figures(frames: list[can.Message], cycles: int, window: float, rate: float, is_cyclic) -> dict:
    """Bits per cycle and bus load of the recorded ``frames`` (``cycles`` cycles in
    ``window`` [s]).  Frames sent once per cycle (``is_cyclic``) scale with the rate;
    the others (heartbeats, event timers, a stream at the arm's own rate) are a fixed
    bit rate, so the highest cycle rate at load L is (L x 1 Mbit/s - fixed) / cyclic bits."""
    out: dict = {}
    for name, bits_of in (
        ("actual", lambda m: frame_bits(m.arbitration_id, bytes(m.data))),
        ("unstuffed", lambda m: frame_bits_unstuffed(len(m.data))),
        ("worst_case", lambda m: frame_bits_worst_case(len(m.data))),
    ):
        cyclic = sum(bits_of(m) for m in frames if is_cyclic(m)) / cycles
        fixed = sum(bits_of(m) for m in frames if not is_cyclic(m)) / window  # [bit/s]
        out[f"bits_per_cycle_{name}"] = round(cyclic + fixed / rate, 1)
        out[f"cyclic_bits_per_cycle_{name}"] = round(cyclic, 1)
        out[f"fixed_bits_per_s_{name}"] = round(fixed, 1)
        if name == "unstuffed":
            continue
        out[f"bus_load_1mbit_{name}"] = round((cyclic * rate + fixed) / BITRATE, 4)
        out[f"max_rate_hz_100pct_{name}"] = round((BITRATE - fixed) / cyclic, 1)
        out[f"max_rate_hz_70pct_{name}"] = round((SANE_LOAD * BITRATE - fixed) / cyclic, 1)
    return out


def _pure_cycle_work(protocol_name: str, n: int) -> dict:
    """encode one cycle + decode one cycle's feedback, no bus [µs]."""
    from hal.can import cia402 as co
    from hal.can import piper as pp
    from hal.can.protocol import CycleCommand, Intent, make_protocol

    proto = make_protocol(protocol_name)
    v = np.full(6, 0.1)
    if protocol_name == "cia402":
        proto.drive_states = [co.DriveState.OPERATION_ENABLED] * 6
        feedback = [can.Message(arbitration_id=a, data=d) for a, d in (co.tpdo1_frame(i, 1000 * i, 10) for i in range(1, 7))]
    else:
        proto.driver_enabled[:] = True
        proto.status = pp.PiperStatus(1, 0, 1, 0, 0, 0, 0)
        proto._update_enabled()
        feedback = [can.Message(arbitration_id=a, data=d) for a, d in pp.joint_feedback_frames(np.zeros(6))]
        feedback += [can.Message(arbitration_id=a, data=d) for a, d in (pp.high_speed_frame(j, 0.1, 0.2) for j in range(1, 7))]
    command = CycleCommand(Intent.RUN, v, 0.004)
    clock = [0.0]

    def one_cycle() -> None:
        clock[0] += 0.004
        proto.encode(command, clock[0])
        for m in feedback:
            proto.decode(m, clock[0])

    return timing_summary(time_calls(one_cycle, n))


def _drain(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (m := bus.recv(timeout=0)) is not None:
        frames.append(m)
    return frames


def measure(protocol: str, rate: float, duration: float) -> dict:
    """Run the real-time pair for ``duration`` [s] at ``rate`` [Hz]; the figures."""
    from sim.can_emulator.setup import EmulatedCanSetup

    pair = EmulatedCanSetup(protocol, robot=None, clock="realtime", rate=rate)
    sniffer = can.Bus(interface="virtual", channel=pair.channel)
    try:
        arm = pair.arm
        arm.configure()
        arm.activate()
        cmd = np.full(arm.n, 0.05)
        _drain(sniffer)  # bring-up traffic is not cyclic
        cycles0 = arm.counters.extra["cycles"]
        late0 = arm.counters.extra["late_cycles"]
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            if arm.state.value == "active":
                arm.write(cmd)  # a fault (e.g. feedback late on a loaded machine) is reported
            time.sleep(0.01)
        cycles = arm.counters.extra["cycles"] - cycles0
        frames = _drain(sniffer)
        window = time.monotonic() - t0
        starts = np.array(arm.cycle_starts)[-cycles:]
        work = np.array(arm.cycle_times)[-cycles:]
        state = arm.state.value if arm.fault is None else f"{arm.state.value}: {arm.fault}"
        late = arm.counters.extra["late_cycles"] - late0
        arm.stop()
    finally:
        sniffer.shutdown()
        pair.close()
    cycles = max(int(cycles), 1)
    tx = sum(1 for m in frames if _sent_by_driver(protocol, m))
    out = {
        "cycles": cycles,
        "final_state": state,
        "late_cycles": int(late),
        "target_period_us": round(1e6 / rate, 1),
        "achieved_period": timing_summary(np.diff(starts)) if starts.size > 2 else {},
        "work_per_cycle": timing_summary(work) if work.size else {},
        "frames_per_cycle_sent": round(tx / cycles, 2),
        "frames_per_cycle_received": round((len(frames) - tx) / cycles, 2),
    }
    out.update(_bus_figures(frames, cycles, window, rate, lambda m: _cyclic(protocol, m)))
    return out


def _sent_by_driver(protocol: str, m: can.Message) -> bool:
    from hal.can import cia402 as co
    from hal.can import piper as pp

    if protocol == "piper":
        return m.arbitration_id in (pp.MOTION_CTRL_1_ID, pp.MOTION_CTRL_2_ID, *pp.JOINT_CTRL_IDS, pp.MOTOR_ENABLE_ID)
    service, node = co.classify(m.arbitration_id)
    return service in ("sync", "rpdo1", "nmt", "sdo_rx") or (service == "heartbeat" and node == 0x7F)


def _cyclic(protocol: str, m: can.Message) -> bool:
    """Sent once per driver cycle (vs. at a fixed rate of its own)."""
    from hal.can import cia402 as co
    from hal.can import piper as pp

    if protocol == "piper":  # the arm streams its feedback at its own rate
        return m.arbitration_id in (pp.MOTION_CTRL_2_ID, *pp.JOINT_CTRL_IDS)
    return co.classify(m.arbitration_id)[0] in ("sync", "rpdo1", "tpdo1")


def run(quick: bool = False) -> dict:
    duration = 0.6 if quick else 2.5
    report: dict = {
        "bus": "python-can virtual (one process), real-time driver and emulated arm (ideal joints), 6 axes",
        "bitrate_for_load": BITRATE,
        "duration_s_per_case": duration,
    }
    for protocol in ("cia402", "piper"):
        report[protocol] = {"pure_encode_decode_per_cycle": _pure_cycle_work(protocol, 500 if quick else 5000)}
        for rate in (250.0, 500.0):
            report[protocol][f"{int(rate)}hz"] = measure(protocol, rate, duration)
    return report
