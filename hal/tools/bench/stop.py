"""``vservo bench stop``: the time from a loss to the arm at rest, for each kind of loss.

Each run starts ``vservo hal`` (the simulated UR5e, analytic camera), ``vservo vision`` and
``vservo controller --request-arm`` as separate processes on loopback, with every timeout at
its default (:mod:`hal.runtime.staleness`); the arm servos from an offset start to the goal.
When it moves at a servo speed that a stop within the goal can brake from (the braking time
``max_i (|q̇_i| - rest) / a_max_i`` falls under :data:`BRAKING_BAND` [s] on the way to the
goal), the run does one of :data:`LOSSES` to a program and measures, from the HAL's joint
state as a watcher receives it:

- ``time_to_rest_s``: from the loss to the first joint state with every speed under the
  recovery rule's rest speed (and the following ones too, for :data:`STILL_FOR` [s]); for
  ``hal_freeze`` from the end of the freeze (nothing is published during it);
- ``travel_rad``: the largest joint displacement from the last state before the loss to rest;
- ``braking_s``: the braking time at the loss, so ``time_to_rest_s - braking_s`` is what the
  detection and the loops took;
- ``largest_step_rad``: the largest joint displacement between two consecutive joint states
  from the loss to rest (a jump in the published state);
- ``hal_stopped``: whether the HAL's status showed a stop after the loss (every HAL freeze
  must be one).

Losses: ``controller_kill`` (SIGKILL: its liveliness token goes with its session),
``controller_freeze`` (SIGSTOP: only the command timeout can see it), ``vision_kill``,
``vision_freeze``, ``hal_freeze`` (SIGSTOP for :data:`HAL_FREEZE_S`, then SIGCONT). The
partition of the controller's link is measured in the netns layer (``tests/test_netns.py``).
Target: every run at rest within :data:`hal.runtime.staleness.STOP_TIME_GOAL` (``ratios``:
the worst run over the goal, target 1).
"""

from __future__ import annotations

import signal
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hal.logic import RecoveryRule
from hal.runtime.keys import Keys
from hal.runtime.staleness import STOP_TIME_GOAL
from hal.tools.bench import timing_summary

#: the goal and the start of every run (UR5e) [rad]
Q_GOAL = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
Q_START = Q_GOAL + np.array([0.3, 0.15, -0.25, 0.2, -0.15, 0.8])
#: the loss happens when the braking time falls into this band [s], on the way to the goal
#: (UR5e: 0.1-0.18 rad/s on a base joint, 0.14-0.29 rad/s on a wrist joint)
BRAKING_BAND = (0.02, 0.045)
#: the kinds of loss, in the order a run of every one takes them
LOSSES = ("controller_kill", "controller_freeze", "vision_kill", "vision_freeze", "hal_freeze")
#: how long the HAL is frozen in ``hal_freeze`` [s]
HAL_FREEZE_S = 0.3
#: at rest = every speed under this [rad/s] (the recovery rule's)
REST_SPEED = RecoveryRule.rest_speed
#: at rest means still at rest this long after [s]
STILL_FOR = 0.2


@dataclass(frozen=True)
class StopRun:
    """One loss and what followed (see the module docstring); times [s], angles [rad]."""

    loss: str
    speed_at_loss: float
    braking_s: float
    time_to_rest_s: float
    travel_rad: float
    largest_step_rad: float
    hal_stopped: bool
    hal_stop_reason: str
    controller_reason: str

    def line(self) -> str:
        return (f"{self.loss}: at rest {self.time_to_rest_s:.3f} s after the loss (braking {self.braking_s:.3f} s from {self.speed_at_loss:.3f} rad/s), "
                f"travel {self.travel_rad * 1e3:.1f} mrad, largest state step {self.largest_step_rad * 1e3:.1f} mrad; "
                f"HAL {'stopped: ' + self.hal_stop_reason if self.hal_stopped else 'stayed armed'}; controller: {self.controller_reason or '-'}")  # fmt: skip


def braking_time(velocities, a_max) -> float:
    """max_i (|q̇_i| - rest) / a_max_i [s]: how long braking at a_max [rad/s²] from
    ``velocities`` [rad/s] to rest takes."""
    return float(np.max(np.clip(np.abs(np.asarray(velocities, float)) - REST_SPEED, 0.0, None) / np.asarray(a_max, float)))


def in_braking_band(peaked: list[bool], tb: float) -> bool:
    """Is the braking time ``tb`` [s] within :data:`BRAKING_BAND` after it was above it
    (``peaked``, a one-item list updated here: the arm slowing down towards the goal)?"""
    lo, hi = BRAKING_BAND
    peaked[0] = peaked[0] or tb > hi
    return peaked[0] and lo <= tb <= hi


class StopStack:
    """hal + vision + controller on loopback for one run, and a watcher of their messages."""

    def __init__(self, work_dir: Path, desired: Path, robot: str) -> None:
        import zenoh

        from hal.robot import RobotModel
        from hal.runtime.config import make_config
        from hal.runtime.processes import Program, Watcher, free_tcp_port

        self.a_max = RobotModel.load("ur5e").a_max

        self.keys = k = Keys(robot)
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        common = ["--robot", robot]
        self.programs: dict[str, Program] = {}
        self.session = None
        try:
            self.programs["hal"] = Program("hal", ["hal", "--camera", "analytic", "--q-start", *map(str, Q_START), "--listen", endpoint, *common], work_dir)
            self.session = zenoh.open(make_config(connect=[endpoint]))
            self.watch = Watcher(self.session, [k.joint_state, k.hal_status, k.controller_status])
            self._wait(lambda: self.watch.latest(k.hal_status) is not None, 30, "the HAL's status")
            self.programs["vision"] = Program("vision", ["vision", "--desired", str(desired), "--connect", endpoint, *common], work_dir)
            self.programs["controller"] = Program("controller", ["controller", "--desired", str(desired), "--gain", "1.0", "--request-arm", "--connect", endpoint, *common], work_dir)
        except BaseException:
            self.close()
            raise

    def _wait(self, predicate, timeout: float, what: str) -> None:
        if not self.watch.wait_for(predicate, timeout):
            logs = "\n".join(f"--- {p.name}\n{p.log_tail()}" for p in self.programs.values())
            raise RuntimeError(f"bench stop: no {what} within {timeout:g} s\n{logs}")

    def braking_time(self, velocities: np.ndarray) -> float:
        return braking_time(velocities, self.a_max)

    def wait_for_band(self, timeout: float = 60.0) -> None:
        """Until the gate is armed and the arm, after its fastest, brakes within :data:`BRAKING_BAND`."""
        k = self.keys
        peaked = [False]

        def in_band() -> bool:
            status, state = self.watch.latest(k.hal_status), self.watch.latest(k.joint_state)
            if status is None or state is None or status.gate != "armed":
                return False
            return in_braking_band(peaked, self.braking_time(state.velocities))

        self._wait(in_band, timeout, "motion braking within {:g}-{:g} s".format(*BRAKING_BAND))

    def close(self) -> None:
        for p in reversed(list(self.programs.values())):
            p.signal(signal.SIGCONT)
            if p.alive():
                p.stop()
        if self.session is not None:
            self.watch.close()
            self.session.close()


def _do_loss(stack: StopStack, loss: str) -> float:
    """Cause ``loss``; returns the time [s, monotonic] the measurement runs from."""
    program, _, how = loss.partition("_")
    proc = stack.programs[program]
    if how == "kill":
        t = time.monotonic()
        proc.kill()
        return t
    proc.signal(signal.SIGSTOP)
    if program != "hal":
        return time.monotonic()
    time.sleep(HAL_FREEZE_S)
    t = time.monotonic()
    proc.signal(signal.SIGCONT)
    return t


def measure_stop(loss: str, work_dir: Path, desired: Path, robot: str = "benchstop") -> StopRun:
    """One run of ``loss`` (:data:`LOSSES`) on a fresh stack in ``work_dir``."""
    if loss not in LOSSES:
        raise ValueError(f"unknown loss {loss!r}; known: {', '.join(LOSSES)}")
    stack = StopStack(work_dir, desired, robot)
    try:
        k = stack.keys
        stack.wait_for_band()
        before = stack.watch.latest(k.joint_state)
        t_loss = time.monotonic()
        t_from = _do_loss(stack, loss)
        states: list = []

        def settled() -> bool:
            states[:] = stack.watch.since(k.joint_state, t_loss)
            rest = [i for i, (_rx, m) in enumerate(states) if np.abs(m.velocities).max() < REST_SPEED and _rx >= t_from]
            if not rest:
                return False
            first = rest[0]
            after = states[first:]
            return after[-1][0] - after[0][0] >= STILL_FOR and all(np.abs(m.velocities).max() < REST_SPEED for _rx, m in after)

        stack._wait(settled, 10.0, "rest after the loss")
        first = next(i for i, (rx, m) in enumerate(states) if rx >= t_from and np.abs(m.velocities).max() < REST_SPEED)
        rx_rest, at_rest = states[first]
        trail = [before.positions] + [m.positions for _rx, m in states[: first + 1]]
        steps = np.abs(np.diff(np.array(trail), axis=0)).max(axis=1)
        stopped = [m for _rx, m in stack.watch.since(k.hal_status, t_loss) if m.gate != "armed"]
        ctl = stack.watch.since(k.controller_status, t_loss)
        ctl_reason = next((m.reason for _rx, m in ctl if m.mode == "stopping"), "")
        return StopRun(
            loss, float(np.abs(before.velocities).max()), stack.braking_time(before.velocities), rx_rest - t_from,
            float(np.abs(at_rest.positions - before.positions).max()), float(steps.max()), bool(stopped),
            stopped[0].stop_reason if stopped else "", ctl_reason,
        )  # fmt: skip
    finally:
        stack.close()


def teach(work_dir: Path) -> Path:
    """The desired-features file of :data:`Q_GOAL` in ``work_dir``."""
    from sim.experiments.demo import teach_goal

    teach_goal(Q_GOAL, "analytic", work_dir)
    return work_dir / "desired.json"


def run(quick: bool = False, runs: int | None = None, losses: tuple[str, ...] = LOSSES) -> dict:
    """``runs`` runs (default 5, 3 with ``quick``) of each loss; per loss the time to rest and
    the travel as timing summaries (µs), every run's line, and the worst time over the goal."""
    n = runs or (3 if quick else 5)
    work = Path(tempfile.mkdtemp(prefix="vservo-bench-stop-"))
    desired = teach(work)
    out: dict = {"goal_s": STOP_TIME_GOAL, "braking_band_s": list(BRAKING_BAND), "runs": {}, "ratios": {}, "targets": {}}
    for loss in losses:
        results = []
        for i in range(n):
            run_dir = work / f"{loss}-{i}"
            run_dir.mkdir()
            results.append(measure_stop(loss, run_dir, desired))
        times = [r.time_to_rest_s for r in results]
        out[loss] = {
            "time_to_rest": timing_summary(times),
            "detection": timing_summary([r.time_to_rest_s - r.braking_s for r in results]),
            "travel_mrad": [round(r.travel_rad * 1e3, 2) for r in results],
            "largest_step_mrad": [round(r.largest_step_rad * 1e3, 2) for r in results],
            "hal_stopped": [r.hal_stopped for r in results],
        }
        out["runs"][loss] = [asdict(r) for r in results]
        out["ratios"][f"{loss}_worst_over_goal"] = max(times) / STOP_TIME_GOAL
        out["targets"][f"ratios.{loss}_worst_over_goal"] = 1.0
    return out
