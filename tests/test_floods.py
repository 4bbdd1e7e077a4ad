"""The probe's floods against the running programs (issue 26): the HAL, vision and a real
controller over Zenoh on loopback, the flood from a process of its own
(tests/flood_probe.py), the measures taken by the test's own session.

- the adaptive flood (each command of the owner answered with 64 fresh controller ids,
  about 6,400 messages/s): 0 stops of the armed owner, the strangers dropped and counted.
  ``VSERVO_FLOOD_SECONDS`` sets its length (15 s by default; the issue's figure is 60 s:
  ``VSERVO_FLOOD_SECONDS=60 python -m pytest tests/test_floods.py -k adaptive -s``);
- 10 MB messages on every key the HAL subscribes (command, arm request, takeover): no gap
  of the HAL's joint state longer than those of the same test without them plus one
  period, no stop, each refused on its length alone, and the HAL's log stays small.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hal.messages import HalStatus
from hal.runtime.health import NodeHealth
from test_ownership import Q_START, cell  # noqa: F401 - the cell fixture (desired_file is in conftest.py)

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

FLOOD_SECONDS = float(os.environ.get("VSERVO_FLOOD_SECONDS", "15"))
PROBE = Path(__file__).with_name("flood_probe.py")
#: [s] the HAL's control period (its default rate, 100 Hz)
PERIOD = 0.01


def _probe(c, mode: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(PROBE), mode, "--connect", c.endpoint, "--robot", c.keys.robot, *args], stdout=subprocess.PIPE, text=True)


def _result(probe: subprocess.Popen, timeout: float) -> dict:
    try:
        out, _ = probe.communicate(timeout=timeout)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait(5)
    assert probe.returncode == 0, out
    return json.loads(out.strip().splitlines()[-1])


def _armed_owner(c, name="owner"):
    c.controller(name, "--request-arm")
    owner = c.controller_id(name)
    assert c.watch.wait_for(lambda: (g := c.gate()) is not None and g.gate == "armed" and g.controller_id == owner, 60), c.logs()
    return owner


def _statuses(c, since: float) -> list[HalStatus]:
    return [m for _rx, m in c.watch.since(c.keys.hal_status, since) if isinstance(m, HalStatus)]


def _hal_drops(c) -> dict[str, int]:
    found = [m for _rx, m in c.watch.since(c.keys.health("hal"), 0) if isinstance(m, NodeHealth)]
    return json.loads(found[-1].drops_json)


def _stops(statuses: list[HalStatus], before: HalStatus) -> list[str]:
    """The stops seen in ``statuses``: a gate not armed, or a stop, arming or resume counted
    since ``before``."""
    last = statuses[-1]
    seen = [f"gate {s.gate}: {s.stop_reason}" for s in statuses if s.gate != "armed"]
    if (last.last_stop, last.arm_count, last.resumes) != (before.last_stop, before.arm_count, before.resumes):
        seen.append(f"last stop {last.last_stop!r}, armings {before.arm_count} -> {last.arm_count}, resumes {before.resumes} -> {last.resumes}")
    return seen


def test_the_adaptive_flood_of_fresh_ids_never_stops_the_armed_owner(cell):  # noqa: F811 - the fixture
    c = cell("flood-adaptive", Q_START)
    owner = _armed_owner(c)
    time.sleep(1.0)
    before, drops0 = c.gate(), _hal_drops(c)
    t0 = time.monotonic()
    flood = _result(_probe(c, "adaptive", "--seconds", str(FLOOD_SECONDS)), FLOOD_SECONDS + 60)
    time.sleep(1.0)  # a stop at the flood's end is seen too
    statuses = _statuses(c, t0)
    drops = {k: v - drops0.get(k, 0) for k, v in _hal_drops(c).items()}
    stops = _stops(statuses, before)
    last = statuses[-1]
    print(f"adaptive flood: {flood['sent']} commands of fresh ids in {flood['seconds']:.1f} s ({flood['rate']:.0f}/s, "
          f"{flood['answered']} owner commands answered): {len(stops)} stop(s); the HAL dropped {drops}, "
          f"counted {last.foreign_commands - before.foreign_commands} foreign commands; owner {last.controller_id} {last.gate}")  # fmt: skip
    # the flood is the probe's: most owner commands answered by 64 fresh ids each (6,400/s at
    # 100 Hz), and the HAL got it all: each command of a fresh id counted, as foreign (drained
    # from a stranger's slot), evicted (lost with its slot) or over the strangers' budget
    foreign = last.foreign_commands - before.foreign_commands
    assert flood["answered"] >= 0.3 * 100 * FLOOD_SECONDS, flood
    assert foreign + drops.get("evicted", 0) + drops.get("rate_key", 0) >= 0.9 * flood["sent"], (flood, drops, foreign)
    assert not stops, stops
    assert last.controller_id == owner and last.gate == "armed"
    assert drops.get("rate_key", 0) > 0 and drops.get("rate_sender", 0) == 0, drops  # the strangers over their budget; the owner never
    status = subprocess.run([sys.executable, "-m", "hal.tools.cli", "status", "--json", "--connect", c.endpoint, "--robot", c.keys.robot],
                            capture_output=True, text=True, timeout=60)  # fmt: skip
    assert json.loads(status.stdout)["programs"]["hal"]["drops"]["rate_key"] >= drops["rate_key"], status.stdout + status.stderr


def _gaps(c, t_from: float, t_to: float) -> np.ndarray:
    """[s] the gaps between the HAL's joint states received from ``t_from`` to ``t_to``."""
    rx = [t for t, _m in c.watch.since(c.keys.joint_state, t_from) if t <= t_to]
    return np.diff(rx)


def test_ten_megabyte_messages_on_every_key_of_the_hal_leave_its_loop_on_time(cell, tmp_path):  # noqa: F811 - the fixture
    """The rule: the longest gap between two joint states received while the 10 MB messages
    come is at most the longest of as long a time just before or after them (the host's own
    jitter, measured in this test) plus one control period. Up to 3 attempts, for a stated
    reason: on a shared host one other process's burst can fall in the window of the
    messages alone; the fault this guards against (the loop stopped 0.15-0.43 s by each
    message) fails every attempt."""
    c = cell("flood-oversize", Q_START)
    _armed_owner(c)
    window, rate = 5.0, 6.0
    log_path = tmp_path / "hal.log"
    time.sleep(1.0)
    before, drops0, log0 = c.gate(), _hal_drops(c), log_path.stat().st_size
    t_start = time.monotonic()
    attempts, sent = [], 0
    for _ in range(3):
        t0 = time.monotonic()
        time.sleep(window)
        t1 = time.monotonic()
        probe = _result(_probe(c, "oversize", "--seconds", str(window), "--rate", str(rate)), window + 60)
        t2 = time.monotonic()
        time.sleep(window)
        t3 = time.monotonic()
        assert all(n >= window * rate / 3 - 1 for n in probe["sent"].values()), probe  # every key, a few times
        sent += sum(probe["sent"].values())
        quiet, loud = max(_gaps(c, t0, t1).max(), _gaps(c, t2, t3).max()), _gaps(c, t1, t2)
        attempts.append((loud.max(), np.percentile(loud, 99), quiet))
        if loud.max() <= quiet + PERIOD:
            break
    time.sleep(1.5)  # the HAL's next health message counts the last ones
    drops = {k: v - drops0.get(k, 0) for k, v in _hal_drops(c).items()}
    stops = _stops(_statuses(c, t_start), before)
    grown = log_path.stat().st_size - log0
    print(f"10 MB messages: {sent} of {probe['bytes']} bytes on {sorted(probe['sent'])}; joint-state gaps, "
          + "; ".join(f"attempt {i + 1}: with them max {m * 1e3:.1f} ms (p99 {p * 1e3:.1f}), without max {q * 1e3:.1f} ms" for i, (m, p, q) in enumerate(attempts))
          + f"; {len(stops)} stop(s); HAL drops {drops}; its log grew {grown} bytes")  # fmt: skip
    assert drops.get("oversize", 0) == sent, drops  # every one refused on its length alone
    assert attempts[-1][0] <= attempts[-1][2] + PERIOD, attempts
    assert not stops, stops
    assert grown < 16_384, grown
