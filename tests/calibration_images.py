"""Synthetic views of a calibration board, without a renderer: the board's image warped by the
homography of a pinhole camera (K, camera_from_board), so that the corners' true pixels are known.
Used by tests/test_calibration.py and tests/test_calibrate_cli.py."""

from __future__ import annotations

import cv2
import numpy as np

from vision.calibration import CalibrationBoard, calibration_views

PX_PER_SQUARE = 120
MARGIN_SQUARES = 0.5


def board_image(board: CalibrationBoard, K: np.ndarray, R: np.ndarray, t: np.ndarray, size=(640, 480), background: int = 110) -> np.ndarray:
    """The grey image of ``board`` seen by a camera K at camera_from_board (R, t [m]) (no distortion)."""
    texture = board.render(PX_PER_SQUARE, MARGIN_SQUARES)
    margin = int(round(MARGIN_SQUARES * PX_PER_SQUARE))
    m = board.square_length / PX_PER_SQUARE
    # texture pixel centres at integers: a square's edge at margin - 0.5 is the board's x = 0
    S = np.array([[m, 0.0, -(margin - 0.5) * m], [0.0, m, -(margin - 0.5) * m], [0.0, 0.0, 1.0]])
    H = K @ np.column_stack((R[:, 0], R[:, 1], t)) @ S
    return cv2.warpPerspective(texture, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=background)


def synthetic_views(board: CalibrationBoard, count: int, K: np.ndarray, size=(640, 480), seed: int = 0, noise: float = 0.0):
    """``count`` (image, camera_from_board) pairs whose board shows at least 70 % of its corners
    (a chessboard: all, as its detector needs)."""
    need = 1.0 if board.kind == "chessboard" else 0.7
    rng = np.random.default_rng(seed)
    out = []
    for R_bc, t_bc in calibration_views(board, 8 * count, seed=seed, distance=(0.45, 0.65), max_tilt_deg=40.0):
        R, t = R_bc.T, -R_bc.T @ t_bc
        uv = (board.corner_points() @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        inside = (uv[:, 0] > 8) & (uv[:, 0] < size[0] - 8) & (uv[:, 1] > 8) & (uv[:, 1] < size[1] - 8)
        if inside.mean() < need:
            continue
        image = board_image(board, K, R, t, size).astype(float)
        if noise:
            image += rng.normal(0.0, noise, image.shape)
        out.append((np.clip(np.rint(image), 0, 255).astype(np.uint8), (R, t)))
        if len(out) == count:
            break
    return out
