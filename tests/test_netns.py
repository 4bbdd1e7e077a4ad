"""Across machines, for real: the HAL, vision and the controller in three Linux network
namespaces joined by veth links and a bridge (a fourth namespace, where a router runs when
there is one). Every address exists only inside the namespaces this test creates and
removes. Skipped, with the reason, where root or ``ip netns`` are missing.

Cases: (a) peer to peer; (b) through ``vservo router``; (c) 20 ± 5 ms of added delay on the
controller's link (a userspace TCP relay: this kernel has no netem); (d) a partition of the
controller's link mid-motion (its veth down): the arm at rest within 0.1 s, no motion until
the recovery rule resumes it after the link heals; (e) mutual TLS with certificates for
these hosts. The demo's "offset" scenario must converge in (a), (b), (c), (e).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from netns_helpers import Topology, netns_available, read_rows, sh

from hal.robot import RobotModel
from hal.runtime.staleness import COMMAND_PERIODS, stale_after, stop_time_bound
from hal.tools.bench.stop import REST_SPEED, braking_time, in_braking_band

_OK, _WHY = netns_available()
pytestmark = [pytest.mark.netns, pytest.mark.slow, pytest.mark.skipif(not _OK, reason=f"netns layer skipped: {_WHY}")]

HELPERS = str(Path(__file__).with_name("netns_helpers.py"))
PORT = 7447
#: a loopback endpoint of the HAL inside its own namespace, for the recorder (never cut)
MONITOR_PORT = 7448
CONVERGE_TIMEOUT = 90.0
TOLERANCE = 2e-3
_subnets = iter(range(40, 250))


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    from sim.experiments.demo import teach_goal
    from sim.experiments.scenario import DEMO_SCENARIOS

    sc = DEMO_SCENARIOS["offset"]
    d = tmp_path_factory.mktemp("goal")
    teach_goal(np.array(sc.q_goal), "analytic", d)
    return d / "desired.json", sc.q_start


class Deployment:
    """The programs of one case, each in its namespace, and a recorder."""

    def __init__(self, tmp: Path, topo: Topology, robot: str) -> None:
        from hal.runtime.processes import Program

        self.Program = Program
        self.tmp, self.topo, self.robot = tmp, topo, robot
        self.programs: dict[str, object] = {}
        self.others: list[subprocess.Popen] = []
        self.row_files: list[Path] = []

    def start(self, name: str, host: str, argv: list[str]):
        p = self.Program(name, [*argv, "--robot", self.robot], self.tmp, prefix=self.topo.prefix(host))
        self.programs[name] = p
        return p

    def helper(self, host: str, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"helper-{args[0]}-{len(self.others)}.log", "wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen([*self.topo.prefix(host), sys.executable, HELPERS, *args], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
        self.others.append(p)
        return p

    def record(self, host: str, endpoint: str, tls: Path | None = None) -> None:
        path = self.tmp / f"record-{host}-{len(self.row_files)}.jsonl"
        self.row_files.append(path)
        self.helper(host, "record", str(path), endpoint, self.robot, *([str(tls)] if tls else []))

    def rows(self, key: str, since: float = 0.0) -> list[dict]:
        rows = [r for path in self.row_files for r in read_rows(path) if r["key"] == key and r["t"] >= since]
        return sorted(rows, key=lambda r: r["t"])

    def wait(self, predicate, timeout: float, poll: float = 0.1) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            dead = [n for n, p in self.programs.items() if not p.alive()]
            if dead:
                raise AssertionError(f"exited early: {dead}\n{self.logs()}")
            time.sleep(poll)
        return bool(predicate())

    def converged(self) -> bool:
        ctl = self.rows("ctl")
        ok = [r for r in ctl if r["mode"] == "converged" and 0 <= r["err"] < TOLERANCE]
        return bool(ok) and ok[-1]["t"] - ok[0]["t"] >= 0.5 and ctl[-1]["mode"] == "converged"

    def speed(self) -> float:
        states = self.rows("state", time.monotonic() - 2.0)
        return 0.0 if not states else float(np.abs(states[-1]["v"]).max())

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{p.log_tail(12)}" for n, p in self.programs.items())

    def close(self) -> dict:
        codes = {n: p.stop() for n, p in reversed(list(self.programs.items()))}
        for p in self.others:
            p.terminate()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
        return codes


@pytest.fixture
def deploy(tmp_path):
    made: list[tuple[Topology, Deployment]] = []

    def make(tag: str):
        topo = Topology(tag, next(_subnets))
        dep = Deployment(tmp_path, topo, f"ns{tag}")
        made.append((topo, dep))
        return topo, dep

    yield make
    for topo, dep in made:
        try:
            dep.close()
        finally:
            topo.close()
    leftover = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(topo.ns[n] in leftover for topo, _ in made for n in topo.ns), leftover


def _peer_to_peer(topo: Topology, dep: Deployment, desired: Path, q_start, tls: Path | None = None) -> None:
    scheme = "tls" if tls else "tcp"
    sec = ["--tls", str(tls)] if tls else ["--insecure"]
    hal, vis = topo.addr("hal"), topo.addr("vision")

    def ident(name):
        return ["--tls", str(tls), "--identity", name] if tls else ["--insecure"]

    dep.start("hal", "hal", ["hal", "--camera", "analytic", "--q-start", *map(str, q_start),
                             "--listen", f"{scheme}/{hal}:{PORT}", "--listen", f"{scheme}/127.0.0.1:{MONITOR_PORT}", *sec])  # fmt: skip
    dep.record("hal", f"{scheme}/127.0.0.1:{MONITOR_PORT}", tls)
    assert dep.wait(lambda: dep.rows("hal"), 60), dep.logs()
    dep.start("vision", "vision", ["vision", "--desired", str(desired), "--connect", f"{scheme}/{hal}:{PORT}", "--listen", f"{scheme}/{vis}:{PORT}", *ident("vision")])
    connect = ["--connect", f"{scheme}/{hal}:{PORT}", "--connect", f"{scheme}/{vis}:{PORT}"]
    # peers do not relay for each other: the controller's status is read on its own host
    ctl_listen = ["--listen", f"{scheme}/127.0.0.1:{MONITOR_PORT}"]
    dep.start("controller", "controller", ["controller", "--desired", str(desired), "--request-arm", "--gain", "1.0", *connect, *ctl_listen, *ident("controller")])
    dep.record("controller", f"{scheme}/127.0.0.1:{MONITOR_PORT}", tls)


def _through_router(topo: Topology, dep: Deployment, desired: Path, q_start, controller_endpoint: str | None = None) -> None:
    router = f"tcp/{topo.addr('net')}:{PORT}"
    dep.start("router", "net", ["router", "--listen", router, "--insecure"])
    client = ["--mode", "client", "--connect", router]
    dep.record("net", router)
    dep.start("hal", "hal", ["hal", "--camera", "analytic", "--q-start", *map(str, q_start), *client])
    assert dep.wait(lambda: dep.rows("hal"), 60), dep.logs()
    dep.start("vision", "vision", ["vision", "--desired", str(desired), *client])
    ctl_client = ["--mode", "client", "--connect", controller_endpoint or router]
    dep.start("controller", "controller", ["controller", "--desired", str(desired), "--request-arm", "--gain", "1.0", *ctl_client])


def _assert_converges(dep: Deployment, label: str) -> float:
    t0 = time.monotonic()
    ok = dep.wait(dep.converged, CONVERGE_TIMEOUT)
    last = dep.rows("ctl")[-1:] or [{}]
    assert ok, f"{label}: no convergence in {CONVERGE_TIMEOUT:.0f} s, last {last}\n{dep.logs()}"
    took = time.monotonic() - t0
    print(f"{label}: converged, ‖s−s*‖ {last[0].get('err'):.2e}, {took:.1f} s after the controller started")
    codes = dep.close()
    assert all(c == 0 for c in codes.values()), (codes, dep.logs())
    return took


def test_a_peer_to_peer_across_namespaces(deploy, scenario):
    desired, q_start = scenario
    topo, dep = deploy("a")
    _peer_to_peer(topo, dep, desired, q_start)
    _assert_converges(dep, "(a) peer to peer")


def test_b_through_a_vservo_router(deploy, scenario):
    desired, q_start = scenario
    topo, dep = deploy("b")
    _through_router(topo, dep, desired, q_start)
    _assert_converges(dep, "(b) through vservo router")


def test_c_20ms_of_delay_on_the_controllers_link_still_converges(deploy, scenario):
    """Retried once, in a fresh deployment, for one stated reason only: in 2 of 4 full-suite
    runs of stop 31 (0 of 12 alone) the full method removed α right after pushing
    third_order (the stop trigger's look-ahead on the pushed task's raw velocity) and the
    target left the image; the closing note of issue 22 reports it.  Any other failure, and
    that one twice, fails the test."""
    desired, q_start = scenario
    for attempt, tag in enumerate(("c", "c2")):
        topo, dep = deploy(tag)
        relay_port = 17447 + attempt
        dep.helper("controller", "relay", f"127.0.0.1:{relay_port}", f"{topo.addr('net')}:{PORT}", "20", "5")
        time.sleep(1.0)
        _through_router(topo, dep, desired, q_start, controller_endpoint=f"tcp/127.0.0.1:{relay_port}")
        assert dep.wait(lambda: dep.speed() > 0.01, 60), dep.logs()
        # the controller's only link to the router is the relay's (nothing bypasses the delay)
        ss = subprocess.run([*topo.prefix("controller"), "ss", "-tnpH"], capture_output=True, text=True).stdout
        ctl_pid = dep.programs["controller"].pid
        direct = [line for line in ss.splitlines() if f"{topo.addr('net')}:{PORT}" in line and f"pid={ctl_pid}," in line]
        assert not direct, ss
        assert any(f"127.0.0.1:{relay_port}" in line and f"pid={ctl_pid}," in line for line in ss.splitlines()), ss
        try:
            _assert_converges(dep, "(c) 20 ± 5 ms on the controller's link")
            return
        except AssertionError as exc:
            lost_after_removal = "event remove" in str(exc) and "out_of_image" in str(exc)
            if attempt or not lost_after_removal:
                raise
            print(f"(c) retried once: the target was lost after a removal (see the docstring)\n{str(exc)[:400]}")
            dep.close()


def test_d_partition_of_the_controllers_link_stops_the_arm_and_only_the_recovery_rule_moves_it_again(deploy, scenario):
    desired, q_start = scenario
    topo, dep = deploy("d")
    _peer_to_peer(topo, dep, desired, q_start)
    a_max, peaked = RobotModel.load("ur5e").a_max, [False]

    def in_band() -> bool:  # slowing down towards the goal, at a speed a stop in 0.1 s can brake from
        states = dep.rows("state", time.monotonic() - 1.0)
        return bool(states) and in_braking_band(peaked, braking_time(states[-1]["v"], a_max))

    assert dep.wait(in_band, 60, poll=0.05), dep.logs()
    v_cut = dep.speed()
    tb_cut = braking_time(dep.rows("state", time.monotonic() - 1.0)[-1]["v"], a_max)
    t_down = time.monotonic()
    topo.link("controller", up=False)
    time.sleep(3.0)
    t_up = time.monotonic()
    topo.link("controller", up=True)
    states = dep.rows("state", t_down)
    rest = next((r for r in states if np.abs(r["v"]).max() < REST_SPEED), None)
    assert rest is not None, f"never at rest during the partition\n{dep.logs()}"
    t_rest = rest["t"] - t_down
    during = [r for r in states if rest["t"] + 0.1 <= r["t"] <= t_up]
    assert during and max(np.abs(r["v"]).max() for r in during) < 1e-3  # it stays at rest
    stops = [r for r in dep.rows("hal", t_down) if r["gate"] != "armed"]
    assert stops and "no command" in stops[0]["last_stop"], stops[:1]
    assert dep.wait(lambda: any(r["resumes"] >= 1 and r["gate"] == "armed" for r in dep.rows("hal", t_up)), 30), dep.logs()
    t_resume = next(r["t"] for r in dep.rows("hal", t_up) if r["resumes"] >= 1)
    assert dep.wait(lambda: dep.speed() > 1e-3, 20), dep.logs()
    # from where it stays at rest (the first state under the rest speed may still be braking)
    first_motion = next((r["t"] for r in dep.rows("state", rest["t"] + 0.1) if np.abs(r["v"]).max() > 1e-3), None)
    assert first_motion is not None and first_motion >= t_resume - 0.15, (first_motion, t_resume)  # status is 10 Hz: at most 0.1 s late
    print(f"(d) partition at {v_cut:.3f} rad/s (braking {tb_cut:.3f} s): at rest {t_rest:.3f} s after the link went down ({'within' if t_rest <= 0.1 else 'OVER'} the 0.1 s goal); link healed after 3 s, "
          f"resumed by the recovery rule {t_resume - t_up:.2f} s later (no motion before)")
    # the command timeout (5 controller periods) + braking at a_max + the HAL's loop (hal.runtime.staleness)
    assert t_rest <= stop_time_bound(stale_after(COMMAND_PERIODS, 100.0), tb_cut), (t_rest, tb_cut)
    _assert_converges(dep, "(d) after the partition")


def test_e_mutual_tls_across_namespaces(deploy, scenario, tmp_path):
    from hal.runtime.certs import generate

    desired, q_start = scenario
    topo, dep = deploy("e")
    certs = tmp_path / "certs"
    generate(certs, hosts=[topo.addr("hal"), topo.addr("vision"), topo.addr("controller"), topo.addr("net"), "127.0.0.1", "localhost"])
    _peer_to_peer(topo, dep, desired, q_start, tls=certs)
    # a session without a certificate cannot reach the HAL from the controller's host
    plain = subprocess.run(
        [*topo.prefix("controller"), sys.executable, "-m", "hal.tools.cli", "status", "--connect", f"tcp/{topo.addr('hal')}:{PORT}", "--robot", dep.robot, "--wait", "1"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert plain.returncode == 1 and "no vservo program alive" in plain.stderr, plain.stdout + plain.stderr
    _assert_converges(dep, "(e) mutual TLS across namespaces")


def test_the_namespaces_and_addresses_are_gone_after_a_case():
    topo = Topology("z", next(_subnets))
    names = list(topo.ns.values())
    try:
        sh(*topo.prefix("hal"), "ip", "-br", "addr")
        assert topo.addr("hal") not in subprocess.run(["ip", "-br", "addr"], capture_output=True, text=True).stdout
    finally:
        topo.close()
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names), listed
