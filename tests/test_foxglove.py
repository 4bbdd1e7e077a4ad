"""The recording and the live view (sim.experiments.foxglove_view, record, replay, viz): vservo
messages as Foxglove messages, in an MCAP file the official reader opens and on the Foxglove
WebSocket a client subscribes to; the layout; the program logs; ``vservo replay``."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from controller.messages import ControllerStatus
from hal.messages import (
    DotPixelsMsg,
    HalStatus,
    ImageMsg,
    JointStateMsg,
    JointVelocityCommand,
)
from hal.runtime.health import NodeHealth
from vision.messages import FeatureSetMsg

mcap_reader = pytest.importorskip("mcap.reader")
mcap_protobuf = pytest.importorskip("mcap_protobuf.decoder")
foxglove = pytest.importorskip("foxglove")

Q_GOAL = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
Q = Q_GOAL + np.array([0.1, -1.35, -0.05, 0.05, -0.05, 0.2])  # shoulder lift in its lower avoidance band


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from hal.robot import RobotModel
    from sim.experiments.demo import teach_goal
    from vision.camera_files import default_intrinsics

    desired, _ = teach_goal(Q_GOAL, "analytic", tmp_path_factory.mktemp("d"))
    return RobotModel.load("ur5e"), default_intrinsics("ur5e"), desired


def make_view(context, setup, **kw):
    from sim.experiments.foxglove_view import FoxgloveView, RobotInfo

    robot, intrinsics, desired = setup
    return FoxgloveView(context, RobotInfo.from_model(robot, rho=0.1), intrinsics, desired, **kw)


def _event(index, kind, task, t):
    nan_when_holding = float("nan") if kind == "hold" else 0.0
    return {"index": index, "time_s": t, "kind": kind, "task": task, "reason": f"{kind} {task}", "level": 0, "cost": 0.0,
            "predicted_cost": nan_when_holding, "criteria": {}}


def sample_messages(desired, stamp0: float, *, analytic: bool = False):
    """One message of every kind the programs publish, in a plausible run order."""
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    image[200:280, 300:340] = (255, 255, 255)
    s = np.asarray(desired.s_star) + np.array([0.01, -0.02, 0.1, 0.0, 0.0, 0.0])
    uv = np.asarray(desired.uv) + 3.0
    events = [_event(0, "push", "centre", 0.0), _event(1, "push", "alpha", 1.0), _event(2, "remove", "alpha", 1.5),
              _event(3, "hold", "", 2.0), _event(4, "resume", "", 2.5)]  # fmt: skip
    camera = DotPixelsMsg(1, stamp0, 640, 480, True, uv) if analytic else ImageMsg.from_array(1, stamp0, image)
    return [
        JointStateMsg(1, stamp0, Q, np.full(6, 0.01)),
        camera,
        FeatureSetMsg(1, stamp0 + 0.01, 1, stamp0, True, "", s, np.eye(6), uv, np.full(4, 0.45)),
        FeatureSetMsg(2, stamp0 + 0.02, 2, stamp0, False, "3 dots found, 4 expected", np.zeros(6), np.zeros((6, 6)), np.zeros((3, 2)), np.full(3, 0.4)),
        JointVelocityCommand(1, stamp0 + 0.02, "ctl", np.full(6, -0.02)),
        ControllerStatus(1, stamp0 + 0.03, "ctl", "stopping", "target lost", ("centre",), np.array([0.02]), np.array([0.3]),
                         np.array([0.004]), 0.05, 0.12, len(events), json.dumps(events)),
        HalStatus(1, stamp0 + 0.03, "armed", "active", "ctl", "", 0, 1),
        NodeHealth(1, stamp0 + 0.04, "vision", "sid", "running", 29.5, 30.0, 0, 0, "", 3.0),
    ]


def write_recording(path: Path, setup, *, analytic: bool = False):
    from sim.experiments.foxglove_view import LogEntry, open_recording

    ctx = foxglove.Context()
    writer = open_recording(path, ctx)
    view = make_view(ctx, setup)
    t0 = time.time()
    for i, msg in enumerate(sample_messages(setup[2], t0, analytic=analytic)):
        view.handle(msg, int((t0 + 0.001 * i) * 1e9))
    view.log_entry(LogEntry("controller", t0 + 0.05, "WARNING", "vservo.controller", "target lost: holding"))
    writer.close()
    return view


def read_all(path: Path) -> dict[str, list]:
    """topic -> decoded messages (protobuf objects, or dicts for JSON), with the official
    reader and mcap-protobuf-support."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f, decoder_factories=[mcap_protobuf.DecoderFactory()])
        for schema, channel, message in reader.iter_messages():
            if channel.message_encoding == "json":
                out.setdefault(channel.topic, []).append(json.loads(message.data))
            else:
                decoder = mcap_protobuf.DecoderFactory().decoder_for(channel.message_encoding, schema)
                out.setdefault(channel.topic, []).append(decoder(message.data))
    return out


def test_every_message_kind_lands_on_a_schemad_channel_of_a_complete_mcap(tmp_path, setup):
    from sim.experiments.foxglove_view import CHANNELS

    path = tmp_path / "run.mcap"
    write_recording(path, setup)
    with open(path, "rb") as f:
        summary = mcap_reader.make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0 and summary.chunk_indexes
    topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    assert set(topics) == set(CHANNELS), set(CHANNELS) ^ set(topics)
    for topic, schema in topics.items():
        assert schema.name == CHANNELS[topic] and schema.data, topic
        assert schema.encoding == ("protobuf" if schema.name.startswith("foxglove.") else "jsonschema"), topic
    decoded = read_all(path)
    assert set(decoded) == set(CHANNELS)


def test_joints_camera_pose_and_calibration_are_mapped_with_their_units(tmp_path, setup):
    robot, intrinsics, _desired = setup
    path = tmp_path / "run.mcap"
    write_recording(path, setup)
    d = read_all(path)
    js = d["/joints/state"][0]
    assert [j.name for j in js.joints] == list(robot.joint_names)
    assert np.allclose([j.position for j in js.joints], Q) and np.allclose([j.velocity for j in js.joints], 0.01)
    assert np.allclose([j.velocity for j in d["/joints/command"][0].joints], -0.02)
    norm = d["/joints/normalised"][0]
    expected = (Q - robot.q_min) / (robot.q_max - robot.q_min)
    assert np.allclose([j["position"] for j in norm["joints"]], expected)
    assert norm["lower_band"] == 0.1 and norm["upper_band"] == pytest.approx(0.9)
    assert norm["in_band"] == [n for n, x in zip(robot.joint_names, expected) if x < 0.1 or x > 0.9] and norm["in_band"]
    tf = d["/tf"][0].transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera_optical")
    R, p = robot.camera_pose(Q)
    assert np.allclose([tf.translation.x, tf.translation.y, tf.translation.z], p)
    x, y, z, w = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
    R_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
    assert np.allclose(R_q, R, atol=1e-9)
    cal = d["/camera/calibration"][0]
    assert (cal.width, cal.height, cal.frame_id) == (640, 480, "camera_optical")
    assert np.allclose(list(cal.K), intrinsics.K.ravel())


def test_images_are_jpeg_with_detected_and_desired_dots_half_a_pixel_off(tmp_path, setup):
    import cv2

    desired = setup[2]
    for analytic in (False, True):
        path = tmp_path / f"run{analytic}.mcap"
        write_recording(path, setup, analytic=analytic)
        d = read_all(path)
        img = d["/camera/image"][0]
        assert img.format == "jpeg" and img.frame_id == "camera_optical"
        pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert pixels.shape == (480, 640, 3)
        if analytic:  # the drawing of the ideal dots: dark where the dots are
            u, v = (np.asarray(desired.uv)[0] + 3.0).round().astype(int)
            assert pixels[v, u].mean() < 80 and pixels[5, 5].mean() > 200
        want = np.asarray(desired.uv) + 0.5
        got = [(c.position.x, c.position.y) for c in d["/camera/desired_dots"][0].circles]
        assert np.allclose(got, want)
        assert [t.text for t in d["/camera/desired_dots"][0].texts] == ["1*", "2*", "3*", "4*"]
        detected = d["/camera/dots"]
        assert np.allclose([(c.position.x, c.position.y) for c in detected[0].circles], want + 3.0)
        assert len(detected[1].circles) == 3  # the lost feature set still shows its dots


def test_features_stack_errors_criteria_and_events_as_json(tmp_path, setup):
    from vision.features import feature_error

    desired = setup[2]
    path = tmp_path / "run.mcap"
    view = write_recording(path, setup)
    d = read_all(path)
    ok, lost = d["/vision/features"]
    e = feature_error(np.asarray(desired.s_star) + np.array([0.01, -0.02, 0.1, 0, 0, 0]), desired.s_star)
    assert ok["valid"] and list(ok["error"].values()) == pytest.approx(list(e))
    assert ok["error_norm"] == pytest.approx(float(np.linalg.norm(e)))
    assert not lost["valid"] and lost["lost_reason"] == "3 dots found, 4 expected"
    assert lost["error"] == {k: None for k in ("x_g", "y_g", "alpha", "a_n", "s_x", "s_y")} and lost["error_norm"] is None
    stack = d["/controller/stack"][0]
    assert stack["levels"] == [{"level": 1, "task": "centre", "error": 0.02, "c1": 0.3, "c2": 0.004}]
    assert stack["removed"] == ["alpha"] and stack["pending"] == ["area", "third_order"]
    assert stack["stack"] == "1:centre" and stack["mode"] == "stopping"
    assert stack["recent_events"] == ["2.50 s resume", "2.00 s hold", "1.50 s remove alpha", "1.00 s push alpha", "0.00 s push centre"]
    assert d["/controller/errors"][0] == {"stamp": pytest.approx(stack["stamp"]), "feature_error": 0.05, "command_norm": 0.12, "task": {"centre": 0.02}}
    assert d["/controller/criteria"][0]["c1"] == {"centre": 0.3}
    kinds = [ev["kind"] for ev in d["/controller/events"]]
    assert kinds == ["push", "push", "remove", "hold", "resume"]
    assert d["/controller/events"][3]["predicted_cost"] is None  # NaN is not JSON: null
    assert [ev["index"] for ev in view.events] == [0, 1, 2, 3, 4]
    log = d["/log"][0]
    assert log.name == "controller/vservo.controller" and log.message == "target lost: holding" and log.level == 3  # WARNING


def test_a_status_repeating_events_logs_each_event_once_and_reinsert_clears_removed(setup):
    ctx = foxglove.Context()
    view = make_view(ctx, setup)
    ev = [_event(0, "push", "centre", 0.0), _event(1, "push", "alpha", 1.0), _event(2, "remove", "alpha", 1.5)]

    def status(events, stack):
        k = len(stack)
        return ControllerStatus(1, time.time(), "c", "running", "", stack, np.zeros(k), np.zeros(k), np.zeros(k), 0.1, 0.0, len(events), json.dumps(events))

    view.handle(status(ev, ("centre",)))
    view.handle(status(ev, ("centre",)))
    assert view.counts["/controller/events"] == 3
    view.handle(status([*ev, _event(3, "reinsert", "alpha", 3.0)], ("centre", "alpha")))
    assert view.counts["/controller/events"] == 4
    assert view._removed == [] and view._pushed == ["centre", "alpha"]


def test_images_are_thinned_on_a_grid_to_the_asked_rate(setup):
    ctx = foxglove.Context()
    view = make_view(ctx, setup, image_rate_hz=5.0)
    img = ImageMsg.from_array(1, time.time(), np.zeros((48, 64), dtype=np.uint8))
    t0 = 1_000_000_000_000
    written = 0
    for k in range(300):  # 10 s of a 30 Hz camera with jitter
        jitter = int(((k * 7919) % 11 - 5) * 1e6)
        written += "/camera/image" in view.handle(img, t0 + int(k * 1e9 / 30) + jitter)
    assert 48 <= written <= 51
    every = make_view(foxglove.Context(), setup, image_rate_hz=0)
    assert all("/camera/image" in every.handle(img, t0 + k) for k in range(5))


def test_rotation_to_quaternion_round_trips_every_branch():
    from sim.experiments.foxglove_view import rotation_to_quaternion

    rng = np.random.default_rng(3)
    cases = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(50):
        q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        cases.append(q * np.sign(np.linalg.det(q)))
    for R in cases:
        x, y, z, w = rotation_to_quaternion(R)
        assert w >= 0 and math.isclose(x * x + y * y + z * z + w * w, 1.0)
        R_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])  # fmt: skip
        assert np.allclose(R_q, R, atol=1e-9)


def test_the_recording_decodes_without_vservo(tmp_path, setup):
    """A fresh interpreter that cannot import any vservo package reads every message."""
    path = tmp_path / "run.mcap"
    write_recording(path, setup)
    code = f"""
import importlib.abc, json, sys
class NoVservo(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("hal", "vision", "controller", "sim"):
            raise ImportError("vservo is not installed here: " + name)
sys.meta_path.insert(0, NoVservo())
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
factory, n, topics = DecoderFactory(), 0, set()
with open({str(path)!r}, "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        if channel.message_encoding == "json":
            json.loads(message.data)
        else:
            factory.decoder_for(channel.message_encoding, schema)(message.data)
        n += 1
        topics.add(channel.topic)
try:
    import hal
except ImportError:
    print(json.dumps({{"messages": n, "topics": sorted(topics)}}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["messages"] > 15 and "/camera/image" in result["topics"]


# ------------------------------------------------------------------------------- program logs
def test_log_follower_groups_tracebacks_and_keeps_partial_lines(tmp_path):
    from sim.experiments.foxglove_view import LogFollower

    path = tmp_path / "hal.log"
    path.write_text("2026-12-17 13:24:33,697 vservo.hal INFO armed by controller x\n2026-12-17 13:24:34,000 vservo.hal ERROR arm error\nTraceback (most recent call last):\n")
    follower = LogFollower({"hal": path})
    first = follower.poll()
    assert [(e.level, e.message) for e in first] == [("INFO", "armed by controller x")]  # the ERROR entry may grow
    assert first[0].stamp == pytest.approx(time.mktime(time.strptime("2026-12-17 13:24:33", "%Y-%m-%d %H:%M:%S")) + 0.697)
    with open(path, "a") as f:
        f.write('  File "x.py", line 1\nValueError: bad\n2026-12-17 13:24:35,5')
    assert follower.poll() == []  # the traceback still belongs to the held entry
    held = follower.poll()  # nothing new: the held entry goes out
    assert len(held) == 1 and held[0].level == "ERROR"
    assert held[0].message == 'arm error\nTraceback (most recent call last):\n  File "x.py", line 1\nValueError: bad'
    with open(path, "a") as f:
        f.write("00 vservo.hal INFO stopping (SIGINT): braking the arm")  # no newline: the program died here
    final = follower.poll(final=True)
    assert [(e.level, e.message) for e in final] == [("INFO", "stopping (SIGINT): braking the arm")]
    assert follower.poll(final=True) == []


def test_log_lines_without_a_header_are_entries_of_their_own():
    from sim.experiments.foxglove_view import parse_log_lines

    entries = parse_log_lines("vision", ["warning: something printed by a library\n", "\n"], 123.0)
    assert [(e.program, e.stamp, e.level, e.message) for e in entries] == [("vision", 123.0, "", "warning: something printed by a library")]


# ------------------------------------------------------------------------------------ layout
def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def test_the_shipped_layout_shows_only_channels_of_the_view():
    from sim.experiments.foxglove_view import CHANNELS, JSON_SCHEMAS, layout_path

    layout = json.loads(layout_path().read_text())
    panels = layout["configById"]
    assert sorted(_leaves(layout["layout"])) == sorted(panels)
    assert {p.split("!")[0] for p in panels} >= {"Image", "3D", "Plot", "StateTransitions", "RawMessages", "RosOut"}
    image = panels["Image!camera"]["imageMode"]
    assert image["imageTopic"] == "/camera/image" and image["calibrationTopic"] == "/camera/calibration"
    assert set(image["annotations"]) == {"/camera/dots", "/camera/desired_dots"}
    paths = [s["value"] for p in panels.values() for s in p.get("paths", [])] + [p["topicPath"] for p in panels.values() if "topicPath" in p]
    assert paths
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in CHANNELS, path
        if field:  # the first field of a JSON channel's path is a property of its schema
            assert field.split(".")[0].split("[")[0] in JSON_SCHEMAS[topic]["properties"], path
    assert panels["RosOut!log"]["topicToRender"] == "/log"


def test_viz_writes_the_layout(tmp_path):
    from hal.tools.cli import main

    assert main(["viz", "--write-layout", str(tmp_path / "l.json")]) == 0
    assert json.loads((tmp_path / "l.json").read_text())["configById"]


# --------------------------------------------------------------------------------- live view
#: what Foxglove's app offers (both names), what its SDK clients offer, what older clients
#: (Lichtblick before 1.22, @foxglove/ws-protocol) offer
SUBPROTOCOL_OFFERS = (("foxglove.sdk.v1", "foxglove.websocket.v1"), ("foxglove.sdk.v1",), ("foxglove.websocket.v1",))


async def _first_message_of_every_channel(port: int, expect: set[str], timeout: float,
                                          subprotocols=SUBPROTOCOL_OFFERS[0]) -> dict[str, object]:  # fmt: skip
    """Connect to the Foxglove WebSocket offering ``subprotocols``, subscribe to every channel
    advertised and decode the first message of each (protobuf through the schema the server
    sent, JSON parsed)."""
    import websockets
    from mcap.records import Schema

    factory = mcap_protobuf.DecoderFactory()
    deadline = time.monotonic() + timeout
    channels: dict[int, dict] = {}
    decoders: dict[int, object] = {}
    got: dict[str, object] = {}
    sub_ids: dict[int, int] = {}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=list(subprotocols), max_size=None) as ws:
        assert ws.subprotocol in subprotocols  # the server answers a name the client offered
        while time.monotonic() < deadline and not (expect <= set(got)):
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    new = [c for c in op["channels"] if c["id"] not in channels]
                    for c in new:
                        channels[c["id"]] = c
                        sub_ids[len(sub_ids) + 1] = c["id"]
                        if c["encoding"] == "protobuf":
                            schema = Schema(id=c["id"], name=c["schemaName"], encoding="protobuf", data=base64.b64decode(c["schema"]))
                            decoders[c["id"]] = factory.decoder_for("protobuf", schema)
                        else:
                            assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema" and json.loads(c["schema"])["title"]
                            decoders[c["id"]] = json.loads
                    ids = {cid: sid for sid, cid in sub_ids.items()}
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": ids[c["id"]], "channelId": c["id"]} for c in new]}))
                continue
            if frame[0] != 0x01:  # message data
                continue
            sub_id, _t_ns = struct.unpack_from("<IQ", frame, 1)
            cid = sub_ids[sub_id]
            topic = channels[cid]["topic"]
            if topic not in got:
                got[topic] = decoders[cid](frame[13:])
    return got


@pytest.mark.parametrize("offer", SUBPROTOCOL_OFFERS, ids=["app", "sdk", "websocket-v1-only"])
def test_live_view_serves_every_channel_to_a_websocket_client(setup, offer):
    from sim.experiments.foxglove_view import CHANNELS, LogEntry, start_live_server

    ctx = foxglove.Context()
    server = start_live_server(ctx, port=0)
    view = make_view(ctx, setup, image_rate_hz=0)
    stop = threading.Event()

    def publish():
        k = 5
        while not stop.is_set():
            t = time.time()
            for msg in sample_messages(setup[2], t):
                view.handle(msg)
            # events go out once each (a client that subscribes later sees the next ones)
            view.handle(ControllerStatus(k, t, "ctl", "running", "", ("centre",), np.array([0.02]), np.zeros(1), np.zeros(1), 0.05, 0.1,
                                         k + 1, json.dumps([_event(k, "hold" if k % 2 else "resume", "", t)])))  # fmt: skip
            k += 1
            view.log_entry(LogEntry("hal", t, "INFO", "vservo.hal", "armed"))
            stop.wait(0.05)

    feeder = threading.Thread(target=publish, daemon=True)
    feeder.start()
    try:
        got = asyncio.run(_first_message_of_every_channel(server.port, set(CHANNELS), timeout=30, subprotocols=offer))
    finally:
        stop.set()
        feeder.join(5)
        server.stop()
    assert set(got) == set(CHANNELS), set(CHANNELS) - set(got)
    assert got["/joints/state"].joints[0].name == "shoulder_pan_joint"
    assert got["/camera/image"].format == "jpeg" and len(got["/camera/desired_dots"].circles) == 4
    assert got["/controller/stack"]["levels"][0]["task"] == "centre"
    assert got["/log"].message == "armed"


def test_live_view_refuses_a_client_of_another_protocol_and_a_busy_port():
    """A client offering neither name of Foxglove's protocol gets the SDK's 400; a port in
    use is an OSError at start (the programs say it in one line)."""
    import websockets

    from sim.experiments.foxglove_view import start_live_server

    server = start_live_server(foxglove.Context(), port=0)
    try:
        async def connect():
            async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=["mqtt"]):
                pass

        with pytest.raises(websockets.exceptions.InvalidStatus, match="400"):
            asyncio.run(connect())
        with pytest.raises(OSError):
            start_live_server(foxglove.Context(), port=server.port)
    finally:
        server.stop()


# ------------------------------------------------------------------------------------ replay
def test_replay_summarises_checks_and_prints_a_recording(tmp_path, setup, capsys):
    from hal.tools.cli import main
    from sim.experiments.foxglove_view import CHANNELS

    write_recording(tmp_path / "messages.mcap", setup)
    assert main(["replay", str(tmp_path), "--check", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["problems"] == [] and set(report["summary"]["channels"]) == set(CHANNELS)
    assert main(["replay", str(tmp_path), "--topic", "/controller/events", "--limit", "2"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [x["message"]["kind"] for x in lines] == ["push", "push"]
    assert main(["replay", str(tmp_path), "--topic", "/camera/image"]) == 0
    image = json.loads(capsys.readouterr().out.splitlines()[0])["message"]
    assert image["format"] == "jpeg" and image["data"].startswith("<") and image["data"].endswith(" bytes>")


def test_replay_refuses_an_unfinished_recording(tmp_path, setup, capsys):
    from hal.tools.cli import main

    write_recording(tmp_path / "messages.mcap", setup)
    raw = (tmp_path / "messages.mcap").read_bytes()
    (tmp_path / "messages.mcap").write_bytes(raw[: len(raw) // 2])  # killed while writing: no summary, no footer
    assert main(["replay", str(tmp_path)]) == 1  # a file of the wrong kind: a runtime failure (docs/cli.md)
    err = capsys.readouterr().err
    assert "messages.mcap" in err and "unfinished recording" in err
    assert main(["replay", str(tmp_path / "nothing-here")]) == 1


def test_replay_serves_the_recording_to_a_websocket_client(tmp_path, setup):
    from sim.experiments.foxglove_view import CHANNELS
    from sim.experiments.replay import serve

    write_recording(tmp_path / "messages.mcap", setup)
    servers: list = []
    ready, done = threading.Event(), threading.Event()
    result: dict = {}

    def play():  # looped, so that a client that subscribes late still gets every channel
        result["sent"] = serve(tmp_path, port=0, loop=True, on_start=lambda s: (servers.append(s), ready.set()), should_stop=done.is_set)

    player = threading.Thread(target=play, daemon=True)
    player.start()
    try:
        assert ready.wait(20)
        got = asyncio.run(_first_message_of_every_channel(servers[0].port, set(CHANNELS), timeout=30))
    finally:
        done.set()
        player.join(10)
    assert set(got) == set(CHANNELS), set(CHANNELS) - set(got)
    assert got["/controller/events"]["kind"] == "push" and result["sent"] > len(CHANNELS)


# ----------------------------------------------------------------------------------- figures
def test_figures_draw_hold_and_resume_events(tmp_path):
    """Regression: a hold / resume in the events (target lost) made the figures fail with
    KeyError: 'hold'; now they shade the interval and draw every figure."""
    from sim.experiments.event_labels import events_after_start, hold_spans
    from sim.experiments.figures import criteria_figure, errors_figure, joints_figure, velocities_figure
    from sim.experiments.trace import RunRecord, RunResult

    record = RunRecord()
    for k in range(300):
        t = k * 0.02
        record.t.append(t)
        record.q.append(np.full(6, 0.5) + 0.1 * np.sin(t + np.arange(6)))
        record.qdot.append(np.full(6, 0.01))
        record.qdot_law.append(np.full(6, 0.01))
        record.error.append(np.full(6, 0.1 * math.exp(-t)))
        record.cost.append(0.0)
        for key in ("c1", "c2", "score"):
            getattr(record, key).append(np.full(4, np.nan))
    events = [
        {"kind": "push", "task": "centre", "time_s": 0.0, "reason": "start", "criteria": {}},
        {"kind": "push", "task": "alpha", "time_s": 1.0, "reason": "", "criteria": {}},
        {"kind": "hold", "task": "", "time_s": 2.0, "reason": "target lost", "level": -1},
        {"kind": "resume", "task": "", "time_s": 2.6, "reason": "target back", "level": -1},
        {"kind": "remove", "task": "alpha", "time_s": 3.0, "reason": "", "criteria": {"alpha": {"c1": 0.1, "c2": 0.2, "score": 0.3}}},
        {"kind": "hold", "task": "", "time_s": 5.5, "reason": "target lost", "level": -1},  # never resumed
    ]
    result = RunResult(robot="ur5e demo", variant="full", joint_names=tuple(f"j{i}" for i in range(6)), q_min=np.zeros(6), q_max=np.ones(6),
                       rho=0.1, record=record, outcome="timeout", events=events, detail="test")  # fmt: skip
    assert hold_spans(result) == [(2.0, 2.6), (5.5, pytest.approx(5.98))]
    assert [e["kind"] for e in events_after_start(result)] == ["push", "remove"]
    for path in (joints_figure([result], tmp_path / "j.png"), errors_figure([result], tmp_path / "e.png"),
                 criteria_figure(result, tmp_path / "c.png"), velocities_figure(result, tmp_path / "v.png")):  # fmt: skip
        assert path.stat().st_size > 10_000


# ------------------------------------------------------------------------ the demo's live view
@pytest.mark.multiproc
@pytest.mark.slow
def test_demo_viz_serves_every_channel_live(tmp_path):
    """``vservo demo --viz``: a WebSocket client subscribes to every channel while the run goes
    on and decodes a message of each; the run still converges and records the same channels."""
    from hal.runtime.processes import free_tcp_port
    from sim.experiments.foxglove_view import CHANNELS
    from sim.experiments.replay import check

    port = free_tcp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "hal.tools.cli", "demo", "--viz", "--viz-port", str(port), "--scenario", "offset", "--camera", "analytic",
         "--run-dir", str(tmp_path / "run"), "--timeout", "80", "--no-figures"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(ln.rstrip("\n") for ln in proc.stdout), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 90
        while not any("live view: ws://" in ln for ln in lines) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any(f"ws://127.0.0.1:{port}" in ln for ln in lines), "\n".join(lines)
        got = asyncio.run(_first_message_of_every_channel(port, set(CHANNELS), timeout=60))
        rc = proc.wait(120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        reader.join(5)
    assert set(got) == set(CHANNELS), (set(CHANNELS) - set(got), "\n".join(lines[-30:]))
    assert got["/camera/image"].format == "jpeg" and len(got["/camera/desired_dots"].circles) == 4
    assert got["/controller/stack"]["mode"] in ("waiting", "running", "stopping", "converged")
    assert rc == 0, "\n".join(lines[-40:])
    info, problems = check(tmp_path / "run")
    assert problems == [] and set(info["channels"]) == set(CHANNELS), problems
