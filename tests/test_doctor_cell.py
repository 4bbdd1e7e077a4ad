"""``vservo doctor --cell`` against a running ``vservo hal`` (simulated UR5e, analytic camera) and
``vservo vision``, as separate processes on loopback: every check passes with the true mount and the
simulator's intrinsics; with a mount 20 deg and 2 cm wrong the predicted image motion fails, and a
missing intrinsics file fails; bad options exit 2 in one line."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hal.runtime.processes import Program, free_tcp_port

pytestmark = [pytest.mark.multiproc, pytest.mark.slow]


def cli(*argv, timeout=180):
    return subprocess.run([sys.executable, "-m", "hal.tools.cli", *argv], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    from vision.camera_files import default_intrinsics

    tmp = tmp_path_factory.mktemp("cell")
    assert cli("calibrate", "mount", "--robot-model", "ur5e", "-o", str(tmp / "mount.json")).returncode == 0
    assert cli("calibrate", "mount", "--robot-model", "ur5e", "--perturb", "0.02", "20", "-o", str(tmp / "wrong.json")).returncode == 0
    default_intrinsics("ur5e").save(tmp / "cam.json")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    hal = Program("hal", ["hal", "--camera", "analytic", "--robot-model", str(tmp / "mount.json"), "--listen", endpoint], tmp)
    vision = Program("vision", ["vision", "--intrinsics", str(tmp / "cam.json"), "--connect", endpoint], tmp)
    yield tmp, endpoint, (hal, vision)
    vision.stop()
    hal.stop()


def doctor(cell, *argv):
    tmp, endpoint, programs = cell
    r = cli("doctor", "--cell", "--connect", endpoint, "--json", *argv)
    assert r.returncode in (0, 1), r.stderr + "".join(p.log_tail() for p in programs)
    return r.returncode, {c["name"]: c for c in json.loads(r.stdout)["checks"]}


def test_a_calibrated_cell_passes_every_check(cell):
    tmp = cell[0]
    code, checks = doctor(cell, "--robot-model", str(tmp / "mount.json"), "--intrinsics", str(tmp / "cam.json"))
    assert code == 0, checks
    names = {"intrinsics", "camera mount", "hal", "hal limits", "target"}
    names |= {f"interaction, joint {j}" for j in range(6)} | {f"velocity limit and stop, joint {j}" for j in range(6)}
    assert set(checks) == names
    assert all(c["ok"] for c in checks.values())
    assert "4 dots identified" in checks["target"]["detail"]
    for j in range(6):
        error = float(checks[f"interaction, joint {j}"]["detail"].split("relative error ")[1].split()[0])
        assert error < 0.05, checks[f"interaction, joint {j}"]
        assert f"velocity limit on joint {j}" in checks[f"velocity limit and stop, joint {j}"]["detail"]
    log = (tmp / "hal.log").read_text()
    assert "command over the velocity limit" in log  # the HAL itself refused the probes


def test_a_wrong_mount_and_missing_intrinsics_fail(cell):
    tmp = cell[0]
    code, checks = doctor(cell, "--robot-model", str(tmp / "wrong.json"), "--joints", "0", "3")
    assert code == 1
    assert not checks["intrinsics"]["ok"] and "no --intrinsics" in checks["intrinsics"]["detail"]
    assert checks["camera mount"]["ok"] and checks["target"]["ok"]
    assert not checks["interaction, joint 0"]["ok"] and not checks["interaction, joint 3"]["ok"]
    assert checks["velocity limit and stop, joint 0"]["ok"]


def test_the_model_without_a_measured_mount_fails_the_mount_check(cell):
    tmp = cell[0]
    code, checks = doctor(cell, "--robot-model", "ur5e", "--intrinsics", str(tmp / "cam.json"), "--joints", "5")
    assert code == 1 and not checks["camera mount"]["ok"] and "not a camera mount file" in checks["camera mount"]["detail"]
    assert checks["interaction, joint 5"]["ok"]  # the model's own site is the simulator's: the motion still matches


@pytest.mark.parametrize("argv", [["--joints", "7"], ["--joint-step", "0.5"], ["--robot-model", "nosuchrobot"]])
def test_bad_options_one_line_exit_2(argv):
    r = cli("doctor", "--cell", "--connect", "tcp/127.0.0.1:9", *argv, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
