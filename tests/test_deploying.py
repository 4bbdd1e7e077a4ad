"""docs/deploying.md "From a new cell to the first servo", tried in simulation: every step's command
in order (their --simulate variants where the step measures the cell), the files of one step read by
the next, as separate processes on loopback; ends with `vservo doctor --cell` passing and the first
servo at low gain converging."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hal.runtime.processes import Program, free_tcp_port

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]

Q_GOAL = [-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
Q_START = list(np.round(np.array(Q_GOAL) + [0.15, 0.08, -0.12, 0.1, -0.08, 0.3], 4))
TARGET = {"format": "vservo-target/1", "dots_m": [[-0.10, -0.07], [0.10, -0.07], [0.10, 0.07], [-0.10, 0.07]], "dot_diameter_m": 0.024}


def vservo(*argv, timeout=600):
    r = subprocess.run([sys.executable, "-m", "hal.tools.cli", *map(str, argv)], capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"vservo {' '.join(map(str, argv))}: {r.stdout[-2000:]}{r.stderr[-2000:]}"
    return r


def test_from_a_new_cell_to_the_first_servo(tmp_path):
    from sim.gl import rendering_available

    ok, why = rendering_available()
    if not ok:
        pytest.skip(f"offscreen rendering unavailable: {why}")
    d = tmp_path
    # 0. the drive file: the HAL's CAN backend and its emulated drives read it, the HAL comes up
    from hal.can.cia402 import AxisScaling
    from hal.can.drive_file import save_drive_file

    save_drive_file(d / "drives.json", [AxisScaling(2**20 / (2 * np.pi), 100.0, (-1) ** j, 0.1 * j) for j in range(6)])
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--backend", "can", "--can-emulate", "--can-interface", "virtual", "--can-drives", str(d / "drives.json"),
                          "--listen", endpoint], d)
    try:
        vservo("status", "--expect", "hal", "--robot", "arm", "--connect", endpoint, "--wait", "2", timeout=60)
    finally:
        assert hal.stop() == 0, hal.log_tail()
    # 1. the board to print
    vservo("calibrate", "board", "-o", d / "board.png")
    assert (d / "board.json").is_file()
    # 2. intrinsics (simulated views of the board, noise 2 grey levels)
    r = json.loads(vservo("calibrate", "intrinsics", "--simulate", "--board", d / "board.json", "--views", "12", "--noise", "2",
                          "--json", "-o", d / "camera.json").stdout)
    assert abs(r["fx_rel_error"]) < 0.01 and abs(r["cx_px_error"]) < 2
    # 3. hand-eye, the model's mount 2 cm and 5 deg off before the calibration
    r = json.loads(vservo("calibrate", "hand-eye", "--simulate", "--board", d / "board.json", "--intrinsics", d / "camera.json",
                          "--stations", "8", "--perturb-mount", "0.02", "5", "--json", "-o", d / "mount.json").stdout)
    assert r["translation_error_m"] < 3e-3 and r["rotation_error_rad"] < np.radians(0.5)
    # 4. the target file
    (d / "target.json").write_text(json.dumps(TARGET))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = ["--connect", endpoint]
    # 5. teach the goal: the arm at the goal, vision records the view with the target and the intrinsics
    hal = Program("hal", ["hal", "--robot-model", str(d / "mount.json"), "--camera", "analytic", "--q-start", *map(str, Q_GOAL), "--listen", endpoint], d)
    try:
        vservo("vision", "--teach", d / "desired.json", "--intrinsics", d / "camera.json", "--target", d / "target.json", *common, timeout=120)
    finally:
        assert hal.stop() == 0, hal.log_tail()
    assert json.loads((d / "desired.json").read_text())["target"]["dot_diameter_m"] == 0.024
    # 6. limits and bands: the model's (checked live by doctor's "hal limits")
    # 7. doctor --cell, then 8. the first servo at low gain, from another start
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = ["--connect", endpoint]
    hal = Program("hal", ["hal", "--robot-model", str(d / "mount.json"), "--camera", "analytic", "--q-start", *map(str, Q_START), "--listen", endpoint], d)
    vision = Program("vision", ["vision", "--desired", str(d / "desired.json"), "--intrinsics", str(d / "camera.json"), *common], d)
    controller = None
    try:
        r = vservo("doctor", "--cell", "--robot-model", d / "mount.json", "--intrinsics", d / "camera.json", *common, timeout=300)
        assert "the cell passed every check" in r.stdout, r.stdout
        controller = Program("controller", ["controller", "--desired", str(d / "desired.json"), "--robot-model", str(d / "mount.json"),
                                            "--gain", "0.2", "--request-arm", *common], d)
        error, t0 = None, time.monotonic()
        while time.monotonic() - t0 < 150:
            status = json.loads(vservo("status", "--json", "--robot", "arm", *common, "--wait", "1").stdout)
            error = status.get("controller", {}).get("feature_error")
            if error is not None and error < 2e-3:
                break
        assert error is not None and error < 2e-3, (error, controller.log_tail())
    finally:
        for program in (controller, vision, hal):
            if program is not None:
                program.stop()
