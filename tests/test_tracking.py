"""Tracked-dot fast path (vision.tracking) and its use by the pipeline (fallback on loss)."""

import math

import numpy as np
import pytest

from vision.camera import CameraIntrinsics
from vision.detect import DotDetector
from vision.exceptions import VisionError
from vision.geometry import rotation_about, transform, viewing_pose
from vision.desired import DesiredFeatures
from vision.pipeline import VisionPipeline
from vision.synthetic import random_dot_sequence, render_discs, render_target
from vision.target import TargetModel
from vision.tracking import COMPILED, TRACK_LOSS_REASONS, DotTracker, TrackerConfig, TrackLost

K = CameraIntrinsics.from_fovy(640, 480, 50.0)
TARGET = TargetModel()
DESIRED_POSE = viewing_pose(0.6, (1, 0, 0), 20.0)


def tracked_errors(seed: int) -> np.ndarray:
    """Errors [px] of the tracker's centres on the frames after the first of a random sequence
    (started from the true centres of the first frame, as a detection would give them)."""
    images, centres, radii = random_dot_sequence(seed)
    tracker = DotTracker()
    tracker.start(images[0], centres[0], np.pi * radii**2)
    errors = [np.linalg.norm(tracker.track(img) - c, axis=1) for img, c in zip(images[1:], centres[1:])]
    return np.concatenate(errors)


def _reference_window(image, x0, y0, side, fraction):
    """The per-window numbers of the module docstring written out in numpy integers."""
    window = image[y0:y0 + side, x0:x0 + side].astype(np.int64)
    ring = np.ones((side, side), bool)
    ring[1:-1, 1:-1] = False
    peak = float(window.max())
    b = int(window[ring].sum()) / (8 * ((side - 1) // 2))
    t = math.floor(b + fraction * (peak - b) + 0.5)
    w = np.maximum(window - t, 0)
    rows, cols = np.mgrid[0:side, 0:side]
    return (peak, b, t, float(w.sum()), float((w * cols).sum()), float((w * rows).sum()), float(w[ring].sum()))


def test_centroid_error_under_five_hundredths_of_a_pixel():
    """Radius 6-15 px, random sub-pixel centres, noise sigma = 2 grey levels: worst case <= 0.05 px."""
    errors = np.concatenate([tracked_errors(seed) for seed in range(60)])
    assert errors.size == 60 * 3 * 4
    print(f"tracked centroid error: worst {errors.max():.4f} px, median {np.median(errors):.4f} px")
    assert errors.max() <= 0.05


def test_tracker_is_more_accurate_than_the_detector_on_the_same_frames():
    worst_track, worst_detect = 0.0, 0.0
    detector = DotDetector()
    for seed in range(10):
        images, centres, _ = random_dot_sequence(seed)
        worst_track = max(worst_track, tracked_errors(seed).max())
        for img, c in zip(images[1:], centres[1:]):
            uv = detector.detect(img).uv
            worst_detect = max(worst_detect, np.linalg.norm(uv[:, None] - c[None], axis=2).min(axis=0).max())
    assert worst_track < worst_detect


def test_each_loss_reason_is_raised_and_stops_the_track():
    c = np.array([[200.3, 150.6], [420.1, 160.2], [410.7, 330.4], [210.2, 320.9]])
    r = 9.0
    area = np.full(4, np.pi * r * r)
    base = render_discs(c, r, noise_sigma=2.0, rng=0)

    def lost_on(image, start_uv=c, config=None):
        tracker = DotTracker(config)
        tracker.start(base, start_uv, area, np.zeros_like(start_uv))  # known to be still
        with pytest.raises(TrackLost) as info:
            tracker.track(image)
        assert not tracker.active and tracker.lost_at is not None
        return info.value

    hidden = lost_on(render_discs(c[[0, 1, 3]], r, noise_sigma=2.0, rng=1))
    assert hidden.reason == "lost" and hidden.dot == 2
    jumped = c.copy()
    jumped[1] += (14.0, 0.0)
    assert lost_on(render_discs(jumped, r, noise_sigma=2.0, rng=2)).reason == "window_edge"
    # a second disc overlapping dot 3: one blob 1.55 times larger, inside a window made large enough
    # (with the default margin such a neighbour reaches the window's edge first)
    doubled = np.vstack([c, [c[3] + (0.0, 8.0)]])
    merged = lost_on(render_discs(doubled, r, noise_sigma=2.0, rng=3), config=TrackerConfig(margin_px=10.0))
    assert merged.reason == "merged" and merged.dot == 3
    shrunk = lost_on(render_discs(c, [r, r, r, 0.6 * r], noise_sigma=2.0, rng=4))
    assert shrunk.reason == "lost" and shrunk.dot == 3
    near_edge = c.copy()
    near_edge[0] = (12.0, 150.0)
    tracker = DotTracker()
    with pytest.raises(TrackLost) as info:
        tracker.start(render_discs(near_edge, r), near_edge, area)
    assert info.value.reason == "image_border" and info.value.dot == 0 and not tracker.active


def test_tracker_follows_a_smooth_motion_and_rejects_bad_use():
    tracker = DotTracker()
    with pytest.raises(VisionError):
        tracker.track(np.zeros((480, 640), np.uint8))
    with pytest.raises(VisionError):
        tracker.start(np.zeros((480, 640), np.uint8), np.zeros((4, 2)), np.ones(3))
    with pytest.raises(VisionError):
        TrackerConfig(threshold_fraction=0.7)
    with pytest.raises(ValueError):
        TrackLost("gone", 0, "not a reason")
    assert set(TRACK_LOSS_REASONS) == {"image_border", "lost", "window_edge", "merged"}
    c0 = np.array([[200.0, 150.0], [420.0, 160.0], [410.0, 330.0], [210.0, 320.0]])
    velocity = np.array([6.3, -4.1])  # [px/frame]: more than the fixed margin, kept by the prediction
    tracker.start(render_discs(c0, 8.0, noise_sigma=2.0, rng=0), c0, np.full(4, np.pi * 64))
    for k in range(1, 15):
        c = c0 + k * velocity
        uv = tracker.track(render_discs(c, 8.0, noise_sigma=2.0, rng=k))
        assert np.abs(uv - c).max() < 0.05
    with pytest.raises(VisionError):
        tracker.track(np.zeros((480, 640), np.float32))


# ---------------------------------------------------------------------------- pipeline
@pytest.fixture
def desired():
    return DesiredFeatures.from_pose(*DESIRED_POSE, K, TARGET)


def path_pose(s: float):
    R = rotation_about((0, 0, 1), 0.5 * s) @ rotation_about((1, 0.4, 0), 0.3 + 0.2 * s)
    return R, np.array([0.03 * np.sin(3 * s), 0.02 * s, 0.75 - 0.1 * s])


def test_pipeline_tracks_with_the_labels_and_features_of_detection(desired):
    tracking = VisionPipeline(K, TARGET, desired)
    detecting = VisionPipeline(K, TARGET, desired, tracking=False)
    for k in range(20):
        R, t = path_pose(k / 20)
        image = render_target(K, TARGET, R, t, blur_sigma=0.8, noise_sigma=2.0, rng=k)
        fs, ref = tracking.process_image(image, float(k)), detecting.process_image(image, float(k))
        assert fs.valid and ref.valid
        assert fs.tracked == (k > 0) and fs.track_lost is None and not ref.tracked
        assert set(fs.timings) == {"detect", "label", "pose", "features", "total"}
        truth = K.project(transform(R, t, TARGET.points))
        assert np.abs(fs.uv - truth).max() < 0.1  # same labels as the model's order
        np.testing.assert_allclose(fs.uv, ref.uv, atol=0.15)
        np.testing.assert_allclose(fs.s, ref.s, atol=2e-3)
    assert tracking.track_counts["tracked"] == 19 and tracking.track_counts["detected"] == 1
    assert detecting.track_counts["tracked"] == 0


def test_pipeline_falls_back_to_detection_and_reports_why(desired):
    pipe = VisionPipeline(K, TARGET, desired)
    c = desired.uv
    assert pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=0), 0.0).valid
    first = pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=1), 1.0)
    assert first.tracked
    # a jump the prediction cannot follow: detection takes over, the labels are kept
    jumped = pipe.process_image(render_discs(c + (10.0, -6.0), 8.0, noise_sigma=2.0, rng=2), 2.0)
    assert jumped.valid and not jumped.tracked and jumped.track_lost == "window_edge"
    np.testing.assert_allclose(jumped.uv, c + (10.0, -6.0), atol=0.1)
    assert pipe.process_image(render_discs(c + (10.0, -6.0), 8.0, noise_sigma=2.0, rng=3), 3.0).tracked
    # a dot hidden: the tracker loses it, detection finds three dots: the frame is lost
    hidden = pipe.process_image(render_discs((c + (10.0, -6.0))[:3], 8.0, noise_sigma=2.0, rng=4), 4.0)
    assert not hidden.valid and hidden.lost_reason == "too_few_dots" and hidden.track_lost == "lost"
    # after a lost frame: detection (and acquisition) again, then tracking
    again = pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=5), 5.0)
    assert again.valid and not again.tracked and again.track_lost is None
    assert pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=6), 6.0).tracked
    counts = pipe.track_counts
    assert counts["window_edge"] == 1 and counts["lost"] == 1 and counts["detected"] == 4 and counts["tracked"] == 3


def test_merging_dots_fall_back_and_end_ambiguous(desired):
    pipe = VisionPipeline(K, TARGET, desired)
    c = desired.uv.copy()
    assert pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=0), 0.0).valid
    reasons = []
    for k in range(1, 60):  # dot 3 walks onto dot 0
        c[3] += (c[0] - c[3]) / max(np.linalg.norm(c[0] - c[3]), 1e-9) * min(4.0, np.linalg.norm(c[0] - c[3]))
        fs = pipe.process_image(render_discs(c, 8.0, noise_sigma=2.0, rng=k), float(k))
        reasons.append((fs.tracked, fs.track_lost, fs.lost_reason))
        if not fs.valid:
            break
    assert not fs.valid and fs.lost_reason in ("ambiguous_dots", "too_few_dots")
    assert any(lost in ("window_edge", "merged") for _, lost, _ in reasons)
    assert sum(tracked for tracked, _, _ in reasons) > 10  # tracked while apart


def test_dots_too_close_to_track_are_counted_and_detected_each_frame(desired):
    pipe = VisionPipeline(K, TARGET, desired, tracker_config=TrackerConfig(margin_px=20.0))
    far = desired.uv.mean(axis=0) + 0.3 * (desired.uv - desired.uv.mean(axis=0))  # the target farther away
    for k in range(3):  # each dot's window holds part of a neighbour
        fs = pipe.process_image(render_discs(far, 6.0, noise_sigma=2.0, rng=k), float(k))
        assert fs.valid and not fs.tracked
    assert pipe.track_counts["not_trackable"] == 3 and pipe.last_track_loss is not None


def test_tracked_centre_is_the_documented_weighted_centroid():
    """The tracker's centre (OpenCV calls on the window) against the module docstring's formula
    written out in numpy: ring mean b, threshold t = round(b + f (max - b)), weights
    max(I - t, 0), centroid = origin + (m10, m01) / m00."""
    c = np.array([[200.3, 150.6], [420.1, 160.2], [410.7, 330.4], [210.2, 320.9]])
    radii = np.array([6.5, 9.0, 12.0, 15.0])
    area = np.pi * radii**2
    tracker = DotTracker()
    tracker.start(render_discs(c, radii, noise_sigma=2.0, rng=0), c, area, np.zeros_like(c))
    moved = c + (1.3, -0.8)
    image = render_discs(moved, radii, noise_sigma=2.0, rng=1)
    uv = tracker.track(image)
    fraction = tracker.config.threshold_fraction
    for k, (x0, y0, side) in enumerate(tracker.last_windows):
        _, _, _, m00, m10, m01, _ = _reference_window(image, x0, y0, side, fraction)
        expected = (x0 + m10 / m00, y0 + m01 / m00)
        np.testing.assert_allclose(uv[k], expected, atol=1e-9)
        assert np.abs(uv[k] - moved[k]).max() < 0.05


def test_window_moments_are_opencvs_moments_of_the_weights():
    """The tracker's (m00, m10, m01, ring weight) from one float32 product with the window's
    moment rows equal cv2.moments of the uint8 weights max(I - t, 0) and the numpy ring sum,
    exactly, while they stay under 2^24 (else the float64 product, used then, does), on noisy
    discs, small to the largest window, at thresholds from 0 to 254."""
    import cv2

    from vision.tracking import _FLOAT32_EXACT, _WEIGHT_TABLES, _Window

    rng = np.random.default_rng(3)
    over = 0
    for side in (13, 41, 57, 121):
        image = render_discs([[side / 2 + rng.uniform(-2, 2), side / 2 + rng.uniform(-2, 2)]], side / 5.0,
                             size=(side, side), noise_sigma=2.0, rng=side)
        window = _Window.of(side, np.full(121 * 121, np.nan, np.float32))  # memory larger than the window
        for t in (0, 7, 19, 40, 120, 254):
            cv2.LUT(image, _WEIGHT_TABLES[t], dst=window.weights)
            m00, m10, m01, ring_weight = window.moment_rows.dot(window.flat).tolist()
            weights = np.maximum(image.astype(int) - t, 0).astype(np.uint8)
            reference = cv2.moments(weights)
            inner = weights[1:-1, 1:-1].astype(float).sum()
            exact = [reference["m00"], reference["m10"], reference["m01"], reference["m00"] - inner]
            assert window.moments_float64(image, t) == exact
            if max(m00, m10, m01) < _FLOAT32_EXACT:
                assert [m00, m10, m01, ring_weight] == exact
            else:
                over += 1
    assert over > 0  # the largest windows at low thresholds pass 2^24


def test_window_peak_and_sums_are_the_exact_integers():
    """cv2.norm's NORM_INF and NORM_L1, the tracker's peak and sums, are the uint8 window's max
    and its exact integer sum, on image views (row stride of the image), up to the largest
    window of bright pixels."""
    import cv2

    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    image[100:221, 200:321] = 255
    for y0, x0, side in ((0, 0, 3), (37, 91, 41), (100, 200, 121), (300, 500, 57)):
        patch = image[y0:y0 + side, x0:x0 + side]
        assert cv2.norm(patch, cv2.NORM_INF) == int(patch.max())
        assert cv2.norm(patch, cv2.NORM_L1) == int(patch.sum(dtype=np.int64))
        assert cv2.norm(patch[1:-1, 1:-1], cv2.NORM_L1) == int(patch[1:-1, 1:-1].sum(dtype=np.int64))


def test_windows_of_any_size_share_the_weights_memory():
    """One tracker's windows, of several sizes, write their weights to the same memory: each
    dot's centre and area are those of a tracker measuring that dot alone."""
    c = np.array([[200.3, 150.6], [420.1, 160.2], [410.7, 330.4], [210.2, 320.9]])
    radii = np.array([6.5, 9.0, 12.0, 15.0])
    images = [render_discs(c + k * np.array([1.1, -0.7]), radii, noise_sigma=2.0, rng=k) for k in range(4)]
    together = DotTracker(compiled=False)
    together.start(images[0], c, np.pi * radii**2, np.zeros_like(c))
    alone = [DotTracker(compiled=False) for _ in c]
    for k, tracker in enumerate(alone):
        tracker.start(images[0], c[k:k + 1], np.pi * radii[k:k + 1] ** 2, np.zeros((1, 2)))
    for image in images[1:]:
        uv = together.track(image)
        assert len({side for _, _, side in together.last_windows}) == 4
        for k, tracker in enumerate(alone):
            assert np.array_equal(tracker.track(image), uv[k:k + 1])
            assert np.array_equal(tracker.areas, together.areas[k:k + 1])


def test_sums_float32_may_round_are_computed_in_float64(monkeypatch):
    """A window whose sums reach 2^24 (float32's exact integers) is measured again in float64:
    with that bound at 0 every window is, and the centres and areas stay the same bits."""
    import vision.tracking

    c = np.array([[200.3, 150.6], [420.1, 160.2], [410.7, 330.4], [210.2, 320.9]])
    radii = np.array([6.5, 9.0, 12.0, 15.0])
    images = [render_discs(c + k * np.array([1.1, -0.7]), radii, noise_sigma=2.0, rng=k) for k in range(4)]

    def tracked():
        tracker = DotTracker(compiled=False)  # the OpenCV path's float32 / float64 products
        tracker.start(images[0], c, np.pi * radii**2, np.zeros_like(c))
        return [(tracker.track(img), tracker.areas) for img in images[1:]]

    float32 = tracked()
    calls = []
    real = vision.tracking._Window.moments_float64
    monkeypatch.setattr(vision.tracking, "_FLOAT32_EXACT", 0.0)
    monkeypatch.setattr(vision.tracking._Window, "moments_float64",
                        lambda self, patch, t: calls.append(t) or real(self, patch, t))
    float64 = tracked()
    assert len(calls) == 4 * 4  # start and three frames, four dots each
    for (uv32, areas32), (uv64, areas64) in zip(float32, float64):
        assert np.array_equal(uv32, uv64) and np.array_equal(areas32, areas64)


def test_a_large_bright_dot_is_measured_in_float64(monkeypatch):
    """Radius 45 px: the weights' m10, m01 pass 2^24, so float64 measures it, to the same accuracy."""
    import vision.tracking

    calls = []
    real = vision.tracking._Window.moments_float64
    monkeypatch.setattr(vision.tracking._Window, "moments_float64",
                        lambda self, patch, t: calls.append(t) or real(self, patch, t))
    c = np.array([[160.4, 240.7]])
    tracker = DotTracker(compiled=False)  # the OpenCV path (the compiled one sums in integers)
    tracker.start(render_discs(c, 45.0, noise_sigma=2.0, rng=0), c, [np.pi * 45.0**2], np.zeros((1, 2)))
    moved = c + (1.3, -0.6)
    uv = tracker.track(render_discs(moved, 45.0, noise_sigma=2.0, rng=1))
    assert len(calls) == 2 and np.abs(uv - moved).max() < 0.05


# ---------------------------------------------------------------------------- compiled measurement
needs_compiled = pytest.mark.skipif(not COMPILED, reason="vision._window_moments was not built (no C compiler at install)")


@needs_compiled
def test_compiled_window_moments_are_the_exact_integers():
    """vision._window_moments on noisy discs, uniform noise and saturated windows, sides 3 to
    255, on views with the image's row stride: the same numbers (bits) as the integer formula."""
    from vision._window_moments import window_moments

    rng = np.random.default_rng(11)
    noise = rng.integers(0, 256, (480, 640), dtype=np.uint8)
    bright = np.full((300, 300), 255, np.uint8)
    discs = render_discs([[150.3, 140.8], [60.2, 250.6]], [40.0, 9.0], size=(320, 300), noise_sigma=2.0, rng=2)
    cases = [(noise, 0, 0, 3), (noise, 37, 91, 41), (noise, 500, 300, 121), (noise, 385, 225, 255),
             (bright, 0, 0, 255), (bright, 10, 20, 101), (discs, 105, 95, 91), (discs, 40, 230, 41)]
    for image, x0, y0, side in cases:
        for fraction in (0.05, 0.2, 0.49):
            assert window_moments(image, x0, y0, side, fraction) == _reference_window(image, x0, y0, side, fraction)
    view = noise[10:400, 7:600]  # rows of the parent's stride, not contiguous as a whole
    assert not view.flags.c_contiguous
    assert window_moments(view, 30, 40, 57, 0.05) == _reference_window(view, 30, 40, 57, 0.05)


@needs_compiled
def test_compiled_window_moments_reject_bad_input():
    from vision._window_moments import window_moments

    image = np.zeros((48, 64), np.uint8)
    for bad in ((image, -1, 0, 5), (image, 0, 0, 4), (image, 60, 0, 5), (image, 0, 44, 5), (image, 0, 0, 257),
                (image.astype(np.uint16), 0, 0, 5), (image[:, ::2], 0, 0, 5), (np.zeros(64, np.uint8), 0, 0, 5)):
        with pytest.raises(ValueError):
            window_moments(*bad, 0.05)
    with pytest.raises(TypeError):
        window_moments(image, 0, 0, 5)
    with pytest.raises(TypeError):
        window_moments(image, 0.5, 0, 5, 0.05)
    with pytest.raises(TypeError):
        window_moments("image", 0, 0, 5, 0.05)


def _track_outcomes(compiled: bool, images, uv, areas, velocity=None, config=None):
    """Per frame: (centres, areas) or the loss (reason, dot, detail) of a tracker started on images[0]."""
    tracker = DotTracker(config, compiled=compiled)
    try:
        outcomes = [("start", tracker.start(images[0], uv, areas, velocity).tolist())]
    except TrackLost as exc:
        return [(exc.reason, exc.dot, exc.detail)]
    for image in images[1:]:
        if not tracker.active:
            tracker.start(image, uv, areas, velocity)
        try:
            outcomes.append((tracker.track(image).tolist(), tracker.areas.tolist(), tracker.last_windows))
        except TrackLost as exc:
            outcomes.append((exc.reason, exc.dot, exc.detail))
    return outcomes


@needs_compiled
def test_compiled_tracker_gives_the_opencv_trackers_centres_areas_and_losses():
    """Both measurements, frame by frame: the same centres and areas (bits), windows and loss
    reasons (with their details) on the random sequences (radius 6-15 px) and on each loss case."""
    for seed in range(40):
        images, centres, radii = random_dot_sequence(seed)
        args = (images, centres[0], np.pi * radii**2)
        assert _track_outcomes(True, *args) == _track_outcomes(False, *args)
    c = np.array([[200.3, 150.6], [420.1, 160.2], [410.7, 330.4], [210.2, 320.9]])
    r, area, still = 9.0, np.full(4, np.pi * 81.0), np.zeros((4, 2))
    base = render_discs(c, r, noise_sigma=2.0, rng=0)
    jumped, doubled, near_edge = c.copy(), np.vstack([c, [c[3] + (0.0, 8.0)]]), c.copy()
    jumped[1] += (14.0, 0.0)
    near_edge[0] = (12.0, 150.0)
    cases = [([base, render_discs(c[[0, 1, 3]], r, noise_sigma=2.0, rng=1)], c, None),
             ([base, render_discs(jumped, r, noise_sigma=2.0, rng=2)], c, None),
             ([base, render_discs(doubled, r, noise_sigma=2.0, rng=3)], c, TrackerConfig(margin_px=10.0)),
             ([base, render_discs(c, [r, r, r, 0.6 * r], noise_sigma=2.0, rng=4)], c, None),
             ([render_discs(near_edge, r)], near_edge, None),
             ([base, np.zeros_like(base)], c, None)]
    reasons = set()
    for images, uv, config in cases:
        compiled, opencv = (_track_outcomes(flag, images, uv, area, still, config) for flag in (True, False))
        assert compiled == opencv
        reasons.add(compiled[-1][0])
    assert reasons == set(TRACK_LOSS_REASONS)


def test_the_tracker_measures_with_the_compiled_code_when_it_was_built():
    assert (DotTracker()._compiled is not None) == COMPILED
    assert DotTracker(compiled=False)._compiled is None
    assert DotTracker(TrackerConfig(max_half_px=200))._compiled is None  # windows over 255 px: OpenCV
    with pytest.raises(VisionError):
        DotTracker(TrackerConfig(max_half_px=200), compiled=True)
    if not COMPILED:
        with pytest.raises(VisionError):
            DotTracker(compiled=True)
