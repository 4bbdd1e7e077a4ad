"""``vservo vision``: camera images (or the simulator's dot pixels) -> feature sets.

Subscribes to ``vservo/<robot>/camera/image`` (:class:`hal.messages.ImageMsg`, raw or
JPEG/PNG) and ``vservo/<robot>/camera/dots`` (:class:`hal.messages.DotPixelsMsg`, the
simulator's analytic camera), runs :class:`vision.pipeline.VisionPipeline` on the latest
frame (frames that arrive while one is processed are skipped, never queued), and publishes
a :class:`vision.messages.FeatureSetMsg` on ``vservo/<robot>/vision/features`` — valid, or
with the reason the target is lost.

``--teach FILE``: record the next frame as the goal (desired features JSON) and exit.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np

from hal.messages import DotPixelsMsg, ImageMsg
from hal.runtime.health import now_stamp
from vision.messages import N_FEATURES, FeatureSetMsg

log = logging.getLogger("vservo.vision")
PROGRAM = "vision"


def feature_message(seq: int, fs, image_seq: int, image_stamp: float) -> FeatureSetMsg:
    """The wire form of a :class:`vision.pipeline.FeatureSet`."""
    if fs.valid:
        return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, True, "", fs.s, fs.L, fs.uv, fs.depths)
    reason = fs.lost_reason or "lost"
    if fs.lost_detail:
        reason = f"{reason}: {fs.lost_detail}"
    return FeatureSetMsg(seq, now_stamp(), image_seq, image_stamp, False, reason, np.zeros(N_FEATURES), np.zeros((N_FEATURES, N_FEATURES)), np.zeros((0, 2)), np.zeros(0))


class VisionLogic:
    """Transport-free core: a frame message in, a feature-set message out."""

    def __init__(self, pipeline) -> None:
        self.pipeline = pipeline
        self.seq = 0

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
            if not frame.visible:
                self.pipeline.reset()
                return _lost(frame.stamp, "out_of_image", f"only {frame.uv.shape[0]} dot(s) in front of the camera and inside the image")
            # the simulator's dots come in the target's physical order: no labelling from the image
            return self.pipeline.process_pixels(frame.uv, frame.stamp, labelled=True)
        try:
            image = frame.to_array()
        except ValueError as exc:
            return _lost(frame.stamp, "detection_failed", str(exc))
        return self.pipeline.process_image(image, frame.stamp)

    def step(self, frame: ImageMsg | DotPixelsMsg) -> FeatureSetMsg:
        fs = self.process(frame)
        self.seq += 1
        return feature_message(self.seq, fs, frame.seq, frame.stamp)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--desired", default=None, help="desired features JSON (for the feature error; made by --teach)")
    parser.add_argument("--teach", default=None, metavar="FILE", help="record the next frame as the goal into FILE and exit")
    parser.add_argument("--intrinsics", default=None, help="camera intrinsics JSON (default: the simulated ur5e camera, 640x480)")
    parser.add_argument("--sim-arm", default="ur5e", help="simulated robot whose camera gives the default intrinsics (default ur5e)")
    parser.add_argument("--depth-mode", choices=("pnp", "prior"), default="pnp", help="depths from the target's pose (pnp, default) or one a-priori depth")
    parser.add_argument("--verbose", "-v", action="store_true")
    add_zenoh_arguments(parser)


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
    from hal.errors import VservoError
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from vision.camera import CameraIntrinsics
    from vision.pipeline import DesiredFeatures, VisionPipeline

    setup_logging(args.verbose)
    keys = Keys(args.robot)
    intrinsics = CameraIntrinsics.load(args.intrinsics) if args.intrinsics else default_intrinsics(args.sim_arm)
    desired = DesiredFeatures.load(args.desired) if args.desired else None
    pipeline = VisionPipeline(intrinsics, desired=desired, depth_mode=args.depth_mode)
    logic = VisionLogic(pipeline)
    with NodeRuntime(PROGRAM, keys, config_from_args(args, PROGRAM), recoverable=(VservoError,)) as node:
        latest: list = [None]
        lock = threading.Lock()
        wake = threading.Event()

        def offer(msg, _rx) -> None:
            with lock:
                latest[0] = msg
            wake.set()

        for key, mtype in ((keys.image, ImageMsg), (keys.dots, DotPixelsMsg)):
            node.inbox(key, mtype, queue_len=1).listeners.append(offer)
        node.state = "running"
        if args.teach:
            deadline = time.monotonic() + 10.0
            while not wake.wait(0.1):
                if time.monotonic() > deadline:
                    print("vservo vision --teach: no camera frame within 10 s", file=sys.stderr)
                    return 1
            frame = latest[0]
            try:
                if isinstance(frame, DotPixelsMsg):
                    taught = pipeline.teach(uv=frame.uv, labelled=True)
                else:
                    taught = pipeline.teach(image=frame.to_array())
            except Exception as exc:
                print(f"vservo vision --teach: this view cannot be the goal: {exc}", file=sys.stderr)
                return 1
            taught.save(args.teach)
            print(f"desired features written to {args.teach}: s* = {np.round(taught.s_star, 4).tolist()}")
            return 0

        def step() -> bool:
            with lock:
                frame, latest[0] = latest[0], None
            if frame is None:
                return False
            node.publish(keys.features, logic.step(frame))
            return True

        node.spin_on(wake, step, expected_rate_hz=30.0)
    return 0
