"""The dots' physical identities at acquisition: from reference pixels (a model), or by the
pose-consistent assignment to the taught view; never the half-turned twin (seeded views)."""

from __future__ import annotations

import numpy as np
import pytest

from vision.exceptions import InvalidPoints
from vision.correspondence import NoConsistentLabelling, assign_to_reference, pose_consistent_permutation
from vision.geometry import rotation_about, transform
from vision.target import TargetModel

TARGET = TargetModel()


def view(angle_about_normal_deg: float, tilt_deg: float, rng: np.random.Generator):
    """Normalised points of the target in physical order, seen at 0.6 m, turned about its
    normal and tilted about a random in-plane axis."""
    axis = np.array([*rng.normal(size=2), 0.0])
    R = rotation_about(axis / np.linalg.norm(axis), np.radians(tilt_deg)) @ rotation_about((0, 0, 1), np.radians(angle_about_normal_deg))
    P = transform(R, np.array([*rng.uniform(-0.05, 0.05, 2), 0.6]), TARGET.points)
    return P[:, :2] / P[:, 2:3]


@pytest.mark.parametrize("seed", range(10))
def test_reference_assignment_recovers_any_shuffle(seed):
    rng = np.random.default_rng(seed)
    truth = rng.uniform(0, 640, size=(4, 2))
    shuffle = rng.permutation(4)
    detected = truth[shuffle] + rng.normal(scale=0.5, size=(4, 2))
    perm = assign_to_reference(detected, truth)
    np.testing.assert_array_equal(shuffle[perm], np.arange(4))


@pytest.mark.parametrize("seed", range(20))
def test_pose_consistent_labels_are_the_physical_ones_up_to_a_turn_below_90_deg(seed):
    rng = np.random.default_rng(seed)
    taught = view(0.0, 20.0, rng)
    turn = rng.uniform(-85.0, 85.0)
    current = view(turn, rng.uniform(0.0, 40.0), rng)
    shuffle = rng.permutation(4)
    perm = pose_consistent_permutation(current[shuffle], TARGET, taught)
    np.testing.assert_array_equal(shuffle[perm], np.arange(4), err_msg=f"turn {turn:.0f} deg")


def test_a_turn_beyond_90_deg_needs_a_model_the_image_alone_picks_the_twin():
    """The limit stated in the module doc, shown: at 134° (the paper's displacement) the image
    rule cannot tell the truth from its twin; the reference assignment can."""
    rng = np.random.default_rng(0)
    taught = view(0.0, 20.0, rng)
    current = view(134.0, 10.0, rng)
    perm = pose_consistent_permutation(current, TARGET, taught)
    assert not np.array_equal(perm, np.arange(4))  # the twin: labels shifted by two
    np.testing.assert_array_equal(np.roll(perm, 2), np.arange(4))
    np.testing.assert_array_equal(assign_to_reference(current, current + 0.01), np.arange(4))


def test_bad_points_are_refused_with_the_reason():
    taught = view(0, 20, np.random.default_rng(1))
    with pytest.raises(InvalidPoints, match="finite"):
        pose_consistent_permutation(np.array([[0.0, 0.0], [np.nan, 0.0], [0.1, 0.1], [0.0, 0.1]]), TARGET, taught)
    with pytest.raises(NoConsistentLabelling):  # four collinear dots: no pose fits
        pose_consistent_permutation(np.array([[0.0, 0.0], [0.1, 0.0], [0.2, 0.0], [0.3, 0.0]]), TARGET, taught)


def _pipeline_case(turn_deg: float):
    from vision.camera import CameraIntrinsics
    from vision.desired import DesiredFeatures
    from vision.pipeline import VisionPipeline

    K = CameraIntrinsics.from_fovy(640, 480, 60.0)
    R_goal = rotation_about((1, 0, 0), np.radians(20.0))
    desired = DesiredFeatures.from_pose(R_goal, np.array([0.0, 0.0, 0.6]), K, TARGET)
    R_now = R_goal @ rotation_about((0, 0, 1), np.radians(turn_deg))
    P = transform(R_now, np.array([0.02, -0.01, 0.7]), TARGET.points)
    truth = K.normalized_to_pixel(P[:, :2] / P[:, 2:3])
    return VisionPipeline(K, TARGET, desired), truth


def test_the_pipeline_reads_a_134_deg_turn_as_134_deg_not_as_its_twin():
    """The paper's displacement turns the image by ~134°: with the labels from the model the α
    error is the true turn (wrapped to (-π, π]), not -46° (which heads for the twin)."""
    pipe, truth = _pipeline_case(134.0)
    shuffled = truth[[2, 0, 3, 1]]
    fs = pipe.process_pixels(shuffled, 0.0, reference_uv=truth)
    assert fs.valid and pipe.last_acquisition == "reference"
    np.testing.assert_allclose(fs.uv, truth)
    assert abs(abs(np.degrees(fs.error[2])) - 134.0) < 3.0, np.degrees(fs.error[2])
    # then tracked: the next frames keep the identities without the reference
    fs2 = pipe.process_pixels(shuffled + 0.3, 0.01)
    np.testing.assert_allclose(fs2.uv, truth + 0.3)


@pytest.mark.parametrize("turn", [-80.0, -30.0, 0.0, 45.0, 85.0])
def test_the_pipeline_acquires_by_pose_consistency_on_a_real_camera(turn):
    pipe, truth = _pipeline_case(turn)
    fs = pipe.process_pixels(truth[[1, 2, 3, 0]], 0.0)
    assert fs.valid and pipe.last_acquisition == "pose"
    np.testing.assert_allclose(fs.uv, truth)
    assert abs(np.degrees(fs.error[2]) - turn) < 8.0  # the image angle, not the 3-D turn (tilt, perspective)
