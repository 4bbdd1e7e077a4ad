"""``vservo teach``: record the goal of the visual servoing as a desired-features JSON file.

From an image of the target at the desired view (``--image``) or from a desired
camera-from-target pose (``--pose X Y Z RX RY RZ``: translation [m] and rotation vector [deg]),
with the camera's intrinsics from a JSON file (``--intrinsics``) or a field of view
(``--fovy`` and ``--size``).  Prints s*, a*, Z*, the labelled pixels and the singular values
of the stacked 6x6 interaction matrix at that view: a goal near a singularity (condition
number above ``--max-condition``) is refused unless ``--force``.

Examples::

    vservo teach --intrinsics cam.json --image goal.png -o desired.json
    vservo teach --fovy 45 --size 640x480 --pose 0 0 0.6 20 0 0 -o desired.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from vision.camera import CameraIntrinsics
from vision.detect import DetectorConfig
from vision.exceptions import VisionError
from vision.features import FEATURE_NAMES, moment_features
from vision.geometry import rotation_from_vector
from vision.desired import DesiredFeatures
from vision.pipeline import VisionPipeline
from vision.pose import DEPTH_MODES, pnp_depths
from vision.target import TargetModel


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # the programs' command-line conventions (one-line errors, checked values), through the
    # vision program's module: vision's cores do not import the runtime (pyproject.toml)
    from hal.runtime import cli_args

    cli_args.one_line_errors(parser)
    goal = parser.add_mutually_exclusive_group(required=True)
    goal.add_argument("--image", type=Path, help="image of the target at the desired view")
    goal.add_argument("--pose", type=cli_args.finite_float, nargs=6, metavar=("X", "Y", "Z", "RX", "RY", "RZ"),
                      help="desired camera-from-target pose: translation [m], rotation vector [deg]")
    cam = parser.add_argument_group("camera")
    cam.add_argument("--intrinsics", type=Path, help="camera intrinsics JSON (vision.camera format)")
    cam.add_argument("--fovy", type=cli_args.float_between(0.0, 180.0), help="vertical field of view [deg] (square pixels, centred)")
    cam.add_argument("--size", type=cli_args.image_size, default="640x480", help="image size WIDTHxHEIGHT [px] with --fovy (default 640x480)")
    tgt = parser.add_argument_group("target (stored in the desired-features file: `vservo vision` measures with it)")
    tgt.add_argument("--target", type=Path, default=None, metavar="FILE", help="target file (vision/target.py format: the dots' positions and diameter); or the three sizes below")
    tgt.add_argument("--target-width", type=cli_args.positive_float, default=None, help="long side [m] (default 0.20)")
    tgt.add_argument("--target-height", type=cli_args.positive_float, default=None, help="short side [m] (default 0.14)")
    tgt.add_argument("--dot-radius", type=cli_args.positive_float, default=None, help="dot radius [m] (default 0.012)")
    parser.add_argument("--depth-mode", choices=DEPTH_MODES, default="pnp", help="depths by PnP (default) or prior")
    parser.add_argument("--depth", type=cli_args.positive_float, help="a-priori depth [m] for --depth-mode prior")
    parser.add_argument("--threshold", type=threshold_setting, default="otsu", help="detection threshold: otsu, adaptive or a grey level 0..255")
    parser.add_argument("--max-condition", type=cli_args.positive_float, default=100.0,
                        help="refuse a goal whose 6x6 interaction matrix has a larger condition number (default 100)")
    parser.add_argument("--force", action="store_true", help="write the goal even if badly conditioned")
    parser.add_argument("--output", "-o", type=Path, required=True, help="desired-features JSON file to write")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def threshold_setting(text: str) -> str:
    """``--threshold`` (argparse type): a mode of :data:`vision.detect.THRESHOLD_MODES` or a
    grey level 0..255, returned as given."""
    from vision.detect import THRESHOLD_MODES

    if text in THRESHOLD_MODES or (text.isdigit() and 0 <= int(text) <= 255):
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not one of {', '.join(THRESHOLD_MODES)} or a grey level 0..255")


def _intrinsics(args) -> CameraIntrinsics:
    """The camera of ``--intrinsics``, else of ``--fovy`` and ``--size`` (``run`` has checked
    that one is given; ``--size`` is already ``WIDTHxHEIGHT``, :func:`cli_args.image_size`)."""
    if args.intrinsics is not None:
        from vision.camera_files import load_checked_intrinsics

        return load_checked_intrinsics(str(args.intrinsics))
    width, height = (int(v) for v in args.size.split("x"))
    return CameraIntrinsics.from_fovy(width, height, args.fovy)


def _summary(desired: DesiredFeatures, intrinsics: CameraIntrinsics, target: TargetModel, depths) -> dict:
    xy = intrinsics.pixel_to_normalized(desired.uv)
    f = moment_features(xy, depths, area_ref=desired.area_ref, depth_ref=desired.depth_ref, diagonal=desired.diagonal)
    sv = f.singular_values()
    return {
        "s_star": dict(zip(FEATURE_NAMES, (float(v) for v in desired.s_star))),
        "area_ref": desired.area_ref, "depth_ref_m": desired.depth_ref, "depth_mode": desired.depth_mode,
        "uv_px": np.round(desired.uv, 3).tolist(),
        "singular_values": [float(v) for v in sv], "condition_number": float(sv[0] / sv[-1]),
    }


def run(args: argparse.Namespace) -> int:
    """``vservo teach``: exit 0 written, 1 runtime error (unreadable image, unwritable
    output), 2 usage (no camera given), 3 refused (badly conditioned goal)."""
    from hal.runtime import cli_args

    return cli_args.guarded("teach", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from hal.runtime import cli_args

    if args.intrinsics is None and args.fovy is None:
        raise cli_args.UsageError("", "give the camera: --intrinsics FILE or --fovy DEG [--size WxH]")
    sizes = (args.target_width, args.target_height, args.dot_radius)
    if args.target is not None and any(v is not None for v in sizes):
        raise cli_args.UsageError("--target", "give the target as --target FILE or by its sizes, not both")
    if args.depth_mode == "prior" and args.depth is None and args.image is not None:
        raise cli_args.UsageError("--depth-mode prior", "needs --depth Z [m], the a-priori depth of the dots")
    cli_args.output_file(args.output, "--output")  # before any work: its folder must exist (vservo creates none)
    if args.image is not None:
        cli_args.input_file(args.image, "--image")
    try:
        intrinsics = _intrinsics(args)
        if args.target is not None:
            target = TargetModel.load(args.target)
        else:
            d = TargetModel()
            target = TargetModel(*(d_v if v is None else v for v, d_v in zip(sizes, (d.width, d.height, d.dot_radius))))
        threshold = int(args.threshold) if str(args.threshold).isdigit() else args.threshold
        if args.pose is not None:
            R = rotation_from_vector(np.radians(args.pose[3:]))
            desired = DesiredFeatures.from_pose(R, np.array(args.pose[:3]), intrinsics, target)
        else:
            image = cv2.imread(str(args.image), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise VisionError(f"cannot read image {args.image}: OpenCV reads no image from it (not PNG, JPEG, ...)")
            pipeline = VisionPipeline(intrinsics, target, depth_mode=args.depth_mode, depth_prior=args.depth,
                                      detector_config=DetectorConfig(threshold=threshold))
            desired = pipeline.teach(image=image)
        xy = intrinsics.pixel_to_normalized(desired.uv)
        if desired.depth_mode == "prior":
            depths = np.full(len(xy), desired.depth_ref)
        else:
            depths, _ = pnp_depths(xy, target)
        summary = _summary(desired, intrinsics, target, depths)
    except (VisionError, ValueError) as exc:
        raise cli_args.ProgramError(str(exc)) from None
    refused = summary["condition_number"] > args.max_condition and not args.force
    if not refused:
        try:
            desired.save(args.output)
        except OSError as exc:
            raise cli_args.ProgramError(f"cannot write {args.output}: {exc.strerror or exc}") from None
    summary["written"] = None if refused else str(args.output)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for name, value in summary["s_star"].items():
            print(f"{name:>6} = {value:+.6f}")
        print(f"a* = {summary['area_ref']:.6g}   Z* = {summary['depth_ref_m']:.4f} m   depths: {summary['depth_mode']}")
        print("labelled dots [px]:", summary["uv_px"])
        print("singular values of L:", np.array2string(np.array(summary["singular_values"]), precision=4),
              f" condition {summary['condition_number']:.1f}")
        if not refused:
            print(f"written {args.output}")
    if refused:
        print(f"vservo teach: the goal's interaction matrix has condition number {summary['condition_number']:.1f} "
              f"> {args.max_condition} (near a singularity); choose another goal or pass --force", file=sys.stderr)
        return 3
    return 0
