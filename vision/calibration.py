"""Camera calibration, transport-free: the board, its detection, the intrinsics (the hand-eye
transform: :mod:`vision.hand_eye`).

The board (:class:`CalibrationBoard`) is data: a ChArUco board (OpenCV's ``cv2.aruco``) or a
chessboard, stored as a small JSON file (docs/deploying.md gives the format)::

    {"kind": "charuco", "squares": [9, 6], "square_length_m": 0.04, "marker_length_m": 0.03,
     "dictionary": "DICT_5X5_100"}

Board frame (OpenCV's ChArUco convention, the same layout as the servo target's): origin at the
board's outer top-left corner of the squares, x along the ``squares[0]`` side to the right, y along
the other side downwards in an upright view, z into the board (away from the viewer); the inner
corners lie at ``((i + 1) s, (j + 1) s, 0)``, corner id ``j (nx - 1) + i``.

- :class:`IntrinsicsCalibrator` takes images one by one (from a folder, a camera, the simulator),
  reports each view (corners found, where in the image, coverage so far, this view's and the
  running reprojection error once four views give an estimate) and calibrates with
  ``cv2.calibrateCameraExtended``; :meth:`IntrinsicsCalibrator.calibrate` refuses too few views
  (:class:`CalibrationError`, one line).
- :func:`board_pose`: the board's pose in the camera (``cv2.solvePnP``, IPPE then
  Levenberg-Marquardt) from a detection and the intrinsics.
- the hand-eye transform from stations: :mod:`vision.hand_eye`.

Poses are (R (3, 3), t (3,) [m]) with P_a = R P_b + t for "a_from_b".
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from hal.files import read_json, write_json
from vision.camera import CameraIntrinsics
from vision.exceptions import VisionError
from vision.geometry import rotation_about

BOARD_KINDS = ("charuco", "chessboard")
#: the ArUco dictionaries a ChArUco board may use (OpenCV's predefined ones)
DICTIONARIES = tuple(sorted(name for name in dir(cv2.aruco) if name.startswith("DICT_")))

#: distortion models of :class:`IntrinsicsCalibrator`: name -> cv2.calibrateCamera flags
#: (ROS names: ``plumb_bob`` k1 k2 p1 p2 k3, ``rational_polynomial`` k1..k6 p1 p2)
DISTORTION_MODELS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "radial": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "plumb_bob": 0,
    "rational_polynomial": cv2.CALIB_RATIONAL_MODEL,
}

#: views a first estimate needs (before that, views are reported without errors)
FIRST_ESTIMATE_VIEWS = 4


class CalibrationError(VisionError, ValueError):
    """A calibration cannot be made from this input: ``reason`` says why (one line)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


# ---------------------------------------------------------------------------------- the board
@dataclass(frozen=True)
class CalibrationBoard:
    """A planar calibration board.

    kind: ``"charuco"`` or ``"chessboard"``; squares_x, squares_y: squares along x and y;
    square_length [m]; marker_length [m] (ChArUco: the ArUco markers' side); dictionary: an
    OpenCV predefined ArUco dictionary name (ChArUco); legacy_pattern: OpenCV < 4.6's ChArUco
    layout (boards printed by old OpenCV versions with an even number of rows)."""

    kind: str = "charuco"
    squares_x: int = 9
    squares_y: int = 6
    square_length: float = 0.04
    marker_length: float | None = 0.03
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise CalibrationError(f"board kind {self.kind!r} is not one of {', '.join(BOARD_KINDS)}")
        for name in ("squares_x", "squares_y"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 3:
                raise CalibrationError(f"board {name} = {value!r}: needs an integer >= 3 (squares, not inner corners)")
            object.__setattr__(self, name, int(value))
        if not (math.isfinite(self.square_length) and self.square_length > 0):
            raise CalibrationError(f"board square length {self.square_length!r} m must be > 0")
        if self.kind == "chessboard":
            object.__setattr__(self, "marker_length", None)
            return
        if self.marker_length is None or not (0 < self.marker_length < self.square_length):
            raise CalibrationError(
                f"ChArUco marker length {self.marker_length!r} m must be > 0 and below the square length {self.square_length} m"
            )
        if self.dictionary not in DICTIONARIES:
            raise CalibrationError(f"unknown ArUco dictionary {self.dictionary!r} (OpenCV's: {', '.join(DICTIONARIES)})")
        markers = (self.squares_x * self.squares_y) // 2
        available = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if markers > available:
            raise CalibrationError(f"a {self.squares_x}x{self.squares_y} ChArUco board needs {markers} markers, {self.dictionary} has {available}")

    # ------------------------------------------------------------------ geometry
    @property
    def inner_corners(self) -> tuple[int, int]:
        """Inner corners along x and y."""
        return self.squares_x - 1, self.squares_y - 1

    @property
    def corner_count(self) -> int:
        nx, ny = self.inner_corners
        return nx * ny

    @property
    def size(self) -> tuple[float, float]:
        """Width and height of the squares' area [m]."""
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    @property
    def centre(self) -> np.ndarray:
        """(3,) centre of the squares' area in the board frame [m]."""
        w, h = self.size
        return np.array([w / 2.0, h / 2.0, 0.0])

    def corner_points(self) -> np.ndarray:
        """(N, 3) inner corners in the board frame [m], in id order."""
        nx, ny = self.inner_corners
        i, j = np.meshgrid(np.arange(nx), np.arange(ny))
        s = self.square_length
        return np.column_stack(((i.ravel() + 1) * s, (j.ravel() + 1) * s, np.zeros(nx * ny)))

    def describe(self) -> str:
        w, h = self.size
        text = f"{self.kind} {self.squares_x}x{self.squares_y} squares of {self.square_length * 1000:g} mm ({w * 1000:g} x {h * 1000:g} mm)"
        if self.kind == "charuco":
            text += f", markers {self.marker_length * 1000:g} mm {self.dictionary}"
        return text

    # ------------------------------------------------------------------ detection
    def detect(self, image: np.ndarray, min_corners: int | None = None) -> BoardDetection | None:
        """The board's corners in ``image`` (grey or BGR uint8), or None when fewer than
        ``min_corners`` (default: 6 for ChArUco, all for a chessboard) are found."""
        grey = _grey(image)
        height, width = grey.shape
        if self.kind == "chessboard":
            found, corners = cv2.findChessboardCornersSB(grey, self.inner_corners, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not found:
                return None
            ids = np.arange(self.corner_count)
            uv = corners.reshape(-1, 2).astype(float)
        else:
            corners, ids, _markers, _marker_ids = _charuco_detector(self).detectBoard(grey)
            need = 6 if min_corners is None else min_corners
            if ids is None or len(ids) < max(need, 4):
                return None
            ids = ids.ravel().astype(int)
            uv = corners.reshape(-1, 2).astype(float)
        return BoardDetection(uv, self.corner_points()[ids], ids, (width, height))

    # ------------------------------------------------------------------ rendering
    def render(self, px_per_square: int = 100, margin_squares: float = 0.5) -> np.ndarray:
        """The board as a grey uint8 image, ``px_per_square`` pixels a square and a white margin
        of ``margin_squares`` squares all round (for printing, and the simulator's texture)."""
        s = int(px_per_square)
        margin = int(round(margin_squares * s))
        width, height = self.squares_x * s + 2 * margin, self.squares_y * s + 2 * margin
        if self.kind == "charuco":
            return _cv_charuco(self).generateImage((width, height), marginSize=margin, borderBits=1)
        image = np.full((height, width), 255, np.uint8)
        for j in range(self.squares_y):
            for i in range(self.squares_x):
                if (i + j) % 2 == 0:
                    image[margin + j * s : margin + (j + 1) * s, margin + i * s : margin + (i + 1) * s] = 0
        return image

    # ------------------------------------------------------------------ file
    def to_dict(self) -> dict:
        data = {"kind": self.kind, "squares": [self.squares_x, self.squares_y], "square_length_m": self.square_length}
        if self.kind == "charuco":
            data.update(marker_length_m=self.marker_length, dictionary=self.dictionary)
            if self.legacy_pattern:
                data["legacy_pattern"] = True
        return data

    @classmethod
    def from_dict(cls, data: dict, source: str = "board") -> CalibrationBoard:
        if not isinstance(data, dict):
            raise CalibrationError(f"{source}: a board is a JSON object")
        unknown = sorted(set(data) - {"kind", "squares", "square_length_m", "marker_length_m", "dictionary", "legacy_pattern"})
        if unknown:
            raise CalibrationError(f"{source}: unknown board field(s) {unknown}")
        squares = data.get("squares")
        if not (isinstance(squares, list) and len(squares) == 2):
            raise CalibrationError(f"{source}: 'squares' must be [squares_x, squares_y], got {squares!r}")
        try:
            return cls(
                kind=data.get("kind", "charuco"), squares_x=squares[0], squares_y=squares[1],
                square_length=float(data["square_length_m"]),
                marker_length=None if data.get("marker_length_m") is None else float(data["marker_length_m"]),
                dictionary=data.get("dictionary", "DICT_5X5_100"), legacy_pattern=bool(data.get("legacy_pattern", False)),
            )  # fmt: skip
        except KeyError as exc:
            raise CalibrationError(f"{source}: missing board field {exc}") from None
        except (TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationError):
                raise CalibrationError(f"{source}: {exc.reason}") from None
            raise CalibrationError(f"{source}: {exc}") from None

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> CalibrationBoard:
        return cls.from_dict(read_json(path, CalibrationError, "the board file"), str(path))


@functools.lru_cache(maxsize=8)
def _cv_charuco(board: CalibrationBoard):
    cv_board = cv2.aruco.CharucoBoard(
        (board.squares_x, board.squares_y), board.square_length, board.marker_length,
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary)),
    )  # fmt: skip
    cv_board.setLegacyPattern(board.legacy_pattern)
    return cv_board


@functools.lru_cache(maxsize=8)
def _charuco_detector(board: CalibrationBoard):
    return cv2.aruco.CharucoDetector(_cv_charuco(board))


def _grey(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3):
        raise CalibrationError(f"an image must be a grey or BGR uint8 array, got {a.dtype} of shape {a.shape}")
    if a.ndim == 3:
        return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY) if a.shape[2] == 3 else a[:, :, 0]
    return a


@dataclass(frozen=True)
class BoardDetection:
    """Board corners found in one image: image_points (N, 2) [px], object_points (N, 3) in the
    board frame [m], ids (N,), image_size (width, height) [px]."""

    image_points: np.ndarray
    object_points: np.ndarray
    ids: np.ndarray
    image_size: tuple[int, int]

    @property
    def count(self) -> int:
        return len(self.ids)

    @property
    def centre(self) -> tuple[float, float]:
        """Mean corner position as a fraction of the image width and height."""
        u, v = self.image_points.mean(axis=0)
        return float(u / self.image_size[0]), float(v / self.image_size[1])

    @property
    def size(self) -> float:
        """sqrt(area of the corners' convex hull / image area): how much of the image the board fills."""
        hull = cv2.convexHull(self.image_points.astype(np.float32))
        return float(math.sqrt(cv2.contourArea(hull) / (self.image_size[0] * self.image_size[1])))


# ---------------------------------------------------------------------------------- coverage
class Coverage:
    """Which cells of a ``cols`` x ``rows`` grid over the image hold at least one board corner."""

    def __init__(self, width: int, height: int, cols: int = 8, rows: int = 6) -> None:
        self.width, self.height = width, height
        self.cells = np.zeros((rows, cols), dtype=bool)

    def add(self, image_points: np.ndarray) -> None:
        rows, cols = self.cells.shape
        c = np.clip((image_points[:, 0] / self.width * cols).astype(int), 0, cols - 1)
        r = np.clip((image_points[:, 1] / self.height * rows).astype(int), 0, rows - 1)
        self.cells[r, c] = True

    @property
    def fraction(self) -> float:
        return float(self.cells.mean())

    def picture(self) -> str:
        """The grid as text, one line a row: ``#`` covered, ``.`` not."""
        return "\n".join("".join("#" if c else "." for c in row) for row in self.cells)


# ---------------------------------------------------------------------------------- intrinsics
@dataclass(frozen=True)
class ViewReport:
    """What one image gave: ``accepted`` with the board's ``corners``, ``centre`` (fractions of
    the image), ``size`` (:attr:`BoardDetection.size`), the ``coverage`` fraction after it and,
    once an estimate exists, this view's reprojection RMS ``view_error_px``, the running
    ``rms_px`` over all views and the board's ``tilt_deg`` (its normal against the optical
    axis); or not accepted, with the ``reason``."""

    name: str
    accepted: bool
    reason: str = ""
    corners: int = 0
    centre: tuple[float, float] = (math.nan, math.nan)
    size: float = math.nan
    coverage: float = 0.0
    view_error_px: float = math.nan
    rms_px: float = math.nan
    tilt_deg: float = math.nan

    def line(self) -> str:
        if not self.accepted:
            return f"{self.name}: skipped ({self.reason})"
        text = (f"{self.name}: {self.corners} corners at ({self.centre[0]:.2f}, {self.centre[1]:.2f}) of the image, "
                f"size {self.size:.2f}, coverage {self.coverage * 100:.0f} %")  # fmt: skip
        if math.isfinite(self.view_error_px):
            text += f", tilt {self.tilt_deg:.0f} deg, this view {self.view_error_px:.3f} px, all views {self.rms_px:.3f} px RMS"
        return text


@dataclass(frozen=True)
class IntrinsicsResult:
    """A calibration: ``intrinsics``, the overall reprojection ``rms_px``, one RMS a view
    (``view_errors_px``, in the order of ``view_names``), the standard deviations [px] of fx,
    fy, cx, cy (``std_px``), the image ``coverage`` fraction, the distortion model, and each
    view's ``camera_from_board`` pose."""

    intrinsics: CameraIntrinsics
    rms_px: float
    view_errors_px: tuple[float, ...]
    view_names: tuple[str, ...]
    std_px: dict
    coverage: float
    distortion_model: str
    camera_from_board: tuple = field(repr=False, default=())

    def to_dict(self) -> dict:
        return {
            "intrinsics": self.intrinsics.to_dict(), "rms_px": self.rms_px, "views": len(self.view_names),
            "view_errors_px": dict(zip(self.view_names, self.view_errors_px)), "std_px": self.std_px,
            "coverage": self.coverage, "distortion_model": self.distortion_model,
        }  # fmt: skip


class IntrinsicsCalibrator:
    """Collects views of ``board`` and calibrates the camera (see the module docstring).

    distortion: a :data:`DISTORTION_MODELS` name; min_views: :meth:`calibrate` refuses fewer;
    min_corners: a view with fewer corners is skipped (default 6 for ChArUco)."""

    def __init__(self, board: CalibrationBoard, *, distortion: str = "plumb_bob", min_views: int = 10,
                 min_corners: int | None = None) -> None:  # fmt: skip
        if distortion not in DISTORTION_MODELS:
            raise CalibrationError(f"distortion model {distortion!r} is not one of {', '.join(DISTORTION_MODELS)}")
        if min_views < FIRST_ESTIMATE_VIEWS:
            raise CalibrationError(f"at least {FIRST_ESTIMATE_VIEWS} views are needed, min_views = {min_views}")
        self.board = board
        self.distortion = distortion
        self.min_views = int(min_views)
        self.min_corners = min_corners
        self.image_size: tuple[int, int] | None = None
        self.detections: list[BoardDetection] = []
        self.names: list[str] = []
        self.skipped: list[tuple[str, str]] = []
        self.coverage: Coverage | None = None
        self._estimate: IntrinsicsResult | None = None

    def add(self, image: np.ndarray, name: str = "") -> ViewReport:
        """Detect the board in one image and report it. An image of another size than the
        first raises :class:`CalibrationError`; an image without the board is skipped."""
        name = name or f"view {len(self.names) + len(self.skipped) + 1}"
        height, width = _grey(image).shape
        if self.image_size is None:
            self.image_size = (width, height)
            self.coverage = Coverage(width, height)
        elif (width, height) != self.image_size:
            w0, h0 = self.image_size
            raise CalibrationError(f"image {name} is {width}x{height}, the first image was {w0}x{h0}: one camera, one image size")
        detection = self.board.detect(image, self.min_corners)
        if detection is None:
            reason = "board not found" if self.board.kind == "chessboard" else "board not found (or too few corners)"
            self.skipped.append((name, reason))
            return ViewReport(name, False, reason)
        return self.add_detection(detection, name)

    def add_detection(self, detection: BoardDetection, name: str) -> ViewReport:
        """Add a view already detected (e.g. by a live loop that showed it)."""
        if self.image_size is None:
            self.image_size = detection.image_size
            self.coverage = Coverage(*detection.image_size)
        self.detections.append(detection)
        self.names.append(name)
        self.coverage.add(detection.image_points)
        report = dict(corners=detection.count, centre=detection.centre, size=detection.size, coverage=self.coverage.fraction)
        if len(self.detections) >= FIRST_ESTIMATE_VIEWS:
            self._estimate = self._calibrate()
            R, _t = self._estimate.camera_from_board[-1]
            tilt = math.degrees(math.acos(min(1.0, abs(float(R[2, 2])))))
            report.update(view_error_px=self._estimate.view_errors_px[-1], rms_px=self._estimate.rms_px, tilt_deg=tilt)
        return ViewReport(name, True, **report)

    @property
    def views(self) -> int:
        return len(self.detections)

    @property
    def estimate(self) -> IntrinsicsResult | None:
        """The latest estimate (after each added view, from :data:`FIRST_ESTIMATE_VIEWS` views on)."""
        return self._estimate

    def calibrate(self) -> IntrinsicsResult:
        """The calibration from every view; :class:`CalibrationError` with fewer than ``min_views``."""
        if self.views < self.min_views:
            seen = self.views + len(self.skipped)
            raise CalibrationError(
                f"too few views: the board was found in {self.views} of {seen} image(s), {self.min_views} are needed "
                "(tilt the board, move it over the whole image)"
            )
        if self._estimate is None or len(self._estimate.view_names) != self.views:
            self._estimate = self._calibrate()
        return self._estimate

    def _calibrate(self) -> IntrinsicsResult:
        obj = [d.object_points.astype(np.float32) for d in self.detections]
        img = [d.image_points.astype(np.float32).reshape(-1, 1, 2) for d in self.detections]
        try:
            rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
                obj, img, self.image_size, None, None, flags=DISTORTION_MODELS[self.distortion]
            )
        except cv2.error as exc:
            raise CalibrationError(f"cv2.calibrateCamera failed: {' '.join(str(exc).split())[-160:]}") from None
        width, height = self.image_size
        coeffs = dist.ravel().tolist()
        coeffs = coeffs[:8] if self.distortion == "rational_polynomial" else coeffs[:5]
        intr = CameraIntrinsics(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], tuple(coeffs))
        std = std_in.ravel()
        poses = tuple((cv2.Rodrigues(r)[0], t.ravel().astype(float)) for r, t in zip(rvecs, tvecs))
        return IntrinsicsResult(
            intr, float(rms), tuple(float(e) for e in per_view.ravel()), tuple(self.names),
            {"fx": float(std[0]), "fy": float(std[1]), "cx": float(std[2]), "cy": float(std[3])},
            self.coverage.fraction, self.distortion, poses,
        )  # fmt: skip


def intrinsics_errors(measured: CameraIntrinsics, truth: CameraIntrinsics) -> dict:
    """``fx_rel_error``, ``fy_rel_error`` (relative, signed), ``cx_px_error``, ``cy_px_error`` [px, signed]."""
    return {
        "fx_rel_error": measured.fx / truth.fx - 1.0, "fy_rel_error": measured.fy / truth.fy - 1.0,
        "cx_px_error": measured.cx - truth.cx, "cy_px_error": measured.cy - truth.cy,
    }  # fmt: skip


# ---------------------------------------------------------------------------------- poses
def board_pose(detection: BoardDetection, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, float]:
    """camera_from_board (R, t [m]) and the reprojection RMS [px] of one detection: PnP (IPPE for
    a planar board, then Levenberg-Marquardt refinement on every corner)."""
    if detection.count < 4:
        raise CalibrationError(f"a board pose needs >= 4 corners, {detection.count} found")
    obj = detection.object_points.astype(np.float64)
    img = detection.image_points.astype(np.float64).reshape(-1, 1, 2)
    dist = intrinsics.distortion_array
    ok, rvec, tvec = cv2.solvePnP(obj, img, intrinsics.K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("cv2.solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, intrinsics.K, dist, rvec, tvec)
    projected, _ = cv2.projectPoints(obj, rvec, tvec, intrinsics.K, dist)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - detection.image_points) ** 2, axis=1))))
    return cv2.Rodrigues(rvec)[0], tvec.ravel().astype(float), rms


# ---------------------------------------------------------------------------------- where to look from
def calibration_views(board: CalibrationBoard, count: int, *, seed: int = 0, distance: tuple[float, float] = (0.38, 0.6),
                      max_tilt_deg: float = 45.0, max_roll_deg: float = 30.0, aim_spread: float = 0.35) -> list:  # fmt: skip
    """``count`` camera poses for an intrinsics calibration, as board_from_camera (R, t [m]).

    Zhang's recipe: the board seen from tilts spread over [0, ``max_tilt_deg``] (stratified, so
    every view adds a different tilt) in every direction (azimuths on a golden-angle spiral),
    at distances in ``distance`` [m], rolled by up to ``max_roll_deg`` about the optical axis,
    and aimed at a point up to ``aim_spread`` of the board's size off its centre (the board
    then lies in different parts of the image, its edge corners near the image's edges).
    Reproducible by ``seed``; nothing here knows a camera or a robot."""
    rng = np.random.default_rng(seed)
    w, h = board.size
    tilts = np.radians(max_tilt_deg) * np.sqrt((rng.permutation(count) + rng.uniform(size=count)) / count)
    views = []
    for i in range(count):
        azimuth = i * math.pi * (3.0 - math.sqrt(5.0)) + rng.uniform(-0.2, 0.2)
        aim = board.centre + np.array([rng.uniform(-1, 1) * aim_spread * w, rng.uniform(-1, 1) * aim_spread * h, 0.0])
        d = rng.uniform(*distance)
        tilt = tilts[i]
        # the camera on the viewer's side of the board (negative board z), looking at the aim point
        direction = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), -math.cos(tilt)])
        position = aim + d * direction
        z = -direction
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        R = np.column_stack((x, np.cross(z, x), z)) @ rotation_about([0, 0, 1], math.radians(rng.uniform(-max_roll_deg, max_roll_deg)))
        views.append((R, position))
    return views
