"""``vservo vision``: camera images (or the simulator's dot pixels) -> feature sets.

Subscribes to ``vservo/<robot>/camera/image`` (:class:`hal.messages.ImageMsg`, raw or
JPEG/PNG) and ``vservo/<robot>/camera/dots`` (:class:`hal.messages.DotPixelsMsg`, the
simulator's analytic camera; with its rendered images, vision asks it for the dots'
projection on ``camera/reference`` to label them at acquisition, :class:`VisionLogic`),
runs :class:`vision.pipeline.VisionPipeline` on each frame in its Zenoh callback while
processing is fast against the frame rate, else on the latest frame in the program's loop
(frames that arrive while one is processed are skipped, never queued; :class:`FramePacing`),
and publishes
a :class:`vision.messages.FeatureSetMsg` on ``vservo/<robot>/vision/features`` — valid, or
with the reason the target is lost.

``--teach FILE``: record the next frame as the goal (desired features JSON) and exit.

Inputs are checked at the boundary: the desired features (:func:`load_desired`: finite, the
right shapes), the intrinsics (finite, positive focal lengths, the principal point inside
the image), every frame (its size against the intrinsics, dot pixels finite and inside
the image): a bad frame gives a feature set marked invalid with the reason, never a
feature set that could move the arm.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from hal.messages import DotPixelsMsg, ImageMsg
from hal.runtime import cli_args
from hal.runtime.health import now_stamp
from vision.messages import N_FEATURES, FeatureSetMsg

log = logging.getLogger("vservo.vision")
PROGRAM = "vision"
#: a waiting program says why after this long [s]
WAITING_NOTICE_S = 5.0


class InvalidDesired(ValueError):
    """A desired-features file that cannot be a goal: ``path``, ``reason``."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"desired features {path}: {reason}")


def load_desired(path: str):
    """:class:`vision.pipeline.DesiredFeatures` from ``path``, checked: ``s_star`` (6,) finite
    with a_n* > 0 and |alpha*| <= pi, ``uv`` (4, 2) finite, area_ref and depth_ref finite and
    > 0. Raises :class:`InvalidDesired` (one line) for anything else, a missing file included."""
    from vision.exceptions import VisionError
    from vision.pipeline import DesiredFeatures

    problem = cli_args.file_problem(path)  # a FIFO would block the read for ever
    if problem:
        raise InvalidDesired(path, problem)
    try:
        desired = DesiredFeatures.load(path)
    except VisionError as exc:
        raise InvalidDesired(path, str(getattr(exc, "reason", exc))) from None
    s, uv = np.asarray(desired.s_star, float), np.asarray(desired.uv, float)
    if s.shape != (N_FEATURES,) or not np.all(np.isfinite(s)):
        raise InvalidDesired(path, f"s_star must be {N_FEATURES} finite numbers, got {s.tolist()}")
    if not s[3] > 0 or abs(s[2]) > np.pi + 1e-9:
        raise InvalidDesired(path, f"s_star has a_n* = {s[3]:g} (must be > 0) and alpha* = {s[2]:g} (must be in [-pi, pi])")
    if uv.shape != (4, 2) or not np.all(np.isfinite(uv)):
        raise InvalidDesired(path, f"uv must be 4 finite pixel pairs, got shape {uv.shape}")
    for name in ("area_ref", "depth_ref"):
        value = float(getattr(desired, name))
        if not (np.isfinite(value) and value > 0):
            raise InvalidDesired(path, f"{name} = {value!r} must be finite and > 0")
    return desired


def load_intrinsics(path: str):
    """:class:`vision.camera.CameraIntrinsics` from the JSON file ``path``, checked
    (:func:`check_intrinsics`); :class:`ValueError` naming the file for anything else: no
    such file, not a regular file, not JSON (an image given by mistake), bad values."""
    from hal.errors import VservoError
    from vision.camera import CameraIntrinsics

    problem = cli_args.file_problem(path)
    if problem:
        raise ValueError(f"intrinsics {path}: {problem}")
    try:
        intrinsics = CameraIntrinsics.load(path)
    except VservoError as exc:
        raise ValueError(f"intrinsics {path}: {exc}") from None
    check_intrinsics(intrinsics, str(path))
    return intrinsics


def check_intrinsics(intr, source: str) -> None:
    """Finite positive focal lengths [px], the principal point [px] inside the image, a
    positive size; :class:`ValueError` with the source and the value otherwise."""
    values = [intr.fx, intr.fy, intr.cx, intr.cy]
    if not all(np.isfinite(v) for v in values) or not (intr.fx > 0 and intr.fy > 0):
        raise ValueError(f"intrinsics {source}: focal lengths must be finite and > 0 and the principal point finite (fx {intr.fx}, fy {intr.fy}, cx {intr.cx}, cy {intr.cy})")
    if not (intr.width > 0 and intr.height > 0 and 0 <= intr.cx <= intr.width and 0 <= intr.cy <= intr.height):
        raise ValueError(f"intrinsics {source}: principal point ({intr.cx}, {intr.cy}) outside the {intr.width}x{intr.height} image")


def feature_message(seq: int, fs, image_seq: int, image_stamp: float) -> FeatureSetMsg:
    """The wire form of a :class:`vision.pipeline.FeatureSet`."""
    if fs.valid:
        return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, True, "", fs.s, fs.L, fs.uv, fs.depths)
    reason = fs.lost_reason or "lost"
    if fs.lost_detail:
        reason = f"{reason}: {fs.lost_detail}"
    return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, False, reason, np.zeros(N_FEATURES), np.zeros((N_FEATURES, N_FEATURES)), np.zeros((0, 2)), np.zeros(0))


class FramePacing:
    """Whether a frame is processed in its Zenoh callback (at once) or handed to the
    program's loop, which takes only the latest frame.

    In the callback, frames that arrive during the processing wait in the transport and are
    all processed in turn; so it is done only while a frame's processing [s] (last one) takes
    under ``fraction`` of the interval [s] between the last two frames.  Slower than that
    (a fast camera, a slow frame), frames go to the loop, and those that arrive while one is
    processed are skipped, never queued.  Times on one monotonic clock [s]."""

    def __init__(self, fraction: float = 0.5) -> None:
        self.fraction = fraction
        self.processing_s = 0.0
        self.interval_s = float("inf")
        self._last_rx: float | None = None

    def inline(self, rx: float) -> bool:
        """A frame arrived at ``rx`` [s]: process it in the callback?"""
        if self._last_rx is not None:
            self.interval_s = rx - self._last_rx
        self._last_rx = rx
        return self.processing_s < self.fraction * self.interval_s

    def processed(self, duration_s: float) -> None:
        """A frame's processing took ``duration_s`` [s]."""
        self.processing_s = duration_s


#: how long vision waits for the simulated camera's answer to a query for a reference [s]
REFERENCE_QUERY_TIMEOUT_S = 0.1


class VisionLogic:
    """Transport-free core: a frame message in, a feature-set message out.

    ``reference_source(image_seq)``, optional: the model's projection [px] of the dots 0..3
    in that image, or None (a simulated camera answers it, :func:`query_reference`). It is
    asked only when the pipeline is about to acquire the target (the first image, or after
    a loss), which then labels the detected dots by the nearest assignment to it instead of
    by the image alone; ``reference_acquisitions`` counts those acquisitions."""

    def __init__(self, pipeline, reference_source: Callable[[int], np.ndarray | None] | None = None) -> None:
        self.pipeline = pipeline
        self.seq = 0
        self.reference_source = reference_source
        self.reference_acquisitions = 0

    def _acquiring(self) -> bool:
        """True when the pipeline's next image acquires the target (no track, no labels held)."""
        tracker = self.pipeline.tracker
        return self.pipeline.labeller.previous is None and (tracker is None or not tracker.active)

    def _will_ask(self) -> bool:
        """Would the next image's processing ask ``reference_source``?"""
        return self.reference_source is not None and self._acquiring()

    def reference_for(self, image_seq: int) -> np.ndarray | None:
        """The dots' projection [px] in image ``image_seq`` from ``reference_source`` when the
        pipeline is about to acquire the target, else None (no question asked)."""
        if not self._will_ask():
            return None
        uv = self.reference_source(image_seq)
        if uv is None or np.shape(uv) != (self.pipeline.target.count, 2) or not np.all(np.isfinite(uv)):
            return None
        self.reference_acquisitions += 1
        return np.asarray(uv, dtype=float)

    def will_ask_reference(self, frame) -> bool:
        """Would processing ``frame`` ask ``reference_source`` (an image frame while the
        pipeline is about to acquire the target)?  The program then processes it in its own
        loop rather than in a Zenoh callback, which must not wait for a query's answer."""
        return isinstance(frame, ImageMsg) and self._will_ask()

    def _check_size(self, width: int, height: int) -> str:
        intr = self.pipeline.intrinsics
        if (width, height) != (intr.width, intr.height):
            return f"frame is {width}x{height}, the camera intrinsics are {intr.width}x{intr.height}"
        return ""

    def process(self, frame: ImageMsg | DotPixelsMsg):
        """Feature set (pipeline's :class:`FeatureSet`) of one frame message."""
        from vision.pipeline import _lost

        mismatch = self._check_size(frame.width, frame.height)
        if mismatch:
            return _lost(frame.stamp, "invalid_pixels", mismatch)
        if isinstance(frame, DotPixelsMsg):
            uv = np.asarray(frame.uv, dtype=float)
            if uv.size and (not np.all(np.isfinite(uv)) or (uv < -0.5).any() or (uv[:, 0] > frame.width - 0.5).any() or (uv[:, 1] > frame.height - 0.5).any()):
                self.pipeline.reset()
                return _lost(frame.stamp, "invalid_pixels", f"dot pixels outside the {frame.width}x{frame.height} image or not finite")
            if not frame.visible:
                self.pipeline.reset()
                return _lost(frame.stamp, "out_of_image", f"only {frame.uv.shape[0]} dot(s) in front of the camera and inside the image")
            # the simulator's dots come in the target's physical order: no labelling from the image
            return self.pipeline.process_pixels(frame.uv, frame.stamp, labelled=True)
        try:
            image = frame.to_array()
        except ValueError as exc:
            return _lost(frame.stamp, "detection_failed", str(exc))
        return self.pipeline.process_image(image, frame.stamp, reference_uv=self.reference_for(frame.seq))

    def step(self, frame: ImageMsg | DotPixelsMsg) -> FeatureSetMsg:
        fs = self.process(frame)
        self.seq += 1
        return feature_message(self.seq, fs, frame.seq, frame.stamp)


def dot_reference_key(keys) -> str:
    """``vservo/<robot>/camera/reference``: where a simulated camera answers queries
    ``?seq=N`` with the model's projection of the dots in its rendered image N
    (:class:`hal.node.SimCameraPublisher`), for :func:`query_reference`."""
    return f"{keys.root}/camera/reference"


def _reference_replies(session, keys, image_seq: int):
    """The simulated camera's answers (:class:`hal.messages.DotPixelsMsg`) to ``camera/reference?seq=N``."""
    from hal.runtime.codec import DecodeError, decode

    for reply in session.get(f"{dot_reference_key(keys)}?seq={int(image_seq)}", timeout=REFERENCE_QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            yield decode(reply.ok.payload.to_bytes(), DotPixelsMsg)
        except DecodeError:
            continue


def query_reference(session, keys, image_seq: int) -> np.ndarray | None:
    """Ask the simulated camera (``vservo hal --camera rendered``, :func:`dot_reference_key`)
    for the dots' projection [px] in its image ``image_seq``: (4, 2) when all four are visible,
    None when no camera answers within :data:`REFERENCE_QUERY_TIMEOUT_S` (a real camera)."""
    for msg in _reference_replies(session, keys, image_seq):
        if msg.seq == image_seq and msg.visible:
            return np.asarray(msg.uv, dtype=float)
    return None


def camera_is_simulated(session, keys, image_seq: int) -> bool:
    """Does a simulated camera answer for its image ``image_seq`` (:func:`dot_reference_key`)? A real
    camera (``vservo camera``) does not: its images need measured intrinsics (``--intrinsics``)."""
    return any(msg.seq == image_seq for msg in _reference_replies(session, keys, image_seq))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--desired", default=None, help="desired features JSON (for the feature error; made by --teach)")
    parser.add_argument("--teach", default=None, metavar="FILE", help="record the next frame as the goal into FILE and exit")
    parser.add_argument("--intrinsics", default=None, help="camera intrinsics (vservo JSON, ROS camera_info or OpenCV YAML; default: the simulated camera of --robot-model, 640x480, which only a simulated camera's images may use)")
    parser.add_argument("--target", default=None, metavar="FILE", help="target file (vision/target.py format; default: the one stored in --desired, else the 0.20 x 0.14 m rectangle)")
    from hal.robot import available_robots

    cli_args.add_robot_model_argument(parser, available_robots, help="simulated robot whose camera gives the default intrinsics", old=("--sim-arm",))
    parser.add_argument("--depth-mode", choices=("pnp", "prior"), default="pnp", help="depths from the target's pose (pnp, default) or one a-priori depth")
    parser.add_argument("--teach-timeout", type=cli_args.positive_float, default=10.0, help="--teach: give up when no frame came for this long [s] (default 10)")
    parser.add_argument("--verbose", "-v", action="store_true")
    _add_priority(parser)
    add_zenoh_arguments(parser)


def _target(path: str | None, desired):
    """The target to measure with: ``--target FILE``, else the goal's (refused when they differ)."""
    from vision.target import TargetModel

    from hal.runtime.cli_args import UsageError
    from vision.exceptions import VisionError

    if path is None:
        return desired.target if desired is not None and desired.target is not None else TargetModel()
    try:
        target = TargetModel.load(path)
    except VisionError as exc:
        raise UsageError("--target", str(exc)) from None
    if desired is not None and desired.target is not None and desired.target != target:
        raise UsageError("--target", f"{path} is {target.describe()}, the goal was taught with {desired.target.describe()}")
    return target


def default_intrinsics(robot: str, width: int = 640, height: int = 480):
    """Intrinsics of the simulated eye-in-hand camera of ``robot`` (its MJCF's fovy)."""
    import xml.etree.ElementTree as ET

    from hal.robot import robot_path
    from vision.camera import CameraIntrinsics

    for cam in ET.parse(robot_path(robot)).getroot().iter("camera"):
        if cam.get("name") == "eye_in_hand":
            return CameraIntrinsics.from_fovy(width, height, float(cam.get("fovy", "45")))
    raise ValueError(f"robot {robot!r} has no eye_in_hand camera: give --intrinsics")


def run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import guarded

    return guarded(PROGRAM, lambda: _run(args), verbose=args.verbose, log=log)


def _run(args: argparse.Namespace) -> int:
    from hal.errors import VservoError
    from hal.runtime.cli_args import UsageError
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from vision.pipeline import VisionPipeline

    setup_logging(args.verbose)
    from hal.runtime.cli_args import apply_priority

    apply_priority(args.nice, log)
    keys = Keys(args.robot)
    conf = config_from_args(args, PROGRAM)
    if args.teach:
        cli_args.output_file(args.teach, "--teach")
    if args.intrinsics:
        intrinsics = load_intrinsics(args.intrinsics)
    else:
        try:
            intrinsics = default_intrinsics(args.robot_model)
        except (OSError, LookupError, ValueError, VservoError) as exc:
            raise UsageError("--robot-model", f"no default intrinsics for {args.robot_model!r}: {exc}") from None
    desired = load_desired(args.desired) if args.desired else None
    target = _target(args.target, desired)
    log.info("target: %s%s", target.describe(), f" (from {args.target})" if args.target else " (from the desired features)" if desired is not None and desired.target is not None else " (the default: the goal file does not say)")
    pipeline = VisionPipeline(intrinsics, target, desired=desired, depth_mode=args.depth_mode)
    logic = VisionLogic(pipeline)
    with NodeRuntime(PROGRAM, keys, conf, recoverable=(VservoError,)) as node:
        latest: list = [None]
        lock = threading.Lock()
        wake = threading.Event()

        pacing = FramePacing()

        t0 = time.monotonic()  # for the waiting notice
        said = [False]
        # without --intrinsics the simulated camera's are used, for its own images only: the
        # first image's source is asked (a real camera's images are refused, never measured)
        unverified = [args.intrinsics is None]
        refused: list[str] = []

        def source_checked(frame) -> bool:
            if not unverified[0]:
                return True
            if isinstance(frame, DotPixelsMsg) or camera_is_simulated(node.session, keys, frame.seq):
                unverified[0] = False
                return True
            refused.append(f"vservo vision: the images on {keys.image} come from a real camera (it does not answer {dot_reference_key(keys)}): "
                           "give its intrinsics with --intrinsics FILE (`vservo calibrate intrinsics` writes them)")  # fmt: skip
            node.stop.set()
            return False

        def step() -> bool:
            with lock:
                frame, latest[0] = latest[0], None
            if frame is not None and not source_checked(frame):
                return False
            if frame is None:
                if not said[0] and time.monotonic() - t0 >= WAITING_NOTICE_S and logic.seq == 0:
                    said[0] = True
                    log.warning("waiting for the camera: no frame on %s or %s for %.0f s", keys.image, keys.dots, WAITING_NOTICE_S)
                return False
            if said[0]:
                said[0] = False
                log.info("camera frames arriving: no longer waiting")
            t_start = time.monotonic()
            node.publish(keys.features, logic.step(frame))
            pacing.processed(time.monotonic() - t_start)
            return True

        def offer(msg, rx) -> None:
            with lock:
                latest[0] = msg
            if pacing.inline(rx) and not unverified[0] and not logic.will_ask_reference(msg) and node.run_now(step):
                return  # processed at once in the Zenoh callback: no thread to wake
            wake.set()  # to the loop: teaching, a reference query to make (not from inside a callback), slow frames

        for key, mtype in ((keys.image, ImageMsg), (keys.dots, DotPixelsMsg)):
            node.inbox(key, mtype, queue_len=1).listeners.append(offer)
        logic.reference_source = lambda image_seq: query_reference(node.session, keys, image_seq)
        node.state = "running"
        if args.teach:
            deadline = time.monotonic() + args.teach_timeout
            while not wake.wait(0.1):
                if time.monotonic() > deadline:
                    print(f"vservo vision --teach: waiting for the camera: no frame on {keys.image} or {keys.dots} for {args.teach_timeout:g} s", file=sys.stderr)
                    return 1
            frame = latest[0]
            if not source_checked(frame):
                print(refused[-1], file=sys.stderr)
                return 2
            try:
                if isinstance(frame, DotPixelsMsg):
                    taught = pipeline.teach(uv=frame.uv, labelled=True)
                else:
                    taught = pipeline.teach(image=frame.to_array(), reference_uv=logic.reference_for(frame.seq))
            except Exception as exc:
                print(f"vservo vision --teach: this view cannot be the goal: {exc}", file=sys.stderr)
                return 1
            taught.save(args.teach)
            print(f"desired features written to {args.teach}: s* = {np.round(taught.s_star, 4).tolist()}")
            return 0

        def idle_wake() -> None:  # the loop wakes on frames only: one nudge after the notice delay
            if not node.stop.wait(WAITING_NOTICE_S + 0.2):
                wake.set()

        threading.Thread(target=idle_wake, name="vision-waiting", daemon=True).start()
        node.spin_on(wake, step, expected_rate_hz=30.0)
        if refused:
            print(refused[-1], file=sys.stderr)
            return 2
        if logic.reference_acquisitions:
            log.info("%d target acquisition(s) labelled by the simulated camera's projection of the dots", logic.reference_acquisitions)
    return 0


def _add_priority(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.cli_args import add_priority_argument

    add_priority_argument(parser)

