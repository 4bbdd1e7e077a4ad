"""Image/pixels -> FeatureSet (vision.pipeline), desired features, image sources."""

import json

import cv2
import numpy as np
import pytest

from vision.camera import CameraIntrinsics
from vision.exceptions import SourceError, SourceExhausted, TooFewDots, VisionError
from vision.features import feature_error, moment_features
from vision.geometry import rotation_about, transform, viewing_pose
from vision.desired import DesiredFeatures, DesiredFormatError
from vision.pipeline import (
    LOST_REASONS,
    TargetLost,
    VisionPipeline,
)
from vision.sources import FileSource, VideoCaptureSource, open_source
from vision.synthetic import render_discs, render_target
from vision.target import TargetModel

K = CameraIntrinsics.from_fovy(640, 480, 50.0)
TARGET = TargetModel()
#: desired pose: centred, tilted 20 deg about the target's long-side axis (well conditioned;
#: about the short-side axis the stacked matrix is singular near 20.8 deg, see test_features)
DESIRED_POSE = viewing_pose(0.6, (1, 0, 0), 20.0)
CURRENT_POSE = (rotation_about((0, 0, 1), 0.4) @ rotation_about((1, 0.5, 0), 0.5), np.array([0.04, -0.03, 0.8]))


@pytest.fixture
def desired():
    return DesiredFeatures.from_pose(*DESIRED_POSE, K, TARGET)


def truth_features(R, t, desired):
    P = transform(R, t, TARGET.points)
    return moment_features(P[:, :2] / P[:, 2:], P[:, 2], area_ref=desired.area_ref, depth_ref=desired.depth_ref)


def test_desired_pose_features_and_conditioning(desired):
    assert desired.s_star[3] == pytest.approx(desired.depth_ref)  # a_n* = Z*
    assert abs(desired.s_star[0]) < 1e-12  # centred
    sv = truth_features(*DESIRED_POSE, desired).singular_values()
    print("singular values of the stacked 6x6 at the desired pose:", np.array2string(sv, precision=4))
    assert sv[-1] > 0.05 and sv[0] / sv[-1] < 30


def test_process_pixels_at_desired_view_has_zero_error(desired):
    pipe = VisionPipeline(K, TARGET, desired)
    fs = pipe.process_pixels(desired.uv[[2, 3, 0, 1]], stamp=1.5)  # any order: labelled inside
    assert fs.valid and fs.lost_reason is None and fs.stamp == 1.5
    np.testing.assert_allclose(fs.error, 0, atol=1e-12)
    np.testing.assert_allclose(fs.L, truth_features(*DESIRED_POSE, desired).L, atol=1e-9)
    assert fs.depth_source == "pnp" and fs.target_pose is not None
    np.testing.assert_allclose(fs.target_pose.t, DESIRED_POSE[1], atol=1e-9)
    e, L = fs.task("alpha")
    assert e.shape == (1,) and L.shape == (1, 6)


def test_process_pixels_exact_matrix_at_any_pose(desired):
    pipe = VisionPipeline(K, TARGET, desired)
    uv = K.project(transform(*CURRENT_POSE, TARGET.points))
    fs = pipe.process_pixels(uv, 0.0, labelled=True)
    truth = truth_features(*CURRENT_POSE, desired)
    np.testing.assert_allclose(fs.s, truth.s, atol=1e-9)
    np.testing.assert_allclose(fs.L, truth.L, atol=1e-8)
    np.testing.assert_allclose(fs.error, feature_error(truth.s, desired.s_star), atol=1e-9)


def test_prior_depth_mode_and_paper_method(desired):
    uv = K.project(transform(*CURRENT_POSE, TARGET.points))
    prior = VisionPipeline(K, TARGET, desired, depth_mode="prior").process_pixels(uv, 0.0)
    assert prior.depth_source == "prior" and prior.target_pose is None
    np.testing.assert_allclose(prior.depths, desired.depth_ref)
    paper = VisionPipeline(K, TARGET, desired, feature_method="paper").process_pixels(uv, 0.0)
    exact = VisionPipeline(K, TARGET, desired).process_pixels(uv, 0.0)
    np.testing.assert_allclose(paper.s, exact.s)
    assert np.abs(paper.L - exact.L).max() > 1e-3
    with pytest.raises(VisionError):
        VisionPipeline(K, TARGET, None, depth_mode="prior")


def test_pnp_failure_falls_back_to_prior_depth(desired):
    mirrored = desired.uv[[0, 3, 2, 1]]  # labelled as if seen from the back: no valid pose
    fs = VisionPipeline(K, TARGET, desired).process_pixels(mirrored, 0.0, labelled=True)
    assert fs.valid and fs.depth_source == "prior_fallback"
    np.testing.assert_allclose(fs.depths, desired.depth_ref)
    lost = VisionPipeline(K, TARGET, None).process_pixels(mirrored, 0.0, labelled=True)
    assert not lost.valid and lost.lost_reason == "pose_failed"


def test_lost_target_is_reported_not_raised(desired):
    pipe = VisionPipeline(K, TARGET, desired)
    outside = desired.uv.copy()
    outside[1, 0] = 700.0
    cases = {
        "out_of_image": pipe.process_pixels(outside, 0.0),
        "invalid_pixels": pipe.process_pixels(np.full((4, 2), np.nan), 0.0),
        "detection_failed": pipe.process_pixels(desired.uv[:3], 0.0),
        "degenerate": pipe.process_pixels(np.tile([[100.0, 100.0]], (4, 1)), 0.0),
        "too_few_dots": pipe.process_image(render_discs(desired.uv[:3], 8.0), 0.0),
        "too_many_dots": pipe.process_image(render_discs(np.vstack([desired.uv, [[30.0, 30.0]]]), 8.0), 0.0),
    }
    for reason, fs in cases.items():
        assert not fs.valid and fs.lost_reason == reason and reason in LOST_REASONS, (reason, fs.lost_detail)
        assert fs.s is None and fs.L is None and fs.error is None and fs.lost_detail
        with pytest.raises(TargetLost):
            fs.task("centre")


def test_process_image_matches_truth_and_tracks_over_a_sequence(desired):
    """Rendered frames along a path that turns 150 deg about the optical axis: features close
    to the truth from the exact projection, alpha continuous (tracked labels), window search
    giving the same answer as the full-image search."""
    tracked = VisionPipeline(K, TARGET, desired, tracking=False)  # window detection (tracker: test_tracking)
    full = VisionPipeline(K, TARGET, desired, roi_search=False, tracking=False)
    R0, t0 = CURRENT_POSE
    alphas = []
    for k in range(12):
        R = rotation_about((0, 0, 1), np.radians(150 * k / 11)) @ R0
        t = t0 + np.array([0.01 * k, -0.004 * k, -0.01 * k])
        image = render_target(K, TARGET, R, t, supersample=2, blur_sigma=0.7, noise_sigma=1.5, rng=k)
        fs = tracked.process_image(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), float(k))
        ref = full.process_image(image, float(k))
        assert fs.valid and ref.valid
        np.testing.assert_allclose(fs.s, ref.s, atol=1e-9)
        truth = truth_features(R, t, desired).s
        np.testing.assert_allclose(fs.s[[0, 1, 4, 5]], truth[[0, 1, 4, 5]], atol=2e-3)
        assert fs.s[3] == pytest.approx(truth[3], rel=5e-3)
        assert abs(feature_error(fs.s, truth)[2]) < 5e-3
        alphas.append(fs.s[2])
        assert set(fs.timings) == {"detect", "label", "pose", "features", "total"}
    steps = np.abs(np.diff(np.unwrap(alphas)))
    assert steps.max() < np.radians(20)


def test_teach_from_image_matches_desired_pose(desired, tmp_path):
    R, t = DESIRED_POSE
    image = render_target(K, TARGET, R, t, blur_sigma=0.6)
    pipe = VisionPipeline(K, TARGET)
    taught = pipe.teach(image=image)
    assert pipe.desired is taught
    np.testing.assert_allclose(feature_error(taught.s_star, desired.s_star), 0, atol=2e-3)
    assert taught.depth_ref == pytest.approx(desired.depth_ref, rel=2e-3)
    fs = pipe.process_image(image, 0.0)
    np.testing.assert_allclose(fs.error, 0, atol=1e-9)
    with pytest.raises(TooFewDots):
        pipe.teach(image=np.zeros((480, 640), np.uint8))
    taught.save(tmp_path / "desired.json")
    loaded = DesiredFeatures.load(tmp_path / "desired.json")
    np.testing.assert_allclose(loaded.s_star, taught.s_star)
    np.testing.assert_allclose(loaded.uv, taught.uv)
    assert (loaded.area_ref, loaded.depth_ref, loaded.diagonal) == (taught.area_ref, taught.depth_ref, (0, 2))


def test_desired_file_errors(tmp_path):
    bad = tmp_path / "bad.json"
    for content in ("not json", json.dumps({"schema": "other"}),
                    json.dumps({"schema": DesiredFeatures.SCHEMA, "version": 99}),
                    json.dumps({"schema": DesiredFeatures.SCHEMA, "version": 1, "s_star": [1, 2]})):
        bad.write_text(content)
        with pytest.raises(DesiredFormatError):
            DesiredFeatures.load(bad)


def test_file_source_replays_sorted_images(tmp_path):
    for i in (2, 0, 1):
        cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), np.full((8, 10), 10 * i, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    with FileSource(tmp_path, period=0.1, grey=True) as source:
        frames = list(source)
    assert [round(s, 6) for s, _ in frames] == [0.0, 0.1, 0.2]
    assert [int(img[0, 0]) for _, img in frames] == [0, 10, 20]
    with pytest.raises(SourceExhausted):
        source.read()
    looping = FileSource(tmp_path / "frame_001.png", loop=True)
    assert looping.read()[1].shape == (8, 10, 3) and looping.read()[1].shape == (8, 10, 3)
    assert isinstance(open_source(str(tmp_path)), FileSource)
    with pytest.raises(SourceError):
        FileSource(tmp_path / "missing")


def test_video_capture_source_reads_a_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    if not writer.isOpened():
        pytest.skip("no MJPG writer in this OpenCV build")
    for i in range(3):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    with open_source(str(path)) as source:
        assert isinstance(source, VideoCaptureSource)
        frames = list(source)
    assert len(frames) == 3 and frames[0][1].shape == (48, 64, 3)
    assert frames[0][0] <= frames[1][0] <= frames[2][0]
    with pytest.raises(SourceError):
        VideoCaptureSource(str(tmp_path / "missing.avi"))


def test_first_view_labels_follow_the_model_under_strong_perspective(desired):
    """Tilted 60 deg about the short-side axis, the long sides look shorter than the short ones
    (0.20 cos 60 = 0.10 < 0.14 m): the image rule alone labels from a short edge; the pipeline's
    first-view labelling checks both against the model with PnP and gets the right diagonal."""
    from vision.labelling import initial_permutation

    R, t = viewing_pose(0.6, (0, 1, 0), 60.0)
    truth = K.project(transform(R, t, TARGET.points))
    shuffled = truth[[1, 3, 2, 0]]

    def shift(labelled):
        return next(k for k in range(4) if np.allclose(labelled, np.roll(truth, -k, axis=0)))

    assert shift(shuffled[initial_permutation(shuffled)]) in (1, 3)
    fs = VisionPipeline(K, TARGET, desired).process_pixels(shuffled, 0.0)
    assert fs.valid and shift(fs.uv) in (0, 2)
    np.testing.assert_allclose(fs.target_pose.t, t, atol=1e-9)


def test_tracked_frames_have_opencvs_ippe_depths_and_the_numpy_features(desired, monkeypatch):
    """A tracked frame (the compiled pose and features where the install built them) has
    OpenCV's IPPE solution's depths (to rounding), its s and L those of the portable numpy
    path of moment_features on those depths."""
    import vision.features
    from vision.pose import estimate_pose

    pipe = VisionPipeline(K, TARGET, desired)
    frames = []
    for k in range(12):
        R = rotation_about((0, 0, 1), 0.04 * k) @ rotation_about((1, 0.4, 0), 0.3 + 0.01 * k)
        t = np.array([0.002 * k, 0.001 * k, 0.75 - 0.004 * k])
        fs = pipe.process_image(render_target(K, TARGET, R, t, blur_sigma=0.8, noise_sigma=2.0, rng=k), float(k))
        assert fs.valid and fs.depth_source == "pnp"
        if not fs.tracked:
            continue
        frames.append(fs)
        reference_pose = estimate_pose(fs.xy, TARGET)
        np.testing.assert_allclose(fs.depths, reference_pose.depths_along_rays(fs.xy), rtol=1e-10)
        np.testing.assert_allclose(fs.target_pose.R, reference_pose.R, atol=1e-10)
    assert len(frames) == 11
    monkeypatch.setattr(vision.features, "_compiled_moment_terms", None)  # the numpy path
    for fs in frames:
        ref = moment_features(fs.xy, fs.depths, area_ref=desired.area_ref, depth_ref=desired.depth_ref)
        np.testing.assert_allclose(fs.s, ref.s, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(fs.L, ref.L, rtol=0, atol=1e-12 * np.abs(ref.L).max())
        np.testing.assert_array_equal(fs.error, feature_error(fs.s, desired.s_star))
        np.testing.assert_array_equal(fs.xy, K.pixel_to_normalized(fs.uv))


def tracked_frames(pipe, count=10):
    """The tracked FeatureSets of ``pipe`` on a rendered sequence (the first frame is detected)."""
    frames = []
    for k in range(count):
        R = rotation_about((0, 0, 1), 0.03 * k) @ rotation_about((1, 0.4, 0), 0.3 + 0.01 * k)
        t = np.array([0.002 * k, -0.001 * k, 0.75 - 0.003 * k])
        fs = pipe.process_image(render_target(K, TARGET, R, t, blur_sigma=0.8, noise_sigma=2.0, rng=k), float(k))
        assert fs.valid
        if fs.tracked:
            frames.append(fs)
    assert len(frames) == count - 1
    return frames


def test_tracked_frames_with_the_papers_method_prior_depths_or_no_closed_form(desired, monkeypatch):
    """The paper's method, prior depths, and frames without the compiled pose (an install
    without a compiler, or a view it has no solution for): still tracked, the pose then by
    cv2.solvePnP."""
    import vision.pose

    for fs in tracked_frames(VisionPipeline(K, TARGET, desired, feature_method="paper")):
        ref = moment_features(fs.xy, fs.depths, area_ref=desired.area_ref, depth_ref=desired.depth_ref, method="paper")
        assert np.array_equal(fs.s, ref.s) and np.array_equal(fs.L, ref.L)
    for fs in tracked_frames(VisionPipeline(K, TARGET, desired, depth_mode="prior")):
        assert fs.depth_source == "prior" and np.all(fs.depths == desired.depth_ref)

    monkeypatch.setattr(vision.pose, "_compiled_ippe", None)
    for fs in tracked_frames(VisionPipeline(K, TARGET, desired)):
        assert fs.depth_source == "pnp"  # cv2.solvePnP's IPPE
        np.testing.assert_allclose(fs.depths, estimate_pose_depths(fs.xy), rtol=1e-10)


def estimate_pose_depths(xy):
    from vision.pose import estimate_pose

    return estimate_pose(xy, TARGET).depths_along_rays(xy)
