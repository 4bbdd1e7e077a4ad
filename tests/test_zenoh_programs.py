"""The real programs (vservo hal / vision / controller / status / demo) as separate processes,
over Zenoh on loopback (explicit tcp/127.0.0.1 endpoints, multicast scouting off), stopped by
signals. Watchdogs: kill the controller, kill vision, restart a controller; bad payloads;
TLS with access control."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.config import make_config
from hal.runtime.keys import Keys
from hal.runtime.processes import Program, Watcher, free_tcp_port

from forgery import key_signer
from loopback_cell import Q_GOAL, Q_START, LoopbackCell, cells

pytestmark = pytest.mark.multiproc

COMMAND_TIMEOUT = 0.2


class Stack(LoopbackCell):
    """hal + vision + controller on loopback, and a watcher session."""

    def __init__(self, tmp_path, desired, robot, *, controller=True, request_arm=True):
        hal_args = ["--command-timeout", str(COMMAND_TIMEOUT)]
        super().__init__(tmp_path, desired, robot, Q_START, hal_args=hal_args, watch_keys=[Keys(robot).command, Keys(robot).features])
        if controller:
            self.start_controller(request_arm)

    def start_controller(self, request_arm=True, name="controller"):
        return self.controller(name, *(["--request-arm"] if request_arm else []))

    def gate(self):
        return self.watch.latest(self.keys.hal_status)

    def state(self):
        return self.watch.latest(self.keys.joint_state)

    def speed(self):
        s = self.state()
        return 0.0 if s is None else float(np.abs(s.velocities).max())

    def wait_moving(self, speed=0.03, timeout=40):
        ok = self.watch.wait_for(lambda: self.gate() is not None and self.gate().gate == "armed" and self.speed() > speed, timeout)
        assert ok, "\n".join(p.log_tail() for p in self.programs.values())


@pytest.fixture
def stack_factory(tmp_path, desired_file):
    with cells(Stack, tmp_path, desired_file) as make:
        yield make


@pytest.mark.slow
def test_demo_converges_as_separate_processes(tmp_path):
    from sim.experiments.replay import check

    proc = subprocess.run(
        [sys.executable, "-m", "hal.tools.cli", "demo", "--camera", "analytic", "--json", "--run-dir", str(tmp_path / "run"), "--timeout", "80"],
        capture_output=True, text=True, timeout=200,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads(proc.stdout)
    assert summary["converged"] is True and summary["final_error"] < 2e-3
    assert set(summary) >= {"converged", "final_error", "events", "duration_s", "run_dir"}
    pushes = [e["task"] for e in summary["events"] if e["kind"] == "push"]
    assert pushes == ["centre", "alpha", "area", "third_order"]
    # the default scenario starts in a joint's avoidance zone: any task the stack controller
    # removes over Zenoh is back before the end (converged needs the whole stack)
    kinds = [(e["kind"], e["task"]) for e in summary["events"] if e["kind"] in ("remove", "reinsert")]
    removed = [t for k, t in kinds if k == "remove"]
    assert sorted(removed) == sorted(t for k, t in kinds if k == "reinsert"), kinds
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    # the recording: the official reader finds a summary, a schema on every channel, and
    # every message decodes with it (protobuf or JSON)
    info, problems = check(tmp_path / "run")
    assert problems == [], problems
    topics = {t: c["messages"] for t, c in info["channels"].items()}
    assert topics["/joints/state"] > 500 and topics["/joints/command"] > 500 and topics["/tf"] == topics["/joints/state"]
    assert topics["/vision/features"] > 100 and topics["/camera/dots"] == topics["/vision/features"]
    assert topics["/controller/events"] == len(summary["events"]) and topics["/log"] >= len(summary["events"])
    assert topics["/camera/image"] > 30 and topics["/camera/calibration"] == topics["/camera/image"]  # the analytic camera, drawn
    assert info["bytes"] <= 10_000_000 and summary["recording"]["bytes"] == info["bytes"]
    assert summary["figures"] == [str(tmp_path / "run" / n) for n in ("demo_joints.png", "demo_errors.png")]
    for name in ("demo_joints.png", "demo_errors.png"):
        assert (tmp_path / "run" / name).stat().st_size > 10_000


@pytest.mark.slow
def test_killed_controller_stops_the_arm_and_a_restarted_one_waits_for_re_arm(stack_factory):
    st = stack_factory("killctl")
    st.wait_moving()
    time.sleep(0.5)
    v_kill = st.speed()
    q_kill = st.state().positions.copy()
    t_kill = time.monotonic()
    st.programs["controller"].kill()
    assert st.watch.wait_for(lambda: st.gate().gate == "disarmed" and st.speed() < 1e-3, 5.0)
    t_rest = time.monotonic() - t_kill
    q_rest = st.state().positions.copy()
    moved = float(np.abs(q_rest - q_kill).max())
    print(f"controller killed at {v_kill:.3f} rad/s: at rest after {t_rest:.3f} s, moved {moved * 1e3:.2f} mrad; {st.gate().stop_reason}")
    assert "liveliness" in st.gate().stop_reason or "no command" in st.gate().stop_reason
    # within the watchdog time plus the deceleration, plus what the loops and messages add
    assert t_rest < COMMAND_TIMEOUT + 1.0
    assert moved < v_kill * (COMMAND_TIMEOUT + 0.5) + 0.01

    # a restarted controller (no --request-arm) computes and sends, but the HAL stays put
    old_id = st.gate().controller_id
    new = st.start_controller(request_arm=False, name="controller2")
    assert st.watch.wait_for(lambda: st.watch.latest(st.keys.controller_status).controller_id != old_id, 30), new.log_tail()
    rejected0 = st.gate().rejected_commands
    time.sleep(2.0)
    assert st.gate().gate == "disarmed"
    assert float(np.abs(st.state().positions - q_rest).max()) < 1e-3
    assert st.gate().rejected_commands > rejected0  # its commands arrived and were refused
    # explicit re-arm (SIGUSR1): now it moves the arm
    new.signal(signal.SIGUSR1)
    st.wait_moving(speed=0.01, timeout=20)
    assert st.gate().arm_count == 2


@pytest.mark.slow
def test_killed_vision_makes_the_controller_brake_at_once(stack_factory):
    """Vision killed: the controller sees its token go (or its features go stale) and sends
    zero at once, so the HAL brakes at its deceleration limit (tests/test_stop_time.py times it);
    the HAL stays armed for the live controller, which resumes when vision is back."""
    st = stack_factory("killvis")
    st.wait_moving()
    time.sleep(0.5)
    t_kill = time.monotonic()
    st.programs["vision"].kill()
    k = st.keys
    assert st.watch.wait_for(lambda: st.watch.latest(k.controller_status).mode == "stopping", 3.0)
    status = st.watch.latest(k.controller_status)
    assert "old" in status.reason or "liveliness token disappeared" in status.reason, status.reason
    assert st.watch.wait_for(lambda: st.speed() < 1e-3, 5.0)
    print(f"vision killed: controller stopping ({status.reason}), arm at rest after {time.monotonic() - t_kill:.2f} s")
    assert st.gate().gate == "armed"  # the controller is alive and in charge
    cmds = [np.abs(m.velocities).max() for rx, m in st.watch.since(k.command, t_kill)]
    first_zero = next(i for i, v in enumerate(cmds) if v == 0.0)
    assert all(v == 0.0 for v in cmds[first_zero:])  # zero at once and from then on, not a ramp
    # vision back: the same controller resumes, the HAL armed all along
    st.start("vision2", ["vision", "--desired", st.desired, "--connect", st.endpoint])
    st.wait_moving(speed=0.005, timeout=30)
    assert st.gate().arm_count == 1 and st.gate().resumes == 0


def _fuzz_payloads(rng, good: bytes, n: int):
    out = [bytes(rng.integers(0, 256, size=rng.integers(0, 200), dtype=np.uint8)) for _ in range(n)]
    for _ in range(n):
        b = bytearray(good)
        for _ in range(rng.integers(1, 4)):
            b[rng.integers(0, len(b))] = rng.integers(0, 256)
        out.append(bytes(b))
    out += [good[:i] for i in range(0, len(good), 7)]
    return out


def test_bad_payloads_are_counted_and_never_move_the_arm_and_status_lists_programs(tmp_path, desired_file):
    robot = "fuzz"
    keys = Keys(robot)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--camera", "analytic", "--listen", endpoint, "--robot", robot], tmp_path)
    try:
        with zenoh.open(make_config(connect=[endpoint])) as session:
            w = Watcher(session, [keys.joint_state, keys.hal_status, keys.health("hal")])
            assert w.wait_for(lambda: w.latest(keys.hal_status) is not None, 30), hal.log_tail()
            q0 = w.latest(keys.joint_state).positions.copy()
            rng = np.random.default_rng(11)
            good_cmd = JointVelocityCommand(1, 0.0, "fuzzer", np.full(6, 0.2)).encode()
            good_arm = ArmRequest(1, 0.0, "fuzzer").encode()
            payloads = _fuzz_payloads(rng, good_cmd, 100) + _fuzz_payloads(rng, good_arm, 100)
            # 1. no live controller: whatever decodes is refused, the rest is dropped
            for p in payloads:
                session.put(keys.command, p)
                session.put(keys.arm_request, p)
            time.sleep(1.0)
            assert hal.alive()
            health = w.latest(keys.health("hal"))
            assert health.dropped > 100, health
            assert w.latest(keys.hal_status).arm_count == 0
            # 2. armed by a live controller that then sends only undecodable commands: the
            #    watchdog stops it; nothing moved
            from hal.runtime.codec import DecodeError, decode

            def undecodable(p):
                try:
                    decode(p)
                except DecodeError:
                    return True
                return False

            garbage = [p for p in payloads if undecodable(p)]
            token = session.liveliness().declare_token(keys.instance_alive("controller", "fuzzer"))
            time.sleep(0.3)
            session.put(keys.arm_request, good_arm)
            assert w.wait_for(lambda: w.latest(keys.hal_status).arm_count == 1, 3.0)
            for p in garbage:
                session.put(keys.command, p)
                time.sleep(0.002)
            assert w.wait_for(lambda: w.latest(keys.hal_status).gate == "disarmed", 3.0)
            assert "no command" in w.latest(keys.hal_status).stop_reason
            assert hal.alive()
            assert float(np.abs(w.latest(keys.joint_state).positions - q0).max()) < 1e-3
            token.undeclare()
            # vservo status sees the HAL, its rate and its drop count
            proc = subprocess.run(
                [sys.executable, "-m", "hal.tools.cli", "status", "--json", "--connect", endpoint, "--robot", robot, "--expect", "hal"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert proc.returncode == 0, proc.stdout + proc.stderr
            report = json.loads(proc.stdout)
            assert report["programs"]["hal"]["alive"] is True
            assert 80 < report["programs"]["hal"]["rate_hz"] < 120
            assert report["programs"]["hal"]["dropped"] > 100
            proc = subprocess.run(
                [sys.executable, "-m", "hal.tools.cli", "status", "--connect", endpoint, "--robot", robot, "--expect", "controller"],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert proc.returncode == 1 and "missing: controller" in proc.stderr
            # vision --teach records the HAL camera's current view as a goal file
            goal = tmp_path / "goal.json"
            proc = subprocess.run(
                [sys.executable, "-m", "hal.tools.cli", "vision", "--teach", str(goal), "--connect", endpoint, "--robot", robot],
                capture_output=True, text=True, timeout=60,
            )  # fmt: skip
            assert proc.returncode == 0, proc.stdout + proc.stderr
            from vision.desired import DesiredFeatures

            assert DesiredFeatures.load(goal).s_star.shape == (6,)
            w.close()
    finally:
        assert hal.stop() == 0, hal.log_tail()


def test_without_acl_the_signatures_alone_keep_other_identities_from_the_arm(tmp_path):
    """The access rules off (``--no-acl``): vision's certificate reaches the HAL, but what it
    signs is no controller's, and the HAL refuses it and counts it (issue 26: before the
    signatures it armed and moved the arm)."""
    _access_control_run(tmp_path, acl=False)


def test_access_control_only_the_controller_identity_moves_the_arm(tmp_path):
    _access_control_run(tmp_path, acl=True)


def _access_control_run(tmp_path, acl):
    from hal.runtime.access import tls_settings
    from hal.runtime.certs import generate
    from hal.runtime.signing import MessageSigner

    certs = tmp_path / "certs"
    generate(certs)
    robot = "acl"
    keys = Keys(robot)
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--camera", "none", "--listen", endpoint, "--robot", robot, "--tls", str(certs), *([] if acl else ["--no-acl"])], tmp_path)

    def tls_conf(identity):
        conf = make_config(connect=[endpoint], listen=["tls/127.0.0.1:0"])
        for key, value in tls_settings(certs, identity, keys_robot=robot, acl=acl).items():
            conf.insert_json5(key, json.dumps(value))
        return conf

    def try_to_move(session, cid, seconds=1.5, signer=None):
        return _arm_and_command(session, keys, cid, np.full(6, 0.1), seconds, signer=signer)

    try:
        with zenoh.open(tls_conf("monitor")) as mon:
            w = Watcher(mon, [keys.joint_state, keys.hal_status])
            assert w.wait_for(lambda: w.latest(keys.hal_status) is not None, 30), hal.log_tail()
            q0 = w.latest(keys.joint_state).positions.copy()
            # 1. vision's certificate: its commands, arm requests and token are refused (by the
            #    access rules; without them, by the signature check, which counts them)
            with zenoh.open(tls_conf("vision")) as intruder:
                w_health = Watcher(mon, [keys.health("hal")])
                token = try_to_move(intruder, "vision.intruder", signer=key_signer(certs, "vision"))
                if not acl:
                    assert w_health.wait_for(lambda: (h := w_health.latest(keys.health("hal"))) is not None and h.dropped > 100, 3), hal.log_tail()
                    assert "not a controller's" in w_health.latest(keys.health("hal")).last_error
                w_health.close()
                assert w.latest(keys.hal_status).gate == "disarmed"
                assert w.latest(keys.hal_status).arm_count == 0
                assert float(np.abs(w.latest(keys.joint_state).positions - q0).max()) < 1e-4
                token.undeclare()
            if not acl:  # what follows is the access rules' (the monitor's own rules drop forged joint states)
                w.close()
                return
            # 2. no certificate at all: a plain session cannot even reach the TLS endpoint
            plain = zenoh.open(make_config(connect=[endpoint.replace("tls/", "tcp/")]))
            plain_w = Watcher(plain, [keys.joint_state])
            time.sleep(1.0)
            assert plain_w.latest(keys.joint_state) is None
            plain_w.close()
            plain.close()
            # 3. only the HAL may publish joint state: a forged one from the controller's
            #    identity does not reach the monitor
            # 4. the controller's certificate moves the arm
            with zenoh.open(tls_conf("controller")) as ctl:
                n_before = len(w.messages[keys.joint_state])
                ctl.put(keys.joint_state, b"forged")
                signer = MessageSigner.load(certs, "controller")
                token = try_to_move(ctl, signer.instance_id("legit"), signer=signer)
                assert w.wait_for(lambda: w.latest(keys.hal_status).gate in ("armed", "stopping", "disarmed") and w.latest(keys.hal_status).arm_count == 1, 5)
                assert float(np.abs(w.latest(keys.joint_state).positions - q0).max()) > 0.02
                assert w.bad == 0 and len(w.messages[keys.joint_state]) > n_before
                # 5. under TLS a takeover is refused unless the access rules allow it: another
                #    controller session (same certificate, other id) cannot take the arm of a live owner
                with zenoh.open(tls_conf("controller")) as usurper:
                    tok2 = usurper.liveliness().declare_token(keys.instance_alive("controller", "controller.usurper"))
                    time.sleep(0.3)
                    for i in range(40):
                        for key in (keys.takeover_request, keys.arm_request):
                            payload = ArmRequest(i + 1, 0.0, "controller.usurper").encode()
                            usurper.put(key, payload, attachment=signer.attachment(key, payload))
                        time.sleep(0.01)
                    time.sleep(0.3)
                    assert w.latest(keys.hal_status).controller_id == "controller.legit" and w.latest(keys.hal_status).refused_requests >= 1
                    tok2.undeclare()
                token.undeclare()
            w.close()
    finally:
        assert hal.stop() == 0, hal.log_tail()


def _arm_and_command(session, keys, cid, velocity, seconds, until=None, signer=None):
    """Act as controller ``cid`` for ``seconds`` (or until ``until()``): liveliness token,
    arm requests, commands at 100 Hz (signed by ``signer`` when given: under TLS). Returns the
    token (undeclare it to "die")."""
    token = session.liveliness().declare_token(keys.instance_alive("controller", cid))
    t_end = time.monotonic() + seconds
    i = 0

    def put(key, payload):
        session.put(key, payload, **({"attachment": signer.attachment(key, payload)} if signer else {}))

    while time.monotonic() < t_end and not (until is not None and until()):
        i += 1
        if i % 20 == 1:
            put(keys.arm_request, ArmRequest(i, 0.0, cid).encode())
        put(keys.command, JointVelocityCommand(i, 0.0, cid, velocity).encode())
        time.sleep(0.01)
    return token


def test_hal_with_the_can_backend_on_emulated_drives_moves_on_command(tmp_path):
    robot = "canhal"
    keys = Keys(robot)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--backend", "can", "--can-emulate", "--can-interface", "virtual", "--listen", endpoint, "--robot", robot], tmp_path)
    try:
        with zenoh.open(make_config(connect=[endpoint])) as session:
            w = Watcher(session, [keys.joint_state, keys.hal_status])
            assert w.wait_for(lambda: w.latest(keys.hal_status) is not None, 30), hal.log_tail()
            q0 = w.latest(keys.joint_state).positions.copy()
            v = np.array([0.1, -0.1, 0.1, 0.0, 0.0, 0.1])
            token = _arm_and_command(session, keys, "can-test", v, 8.0, until=lambda: np.abs(w.latest(keys.joint_state).positions - q0).max() > 0.08)
            moved = w.latest(keys.joint_state).positions - q0
            assert w.latest(keys.hal_status).lifecycle == "active", (w.latest(keys.hal_status), hal.log_tail())
            assert w.latest(keys.hal_status).arm_count == 1
            assert np.all(np.sign(moved[v != 0]) == np.sign(v[v != 0])) and np.abs(moved).max() > 0.05, (moved, hal.log_tail())
            token.undeclare()  # the controller "dies": the HAL stops
            assert w.wait_for(lambda: w.latest(keys.hal_status).gate == "disarmed", 3.0)
            assert w.wait_for(lambda: np.abs(w.latest(keys.joint_state).velocities).max() < 1e-3, 3.0)
            w.close()
    finally:
        assert hal.stop() == 0, hal.log_tail()


@pytest.mark.slow
def test_through_a_router_with_the_camera_program_as_image_source(tmp_path, desired_file):
    """Star topology: every program is a client of a router (a zenohd stand-in: a Zenoh
    session in router mode); images come from `vservo camera` replaying a folder, a real
    camera's images for vision: it is given their intrinsics."""
    import cv2

    from vision.camera_files import default_intrinsics
    from vision.desired import DesiredFeatures
    from vision.synthetic import render_discs

    desired = DesiredFeatures.load(desired_file)
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), render_discs(desired.uv + np.array([60.0 + i, -30.0]), 7.0, (640, 480)))
    intrinsics = tmp_path / "intrinsics.json"
    default_intrinsics("ur5e").save(intrinsics)
    robot = "routed"
    keys = Keys(robot)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router_conf = make_config(mode="peer", listen=[endpoint])
    router_conf.insert_json5("mode", '"router"')
    client = ["--mode", "client", "--connect", endpoint, "--robot", robot]
    with zenoh.open(router_conf) as router:
        w = Watcher(router, [keys.joint_state, keys.hal_status, keys.features, keys.image])
        progs = [
            Program("hal", ["hal", "--camera", "none", "--q-start", *map(str, Q_GOAL), *client], tmp_path),
            Program("camera", ["camera", str(folder), "--loop", "--rate", "20", "--encoding", "jpeg", *client], tmp_path),
            Program("vision", ["vision", "--desired", str(desired_file), "--intrinsics", str(intrinsics), *client], tmp_path),
            Program("controller", ["controller", "--desired", str(desired_file), "--request-arm", *client], tmp_path),
        ]
        try:
            ok = w.wait_for(lambda: (w.latest(keys.hal_status) is not None and w.latest(keys.hal_status).gate == "armed"
                                     and np.abs(w.latest(keys.joint_state).velocities).max() > 0.01), 45)
            assert ok, "\n".join(p.log_tail() for p in progs)
            assert w.latest(keys.image).encoding == "jpeg" and w.latest(keys.features).valid
        finally:
            codes = {p.name: p.stop() for p in reversed(progs)}
            w.close()
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.slow
def test_frozen_controller_trips_the_command_timeout_then_resumes_by_the_recovery_rule(stack_factory, tmp_path):
    """SIGSTOP: the controller's session (and its liveliness token) stays up, but no command
    comes: the HAL's command watchdog stops the arm. SIGCONT: the same live controller's
    commands flow again, and the HAL resumes by itself (the recovery rule), logged."""
    st = stack_factory("frozen")
    st.wait_moving()
    ctl = st.programs["controller"]
    ctl.signal(signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        assert st.watch.wait_for(lambda: st.gate().gate == "disarmed" and st.speed() < 1e-3, 5.0)
        assert "no command" in st.gate().stop_reason, st.gate().stop_reason
        print(f"controller frozen: arm at rest after {time.monotonic() - t0:.3f} s ({st.gate().stop_reason})")
        # frozen: nothing resumes, and the status says what the resume waits for
        q = st.state().positions.copy()
        time.sleep(1.0)
        assert st.gate().gate == "disarmed" and float(np.abs(st.state().positions - q).max()) < 1e-3
        assert "commands from the owner" in st.gate().recovery and not st.gate().latched
        proc = subprocess.run([sys.executable, "-m", "hal.tools.cli", "status", "--connect", st.endpoint, "--robot", "frozen"], capture_output=True, text=True, timeout=60)
        assert "hal last stop: no command for" in proc.stdout, proc.stdout + proc.stderr
    finally:
        ctl.signal(signal.SIGCONT)
    t_cont = time.monotonic()
    assert st.watch.wait_for(lambda: st.gate().resumes == 1 and st.gate().gate == "armed", 10.0), st.gate()
    st.wait_moving(speed=0.01, timeout=20)
    print(f"thawed: resumed after {time.monotonic() - t_cont:.2f} s")
    assert st.gate().arm_count == 1 and st.gate().controller_id == st.watch.latest(st.keys.controller_status).controller_id
    log = (tmp_path / "hal.log").read_text()
    assert "gate armed -> stopping (transient): no command for" in log and "gate disarmed -> armed (resume): recovered from: no command" in log


@pytest.mark.slow
def test_demo_over_mutual_tls_with_access_control_converges(tmp_path):
    """Every program with its own certificate and the access-control rules on: each may
    publish what it owns, and the whole method still converges (camera "auto": rendered
    images where offscreen GL works, so the rendered path runs end to end too)."""
    from sim.experiments.replay import check

    proc = subprocess.run(
        [sys.executable, "-m", "hal.tools.cli", "demo", "--tls", "--scenario", "offset", "--json", "--no-figures", "--run-dir", str(tmp_path / "run"), "--timeout", "80"],
        capture_output=True, text=True, timeout=200,
    )  # fmt: skip
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted((tmp_path / "run").glob("*.log")))
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:] + logs
    summary = json.loads(proc.stdout)
    assert summary["converged"] and all(code == 0 for code in summary["exit_codes"].values())
    assert (tmp_path / "run" / "certs" / "controller.pem").exists()
    # the recorder's "monitor" identity may read everything: a complete recording, camera included
    info, problems = check(tmp_path / "run")
    assert problems == [] and info["channels"]["/camera/image"]["messages"] > 10, problems


# -- images through shared memory on one host, the plain way otherwise ----------------------
def _image_pair(shm_publisher: str, shm_subscriber: str = "auto"):
    """A publishing and a subscribing runtime on loopback, and what the subscriber got: the
    inbox of images and, per sample, whether it came as a shared-memory buffer."""
    from hal.messages import ImageMsg
    from hal.runtime.node import NodeRuntime

    keys = Keys("shmtest")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = NodeRuntime("camera", keys, make_config(listen=[endpoint], shm=shm_publisher))
    sub = NodeRuntime("vision", keys, make_config(connect=[endpoint], shm=shm_subscriber))
    pub.__enter__()
    sub.__enter__()
    box = sub.inbox(keys.image, ImageMsg)
    as_shm: list[bool] = []
    sub._undeclare.append(sub.session.declare_subscriber(keys.image, lambda s: as_shm.append(s.payload.as_shm() is not None)))
    return pub, sub, box, as_shm, keys


def _send_images(pub, box, keys, count=5):
    from hal.messages import ImageMsg

    image = np.random.default_rng(3).integers(0, 255, size=(480, 640), dtype=np.uint8)
    deadline = time.monotonic() + 20
    sent = 0
    while box.received < count and time.monotonic() < deadline:
        sent += 1
        pub.publish(keys.image, ImageMsg.from_array(sent, time.time(), image))
        time.sleep(0.05)
    return image


def test_images_travel_through_shared_memory_on_one_host_and_plainly_with_shm_off():
    for mode, expect_shm in (("auto", True), ("off", False)):
        pub, sub, box, as_shm, keys = _image_pair(mode, mode)
        try:
            image = _send_images(pub, box, keys)
            assert box.received >= 5 and sub.drops.total == 0
            np.testing.assert_array_equal(box.latest()[0].to_array(), image)
            assert (pub.shm is not None) == expect_shm
            assert as_shm and all(as_shm) == expect_shm and any(as_shm) == expect_shm, (mode, as_shm)
            if expect_shm:
                assert pub.shm.written >= 5 and pub.shm.fallbacks == 0
        finally:
            sub.close()
            pub.close()


def test_images_go_the_plain_way_when_shared_memory_is_unavailable(monkeypatch):
    class NoProvider:
        @staticmethod
        def default_backend(_size):
            raise zenoh.ZError("no shared memory on this host")

    class NoShm:
        ShmProvider = NoProvider

    monkeypatch.setattr(zenoh, "shm", NoShm)
    pub, sub, box, _as_shm, keys = _image_pair("on")
    try:
        image = _send_images(pub, box, keys)
        np.testing.assert_array_equal(box.latest()[0].to_array(), image)
        # (Zenoh's transport may still copy the plain bytes into shared memory of its own)
        assert pub.shm.written == 0 and pub.shm.fallbacks >= 5 and "no shared memory" in pub.shm.unavailable
    finally:
        sub.close()
        pub.close()


def test_control_messages_never_take_the_shared_memory_way():
    from hal.messages import JointStateMsg
    from hal.runtime.shm import SHM_MIN_BYTES

    pub, sub, _box, _as_shm, keys = _image_pair("on", "on")
    try:
        states = sub.inbox(keys.joint_state, JointStateMsg)
        deadline = time.monotonic() + 20
        while states.received < 3 and time.monotonic() < deadline:
            pub.publish(keys.joint_state, JointStateMsg(1, time.time(), np.zeros(6), np.zeros(6)))
            time.sleep(0.05)
        assert states.received >= 3 and pub.shm.written == 0 and pub.shm.fallbacks == 0
        assert len(JointStateMsg(1, 0.0, np.zeros(6), np.zeros(6)).encode()) < SHM_MIN_BYTES
    finally:
        sub.close()
        pub.close()


def test_shared_memory_is_on_only_when_every_endpoint_is_on_this_host(tmp_path):
    from hal.runtime.config import (
        ZenohConfigError,
        shared_memory_enabled,
        shared_memory_wanted,
    )

    assert shared_memory_enabled(make_config())  # default: an ephemeral port on 127.0.0.1
    assert shared_memory_enabled(make_config(connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:0"]))
    assert not shared_memory_enabled(make_config(connect=["tcp/192.168.1.20:7447"]))
    assert not shared_memory_enabled(make_config(listen=["tcp/0.0.0.0:7447"]))
    assert not shared_memory_enabled(make_config(mode="router"))  # Zenoh's default: tcp/[::]:7447
    assert shared_memory_enabled(make_config(connect=["tcp/192.168.1.20:7447"], shm="on"))
    assert not shared_memory_enabled(make_config(shm="off"))
    assert not shared_memory_wanted("auto", []) and shared_memory_wanted("auto", ["unixsock-stream//tmp/z.sock"])
    with pytest.raises(ZenohConfigError, match="shared memory mode"):
        make_config(shm="sometimes")
    # a file that sets it decides, in auto mode
    conf_file = tmp_path / "z.json5"
    conf_file.write_text('{ transport: { shared_memory: { enabled: false } }, scouting: { multicast: { enabled: false } } }')
    assert not shared_memory_enabled(make_config(config_file=conf_file, listen=["tcp/127.0.0.1:0"]))
    assert shared_memory_enabled(make_config(config_file=conf_file, listen=["tcp/127.0.0.1:0"], shm="on"))
