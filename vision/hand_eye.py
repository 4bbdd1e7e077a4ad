"""The hand-eye transform (eye-in-hand: flange -> camera), transport-free.

- :func:`orbit_stations`: where to look at the board from, around a pivot.
- :func:`solve_hand_eye`: ``cv2.calibrateHandEye`` with its five methods (Tsai, Park, Horaud,
  Andreff, Daniilidis) from stations (flange pose in the robot base, board pose in the camera,
  :func:`vision.calibration.board_pose`); each method's result, their spread, and the choice by a
  stated rule (:data:`SELECTION_RULE`).

Poses are (R (3, 3), t (3,) [m]) with P_a = R P_b + t for "a_from_b".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.calibration import CalibrationBoard, CalibrationError
from vision.geometry import rotation_about, rotation_angle

#: the hand-eye methods of cv2.calibrateHandEye, by name
HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}

SELECTION_RULE = (
    "the method whose flange->camera transform keeps the board most still in the robot base: "
    "the smallest RMS distance [m] of the board's corners, mapped to the base at every station, "
    "from their mean positions"
)
#: a method whose board scatter exceeds the best's by this factor (plus 1 mm) disagrees with the
#: stations: listed as inconsistent, left out of the spread
INCONSISTENT_SCATTER = 3.0


def orbit_stations(pivot, count: int, *, tilts_deg: tuple[float, ...] = (12.0, 24.0), roll_deg: float = 20.0) -> list:
    """``count`` camera poses for a hand-eye calibration around the current one, as
    current_from_station (R, t [m]): the current pose first, then rotations of the camera about
    ``pivot`` (a point in the current camera frame [m], e.g. the board's centre), which stays
    where it is in the image: on rings of tilt ``tilts_deg`` about axes normal to the line of
    sight (azimuths spread over the turn, staggered between rings) with a roll of
    ``roll_deg`` about the line of sight, alternating in sign (two axes of rotation at least,
    as the hand-eye methods need)."""
    c = np.asarray(pivot, dtype=float)
    sight = c / np.linalg.norm(c)
    side = np.cross(sight, [0.0, 1.0, 0.0] if abs(sight[1]) < 0.9 else [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(sight, side)
    stations = [(np.eye(3), np.zeros(3))]
    others = count - 1
    rings = len(tilts_deg)
    for k in range(others):
        ring = k % rings
        azimuth = 2 * math.pi * (k // rings) / math.ceil(others / rings) + ring * math.pi / max(1, math.ceil(others / rings))
        axis = math.cos(azimuth) * side + math.sin(azimuth) * up
        R = rotation_about(axis, math.radians(tilts_deg[ring])) @ rotation_about(sight, math.radians(roll_deg * (1 if k % 2 == 0 else -1)))
        stations.append((R, c - R @ c))
    return stations


# ---------------------------------------------------------------------------------- hand-eye
@dataclass(frozen=True)
class HandEyeStation:
    """One station: the flange in the robot base (base_from_flange) from the joint state and the
    kinematic model, and the board in the camera (camera_from_board) from the image."""

    base_from_flange: tuple[np.ndarray, np.ndarray]
    camera_from_board: tuple[np.ndarray, np.ndarray]
    reprojection_px: float = math.nan
    q: tuple[float, ...] = ()


@dataclass(frozen=True)
class HandEyeMethodResult:
    """One method's flange_from_camera (rotation (3, 3), translation (3,) [m]) and how still it
    keeps the board in the base: ``scatter_m`` (the selection rule's number) and the RMS angle
    ``rotation_scatter_rad`` of the board's orientations about their mean."""

    name: str
    rotation: np.ndarray
    translation: np.ndarray
    scatter_m: float
    rotation_scatter_rad: float

    def to_dict(self) -> dict:
        return {
            "translation_m": self.translation.tolist(), "rotation_vector_rad": cv2.Rodrigues(self.rotation)[0].ravel().tolist(),
            "scatter_m": self.scatter_m, "rotation_scatter_rad": self.rotation_scatter_rad,
        }  # fmt: skip


@dataclass(frozen=True)
class HandEyeResult:
    """Every method's result, the chosen one (by :data:`SELECTION_RULE`), the spread of the
    consistent methods about the chosen one (largest translation distance [m] and rotation
    angle [rad]; ``inconsistent``: the methods whose board scatter is over
    :data:`INCONSISTENT_SCATTER` times the best's plus 1 mm), the largest rotation between two
    stations [rad], and the methods that failed (name -> OpenCV's reason: e.g. Andreff's linear
    solution is not always a rotation on noisy stations)."""

    methods: dict
    chosen: str
    spread_translation_m: float
    spread_rotation_rad: float
    stations: int
    rotation_span_rad: float
    failed: dict = field(default_factory=dict)
    inconsistent: tuple = ()

    @property
    def best(self) -> HandEyeMethodResult:
        return self.methods[self.chosen]

    def to_dict(self) -> dict:
        return {
            "method": self.chosen, "rule": SELECTION_RULE, "stations": self.stations,
            "spread_translation_m": self.spread_translation_m, "spread_rotation_rad": self.spread_rotation_rad,
            "rotation_span_rad": self.rotation_span_rad, "methods": {k: m.to_dict() for k, m in self.methods.items()},
            "inconsistent": list(self.inconsistent), "failed": self.failed,
        }  # fmt: skip


def _station_rotation_span(stations: list[HandEyeStation]) -> tuple[float, float]:
    """(largest rotation between two stations' flanges [rad], smallest angle [rad] between the
    axes of the large relative rotations, folded to [0, pi/2]): the motions must rotate, about
    at least two different axes."""
    rotations = [s.base_from_flange[0] for s in stations]
    largest, axes = 0.0, []
    for i in range(len(rotations)):
        for j in range(i + 1, len(rotations)):
            rel = rotations[i].T @ rotations[j]
            angle = rotation_angle(np.eye(3), rel)
            largest = max(largest, angle)
            if angle > math.radians(2.0):
                axes.append(cv2.Rodrigues(rel)[0].ravel() / angle)
    if len(axes) < 2:
        return largest, 0.0
    A = np.array(axes)
    # the axes span at least a plane when the second singular value is not negligible
    sv = np.linalg.svd(A, compute_uv=False)
    return largest, float(math.asin(min(1.0, sv[1] / sv[0])))


def solve_hand_eye(stations: list[HandEyeStation], board: CalibrationBoard, *, min_rotation_deg: float = 10.0) -> HandEyeResult:
    """Eye-in-hand calibration (flange_from_camera) by every method of :data:`HAND_EYE_METHODS`.

    Refuses (:class:`CalibrationError`) fewer than 3 stations, or stations whose flange
    rotations are too similar (the largest below ``min_rotation_deg``) or all about one axis."""
    if len(stations) < 3:
        raise CalibrationError(f"hand-eye calibration needs >= 3 stations, got {len(stations)}")
    span, axes_angle = _station_rotation_span(stations)
    if span < math.radians(min_rotation_deg):
        raise CalibrationError(
            f"the stations barely rotate the camera: the largest rotation between two is {math.degrees(span):.1f} deg, "
            f"{min_rotation_deg:g} deg are needed"
        )
    if axes_angle < math.radians(5.0):
        raise CalibrationError("the stations rotate the camera about one axis only: tilt it about two different axes")
    R_g2b = [s.base_from_flange[0] for s in stations]
    t_g2b = [s.base_from_flange[1].reshape(3, 1) for s in stations]
    R_t2c = [s.camera_from_board[0] for s in stations]
    t_t2c = [s.camera_from_board[1].reshape(3, 1) for s in stations]
    corners = board.corner_points()
    methods, failed = {}, {}
    for name, flag in HAND_EYE_METHODS.items():
        try:
            R, t = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=flag)
        except cv2.error as exc:
            failed[name] = (exc.err or str(exc)).strip()
            continue
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            failed[name] = "a result that is not finite"
            continue
        methods[name] = _score(name, R, t.ravel(), stations, corners)
    if not methods:
        raise CalibrationError(f"every hand-eye method failed on these stations: {failed}")
    chosen = min(methods, key=lambda k: methods[k].scatter_m)
    best = methods[chosen]
    bound = INCONSISTENT_SCATTER * best.scatter_m + 1e-3
    consistent = [m for m in methods.values() if m.scatter_m <= bound]
    inconsistent = tuple(k for k, m in methods.items() if m.scatter_m > bound)
    spread_t = max(float(np.linalg.norm(m.translation - best.translation)) for m in consistent)
    spread_r = max(rotation_angle(m.rotation, best.rotation) for m in consistent)
    return HandEyeResult(methods, chosen, spread_t, spread_r, len(stations), span, failed, inconsistent)


def _score(name: str, R: np.ndarray, t: np.ndarray, stations: list[HandEyeStation], corners: np.ndarray) -> HandEyeMethodResult:
    """The board's corners and orientation mapped to the base at each station through (R, t)."""
    points, orientations = [], []
    for s in stations:
        R_bf, t_bf = s.base_from_flange
        R_cb, t_cb = s.camera_from_board
        R_base_board = R_bf @ R @ R_cb
        t_base_board = R_bf @ (R @ t_cb + t) + t_bf
        points.append(corners @ R_base_board.T + t_base_board)
        orientations.append(R_base_board)
    P = np.array(points)
    scatter = float(np.sqrt(np.mean(np.sum((P - P.mean(axis=0)) ** 2, axis=2))))
    U, _s, Vt = np.linalg.svd(np.sum(orientations, axis=0))
    mean_R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    rot_scatter = float(np.sqrt(np.mean([rotation_angle(mean_R, Ro) ** 2 for Ro in orientations])))
    return HandEyeMethodResult(name, np.asarray(R, dtype=float), np.asarray(t, dtype=float), scatter, rot_scatter)
