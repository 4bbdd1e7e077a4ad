"""Pinhole camera intrinsics: pixels (u, v) <-> normalised image coordinates (x, y).

Conventions (design notes): OpenCV optical frame (z forward, x right, y down); pixel (u, v) with
u the column to the right and v the row downwards, pixel *centres* at integer values, so the
image spans u in [-0.5, width - 0.5].  Normalised coordinates are x = X/Z, y = Y/Z of a point
(X, Y, Z) in the camera frame: u = fx x + cx, v = fy y + cy (without distortion).

A small JSON file stores the intrinsics (:func:`vision.camera_files.load_intrinsics` also reads OpenCV's
calibration YAML and ROS's camera_info YAML, :mod:`vision.camera_files`)::

    {"width": 640, "height": 480, "fx": 579.4, "fy": 579.4, "cx": 319.5, "cy": 239.5,
     "distortion": null}

``distortion`` is null or OpenCV's coefficient list (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vision.exceptions import InvalidIntrinsics, InvalidPoints


def _as_points(uv, name: str) -> np.ndarray:
    a = np.asarray(uv, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise InvalidPoints(f"{name} must be an (N, 2) array", tuple(a.shape))
    if not np.all(np.isfinite(a)):
        raise InvalidPoints(f"{name} contains non-finite values", tuple(a.shape))
    return a


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a camera with optional OpenCV lens distortion.

    width, height: image size [px]; fx, fy: focal lengths [px]; cx, cy: principal point [px]
    (pixel centres at integers); distortion: OpenCV coefficients or None.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] | None = None
    _K: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if int(value) != value or value <= 0:
                raise InvalidIntrinsics(name, value, "must be a positive integer [px]")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise InvalidIntrinsics(name, value, "must be finite")
            object.__setattr__(self, name, value)
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise InvalidIntrinsics(name, getattr(self, name), "focal length must be > 0 [px]")
        if self.distortion is not None:
            coeffs = tuple(float(c) for c in self.distortion)
            if len(coeffs) not in (4, 5, 8, 12, 14) or not all(math.isfinite(c) for c in coeffs):
                raise InvalidIntrinsics("distortion", self.distortion, "needs 4, 5, 8, 12 or 14 finite OpenCV coefficients")
            object.__setattr__(self, "distortion", None if not any(coeffs) else coeffs)
        K = np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])
        K.setflags(write=False)
        object.__setattr__(self, "_K", K)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_fovy(cls, width: int, height: int, fovy_deg: float) -> CameraIntrinsics:
        """Square-pixel camera with vertical field of view ``fovy_deg`` [deg] (MuJoCo's ``fovy``).

        fy = fx = (height / 2) / tan(fovy / 2); principal point at the image centre
        ((width - 1) / 2, (height - 1) / 2) with pixel centres at integers.
        """
        if not 0.0 < float(fovy_deg) < 180.0:
            raise InvalidIntrinsics("fovy_deg", fovy_deg, "vertical field of view must be in (0, 180) deg")
        f = 0.5 * height / math.tan(math.radians(fovy_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix (read-only)."""
        return self._K

    @property
    def distortion_array(self) -> np.ndarray | None:
        return None if self.distortion is None else np.asarray(self.distortion, dtype=float)

    # ------------------------------------------------------------------ conversions
    def pixel_to_normalized(self, uv) -> np.ndarray:
        """(N, 2) pixels [px] -> (N, 2) normalised coordinates x = X/Z, y = Y/Z (undistorted)."""
        a = _as_points(uv, "uv")
        if self.distortion is None:
            return np.column_stack(((a[:, 0] - self.cx) / self.fx, (a[:, 1] - self.cy) / self.fy))
        out = cv2.undistortPoints(a.reshape(-1, 1, 2), self._K, self.distortion_array)
        return out.reshape(-1, 2).astype(float)

    def normalized_to_pixel(self, xy) -> np.ndarray:
        """(N, 2) normalised coordinates -> (N, 2) pixels [px] (through the distortion model if any)."""
        a = _as_points(xy, "xy")
        if self.distortion is None:
            return np.column_stack((self.fx * a[:, 0] + self.cx, self.fy * a[:, 1] + self.cy))
        pts = np.column_stack((a, np.ones(len(a))))
        out, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self._K, self.distortion_array)
        return out.reshape(-1, 2).astype(float)

    def project(self, points_camera) -> np.ndarray:
        """(N, 3) points in the camera frame [m] -> (N, 2) pixels.  Points must have Z > 0."""
        p = np.asarray(points_camera, dtype=float).reshape(-1, 3)
        if np.any(p[:, 2] <= 0):
            raise InvalidPoints("points behind the camera (Z <= 0) cannot be projected", tuple(p.shape))
        return self.normalized_to_pixel(p[:, :2] / p[:, 2:3])

    def contains(self, uv, margin: float = 0.0) -> np.ndarray:
        """Boolean (N,): pixel lies inside the image, at least ``margin`` [px] from its edge."""
        a = np.asarray(uv, dtype=float).reshape(-1, 2)
        lo = -0.5 + margin
        return (a[:, 0] >= lo) & (a[:, 1] >= lo) & (a[:, 0] <= self.width - 0.5 - margin) & (
            a[:, 1] <= self.height - 0.5 - margin
        )

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        return {
            "width": self.width, "height": self.height,
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
            "distortion": None if self.distortion is None else list(self.distortion),
        }

    @classmethod
    def from_dict(cls, data: dict) -> CameraIntrinsics:
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise InvalidIntrinsics(",".join(missing), None, "missing from the intrinsics data")
        return cls(
            data["width"], data["height"], data["fx"], data["fy"], data["cx"], data["cy"],
            None if data.get("distortion") is None else tuple(data["distortion"]),
        )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")
