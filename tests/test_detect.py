"""Dot detection (vision.detect) on synthetic images drawn with OpenCV (vision.synthetic)."""

import cv2
import numpy as np
import pytest

from vision.camera import CameraIntrinsics
from vision.detect import DetectorConfig, DotDetector, detect_dots, to_grey
from vision.exceptions import (
    AmbiguousDots,
    DetectionError,
    DotsOutOfImage,
    TooFewDots,
    TooManyDots,
)
from vision.geometry import transform, viewing_pose
from vision.synthetic import render_discs, render_target
from vision.target import TargetModel

CENTRES = np.array([[100.3, 120.7], [400.25, 130.1], [390.6, 350.9], [120.1, 340.45]])


def match_error(found, truth):
    """Largest distance [px] between each true centre and the nearest found one."""
    d = np.linalg.norm(np.asarray(found)[:, None, :] - np.asarray(truth)[None, :, :], axis=2)
    assert len(set(np.argmin(d, axis=0))) == len(truth), "two true dots matched the same detection"
    return float(d.min(axis=0).max())


def jittered_centres(seed):
    return CENTRES + np.random.default_rng(seed).uniform(-3, 3, CENTRES.shape)


@pytest.mark.parametrize("threshold", ["otsu", "adaptive"])
@pytest.mark.parametrize("look", [
    dict(), dict(blur_sigma=1.2), dict(lighting=(0.5, 1.0)), dict(lighting=(0.45, 1.0), blur_sigma=0.8),
], ids=["sharp", "blurred", "uneven_light", "uneven_blurred"])
def test_centroids_within_a_tenth_of_a_pixel_without_noise(threshold, look):
    config = DetectorConfig(threshold=threshold)
    for seed in range(3):
        truth = jittered_centres(seed)
        for radius in (5.0, 12.0):
            image = render_discs(truth, radius, **look)
            assert match_error(detect_dots(image, config=config), truth) < 0.1


def test_centroids_with_noise_and_small_dots():
    truth = jittered_centres(4)
    image = render_discs(truth, 8.0, blur_sigma=0.8, noise_sigma=6.0, rng=11)
    assert match_error(detect_dots(image), truth) < 0.3


def test_strong_lighting_gradient_needs_adaptive_threshold():
    """Background brighter on one side than the darkest dot on the other: a global threshold
    cannot separate them, the adaptive one does."""
    truth = jittered_centres(5)
    image = render_discs(truth, 10.0, background=20, foreground=150, lighting=(0.6, 1.0), rng=1)
    ramp = np.linspace(0, 110, image.shape[1])[None, :]
    image = np.clip(image + ramp, 0, 255).astype(np.uint8)
    assert match_error(detect_dots(image, config=DetectorConfig(threshold="adaptive")), truth) < 0.15


def test_colour_float_and_uint16_images():
    truth = jittered_centres(6)
    grey = render_discs(truth, 10.0, blur_sigma=0.7)
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    for image in (bgr, cv2.cvtColor(grey, cv2.COLOR_GRAY2BGRA), grey.astype(np.float32) / 255.0,
                  grey.astype(np.uint16) * 256, grey[:, :, None]):
        assert match_error(detect_dots(image), truth) < 0.1
    assert to_grey(bgr).dtype == np.uint8


def test_three_dots_is_a_clear_error():
    with pytest.raises(TooFewDots) as info:
        detect_dots(render_discs(CENTRES[:3], 10.0))
    assert info.value.found == 3 and info.value.expected == 4 and len(info.value.areas) == 3


def test_five_dots_is_a_clear_error():
    five = np.vstack([CENTRES, [[250.0, 240.0]]])
    with pytest.raises(TooManyDots) as info:
        detect_dots(render_discs(five, 10.0))
    assert info.value.found == 5 and info.value.reason == "too_many_dots"


def test_merged_dots_are_ambiguous():
    merged = CENTRES.copy()
    merged[1] = merged[0] + [17.0, 2.0]  # overlapping the first one
    with pytest.raises(AmbiguousDots) as info:
        detect_dots(render_discs(merged, 10.0))
    assert info.value.found < 4 and info.value.suspects


def test_dot_cut_by_the_border_is_out_of_image():
    cut = CENTRES.copy()
    cut[2] = [636.0, 300.0]
    with pytest.raises(DotsOutOfImage) as info:
        detect_dots(render_discs(cut, 10.0))
    assert info.value.on_border == 1 and info.value.found == 3


def test_blank_and_noise_only_images_find_nothing():
    with pytest.raises(TooFewDots) as info:
        detect_dots(np.full((480, 640), 30, np.uint8))
    assert info.value.found == 0
    noise = np.random.default_rng(2).normal(30, 4, (480, 640)).clip(0, 255).astype(np.uint8)
    with pytest.raises(DetectionError):
        detect_dots(noise)


def test_large_bright_region_rejected_and_dots_inside_dark_plate_found():
    """A bright surround (a wall) around a dark plate: the dots lie in a hole of the large
    bright region, and the region itself is rejected by size."""
    truth = jittered_centres(7)
    image = render_discs(truth, 10.0)
    image[:40, :] = 220
    image[:, :30] = 220
    assert match_error(detect_dots(image), truth) < 0.1


def test_perspective_dots_of_the_rendered_target():
    K = CameraIntrinsics.from_fovy(640, 480, 45.0)
    target = TargetModel()
    for axis, tilt in (((0, 1, 0), 0.0), ((1, 0, 0), 40.0), ((1, 1, 0), 30.0)):
        R, t = viewing_pose(0.6, axis, tilt, offset=(0.03, -0.02))
        image = render_target(K, target, R, t, blur_sigma=0.6)
        truth = K.project(transform(R, t, target.points))
        # the centroid of a perspective ellipse is not the image of the disc's centre: tiny bias
        assert match_error(detect_dots(image), truth) < 0.15


def test_search_window():
    truth = jittered_centres(8)
    image = render_discs(truth, 10.0)
    detector = DotDetector()
    full = detector.detect(image).uv
    window = detector.detect(image, roi=(60, 80, 450, 400)).uv
    assert match_error(window, truth) < 0.1 and match_error(full, truth) < 0.1
    with pytest.raises(DotsOutOfImage):  # the window's edge cuts a dot
        detector.detect(image, roi=(60, 80, 395, 400))
