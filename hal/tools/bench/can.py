"""``vservo bench can``: the CAN arm driver's cyclic exchange for six axes.

For each protocol (CiA 402 CSV, PiPER) at 250 and 500 Hz, the real-time driver runs
against a real-time emulated arm (ideal joints: the physics is not what is measured) on
python-can's ``virtual`` bus (supervision deadlines loosened as for every in-process
real-time pair, see sim.can_emulator.setup); every frame is recorded on the emulated arm's
side.  Everything shares one process (and its interpreter lock) with the emulated arm.

- achieved period: median / p99 of the intervals between cycle starts [µs];
- the driver's work per cycle, split (medians [µs]):
  ``driver_work_per_cycle``: its own work, the wall time of the cycle's non-waiting parts
  without the send: command (watchdog, ramp and guard), encode, decode of the feedback,
  supervision (the issue-15 target);
  ``bus_send_per_cycle``: the send of the cycle's frames (on the virtual bus: a Message per
  receiver, its queue, the receiving thread's wake-up; on SocketCAN a system call per frame);
  ``work_per_cycle``: the two together (the figure before issue 15's item 7);
  ``driver_cpu_per_cycle``: the cycle thread's CPU time (``time.thread_time``), which also
  counts the system calls of its waits for the feedback;
  ``driver_reader_cpu_per_cycle_us``: the driver's bus reader thread (python-can's notifier,
  ``canopen``'s dispatch, the queue to the cycle thread): the receive side, a mean;
  ``rest_of_process_cpu_per_cycle_us``: the emulated arm's threads and the main thread;
- ``bare_send``: the bare python-can baseline, measured in the same run on the same bus
  while the pair runs: a cycle's frames (as many, as long) sent with ``bus.send`` one by
  one, against the driver's ``CanLink.send_many`` of the same frames; ``ratios``:
  the driver's work per cycle over one bare send of its frames;
- the protocol's pure encode + decode of one cycle (``time_calls``) [µs];
- frames per cycle (sent, received) and bits per cycle on a real bus: exact stuffed
  length of the recorded frames, and the unstuffed / worst-case stuffing bounds;
- bus load at 1 Mbit/s, and the highest cycle rate at 100 % and at a sane 70 % load;
- the round trip of one frame and of a burst of 7 (a CiA 402 cycle's) through each bus
  that links processes without vcan (:func:`round_trip`): python-can's in-process
  ``virtual`` bus, and its ``remote`` interface through ``vservo can-bus`` (the relay) and
  through python-can-remote's own server.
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
        feedback = [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in (co.tpdo1_frame(i, 1000 * i, 10) for i in range(1, 7))]
    else:
        proto.driver_enabled[:] = True
        proto.status = pp.PiperStatus(1, 0, 1, 0, 0, 0, 0)
        proto._update_enabled()
        feedback = [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in pp.joint_feedback_frames(np.zeros(6))]
        feedback += [can.Message(arbitration_id=a, data=d, is_extended_id=False) for a, d in (pp.high_speed_frame(j, 0.1, 0.2) for j in range(1, 7))]
    command = CycleCommand(Intent.RUN, v, 0.004)
    clock = [0.0]

    def one_cycle() -> None:
        clock[0] += 0.004
        proto.encode(command, clock[0])
        for m in feedback:
            proto.decode(m, clock[0])

    return timing_summary(time_calls(one_cycle, n))


class _Recorder(can.Listener):
    """Every frame on the bus, seen from the emulated arm's side: what it receives (the
    driver's frames) and what it sends (wrapped), without a third bus instance (a sniffer
    on python-can's virtual bus would cost the driver one more copy per frame sent)."""

    def __init__(self, emulator) -> None:
        self.frames: list[can.Message] = []
        self.recording = False
        send = emulator.send

        def recorded_send(arbitration_id: int, data: bytes) -> None:
            if self.recording:
                self.frames.append(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
            send(arbitration_id, data)

        emulator.send = recorded_send
        emulator.network.notifier.add_listener(self)  # the network is connected already

    def on_message_received(self, msg: can.Message) -> None:
        if self.recording:
            self.frames.append(msg)

    def stop(self) -> None:
        pass


#: an id neither the emulated arms nor the driver use (CiA 301 "other" range, no node):
#: the bare baseline's frames are ignored by both ends
BARE_SEND_ID = 0x7E6


def _thread_cpu(threads) -> float:
    """CPU time [s] the ``threads`` used so far (Linux per-thread clocks)."""
    return sum(time.clock_gettime(time.pthread_getcpuclockid(t.ident)) for t in threads if t.ident is not None)


def _bare_send(link, frames: list[tuple[int, bytes]], n: int) -> dict:
    """One cycle's ``frames`` sent ``n`` times each way on the driver's own bus, 2 ms apart,
    alternately: ``bus.send`` of a new Message per frame (bare python-can) and the driver's
    ``link.send_many`` (wall time [µs]); their ratio."""
    bare, driver = [], []
    Message = can.Message
    send = link.bus.send
    for _ in range(n):
        t0 = time.perf_counter()
        for arbitration_id, data in frames:
            send(Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        t1 = time.perf_counter()
        link.send_many(frames)
        driver.append(time.perf_counter() - t1)
        bare.append(t1 - t0)
        time.sleep(0.002)
    out = {"frames": len(frames), "bus_send": timing_summary(bare), "driver_send_many": timing_summary(driver)}
    out["bare_over_driver_send"] = round(out["bus_send"]["median_us"] / out["driver_send_many"]["median_us"], 2)
    return out


def measure(protocol: str, rate: float, duration: float, bare_sends: int = 300) -> dict:
    """Run the real-time pair for ``duration`` [s] at ``rate`` [Hz]; the figures (see the
    module docstring), with ``bare_sends`` bare python-can sends of a cycle's frames."""
    import threading

    from sim.can_emulator.setup import REALTIME_IN_PROCESS_SUPERVISION, EmulatedCanSetup

    from hal.robot import RobotModel

    # ideal joints at the home pose (inside the limits the driver and the PiPER enforce); the
    # stall check loosened like the pair's other deadlines: an emulated arm whose physics
    # thread is held off a few cycles on a loaded machine repeats its position
    pair = EmulatedCanSetup(protocol, robot=None, clock="realtime", rate=rate, q_initial=RobotModel.load("ur5e").q_home,
                            driver_options={"stall_cycles": REALTIME_IN_PROCESS_SUPERVISION["stale_limit"]})
    recorder = _Recorder(pair.emulator)
    try:
        arm = pair.arm
        arm.configure()
        arm.activate()
        readers = [t for t in getattr(arm.link.network.notifier, "_readers", []) if isinstance(t, threading.Thread)]
        cycle_thread = [arm._thread]
        cmd = np.full(arm.n, 0.05)
        cycles0 = arm.counters.extra["cycles"]
        late0 = arm.counters.extra["late_cycles"]
        recorder.recording = True  # bring-up traffic is not cyclic
        cpu_process0, cpu_reader0, cpu_cycle0 = time.process_time(), _thread_cpu(readers), _thread_cpu(cycle_thread)
        t0 = time.monotonic()
        while time.monotonic() - t0 < duration:
            if arm.state.value == "active":
                arm.write(cmd)  # a fault (e.g. feedback late on a loaded machine) is reported
            time.sleep(0.01)
        recorder.recording = False
        cycles = arm.counters.extra["cycles"] - cycles0
        process_cpu = time.process_time() - cpu_process0
        reader_cpu = _thread_cpu(readers) - cpu_reader0
        cycle_cpu = _thread_cpu(cycle_thread) - cpu_cycle0  # (also between cycles: the loop's sleeps)
        frames = list(recorder.frames)
        window = time.monotonic() - t0
        starts = np.array(arm.cycle_starts)[-cycles:]
        work = np.array(arm.cycle_times)[-cycles:]
        send = np.array(arm.cycle_send_times)[-cycles:]
        cpu = np.array(arm.cycle_cpu_times)[-cycles:]
        state = arm.state.value if arm.fault is None else f"{arm.state.value}: {arm.fault}"
        late = arm.counters.extra["late_cycles"] - late0
        sent_frames = [m for m in frames if _sent_by_driver(protocol, m)]
        per_cycle = max(1, round(len(sent_frames) / max(cycles, 1)))
        bare = _bare_send(arm.link, [(BARE_SEND_ID, bytes(m.data)) for m in sent_frames[:per_cycle]], bare_sends)
        arm.stop()
    finally:
        pair.close()
    cycles = max(int(cycles), 1)
    tx = len(sent_frames)
    out = {
        "cycles": cycles,
        "final_state": state,
        "late_cycles": int(late),
        "target_period_us": round(1e6 / rate, 1),
        "achieved_period": timing_summary(np.diff(starts)) if starts.size > 2 else {},
        "driver_work_per_cycle": timing_summary(work - send) if work.size else {},
        "bus_send_per_cycle": timing_summary(send) if send.size else {},
        "work_per_cycle": timing_summary(work) if work.size else {},
        "driver_cpu_per_cycle": timing_summary(cpu) if cpu.size else {},
        "driver_cycle_thread_cpu_per_cycle_us": round(cycle_cpu / cycles * 1e6, 1),
        "driver_reader_cpu_per_cycle_us": round(reader_cpu / cycles * 1e6, 1) if readers else None,
        "rest_of_process_cpu_per_cycle_us": round((process_cpu - cycle_cpu - reader_cpu) / cycles * 1e6, 1),
        "bare_send": bare,
        "frames_per_cycle_sent": round(tx / cycles, 2),
        "frames_per_cycle_received": round((len(frames) - tx) / cycles, 2),
    }
    if work.size:
        out["ratios"] = {"driver_work_over_bare_send": round(out["driver_work_per_cycle"]["median_us"]
                                                              / bare["bus_send"]["median_us"], 2)}
    out.update(_bus_figures(frames, cycles, window, rate, lambda m: _cyclic(protocol, m)))
    return out


_ECHO = """
import sys, can
from hal.can.bus import open_bus
bus = open_bus(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)
print("ready", flush=True)
while True:
    m = bus.recv(1.0)
    if m is None:
        continue
    if m.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data, is_extended_id=False))
bus.shutdown()
"""


def _round_trips(send_bus: can.BusABC, n: int, burst: int) -> np.ndarray:
    """[s] ``n`` times: send ``burst`` frames, receive the ``burst`` echoes."""
    out = []
    frames = [can.Message(arbitration_id=0x100 + 2 * k, data=bytes(8), is_extended_id=False) for k in range(burst)]
    for _ in range(n):
        t0 = time.perf_counter()
        for m in frames:
            send_bus.send(m)
        for _ in frames:
            if send_bus.recv(1.0) is None:
                break
        out.append(time.perf_counter() - t0)
        time.sleep(0.002)
    return np.array(out)


def round_trip(n: int = 300) -> dict:
    """One frame's (and a CiA 402 cycle's 7 frames') round trip [µs] through each bus that
    connects a driver and an emulated arm without vcan: python-can's in-process ``virtual``
    bus (a thread echoes), and python-can's ``remote`` interface across three processes (this
    one, the bus server, an echo process) through the vservo relay and through
    python-can-remote's own server."""
    import subprocess
    import sys
    import threading

    from hal.can.bus import open_bus
    from hal.runtime.processes import python_module

    report: dict = {}
    # in-process virtual bus: an echo thread
    a, b = can.Bus(interface="virtual", channel="vservo-bench-rt"), can.Bus(interface="virtual", channel="vservo-bench-rt")
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            m = b.recv(0.05)
            if m is not None:
                b.send(can.Message(arbitration_id=m.arbitration_id + 1, data=m.data, is_extended_id=False))

    thread = threading.Thread(target=echo, daemon=True)
    thread.start()
    try:
        report["virtual_in_process"] = {f"burst_{k}": timing_summary(_round_trips(a, n, k)) for k in (1, 7)}
    finally:
        stop.set()
        thread.join()
        a.shutdown()
        b.shutdown()
    for server in ("vservo", "python-can-remote"):
        bus_proc = subprocess.Popen([*python_module("hal.tools.cli"), "can-bus", "--port", "0", "--server", server],
                                    stdout=subprocess.PIPE, text=True)
        echo_proc = None
        try:
            url = bus_proc.stdout.readline().split()[3]
            echo_proc = subprocess.Popen([sys.executable, "-c", _ECHO, "remote", url], stdout=subprocess.PIPE, text=True)
            echo_proc.stdout.readline()
            client = open_bus("remote", url)
            try:
                report[f"remote_{server.replace('-', '_')}_3_processes"] = {
                    f"burst_{k}": timing_summary(_round_trips(client, n, k)) for k in (1, 7)
                }
                client.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))
                echo_proc.wait(timeout=5)
            finally:
                client.shutdown()
        finally:
            for proc in (echo_proc, bus_proc):
                if proc is not None and proc.poll() is None:
                    proc.terminate()
                    proc.wait(timeout=5)
    return report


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
        "round_trip_us": round_trip(100 if quick else 300),
        # issue 15: the driver's own work per cycle (command + feedback handling, the bus's
        # send apart), six CiA 402 axes at 500 Hz [µs, median]
        "targets": {"cia402.500hz.driver_work_per_cycle": 150.0},
    }
    for protocol in ("cia402", "piper"):
        report[protocol] = {"pure_encode_decode_per_cycle": _pure_cycle_work(protocol, 500 if quick else 5000)}
        for rate in (250.0, 500.0):
            report[protocol][f"{int(rate)}hz"] = measure(protocol, rate, duration)
    return report
