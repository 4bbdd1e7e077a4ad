"""Target pose and per-point depths, for exact interaction matrices at any pose.

Two ways to get the depths Z_k of the dots (the setting ``depth_mode`` of the pipeline):

- ``"pnp"``: the camera-from-target pose by IPPE (Collins & Bartoli 2014, exact for four
  coplanar points) on the *normalised* points (K = I, distortion already removed), then the
  depths where each measured ray meets the target plane 1/Z = A x + B y + C (docs/method.md §5),
  so that the depths match the measured points.  :func:`pnp_depths` takes the fast path, IPPE in
  closed form compiled (:func:`closed_form_ippe`, ``vision/_frame_math.c``), where the install
  built it and the view has a solution, else the portable path ``cv2.solvePnP`` (IPPE, then
  SQPnP), whose error then explains a failure; tests/test_pose.py checks that both give the
  same pose.  :func:`estimate_pose` (the labellings tried at acquisition) calls ``cv2.solvePnP``;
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

try:  # the closed-form pose compiled (vision/_frame_math.c), built by the install when a compiler is there
    from vision._frame_math import ippe as _compiled_ippe
except ImportError:
    _compiled_ippe = None

DEPTH_MODES = ("pnp", "prior")

_EYE3 = np.eye(3)
#: IPPE is exact for coplanar points, but OpenCV's implementation returns ok with NaN for some
#: clean views; SQPnP (a global solver) then solves the same input.
_SOLVERS = ((cv2.SOLVEPNP_IPPE, "IPPE"), (cv2.SOLVEPNP_SQPNP, "SQPnP"))
_OBJECT_POINTS: dict[TargetModel, tuple[np.ndarray, list[list[float]]]] = {}


def _object_points(target: TargetModel) -> tuple[np.ndarray, list[list[float]]]:
    """The target's (4, 3) dot centres [m], as an array and as lists of floats, computed once per
    (frozen) target model."""
    cached = _OBJECT_POINTS.get(target)
    if cached is None:
        points = target.points
        points.setflags(write=False)
        cached = _OBJECT_POINTS[target] = (points, points.tolist())
    return cached


def _ray_depths(normal, t, xs, ys) -> list[float]:
    """Depths [m] where the normalised rays (x, y, 1) meet the plane of normal ``normal`` through
    ``t`` (n . P = n . t): Z = (n . t) / (n_x x + n_y y + n_z)."""
    nx, ny, nz = normal
    d = nx * t[0] + ny * t[1] + nz * t[2]
    return [d / (nx * x + ny * y + nz) for x, y in zip(xs, ys)]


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
        xs, ys = np.asarray(xy, dtype=float).reshape(-1, 2).T.tolist()
        return np.array(_ray_depths(self.R[:, 2].tolist(), self.t.tolist(), xs, ys))


def estimate_pose(xy, target: TargetModel) -> TargetPose:
    """Camera-from-target pose from the labelled normalised points (in the model's order)."""
    return _solve(xy, target)[0]


def _solve(xy, target: TargetModel) -> tuple[TargetPose, list[float], list[float], list[float], list[float]]:
    """(pose, R's third column n, t, and the points' xs, ys as lists of floats).

    Four points: after cv2.solvePnP, the checks and the residual are Python floats (array
    operations on four points cost more in calls than in arithmetic)."""
    image_points = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    object_points, object_list = _object_points(target)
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
    t = tvec.reshape(3)
    R_rows = R.tolist()
    tx, ty, tz = t_list = t.tolist()
    xs, ys = image_points.T.tolist()
    squared, depths = _reprojection(R_rows, t_list, object_list, xs, ys)
    normal = [R_rows[0][2], R_rows[1][2], R_rows[2][2]]
    if min(depths) <= 0 or normal[0] * tx + normal[1] * ty + normal[2] * tz <= 0:
        raise PoseEstimationError("the target would be behind the camera or seen from its back", depths)
    pose = TargetPose(R=R, t=t, reprojection_rms=math.sqrt(squared / (2 * len(xs))))
    return pose, normal, t_list, xs, ys


def closed_form_ippe(xy, target: TargetModel) -> tuple[np.ndarray, TargetPose] | None:
    """(depths (4,) [m] along the measured rays, pose) by IPPE in closed form, compiled
    (``vision/_frame_math.c``: Heckbert's square-to-quadrilateral homography composed with the
    rectangle's scaling, IPPE's two rotations from its Jacobian at the target's centre, each with
    its least-squares translation, the one with the smaller reprojection error); ``xy``: (4, 2)
    normalised points of the TargetModel's rectangle in the model's order.  None where the
    install did not build the module or the view has no closed-form solution (degenerate or
    crossed points, the target behind the camera or seen from its back).

    The fast path of :func:`pnp_depths`, kept for the figure it moves: the tracked frame (image
    -> s, L; ``vservo bench vision`` ``tracked_frame``, target 50 µs, and through it image ->
    command): ``pose_pnp`` 3.0 µs against 28 µs for ``cv2.solvePnP`` (``pose_opencv_ippe``,
    same runs, docs/vision.md), which alone would double the tracked frame (25 µs) up to its
    target."""
    p = np.asarray(xy, dtype=np.float64)
    if _compiled_ippe is None or p.shape != (4, 2):
        return None
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p.tolist()
    out = _compiled_ippe(x0, x1, x2, x3, y0, y1, y2, y3, target.width, target.height)
    if out is None:
        return None
    numbers = np.fromiter(out, np.float64, 17)
    pose = TargetPose(R=numbers[4:13].reshape(3, 3), t=numbers[13:16], reprojection_rms=math.sqrt(out[16] / 8.0))
    return numbers[:4], pose


def pnp_depths(xy, target: TargetModel) -> tuple[np.ndarray, TargetPose]:
    """(depths (N,) [m] along the measured rays, pose) by PnP: :func:`closed_form_ippe` (the
    fast path) for four points where it has a solution, else ``cv2.solvePnP`` (IPPE, then
    SQPnP), whose error then explains the failure.  Raises PoseEstimationError."""
    p = np.asarray(xy, dtype=np.float64)
    fast = closed_form_ippe(p, target)
    if fast is not None:
        return fast
    pose, normal, t, xs, ys = _solve(p, target)
    depths = _ray_depths(normal, t, xs, ys)
    if not math.isfinite(sum(depths)) or min(depths) <= 0:
        raise PoseEstimationError("a measured ray does not meet the target plane in front of the camera",
                                  np.array(depths))
    return np.array(depths), pose


def _reprojection(R, t, object_points, xs, ys) -> tuple[float, list[float]]:
    """(sum of the squared reprojection errors [normalised units^2] of the points in front of
    the camera, the depths [m] of all) of the target's points (X, Y, Z) [m] seen from (R, t)
    (rows of R), against the measured normalised points (xs, ys)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    tx, ty, tz = t
    squared, depths = 0.0, []
    for (X, Y, Z), x, y in zip(object_points, xs, ys):
        cz = r20 * X + r21 * Y + r22 * Z + tz
        depths.append(cz)
        if cz > 0:
            ex = (r00 * X + r01 * Y + r02 * Z + tx) / cz - x
            ey = (r10 * X + r11 * Y + r12 * Z + ty) / cz - y
            squared += ex * ex + ey * ey
    return squared, depths
