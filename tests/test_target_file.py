"""The target as data (vision/target.py format): its file, stored by ``vservo teach`` in the
desired features, read back by the pipeline (a goal taught with another target is refused)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from hal.tools.cli import main
from vision.camera import CameraIntrinsics
from vision.exceptions import VisionError
from vision.geometry import viewing_pose
from vision.desired import DesiredFeatures
from vision.pipeline import VisionPipeline
from vision.target import TargetModel

INTR = CameraIntrinsics.from_fovy(640, 480, 50.0)


def test_target_file_round_trip_and_refusals(tmp_path):
    t = TargetModel(0.3, 0.2, 0.015)
    t.save(tmp_path / "t.json")
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["format"] == "vservo-target/1" and data["dot_diameter_m"] == pytest.approx(0.03)
    assert TargetModel.load(tmp_path / "t.json") == t
    assert TargetModel.from_dict({"width": 0.3, "height": 0.2, "dot_radius": 0.015}) == t  # the older form
    bad = dict(data, dots_m=[[-0.15, -0.1], [0.15, -0.1], [0.15, 0.1], [-0.14, 0.1]])
    with pytest.raises(VisionError, match="corners of a rectangle"):
        TargetModel.from_dict(bad)
    with pytest.raises(VisionError, match="4 \\[x, y\\] pairs"):
        TargetModel.from_dict(dict(data, dots_m=[[0, 0]] * 3))
    with pytest.raises(VisionError, match="format"):
        TargetModel.from_dict(dict(data, format="other/2"))


def test_desired_features_keep_their_target_and_the_pipeline_uses_it(tmp_path):
    big = TargetModel(0.30, 0.20, 0.015)
    R, t = viewing_pose(0.6, tilt_deg=10.0)
    desired = DesiredFeatures.from_pose(R, t, INTR, big)
    desired.save(tmp_path / "d.json")
    back = DesiredFeatures.load(tmp_path / "d.json")
    assert back.target == big
    pipeline = VisionPipeline(INTR, desired=back)
    assert pipeline.target == big
    # the goal's view measured with its own target: zero error; with the default target the
    # depths (hence a_n and the interaction matrix) would be wrong, so it is refused
    fs = pipeline.process_pixels(back.uv, 0.0, labelled=True)
    assert fs.valid and np.max(np.abs(fs.error)) < 1e-9
    with pytest.raises(VisionError, match="another target"):
        VisionPipeline(INTR, TargetModel(), desired=back)


def test_teach_stores_the_target_file(tmp_path, capsys):
    TargetModel(0.24, 0.16, 0.01).save(tmp_path / "t.json")
    argv = ["teach", "--fovy", "50", "--pose", "0", "0", "0.5", "10", "0", "0", "--target", str(tmp_path / "t.json"), "-o", str(tmp_path / "d.json")]
    assert main(argv) == 0
    assert DesiredFeatures.load(tmp_path / "d.json").target == TargetModel(0.24, 0.16, 0.01)
    assert main([*argv, "--target-width", "0.3"]) == 2
    assert "not both" in capsys.readouterr().err


@pytest.mark.multiproc
def test_vision_refuses_a_real_camera_without_intrinsics(tmp_path):
    """Without --intrinsics vision uses the simulated camera's, for the simulator's images only."""
    from hal.runtime.processes import Program, free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    camera = Program("camera", ["camera", "vision/samples/goal.png", "--loop", "--rate", "5", "--listen", endpoint], tmp_path)
    try:
        r = subprocess.run([sys.executable, "-m", "hal.tools.cli", "vision", "--connect", endpoint], capture_output=True, text=True, timeout=30)
    finally:
        camera.stop()
    assert r.returncode == 2
    assert "come from a real camera" in r.stderr and "--intrinsics" in r.stderr and "Traceback" not in r.stderr
