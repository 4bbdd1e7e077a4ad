"""``vservo vision``: camera images (or the simulator's dot pixels) -> feature sets.

Subscribes to ``vservo/<robot>/camera/image`` (:class:`hal.messages.ImageMsg`, raw or
JPEG/PNG) and ``vservo/<robot>/camera/dots`` (:class:`hal.messages.DotPixelsMsg`, the
simulator's analytic camera; with its rendered images, vision asks it for the dots'
projection on ``camera/reference`` to label them at acquisition), runs its transport-free
core (:class:`vision.logic.VisionLogic`: :class:`vision.pipeline.VisionPipeline` on a frame
message) on each frame in its Zenoh callback while processing is fast against the frame rate,
else on the latest frame in the program's loop (frames that arrive while one is processed are
skipped, never queued; :class:`vision.logic.FramePacing`),
and publishes
a :class:`vision.messages.FeatureSetMsg` on ``vservo/<robot>/vision/features`` — valid, or
with the reason the target is lost.

``--teach FILE``: record the next frame as the goal (desired features JSON) and exit.

Inputs are checked at the boundary: the desired features (:func:`vision.desired.load_desired`:
finite, the right shapes), the intrinsics (:func:`vision.camera_files.load_checked_intrinsics`:
finite, positive focal lengths, the principal point inside the image), every frame (its size against the intrinsics, dot pixels finite and inside
the image): a bad frame gives a feature set marked invalid with the reason, never a
feature set that could move the arm.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time

import numpy as np

from hal.messages import DotPixelsMsg, ImageMsg
from hal.runtime import cli_args
from vision.camera_files import default_intrinsics, load_checked_intrinsics
from vision.desired import load_desired
from vision.logic import FramePacing, VisionLogic

log = logging.getLogger("vservo.vision")
PROGRAM = "vision"
#: a waiting program says why after this long [s]
WAITING_NOTICE_S = 5.0


#: how long vision waits for the simulated camera's answer to a query for a reference [s]
REFERENCE_QUERY_TIMEOUT_S = 0.1


def _reference_replies(session, keys, image_seq: int):
    """The simulated camera's answers (:class:`hal.messages.DotPixelsMsg`) to ``camera/reference?seq=N``."""
    from hal.runtime.codec import DecodeError, decode

    for reply in session.get(f"{keys.camera_reference}?seq={int(image_seq)}", timeout=REFERENCE_QUERY_TIMEOUT_S):
        if reply.ok is None:
            continue
        try:
            yield decode(reply.ok.payload.to_bytes(), DotPixelsMsg)
        except DecodeError:
            continue


def query_reference(session, keys, image_seq: int) -> np.ndarray | None:
    """Ask the simulated camera (``vservo hal --camera rendered``, :attr:`hal.runtime.keys.Keys.camera_reference`)
    for the dots' projection [px] in its image ``image_seq``: (4, 2) when all four are visible,
    None when no camera answers within :data:`REFERENCE_QUERY_TIMEOUT_S` (a real camera)."""
    for msg in _reference_replies(session, keys, image_seq):
        if msg.seq == image_seq and msg.visible:
            return np.asarray(msg.uv, dtype=float)
    return None


def camera_is_simulated(session, keys, image_seq: int) -> bool:
    """Does a simulated camera answer for its image ``image_seq`` (:attr:`hal.runtime.keys.Keys.camera_reference`)? A real
    camera (``vservo camera``) does not: its images need measured intrinsics (``--intrinsics``)."""
    return any(msg.seq == image_seq for msg in _reference_replies(session, keys, image_seq))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.program import add_program_arguments

    parser.add_argument("--desired", default=None, help="desired features JSON (for the feature error; made by --teach)")
    parser.add_argument("--teach", default=None, metavar="FILE", help="record the next frame as the goal into FILE and exit")
    parser.add_argument("--intrinsics", default=None, help="camera intrinsics (vservo JSON, ROS camera_info or OpenCV YAML; default: the simulated camera of --robot-model, 640x480, which only a simulated camera's images may use)")
    parser.add_argument("--target", default=None, metavar="FILE", help="target file (vision/target.py format; default: the one stored in --desired, else the 0.20 x 0.14 m rectangle)")
    from hal.robot import available_robots

    cli_args.add_robot_model_argument(parser, available_robots, help="simulated robot whose camera gives the default intrinsics", old=("--sim-arm",))
    parser.add_argument("--depth-mode", choices=("pnp", "prior"), default="pnp", help="depths from the target's pose (pnp, default) or one a-priori depth")
    parser.add_argument("--teach-timeout", type=cli_args.positive_float, default=10.0, help="--teach: give up when no frame came for this long [s] (default 10)")
    add_program_arguments(parser)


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


def run(args: argparse.Namespace) -> int:
    from hal.runtime.program import run_program

    return run_program(PROGRAM, args, log, _run)


def _run(start) -> int:
    from hal.errors import VservoError
    from hal.runtime.cli_args import UsageError
    from vision.pipeline import VisionPipeline

    args, keys = start.args, start.keys
    if args.teach:
        cli_args.output_file(args.teach, "--teach")
    if args.intrinsics:
        intrinsics = load_checked_intrinsics(args.intrinsics)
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
    with start.runtime(recoverable=(VservoError,)) as node:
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
            refused.append(f"vservo vision: the images on {keys.image} come from a real camera (it does not answer {keys.camera_reference}): "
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

