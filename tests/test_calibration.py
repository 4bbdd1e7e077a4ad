"""vision.calibration and vision.camera_files: the board, its detection, the intrinsics and the
hand-eye solve, on synthetic views (warped board images, no renderer) and synthetic stations."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calibration_images import board_image, synthetic_views
from vision.calibration import (
    CalibrationBoard,
    CalibrationError,
    IntrinsicsCalibrator,
    board_pose,
    calibration_views,
    intrinsics_errors,
)
from vision.camera import CameraIntrinsics
from vision.camera_files import load_intrinsics, save_intrinsics
from vision.exceptions import InvalidIntrinsics
from vision.geometry import rotation_angle
from vision.hand_eye import HandEyeStation, orbit_stations, solve_hand_eye

K = np.array([[600.0, 0.0, 322.0], [0.0, 603.0, 236.0], [0.0, 0.0, 1.0]])
TRUTH = CameraIntrinsics(640, 480, 600.0, 603.0, 322.0, 236.0)


# ------------------------------------------------------------------ the board
@pytest.mark.parametrize(
    "kwargs, words",
    [
        (dict(kind="dots"), "kind"),
        (dict(squares_x=2), "squares_x"),
        (dict(square_length=-0.01), "square length"),
        (dict(marker_length=0.05), "marker length"),
        (dict(dictionary="DICT_9X9_1"), "dictionary"),
        (dict(squares_x=20, squares_y=20, dictionary="DICT_4X4_50"), "needs 200 markers"),
    ],
)
def test_a_board_that_cannot_exist_is_refused_saying_why(kwargs, words):
    with pytest.raises(CalibrationError, match=words):
        CalibrationBoard(**kwargs)


def test_board_file_round_trip_and_refusals(tmp_path):
    for board in (CalibrationBoard(), CalibrationBoard("chessboard", 9, 7, 0.025)):
        board.save(tmp_path / "b.json")
        assert CalibrationBoard.load(tmp_path / "b.json") == board
    (tmp_path / "bad.json").write_text('{"kind": "charuco", "squares": [9, 6], "square_length_m": 0.04, "colour": "red"}')
    with pytest.raises(CalibrationError, match="unknown board field"):
        CalibrationBoard.load(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text('{"squares": 9}')
    with pytest.raises(CalibrationError, match="squares"):
        CalibrationBoard.load(tmp_path / "bad.json")
    with pytest.raises(CalibrationError, match="cannot read"):
        CalibrationBoard.load(tmp_path / "missing.json")


@pytest.mark.parametrize("board", [CalibrationBoard(), CalibrationBoard("chessboard", 9, 6, 0.035)], ids=["charuco", "chessboard"])
def test_detected_corners_are_where_the_camera_puts_them(board):
    """Corners found within 0.3 px (median 0.1 px) of their projection, over 6 views."""
    errors = []
    for image, (R, t) in synthetic_views(board, 6, K):
        d = board.detect(image)
        assert d is not None and d.count >= 0.7 * board.corner_count
        uv = (d.object_points @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        found = d.image_points
        if board.kind == "chessboard" and np.linalg.norm(uv - found[::-1], axis=1).mean() < np.linalg.norm(uv - found, axis=1).mean():
            found = found[::-1]  # a chessboard's corner order may come reversed (why hand-eye needs ChArUco)
        errors.append(np.linalg.norm(uv - found, axis=1))
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.12 and np.percentile(errors, 95) < 0.35


def test_no_board_in_an_empty_image():
    assert CalibrationBoard().detect(np.full((480, 640), 128, np.uint8)) is None
    assert CalibrationBoard("chessboard", 9, 6, 0.03).detect(np.zeros((480, 640, 3), np.uint8)) is None


# ------------------------------------------------------------------ intrinsics
def test_intrinsics_from_twenty_views_with_noise():
    board = CalibrationBoard()
    cal = IntrinsicsCalibrator(board)
    reports = [cal.add(image, f"v{i}") for i, (image, _pose) in enumerate(synthetic_views(board, 20, K, noise=2.0))]
    assert all(r.accepted for r in reports)
    assert math.isnan(reports[2].view_error_px) and reports[-1].view_error_px > 0  # errors once an estimate exists
    assert reports[-1].coverage >= reports[0].coverage
    result = cal.calibrate()
    err = intrinsics_errors(result.intrinsics, TRUTH)
    assert abs(err["fx_rel_error"]) < 0.005 and abs(err["fy_rel_error"]) < 0.005
    # the reported standard deviations cover the truth (these warped views are rougher than
    # MuJoCo's renders: 0.2 px RMS; the targets are measured on those, tests/test_calibrate_cli.py)
    for key in ("cx", "cy"):
        assert abs(err[f"{key}_px_error"]) < 3.0 * result.std_px[key] + 0.1
    assert result.rms_px < 0.5 and len(result.view_errors_px) == 20
    assert set(result.to_dict()) >= {"intrinsics", "rms_px", "view_errors_px", "std_px", "coverage"}


def test_intrinsics_refusals():
    board = CalibrationBoard()
    cal = IntrinsicsCalibrator(board, min_views=10)
    views = synthetic_views(board, 5, K)
    for image, _ in views:
        cal.add(image)
    assert not cal.add(np.full((480, 640), 90, np.uint8), "blank").accepted
    with pytest.raises(CalibrationError, match="too few views: the board was found in 5 of 6"):
        cal.calibrate()
    with pytest.raises(CalibrationError, match="is 320x240, the first image was 640x480"):
        cal.add(np.zeros((240, 320), np.uint8), "small")
    with pytest.raises(CalibrationError, match="distortion model"):
        IntrinsicsCalibrator(board, distortion="fisheye")
    with pytest.raises(CalibrationError, match="uint8"):
        cal.add(np.zeros((480, 640), np.float32))


def test_board_pose_by_pnp():
    board = CalibrationBoard()
    image, (R, t) = synthetic_views(board, 1, K, seed=3)[0]
    Rm, tm, rms = board_pose(board.detect(image), TRUTH)
    assert rms < 0.3 and np.linalg.norm(tm - t) < 1e-3 and rotation_angle(Rm, R) < math.radians(0.2)


# ------------------------------------------------------------------ intrinsics files
@pytest.mark.parametrize("fmt", ["vservo", "opencv", "ros"])
def test_intrinsics_files_round_trip(tmp_path, fmt):
    intr = CameraIntrinsics(1280, 720, 910.5, 911.25, 640.7, 362.1, (-0.12, 0.05, 0.001, -0.002, 0.01))
    path = tmp_path / ("cam.json" if fmt == "vservo" else "cam.yaml")
    assert save_intrinsics(intr, path, fmt) == fmt
    back = load_intrinsics(path)
    assert back == intr
    assert load_intrinsics(path) == intr  # what every program's --intrinsics reads


def test_ros_camera_info_as_ros_writes_it(tmp_path):
    path = tmp_path / "ost.yaml"
    path.write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [500.1, 0, 320.5, 0, 501.2, 240.5, 0, 0, 1]\n"
        "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [0.1, -0.2, 0, 0, 0]\n"
        "rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n"
        "projection_matrix:\n  rows: 3\n  cols: 4\n  data: [500.1, 0, 320.5, 0, 0, 501.2, 240.5, 0, 0, 0, 1, 0]\n"
    )
    intr = load_intrinsics(path)
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width) == (500.1, 501.2, 320.5, 240.5, 640)
    assert intr.distortion == (0.1, -0.2, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "text, words",
    [
        ("hello: 1\n", "neither vservo JSON"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 1, 0, 1, 1, 0, 0, 1]\ndistortion_model: equidistant\n", "equidistant"),
        ("image_width: 640\ncamera_matrix: {rows: 3, cols: 3, data: [1, 0, 1, 0, 1, 1, 0, 0, 1]}\n", "image_height"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 2, cols: 2, data: [1, 0, 0, 1]}\n", "camera_matrix"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
         "rectification_matrix: {rows: 3, cols: 3, data: [0.9, 0.1, 0, -0.1, 0.9, 0, 0, 0, 1]}\n", "rectified"),
        ('{"width": 640, "height": 480, "fx": -5, "fy": 500, "cx": 320, "cy": 240}', "focal length"),
        ("camera_matrix: [unclosed\n", "not valid"),
    ],
)
def test_intrinsics_files_refused_with_the_reason(tmp_path, text, words):
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(InvalidIntrinsics, match=words):
        load_intrinsics(path)


# ------------------------------------------------------------------ views and stations
def test_calibration_views_look_at_the_board_from_spread_tilts():
    board = CalibrationBoard()
    views = calibration_views(board, 20, seed=1, max_tilt_deg=45.0)
    tilts = []
    for R, p in views:
        assert p[2] < 0  # on the viewer's side of the board (its z points into it)
        # the optical axis meets the board plane near it
        s = -p[2] / R[2, 2]
        hit = p + s * R[:, 2]
        assert s > 0 and abs(hit[0] - board.centre[0]) < 0.5 * board.size[0] and abs(hit[1] - board.centre[1]) < 0.5 * board.size[1]
        tilts.append(math.degrees(math.acos(R[2, 2])))
    assert max(tilts) > 35 and min(tilts) < 15  # stratified over [0, 45]
    again = calibration_views(board, 20, seed=1, max_tilt_deg=45.0)
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) for a, b in zip(views, again))  # reproducible


def test_orbit_stations_keep_the_pivot_in_place():
    pivot = np.array([0.02, -0.01, 0.48])
    stations = orbit_stations(pivot, 15)
    assert len(stations) == 15 and np.allclose(stations[0][0], np.eye(3))
    for R, t in stations:
        assert np.allclose(R.T @ (pivot - t), pivot)  # the pivot's coordinates in the station's camera frame
    angles = sorted(rotation_angle(np.eye(3), R) for R, _ in stations[1:])
    assert math.radians(10) < angles[0] and angles[-1] < math.radians(35)


# ------------------------------------------------------------------ hand-eye
def _stations(X, count, rng, noise_m=0.0, noise_rad=0.0):
    """Stations of a camera at flange_from_camera X = (R, t) looking at a fixed board."""
    R_x, t_x = X
    R_wb, t_wb = cv2.Rodrigues(np.array([3.0, 0.1, 0.0]))[0], np.array([0.1, 0.5, 0.0])
    out = []
    for _ in range(count):
        R_f = cv2.Rodrigues(np.array([math.pi, 0.0, 0.0]) + rng.normal(0, 0.3, 3))[0]
        t_f = np.array([0.1, 0.5, 0.5]) + rng.normal(0, 0.05, 3)
        R_wc, t_wc = R_f @ R_x, R_f @ t_x + t_f
        R_cb, t_cb = R_wc.T @ R_wb, R_wc.T @ (t_wb - t_wc)
        R_cb = R_cb @ cv2.Rodrigues(rng.normal(0, noise_rad, 3))[0]
        out.append(HandEyeStation((R_f, t_f), (R_cb, t_cb + rng.normal(0, noise_m, 3))))
    return out


def test_hand_eye_recovers_the_mount_and_reports_every_method():
    rng = np.random.default_rng(0)
    X = (cv2.Rodrigues(np.array([0.05, -0.1, 1.5]))[0], np.array([0.03, -0.02, 0.07]))
    result = solve_hand_eye(_stations(X, 15, rng, noise_m=2e-4, noise_rad=2e-4), CalibrationBoard())
    assert set(result.methods) | set(result.failed) == {"tsai", "park", "horaud", "andreff", "daniilidis"}
    assert len(result.methods) >= 3
    best = result.best
    assert result.chosen == min(result.methods, key=lambda k: result.methods[k].scatter_m)  # the stated rule
    assert np.linalg.norm(best.translation - X[1]) < 1e-3 and rotation_angle(best.rotation, X[0]) < math.radians(0.1)
    assert result.spread_translation_m >= 0 and result.rotation_span_rad > math.radians(20)
    # a wrong transform scatters the board: the rule's number tells
    wrong = solve_hand_eye(_stations(X, 15, np.random.default_rng(0), noise_m=5e-3, noise_rad=5e-3), CalibrationBoard())
    assert wrong.best.scatter_m > best.scatter_m


def test_hand_eye_refusals():
    rng = np.random.default_rng(1)
    X = (np.eye(3), np.array([0.0, 0.0, 0.06]))
    with pytest.raises(CalibrationError, match=">= 3 stations"):
        solve_hand_eye(_stations(X, 2, rng), CalibrationBoard())
    same = _stations(X, 1, rng) * 5
    with pytest.raises(CalibrationError, match="barely rotate"):
        solve_hand_eye(same, CalibrationBoard())
    # rotations about one axis only (the flange spinning about its z)
    base = _stations(X, 1, rng)[0]
    one_axis = []
    for a in np.radians([0, 20, 40, 60]):
        Rz = cv2.Rodrigues(np.array([0.0, 0.0, a]))[0]
        R_f, t_f = base.base_from_flange[0] @ Rz, base.base_from_flange[1]
        one_axis.append(HandEyeStation((R_f, t_f), base.camera_from_board))
    with pytest.raises(CalibrationError, match="one axis"):
        solve_hand_eye(one_axis, CalibrationBoard())
