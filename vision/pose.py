"""Target pose and per-point depths, for exact interaction matrices at any pose.

Two ways to get the depths Z_k of the dots (the setting ``depth_mode`` of the pipeline):

- ``"pnp"``: the camera-from-target pose by ``cv2.solvePnP`` with the IPPE solver (Collins &
  Bartoli, exact for four coplanar points) on the *normalised* points (K = I, distortion already
  removed), then the depths where each measured ray meets the target plane
  1/Z = A x + B y + C (docs/method.md §5), so that the depths match the measured points;
- ``"prior"``: one a-priori depth for every point (e.g. the desired depth Z*): the paper's
  choice, exact only for a target parallel to the image at that depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vision.exceptions import PoseEstimationError
from vision.target import TargetModel

DEPTH_MODES = ("pnp", "prior")

_EYE3 = np.eye(3)
#: IPPE is exact for coplanar points, but OpenCV's implementation returns ok with NaN for some
#: clean views; SQPnP (a global solver) then solves the same input.
_SOLVERS = ((cv2.SOLVEPNP_IPPE, "IPPE"), (cv2.SOLVEPNP_SQPNP, "SQPnP"))
_OBJECT_POINTS: dict[TargetModel, np.ndarray] = {}


def _object_points(target: TargetModel) -> np.ndarray:
    """The target's (4, 3) dot centres [m], computed once per (frozen) target model."""
    points = _OBJECT_POINTS.get(target)
    if points is None:
        points = target.points
        points.setflags(write=False)
        _OBJECT_POINTS[target] = points
    return points


@dataclass(frozen=True, eq=False)
class TargetPose:
    """Camera-from-target pose: P_camera = R @ P_target + t [m]; rms reprojection error of the
    fit in normalised image units (multiply by a focal length for pixels)."""

    R: np.ndarray
    t: np.ndarray
    reprojection_rms: float

    @property
    def plane(self) -> np.ndarray:
        """(A, B, C) of the target plane 1/Z = A x + B y + C in the camera frame [1/m]."""
        n = self.R[:, 2]
        return n / float(n @ self.t)

    def depths_along_rays(self, xy) -> np.ndarray:
        """Depth [m] where each normalised ray (x, y, 1) meets the target plane."""
        n = self.R[:, 2]
        d = float(n @ self.t)
        A, B, C = (v / d for v in n.tolist())  # = self.plane, as Python floats
        p = np.asarray(xy, dtype=float)
        return 1.0 / (A * p[:, 0] + B * p[:, 1] + C)


def estimate_pose(xy, target: TargetModel) -> TargetPose:
    """Camera-from-target pose from the labelled normalised points (in the model's order)."""
    image_points = np.ascontiguousarray(np.asarray(xy, dtype=np.float64).reshape(-1, 1, 2))
    object_points = _object_points(target)
    if image_points.shape[0] != len(object_points):
        raise PoseEstimationError(f"{image_points.shape[0]} image points for {len(object_points)} target points")
    failures = []
    for flag, name in _SOLVERS:
        try:
            ok, rvec, tvec = cv2.solvePnP(object_points, image_points, _EYE3, None, flags=flag)
        except cv2.error as exc:
            failures.append(f"{name}: {exc}")
            continue
        if ok and math.isfinite(float(rvec.sum()) + float(tvec.sum())):  # a sum is finite iff its terms are
            break
        failures.append(f"{name}: no finite solution")
    else:
        raise PoseEstimationError(
            "cv2.solvePnP found no solution (points crossed or degenerate?): " + "; ".join(failures)
        )
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3).astype(float)
    cam = object_points @ R.T + t
    if cam[:, 2].min() <= 0 or float(R[:, 2] @ t) <= 0:
        raise PoseEstimationError("the target would be behind the camera or seen from its back", cam[:, 2])
    residual = cam[:, :2] / cam[:, 2:3] - image_points.reshape(-1, 2)
    # = sqrt(mean(residual**2)), the same reduction without np.mean's Python wrapper
    return TargetPose(R=R, t=t, reprojection_rms=math.sqrt(float((residual * residual).sum()) / residual.size))


def pnp_depths(xy, target: TargetModel) -> tuple[np.ndarray, TargetPose]:
    """(depths (N,) [m] along the measured rays, pose) by PnP.  Raises PoseEstimationError."""
    pose = estimate_pose(xy, target)
    depths = pose.depths_along_rays(xy)
    if not math.isfinite(float(depths.sum())) or depths.min() <= 0:
        raise PoseEstimationError("a measured ray does not meet the target plane in front of the camera", depths)
    return depths, pose
