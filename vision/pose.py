"""Target pose and per-point depths, for exact interaction matrices at any pose.

Two ways to get the depths Z_k of the dots (the setting ``depth_mode`` of the pipeline):

- ``"pnp"``: the camera-from-target pose by IPPE (Collins & Bartoli 2014, exact for four
  coplanar points) on the *normalised* points (K = I, distortion already removed), then the
  depths where each measured ray meets the target plane 1/Z = A x + B y + C (docs/method.md §5),
  so that the depths match the measured points.  :func:`pnp_depths` runs IPPE in closed form on
  Python floats (:func:`ippe_pose`, the same solution as ``cv2.solvePnP`` with
  ``SOLVEPNP_IPPE`` to rounding, several times cheaper for four points) and falls back to
  ``cv2.solvePnP`` (IPPE, then SQPnP) when the closed form has no solution;
  :func:`estimate_pose` (the labellings tried at acquisition) calls ``cv2.solvePnP``;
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


def pnp_depths(xy, target: TargetModel) -> tuple[np.ndarray, TargetPose]:
    """(depths (N,) [m] along the measured rays, pose) by PnP: :func:`ippe_pose`, else (no
    closed-form solution: degenerate or crossed points) ``cv2.solvePnP``, whose error then
    explains the failure.  Raises PoseEstimationError."""
    try:
        return ippe_pose(xy, target)
    except PoseEstimationError:
        pass
    pose, normal, t, xs, ys = _solve(xy, target)
    depths = _ray_depths(normal, t, xs, ys)
    if not math.isfinite(sum(depths)) or min(depths) <= 0:
        raise PoseEstimationError("a measured ray does not meet the target plane in front of the camera",
                                  np.array(depths))
    return np.array(depths), pose



#: 1 - |c|^2 of a unit column c computed in floats is exact to a few eps (2.2e-16)
_ROUNDING_FLOOR = 8.0 * 2.220446049250313e-16


def _rotate_to_z(ax: float, ay: float, az: float) -> tuple[tuple[float, float, float], ...]:
    """Rows of the rotation R_a taking the unit vector along (ax, ay, az) to the z axis (the
    rotation about their common normal; the half turn about x when it points along -z)."""
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    ax, ay, az = ax / norm, ay / norm, az / norm
    if abs(1.0 + az) < 1e-7:
        return (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)
    d = 1.0 / (1.0 + az)
    return ((1.0 - ax * ax * d, -ax * ay * d, -ax), (-ax * ay * d, 1.0 - ay * ay * d, -ay),
            (ax, ay, 1.0 - (ax * ax + ay * ay) * d))


def _ippe_rotations(j00, j01, j10, j11, p, q):
    """The two rotations (as rows) of IPPE (Collins & Bartoli 2014, "Infinitesimal Plane-Based
    Pose Estimation", IJCV 109(3)): the
    camera-from-plane rotations whose first two columns, seen through the ray (p, q, 1),
    give the homography's Jacobian J at the plane's origin up to the scale gamma."""
    (r00, r10, r20), (r01, r11, r21), (r02, r12, r22) = _rotate_to_z(p, q, 1.0)  # R_v = R_a^T
    b00, b01, b10, b11 = r00 - p * r20, r01 - p * r21, r10 - q * r20, r11 - q * r21
    inv_det = 1.0 / (b00 * b11 - b01 * b10)
    # A = B^-1 J, and its largest singular value gamma
    a00 = inv_det * (b11 * j00 - b01 * j10)
    a01 = inv_det * (b11 * j01 - b01 * j11)
    a10 = inv_det * (b00 * j10 - b10 * j00)
    a11 = inv_det * (b00 * j11 - b10 * j01)
    ata00, ata01, ata11 = a00 * a00 + a01 * a01, a00 * a10 + a01 * a11, a10 * a10 + a11 * a11
    spread = ata00 - ata11
    gamma = math.sqrt(0.5 * (ata00 + ata11 + math.sqrt(spread * spread + 4.0 * ata01 * ata01)))
    if not gamma > 1e-7:
        raise PoseEstimationError(f"degenerate homography (IPPE gamma {gamma:.3g})")
    t00, t01, t10, t11 = a00 / gamma, a01 / gamma, a10 / gamma, a11 / gamma
    # bottom row of the rotation: sqrt(1 - |column of R~|^2); a value under the rounding level of
    # that difference is rounding (a view parallel to the target: without this, sqrt(eps) tilts)
    d0 = (1.0 - t00) * (1.0 + t00) - t10 * t10
    d1 = (1.0 - t01) * (1.0 + t01) - t11 * t11
    c0 = math.sqrt(d0) if d0 > _ROUNDING_FLOOR else 0.0
    c1 = math.sqrt(d1) if d1 > _ROUNDING_FLOOR else 0.0
    if -t00 * t01 - t10 * t11 < 0:
        c1 = -c1
    cross = t00 * t11 - t01 * t10
    k0, k1 = c1 * t10 - c0 * t11, c0 * t01 - c1 * t00
    # R = R_v [[R~, k], [c, cross]] for (c, k) and (-c, -k): per row of R_v, the shared part u
    # and the part e whose sign differs
    rows_1, rows_2 = [], []
    for ra, rb, rc in ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22)):
        u0, u1, u2 = t00 * ra + t10 * rb, t01 * ra + t11 * rb, k0 * ra + k1 * rb
        e0, e1, e2 = c0 * rc, c1 * rc, cross * rc
        rows_1.append((u0 + e0, u1 + e1, u2 + e2))
        rows_2.append((u0 - e0, u1 - e1, e2 - u2))
    return rows_1, rows_2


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


def ippe_floats(xs: list[float], ys: list[float], target: TargetModel):
    """IPPE in closed form on the four normalised points given as Python floats (``xs``, ``ys``
    in the model's order): (depths [m] along the measured rays, R as three rows, t [m],
    sum of the squared reprojection errors [normalised units^2]), all Python floats.  The
    core of :func:`ippe_pose` (which documents the method), for callers that hold floats
    already (the pipeline's tracked frames).  Raises PoseEstimationError as ippe_pose.

    Computed by the compiled :mod:`vision._frame_math` when the install built it (the same
    operations: tests/test_frame_math.py), else by :func:`_ippe_floats_python`, which also
    raises the errors (the compiled code returns None where it would)."""
    if _compiled_ippe is not None:
        out = _compiled_ippe(*xs, *ys, target.width, target.height)
        if out is not None:
            return list(out[:4]), [out[4:7], out[7:10], out[10:13]], out[13:16], out[16]
    return _ippe_floats_python(xs, ys, target)


def _ippe_floats_python(xs: list[float], ys: list[float], target: TargetModel):
    """:func:`ippe_floats` in Python (the compiled module's twin).

    The target's dots are (-W, -H), (W, -H), (W, H), (-W, H) [m] in its plane (W, H its half
    width and height, :attr:`TargetModel.points`), so the sums of the least-squares
    translation and the reprojection come out in a few products of signed sums."""
    (x0, x1, x2, x3), (y0, y1, y2, y3) = xs, ys
    # unit square (0,0), (1,0), (1,1), (0,1) -> the four points: H_sq = [[a, b, c], [d, e, f], [g, h, 1]]
    sx, sy = x0 - x1 + x2 - x3, y0 - y1 + y2 - y3
    dx1, dx2, dy1, dy2 = x1 - x2, x3 - x2, y1 - y2, y3 - y2
    den = dx1 * dy2 - dx2 * dy1
    if not abs(den) > 1e-15:
        raise PoseEstimationError(f"degenerate quadrilateral (three points aligned): {den:.3g}")
    g, h = (sx * dy2 - dx2 * sy) / den, (dx1 * sy - sx * dy1) / den
    a, b, c = x1 - x0 + g * x1, x3 - x0 + h * x3, x0
    d, e, f = y1 - y0 + g * y1, y3 - y0 + h * y3, y0
    # the target's plane (X, Y) [m] -> the square: u = X / width + 1/2, v = Y / height + 1/2
    width, height = target.width, target.height
    iw, ih = 1.0 / width, 1.0 / height
    w_centre = 0.5 * (g + h) + 1.0
    if not w_centre > 0:
        raise PoseEstimationError("the target's centre would be behind the camera")
    k = 1.0 / w_centre
    h00, h01, h02 = a * iw * k, b * ih * k, (0.5 * (a + b) + c) * k
    h10, h11, h12 = d * iw * k, e * ih * k, (0.5 * (d + e) + f) * k
    h20, h21 = g * iw * k, h * ih * k
    rotations = _ippe_rotations(h00 - h20 * h02, h01 - h21 * h02, h10 - h20 * h12, h11 - h21 * h12, h02, h12)
    # least-squares translation: the 3x3 normal equations of x_k (r3 . X_k + t_z) = r1 . X_k + t_x
    # (and y alike) over the points X_k = (X_k, Y_k, 0); their matrix [[n, 0, -sum x], [0, n,
    # -sum y], [-sum x, -sum y, sum q]] (q = x^2 + y^2) does not depend on R, their right-hand
    # side b = (r20 xX + r21 xY, r20 yX + r21 yY, r00 xX + r01 xY + r10 yX + r11 yY - r20 qX -
    # r21 qY) with xX = sum x_k X_k and so on (sum X_k = sum Y_k = 0)
    W, H = 0.5 * width, 0.5 * height
    q0, q1, q2, q3 = x0 * x0 + y0 * y0, x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    xX, xY = W * (x1 + x2 - x0 - x3), H * (x2 + x3 - x0 - x1)
    yX, yY = W * (y1 + y2 - y0 - y3), H * (y2 + y3 - y0 - y1)
    qX, qY = W * (q1 + q2 - q0 - q3), H * (q2 + q3 - q0 - q1)
    s02, s12, s22 = -(x0 + x1 + x2 + x3), -(y0 + y1 + y2 + y3), q0 + q1 + q2 + q3
    inv_det = 1.0 / (16.0 * s22 - 4.0 * s12 * s12 - 4.0 * s02 * s02)
    c00, c01, c02 = inv_det * (4.0 * s22 - s12 * s12), inv_det * s02 * s12, -4.0 * inv_det * s02
    c11, c12, c22 = inv_det * (4.0 * s22 - s02 * s02), -4.0 * inv_det * s12, 16.0 * inv_det
    best = None
    for R in rotations:
        (r00, r01, _), (r10, r11, _), (r20, r21, _) = R
        b0, b1 = r20 * xX + r21 * xY, r20 * yX + r21 * yY
        b2 = r00 * xX + r01 * xY + r10 * yX + r11 * yY - r20 * qX - r21 * qY
        tx = c00 * b0 + c01 * b1 + c02 * b2
        ty = c01 * b0 + c11 * b1 + c12 * b2
        tz = c02 * b0 + c12 * b1 + c22 * b2
        # the dots in the camera frame, t -+ W r1 -+ H r2 in the model's order: their depths, and
        # the squared reprojection error when all are in front of the camera
        az, bz = W * r20, H * r21
        z0, z1, z2, z3 = tz - az - bz, tz + az - bz, tz + az + bz, tz - az + bz
        if not (z0 > 0 and z1 > 0 and z2 > 0 and z3 > 0):
            continue
        ax, bx, ay, by = W * r00, H * r01, W * r10, H * r11
        e0, e1, e2, e3 = (tx - ax - bx) / z0 - x0, (tx + ax - bx) / z1 - x1, (tx + ax + bx) / z2 - x2, (tx - ax + bx) / z3 - x3
        f0, f1, f2, f3 = (ty - ay - by) / z0 - y0, (ty + ay - by) / z1 - y1, (ty + ay + by) / z2 - y2, (ty - ay + by) / z3 - y3
        squared = e0 * e0 + f0 * f0 + e1 * e1 + f1 * f1 + e2 * e2 + f2 * f2 + e3 * e3 + f3 * f3
        if best is None or squared < best[0]:
            best = (squared, R, (tx, ty, tz))
    if best is None:
        raise PoseEstimationError("the target would be behind the camera")
    squared, R, t = best
    # depths where the measured rays meet the target plane n . P = n . t (n = R's third column)
    # (_ray_depths unrolled for the four points: its call and loop cost 1.5 µs of 11 here)
    nx, ny, nz = R[0][2], R[1][2], R[2][2]
    d = nx * t[0] + ny * t[1] + nz * t[2]
    depths = [d / (nx * x0 + ny * y0 + nz), d / (nx * x1 + ny * y1 + nz), d / (nx * x2 + ny * y2 + nz),
              d / (nx * x3 + ny * y3 + nz)]
    if not math.isfinite(sum(depths) + squared):
        raise PoseEstimationError("no finite closed-form IPPE solution", depths)
    if d <= 0 or min(depths) <= 0:
        raise PoseEstimationError("the target would be behind the camera or seen from its back", depths)
    return depths, R, t, squared


def ippe_pose(xy, target: TargetModel) -> tuple[np.ndarray, TargetPose]:
    """(depths (4,) [m] along the measured rays, pose): IPPE (Collins & Bartoli 2014) in closed
    form on Python floats, the same solution as ``cv2.solvePnP(..., SOLVEPNP_IPPE)`` (to
    rounding) at a fraction of its cost for the target's four points (every frame of the
    pipeline: :func:`pnp_depths`).  ``xy``: (4, 2) normalised points of the TargetModel's
    rectangle (centred on its origin), in the model's order.

    The homography from the target's plane to the normalised points is exact for four points
    (Heckbert's square-to-quadrilateral map, 1989, composed with the rectangle's scaling); IPPE's two
    rotations come from its Jacobian at the target's centre, each with its least-squares
    translation, and the one with the smaller reprojection error wins.  Raises
    PoseEstimationError for a degenerate quadrilateral or the target behind the camera."""
    p = np.asarray(xy, dtype=float)
    if p.shape != (4, 2):
        raise PoseEstimationError(f"the closed-form pose needs (4, 2) points, got {p.shape}")
    xs, ys = p.T.tolist()
    depths, R, t, squared = ippe_floats(xs, ys, target)
    pose = TargetPose(R=np.array(R), t=np.array(t), reprojection_rms=math.sqrt(squared / 8.0))
    return np.array(depths), pose
