"""The compiled pose and moment features (vision/_frame_math.c), the fast paths, against their
portable paths: the pose against ``cv2.solvePnP`` (IPPE), the features against the numpy
formula of vision.features; None exactly where there is no solution (the portable path then
raises the specific error)."""

from __future__ import annotations

import numpy as np
import pytest

import vision.features
import vision.pose
from vision.exceptions import DegenerateFeatures, PoseEstimationError
from vision.features import moment_features
from vision.geometry import rotation_about, transform
from vision.pose import closed_form_ippe, estimate_pose, pnp_depths
from vision.target import TargetModel

frame_math = pytest.importorskip("vision._frame_math", reason="vision._frame_math was not built (no C compiler at install)")

TARGET = TargetModel()


def random_views(rng, count):
    """Normalised images of the target from random poses (tilts up to 75 deg, any roll), in front of the camera."""
    for _ in range(count):
        axis = rng.normal(size=3)
        R = rotation_about((0, 0, 1), rng.uniform(-np.pi, np.pi)) @ rotation_about(axis, rng.uniform(0, 1.3))
        t = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0.25, 2.0)])
        points = transform(R, t, TARGET.points)
        if np.all(points[:, 2] > 0.05):
            yield points[:, :2] / points[:, 2:], points[:, 2]


def test_compiled_ippe_is_opencvs_ippe():
    """The compiled closed form against cv2.solvePnP(SOLVEPNP_IPPE) on random views with noise
    (up to 1e-3 normalised units, 0.5 px at f = 500 px): the same pose, depths and residual."""
    rng = np.random.default_rng(0)
    compared = 0
    for k, (xy, _) in enumerate(random_views(rng, 400)):
        xy = xy + rng.normal(0.0, (0.0, 2e-5, 2e-4, 1e-3)[k % 4], xy.shape)
        fast = closed_form_ippe(xy, TARGET)
        try:
            reference = estimate_pose(xy, TARGET)
        except PoseEstimationError:
            continue
        if fast is None:  # no closed-form solution: cv2 may still find one at a grazing view
            continue
        depths, pose = fast
        np.testing.assert_allclose(pose.R, reference.R, atol=1e-9)
        np.testing.assert_allclose(pose.t, reference.t, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(depths, reference.depths_along_rays(xy), rtol=1e-9)
        assert abs(pose.reprojection_rms - reference.reprojection_rms) < 1e-11
        compared += 1
    assert compared > 350


def test_compiled_ippe_returns_none_where_there_is_no_pose():
    aligned = ([0.0, 0.1, 0.2, 0.3], [0.0, 0.1, 0.2, 0.3])
    mirrored = ([-0.1, 0.1, 0.1, -0.1], [0.1, 0.1, -0.1, -0.1])  # the target seen from its back
    crossed = ([-0.1, 0.1, -0.1, 0.1], [-0.1, -0.1, 0.1, 0.1])  # its centre would be behind the camera
    for xs, ys in (aligned, mirrored, crossed):
        assert frame_math.ippe(*xs, *ys, TARGET.width, TARGET.height) is None
        with pytest.raises(PoseEstimationError):
            pnp_depths(np.array([xs, ys]).T, TARGET)  # the compiled None, then cv2's error
    with pytest.raises(TypeError):
        frame_math.ippe(0.0, 0.1, 0.2)
    with pytest.raises(TypeError):
        frame_math.ippe(*"abcdefgh", 0.1, 0.1)


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_compiled_moment_features_are_the_numpy_moment_features(method, monkeypatch):
    """moment_features by the compiled code and by the numpy formula (the portable path) on
    random point sets of 3 to 64 points: the same numbers to rounding."""
    rng = np.random.default_rng(1)
    cases = []
    for n in (3, 4, 5, 8, 64):
        for _ in range(60):
            xy = rng.normal(scale=0.2, size=(n, 2))
            z = rng.uniform(0.2, 3.0, n)
            i, j = rng.choice(n, 2, replace=False).tolist()
            refs = dict(area_ref=float(rng.uniform(0.01, 0.2)), depth_ref=float(rng.uniform(0.3, 1.0)))
            assert frame_math.moment_terms(*xy.T.tolist(), z.tolist(), i, j, *refs.values(), method == "exact") is not None
            cases.append((xy, z, (i, j), refs, moment_features(xy, z, diagonal=(i, j), method=method, **refs)))
    monkeypatch.setattr(vision.features, "_compiled_moment_terms", None)
    for xy, z, diagonal, refs, compiled in cases:
        portable = moment_features(xy, z, diagonal=diagonal, method=method, **refs)
        np.testing.assert_allclose(compiled.s, portable.s, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(compiled.L, portable.L, rtol=0, atol=1e-12 * np.abs(portable.L).max())
        assert compiled.area == pytest.approx(portable.area, rel=1e-13)
        assert compiled.depth == pytest.approx(portable.depth, rel=1e-13)
    assert len(cases) == 300


def test_beyond_64_points_the_numpy_path_answers():
    rng = np.random.default_rng(2)
    xy, z = rng.normal(scale=0.2, size=(65, 2)), rng.uniform(0.2, 3.0, 65)
    assert frame_math.moment_terms(*xy.T.tolist(), z.tolist(), 0, 2, 0.1, 0.6, True) is None
    assert moment_features(xy, z, area_ref=0.1, depth_ref=0.6).s.shape == (6,)


def test_compiled_moment_terms_return_none_where_numpy_raises(monkeypatch):
    square = ([0.1, -0.1, -0.1, 0.1], [0.1, 0.1, -0.1, -0.1])  # isotropic: I1 = 0
    point = ([0.1] * 4, [0.2] * 4)  # no area
    diagonal = ([0.0, 0.1, 0.0, 0.3], [0.0, 0.2, 0.0, 0.1])  # ends 0 and 2 coincide
    for xs, ys in (square, point, diagonal):
        assert frame_math.moment_terms(xs, ys, [1.0] * 4, 0, 2, 0.1, 0.6, True) is None
        with pytest.raises(DegenerateFeatures):  # the compiled None, then numpy's error
            moment_features(np.array([xs, ys]).T, 1.0, area_ref=0.1, depth_ref=0.6)
    for bad in ((np.zeros(4), [0.0] * 4, [1.0] * 4), ([0.0] * 4, [0.0] * 3, [1.0] * 4), (["a"] * 4, [0.0] * 4, [1.0] * 4)):
        with pytest.raises(TypeError):
            frame_math.moment_terms(*bad, 0, 2, 0.1, 0.6, True)
    assert frame_math.moment_terms([0.0, 0.1, 0.2], [0.0, 0.3, 0.1], [1.0] * 3, 0, 3, 0.1, 0.6, True) is None


def test_the_portable_paths_are_what_an_install_without_the_module_runs(monkeypatch):
    """Without the compiled module the pose is cv2.solvePnP's and the features numpy's: the
    same numbers as with it."""
    rng = np.random.default_rng(3)
    views = list(random_views(rng, 20))
    fast = [(pnp_depths(xy, TARGET), moment_features(xy, z, area_ref=0.05, depth_ref=0.6)) for xy, z in views]
    monkeypatch.setattr(vision.pose, "_compiled_ippe", None)
    monkeypatch.setattr(vision.features, "_compiled_moment_terms", None)
    assert closed_form_ippe(views[0][0], TARGET) is None
    for (xy, z), ((depths, pose), features) in zip(views, fast):
        portable_depths, portable_pose = pnp_depths(xy, TARGET)
        np.testing.assert_allclose(depths, portable_depths, rtol=1e-9)
        np.testing.assert_allclose(pose.R, portable_pose.R, atol=1e-9)
        np.testing.assert_allclose(features.L, moment_features(xy, z, area_ref=0.05, depth_ref=0.6).L,
                                   rtol=0, atol=1e-12 * np.abs(features.L).max())
