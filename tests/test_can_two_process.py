"""The CAN arm driver and the emulated arm in two processes on the shared virtual bus
(``vservo can-bus`` + ``vservo emulate-arm --interface remote``): no vcan needed.

The driver runs here (real-time clock, 100 Hz, the relaxed supervision deadlines of a bus
through other processes, :data:`hal.can.driver.RELAXED_SUPERVISION`); the emulator is a
separate ``vservo emulate-arm --control`` process, whose joints are ideal (``--kinematic``:
the physics is not what is tested, and it keeps a loaded 2-core machine in time), driven
by fault-drill commands on its standard input.  Every fault test measures, on the
emulator's own joints, the time from the injection to the driver's fault and the travel
after the injection, bounds it by ``|v| (detection + 0.1 s) + v^2 / (2 a_max) + 0.02``, and
checks that the fault latches until ``reset()``.  ``-s`` prints the figures.
"""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from hal.arm.errors import ArmFault, LifecycleError
from hal.arm.interface import LifecycleState
from hal.robot import RobotModel

pytestmark = pytest.mark.hil

RATE = 100.0
CLI = [sys.executable, "-m", "hal.tools.cli"]
DIRECTIONS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
Q_HOME = RobotModel.load("ur5e").q_home
#: the detection time every fault must beat, relaxed supervision on a loaded machine [s]
DETECTION_LIMIT = 1.0


class Program:
    """A subprocess whose output lines are read by a thread (never blocks the test)."""

    def __init__(self, args: list[str], stdin: bool = False) -> None:
        self.proc = subprocess.Popen(CLI + args, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: queue.Queue[str] = queue.Queue()
        self.log: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.log.append(line)
            self.lines.put(line)

    def wait_line(self, predicate, timeout: float = 30.0) -> str:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.proc.poll() is not None and self.lines.empty():
                    break
                continue
            if predicate(line):
                return line
        raise AssertionError(f"no expected line within {timeout} s; output:\n{''.join(self.log[-30:])}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


class Emulator(Program):
    """``vservo emulate-arm --control`` on the bus ``url``."""

    def __init__(self, url: str, protocol: str) -> None:
        super().__init__(["emulate-arm", "--can-protocol", protocol, "--can-interface", "remote", "--can-channel", url, "--kinematic",
                          "--q-start", *map(str, Q_HOME), "--rate", str(RATE), "--status", "0", "--control"], stdin=True)
        self.wait_line(lambda line: line.startswith("# emulated"))

    def command(self, line: str) -> dict:
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        # the answer is one JSON line; after the bus dies, the emulator's python-can notifier
        # thread prints a traceback on the same pipe, which may run into that line
        line = self.wait_line(lambda text: '{"ok"' in text, timeout=10.0)
        answer = json.loads(line[line.index('{"ok"'):])
        assert answer["ok"], answer
        return answer

    def state(self) -> dict:
        return self.command("state")


def start_bus() -> tuple[Program, str]:
    bus = Program(["can-bus", "--port", "0"])
    first = bus.wait_line(lambda line: line.startswith("# vservo can-bus"))
    return bus, first.split()[3]


@pytest.fixture(scope="module")
def bus_url():
    bus, url = start_bus()
    yield url
    bus.stop()


def make_arm(url: str, protocol: str):
    from hal.can.driver import CanArm, relaxed_supervision

    return CanArm("ur5e", protocol=protocol, interface="remote", channel=url, clock="realtime", rate=RATE,
                  **relaxed_supervision(protocol))


@pytest.fixture(params=["cia402", "piper"])
def pair(request, bus_url):
    emulator = Emulator(bus_url, request.param)
    arm = make_arm(bus_url, request.param)
    yield request.param, arm, emulator
    arm.shutdown()
    emulator.stop()


def keep_writing(arm, cmd, duration: float, until=None) -> float:
    """Write ``cmd`` every 10 ms while ACTIVE for ``duration`` [s] or until ``until()``;
    the time [s, monotonic] ``until`` held (inf: never)."""
    t_end = time.monotonic() + duration
    while time.monotonic() < t_end:
        if until is not None and until():
            return time.monotonic()
        if arm.state is LifecycleState.ACTIVE:
            try:
                arm.write(cmd)
            except (LifecycleError, ArmFault):
                pass  # faulted between the check and the write (write() reports the fault)
        time.sleep(0.01)
    return np.inf


def start_moving(arm, emulator, fraction: float = 0.15) -> np.ndarray:
    if arm.state is LifecycleState.UNCONFIGURED:
        arm.configure()
    arm.activate()
    cmd = DIRECTIONS * fraction * arm.limits.v_max
    keep_writing(arm, cmd, 0.6)
    assert arm.state is LifecycleState.ACTIVE, arm.fault
    v = np.array(emulator.state()["v"])
    assert np.all(np.abs(v) > 0.5 * np.abs(cmd)), (v, cmd)
    return cmd


def wait_at_rest(emulator, timeout: float = 3.0) -> dict:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        state = emulator.state()
        if np.all(np.abs(state["v"]) < 1e-3):
            return state
        time.sleep(0.05)
    raise AssertionError(f"the emulated arm did not come to rest: {state}")


# ------------------------------------------------------------------ bring-up and motion
def test_bringup_motion_and_stop_across_processes(pair):
    protocol, arm, emulator = pair
    arm.configure()
    np.testing.assert_allclose(arm.read().positions, Q_HOME, atol=1e-3)
    arm.activate()
    cmd = DIRECTIONS * 0.1 * arm.limits.v_max
    q0 = np.array(emulator.state()["q"])
    t0 = time.monotonic()
    keep_writing(arm, cmd, 1.0)
    elapsed = time.monotonic() - t0
    state = emulator.state()
    moved = np.array(state["q"]) - q0
    assert arm.state is LifecycleState.ACTIVE, arm.fault
    assert np.all(np.sign(moved) == np.sign(cmd)), moved
    np.testing.assert_allclose(moved, cmd * elapsed, rtol=0.4, atol=0.02)
    np.testing.assert_allclose(arm.read().positions, state["q"], atol=0.05)
    if protocol == "cia402":
        assert state["states"] == ["operation enabled"] * 6
    arm.stop()
    wait_at_rest(emulator)
    assert arm.diagnostics()["bad_frames"] == 0
    print(f"\n{protocol} two processes: moved {np.abs(moved).max():.3f} rad in {elapsed:.2f} s, "
          f"{arm.counters.extra['late_cycles']} late cycles of {arm.counters.extra['cycles']}")


# ------------------------------------------------------------------ faults
#: kind -> (emulator command to inject, command to end it or None, text in the fault), the
#: faults both protocols' emulators inject alike
SHARED_FAULTS = {
    "missing feedback": ("drop 2 on", "drop 2 off", "no feedback"),
    "frozen feedback": ("freeze 2 on", "freeze 2 off", "stalled feedback"),
    "extended-id spoof": ("spoof 2 on", "spoof 2 off", "extended"),
    "fd frame": ("fd 2 on", "fd 2 off", "FD"),
}
#: protocol -> kind -> (inject, end or None, text in the fault)
FAULTS = {
    "cia402": {
        "emcy": ("emcy 2 0x2310", None, "0x2310"),
        "empty emcy": ("empty-emcy 2", None, "empty EMCY"),
        "heartbeat loss": ("heartbeat 2 off", "heartbeat 2 on", "heartbeat"),
        **SHARED_FAULTS,
        "bus-off": ("bus-off", None, "bus-off"),
    },
    "piper": {
        "status loss": ("heartbeat 0 off", "heartbeat 0 on", "heartbeat"),
        **SHARED_FAULTS,
        "joint error": ("joint-error 2", None, "arm status"),
    },
}
CASES = [pytest.param(p, kind, id=f"{p}-{kind.replace(' ', '-')}") for p, kinds in FAULTS.items() for kind in kinds]


@pytest.mark.parametrize("protocol, kind", CASES)
def test_fault_across_processes_stops_the_arm_and_latches(protocol, kind, bus_url):
    inject, clear, text = FAULTS[protocol][kind]
    emulator = Emulator(bus_url, protocol)
    arm = make_arm(bus_url, protocol)
    try:
        cmd = start_moving(arm, emulator)
        q0 = np.array(emulator.state()["q"])
        t_inject = time.monotonic()
        emulator.command(inject)
        t_fault = keep_writing(arm, cmd, DETECTION_LIMIT + 1.0, until=lambda: arm.state is LifecycleState.FAULTED)
        detection = t_fault - t_inject
        assert arm.state is LifecycleState.FAULTED, f"{kind}: not detected ({arm.diagnostics()})"
        assert text in str(arm.fault), arm.fault
        rest = wait_at_rest(emulator)
        travel = np.abs(np.array(rest["q"]) - q0)
        v = np.abs(cmd)
        bound = v * (detection + 0.1) + v**2 / (2 * arm.limits.a_max) + 0.02
        print(f"\n{protocol:6} {kind:18} detected in {detection * 1e3:6.0f} ms, travel after the injection "
              f"max {travel.max():.4f} rad (bound {bound.max():.4f}): {arm.fault.reason[:90]}")
        assert detection < DETECTION_LIMIT, detection
        assert np.all(travel <= bound), (travel, bound)
        with pytest.raises(LifecycleError):
            arm.write(cmd)
        # latched: nothing moves by itself, even once the cause is gone
        if clear is not None:
            emulator.command(clear)
        time.sleep(0.3)
        assert arm.state is LifecycleState.FAULTED
        still = wait_at_rest(emulator)
        np.testing.assert_allclose(still["q"], rest["q"], atol=2e-3)
        if clear is not None or kind in ("emcy", "empty emcy", "bus-off", "joint error"):
            if kind == "joint error":
                return  # the PiPER reports the joint's error until it is power-cycled
            arm.reset()
            arm.activate()
            keep_writing(arm, cmd, 0.4)
            assert arm.state is LifecycleState.ACTIVE, arm.fault
    finally:
        arm.shutdown()
        emulator.stop()


def test_bus_server_killed_latches_and_the_drives_stop_on_their_own():
    """The bus disappears (the can-bus process killed): the driver faults, and the
    drives, without SYNC / RPDO / master heartbeat, stop on their own (RPDO deadline):
    the emulator's real-time thread goes on checking the deadlines on the wall clock
    although its bus reader died."""
    bus, url = start_bus()
    emulator = Emulator(url, "cia402")
    arm = make_arm(url, "cia402")
    try:
        cmd = start_moving(arm, emulator)
        t0 = time.monotonic()
        bus.proc.kill()
        t_fault = keep_writing(arm, cmd, 3.0, until=lambda: arm.state is LifecycleState.FAULTED)
        assert arm.state is LifecycleState.FAULTED
        rest = wait_at_rest(emulator)
        assert rest["states"] == ["fault"] * 6  # RPDO deadline / consumer heartbeat: fault reaction
        print(f"\nbus lost: driver fault in {(t_fault - t0) * 1e3:.0f} ms ({arm.fault.reason[:80]})")
    finally:
        arm.shutdown()
        emulator.stop()
        bus.stop()


def test_drives_stop_on_their_own_when_the_driver_process_dies(bus_url):
    emulator = Emulator(bus_url, "cia402")
    code = (
        "import time, os\n"
        "from hal.can.driver import CanArm, relaxed_supervision\n"
        f"arm = CanArm('ur5e', interface='remote', channel={bus_url!r}, rate={RATE}, **relaxed_supervision('cia402'))\n"
        "arm.configure(); arm.activate()\n"
        "for _ in range(50):\n"
        "    arm.write(0.1 * arm.limits.v_max); time.sleep(0.01)\n"
        "print('moving', flush=True)\n"
        "os._exit(0)\n"  # dies without stop or shutdown
    )
    try:
        driver = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
        assert driver.returncode == 0 and "moving" in driver.stdout, driver.stdout + driver.stderr
        rest = wait_at_rest(emulator)
        assert rest["states"] == ["fault"] * 6
    finally:
        emulator.stop()
