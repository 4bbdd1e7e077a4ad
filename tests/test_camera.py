"""Camera intrinsics (vision.camera) and the target model (vision.target)."""

import math

import numpy as np
import pytest

from vision.camera import CameraIntrinsics
from vision.camera_files import load_intrinsics
from vision.exceptions import InvalidIntrinsics, InvalidPoints, VisionError
from vision.target import TargetModel


def test_from_fovy_square_pixels_centred_principal_point():
    K = CameraIntrinsics.from_fovy(640, 480, 45.0)
    assert K.fx == K.fy == pytest.approx(240.0 / math.tan(math.radians(22.5)))
    assert (K.cx, K.cy) == (319.5, 239.5)
    # the top and bottom image edges (v = -0.5 and 479.5) are at +-fovy/2
    xy = K.pixel_to_normalized([[319.5, -0.5], [319.5, 479.5]])
    np.testing.assert_allclose(np.degrees(np.arctan(xy[:, 1])), [-22.5, 22.5])
    np.testing.assert_allclose(K.K, [[K.fx, 0, 319.5], [0, K.fy, 239.5], [0, 0, 1]])


def test_pixel_normalised_round_trip_with_and_without_distortion():
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [639, 479], (50, 2))
    for dist in (None, (-0.12, 0.03, 0.001, -0.0005, 0.0)):
        K = CameraIntrinsics(640, 480, 600.0, 605.0, 322.0, 241.0, dist)
        np.testing.assert_allclose(K.normalized_to_pixel(K.pixel_to_normalized(uv)), uv, atol=1e-4)
    K = CameraIntrinsics(640, 480, 600.0, 605.0, 322.0, 241.0)
    np.testing.assert_allclose(K.project([[0.1, -0.2, 2.0]]), [[600 * 0.05 + 322, 605 * -0.1 + 241]])
    assert list(K.contains([[-0.5, 0], [639.6, 10], [100, 100]])) == [True, False, True]


def test_json_round_trip(tmp_path):
    K = CameraIntrinsics(800, 600, 700.0, 701.0, 399.0, 300.5, (0.1, -0.01, 0.0, 0.0, 0.001))
    K.save(tmp_path / "cam.json")
    assert load_intrinsics(tmp_path / "cam.json") == K
    (tmp_path / "bad.json").write_text("{\"width\": 10}")
    with pytest.raises(InvalidIntrinsics):
        load_intrinsics(tmp_path / "bad.json")
    with pytest.raises(InvalidIntrinsics):
        load_intrinsics(tmp_path / "missing.json")


def test_invalid_intrinsics_and_points():
    with pytest.raises(InvalidIntrinsics):
        CameraIntrinsics(640, 0, 500, 500, 320, 240)
    with pytest.raises(InvalidIntrinsics):
        CameraIntrinsics(640, 480, -5, 500, 320, 240)
    with pytest.raises(InvalidIntrinsics):
        CameraIntrinsics(640, 480, 500, 500, 320, 240, (0.1, 0.2))
    with pytest.raises(InvalidIntrinsics):
        CameraIntrinsics.from_fovy(640, 480, 190)
    K = CameraIntrinsics.from_fovy(640, 480, 45.0)
    with pytest.raises(InvalidPoints):
        K.pixel_to_normalized([[1.0, np.nan]])
    with pytest.raises(InvalidPoints):
        K.project([[0.0, 0.0, -1.0]])


def test_target_model_points_and_validation():
    T = TargetModel()
    P = T.points
    assert P.shape == (4, 3) and np.all(P[:, 2] == 0)
    assert np.linalg.norm(P[1] - P[0]) == pytest.approx(0.20)  # 0 -> 1 is a long edge
    assert np.linalg.norm(P[2] - P[1]) == pytest.approx(0.14)
    np.testing.assert_allclose(P.mean(axis=0), 0)
    assert TargetModel.from_dict(T.to_dict()) == T
    with pytest.raises(VisionError):
        TargetModel(width=0.1, height=0.2)
    with pytest.raises(VisionError):
        TargetModel(dot_radius=0.08)
