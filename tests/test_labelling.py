"""Consistent labels of the four dots (vision.labelling)."""

import numpy as np
import pytest

from vision.camera import CameraIntrinsics
from vision.detect import detect_dots
from vision.exceptions import InvalidPoints
from vision.geometry import rotation_about, transform, viewing_pose
from vision.labelling import (
    PointLabeller,
    initial_permutation,
    nearest_permutation,
    order_by_angle,
)
from vision.synthetic import render_target
from vision.target import TargetModel

K = CameraIntrinsics.from_fovy(640, 480, 50.0)
TARGET = TargetModel()


def projected(R, t):
    return K.project(transform(R, t, TARGET.points))


def label_shift(labelled, truth):
    """k such that labelled[i] is the true dot (i + k) mod 4; None if no cyclic shift matches."""
    for k in range(4):
        if np.allclose(labelled, np.roll(truth, -k, axis=0), atol=0.5):
            return k
    return None


def test_upright_view_gets_the_model_order_from_any_input_order():
    truth = projected(*viewing_pose(0.6, (1, 0, 0), 15.0))
    rng = np.random.default_rng(0)
    for _ in range(6):
        perm = rng.permutation(4)
        assert label_shift(truth[perm][initial_permutation(truth[perm])], truth) == 0


@pytest.mark.parametrize("roll_deg", [30.0, 80.0, 110.0, 175.0, -100.0])
def test_rotated_views_keep_the_same_diagonal(roll_deg):
    """Any rotation about the optical axis: labels start on a long edge, so the diagonal (0, 2)
    is the model's, possibly with ends swapped (a half turn: alpha differs by pi)."""
    R = rotation_about((0, 0, 1), np.radians(roll_deg)) @ rotation_about((1, 0, 0), np.radians(20))
    truth = projected(R, np.array([0.02, 0.0, 0.7]))
    shuffled = truth[[3, 1, 0, 2]]
    assert label_shift(shuffled[initial_permutation(shuffled)], truth) in (0, 2)


def test_order_by_angle_is_clockwise_in_the_image():
    truth = projected(*viewing_pose(0.6))
    assert list(order_by_angle(truth)) == [0, 1, 2, 3]


def test_tracking_follows_a_full_turn_about_the_optical_axis_from_images():
    """Labels stay on the same physical dots over a moving sequence rendered, detected, labelled
    frame by frame, through a turn of 360 deg, tilts and shifts (where the long-edge rule alone
    would flip the labels by a half turn several times)."""
    labeller = PointLabeller()
    shifts = []
    frames = 36
    for k in range(frames):
        s = k / (frames - 1)
        R = (rotation_about((0, 0, 1), 2 * np.pi * s)
             @ rotation_about((1, 0.3, 0), np.radians(25 * np.sin(3 * s))))
        t = np.array([0.06 * np.sin(2 * np.pi * s), 0.04 * np.cos(5 * s), 0.65 + 0.1 * s])
        image = render_target(K, TARGET, R, t, supersample=2, blur_sigma=0.7, noise_sigma=2.0, rng=k)
        uv = detect_dots(image)
        labelled, perm = labeller.label(uv)
        assert np.allclose(labelled, uv[perm])
        shifts.append(label_shift(labelled, projected(R, t)))
    assert shifts[0] in (0, 2) and all(sh == shifts[0] for sh in shifts)


def test_nearest_permutation_and_reset():
    truth = projected(*viewing_pose(0.6))
    moved = truth + [5.0, -3.0]
    assert list(nearest_permutation(moved[[2, 0, 3, 1]], truth)) == [1, 3, 0, 2]
    labeller = PointLabeller()
    for roll in range(0, 171, 10):  # a slow half turn, tracked
        rotated = projected(rotation_about((0, 0, 1), np.radians(roll)), np.array([0, 0, 0.6]))
        tracked, _ = labeller.label(rotated[[2, 0, 1, 3]])
    assert label_shift(tracked, rotated) == 0  # labels stayed on the physical dots
    labeller.reset()
    fresh, _ = labeller.label(rotated)
    assert label_shift(fresh, rotated) == 2  # afresh: the upright rule starts on the other long edge


def test_bad_input():
    with pytest.raises(InvalidPoints):
        initial_permutation(np.zeros((2, 2)))
    with pytest.raises(InvalidPoints):
        initial_permutation(np.full((4, 2), np.nan))
    with pytest.raises(InvalidPoints):
        nearest_permutation(np.zeros((4, 2)), np.zeros((3, 2)))
