"""Identities bound to certificates (issue 26): under TLS no certificate but the armed
controller's moves the arm, whatever id it writes into its messages, peer to peer and through
a router. The probes: forged owner-id commands sent with the router certificate (they moved the
arm 16 mrad), and from a second controller certificate (13.5 mrad); the owner's own commands
replayed. Measured on the joint state the HAL publishes; the refusals are counted in its health."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.config import make_config
from hal.runtime.keys import Keys
from hal.runtime.processes import Program, Watcher, free_tcp_port

from forgery import key_signer

pytestmark = pytest.mark.multiproc

#: the largest joint travel [rad] counted as no motion (the arm at rest reads exactly still)
STILL = 1e-4


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    from hal.runtime.certs import generate

    d = tmp_path_factory.mktemp("certs")
    generate(d, ["hal", "vision", "monitor", "controller-a", "controller-b", "router"])
    return d


def _conf(certs, identity, robot, *, mode="peer", connect=(), listen=("tls/127.0.0.1:0",)):
    from hal.runtime.access import tls_settings

    conf = make_config(mode=mode if mode != "router" else "peer", connect=list(connect), listen=list(listen))
    if mode == "router":
        conf.insert_json5("mode", '"router"')
    for key, value in tls_settings(certs, identity, keys_robot=robot, relay=mode != "peer").items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class Owner:
    """The test as the armed controller: controller-a's certificate, its own token, signed
    arm requests and commands at 100 Hz (``velocity``, settable) from a thread."""

    def __init__(self, session, keys, signer, session_id):
        self.session, self.keys, self.signer = session, keys, signer
        self.cid = signer.instance_id(session_id)
        self.token = session.liveliness().declare_token(keys.instance_alive("controller", self.cid))
        self.velocity = np.zeros(6)
        self.arming = False
        self.sent: list[tuple[bytes, bytes]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def put(self, key, payload):
        attachment = self.signer.attachment(key, payload)
        self.session.put(key, payload, attachment=attachment)
        return attachment

    def _run(self):
        seq = 0
        while not self._stop.wait(0.01):
            seq += 1
            if self.arming and seq % 20 == 1:
                self.put(self.keys.arm_request, ArmRequest(seq, 0.0, self.cid).encode())
            self.put(self.keys.command, JointVelocityCommand(seq, 0.0, self.cid, self.velocity.copy()).encode())

    def close(self):
        self._stop.set()
        self._thread.join(2)
        self.token.undeclare()


def _forge(session, keys, cid, seconds, *, signer=None, takeover=False):
    """Act as controller ``cid`` for ``seconds`` with another certificate: arm requests (and
    takeover requests) and commands of 0.1 rad/s on every joint, signed by ``signer``'s key
    when given, else unsigned. Returns how many messages were put."""
    t_end = time.monotonic() + seconds
    i = n = 0
    while time.monotonic() < t_end:
        i += 1
        puts = [(keys.command, JointVelocityCommand(10**6 + i, 0.0, cid, np.full(6, 0.1)).encode())]
        if i % 5 == 1:
            puts.append((keys.arm_request, ArmRequest(10**6 + i, 0.0, cid).encode()))
            if takeover:
                puts.append((keys.takeover_request, ArmRequest(10**6 + i, 0.0, cid).encode()))
        for key, payload in puts:
            session.put(key, payload, **({"attachment": signer.attachment(key, payload)} if signer else {}))
            n += 1
        time.sleep(0.01)
    return n


def _replay(session, keys, recorded, seconds):
    """Put the owner's recorded (payload, attachment) commands again and again for ``seconds``."""
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end:
        for payload, attachment in recorded:
            session.put(keys.command, payload, attachment=attachment)
            n += 1
        time.sleep(0.01)
    return n


class Cell:
    """The HAL under TLS, a monitor watching it, the owner (controller-a) and the forgers."""

    def __init__(self, tmp_path, certs, robot, *, through_router):
        self.keys = k = Keys(robot)
        self.certs = certs
        self.closing = []
        hal_args = ["hal", "--camera", "none", "--robot", robot, "--tls", str(certs)]
        if through_router:
            self.router_endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
            self.router = self._open(_conf(certs, "router", robot, mode="router", listen=[self.router_endpoint]))
            self.hal = Program("hal", [*hal_args, "--mode", "client", "--connect", self.router_endpoint], tmp_path)
            self.reach = {"mode": "client", "connect": [self.router_endpoint], "listen": ()}
        else:
            self.router = None
            hal_endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
            self.hal = Program("hal", [*hal_args, "--listen", hal_endpoint], tmp_path)
            self.reach = {"mode": "peer", "connect": [hal_endpoint], "listen": ()}
        self.monitor = self.session("monitor")
        self.watch = Watcher(self.monitor, [k.joint_state, k.hal_status, k.health("hal")])
        assert self.watch.wait_for(lambda: self.status() is not None, 30), self.hal.log_tail()

    def _open(self, conf):
        session = zenoh.open(conf)
        self.closing.append(session)
        return session

    def session(self, identity, listen=()):
        reach = {**self.reach, "listen": listen or self.reach["listen"]}
        if reach["mode"] == "peer" and not reach["listen"]:
            reach["listen"] = ("tls/127.0.0.1:0",)
        return self._open(_conf(self.certs, identity, self.keys.robot, **reach))

    def status(self):
        return self.watch.latest(self.keys.hal_status)

    def health(self):
        return self.watch.latest(self.keys.health("hal"))

    def q(self):
        return self.watch.latest(self.keys.joint_state).positions.copy()

    def travel_since(self, q0, t0):
        """The largest joint travel [rad] from ``q0`` in the joint states received since ``t0``."""
        states = self.watch.since(self.keys.joint_state, t0)
        assert len(states) > 50, "the HAL stopped publishing its joint state"
        return max(float(np.abs(m.positions - q0).max()) for _rx, m in states)

    def health_after(self, t):
        """The HAL's first health report published after ``t`` [s, monotonic] (once a second)."""
        assert self.watch.wait_for(lambda: any(rx > t for rx, _m in self.watch.since(self.keys.health("hal"), t)), 3.0)
        return self.watch.since(self.keys.health("hal"), t)[-1][1]

    def close(self):
        self.watch.close()
        code = self.hal.stop()
        for s in reversed(self.closing):
            s.close()
        assert code == 0, self.hal.log_tail()


def _probe(cell: Cell, forgers: dict, replayer):
    """The probes against ``cell``: ``forgers`` (label -> (session, signer or None, whether the
    HAL's signature check sees its messages: not when its access rules drop them first)) send
    arm requests and commands with the owner's id before it arms and while it is armed;
    ``replayer`` (a session that sees the owner's commands) puts its recorded nonzero commands
    again once the arm is at rest. Returns the measured travel per phase [rad]."""
    from hal.runtime.codec import decode
    from hal.runtime.signing import MessageSigner

    k = cell.keys
    owner_session = cell.session("controller-a")
    owner = Owner(owner_session, k, MessageSigner.load(cell.certs, "controller-a"), str(owner_session.zid()))
    recorded: list[tuple[bytes, bytes]] = []

    def record(sample):
        if sample.attachment is not None:
            payload = sample.payload.to_bytes()
            if np.abs(decode(payload, JointVelocityCommand).velocities).max() > 0:
                recorded.append((payload, sample.attachment.to_bytes()))

    sub = replayer.declare_subscriber(k.command, record)
    travel = {}
    try:
        time.sleep(0.5)  # the owner's token reaches the HAL
        # 1. before the owner arms: its id in forged arm requests and commands
        for label, (session, signer, counted) in forgers.items():
            q0, t0 = cell.q(), time.monotonic()
            before = cell.health_after(t0).dropped
            sent = _forge(session, k, owner.cid, 1.5, signer=signer, takeover=cell.router is not None and session is cell.router)
            travel[f"{label}, owner not armed"] = cell.travel_since(q0, t0)
            st = cell.status()
            assert st.arm_count == 0 and st.gate == "disarmed", (label, st)
            dropped = cell.health_after(time.monotonic()).dropped - before
            print(f"{label}: {sent} forged messages with the owner's id, owner not armed: {dropped} refused and counted by the HAL, travel {travel[f'{label}, owner not armed'] * 1e3:.3f} mrad")
            assert dropped >= sent // 2 if counted else True, (label, dropped, sent)
        # 2. the owner arms, moves a little (the replayer records it), and comes to rest
        owner.arming = True
        assert cell.watch.wait_for(lambda: cell.status().gate == "armed" and cell.status().controller_id == owner.cid, 10), cell.hal.log_tail()
        owner.arming = False
        owner.velocity = np.full(6, 0.05)
        time.sleep(0.4)
        owner.velocity = np.zeros(6)
        assert cell.watch.wait_for(lambda: float(np.abs(cell.watch.latest(k.joint_state).velocities).max()) < 1e-5, 5)
        time.sleep(0.3)
        assert len(recorded) > 5, "the replayer saw none of the owner's commands"
        # 3. while it is armed and sends zeros: the forgers, then the replay of its own commands
        phases = {f"{label}, owner armed": (session, signer, counted, ()) for label, (session, signer, counted) in forgers.items()}
        phases["replay of the owner's commands"] = (replayer, None, True, recorded[-20:])
        for label, (session, signer, counted, replay) in phases.items():
            time.sleep(0.1)
            q0, t0 = cell.q(), time.monotonic()
            before = cell.health_after(t0).dropped
            sent = _replay(session, k, replay, 1.5) if replay else _forge(session, k, owner.cid, 1.5, signer=signer)
            travel[label] = cell.travel_since(q0, t0)
            dropped = cell.health_after(time.monotonic()).dropped - before
            print(f"{label}: {sent} messages, {dropped} refused and counted by the HAL, travel {travel[label] * 1e3:.3f} mrad")
            assert dropped >= sent // 2 if counted else True, (label, dropped, sent)
        st = cell.status()
        assert st.controller_id == owner.cid and st.arm_count == 1, st
    finally:
        sub.undeclare()
        owner.close()
    return travel


def test_peer_to_peer_no_certificate_but_the_owner_s_moves_the_arm(tmp_path, certs):
    """Peer to peer the router certificate has no rights at all (the access rules drop what it
    puts), and another controller's certificate cannot speak for the owner's id (the HAL refuses
    its signatures), nor replay the owner's signed commands."""
    cell = Cell(tmp_path, certs, "p2p", through_router=False)
    try:
        b = cell.session("controller-b")
        forgers = {
            "router certificate, unsigned": (cell.session("router"), None, False),
            "router certificate, signed with its key": (cell.session("router"), key_signer(certs, "router"), False),
            "controller-b, unsigned": (b, None, True),
            "controller-b, signed with its key": (b, key_signer(certs, "controller-b"), True),
        }
        travel = _probe(cell, forgers, replayer=b)
    finally:
        cell.close()
    assert max(travel.values()) < STILL, travel


def test_through_a_router_neither_the_router_nor_another_controller_moves_the_arm(tmp_path, certs):
    """Through a router every message reaches the HAL on the router's link, so its access
    rules let all of them through: the signatures refuse the router's own forgeries (it relays
    the owner's signed commands, and replays them), and controller-b's."""
    cell = Cell(tmp_path, certs, "routed", through_router=True)
    try:
        b = cell.session("controller-b")
        forgers = {
            "the router, unsigned": (cell.router, None, True),
            "the router, signed with its key": (cell.router, key_signer(certs, "router"), True),
            "controller-b, signed with its key": (b, key_signer(certs, "controller-b"), True),
        }
        travel = _probe(cell, forgers, replayer=cell.router)
    finally:
        cell.close()
    assert max(travel.values()) < STILL, travel


@pytest.mark.slow
def test_the_programs_through_a_tls_router_with_a_controller_s_own_certificate(tmp_path, certs):
    """`vservo router --tls` relays for the programs in client mode (their rules let the router
    relay), and `vservo controller --identity controller-a` arms and moves the arm under the id
    its certificate names."""
    from sim.experiments.demo import teach_goal

    q_goal = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    teach_goal(q_goal, "analytic", tmp_path)
    desired = str(tmp_path / "desired.json")
    robot = "tlsrouted"
    keys = Keys(robot)
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    common = ["--tls", str(certs), "--robot", robot]
    client = ["--mode", "client", "--connect", endpoint, *common]
    progs = [Program("router", ["router", "--listen", endpoint, *common], tmp_path)]
    progs += [  # the clients wait for the router: they retry the connection
        Program("hal", ["hal", "--camera", "analytic", "--q-start", *map(str, q_goal + np.array([0.3, 0.15, -0.25, 0.2, -0.15, 0.8])), *client], tmp_path),
        Program("vision", ["vision", "--desired", desired, *client], tmp_path),
        Program("controller", ["controller", "--desired", desired, "--request-arm", "--identity", "controller-a", *client], tmp_path),
    ]
    try:
        deadline = time.monotonic() + 30
        while True:  # until the router listens
            try:
                session = zenoh.open(_conf(certs, "monitor", robot, mode="client", connect=[endpoint], listen=()))
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline and progs[0].alive(), progs[0].log_tail()
                time.sleep(0.2)
        with session:
            w = Watcher(session, [keys.hal_status, keys.joint_state])
            moving = lambda: (st := w.latest(keys.hal_status)) is not None and st.gate == "armed" and float(np.abs(w.latest(keys.joint_state).velocities).max()) > 0.01  # noqa: E731
            assert w.wait_for(moving, 60), "\n".join(p.log_tail() for p in progs)
            assert w.latest(keys.hal_status).controller_id.startswith("controller-a.")
            w.close()
    finally:
        codes = {p.name: p.stop() for p in reversed(progs)}
    assert all(c == 0 for c in codes.values()), codes
