"""One owner per arm, across processes (issue 13): the HAL, vision and real controllers over
Zenoh on loopback, and a probe session that tries to take the arm or move it.

- kill -9 of the owner with another controller alive: the owner's own token goes, the arm
  is at rest quickly (not after the command timeout);
- the probe: another id's arm requests and a flood of its commands, wildcard keys and
  tokens, absurd but finite feature sets and joint states: 0 takeovers, 0 motions;
- a deliberate handover (``--takeover``) does take the arm, and is logged.
"""

from __future__ import annotations

import re
import signal
import time

import numpy as np
import pytest
import zenoh

from controller.messages import ControllerStatus
from hal.messages import ArmRequest, HalStatus, JointStateMsg, JointVelocityCommand
from hal.runtime.health import NodeHealth
from hal.runtime.config import make_config
from hal.runtime.keys import Keys
from vision.messages import FeatureSetMsg

from loopback_cell import Q_GOAL, Q_START, LoopbackCell, cells

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]


class Cell(LoopbackCell):
    """hal + vision + controllers on loopback, and a watcher session."""

    def __init__(self, tmp_path, desired, robot: str, q_start) -> None:
        super().__init__(tmp_path, desired, robot, q_start, watch_keys=[Keys(robot).health("hal")])

    def gate(self):
        found = [m for _rx, m in self.watch.since(self.keys.hal_status, time.monotonic() - 1.0) if isinstance(m, HalStatus)]
        return found[-1] if found else None

    def real_states(self, since):
        """The HAL's joint states since ``since`` (a forged one at 50 rad is not the HAL's)."""
        msgs = self.watch.since(self.keys.joint_state, since)  # the watcher also gets what was put on vservo/**
        return [m for _rx, m in msgs if isinstance(m, JointStateMsg) and np.abs(m.positions).max() < 10]

    def speed(self):
        states = self.real_states(time.monotonic() - 2.0)
        return 0.0 if not states else float(np.abs(states[-1].velocities).max())

    def controller_id(self, name, timeout=40):
        """The session id of controller ``name`` (from its log line)."""
        path = self.programs[name].log_path
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = re.search(r"INFO controller ([0-9a-f]+): liveliness token", path.read_text(errors="replace"))
            if found:
                return found.group(1)
            time.sleep(0.1)
        raise AssertionError(self.programs[name].log_tail())


@pytest.fixture
def cell(tmp_path, desired_file):
    with cells(Cell, tmp_path, desired_file) as make:
        yield make


def test_kill9_of_the_owner_with_another_controller_alive_stops_the_arm_at_once(cell):
    c = cell("own-kill", Q_START)
    owner = c.controller("owner", "--request-arm")
    c.controller("idle")  # alive, never asks to arm
    idle_id = c.controller_id("idle")
    owner_id = c.controller_id("owner")
    assert c.watch.wait_for(lambda: c.gate().gate == "armed" and c.speed() > 0.03, 60), c.logs()
    time.sleep(0.5)
    v_kill = c.speed()
    t_kill = time.monotonic()
    owner.proc.send_signal(signal.SIGKILL)
    assert c.watch.wait_for(lambda: c.speed() < 1e-3 and c.gate().gate == "disarmed", 5.0), c.logs()
    at_rest = [m for m in c.real_states(t_kill) if np.abs(m.velocities).max() < 1e-3]
    rx_rest = next(rx for rx, m in c.watch.since(c.keys.joint_state, t_kill) if m is at_rest[0])
    t_rest = rx_rest - t_kill
    gate = c.gate()
    print(f"kill -9 of the owner at {v_kill:.3f} rad/s with controller {idle_id} alive: at rest after {t_rest:.3f} s ({gate.stop_reason or gate.last_stop})")
    assert "liveliness token" in gate.last_stop and owner_id in gate.last_stop, gate  # its own token, not the command timeout
    assert t_rest < 0.2  # target 0.1 s; generous for a loaded machine (the command timeout alone is 0.2 s)
    # the idle controller is alive but never got the arm
    time.sleep(1.0)
    assert c.gate().gate == "disarmed" and c.gate().controller_id == owner_id and c.speed() < 1e-3


def test_probe_other_ids_floods_wildcards_and_absurd_inputs_take_nothing_and_move_nothing(cell):
    c = cell("own-probe", Q_GOAL)  # at the goal: the owner holds the arm still, any motion is the probe's
    c.controller("owner", "--request-arm")
    owner_id = c.controller_id("owner")
    k = c.keys
    assert c.watch.wait_for(lambda: c.gate().gate == "armed" and c.gate().controller_id == owner_id, 60), c.logs()
    time.sleep(1.0)
    t0 = time.monotonic()
    h0 = [m for _rx, m in c.watch.since(k.health("hal"), 0) if isinstance(m, NodeHealth)][-1]
    probe = zenoh.open(make_config(connect=[c.endpoint]))
    tokens = []
    try:
        # 1. another id with a token of its own: arm requests and a flood of commands, as fast as it can
        tokens.append(probe.liveliness().declare_token(k.instance_alive("controller", "intruder")))
        # 2. wildcard tokens and keys: they name nobody
        tokens += [probe.liveliness().declare_token(x) for x in ("vservo/**", f"{k.root}/alive/controller/*", f"{k.root}/alive/**")]
        time.sleep(0.3)
        fast = JointVelocityCommand(1, 0.0, "intruder", np.full(6, 0.9)).encode()
        wild_cmd = JointVelocityCommand(1, 0.0, "*", np.full(6, 0.9)).encode()
        ask = ArmRequest(1, 0.0, "intruder").encode()
        wild_ask = ArmRequest(1, 0.0, "wildcard").encode()
        sent, t_flood = 0, time.monotonic()
        while time.monotonic() - t_flood < 2.0:
            for _ in range(100):
                probe.put(k.command, fast)
            probe.put(k.arm_request, ask)
            for key in ("vservo/**", f"{k.root}/controller/*", f"{k.root}/*/arm"):
                probe.put(key, wild_ask)
                probe.put(key, wild_cmd)
            sent += 100
        rate = sent / (time.monotonic() - t_flood)
        # 3. absurd but finite inputs: feature sets marked valid with s = 1000, and with depths
        #    of a kilometre; joint states at 50 rad (interleaved with the real ones)
        good_fs = FeatureSetMsg(1, 0.0, 1, 0.0, True, "", np.array([0.0, 0.0, 0.3, 0.45, 0.1, 0.1]), np.eye(6), np.zeros((4, 2)), np.full(4, 0.45))
        absurd = [
            FeatureSetMsg(1, 0.0, 1, 0.0, True, "", np.full(6, 1000.0), np.eye(6) * 1000, np.zeros((4, 2)), np.full(4, 0.45)),
            FeatureSetMsg(2, 0.0, 2, 0.0, True, "", good_fs.s, good_fs.L, good_fs.uv, np.full(4, 1000.0)),
        ]
        for i in range(200):
            # the joint state first: a feature set's arrival starts a controller cycle, which
            # then reads the latest joint state
            probe.put(k.joint_state, JointStateMsg(i, 0.0, np.full(6, 50.0), np.zeros(6)).encode())
            probe.put(k.features, absurd[i % 2].encode())
            time.sleep(0.005)
        time.sleep(0.5)
    finally:
        for tok in tokens:
            tok.undeclare()
        probe.close()
    statuses = [m for _rx, m in c.watch.since(k.hal_status, t0) if isinstance(m, HalStatus)]
    owners = {s.controller_id for s in statuses}
    takeovers = len(owners - {owner_id}) + (statuses[-1].arm_count - statuses[0].arm_count)
    states = c.real_states(t0)
    motion = max(float(np.abs(m.velocities).max()) for m in states)
    drift = float(np.abs(states[-1].positions - states[0].positions).max())
    last = c.gate()
    h1 = [m for _rx, m in c.watch.since(k.health("hal"), t0) if isinstance(m, NodeHealth)][-1]
    print(f"probe: {rate:.0f} commands/s from another id, wildcards, absurd inputs: {takeovers} takeover(s), "
          f"largest speed {motion:.2e} rad/s, drift {drift:.2e} rad; HAL counted {last.foreign_commands} foreign commands, "
          f"{last.refused_requests} refused requests, {h1.dropped - h0.dropped} drops; gate {last.gate}")  # fmt: skip
    assert rate > 2000, rate
    assert takeovers == 0 and owners == {owner_id}
    assert motion < 0.01 and drift < 2e-3, (motion, drift)
    assert all(s.gate == "armed" for s in statuses), [s.stop_reason for s in statuses if s.gate != "armed"]  # the flood never starved the owner
    assert last.foreign_commands > 1000 and last.refused_requests >= 1
    assert h1.dropped - h0.dropped >= 3  # the wildcard puts, counted and dropped
    ctl_reasons = {m.reason for _rx, m in c.watch.since(k.controller_status, t0) if isinstance(m, ControllerStatus)}
    assert any("invalid_features" in r for r in ctl_reasons) and any("invalid joint state" in r for r in ctl_reasons), ctl_reasons


def test_a_deliberate_takeover_takes_the_arm_and_is_logged(cell, tmp_path):
    c = cell("own-takeover", Q_START)
    c.controller("first", "--request-arm")
    first = c.controller_id("first")
    assert c.watch.wait_for(lambda: c.gate().gate == "armed" and c.gate().controller_id == first, 60), c.logs()
    c.controller("polite", "--request-arm")  # asks, is refused while the owner lives
    polite = c.controller_id("polite")
    assert c.watch.wait_for(lambda: c.gate().refused_requests >= 2, 20), c.logs()
    assert c.gate().controller_id == first
    c.controller("second", "--takeover")
    second = c.controller_id("second")
    assert c.watch.wait_for(lambda: c.gate().controller_id == second and c.gate().gate == "armed", 30), c.logs()
    log = (tmp_path / "hal.log").read_text()
    assert f"(takeover): takeover from controller {first} by {second}" in log
    assert f"arm request from {polite} refused: the arm is owned by controller {first}" in log
    assert c.watch.wait_for(lambda: c.speed() > 0.01, 30), c.logs()
