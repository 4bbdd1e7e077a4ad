"""The programs' logic without any transport (dora-style: fake inputs in, outputs checked),
the loop clock, the Zenoh configuration, the access-control rules, certificates, the recorder."""

import argparse
import json
import shutil
import subprocess

import numpy as np
import pytest

from controller.messages import ControllerStatus
from controller.node import ControllerLogic, build_servo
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
    from vision.node import VisionLogic, default_intrinsics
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


def test_controller_logic_waits_until_armed_for_itself(setup):
    desired, robot, uv = setup
    servo = build_servo(robot, "full", 100.0, 1.0, desired.s_star)
    logic = ControllerLogic(servo, robot.camera_jacobian, "me", desired.s_star)
    state = JointStateMsg(1, 0.0, Q_GOAL, np.zeros(6))
    fs = _features(_vision(desired), uv, 1)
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


def test_controller_logic_ramps_to_zero_on_stale_or_lost_features(setup):
    desired, robot, uv = setup
    servo = build_servo(robot, "full", 100.0, 1.0, desired.s_star)
    logic = ControllerLogic(servo, robot.camera_jacobian, "me", desired.s_star, feature_timeout=0.25)
    _armed(logic)
    state = JointStateMsg(1, 0.0, Q_GOAL, np.zeros(6))
    fs = _features(_vision(desired), uv, 1)
    t = 0.0
    for _ in range(100):
        t += 0.01
        last = logic.step(t, state, t, fs, t).command
    assert np.linalg.norm(last) > 1e-3
    # features stop arriving at t: stale after 0.25 s, then a smooth ramp to zero
    t_stop, cmds, modes = t, [last], []
    for _ in range(200):
        t += 0.01
        c = logic.step(t, state, t, fs, t_stop)
        cmds.append(c.command)
        modes.append(c.mode)
    assert modes[10] == "running" and modes[-1] == "stopping" and "old" in logic.reason
    assert np.abs(cmds[-1]).max() < 1e-9
    steps = np.abs(np.diff(np.array(cmds), axis=0)).max(axis=1)
    assert steps.max() <= robot.a_max.max() * 0.01 * 1.0001
    # a target-lost feature set holds the same way and says why
    lost = FeatureSetMsg(9, 0.0, 9, 0.0, False, "too_few_dots: 3 found", np.zeros(6), np.zeros((6, 6)), np.zeros((0, 2)), np.zeros(0))
    c = logic.step(t + 0.01, state, t + 0.01, lost, t + 0.01)
    assert c.mode == "stopping" and "too_few_dots" in c.reason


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
    assert may_put("router", keys.command)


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
    from vision.node import default_intrinsics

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
