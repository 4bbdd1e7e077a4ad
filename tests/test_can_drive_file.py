"""The CiA 402 drive file (hal.can.drive_file): each joint's counts per rad, gear ratio, direction
and offset as data, read by `vservo hal --backend can --can-drives` and `vservo emulate-arm
--can-drives`.  The driver and the emulated drives share one file; a non-default scaling (gears,
reversed axes, offsets) still moves the emulated joints where the driver commands them, and what
the drives report in counts is the file's scaling of the joints' positions."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from hal.arm.interface import LifecycleState
from hal.can import cia402 as co
from hal.can.drive_file import DriveFileError, load_drive_file, save_drive_file, scalings_from_dict
from sim.can_emulator.setup import EmulatedCanSetup

RATE = 250.0
ENCODER = 2**20 / (2 * np.pi)
#: a cell unlike the default: geared joints, reversed ones, encoders referenced off zero
SCALINGS = tuple(
    co.AxisScaling(ENCODER / 4, gear, direction, offset)
    for gear, direction, offset in [(2.0, -1, 0.3), (100.0, 1, -1.2), (2.0, -1, 0.0), (50.0, -1, 0.7), (1.0, 1, -0.4), (3.5, -1, 2.0)]
)


def write_file(tmp_path, scalings=SCALINGS, name="drives.json"):
    path = tmp_path / name
    save_drive_file(path, scalings, note="test cell")
    return path


# ------------------------------------------------------------------ the file
def test_the_file_round_trips_and_defaults_the_optional_keys(tmp_path):
    path = write_file(tmp_path)
    assert load_drive_file(path, 6) == SCALINGS
    data = json.loads(path.read_text())
    assert data["format"] == "vservo-can-drives/1" and data["joints"][1]["gear_ratio"] == 100.0
    (only,) = scalings_from_dict({"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 1000}]})
    assert only == co.AxisScaling(1000.0, 1.0, 1, 0.0)


def test_the_scaling_maps_positions_with_the_offset_and_velocities_without():
    s = co.AxisScaling(1000.0, 2.0, -1, 0.5)
    assert s.position_to_counts(0.5) == 0
    assert s.position_to_counts(1.5) == -2000
    assert s.position_from_counts(-2000) == pytest.approx(1.5)
    assert s.to_counts(1.0) == -2000 and s.from_counts(-2000) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("content", "said"),
    [
        ("not json", "cannot read the drive file"),
        ('{"format": "vservo-camera-mount/1"}', "not a drive file"),
        ('{"format": "vservo-can-drives/1", "joints": []}', "non-empty list"),
        ('{"format": "vservo-can-drives/1", "joints": [{"gear_ratio": 2}]}', "lacks 'counts_per_rad'"),
        ('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": "many"}]}', "must be a number"),
        ('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 1000, "direction": 0}]}', "direction must be 1 or -1"),
        ('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 1000, "gear_ratio": -2}]}', "gear_ratio must be finite and > 0"),
        ('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 1000, "gear": 2}]}', "unknown key"),
        ('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 1000}]}', "1 joint(s) in the file, the arm has 6"),
    ],
)
def test_bad_files_are_refused_saying_what_is_wrong(tmp_path, content, said):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(DriveFileError) as err:
        load_drive_file(path, 6)
    assert said in str(err.value) and str(path) in str(err.value)


# ------------------------------------------------------------------ on the emulated bus
@pytest.mark.hil
def test_a_shared_non_default_scaling_moves_the_joints_where_commanded(tmp_path):
    """Driver and emulated drives on one file (stepped clock, virtual bus): the limits go out in
    the drives' counts, the drives report the file's scaling of the joints, and a commanded
    velocity profile brings the emulated joints to the integrated positions."""
    scalings = load_drive_file(write_file(tmp_path), 6)
    pair = EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE,
                            driver_options={"protocol_options": {"scaling": scalings}},
                            emulator_options={"scaling": scalings})
    try:
        arm, emu = pair.arm, pair.emulator
        arm.configure()
        lim = arm.limits
        for i, (drive, s) in enumerate(zip(emu.drives, scalings)):
            lo, hi = drive.get(co.OD_SOFTWARE_POSITION_LIMIT, 1), drive.get(co.OD_SOFTWARE_POSITION_LIMIT, 2)
            assert lo < hi
            assert sorted((s.position_from_counts(lo), s.position_from_counts(hi))) == pytest.approx([lim.q_min[i], lim.q_max[i]], abs=1e-4)
            assert drive.get(co.OD_MAX_MOTOR_SPEED) == round(lim.v_max[i] * s.gear_ratio * s.counts_per_unit)
            q = emu.positions()[i]
            assert drive.value_of(0x6064, 0) == s.position_to_counts(q)
        np.testing.assert_allclose(arm.read().positions, emu.positions(), atol=1e-4)
        arm.activate()
        q0 = emu.positions()
        cmd = np.array([0.2, -0.15, 0.1, -0.2, 0.25, -0.1])  # [rad/s], each joint its own sign
        steps = 100  # 1 s, a command every 10 ms
        for _ in range(steps):
            arm.write(cmd)
            pair.advance(0.01)
        arm.write(np.zeros(6))
        pair.advance(0.5)
        assert arm.state is LifecycleState.ACTIVE, arm.fault
        # the ramps up and down (a_max) cost the same travel: q0 + v t within a few mrad
        np.testing.assert_allclose(emu.positions() - q0, cmd * steps * 0.01, atol=5e-3)
        np.testing.assert_allclose(arm.read().positions, emu.positions(), atol=1e-4)
    finally:
        pair.close()


@pytest.mark.hil
def test_without_the_file_on_the_driver_side_the_positions_are_wrong(tmp_path):
    """The negative: drives with the file, a driver without it, read other positions than the joints'."""
    scalings = load_drive_file(write_file(tmp_path), 6)
    with EmulatedCanSetup("cia402", "ur5e", clock="stepped", rate=RATE, emulator_options={"scaling": scalings}) as pair:
        pair.arm.configure()
        assert np.max(np.abs(pair.arm.read().positions - pair.emulator.positions())) > 0.1


def hal_args(*extra: str):
    import argparse

    from hal import node

    parser = argparse.ArgumentParser()
    node.add_arguments(parser)
    return parser.parse_args(["--backend", "can", "--camera", "none", *extra])


@pytest.mark.hil
def test_vservo_hal_can_emulate_reads_the_file_for_both_ends(tmp_path):
    """`vservo hal --backend can --can-emulate --can-drives FILE`: the HAL's backend and its
    in-process drives use the file (the driver's reading of the joints is right, and so are
    the drives' counts)."""
    from hal import node

    args = hal_args("--can-emulate", "--can-interface", "virtual", "--can-drives", str(write_file(tmp_path)))
    node._check_model(args)
    arm, cleanup = node.make_backend(args, "none")
    pair = cleanup.__self__  # the EmulatedCanSetup whose close() is the cleanup
    try:
        arm.configure()
        assert arm.protocol.scaling == SCALINGS
        assert tuple(d.scaling for d in pair.emulator.drives) == SCALINGS
        np.testing.assert_allclose(arm.read().positions, pair.emulator.positions(), atol=2e-3)
    finally:
        cleanup()


@pytest.mark.parametrize(
    "argv",
    [
        ["hal", "--backend", "can", "--can-emulate", "--can-interface", "virtual", "--can-drives", "{bad}"],
        ["hal", "--backend", "can", "--can-emulate", "--can-interface", "virtual", "--can-drives", "{missing}"],
        ["hal", "--backend", "can", "--can-emulate", "--can-interface", "virtual", "--can-drives", "{short}"],
        ["hal", "--backend", "sim", "--can-drives", "{good}"],
        ["hal", "--backend", "can", "--can-protocol", "piper", "--can-drives", "{good}"],
        ["emulate-arm", "--can-interface", "virtual", "--can-channel", "x", "--kinematic", "--can-drives", "{bad}"],
        ["emulate-arm", "--can-interface", "virtual", "--can-channel", "x", "--kinematic", "--can-drives", "{short}"],
        ["emulate-arm", "--can-protocol", "piper", "--can-interface", "virtual", "--can-channel", "x", "--kinematic", "--can-drives", "{good}"],
    ],
)
def test_bad_drive_files_one_line_exit_2(tmp_path, argv):
    (tmp_path / "bad.json").write_text('{"format": "vservo-can-drives/1", "joints": [{"counts_per_rad": 0}]}')
    write_file(tmp_path, SCALINGS[:3], "short.json")
    write_file(tmp_path, SCALINGS, "good.json")
    files = {k: str(tmp_path / f"{k}.json") for k in ("bad", "missing", "short", "good")}
    argv = [a.format(**files) for a in argv]
    # refused before any bus or Zenoh session opens
    proc = subprocess.run([sys.executable, "-m", "hal.tools.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--can-drives" in lines[0] and "Traceback" not in proc.stderr, proc.stderr


@pytest.mark.multiproc
@pytest.mark.hil
def test_emulate_arm_and_the_hal_backend_in_two_processes_share_the_file(tmp_path):
    """`vservo emulate-arm --can-drives F` in its own process, the HAL's CAN backend (built from
    `vservo hal --backend can --can-drives F`'s options) here, on the shared virtual bus: the
    driver reads the emulated joints' positions, and a commanded move lands where commanded."""
    from hal import node
    from hal.robot import RobotModel

    drives = str(write_file(tmp_path))
    server = subprocess.Popen([sys.executable, "-m", "hal.tools.cli", "can-bus", "--port", "0"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    emulator = None
    arm = cleanup = None
    try:
        first = server.stdout.readline()
        assert first.startswith("# vservo can-bus"), first
        channel = first.split()[3]
        emulator = subprocess.Popen(
            [sys.executable, "-m", "hal.tools.cli", "emulate-arm", "--can-interface", "remote", "--can-channel", channel,
             "--kinematic", "--q-start", *map(str, RobotModel.load("ur5e").q_home), "--rate", "100", "--control",
             "--can-drives", drives],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert emulator.stdout.readline().startswith("# emulated"), "emulator did not start"

        def emulated_q() -> np.ndarray:
            emulator.stdin.write("state\n")
            emulator.stdin.flush()
            return np.array(json.loads(emulator.stdout.readline())["q"])

        args = hal_args("--can-interface", "remote", "--can-channel", channel, "--can-rate", "100", "--can-drives", drives)
        node._check_model(args)
        arm, cleanup = node.make_backend(args, "none")
        arm.configure()
        arm.activate()
        np.testing.assert_allclose(arm.read().positions, emulated_q(), atol=2e-3)
        cmd = np.array([0.1, -0.1, 0.1, -0.1, 0.1, -0.1])
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.0:
            arm.write(cmd)
            time.sleep(0.01)
        elapsed = time.monotonic() - t0
        arm.write(np.zeros(6))
        time.sleep(0.4)
        assert arm.state is LifecycleState.ACTIVE, arm.fault
        q = emulated_q()
        np.testing.assert_allclose(q - RobotModel.load("ur5e").q_home, cmd * elapsed, rtol=0.3, atol=0.02)
        np.testing.assert_allclose(arm.read().positions, q, atol=5e-3)
    finally:
        if cleanup is not None:
            cleanup()
        for proc in (emulator, server):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=5)
