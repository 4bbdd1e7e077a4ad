"""Small rigid-body helpers shared by the pipeline, the tests and the benchmark.

Poses are camera-from-target: a point P_t in the target frame is P_c = R @ P_t + t in the
camera's optical frame [m].  Twists are (v_x, v_y, v_z, w_x, w_y, w_z) in the camera frame
([m/s], [rad/s]), the convention of the interaction matrices.
"""

from __future__ import annotations

import numpy as np


def rotation_about(axis, angle_rad: float) -> np.ndarray:
    """3x3 rotation of ``angle_rad`` [rad] about ``axis`` (any non-zero 3-vector), Rodrigues' formula."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1.0 - np.cos(angle_rad)) * (k @ k)


def rotation_angle(R_a, R_b) -> float:
    """Angle [rad] of the rotation between two rotation matrices."""
    cos = (np.trace(np.asarray(R_a, dtype=float).T @ np.asarray(R_b, dtype=float)) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_from_vector(rvec) -> np.ndarray:
    """Rotation matrix from a rotation vector u*theta [rad]."""
    r = np.asarray(rvec, dtype=float).reshape(3)
    theta = float(np.linalg.norm(r))
    return np.eye(3) if theta < 1e-15 else rotation_about(r / theta, theta)


def se3_exp(twist) -> tuple[np.ndarray, np.ndarray]:
    """Exponential map of a twist (v, w) applied for unit time -> (R, p) of the moved frame."""
    xi = np.asarray(twist, dtype=float).reshape(6)
    v, w = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-9:
        R = np.eye(3) + k + 0.5 * k @ k
        V = np.eye(3) + 0.5 * k + k @ k / 6.0
    else:
        R = np.eye(3) + np.sin(theta) / theta * k + (1 - np.cos(theta)) / theta**2 * (k @ k)
        V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * k + (theta - np.sin(theta)) / theta**3 * (k @ k)
    return R, V @ v


def move_camera(points_camera, twist) -> np.ndarray:
    """Coordinates of fixed points after the camera moved by ``twist`` (its own frame, unit time).

    The new camera frame is C' = C exp(twist), so P' = R^T (P - p).
    """
    R, p = se3_exp(twist)
    return (np.asarray(points_camera, dtype=float) - p) @ R


def transform(R, t, points) -> np.ndarray:
    """(N, 3) points mapped by the pose (R, t): R @ P + t."""
    return np.asarray(points, dtype=float) @ np.asarray(R, dtype=float).T + np.asarray(t, dtype=float)


def viewing_pose(distance: float, tilt_axis=(0.0, 1.0, 0.0), tilt_deg: float = 0.0,
                 offset=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Camera-from-target pose: target at ``distance`` [m] on the optical axis, shifted by
    ``offset`` (x, y) [m] in the camera frame and rotated by ``tilt_deg`` [deg] about
    ``tilt_axis`` (in the target frame; (0, 1, 0) is the axis parallel to the short side)."""
    R = rotation_about(tilt_axis, np.radians(tilt_deg))
    t = np.array([offset[0], offset[1], distance], dtype=float)
    return R, t
