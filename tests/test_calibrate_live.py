"""``vservo calibrate`` live over Zenoh, as separate processes on loopback: the intrinsics from the
images of ``vservo camera``, and the hand-eye transform with automatic stations commanded through a
running ``vservo hal`` (simulated arm with a board on the target, rendered camera) like any controller."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import cv2
import numpy as np
import pytest

from calibration_images import synthetic_views
from hal.runtime.processes import Program, free_tcp_port
from vision.calibration import CalibrationBoard

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

K = np.array([[600.0, 0.0, 322.0], [0.0, 603.0, 236.0], [0.0, 0.0, 1.0]])


def calibrate(argv, timeout=120):
    return subprocess.run([sys.executable, "-m", "hal.tools.cli", "calibrate", *argv], capture_output=True, text=True, timeout=timeout)


def test_intrinsics_live_from_vservo_camera(tmp_path):
    """Each view held still for two frames (a camera at rest), a blank frame between views."""
    folder = tmp_path / "frames"
    folder.mkdir()
    blank = np.full((480, 640), 100, np.uint8)
    for i, (image, _pose) in enumerate(synthetic_views(CalibrationBoard(), 8, K, noise=1.0)):
        for j, frame in enumerate((image, image, blank)):
            cv2.imwrite(str(folder / f"f{i:02d}{j}.png"), frame)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    camera = Program("camera", ["camera", str(folder), "--rate", "8", "--loop", "--listen", endpoint], tmp_path)
    try:
        r = calibrate(["intrinsics", "--live", "--views", "8", "--min-views", "8", "--connect", endpoint, "-o", str(tmp_path / "cam.json"), "--json", "--timeout", "60"])
    finally:
        camera.stop()
    assert r.returncode == 0, r.stderr + camera.log_tail()
    report = json.loads(r.stdout)
    assert report["views"] == 8 and abs(report["intrinsics"]["fx"] / 600.0 - 1) < 0.01
    assert "live view 8" in r.stderr


def test_hand_eye_live_through_a_running_hal(tmp_path):
    from sim.gl import rendering_available
    from vision.camera_files import default_intrinsics

    ok, why = rendering_available()
    if not ok:
        pytest.skip(f"offscreen rendering unavailable: {why}")
    default_intrinsics("ur5e").save(tmp_path / "cam.json")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--calibration-board", "--camera", "rendered", "--camera-rate", "15", "--listen", endpoint], tmp_path)
    try:
        r = calibrate(["hand-eye", "--live", "--intrinsics", str(tmp_path / "cam.json"), "--stations", "5", "--joint-speed", "0.3",
                       "--connect", endpoint, "--json", "-o", str(tmp_path / "mount.json")], timeout=180)  # fmt: skip
    finally:
        code = hal.stop()
    assert r.returncode == 0, r.stderr + hal.log_tail()
    report = json.loads(r.stdout)
    assert report["stations"] == 5
    best = report["methods"][report["method"]]
    assert np.linalg.norm(np.array(best["translation_m"]) - [0.0, 0.0, 0.06]) < 2e-3
    assert np.linalg.norm(best["rotation_vector_rad"]) < math.radians(0.3)
    assert "back to the start" in r.stderr and code == 0
    assert "gate disarmed -> armed" in (tmp_path / "hal.log").read_text()  # the HAL's gate followed it, as any controller
