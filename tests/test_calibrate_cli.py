"""``vservo calibrate``: intrinsics from a folder, the board and convert subcommands, every refusal
(one line, exit status 2, never a traceback), and the issue's targets measured in simulation
with rendered images and 2 grey levels of noise (marked ``sim`` and ``slow``)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from calibration_images import synthetic_views
from hal.robot import RobotModel
from hal.tools.cli import main
from vision.calibration import CalibrationBoard
from vision.camera_files import load_intrinsics

K = np.array([[600.0, 0.0, 322.0], [0.0, 603.0, 236.0], [0.0, 0.0, 1.0]])


def run_cli(capsys, *argv):
    """(exit status, stdout, stderr) of ``vservo *argv`` in this process."""
    try:
        status = main(list(argv))
    except SystemExit as exc:  # argparse
        status = exc.code
    out, err = capsys.readouterr()
    return status, out, err


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """12 synthetic views of the default board, and one image without it."""
    d = tmp_path_factory.mktemp("views")
    for i, (image, _pose) in enumerate(synthetic_views(CalibrationBoard(), 12, K, noise=1.0)):
        cv2.imwrite(str(d / f"view{i:02d}.png"), image)
    cv2.imwrite(str(d / "zz_blank.png"), np.full((480, 640), 100, np.uint8))
    return d


def test_intrinsics_from_a_folder_in_every_format(capsys, folder, tmp_path):
    status, out, err = run_cli(capsys, "calibrate", "intrinsics", "--images", str(folder), "-o", str(tmp_path / "cam.yaml"))
    assert status == 0, err
    assert "view00.png: " in out and "zz_blank.png: skipped (board not found" in out
    assert "all views" in out and "coverage" in out and "written" in out
    ros = load_intrinsics(tmp_path / "cam.yaml")
    assert abs(ros.fx / 600.0 - 1) < 0.01 and "camera_matrix" in (tmp_path / "cam.yaml").read_text()
    status, out, _ = run_cli(capsys, "calibrate", "convert", str(tmp_path / "cam.yaml"), str(tmp_path / "cam_cv.yml"), "--format", "opencv")
    assert status == 0 and "!!opencv-matrix" in (tmp_path / "cam_cv.yml").read_text()
    status, _, _ = run_cli(capsys, "calibrate", "convert", str(tmp_path / "cam_cv.yml"), str(tmp_path / "cam.json"))
    assert status == 0 and load_intrinsics(tmp_path / "cam.json") == ros
    status, out, _ = run_cli(capsys, "calibrate", "intrinsics", "--images", str(folder), "--json", "-o", str(tmp_path / "c.json"))
    report = json.loads(out)
    assert status == 0 and report["views"] == 12 and report["rms_px"] < 0.5 and set(report["std_px"]) == {"fx", "fy", "cx", "cy"}


def test_board_subcommand_prints_a_board_that_is_found(capsys, tmp_path):
    status, out, _ = run_cli(capsys, "calibrate", "board", "--charuco", "7x5", "--square", "0.03", "--marker", "0.022", "-o", str(tmp_path / "b.png"), "--dpi", "150")
    assert status == 0 and "print at 150 dpi" in out
    board = CalibrationBoard.load(tmp_path / "b.json")
    assert (board.squares_x, board.squares_y, board.square_length) == (7, 5, 0.03)
    image = cv2.imread(str(tmp_path / "b.png"), cv2.IMREAD_GRAYSCALE)
    assert board.detect(image).count == board.corner_count


def _refusal_cases(folder, tmp):
    (tmp / "empty").mkdir(exist_ok=True)
    (tmp / "sizes").mkdir(exist_ok=True)
    views = sorted(folder.glob("view*.png"))
    for p in views[:5]:
        (tmp / "sizes" / p.name).write_bytes(p.read_bytes())
    cv2.imwrite(str(tmp / "sizes" / "zz_small.png"), cv2.resize(cv2.imread(str(views[0])), (320, 240)))
    (tmp / "few").mkdir(exist_ok=True)
    for p in views[:3]:
        (tmp / "few" / p.name).write_bytes(p.read_bytes())
    (tmp / "noboard").mkdir(exist_ok=True)
    cv2.imwrite(str(tmp / "noboard" / "a.png"), np.full((480, 640), 100, np.uint8))
    (tmp / "board.json").write_text("{not json")
    (tmp / "fisheye.yaml").write_text("image_width: 640\nimage_height: 480\ncamera_matrix: {rows: 3, cols: 3, data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\ndistortion_model: equidistant\n")
    out = str(tmp / "out.json")
    intr = ["calibrate", "intrinsics"]
    he = ["calibrate", "hand-eye"]
    return [
        (intr + ["--images", str(tmp / "nowhere"), "-o", out], "no such file"),
        (intr + ["--images", str(tmp / "empty"), "-o", out], "no image files"),
        (intr + ["--images", str(tmp / "noboard"), "-o", out], "too few views: the board was found in 0 of 1"),
        (intr + ["--images", str(tmp / "few"), "-o", out], "too few views: the board was found in 3 of 3"),
        (intr + ["--images", str(tmp / "sizes"), "-o", out], "zz_small.png is 320x240, the first image was 640x480"),
        (intr + ["--images", str(folder)], "say where to write"),
        (intr + ["--images", str(folder), "-o", str(tmp / "cam.txt")], "cannot tell the intrinsics format"),
        (intr + ["--images", str(folder), "-o", out, "--board", str(tmp / "board.json")], "cannot read the board file"),
        (intr + ["--images", str(folder), "-o", out, "--marker", "0.05"], "marker length"),
        (intr + ["--images", str(folder), "-o", out, "--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
        (intr + ["--images", str(folder), "-o", out, "--charuco", "2x5"], "at least 3"),
        (intr + ["--images", str(folder), "-o", out, "--min-views", "2"], "must be >= 4"),
        (intr + ["--images", str(folder), "-o", out, "--max-rms", "0.01"], "above --max-rms"),
        (["calibrate", "convert", str(tmp / "fisheye.yaml"), out], "equidistant"),
        (["calibrate", "convert", str(tmp / "missing.yaml"), out], "no such file"),
        (he + ["--simulate", "--chessboard", "9x6"], "needs a ChArUco board"),
        (he + ["--live"], "give the camera's intrinsics"),
        (he + ["--simulate", "--manual"], "need --live"),
        (he + ["--live", "--intrinsics", out, "--perturb-mount", "0.02", "5"], "only with --simulate"),
        (he + ["--simulate", "--robot-model", "nosuchrobot"], "unknown robot model 'nosuchrobot'"),
        (he + ["--simulate", "--robot-model", str(tmp / "missing.urdf")], "no such file"),
        (he + ["--simulate", "--cell", "nosuchrobot"], "--cell"),
        (he + ["--simulate", "--stations", "2"], ">= 3 stations"),
        (he + ["--live", "--intrinsics", str(tmp / "missing.json")], "no such file"),
        (["calibrate"], "WHAT"),
    ]


def test_every_refusal_is_one_line_and_exit_status_2(capsys, folder, tmp_path):
    cases = _refusal_cases(folder, tmp_path)
    assert len(cases) >= 10
    for argv, words in cases:
        status, _out, err = run_cli(capsys, *argv)
        lines = [line for line in err.splitlines() if line.strip()]
        assert status == 2, (argv, err)
        assert len(lines) == 1 and "Traceback" not in err, (argv, err)
        assert words in lines[0], (argv, lines[0])


# ------------------------------------------------------------------ the targets, in simulation


def _rendering():
    from sim.gl import rendering_available

    ok, why = rendering_available()
    if not ok:
        pytest.skip(f"offscreen rendering unavailable: {why}")


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_intrinsics_target_in_simulation(capsys, seed):
    """20 rendered views, sigma = 2 grey levels: fx, fy within 0.5 %, cx, cy within 1 px."""
    _rendering()
    status, out, err = run_cli(capsys, "calibrate", "intrinsics", "--simulate", "--views", "20", "--noise", "2", "--seed", str(seed), "--json")
    assert status == 0, err
    r = json.loads(out)
    assert r["views"] == 20
    assert abs(r["fx_rel_error"]) < 0.005 and abs(r["fy_rel_error"]) < 0.005
    assert abs(r["cx_px_error"]) < 1.0 and abs(r["cy_px_error"]) < 1.0
    assert r["rms_px"] < 0.3


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("perturb", [None, ("0.02", "5")], ids=["model-mount", "perturbed-2cm-5deg"])
def test_hand_eye_target_in_simulation(capsys, tmp_path, perturb):
    """15 automatic stations, sigma = 2: within 1 mm and 0.1 deg of the simulator's mount; the
    written mount file is what --robot-model loads."""
    _rendering()
    argv = ["calibrate", "hand-eye", "--simulate", "--stations", "15", "--noise", "2", "--json", "-o", str(tmp_path / "mount.json")]
    if perturb:
        argv += ["--perturb-mount", *perturb]
    status, out, err = run_cli(capsys, *argv)
    assert status == 0, err
    r = json.loads(out)
    assert r["stations"] == 15
    assert r["translation_error_m"] < 1e-3 and r["rotation_error_rad"] < math.radians(0.1)
    if perturb:
        assert r["prior_translation_error_m"] == pytest.approx(0.02) and r["prior_rotation_error_rad"] == pytest.approx(math.radians(5))
    assert r["method"] in r["methods"] and len(r["methods"]) + len(r["failed"]) == 5
    measured = RobotModel.load(tmp_path / "mount.json")
    assert measured.mount.measured["method"] == r["method"]
    assert "station 14:" in err and "back to the start" in err
