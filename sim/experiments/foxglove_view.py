"""vservo messages as Foxglove messages: the one core of the recording and of the live view.

Transport-free: :class:`FoxgloveView` takes *decoded* vservo messages (from Zenoh, from a
test, from anywhere), maps them to Foxglove's well-known protobuf messages or to JSON
messages with a JSON schema, and logs them on the channels of one ``foxglove.Context``.
Whatever sinks that context has get them: an MCAP file (:func:`open_recording`, the demo's
``messages.mcap``), the WebSocket server of the live view (:func:`start_live_server`,
``vservo demo --viz`` and ``vservo viz``), or both at once.

Channels (:data:`CHANNELS`; every one has a schema; the protobuf ones are Foxglove's own;
docs/recordings.md describes them field by field):

- ``/camera/image`` ``foxglove.CompressedImage``: the camera (ImageMsg, JPEG, thinned to
  ``image_rate_hz``); with the analytic camera, a drawing of its ideal dots (DotPixelsMsg);
- ``/camera/calibration`` ``foxglove.CameraCalibration``: the intrinsics, with every image;
- ``/camera/dots`` ``foxglove.ImageAnnotations``: the detected dots (FeatureSetMsg.uv);
- ``/camera/desired_dots`` ``foxglove.ImageAnnotations``: the taught dots, with every image;
- ``/joints/state`` ``foxglove.JointStates``: positions [rad], velocities [rad/s] (JointStateMsg);
- ``/joints/command`` ``foxglove.JointStates``: commanded velocities [rad/s] (JointVelocityCommand);
- ``/joints/normalised`` ``vservo.JointsNormalised`` (JSON): positions in [0, 1] between the
  limits, the avoidance bands ρ and 1 − ρ;
- ``/tf`` ``foxglove.FrameTransforms``: world → camera_optical, ``RobotModel.camera_pose(q)`` [m];
- ``/vision/features`` ``vservo.Features`` (JSON): s, s*, e = s − s* (alpha wrapped), depths [m];
- ``/controller/stack`` ``vservo.Stack`` (JSON): mode, tasks by level, removed, pending, last events;
- ``/controller/errors`` ``vservo.Errors`` (JSON): ‖s − s*‖, each stacked task's ‖e_i‖;
- ``/controller/criteria`` ``vservo.Criteria`` (JSON): C1, C2 of each stacked task (eq. 22-23);
- ``/controller/events`` ``vservo.StackEvent`` (JSON): each event once (push, remove,
  reinsert, hold, resume);
- ``/hal/status`` ``vservo.HalStatus`` (JSON): the HAL's gate and lifecycle;
- ``/health`` ``vservo.NodeHealth`` (JSON): every program's health, about 1 Hz each;
- ``/log`` ``foxglove.Log``: the programs' log lines (:class:`LogFollower`).

Times: each Foxglove message's ``timestamp`` is the vservo message's ``stamp`` (the
publisher's wall clock); the log time given to :meth:`FoxgloveView.handle` is the receive
time [ns since the epoch].  Pixel coordinates: vservo puts pixel centres at integers
(:mod:`vision.camera`), Foxglove's image annotations put the image's top-left corner at
(0, 0), so annotations are drawn at (u + 0.5, v + 0.5); the calibration ``K`` keeps the
OpenCV convention, as ROS and Foxglove do.
"""

from __future__ import annotations

__all__ = [
    "CHANNELS", "JSON_SCHEMAS", "PROTOBUF_CHANNELS", "FoxgloveView", "FoxgloveViewError", "LogEntry", "LogFollower",
    "RobotInfo", "event_time", "layout_path", "open_recording", "parse_log_lines", "rotation_to_quaternion",
    "start_live_server",
]

import functools
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from sim.experiments.foxglove_schemas import CHANNELS, JSON_SCHEMAS, PROTOBUF_CHANNELS
from sim.experiments.program_logs import LogEntry, LogFollower, parse_log_lines

#: the frames of ``/tf``: the camera pose is world-from-optical-frame (OpenCV: z forward,
#: x right, y down)
WORLD_FRAME = "world"
CAMERA_FRAME = "camera_optical"
#: default rate of the recorded / served camera images [Hz]: enough to see the motion,
#: small enough for a 30 s demo to stay a few MB
DEFAULT_IMAGE_RATE_HZ = 5.0
DEFAULT_JPEG_QUALITY = 80
#: events listed in each ``/controller/stack`` message (a live client that connects late
#: still sees what happened last)
RECENT_EVENTS = 8
#: the layout file shipped with the package (panels for every channel above)
LAYOUT_RESOURCE = "foxglove_layout.json"


class FoxgloveViewError(ValueError):
    """A message the view cannot map; ``topic`` says which channel, ``reason`` why."""

    def __init__(self, topic: str, reason: str) -> None:
        self.topic = topic
        self.reason = reason
        super().__init__(f"{topic}: {reason}")


def _finite(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _json_bytes(obj: dict, topic: str) -> bytes:
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as exc:  # a NaN slipped through: a bug of the mapping, say where
        raise FoxgloveViewError(topic, f"not valid JSON: {exc}") from None


def layout_path() -> Path:
    """The Foxglove layout shipped with vservo (import it in Foxglove: Layouts → Import)."""
    return Path(str(resources.files("sim.experiments").joinpath(LAYOUT_RESOURCE)))


def rotation_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (3, 3), w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


@dataclass(frozen=True)
class RobotInfo:
    """What the view needs of the robot: ``joint_names``, limits ``q_min`` / ``q_max`` (n,)
    [rad or m], the avoidance band ``rho`` [fraction of each range] and ``camera_pose``:
    q -> (R (3, 3), p (3,) [m]) world-from-optical-frame (:meth:`hal.robot.RobotModel.camera_pose`)."""

    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    camera_pose: object
    rho: float = 0.1

    @classmethod
    def from_model(cls, robot, rho: float = 0.1) -> RobotInfo:
        """From a :class:`hal.robot.RobotModel`."""
        return cls(tuple(robot.joint_names), np.asarray(robot.q_min, float), np.asarray(robot.q_max, float), robot.camera_pose, rho)


class FoxgloveView:
    """Maps decoded vservo messages to the channels of :data:`CHANNELS` on ``context``.

    :param context: the ``foxglove.Context`` whose sinks (MCAP writer, WebSocket server)
        receive the messages; its channels are all created here, so a live client sees every
        channel advertised at once.
    :param robot: :class:`RobotInfo` (joints, limits, camera pose).
    :param intrinsics: :class:`vision.camera.CameraIntrinsics` of the camera (calibration,
        and the size of the analytic camera's drawing).
    :param desired: :class:`vision.pipeline.DesiredFeatures` (desired dots, s*), or None.
    :param image_rate_hz: images (and their calibration and desired dots) at most this often
        [Hz], by receive time; 0: every image.
    :param jpeg_quality: OpenCV JPEG quality [0, 100] for raw images.

    Thread-safe: Zenoh callbacks call :meth:`handle` from their own threads.
    ``counts`` holds the number of messages logged per topic.
    """

    def __init__(self, context, robot: RobotInfo, intrinsics, desired=None, *, image_rate_hz: float = DEFAULT_IMAGE_RATE_HZ, jpeg_quality: int = DEFAULT_JPEG_QUALITY) -> None:
        import foxglove
        from foxglove import channels as fc

        from sim.experiments.trace import TASK_NAMES
        from vision.features import FEATURE_NAMES

        if image_rate_hz < 0:
            raise FoxgloveViewError("/camera/image", f"image_rate_hz must be >= 0, got {image_rate_hz}")
        self.robot = robot
        self.intrinsics = intrinsics
        self.desired = desired
        self.image_period_s = 1.0 / image_rate_hz if image_rate_hz > 0 else 0.0
        self.jpeg_quality = int(jpeg_quality)
        self.feature_names = tuple(FEATURE_NAMES)
        self.task_order = tuple(TASK_NAMES)
        self._lock = threading.Lock()
        self._next_image_ns: int | None = None
        self._events: dict[int, dict] = {}
        self._pushed: list[str] = []
        self._removed: list[str] = []
        self.counts: dict[str, int] = {t: 0 for t in CHANNELS}
        kinds = {
            "foxglove.CompressedImage": fc.CompressedImageChannel,
            "foxglove.CameraCalibration": fc.CameraCalibrationChannel,
            "foxglove.ImageAnnotations": fc.ImageAnnotationsChannel,
            "foxglove.JointStates": fc.JointStatesChannel,
            "foxglove.FrameTransforms": fc.FrameTransformsChannel,
            "foxglove.Log": fc.LogChannel,
        }
        self._channels: dict[str, object] = {t: kinds[s](t, context=context) for t, s in PROTOBUF_CHANNELS.items()}
        for topic, schema in JSON_SCHEMAS.items():
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)

    # ------------------------------------------------------------------ entry points
    def handle(self, msg, log_time_ns: int | None = None) -> list[str]:
        """Map one decoded vservo message and log it; returns the topics written (empty for
        a message the view does not show, e.g. an arm request, or a thinned image).

        :param log_time_ns: receive time [ns since the epoch] (default: now)."""
        handler = _handlers().get(type(msg))
        if handler is None:
            return []
        t_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        with self._lock:
            return handler(self, msg, t_ns)

    def log_entry(self, entry: LogEntry) -> list[str]:
        """One program log entry as a ``foxglove.Log`` on ``/log``."""
        from foxglove import messages as fm

        levels = {"DEBUG": fm.LogLevel.Debug, "INFO": fm.LogLevel.Info, "WARNING": fm.LogLevel.Warning, "ERROR": fm.LogLevel.Error, "CRITICAL": fm.LogLevel.Fatal}
        log = fm.Log(timestamp=fm.Timestamp.from_epoch_secs(entry.stamp), level=levels.get(entry.level, fm.LogLevel.Unknown),
                     message=entry.message, name=f"{entry.program}/{entry.logger}" if entry.logger else entry.program)  # fmt: skip
        with self._lock:
            return self._log("/log", log, int(entry.stamp * 1e9))

    # ------------------------------------------------------------------ mapping
    def _log(self, topic: str, message, t_ns: int) -> list[str]:
        self._channels[topic].log(message, log_time=t_ns)
        self.counts[topic] += 1
        return [topic]

    def _log_json(self, topic: str, obj: dict, t_ns: int) -> list[str]:
        self._channels[topic].log(_json_bytes(obj, topic), log_time=t_ns)
        self.counts[topic] += 1
        return [topic]

    @staticmethod
    def _stamp(stamp: float):
        from foxglove import messages as fm

        return fm.Timestamp.from_epoch_secs(max(float(stamp), 0.0))

    def _hal_status(self, msg, t_ns: int) -> list[str]:
        return self._log_fields("/hal/status", msg, ("gate", "lifecycle", "controller_id", "stop_reason", "rejected_commands", "arm_count"), t_ns)

    def _health(self, msg, t_ns: int) -> list[str]:
        fields = ("program", "state", "rate_hz", "target_rate_hz", "late_cycles", "dropped", "last_error", "uptime_s")
        return self._log_fields("/health", msg, fields, t_ns)

    def _log_fields(self, topic: str, msg, fields: Sequence[str], t_ns: int) -> list[str]:
        """``msg``'s stamp and ``fields`` as JSON on ``topic``."""
        return self._log_json(topic, {"stamp": msg.stamp, **{f: getattr(msg, f) for f in fields}}, t_ns)

    def _joint_state(self, msg, t_ns: int) -> list[str]:
        from foxglove import messages as fm

        q, v = msg.positions, msg.velocities
        names = self._joint_names(len(q))
        ts = self._stamp(msg.stamp)
        out = self._log("/joints/state", fm.JointStates(timestamp=ts, joints=[
            fm.JointState(name=n, position=float(p), velocity=float(w)) for n, p, w in zip(names, q, v)]), t_ns)  # fmt: skip
        r = self.robot
        if len(q) == len(r.q_min):
            qn = (np.asarray(q) - r.q_min) / (r.q_max - r.q_min)
            in_band = [bool(x < r.rho or x > 1.0 - r.rho) for x in qn]
            out += self._log_json("/joints/normalised", {
                "stamp": msg.stamp, "rho": r.rho, "lower_band": r.rho, "upper_band": 1.0 - r.rho,
                "joints": [{"name": n, "position": float(x), "in_band": b} for n, x, b in zip(names, qn, in_band)],
                "in_band": [n for n, b in zip(names, in_band) if b],
            }, t_ns)  # fmt: skip
            R, p = r.camera_pose(np.asarray(q, dtype=float))
            x, y, z, w = rotation_to_quaternion(R)
            tf = fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME,
                                   translation=fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                   rotation=fm.Quaternion(x=x, y=y, z=z, w=w))  # fmt: skip
            out += self._log("/tf", fm.FrameTransforms(transforms=[tf]), t_ns)
        return out

    def _joint_names(self, n: int) -> tuple[str, ...]:
        names = self.robot.joint_names
        return names if len(names) == n else tuple(f"joint_{i + 1}" for i in range(n))

    def _command(self, msg, t_ns: int) -> list[str]:
        from foxglove import messages as fm

        names = self._joint_names(len(msg.velocities))
        return self._log("/joints/command", fm.JointStates(timestamp=self._stamp(msg.stamp), joints=[
            fm.JointState(name=n, velocity=float(w)) for n, w in zip(names, msg.velocities)]), t_ns)  # fmt: skip

    def _image_due(self, t_ns: int) -> bool:
        """Thinning on a grid of ``image_period_s``: the average rate is the asked one even
        when it does not divide the camera's (a late frame does not shift the grid)."""
        period_ns = int(self.image_period_s * 1e9)
        due = self._next_image_ns
        if due is not None and t_ns < due:
            return False
        self._next_image_ns = (due if due is not None and t_ns - due < period_ns else t_ns) + period_ns
        return True

    def _image(self, msg, t_ns: int) -> list[str]:
        if not self._image_due(t_ns):
            return []
        if msg.encoding == "jpeg":
            data = msg.data
        else:
            import cv2

            try:
                pixels = msg.to_array()
            except ValueError as exc:
                raise FoxgloveViewError("/camera/image", f"image {msg.seq}: {exc}") from None
            ok, buf = cv2.imencode(".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise FoxgloveViewError("/camera/image", f"OpenCV could not JPEG-encode image {msg.seq} ({msg.width}x{msg.height})")
            data = buf.tobytes()
        return self._publish_image(data, msg.stamp, t_ns)

    def _dot_pixels(self, msg, t_ns: int) -> list[str]:
        """The analytic camera sends no pixels: draw what it sees (its ideal dots)."""
        if not self._image_due(t_ns):
            return []
        import cv2

        w, h = int(msg.width), int(msg.height)
        canvas = np.full((h, w, 3), 235, dtype=np.uint8)
        for u, v in np.asarray(msg.uv):
            cv2.circle(canvas, (round(u * 16), round(v * 16)), 8 * 16, (20, 20, 20), -1, cv2.LINE_AA, shift=4)
        text = "analytic camera: ideal dots" + ("" if msg.visible else " (some outside the view)")
        cv2.putText(canvas, text, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (90, 90, 90), 1, cv2.LINE_AA)
        ok, buf = cv2.imencode(".jpg", canvas, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise FoxgloveViewError("/camera/image", f"OpenCV could not JPEG-encode the drawing of dot set {msg.seq}")
        return self._publish_image(buf.tobytes(), msg.stamp, t_ns)

    def _publish_image(self, jpeg: bytes, stamp: float, t_ns: int) -> list[str]:
        from foxglove import messages as fm

        ts = self._stamp(stamp)
        out = self._log("/camera/image", fm.CompressedImage(timestamp=ts, frame_id=CAMERA_FRAME, data=jpeg, format="jpeg"), t_ns)
        out += self._log("/camera/calibration", self._make_calibration(ts), t_ns)
        if self.desired is not None:
            out += self._log("/camera/desired_dots", self._annotations(np.asarray(self.desired.uv), ts, desired=True), t_ns)
        return out

    def _make_calibration(self, ts=None):
        from foxglove import messages as fm

        c = self.intrinsics
        d = list(c.distortion) if c.distortion is not None else []
        return fm.CameraCalibration(
            timestamp=ts, frame_id=CAMERA_FRAME, width=int(c.width), height=int(c.height),
            distortion_model=("plumb_bob" if len(d) <= 5 else "rational_polynomial") if d else "", D=[float(x) for x in d],
            K=[c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
            R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            P=[c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        )  # fmt: skip

    def _annotations(self, uv: np.ndarray, ts, *, desired: bool):
        """Numbered circles at the dots, joined in label order (1-2-3-4)."""
        from foxglove import messages as fm

        colour = fm.Color(r=0.1, g=0.8, b=0.2, a=1.0) if desired else fm.Color(r=0.95, g=0.2, b=0.1, a=1.0)
        clear = fm.Color(r=0, g=0, b=0, a=0)
        xy = [(float(u) + 0.5, float(v) + 0.5) for u, v in uv]
        pts = [fm.Point2(x=x, y=y) for x, y in xy]
        circles = [fm.CircleAnnotation(timestamp=ts, position=p, diameter=22.0 if desired else 12.0, thickness=2.0,
                                       fill_color=clear if desired else colour, outline_color=colour) for p in pts]  # fmt: skip
        texts = [fm.TextAnnotation(timestamp=ts, position=fm.Point2(x=x + 10.0, y=y - 10.0), text=f"{i + 1}{'*' if desired else ''}",
                                   font_size=14.0, text_color=colour, background_color=fm.Color(r=1, g=1, b=1, a=0.6)) for i, (x, y) in enumerate(xy)]  # fmt: skip
        lines = [fm.PointsAnnotation(timestamp=ts, type=fm.PointsAnnotationType.LineLoop, points=pts, outline_color=colour, thickness=1.5)] if len(pts) > 1 else []
        return fm.ImageAnnotations(circles=circles, points=lines, texts=texts)

    def _named(self, values: Sequence[float] | None) -> dict[str, float | None]:
        if values is None:
            return {n: None for n in self.feature_names}
        return {n: _finite(x) for n, x in zip(self.feature_names, values)}

    def _features(self, msg, t_ns: int) -> list[str]:
        from vision.features import feature_error

        ts = self._stamp(msg.stamp)
        uv = np.asarray(msg.uv)
        out = self._log("/camera/dots", self._annotations(uv, ts, desired=False), t_ns)
        s_star = None if self.desired is None else np.asarray(self.desired.s_star, dtype=float)
        err = feature_error(msg.s, s_star) if (msg.valid and s_star is not None) else None
        out += self._log_json("/vision/features", {
            "stamp": msg.stamp, "image_seq": int(msg.image_seq), "valid": bool(msg.valid), "lost_reason": msg.lost_reason,
            "s": self._named(msg.s if msg.valid else None), "s_star": self._named(s_star), "error": self._named(err),
            "error_norm": None if err is None else _finite(np.linalg.norm(err)),
            "depths": [float(z) for z in msg.depths], "dots": len(uv),
        }, t_ns)  # fmt: skip
        return out

    def _controller_status(self, msg, t_ns: int) -> list[str]:
        new = [e for e in msg.events if e.get("index") not in self._events]
        new.sort(key=lambda e: e["index"])
        out: list[str] = []
        for e in new:
            self._events[e["index"]] = e
            task = e.get("task", "")
            if e["kind"] == "push" and task not in self._pushed:
                self._pushed.append(task)
            elif e["kind"] == "remove" and task not in self._removed:
                self._removed.append(task)
            elif e["kind"] == "reinsert" and task in self._removed:
                self._removed.remove(task)
            out += self._log_json("/controller/events", _clean_event(e), t_ns)
        for task in msg.stack:  # stacked before this view started (events missed)
            if task not in self._pushed:
                self._pushed.append(task)
        removed = [t for t in self._removed if t not in msg.stack]
        known = all(t in self.task_order for t in self._pushed)
        pending = [t for t in self.task_order if t not in self._pushed and t not in removed] if known else []
        levels = [{"level": i + 1, "task": name, "error": float(e), "c1": float(c1), "c2": float(c2)}
                  for i, (name, e, c1, c2) in enumerate(zip(msg.stack, msg.task_errors, msg.criteria_c1, msg.criteria_c2))]  # fmt: skip
        stack_line = " > ".join(f"{lv['level']}:{lv['task']}" for lv in levels) or "-"
        out += self._log_json("/controller/stack", {
            "stamp": msg.stamp, "mode": msg.mode, "reason": msg.reason, "levels": levels, "stack": stack_line,
            "removed": removed, "pending": pending, "event_count": int(msg.event_count),
            "recent_events": [f"{event_time(e):.2f} s {e['kind']} {e.get('task', '')}".rstrip()
                              for e in (self._events[i] for i in sorted(self._events)[-RECENT_EVENTS:][::-1])],
        }, t_ns)  # fmt: skip
        fe = None if msg.feature_error < 0 else _finite(msg.feature_error)
        out += self._log_json("/controller/errors", {
            "stamp": msg.stamp, "feature_error": fe, "command_norm": float(msg.command_norm),
            "task": {lv["task"]: lv["error"] for lv in levels},
        }, t_ns)  # fmt: skip
        out += self._log_json("/controller/criteria", {
            "stamp": msg.stamp, "c1": {lv["task"]: lv["c1"] for lv in levels}, "c2": {lv["task"]: lv["c2"] for lv in levels},
        }, t_ns)  # fmt: skip
        return out

    @property
    def events(self) -> list[dict]:
        """Every event seen so far, in index order."""
        with self._lock:
            return [self._events[i] for i in sorted(self._events)]


@functools.cache
def _handlers() -> dict[type, Callable]:
    """The view's handler of each message type it shows: ``handler(view, msg, t_ns)``."""
    from controller.messages import ControllerStatus
    from hal.messages import DotPixelsMsg, HalStatus, ImageMsg, JointStateMsg, JointVelocityCommand
    from hal.runtime.health import NodeHealth
    from vision.messages import FeatureSetMsg

    return {
        JointStateMsg: FoxgloveView._joint_state,
        JointVelocityCommand: FoxgloveView._command,
        ImageMsg: FoxgloveView._image,
        DotPixelsMsg: FoxgloveView._dot_pixels,
        FeatureSetMsg: FoxgloveView._features,
        ControllerStatus: FoxgloveView._controller_status,
        HalStatus: FoxgloveView._hal_status,
        NodeHealth: FoxgloveView._health,
    }


def event_time(event: dict) -> float:
    """The controller time of an event record [s]: ``time_s`` (``t`` in older controllers)."""
    value = event.get("time_s", event.get("t"))
    if value is None:
        raise FoxgloveViewError("/controller/events", f"event {event.get('index')} has no time_s: {sorted(event)}")
    return float(value)


def _clean_event(e: dict) -> dict:
    """An event of ControllerStatus.events_json, with non-finite numbers as null."""

    def clean(v):
        if isinstance(v, float):
            return _finite(v)
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return {k: clean(v) for k, v in e.items()}


# --------------------------------------------------------------------------- sinks
def open_recording(path: Path, context, *, allow_overwrite: bool = False):
    """An MCAP writer on ``context``: zstd chunks with message indexes, a summary with
    statistics, channels, schemas and chunk indexes (what ``mcap``'s reader and Foxglove
    need to seek). Close it (``.close()``) to write the summary and the footer."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    options = MCAPWriteOptions(compression=MCAPCompression.Zstd, profile="", chunk_size=1 << 20, compression_threads=0)
    return foxglove.open_mcap(Path(path), context=context, allow_overwrite=allow_overwrite, writer_options=options)


def start_live_server(context, *, host: str = "127.0.0.1", port: int = 8765, name: str = "vservo"):
    """The Foxglove WebSocket server on ``context`` (open ``ws://host:port`` in Foxglove;
    port 0: a free one, see ``server.port``), for clients of either subprotocol name,
    ``foxglove.sdk.v1`` or ``foxglove.websocket.v1`` (:class:`sim.experiments.live_server.LiveServer`)."""
    from sim.experiments.live_server import LiveServer

    return LiveServer(context, host=host, port=port, name=name)
