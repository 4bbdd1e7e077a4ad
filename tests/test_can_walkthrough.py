"""docs/can.md's walk-through on a loaded machine: its four commands (``vservo can-bus``,
``vservo emulate-arm``, ``vservo hal --backend can``, ``vservo can-monitor``), taken from the
document's code block and run as written but for the bus's port (a free one: another run on
this machine may hold the documented 54701), each in its own process, while two CPU burners
(``yes > /dev/null``, started and killed by this module) keep both cores busy.

- the walk-through holds :data:`HOLD_S` with no fault: the HAL's arm stays enabled (its
  relaxed supervision, no extra ``--backend-arg``), every program stops cleanly on Ctrl-C;
- the emulated drives keep their SYNC deadline: each SYNC is handled (the drives sample and
  answer) within :data:`SYNC_P99_BOUND_S` at the 99th percentile of every status window and
  within :data:`SYNC_MAX_BOUND_S` at worst, measured by the emulator from the bus's own
  stamp (`vservo can-bus` stamps each frame at reception) to its handling with the drives'
  lock held.  The bound needs the priority the emulator's threads take (``--priority auto``:
  SCHED_FIFO, root or CAP_SYS_NICE); without it the test is skipped, saying so.

``-s`` prints the figures.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from docs_commands import ROOT, command_lines, words

pytestmark = [pytest.mark.hil, pytest.mark.multiproc, pytest.mark.slow]

#: how long the walk-through runs once every program is up [s] (the fault it had: within 10 s)
HOLD_S = 20.0
#: the emulator's status lines of the first this many seconds are bring-up (SDO, NMT), not cycles
BRING_UP_S = 3.0
#: a SYNC answered within one period of the walk-through's 100 Hz driver (--can-rate 100):
#: the 99th percentile of each 1 s status window [s]
SYNC_P99_BOUND_S = 0.010
#: the worst SYNC handling: half the relaxed missing-feedback limit (10 cycles of 10 ms) [s]
SYNC_MAX_BOUND_S = 0.050
#: a program's first line, by which it is up (the HAL: once its arm is enabled)
READY = {"can-bus": "# vservo can-bus:", "emulate-arm": "# emulated", "hal": "vservo.hal INFO recovery rule", "can-monitor": ""}
_LATENESS = re.compile(r"SYNC late \[ms\] median ([-\d.]+) p99 ([-\d.]+) max ([-\d.]+) \(n (\d+)\)")


def walkthrough_commands() -> list[list[str]]:
    """The argv (after ``vservo``) of docs/can.md's four commands, in the document's order."""
    commands = [words(text) for _n, text, inline in command_lines(ROOT / "docs/can.md") if not inline]
    names = [c[0] if c else None for c in commands]
    start = names.index("can-bus")
    block = commands[start : start + 4]
    assert [c[0] for c in block] == ["can-bus", "emulate-arm", "hal", "can-monitor"], block
    return block


def on_port(argv: list[str], port: int) -> list[str]:
    """``argv`` with the documented bus (port 54701) moved to ``port``."""
    moved = [a.replace(":54701/", f":{port}/") for a in argv]
    return [*moved, "--port", str(port)] if argv[0] == "can-bus" else moved


@pytest.fixture(scope="module")
def burners():
    """Two CPU burners (``yes > /dev/null``), killed by their pids at the end."""
    procs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(2)]
    yield procs
    for p in procs:
        p.kill()
        p.wait(5)


class Started:
    def __init__(self, name: str, argv: list[str], folder: Path) -> None:
        self.name = name
        self.log = folder / f"{name}.log"
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen([str(Path(sys.executable).with_name("vservo")), *argv], stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"{self.name} exited with {self.proc.returncode}:\n{self.text()[-2000:]}")
            if READY[self.name] in self.text():
                return
            time.sleep(0.1)
        raise AssertionError(f"{self.name} not up within {timeout} s:\n{self.text()[-2000:]}")

    def interrupt(self) -> int | None:
        """Ctrl-C (SIGINT to its process group); its exit status, None if it had to be killed."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)
        try:
            return self.proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
            return None


@pytest.fixture(scope="module")
def walkthrough(burners, tmp_path_factory):
    """The four commands run under the burners: {name: Started}, the exit codes after Ctrl-C,
    and the HAL's log during the hold."""
    from hal.runtime.processes import free_tcp_port

    folder = tmp_path_factory.mktemp("can-walkthrough")
    port = free_tcp_port()
    programs: list[Started] = []
    try:
        for argv in walkthrough_commands():
            program = Started(argv[0], on_port(argv, port), folder)
            programs.append(program)
            program.wait_ready()
        time.sleep(HOLD_S)
        alive = {p.name: p.proc.poll() is None for p in programs}
        hal_during = programs[2].text()
    finally:
        codes = {p.name: p.interrupt() for p in reversed(programs)}
    return {"programs": {p.name: p for p in programs}, "alive": alive, "codes": codes, "hal": hal_during}


def test_the_walkthrough_runs_without_a_fault_on_a_loaded_machine(walkthrough):
    hal = walkthrough["hal"]
    assert "arm fault" not in hal and "latched" not in hal, hal[-3000:]
    assert "CAN supervision relaxed" in hal, hal[-2000:]
    assert all(walkthrough["alive"].values()), walkthrough["alive"]
    assert walkthrough["codes"] == {"can-monitor": 0, "hal": 0, "emulate-arm": 0, "can-bus": 0}, walkthrough["codes"]
    monitor = walkthrough["programs"]["can-monitor"].text()
    assert "Traceback" not in monitor, monitor[-2000:]


def test_the_emulated_drives_keep_their_sync_deadline_on_a_loaded_machine(walkthrough):
    emulator = walkthrough["programs"]["emulate-arm"].text()
    if "SCHED_FIFO" not in emulator:
        pytest.skip(f"the emulator's threads could not take SCHED_FIFO (not root, no CAP_SYS_NICE): {emulator[-300:]}")
    windows = np.array([[float(x) for x in m.groups()] for m in _LATENESS.finditer(emulator)])
    windows = windows[int(BRING_UP_S):]  # one status line a second
    assert len(windows) >= HOLD_S - BRING_UP_S - 2, emulator[-2000:]
    median, p99, worst = np.median(windows[:, 0]), windows[:, 1].max(), windows[:, 2].max()
    print(f"\nSYNC handling late, 2 burners, {int(windows[:, 3].sum())} SYNCs: median {median:.1f} ms, "
          f"p99 (worst 1 s window) {p99:.1f} ms, max {worst:.1f} ms")
    assert p99 <= SYNC_P99_BOUND_S * 1e3, windows
    assert worst <= SYNC_MAX_BOUND_S * 1e3, windows
