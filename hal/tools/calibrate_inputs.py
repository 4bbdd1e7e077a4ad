"""What ``vservo calibrate``'s subcommands read from their options: the board, the robot model,
an intrinsics file, the simulated cell (:mod:`hal.tools.calibrate` for the intrinsics,
:mod:`hal.tools.calibrate_hand_eye` for the flange -> camera transform)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hal.runtime.cli_args import UsageError, positive_float


def int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
        return value

    return parse


def board_grid(text: str) -> tuple[int, int]:
    a, sep, b = text.lower().partition("x")
    try:
        nx, ny = int(a), int(b)
    except ValueError:
        nx = ny = 0
    if not sep or nx < 3 or ny < 3:
        raise argparse.ArgumentTypeError(f"{text!r} is not SQUARESxSQUARES with at least 3 each (e.g. 9x6)")
    return nx, ny


def add_board_arguments(parser: argparse.ArgumentParser) -> None:
    """The board: ``--board FILE`` or its definition inline (default: the 9x6 ChArUco board)."""
    from vision.calibration import CalibrationBoard

    d = CalibrationBoard()
    g = parser.add_argument_group("board (default: ChArUco 9x6 squares of 40 mm, markers 30 mm, DICT_5X5_100)")
    g.add_argument("--board", type=Path, default=None, metavar="FILE", help="board definition JSON (written by `vservo calibrate board`)")
    kind = g.add_mutually_exclusive_group()
    kind.add_argument("--charuco", type=board_grid, default=None, metavar="NXxNY", help="a ChArUco board of NX x NY squares")
    kind.add_argument("--chessboard", type=board_grid, default=None, metavar="NXxNY", help="a chessboard of NX x NY squares (inner corners: NX-1 x NY-1)")
    g.add_argument("--square", type=positive_float, default=None, metavar="M", help=f"square side [m] (default {d.square_length})")
    g.add_argument("--marker", type=positive_float, default=None, metavar="M", help=f"ChArUco marker side [m] (default {d.marker_length})")
    g.add_argument("--dictionary", default=None, help=f"ChArUco ArUco dictionary (default {d.dictionary})")


def board_from_args(args: argparse.Namespace):
    """The :class:`vision.calibration.CalibrationBoard` the options describe (UsageError if not one)."""
    from vision.calibration import CalibrationBoard, CalibrationError

    inline = any(getattr(args, k) is not None for k in ("charuco", "chessboard", "square", "marker", "dictionary"))
    if args.board is not None:
        if inline:
            raise UsageError("--board", "give the board as a file or inline (--charuco/--chessboard/--square...), not both")
        try:
            return CalibrationBoard.load(args.board)
        except CalibrationError as exc:
            raise UsageError("--board", exc.reason) from None
    d = CalibrationBoard()
    kind, squares = ("chessboard", args.chessboard) if args.chessboard else ("charuco", args.charuco or (d.squares_x, d.squares_y))
    try:
        return CalibrationBoard(
            kind, squares[0], squares[1], args.square or d.square_length,
            None if kind == "chessboard" else (args.marker or d.marker_length), args.dictionary or d.dictionary,
        )  # fmt: skip
    except CalibrationError as exc:
        raise UsageError("board", exc.reason) from None


def load_model(spec: str, option: str = "--robot-model"):
    """The :class:`hal.robot.RobotModel` of a ``--robot-model`` value (or of ``option``'s, e.g.
    ``--cell``; UsageError naming ``option`` if it cannot be loaded)."""
    from hal.errors import ModelError
    from hal.robot import RobotModel

    try:
        return RobotModel.load(spec)
    except ModelError as exc:
        raise UsageError(option, str(exc)) from None


def mount_robot_name(model) -> str:
    """What a mount file's ``robot`` says for ``model``: its name in sim/models, else its MJCF's absolute path."""
    from hal.robot import MODELS_DIR

    return model.name if model.path.parent.resolve() == Path(MODELS_DIR).resolve() else str(model.path.resolve())


def load_intrinsics_option(path: Path, option: str):
    """The intrinsics file ``path`` of option ``option`` (UsageError naming it if missing or invalid)."""
    from vision.camera_files import load_intrinsics
    from vision.exceptions import InvalidIntrinsics

    if not path.is_file():
        raise UsageError(option, f"{path}: no such file")
    try:
        return load_intrinsics(path)
    except InvalidIntrinsics as exc:
        raise UsageError(option, f"{path}: {exc.reason}") from None


def sim_cell(args: argparse.Namespace, board, **options):
    """The simulated calibration cell of ``--simulate`` (UsageError without offscreen rendering or for a bad model)."""
    from hal.errors import ModelError
    from sim.calibration_cell import SimCalibrationCell
    from sim.gl import RenderingUnavailable

    width, height = (int(v) for v in args.size.split("x"))  # image_size checked it
    try:
        return SimCalibrationCell(args.robot_model, board, width=width, height=height, noise=args.noise, seed=args.seed, **options)
    except RenderingUnavailable as exc:
        raise UsageError("--simulate", f"needs offscreen rendering ({exc.reason}): see `vservo doctor`") from None
    except ModelError as exc:
        raise UsageError("--robot-model", str(exc)) from None
