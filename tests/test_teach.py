"""``vservo teach`` end to end (image file or pose -> desired-features JSON)."""

import json

import cv2
import numpy as np

from hal.tools.cli import main
from vision.camera import CameraIntrinsics
from vision.features import feature_error
from vision.geometry import viewing_pose
from vision.desired import DesiredFeatures
from vision.synthetic import render_target
from vision.target import TargetModel

K = CameraIntrinsics.from_fovy(640, 480, 45.0)


def test_teach_from_image_and_from_pose_agree(tmp_path, capsys):
    K.save(tmp_path / "cam.json")
    pose = viewing_pose(0.6, (1, 0, 0), 20.0)
    cv2.imwrite(str(tmp_path / "goal.png"), render_target(K, TargetModel(), *pose, blur_sigma=0.7))
    rc = main(["teach", "--intrinsics", str(tmp_path / "cam.json"), "--image", str(tmp_path / "goal.png"),
               "-o", str(tmp_path / "from_image.json")])
    assert rc == 0 and "written" in capsys.readouterr().out
    rc = main(["teach", "--fovy", "45", "--size", "640x480", "--pose", "0", "0", "0.6", "20", "0", "0",
               "-o", str(tmp_path / "from_pose.json"), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["written"] and 10 < summary["condition_number"] < 30 and len(summary["singular_values"]) == 6
    from_image = DesiredFeatures.load(tmp_path / "from_image.json")
    from_pose = DesiredFeatures.load(tmp_path / "from_pose.json")
    assert from_pose.depth_mode == "pose" and from_image.depth_mode == "pnp"
    np.testing.assert_allclose(feature_error(from_image.s_star, from_pose.s_star), 0, atol=2e-3)


def test_teach_refuses_a_singular_goal_and_reports_errors(tmp_path, capsys):
    out = tmp_path / "d.json"
    # tilted 20.8 deg about the short-side axis: the stacked 6x6 is singular there (docs/method.md)
    assert main(["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "0", "20.8", "0", "-o", str(out)]) == 3
    assert not out.exists() and "singularity" in capsys.readouterr().err
    assert main(["teach", "--fovy", "45", "--pose", "0", "0", "0.6", "0", "20.8", "0", "-o", str(out), "--force"]) == 0
    assert out.exists()
    assert main(["teach", "--fovy", "45", "--image", str(tmp_path / "missing.png"), "-o", str(out)]) == 1
    assert main(["teach", "--pose", "0", "0", "0.6", "0", "0", "0", "-o", str(out)]) == 2  # no camera given: a usage error
    cv2.imwrite(str(tmp_path / "blank.png"), np.zeros((480, 640), np.uint8))
    assert main(["teach", "--fovy", "45", "--image", str(tmp_path / "blank.png"), "-o", str(out)]) == 1
    assert "found 0 dot(s)" in capsys.readouterr().err


def test_the_shipped_sample_goal_image_teaches_a_goal(tmp_path):
    """vision/samples/: an intrinsics file and a goal image to try `vservo teach` on (README)."""
    from pathlib import Path

    from hal.tools.cli import main
    from vision.desired import DesiredFeatures

    samples = Path(__file__).resolve().parents[1] / "vision" / "samples"
    out = tmp_path / "desired.json"
    code = main(["teach", "--image", str(samples / "goal.png"), "--intrinsics", str(samples / "intrinsics.json"), "-o", str(out)])
    assert code == 0
    desired = DesiredFeatures.load(out)
    assert abs(desired.depth_ref - 0.6) < 0.01  # the sample is the target at 0.6 m, tilted 20°


def test_vision_labels_an_acquired_target_by_the_simulated_cameras_projection():
    """VisionLogic asks its reference source (the simulated camera's projection of the dots)
    only when the pipeline acquires the target, and the labels follow it: a reference with
    the dots' names rolled by one gives labelled pixels rolled the same way; once the target
    is tracked, nobody is asked; a source that has no answer leaves the image's own rule."""
    from hal.messages import ImageMsg
    from vision.geometry import transform
    from vision.logic import VisionLogic
    from vision.pipeline import VisionPipeline

    target = TargetModel()
    R, t = viewing_pose(0.6, (1, 0, 0), 10.0)
    image = render_target(K, target, R, t, blur_sigma=0.7)
    projection = K.project(transform(R, t, target.points))  # dots 0..3 in physical order [px]
    rolled = np.roll(projection, 1, axis=0)
    asked: list[int] = []

    def source(seq: int):
        asked.append(seq)
        return rolled if seq < 10 else None

    logic = VisionLogic(VisionPipeline(K), reference_source=source)
    for seq in (1, 2, 3):
        msg = logic.step(ImageMsg.from_array(seq, float(seq), image))
        assert msg.valid, msg.lost_reason
        np.testing.assert_allclose(msg.uv, rolled, atol=0.3)
    assert asked == [1] and logic.reference_acquisitions == 1 and logic.pipeline.last_acquisition == "reference"

    logic.pipeline.reset()  # a loss: the next image acquires again, and this source has no answer
    msg = logic.step(ImageMsg.from_array(10, 10.0, image))
    assert asked == [1, 10] and logic.reference_acquisitions == 1 and logic.pipeline.last_acquisition != "reference"
    np.testing.assert_allclose(msg.uv, projection, atol=0.3)  # the image's rule: the physical order
