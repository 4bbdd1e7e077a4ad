"""Target pose and per-point depths (vision.pose)."""

import numpy as np
import pytest

import vision.pose
from vision.exceptions import PoseEstimationError
from vision.geometry import rotation_about, transform, viewing_pose
from vision.pose import closed_form_ippe, estimate_pose, pnp_depths
from vision.target import TargetModel

TARGET = TargetModel()

POSES = [
    viewing_pose(0.6),
    viewing_pose(0.6, (0, 1, 0), 20.0),
    viewing_pose(0.8, (1, 0, 0), 40.0, offset=(0.1, -0.05)),
    (rotation_about((0, 0, 1), 2.0) @ rotation_about((1, 1, 0), 0.6), np.array([-0.1, 0.05, 1.1])),
]


def normalised(R, t):
    P = transform(R, t, TARGET.points)
    return P[:, :2] / P[:, 2:], P[:, 2]


@pytest.mark.parametrize("pose", range(len(POSES)))
def test_pnp_recovers_pose_and_depths_exactly(pose):
    R, t = POSES[pose]
    xy, z = normalised(R, t)
    depths, est = pnp_depths(xy, TARGET)
    np.testing.assert_allclose(est.R, R, atol=1e-9)
    np.testing.assert_allclose(est.t, t, atol=1e-9)
    np.testing.assert_allclose(depths, z, rtol=1e-9)
    assert est.reprojection_rms < 1e-9
    # the plane 1/Z = A x + B y + C holds at every dot
    A, B, C = est.plane
    np.testing.assert_allclose(1 / z, A * xy[:, 0] + B * xy[:, 1] + C, rtol=1e-9)


def test_depths_with_pixel_noise_are_close():
    rng = np.random.default_rng(0)
    R, t = POSES[2]
    xy, z = normalised(R, t)
    f = 500.0  # [px]
    for _ in range(10):
        depths, est = pnp_depths(xy + rng.normal(0, 0.3 / f, xy.shape), TARGET)
        np.testing.assert_allclose(depths, z, rtol=0.02)
        assert est.reprojection_rms * f < 1.0


def test_mirrored_or_crossed_labels_are_rejected():
    xy, _ = normalised(*POSES[1])
    with pytest.raises(PoseEstimationError):
        pnp_depths(xy[[0, 3, 2, 1]], TARGET)  # mirror image: the target seen from its back
    with pytest.raises(PoseEstimationError):
        pnp_depths(xy[[0, 2, 1, 3]], TARGET)  # crossed quadrilateral
    with pytest.raises(PoseEstimationError):
        estimate_pose(xy[:3], TARGET)


def test_a_non_finite_ippe_solution_falls_back_to_sqpnp(monkeypatch):
    """OpenCV's IPPE returns ok with NaN for some clean views: the pose must still be found."""
    import cv2

    real_solve = cv2.solvePnP
    calls = []

    def solve(obj, img, K, dist, flags):
        calls.append(flags)
        if flags == cv2.SOLVEPNP_IPPE:
            return True, np.full((3, 1), np.nan), np.full((3, 1), np.nan)
        return real_solve(obj, img, K, dist, flags=flags)

    monkeypatch.setattr(cv2, "solvePnP", solve)
    R, t = POSES[1]
    xy, z = normalised(R, t)
    est = estimate_pose(xy, TARGET)  # the OpenCV path (pnp_depths: test_pnp_depths_falls_back_to_opencv)
    depths = est.depths_along_rays(xy)
    assert calls == [cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP]
    np.testing.assert_allclose(est.R, R, atol=1e-6)
    np.testing.assert_allclose(depths, z, rtol=1e-6)


def test_no_finite_solution_from_any_solver_is_a_clear_error(monkeypatch):
    import cv2

    monkeypatch.setattr(cv2, "solvePnP", lambda *a, **k: (True, np.full((3, 1), np.nan), np.zeros((3, 1))))
    xy, _ = normalised(*POSES[0])
    with pytest.raises(PoseEstimationError, match="IPPE: no finite solution; SQPnP: no finite solution"):
        estimate_pose(xy, TARGET)


def closed_form(xy):
    """The compiled closed-form pose (skipped where the install did not build it)."""
    pytest.importorskip("vision._frame_math", reason="vision._frame_math was not built (no C compiler at install)")
    out = closed_form_ippe(xy, TARGET)
    if out is None:
        raise PoseEstimationError("no closed-form solution")
    return out


def test_closed_form_ippe_is_opencvs_ippe():
    """The compiled closed form (pnp_depths' fast path) against cv2.solvePnP(SOLVEPNP_IPPE) on
    random poses, up to 60 deg tilts, with noise from none to 0.5 px (f = 500 px)."""
    rng = np.random.default_rng(1)
    compared = 0
    for k in range(600):
        R = rotation_about((0, 0, 1), rng.uniform(-3, 3)) @ rotation_about((*rng.uniform(-1, 1, 2), 0), rng.uniform(0, 1.05))
        t = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(0.4, 1.2)])
        xy, _ = normalised(R, t)
        xy = xy + rng.normal(0.0, (0.0, 2e-5, 2e-4, 1e-3)[k % 4], xy.shape)
        reference = estimate_pose(xy, TARGET)
        depths, pose = closed_form(xy)
        np.testing.assert_allclose(pose.R, reference.R, atol=1e-10)
        np.testing.assert_allclose(pose.t, reference.t, rtol=1e-10)
        np.testing.assert_allclose(depths, reference.depths_along_rays(xy), rtol=1e-10)
        assert abs(pose.reprojection_rms - reference.reprojection_rms) < 1e-12
        compared += 1
    assert compared == 600


def test_pnp_depths_falls_back_to_opencv_when_the_closed_form_fails(monkeypatch):
    import cv2

    calls = []
    real_solve = cv2.solvePnP

    def solve(*args, **kwargs):
        calls.append(kwargs["flags"])
        return real_solve(*args, **kwargs)

    monkeypatch.setattr(vision.pose, "closed_form_ippe", lambda xy, target: None)
    monkeypatch.setattr(cv2, "solvePnP", solve)
    R, t = POSES[2]
    xy, z = normalised(R, t)
    depths, est = pnp_depths(xy, TARGET)
    assert calls == [cv2.SOLVEPNP_IPPE]
    np.testing.assert_allclose(depths, z, rtol=1e-9)
    np.testing.assert_allclose(est.t, t, atol=1e-9)


def test_closed_form_rejects_what_has_no_pose():
    xy, _ = normalised(*POSES[1])
    with pytest.raises(PoseEstimationError):
        closed_form(xy[[0, 2, 1, 3]])  # crossed
    with pytest.raises(PoseEstimationError):
        closed_form(np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.05, 0.0]]))  # aligned
    with pytest.raises(PoseEstimationError):
        closed_form(xy[:3])  # three points


def test_closed_form_translation_is_the_least_squares_solution():
    """The closed form's translation is the least-squares solution of x_k (r3 . X_k + t_z) =
    r1 . X_k + t_x (y alike) for its rotation."""
    rng = np.random.default_rng(5)
    for R, t in POSES:
        xy, _ = normalised(R, t)
        xy = xy + rng.normal(0.0, 2e-4, xy.shape)
        _, pose = closed_form(xy)
        t_est = pose.t
        Rm = pose.R
        P = TARGET.points @ Rm.T  # R X_k
        A = np.zeros((8, 3))
        A[:4, 0] = A[4:, 1] = -1.0
        A[:4, 2], A[4:, 2] = xy[:, 0], xy[:, 1]
        b = np.concatenate([P[:, 0] - xy[:, 0] * P[:, 2], P[:, 1] - xy[:, 1] * P[:, 2]])
        np.testing.assert_allclose(t_est, np.linalg.lstsq(A, b, rcond=None)[0], rtol=1e-12, atol=1e-14)
