"""``vservo calibrate``: measure a new cell's camera: its intrinsics, then where it sits on the flange.

Subcommands (docs/calibration.md walks through them):

- ``intrinsics``: images of a calibration board (ChArUco or chessboard, :mod:`vision.calibration`)
  from a folder (``--images DIR``), live from ``vservo camera`` over Zenoh (``--live``), or
  rendered by the simulator (``--simulate``); prints each view as it comes in (corners, where in
  the image, the coverage so far, this view's and all views' reprojection error), then writes the
  intrinsics (``-o``: vservo JSON, ROS camera_info YAML or OpenCV YAML, :mod:`vision.camera_files`).
- ``hand-eye``: the flange -> camera transform (:mod:`hal.tools.calibrate_hand_eye`).
- ``board``: the board as a PNG to print, and its JSON definition.
- ``convert``: an intrinsics file from one format to another.

With ``--simulate`` the truth is known and ``--json`` prints the errors against it. Every refusal
(too few views, no board in the images, images of different sizes, a bad board or file...) is one
line on stderr and exit status 2; a runtime failure (a file that cannot be written) exit 1.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from hal.runtime.cli_args import (
    UsageError,
    add_robot_model_argument,
    finite_float,
    guarded,
    image_size,
    nonnegative_float,
    nonnegative_int,
    one_line_errors,
    positive_float,
)

from hal.tools.calibrate_inputs import (
    add_board_arguments,
    board_from_args,
    int_at_least,
    load_intrinsics_option,
    load_model,
    mount_robot_name,
    sim_cell,
)

log = logging.getLogger("vservo.calibrate")
PROGRAM = "calibrate"
#: default number of views of --live and --simulate
DEFAULT_VIEWS = 20


# ---------------------------------------------------------------------------------- arguments
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.config import add_zenoh_arguments
    from vision.calibration import DISTORTION_MODELS
    from vision.camera_files import FORMATS

    one_line_errors(parser)
    sub = parser.add_subparsers(dest="what", metavar="WHAT", required=True)

    p = sub.add_parser("intrinsics", help="the camera's intrinsics from images of a board (folder, live over Zenoh, or simulated)",
                       description="The camera's intrinsics from images of a calibration board.")  # fmt: skip
    one_line_errors(p)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, metavar="DIR", help="a folder of images of the board (or one image file)")
    src.add_argument("--live", action="store_true", help="images from `vservo camera` over Zenoh: a view is taken when the board is still and seen from a new place")
    src.add_argument("--simulate", action="store_true", help="the simulated arm's camera, views of a board laid on the target (needs offscreen GL); --json gives the errors against the truth")
    add_board_arguments(p)
    p.add_argument("--distortion", choices=tuple(DISTORTION_MODELS), default="plumb_bob", help="lens model to estimate (default plumb_bob: k1 k2 p1 p2 k3)")
    p.add_argument("--min-views", type=int_at_least(4), default=10, help="refuse with fewer views of the board (default 10)")
    p.add_argument("--max-rms", type=positive_float, default=1.0, metavar="PX", help="refuse a calibration whose reprojection RMS is above this [px] (default 1)")
    p.add_argument("--views", type=int_at_least(1), default=DEFAULT_VIEWS, help=f"--live, --simulate: views to take (default {DEFAULT_VIEWS})")
    p.add_argument("--output", "-o", type=Path, default=None, help="intrinsics file to write (.json vservo, .yaml ROS camera_info; --format opencv for OpenCV's YAML)")
    p.add_argument("--format", choices=FORMATS, default=None, help="format of --output (default by its suffix)")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout (the views' lines go to stderr)")
    sim = p.add_argument_group("--simulate")
    _add_simulation_arguments(sim)
    live = p.add_argument_group("--live")
    live.add_argument("--timeout", type=positive_float, default=120.0, metavar="S", help="--live: give up waiting for frames or views after this long [s] (default 120)")
    add_zenoh_arguments(p)
    p.add_argument("--verbose", "-v", action="store_true")

    from hal.tools import calibrate_hand_eye

    h = sub.add_parser("hand-eye", help="the camera's pose on the flange, from stations visited automatically (sim or CAN arm) or by hand",
                       description="Eye-in-hand calibration: the flange -> camera transform, written as a camera mount file.")  # fmt: skip
    one_line_errors(h)
    calibrate_hand_eye.add_arguments(h)
    add_board_arguments(h)
    sim = h.add_argument_group("--simulate")
    _add_simulation_arguments(sim)
    add_zenoh_arguments(h)
    h.add_argument("--verbose", "-v", action="store_true")

    b = sub.add_parser("board", help="the board as an image to print, and its definition file", description="Write the board as a PNG to print and as a JSON definition.")
    one_line_errors(b)
    add_board_arguments(b)
    b.add_argument("--output", "-o", type=Path, required=True, help="PNG file of the board (its definition goes beside it, .json)")
    b.add_argument("--dpi", type=positive_float, default=300.0, help="printer resolution [dots per inch] (default 300): print at 100 %% scale")
    b.add_argument("--verbose", "-v", action="store_true")

    m = sub.add_parser("mount", help="a robot model's camera mount as a file (to edit from a drawing, or moved for a simulated study)",
                       description="Write the camera mount of a robot model (its MJCF site, or a mount file) as a mount file, optionally moved.")  # fmt: skip
    one_line_errors(m)
    _add_robot_model_argument(m)
    m.add_argument("--perturb", type=finite_float, nargs=2, default=None, metavar=("M", "DEG"), help="move it this far [m] in a random direction and turn it this much [deg] about a random axis")
    m.add_argument("--seed", type=nonnegative_int, default=0, help="--perturb: seed of the direction and the axis (default 0)")
    m.add_argument("--output", "-o", type=Path, required=True, help="camera mount file to write (JSON)")
    m.add_argument("--verbose", "-v", action="store_true")

    c = sub.add_parser("convert", help="an intrinsics file in another format (vservo JSON, ROS camera_info YAML, OpenCV YAML)",
                       description="Read an intrinsics file (any of the three formats) and write it in another.")  # fmt: skip
    one_line_errors(c)
    c.add_argument("input", type=Path, help="intrinsics file (vservo JSON, ROS camera_info YAML or OpenCV YAML)")
    c.add_argument("output", type=Path, help="file to write")
    c.add_argument("--format", choices=FORMATS, default=None, help="format of the output (default by its suffix)")
    c.add_argument("--verbose", "-v", action="store_true")


def _add_robot_model_argument(container) -> None:
    """``--robot-model``, as every program takes it (a new program: no old spelling)."""
    from hal.robot import available_robots

    add_robot_model_argument(container, available_robots, old=())


def _add_simulation_arguments(group) -> None:
    _add_robot_model_argument(group)
    group.add_argument("--noise", type=nonnegative_float, default=2.0, metavar="SIGMA", help="--simulate: Gaussian image noise [grey levels] (default 2)")
    group.add_argument("--seed", type=nonnegative_int, default=0, help="--simulate: seed of the views and the noise (default 0)")
    group.add_argument("--size", type=image_size, default="640x480", help="--simulate: image size WIDTHxHEIGHT [px] (default 640x480)")


def run(args: argparse.Namespace) -> int:
    if args.what == "hand-eye":
        from hal.tools import calibrate_hand_eye

        return guarded(PROGRAM, lambda: calibrate_hand_eye.run(args), verbose=args.verbose, log=log)
    body = {"intrinsics": _intrinsics, "board": _board, "convert": _convert, "mount": _mount}[args.what]
    return guarded(PROGRAM, lambda: body(args), verbose=args.verbose, log=log)


# ---------------------------------------------------------------------------------- board, convert
def _board(args: argparse.Namespace) -> int:
    import cv2

    board = board_from_args(args)
    px_per_square = int(round(board.square_length / 0.0254 * args.dpi))
    if px_per_square < 20:
        raise UsageError("--dpi", f"{px_per_square} pixels a square is too coarse to print the board: raise --dpi")
    image = board.render(px_per_square, margin_squares=0.5)
    out = args.output.with_suffix(".png")

    def write_png(path: Path) -> None:
        if not cv2.imwrite(str(path), image):
            raise OSError(f"OpenCV cannot write {path}")

    _write(out, write_png)
    definition = out.with_suffix(".json")
    _write(definition, board.save)
    print(f"board: {board.describe()}")
    print(f"written {out} ({image.shape[1]}x{image.shape[0]} px: print at {args.dpi:g} dpi, 100 % scale; measure a square after printing) and {definition}")
    return 0


def _write(path: Path, write) -> None:
    try:
        write(path)
    except OSError as exc:
        from hal.runtime.cli_args import ProgramError

        raise ProgramError(f"cannot write {path}: {exc.strerror or exc}") from None


def _mount(args: argparse.Namespace) -> int:
    from hal.mount import CameraMount

    model = load_model(args.robot_model)
    mount = model.mount
    if args.perturb is not None:
        mount = mount.perturbed(args.perturb[0], args.perturb[1], seed=args.seed)
    mount = CameraMount(mount.parent, mount.rotation, mount.translation, mount_robot_name(model), mount.measured)
    _write(args.output, mount.save)
    dt, dr = mount.difference(model.mount)
    print(f"written {args.output}: camera on {mount.parent} at {np.round(mount.translation * 1000, 2).tolist()} mm, "
          f"{dt * 1000:.1f} mm and {math.degrees(dr):.2f} deg from {args.robot_model}'s")  # fmt: skip
    return 0


def _convert(args: argparse.Namespace) -> int:
    from vision.camera_files import format_for, save_intrinsics

    intrinsics = load_intrinsics_option(args.input, "input")
    try:
        fmt = format_for(args.output, args.format)
    except ValueError as exc:
        raise UsageError("output", str(exc)) from None
    _write(args.output, lambda p: save_intrinsics(intrinsics, p, fmt))
    print(f"written {args.output} ({fmt})")
    return 0


# ---------------------------------------------------------------------------------- intrinsics
def _say(args: argparse.Namespace, text: str) -> None:
    """A progress line: stdout, or stderr under --json (stdout is the JSON)."""
    print(text, file=sys.stderr if getattr(args, "json", False) else sys.stdout, flush=True)


def _intrinsics(args: argparse.Namespace) -> int:
    from vision.calibration import CalibrationError, IntrinsicsCalibrator, intrinsics_errors
    from vision.camera_files import format_for

    board = board_from_args(args)
    if args.output is not None:
        try:
            format_for(args.output, args.format)
        except ValueError as exc:
            raise UsageError("--output", str(exc)) from None
    elif not args.simulate:
        raise UsageError("--output", "say where to write the intrinsics (-o FILE.json or FILE.yaml)")
    calibrator = IntrinsicsCalibrator(board, distortion=args.distortion, min_views=args.min_views)
    _say(args, f"board: {board.describe()}")
    truth = None
    try:
        if args.images is not None:
            _from_folder(args, calibrator)
        elif args.live:
            _from_zenoh(args, calibrator)
        else:
            truth = _from_simulation(args, calibrator)
        result = calibrator.calibrate()
    except CalibrationError as exc:
        raise UsageError("", exc.reason) from None
    if not calibrator.views:
        raise UsageError("", "the board was not found in any image")
    intr = result.intrinsics
    worst = int(np.argmax(result.view_errors_px))
    lines = [
        f"calibrated from {calibrator.views} view(s) ({len(calibrator.skipped)} skipped), {result.distortion_model} distortion:",
        f"  fx {intr.fx:.2f} ± {result.std_px['fx']:.2f}  fy {intr.fy:.2f} ± {result.std_px['fy']:.2f}  "
        f"cx {intr.cx:.2f} ± {result.std_px['cx']:.2f}  cy {intr.cy:.2f} ± {result.std_px['cy']:.2f} px",
        f"  distortion {[round(c, 5) for c in (intr.distortion or ())]}",
        f"  reprojection RMS {result.rms_px:.3f} px; worst view {result.view_names[worst]} {result.view_errors_px[worst]:.3f} px; "
        f"coverage {result.coverage * 100:.0f} % of the image",
        "  coverage grid (# a cell with corners):", *("    " + row for row in calibrator.coverage.picture().splitlines()),
    ]  # fmt: skip
    for line in lines:
        _say(args, line)
    if result.coverage < 0.6:
        _say(args, f"warning: the board covered {result.coverage * 100:.0f} % of the image: take views near its edges and corners")
    if result.rms_px > args.max_rms:
        raise UsageError("", f"reprojection RMS {result.rms_px:.3f} px is above --max-rms {args.max_rms:g} px: blurred or wrong views, or a board definition that is not the printed one")
    report = result.to_dict()
    if truth is not None:
        errors = intrinsics_errors(intr, truth)
        report.update(errors, truth=truth.to_dict())
        _say(args, "against the simulator's camera: " + ", ".join(f"{k} {v:+.5f}" for k, v in errors.items()))
    if args.output is not None:
        from vision.camera_files import save_intrinsics

        fmt = format_for(args.output, args.format)
        _write(args.output, lambda p: save_intrinsics(intr, p, fmt, rms_px=result.rms_px))
        report["written"] = str(args.output)
        _say(args, f"written {args.output} ({fmt})")
    if args.json:
        print(json.dumps(report, indent=2))
    return 0


def _from_folder(args: argparse.Namespace, calibrator) -> None:
    import cv2

    from vision.exceptions import SourceError
    from vision.sources import FileSource

    try:
        files = FileSource(args.images).files
    except SourceError as exc:
        raise UsageError("--images", f"{args.images}: {exc.reason}") from None
    _say(args, f"{len(files)} image(s) in {args.images}")
    for path in files:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            calibrator.skipped.append((path.name, "cannot decode"))
            _say(args, f"{path.name}: skipped (not an image OpenCV can decode)")
            continue
        _say(args, calibrator.add(image, path.name).line())


def _from_simulation(args: argparse.Namespace, calibrator):
    """Views of the board laid on the simulated target, rendered with noise; returns the
    simulator's intrinsics (the truth)."""
    from hal.errors import ModelError
    from vision.calibration import calibration_views

    cell = sim_cell(args, calibrator.board)
    try:
        views = calibration_views(calibrator.board, 6 * args.views, seed=args.seed)
        for R_bc, t_bc in views:
            if calibrator.views == args.views:
                break
            q = cell.joints_for_view(R_bc, t_bc)
            if q is None:
                continue  # out of the arm's reach or joint ranges: the next view
            cell.teleport(q)
            report = calibrator.add(cell.image(), f"sim view {calibrator.views + len(calibrator.skipped) + 1}")
            _say(args, report.line())
        if calibrator.views < args.views:
            _say(args, f"warning: {calibrator.views} of {args.views} views: the arm does not reach the others")
        return cell.truth
    except ModelError as exc:
        raise UsageError("--robot-model", str(exc)) from None
    finally:
        cell.close()


# ---------------------------------------------------------------------------------- live
#: a new live view must differ from every view taken by this much (centre and size as fractions
#: of the image, tilt / 45 deg), the board's corners must have moved less than STILL_PX
NOVELTY = 0.15
STILL_PX = 1.0


class LiveViewPicker:
    """Which live frames become calibration views (ROS camera_calibration's rule): the board
    still (its corners moved < :data:`STILL_PX` [px] on average since the previous frame) and
    seen from a new place (centre, size and tilt at least :data:`NOVELTY` from every view taken)."""

    def __init__(self) -> None:
        self.taken: list[np.ndarray] = []
        self._previous = None

    def consider(self, detection, tilt_deg: float) -> bool:
        previous, self._previous = self._previous, detection
        if previous is None or not np.array_equal(previous.ids, detection.ids):
            return False
        if np.mean(np.linalg.norm(previous.image_points - detection.image_points, axis=1)) > STILL_PX:
            return False
        params = np.array([*detection.centre, detection.size, (0.0 if math.isnan(tilt_deg) else tilt_deg) / 45.0])
        if self.taken and min(np.linalg.norm(params - t) for t in self.taken) < NOVELTY:
            return False
        self.taken.append(params)
        self._previous = None
        return True


def _from_zenoh(args: argparse.Namespace, calibrator) -> None:
    from hal.messages import ImageMsg
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from vision.calibration import CalibrationError, board_pose

    setup_logging(args.verbose)
    keys = Keys(args.robot)
    conf = config_from_args(args, PROGRAM)
    picker = LiveViewPicker()
    with NodeRuntime(PROGRAM, keys, conf) as node:
        node.stop.install()
        images = node.inbox(keys.image, ImageMsg, queue_len=1)
        _say(args, f"waiting for images on {keys.image} (`vservo camera SOURCE`); hold the board still in a new place for each view, Ctrl-C to finish")
        last_seq, last_progress = -1, time.monotonic()
        while calibrator.views < args.views and not node.stop.is_set():
            msg, _rx = images.latest()
            if msg is None or msg.seq == last_seq:
                if time.monotonic() - last_progress > args.timeout:
                    what = "no image" if last_seq < 0 else "no new view"
                    raise CalibrationError(f"{what} for {args.timeout:g} s on {keys.image} ({calibrator.views} view(s) taken)")
                node.stop.wait(0.02)
                continue
            last_seq = msg.seq
            image = msg.to_array()
            if calibrator.image_size is not None and (msg.width, msg.height) != calibrator.image_size:
                raise CalibrationError(f"the camera's images changed size to {msg.width}x{msg.height} (first {calibrator.image_size[0]}x{calibrator.image_size[1]})")
            detection = calibrator.board.detect(image, calibrator.min_corners)
            if detection is None:
                continue
            tilt = math.nan
            if calibrator.estimate is not None:
                try:
                    R, _t, _rms = board_pose(detection, calibrator.estimate.intrinsics)
                    tilt = math.degrees(math.acos(min(1.0, abs(float(R[2, 2])))))
                except CalibrationError:
                    pass
            if picker.consider(detection, tilt):
                last_progress = time.monotonic()
                _say(args, calibrator.add_detection(detection, f"live view {calibrator.views + 1} (image {msg.seq})").line())
