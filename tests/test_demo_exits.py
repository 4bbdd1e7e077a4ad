"""``vservo demo`` ends cleanly however it ends: SIGINT (Ctrl-C: the whole process group, as a
terminal sends it) or SIGTERM at any moment stops every program, finishes the recording,
writes ``summary.json``, says what it left and exits 130; a hold (the target lost for a
while) shows in the events and the figures."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]


class Demo:
    """``vservo demo`` in its own session (process group), its output read line by line."""

    def __init__(self, run_dir: Path, *extra: str) -> None:
        self.run_dir = run_dir
        self.lines: list[str] = []
        # its own runtime folder: the demo announces itself there (hal.runtime.discovery), and
        # no other demo of this machine is found by the status below
        self.env = {**os.environ, "XDG_RUNTIME_DIR": str(run_dir.parent)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hal.tools.cli", "demo", "--camera", "analytic", "--scenario", "offset", "--run-dir", str(run_dir), "--timeout", "80", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True, env=self.env,
        )  # fmt: skip
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            if self.proc.poll() is not None:
                return bool(predicate())
            time.sleep(0.02)
        return bool(predicate())

    def line_with(self, text: str, timeout: float) -> bool:
        return self.wait_for(lambda: any(text in ln for ln in self.lines), timeout)

    def programs(self) -> dict[str, int]:
        """name -> pid of the demo's live children (``python [-P] -m hal.tools.cli NAME ...``)."""
        out = {}
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
                if int(fields[1]) != self.proc.pid:
                    continue
                argv = (stat.parent / "cmdline").read_bytes().split(b"\0")
            except (OSError, IndexError, ValueError):
                continue
            if b"hal.tools.cli" in argv[:-1]:
                out[argv[argv.index(b"hal.tools.cli") + 1].decode()] = int(stat.parent.name)
        return out

    def finish(self, timeout: float = 90) -> int:
        try:
            return self.proc.wait(timeout)
        finally:
            self._reader.join(5)

    def output(self) -> str:
        return "\n".join(self.lines)

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)


@pytest.fixture
def demo(tmp_path):
    made: list[Demo] = []

    def start(*extra: str) -> Demo:
        d = Demo(tmp_path / f"run{len(made)}", *extra)
        made.append(d)
        return d

    yield start
    for d in made:
        d.kill()


def _group_members(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            pids.append(int(stat.parent.name))
    return pids


def _check_interrupted(d: Demo, rc: int, signame: str, children: dict[str, int]) -> dict:
    out = d.output()
    assert rc == 130, out[-3000:]
    summary = json.loads((d.run_dir / "summary.json").read_text())
    assert summary["interrupted"] == signame and summary["converged"] is False, summary
    assert f"INTERRUPTED ({signame})" in out and "run directory:" in out and "summary.json" in out, out[-2000:]
    # every program the demo started is gone (they all share its process group)
    assert d.wait_for(lambda: not _group_members(d.proc.pid), 5), f"programs outlived the demo: {_group_members(d.proc.pid)}"
    assert set(children) <= set(summary["exit_codes"]), (summary["exit_codes"], children)
    for f in summary["figures"]:  # only figures that exist are listed
        assert Path(f).stat().st_size > 10_000
    if (d.run_dir / "messages.mcap").exists():
        from sim.experiments.replay import check

        _info, problems = check(d.run_dir)  # a complete recording: summary, footer, every message decodes
        assert problems == [], problems
    return summary


def test_ctrl_c_in_the_middle_of_a_run_stops_everything_and_leaves_a_complete_run(demo):
    d = demo()
    assert d.line_with("running", 60), d.output()
    children = d.programs()
    assert set(children) == {"hal", "vision", "controller"}, children
    assert any("robot 'demo', the HAL on tcp/127.0.0.1:" in ln for ln in d.lines), d.output()  # the demo says where it is
    # `vservo status` with no flags finds the running demo (its discovery file)
    status = subprocess.run([sys.executable, "-m", "hal.tools.cli", "status", "--json", "--wait", "1"], env=d.env,
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert status.returncode == 0, status.stderr
    report = json.loads(status.stdout)
    assert report["robot"] == "demo" and {"hal", "vision", "controller"} <= set(report["programs"]), report
    assert f"found the demo of pid {d.proc.pid}" in status.stderr
    os.killpg(d.proc.pid, signal.SIGINT)  # like Ctrl-C in a terminal: the demo and its programs
    summary = _check_interrupted(d, d.finish(), "SIGINT", children)
    assert not list((d.run_dir.parent / "vservo").glob("demo-*.json"))  # its discovery file went with it
    assert summary["clean_stop"] is True, summary["exit_codes"]  # each program stopped on its SIGINT
    assert summary["recording"]["messages"] > 100 and summary["recording"]["channels"]["/joints/state"] > 50
    assert len(summary["figures"]) == 2
    assert "messages.mcap" in d.output().split("run directory:")[-1]


@pytest.mark.parametrize("moment", ["teaching", "starting"])
def test_ctrl_c_early_still_writes_the_summary(demo, moment):
    d = demo()
    if moment == "teaching":  # the run directory is made as the signals are caught, before teaching
        assert d.wait_for(lambda: d.run_dir.is_dir(), 30), d.output()
    else:  # the goal is taught, the programs are starting
        assert d.line_with("goal taught", 60), d.output()
    children = d.programs()
    os.killpg(d.proc.pid, signal.SIGINT)
    summary = _check_interrupted(d, d.finish(), "SIGINT", children)
    if moment == "teaching":
        assert summary["exit_codes"] == {} and summary["figures"] == [] and not (d.run_dir / "messages.mcap").exists()


def test_sigterm_to_the_demo_alone_stops_its_programs_with_sigint(demo):
    d = demo()
    assert d.line_with("running", 60), d.output()
    children = d.programs()
    d.proc.send_signal(signal.SIGTERM)  # `kill PID`: only the demo gets it
    summary = _check_interrupted(d, d.finish(), "SIGTERM", children)
    assert summary["exit_codes"] == {"controller": 0, "vision": 0, "hal": 0} and summary["clean_stop"] is True


def test_a_hold_and_resume_shows_in_the_events_and_the_figures(demo):
    """Vision frozen for a second (SIGSTOP): the features go stale, the controller holds (its
    command ramps to zero) and resumes when they come back; the run still converges and the
    figures are drawn with the hold shaded (figures_error: KeyError: 'hold' before)."""
    d = demo("--json")
    assert d.line_with("running", 60), d.output()
    vision = d.programs()["vision"]
    time.sleep(1.5)
    os.kill(vision, signal.SIGSTOP)
    try:
        time.sleep(1.2)
    finally:
        os.kill(vision, signal.SIGCONT)
    rc = d.finish(120)
    out = d.output()
    summary = json.loads(out[out.index("{\n"):])  # --json: the summary follows the progress lines
    kinds = [e["kind"] for e in summary["events"]]
    assert "hold" in kinds and "resume" in kinds[kinds.index("hold"):], kinds
    assert rc == 0 and summary["converged"], out[-3000:]
    # one clock for the figures, the progress lines, the events and the convergence (issue 27:
    # the figures put the events at 3.7 and 11.7 s where the printout said 0 and 8 s)
    times = [e["run_time_s"] for e in summary["events"]]
    assert times == sorted(times) and 0 < times[0] and times[-1] <= summary["converged_at_s"] < summary["duration_s"], summary
    last_progress = max(float(m) for m in re.findall(r"^\[\s*([\d.]+) s\]", out, re.MULTILINE))
    assert abs(last_progress - summary["converged_at_s"]) < 2.0, (last_progress, summary["converged_at_s"])
    assert "figures_error" not in summary, summary["figures_error"]
    assert [Path(f).name for f in summary["figures"]] == ["demo_joints.png", "demo_errors.png"]
    for f in summary["figures"]:
        assert Path(f).stat().st_size > 10_000


def test_the_rendered_camera_demo_converges_with_the_dots_labelled_by_the_projection(demo):
    """``--camera rendered`` on the Quick start's scenario: vision acquires the target in the
    first rendered image by the simulated camera's projection of the dots (it used to label
    that image by itself, wrongly at times, and the stack then removed and re-inserted tasks
    in a loop), and the run converges, each task pushed once, none removed more than once."""
    from sim.gl import rendering_available

    os.environ.setdefault("MUJOCO_GL", "egl")
    ok, why = rendering_available()
    if not ok:
        pytest.skip(f"offscreen rendering unavailable: {why}")
    d = demo("--camera", "rendered", "--scenario", "joint-limits", "--timeout", "100", "--no-figures")
    rc = d.finish(150)
    summary = json.loads((d.run_dir / "summary.json").read_text())
    assert rc == 0 and summary["converged"] and summary["camera"] == "rendered", d.output()[-3000:]
    removals = [e.get("task") for e in summary["events"] if e["kind"] == "remove"]
    assert len(removals) == len(set(removals)) <= 1, f"tasks removed in a loop: {summary['events']}"
    pushed = [e.get("task") for e in summary["events"] if e["kind"] == "push"]
    assert pushed == ["centre", "alpha", "area", "third_order"], summary["events"]
    assert "labelled by the simulated camera's projection" in (d.run_dir / "vision.log").read_text()


#: a latched stop -> the demo has exited [s]: its poll (50 ms) and the HAL's status (10 Hz),
#: then stopping five programs one after the other (each at most its SIGINT grace, most at
#: once), the summary and no figures; the 150 s the demo used to wait is the failure
LATCH_EXIT_LIMIT_S = 30.0


@pytest.mark.hil
def test_the_can_demo_stops_as_soon_as_the_hal_latches_a_fault_and_says_why(demo):
    """The emulated drives stall under the running demo (`vservo emulate-arm` stopped for
    0.5 s, every program alive): the HAL's driver latches a fault (no feedback, heartbeat
    lost), and the demo stops then, exit 1, with the HAL's reason, instead of waiting out
    its timeout."""
    d = demo("--backend", "can", "--no-figures", "--timeout", "150")
    hal_log = d.run_dir / "hal.log"
    armed = lambda: hal_log.exists() and "-> armed" in hal_log.read_text(errors="replace")  # noqa: E731
    assert d.line_with("running", 120) and d.wait_for(armed, 30), d.output()[-3000:]
    emulator = d.programs()["emulate-arm"]
    os.kill(emulator, signal.SIGSTOP)  # that one process, by its pid
    time.sleep(0.5)
    os.kill(emulator, signal.SIGCONT)
    latched = lambda: "(fault): arm faulted: " in hal_log.read_text(errors="replace")  # noqa: E731
    assert d.wait_for(latched, 10), hal_log.read_text()[-2000:]
    t_latch = time.monotonic()
    rc = d.finish(LATCH_EXIT_LIMIT_S + 30)
    took = time.monotonic() - t_latch
    out = d.output()
    print(f"\nCAN demo: the drives stalled 0.5 s, the HAL latched, the demo exited {took:.1f} s later (status {rc})")
    assert rc == 1, out[-3000:]
    assert "vservo demo: the HAL latched a stop: arm faulted: " in out, out[-3000:]
    summary = json.loads((d.run_dir / "summary.json").read_text())
    assert summary["failure"].startswith("the HAL latched a stop: arm faulted: "), summary["failure"]
    assert "FAILED (the HAL latched a stop: arm faulted: " in out, out[-3000:]
    assert took < LATCH_EXIT_LIMIT_S, (took, out[-3000:])
    assert d.wait_for(lambda: not _group_members(d.proc.pid), 5), f"programs outlived the demo: {_group_members(d.proc.pid)}"
