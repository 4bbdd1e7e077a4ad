"""The programs' logic without any transport (dora-style: fake inputs in, outputs checked),
the loop clock, the Zenoh configuration, the access-control rules, certificates, the recorder."""

import argparse
import json
import shutil
import subprocess

import numpy as np
import pytest

from controller.messages import ControllerStatus
from controller.logic import VARIANTS, ControllerLogic, build_servo
from hal.messages import DotPixelsMsg, HalStatus, ImageMsg, JointStateMsg
from hal.runtime.codec import decode
from hal.runtime.node import LoopClock
from vision.messages import FeatureSetMsg

Q_GOAL = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from hal.robot import RobotModel
    from sim.camera import SimCamera
    from sim.experiments.demo import teach_goal
    from sim.world import SimWorld

    desired, _ = teach_goal(Q_GOAL, "analytic", tmp_path_factory.mktemp("d"))
    world = SimWorld("ur5e")
    world.reset(q=Q_GOAL + np.array([0.1, 0.05, -0.05, 0.05, -0.05, 0.2]))
    uv_start = SimCamera(world, "analytic").project().uv
    return desired, RobotModel.load("ur5e"), uv_start


def _vision(desired):
    from vision.camera_files import default_intrinsics
    from vision.logic import VisionLogic
    from vision.pipeline import VisionPipeline

    return VisionLogic(VisionPipeline(default_intrinsics("ur5e"), desired=desired))


def test_vision_logic_dots_to_features(setup):
    desired, _robot, uv = setup
    logic = _vision(desired)
    out = logic.step(DotPixelsMsg(1, 10.0, 640, 480, True, uv))
    assert out.valid and out.lost_reason == "" and out.image_seq == 1 and out.image_stamp == 10.0
    assert out.s.shape == (6,) and out.L.shape == (6, 6) and (out.depths > 0).all()
    decode(out.encode())
    lost = logic.step(DotPixelsMsg(2, 11.0, 640, 480, False, uv[:3]))
    assert not lost.valid and lost.lost_reason.startswith("out_of_image")
    wrong = logic.step(DotPixelsMsg(3, 12.0, 320, 240, True, uv))
    assert not wrong.valid and "320x240" in wrong.lost_reason


def test_vision_logic_images_raw_jpeg_and_corrupt(setup):
    from vision.synthetic import render_discs

    desired, _robot, uv = setup
    logic = _vision(desired)
    image = render_discs(uv, 7.0, (640, 480))
    for enc in ("raw", "jpeg", "png"):
        out = logic.step(ImageMsg.from_array(1, 1.0, image, enc))
        assert out.valid, (enc, out.lost_reason)
    msg = ImageMsg.from_array(1, 1.0, image, "jpeg")
    broken = ImageMsg(2, 2.0, msg.width, msg.height, msg.channels, "jpeg", msg.data[:200])
    out = logic.step(broken)
    assert not out.valid and out.lost_reason.startswith("detection_failed")
    blank = logic.step(ImageMsg.from_array(3, 3.0, np.zeros((480, 640), np.uint8)))
    assert not blank.valid and blank.lost_reason


def _features(logic_vision, uv, seq):
    return logic_vision.step(DotPixelsMsg(seq, float(seq), 640, 480, True, uv))


def _armed(logic):
    logic.on_hal_status(HalStatus(1, 0.0, "armed", "active", logic.controller_id, "", 0, 1))


def _controller_logic(robot, desired, *, armed=True, variant="full", **options):
    """A ControllerLogic of the full method (or ``variant``) at 100 Hz, gain 1, for controller id
    "me" (armed for it unless ``armed=False``); ``options`` go to :class:`ControllerLogic`."""
    servo = build_servo(robot, variant, 100.0, 1.0, desired.s_star)
    logic = ControllerLogic(servo, robot.camera_jacobian, "me", desired.s_star, **options)
    if armed:
        _armed(logic)
    return logic


def _logic_at_goal(setup, **options):
    """A ControllerLogic (``options``: :func:`_controller_logic`'s), a joint state at rest at
    the goal and the feature set of the start's view: (logic, state, fs)."""
    desired, robot, uv = setup
    logic = _controller_logic(robot, desired, **options)
    return logic, JointStateMsg(1, 0.0, Q_GOAL, np.zeros(6)), _features(_vision(desired), uv, 1)


def test_controller_logic_waits_until_armed_for_itself(setup):
    logic, state, fs = _logic_at_goal(setup, armed=False)
    c = logic.step(0.0, None, -np.inf, fs, 0.0)
    assert c.mode == "waiting" and not c.command.any()
    c = logic.step(0.0, state, 0.0, fs, 0.0)
    assert c.mode == "waiting" and "not armed" in c.reason and not c.command.any()
    logic.on_hal_status(HalStatus(1, 0.0, "armed", "active", "somebody-else", "", 0, 1))
    assert not logic.step(0.01, state, 0.01, fs, 0.01).command.any()
    _armed(logic)
    t, cmd = 0.0, None
    for k in range(50):
        t = 0.02 + 0.01 * k
        cmd = logic.step(t, state, t, fs, t)
    assert cmd.mode == "running" and np.linalg.norm(cmd.command) > 1e-3 and cmd.source_stamp == fs.image_stamp
    assert logic.events and logic.events[0]["kind"] == "push"
    status = decode(logic.status(5, cmd.command).encode(), ControllerStatus)
    assert status.stack == ("centre",) and status.feature_error > 0 and status.event_count == len(logic.events)


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_controller_program_runs_every_variant(setup, variant):
    """``vservo controller --variant V`` for each of the six: armed, the logic pushes its first
    task and runs, every command finite."""
    desired, robot, uv = setup
    logic = _controller_logic(robot, desired, variant=variant)
    state = JointStateMsg(1, 0.0, Q_GOAL + 0.05, np.zeros(6))
    fs = _features(_vision(desired), uv, 1)
    cmd = None
    for k in range(50):
        t = 0.01 * k
        cmd = logic.step(t, state, t, fs, t)
    assert cmd.mode == "running" and np.all(np.isfinite(cmd.command)), (variant, cmd.reason)
    assert logic.events and logic.events[0]["kind"] == "push"


def _running_logic(setup, **options):
    """A ControllerLogic armed and running on fresh inputs for 1 s at 100 Hz (t, state, fs, last command)."""
    logic, state, fs = _logic_at_goal(setup, **options)
    t = 0.0
    for _ in range(100):
        t += 0.01
        last = logic.step(t, state, t, fs, t).command
    assert np.linalg.norm(last) > 1e-3
    return logic, t, state, fs


def test_controller_logic_defaults_are_a_few_periods_of_each_producer(setup):
    desired, robot, _uv = setup
    logic = _controller_logic(robot, desired)
    assert logic.feature_timeout == pytest.approx(2 / 30.0) and logic.state_timeout == pytest.approx(5 / 100.0)


def test_controller_logic_brakes_at_once_on_stale_features_then_resumes_from_the_measured_velocity(setup):
    logic, t, state, fs = _running_logic(setup, feature_timeout=0.055)
    t_last = t  # the last feature set arrives at t
    modes = []
    for _ in range(8):
        t += 0.01
        c = logic.step(t, state, t, fs, t_last)
        modes.append((round(t - t_last, 3), c.mode, float(np.abs(c.command).max())))
    # fresh up to 0.05 s, then zero at once (the HAL brakes at its deceleration limit), not a ramp
    assert [m for _age, m, _v in modes] == ["running"] * 5 + ["stopping"] * 3, modes
    assert all(v > 0 for _age, m, v in modes[:5]) and all(v == 0.0 for _age, m, v in modes[5:]), modes
    assert "old (timeout 0.055 s)" in logic.reason
    # features again, the arm still moving at v: the law resumes from v (the smoother restarted there)
    v = np.full(6, 0.01)
    moving = JointStateMsg(2, 0.0, Q_GOAL, v)
    t += 0.01
    c = logic.step(t, moving, t, fs, t)
    assert c.mode == "running"
    j_max = logic.servo.smoother.limits.j_max  # one jerk-limited period from v at rest acceleration; from 0 it would be 0.01 off
    assert np.all(np.abs(c.command - v) <= j_max * 0.01**2), c.command


def test_controller_logic_brakes_when_visions_token_disappears_without_waiting_for_the_timeout(setup):
    logic, t, state, fs = _running_logic(setup, feature_timeout=0.25)
    logic.on_vision_liveliness(False, t + 0.001)  # the last feature set came at t
    c = logic.step(t + 0.01, state, t + 0.01, fs, t)
    assert c.mode == "stopping" and not c.command.any() and "liveliness token disappeared" in c.reason
    logic.on_vision_liveliness(True, t + 0.5)  # back: a feature set received after the loss is fresh
    for k in range(10):  # resumes continuously from the arm's velocity (at rest here)
        c = logic.step(t + 0.52 + 0.01 * k, state, t + 0.52 + 0.01 * k, fs, t + 0.51 + 0.01 * k)
        assert c.mode == "running"
    assert c.command.any()


def test_controller_logic_brakes_at_once_on_a_stale_joint_state(setup):
    logic, t, state, fs = _running_logic(setup, state_timeout=0.05)
    c = logic.step(t + 0.04, state, t, fs, t + 0.04)
    assert c.mode == "running" and c.command.any()
    c = logic.step(t + 0.06, state, t, fs, t + 0.06)
    assert c.mode == "stopping" and not c.command.any() and "joint state is 0.060 s old" in c.reason


def test_controller_logic_ramps_to_zero_when_vision_says_the_target_is_lost(setup):
    """A live vision's invalid feature set (target lost) is a hold, jerk-limited, not a brake."""
    desired, robot, _uv = setup
    logic, t, state, _fs = _running_logic(setup)
    lost = FeatureSetMsg(9, 0.0, 9, 0.0, False, "too_few_dots: 3 found", np.zeros(6), np.zeros((6, 6)), np.zeros((0, 2)), np.zeros(0))
    cmds = []
    for _ in range(100):
        t += 0.01
        c = logic.step(t, state, t, lost, t)
        cmds.append(c.command)
    assert c.mode == "stopping" and "too_few_dots" in c.reason
    assert np.abs(cmds[-1]).max() < 1e-9 and np.abs(cmds[0]).max() > 0  # a ramp, not a step
    steps = np.abs(np.diff(np.array(cmds), axis=0)).max(axis=1)
    assert steps.max() <= robot.a_max.max() * 0.01 * 1.0001


def test_loop_clock_counts_late_cycles_and_measures_rate():
    now = [0.0]
    clock = LoopClock(100.0, clock=lambda: now[0])
    assert clock.period == pytest.approx(0.01)
    for _ in range(5):
        now[0] += 0.002
        clock.tick()
    assert clock.rate_hz_measured == pytest.approx(500.0)
    now[0] = 1.0  # far past the deadline
    clock.sleep()
    assert clock.late_cycles == 1 and clock.slack < 0
    with pytest.raises(ValueError):
        LoopClock(0.0)


def _args(**kw):
    from hal.runtime.config import add_zenoh_arguments

    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    argv = []
    for k, v in kw.items():
        for item in v if isinstance(v, list) else [v]:
            argv += [f"--{k}", str(item)]
    return p.parse_args(argv)


def test_config_from_args_keeps_multicast_off_and_uses_endpoints(tmp_path):
    from hal.runtime.config import config_from_args

    conf = config_from_args(_args(connect="tcp/127.0.0.1:7447", listen="tcp/127.0.0.1:7448"), "hal")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    conf = config_from_args(_args(config=f, mode="client"), "vision")
    assert json.loads(conf.get_json("mode")) == "client" and json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_shipped_example_configs_load_with_multicast_off():
    from pathlib import Path

    from hal.runtime.config import make_config

    files = sorted((Path(__file__).resolve().parents[1] / "hal" / "runtime").glob("zenoh_*.json5"))
    assert len(files) >= 4
    for f in files:
        conf = make_config(mode="client" if "client" in f.name else "peer", config_file=f)
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False, f.name


def test_tls_needs_tls_endpoints_and_certificates(tmp_path):
    from hal.runtime.access import MissingCertificate
    from hal.runtime.config import ZenohConfigError, config_from_args

    with pytest.raises(ZenohConfigError, match="tls/"):
        config_from_args(_args(tls=tmp_path, connect="tcp/127.0.0.1:7447"), "hal")
    with pytest.raises(MissingCertificate, match="vservo certs"):
        config_from_args(_args(tls=tmp_path), "hal")


def test_access_control_rules_grant_each_key_to_its_owner_only():
    from hal.runtime.access import access_control_rules
    from hal.runtime.keys import Keys

    keys = Keys("r")
    acl = access_control_rules(keys)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects_of = {}
    for pol in acl["policies"]:
        for rid in pol["rules"]:
            subjects_of.setdefault(rid, set()).update(pol["subjects"])

    def may_put(identity, key):
        import zenoh

        for rid, rule in rules.items():
            if "put" not in rule["messages"] or "ingress" not in rule["flows"] or rule["permission"] != "allow":
                continue
            subjects = subjects_of.get(rid, set())
            if not ({identity, "authenticated"} & subjects) and identity != "router":
                continue
            if identity == "router" and not ({"router", "authenticated"} & subjects):
                continue
            if any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key)) for ke in rule["key_exprs"]):
                return True
        return False

    assert may_put("controller", keys.command) and may_put("controller", keys.arm_request)
    assert not any(may_put(i, keys.command) for i in ("hal", "vision", "camera", "monitor"))
    assert may_put("hal", keys.joint_state)
    assert not any(may_put(i, keys.joint_state) for i in ("controller", "vision", "camera", "monitor"))
    assert may_put("vision", keys.features) and not may_put("camera", keys.features)
    assert may_put("camera", keys.image) and may_put("hal", keys.image)
    assert not may_put("router", keys.command)  # peer to peer; through a router: tests/test_signing.py


def test_certs_are_signed_by_the_ca_with_the_identity_as_common_name(tmp_path):
    import ipaddress

    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from hal.runtime.certs import generate

    files = generate(tmp_path, ["controller", "hal"], ["localhost", "127.0.0.1", "10.0.0.2"])
    assert all(f.exists() for f in files)
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ("controller", "hal"):
        cert = x509.load_pem_x509_certificate((tmp_path / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert san.get_values_for_type(x509.DNSName) == ["localhost"]
        assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("10.0.0.2")}
        usage = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.SERVER_AUTH in usage and ExtendedKeyUsageOID.CLIENT_AUTH in usage
        assert (tmp_path / f"{name}.key").stat().st_mode & 0o077 == 0
    if shutil.which("openssl"):  # and a second opinion, where the command exists
        proc = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.pem"), str(tmp_path / "hal.pem")], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_certs_refuse_an_output_path_that_is_a_file(tmp_path):
    from hal.runtime.certs import CertificateError, generate

    target = tmp_path / "not-a-dir"
    target.write_text("x")
    with pytest.raises(CertificateError, match="not a directory"):
        generate(target, ["hal"])


def test_recorder_decodes_every_sample_into_the_foxglove_view_and_never_raises(setup):
    """The demo's recorder without Zenoh: fake samples in, the view's channels and the
    in-memory history out; undecodable payloads and view failures are counted, not raised."""
    import foxglove

    from hal.runtime.keys import Keys
    from sim.experiments.foxglove_view import FoxgloveView, RobotInfo
    from sim.experiments.record import ZenohRecorder
    from vision.camera_files import default_intrinsics

    desired, robot, uv = setup

    class Payload:
        def __init__(self, data):
            self.data = data

        def to_bytes(self):
            return self.data

    class Sample:
        def __init__(self, data):
            self.payload = Payload(data)

    class Session:
        def declare_subscriber(self, key, callback):
            self.key, self.callback = key, callback
            return self

        def undeclare(self):
            self.undeclared = True

    session = Session()
    view = FoxgloveView(foxglove.Context(), RobotInfo.from_model(robot), default_intrinsics("ur5e"), desired)
    rec = ZenohRecorder(session, Keys("t"), view)
    assert session.key == "vservo/t/**"
    q = np.asarray(robot.q_min) + 0.5 * (np.asarray(robot.q_max) - np.asarray(robot.q_min))
    status = ControllerStatus(1, 1.0, "c", "running", "", ("centre",), np.array([0.1]), np.zeros(1), np.zeros(1), 0.1, 0.0, 0, "[]")
    for msg in (JointStateMsg(1, 1.0, q, np.zeros(6)), status, HalStatus(1, 1.0, "armed", "active", "c", "", 0, 1)):
        session.callback(Sample(msg.encode()))
    session.callback(Sample(b"not a vservo message"))
    session.callback(Sample(JointStateMsg(2, 1.0, np.zeros(7), np.zeros(7)).encode()))  # 7 joints: no normalised / tf
    assert rec.received == 4 and rec.undecodable == 1 and rec.view_errors == 0
    assert len(rec.joint_states) == 2 and rec.latest_status() == status and rec.hal_status.gate == "armed"
    assert view.counts["/joints/state"] == 2 and view.counts["/joints/normalised"] == 1 and view.counts["/tf"] == 1
    assert view.counts["/controller/stack"] == 1 and view.counts["/hal/status"] == 1

    def broken(msg, t_ns):
        raise RuntimeError("mapping bug")

    view.handle = broken
    session.callback(Sample(status.encode()))  # the callback swallows it and says so
    assert rec.view_errors == 1 and rec.last_view_error == "RuntimeError: mapping bug"
    rec.close()
    rec.close()
    assert session.undeclared
    session.callback(Sample(status.encode()))
    assert rec.received == 5  # nothing taken after close


def _run_logic(logic, t, n, state, fs, fs_rx=None):
    cmds = []
    for _ in range(n):
        t += 0.01
        cmds.append(logic.step(t, state, t, fs, t if fs_rx is None else fs_rx))
    return t, cmds


def test_controller_logic_holds_on_absurd_but_finite_feature_sets_and_never_moves(setup):
    """Feature sets marked valid with s = 1000, depths of 1 km, an L inconsistent with s:
    a hold with the reason, the command stays zero from rest."""
    from dataclasses import replace

    from controller.logic import check_features

    desired, robot, uv = setup
    good = _features(_vision(desired), uv, 1)
    assert check_features(good) == ""
    bad_sets = {
        "centroid": replace(good, s=np.full(6, 1000.0)),
        "depths": replace(good, depths=np.full(good.depths.size, 1000.0)),
        "alpha": replace(good, s=good.s + np.array([0, 0, 7.0, 0, 0, 0])),
        "L scaled": replace(good, L=good.L * 50.0),
        "L rows swapped": replace(good, L=good.L[[1, 0, 2, 3, 4, 5]]),
        "s shifted against L": replace(good, s=good.s + np.array([0.2, 0, 0, 0, 0, 0])),
    }
    for what, fs in bad_sets.items():
        reason = check_features(fs)
        assert reason.startswith("invalid_features"), (what, reason)
        logic = _controller_logic(robot, desired)
        state = JointStateMsg(1, 0.0, Q_GOAL, np.zeros(6))
        _t, cycles = _run_logic(logic, 0.0, 50, state, fs)
        assert all(not c.command.any() for c in cycles), what
        assert cycles[-1].mode == "stopping" and cycles[-1].reason.startswith("invalid_features"), (what, cycles[-1].reason)
    assert logic.rejected_features == 50


def test_controller_logic_holds_on_joint_states_outside_the_limits(setup):
    _desired, robot, _uv = setup
    logic, good, fs = _logic_at_goal(setup)
    t, cycles = _run_logic(logic, 0.0, 100, good, fs)
    moving = np.abs(cycles[-1].command).max()
    assert moving > 1e-3
    crazy = JointStateMsg(2, 0.0, Q_GOAL + np.array([0, 0, 50.0, 0, 0, 0]), np.zeros(6))
    t, cycles = _run_logic(logic, t, 300, crazy, fs)
    assert all("joint 2" in c.reason and c.mode == "stopping" for c in cycles)
    steps = np.abs(np.diff(np.array([c.command for c in cycles]), axis=0)).max()
    assert steps <= robot.a_max.max() * 0.01 * 1.0001  # ramped down, jerk-limited
    assert np.abs(cycles[-1].command).max() < 1e-9
    fast = JointStateMsg(3, 0.0, Q_GOAL, np.full(6, 100.0))
    c = logic.step(t + 0.01, fast, t + 0.01, fs, t + 0.01)
    assert "velocity limit" in c.reason and not np.abs(c.command).max() > moving


def test_controller_logic_re_armed_keeps_its_stack_and_restarts_from_rest(setup):
    _desired, robot, _uv = setup
    logic, state, fs = _logic_at_goal(setup)
    t, cycles = _run_logic(logic, 0.0, 300, state, fs)
    stack_before, events_before = logic.servo.stack, len(logic.events)
    assert np.abs(cycles[-1].command).max() > 1e-3
    logic.on_hal_status(HalStatus(2, 0.0, "disarmed", "active", "me", "no command for 0.210 s (timeout 0.2 s)", 0, 1,
                                  "no command for 0.210 s (timeout 0.2 s)", False, "resume waits for the back-off", True))  # fmt: skip
    t, cycles = _run_logic(logic, t, 10, state, fs)
    assert all(not c.command.any() for c in cycles) and "no command for 0.210 s" in cycles[-1].reason and "back-off" in cycles[-1].reason
    _armed(logic)  # the recovery rule re-armed the HAL for this controller
    t, cycles = _run_logic(logic, t, 5, state, fs)
    assert logic.servo.stack == stack_before and len(logic.events) == events_before  # no fresh start
    first = np.abs(cycles[0].command).max()
    assert 0 < first <= robot.a_max.max() * 0.01 * 1.0001  # from rest, within one cycle's acceleration


def test_desired_features_are_checked_at_load(tmp_path, setup):
    from vision.desired import DesiredFormatError, load_desired

    desired, _robot, _uv = setup
    path = tmp_path / "d.json"
    desired.save(path)
    assert load_desired(str(path)).s_star.shape == (6,)
    data = json.loads(path.read_text())
    for field, value in (("s_star", [float("nan")] * 6), ("s_star", [0.0] * 5), ("area_ref", -1.0), ("uv", [[1, 2]])):
        path.write_text(json.dumps({**data, field: value}))
        with pytest.raises(DesiredFormatError):
            load_desired(str(path))
    with pytest.raises(DesiredFormatError, match="missing"):
        load_desired(str(tmp_path / "missing.json"))


def test_vision_logic_refuses_dot_pixels_outside_the_image(setup):
    desired, _robot, uv = setup
    logic = _vision(desired)
    outside = uv.copy()
    outside[0] = (5000.0, -300.0)
    out = logic.step(DotPixelsMsg(1, 1.0, 640, 480, True, outside))
    assert not out.valid and out.lost_reason.startswith("invalid_pixels")


def test_endpoints_and_secure_defaults(tmp_path):
    from hal.runtime.config import ZenohConfigError, check_endpoint, config_from_args, is_loopback_endpoint

    assert check_endpoint("tcp/10.0.0.1:7447") == ("tcp", "10.0.0.1:7447")
    for bad in ("garbage", "tcp/nohostport", "tcp/1.2.3.4:70000", "carrier-pigeon/x:1"):
        with pytest.raises(ZenohConfigError):
            check_endpoint(bad)
    assert is_loopback_endpoint("tcp/127.0.0.1:0") and is_loopback_endpoint("tcp/[::1]:7447") and is_loopback_endpoint("tcp/localhost:1")
    assert not is_loopback_endpoint("tcp/0.0.0.0:7447") and not is_loopback_endpoint("tcp/10.1.2.3:7447")

    def args(**kw):
        base = dict(robot="arm", mode=None, connect=[], listen=[], config=None, tls=None, identity=None, no_acl=False, insecure=False)
        return argparse.Namespace(**{**base, **kw})

    config_from_args(args(), "hal")  # loopback by default
    config_from_args(args(connect=["tcp/10.1.2.3:7447"]), "hal")  # connecting out is fine
    with pytest.raises(ZenohConfigError, match="--insecure") as exc:
        config_from_args(args(listen=["tcp/0.0.0.0:7447"]), "hal")
    assert exc.value.usage
    config_from_args(args(listen=["tcp/0.0.0.0:7447"], insecure=True), "hal")
    cfg = tmp_path / "open.json5"
    cfg.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:7447"] } }')
    with pytest.raises(ZenohConfigError, match="--insecure"):
        config_from_args(args(config=cfg), "hal")
    with pytest.raises(ZenohConfigError, match="--insecure"):  # a router listens on [::]:7447 unless told otherwise
        config_from_args(args(), "router", mode="router")
    with pytest.raises(ZenohConfigError) as exc:
        config_from_args(args(config=tmp_path / "nope.json5"), "hal")
    assert not exc.value.usage


def test_third_party_info_is_hidden_unless_verbose():
    import io
    import logging

    from hal.runtime.node import setup_logging

    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    stream = io.StringIO()
    try:
        root.handlers = [logging.StreamHandler(stream)]
        setup_logging(False)
        logging.getLogger("OpenGL.acceleratesupport").info("No OpenGL_accelerate module loaded")
        logging.getLogger("canopen.sdo").warning("sdo timeout")
        logging.getLogger("vservo.hal").info("gate disarmed -> armed")
        text = stream.getvalue()
        assert "OpenGL_accelerate" not in text and "sdo timeout" in text and "gate disarmed" in text
        setup_logging(True)
        logging.getLogger("OpenGL.acceleratesupport").info("No OpenGL_accelerate module loaded")
        assert "OpenGL_accelerate" in stream.getvalue()
    finally:
        root.handlers = saved
        root.setLevel(level)


def test_controller_logic_sends_the_command_before_its_bookkeeping_and_the_same_command(setup):
    """``send`` gets the law's command before the cycle decides for the next ones (events,
    statuses), and the commands equal those of a logic run without it, cycle by cycle."""
    desired, robot, uv = setup
    fs = _features(_vision(desired), uv, 1)
    state = JointStateMsg(1, 0.0, Q_GOAL + 0.02, np.zeros(6))
    with_send, without = _controller_logic(robot, desired), _controller_logic(robot, desired)
    order: list[str] = []
    decide = with_send.servo._decide

    def decide_spy(*args, **kw):
        order.append("decide")
        return decide(*args, **kw)

    with_send.servo._decide = decide_spy
    sent: list[tuple[np.ndarray, float]] = []

    def send(command, source_stamp):
        order.append("send")
        sent.append((command.copy(), source_stamp))

    t = 0.0
    for _ in range(60):
        t += 0.01
        a = with_send.step(t, state, t, fs, t, send)
        b = without.step(t, state, t, fs, t)
        assert a.sent and not b.sent
        np.testing.assert_array_equal(sent[-1][0], a.command)
        np.testing.assert_array_equal(a.command, b.command)
        assert sent[-1][1] == a.source_stamp == fs.image_stamp
    assert order[:2] == ["send", "decide"] and order.count("send") == 60
    assert np.linalg.norm(sent[-1][0]) > 1e-3
    # a cycle that does not run the law (stale joint state) leaves the sending to the caller
    c = with_send.step(t + 1.0, state, t, fs, t + 1.0, send)
    assert not c.sent and c.mode == "stopping" and len(sent) == 60
