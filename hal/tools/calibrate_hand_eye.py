"""``vservo calibrate hand-eye``: where the camera sits on the flange (eye-in-hand), written as a camera mount.

At each station it takes the flange pose (the joint state through the kinematic model,
:meth:`hal.robot.RobotModel.flange_pose`) and the board's pose in the camera (PnP with the
intrinsics, :func:`vision.calibration.board_pose`), then solves with ``cv2.calibrateHandEye`` by its
five methods and picks one by :data:`vision.hand_eye.SELECTION_RULE`.

Stations:

- automatic (default): from the current pose, where the camera sees the board, the arm visits
  ``--stations`` poses that turn the camera about the board's centre (tilts of 12 and 24 deg in
  every direction, rolls of +-20 deg: :func:`vision.hand_eye.orbit_stations`), each found by
  inverse kinematics on the model, kept only inside the joint ranges (minus a margin), within
  ``--max-joint-step`` of the start and with the board predicted in view; every move is a straight
  line in joint space at ``--joint-speed`` of v_max (:class:`hal.arm.moves.JointMove`), stopping on any
  fault, then the arm goes back to the start. ``--simulate``: the simulated arm in this process;
  ``--live``: through a running ``vservo hal`` (any backend) like any controller (its liveliness
  token, an arm request, commands at 100 Hz, the HAL's gate and watchdogs), the images from
  ``camera/image`` (``vservo camera``, or the simulated HAL's camera).
- by hand (``--live --manual``): the user moves the arm (pendant, free drive, another program);
  a station is taken when the arm has been at rest for ``--settle`` s with the board in view and
  the flange turned by at least 5 deg from every station taken.

``--simulate`` knows the truth: ``--perturb-mount M DEG`` first moves the simulated camera that far
from the model's mount (the model keeps its own: the calibration must find the simulator's), and
``--json`` prints the errors against it.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from hal.arm.moves import MoveAborted, MoveRefused, MoveSettings
from hal.runtime.cli_args import ProgramError, UsageError, finite_float, positive_float

log = logging.getLogger("vservo.calibrate")
DEFAULT_STATIONS = 15
#: the board must be predicted to show this fraction of its corners at a planned station
MIN_PREDICTED_CORNERS = 0.7
#: a station's board pose must reproject within this [px]
MAX_STATION_RMS_PX = 1.0
#: a new manual station must turn the flange by this much from every station taken [deg]
MANUAL_MIN_TURN_DEG = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--simulate", action="store_true", help="the simulated arm and camera in this process, a board on the target (needs offscreen GL)")
    src.add_argument("--live", action="store_true", help="a running `vservo hal` (joint state, commands) and camera images over Zenoh")
    parser.add_argument("--manual", action="store_true", help="--live: the stations are where the user moves the arm (nothing is commanded)")
    parser.add_argument("--intrinsics", type=Path, default=None, help="the camera's intrinsics (vservo JSON, ROS or OpenCV YAML); --simulate: default the simulator's")
    parser.add_argument("--stations", type=_stations, default=DEFAULT_STATIONS, help=f"stations to use (default {DEFAULT_STATIONS})")
    parser.add_argument("--joint-speed", type=_fraction, default=0.2, metavar="FRACTION", help="automatic stations: joint speed as a fraction of v_max (default 0.2)")
    parser.add_argument("--max-joint-step", type=positive_float, default=1.2, metavar="RAD", help="automatic stations: no joint further than this from the start [rad or m] (default 1.2)")
    parser.add_argument("--settle", type=positive_float, default=0.3, metavar="S", help="wait at rest this long before an image [s] (default 0.3)")
    parser.add_argument("--timeout", type=positive_float, default=120.0, metavar="S", help="--live: give up when the HAL, the camera or (--manual) a new station has not come for this long [s] (default 120)")
    parser.add_argument("--cell", default=None, metavar="MODEL", help="--simulate: the simulated cell, e.g. a camera mount file where the simulated camera really is (default: --robot-model)")
    parser.add_argument("--perturb-mount", type=finite_float, nargs=2, default=None, metavar=("M", "DEG"), help="--simulate: the simulated camera this far [m] and turned this much [deg] from the model's mount")
    parser.add_argument("--output", "-o", type=Path, default=None, help="camera mount file to write (JSON; load it with --robot-model FILE)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON on stdout (progress lines go to stderr)")


def _stations(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 3:
        raise argparse.ArgumentTypeError(f"{text!r}: hand-eye calibration needs >= 3 stations")
    return value


def _fraction(text: str) -> float:
    value = positive_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in (0, 1]")
    return value


def _say(args: argparse.Namespace, text: str) -> None:
    print(text, file=sys.stderr if args.json else sys.stdout, flush=True)


# ---------------------------------------------------------------------------------- drivers
class SimDriver:
    """The simulated arm (stepped clock, in this process) and its camera, for ``--simulate``."""

    def __init__(self, cell, settle: float) -> None:
        from sim.mujoco_arm import MujocoArm

        self.cell = cell
        self.arm = MujocoArm(world=cell.world, clock="stepped")
        self.arm.configure()
        self.arm.activate()
        self.settle = settle
        self.limits = self.arm.limits

    def joint_state(self):
        state = self.arm.read()
        return state.positions, state.velocities

    def move_to(self, q_goal, settings: MoveSettings):
        from hal.arm.moves import move_arm

        return move_arm(self.arm, q_goal, wait=self.arm.advance, clock=self.arm.now, settings=settings)

    def image(self):
        self.arm.advance(self.settle)
        return self.cell.image()

    def close(self) -> None:
        self.arm.stop()
        self.arm.shutdown()
        self.cell.close()


class HalClient:
    """A running ``vservo hal`` and camera over Zenoh, driven like any controller (see the module
    docstring). A thread sends the move's latest command every 10 ms, or zeros when the move has
    not refreshed it for :data:`COMMAND_FRESH_S` (the loop busy with an image): the HAL's gate
    stays armed and the arm never runs on without feedback."""

    COMMAND_FRESH_S = 0.05
    PERIOD_S = 0.01

    def __init__(self, node, keys, limits, settle: float, timeout: float, command: bool) -> None:
        import threading

        from hal.messages import HalStatus, ImageMsg, JointStateMsg

        self.node, self.keys, self.limits, self.settle, self.timeout = node, keys, limits, settle, timeout
        self.states = node.inbox(keys.joint_state, JointStateMsg, queue_len=1)
        self.status = node.inbox(keys.hal_status, HalStatus, queue_len=1)
        self.images = node.inbox(keys.image, ImageMsg, queue_len=1)
        self._seq = 0
        self._lock = threading.Lock()
        self._command = np.zeros(limits.n)
        self._command_at = -np.inf
        self._thread = None
        if command:
            self._thread = threading.Thread(target=self._send_loop, name="calibrate-commands", daemon=True)
            self._thread.start()

    def _send_loop(self) -> None:
        from hal.messages import JointVelocityCommand
        from hal.runtime.health import now_stamp

        while not self.node.stop.wait(self.PERIOD_S):
            with self._lock:
                fresh = time.monotonic() - self._command_at < self.COMMAND_FRESH_S
                velocities = self._command if fresh else np.zeros(self.limits.n)
                self._seq += 1
                seq = self._seq
            self.node.publish(self.keys.command, JointVelocityCommand(seq, now_stamp(), self.node.instance_id, velocities))

    def _set_command(self, velocities) -> None:
        with self._lock:
            self._command = np.asarray(velocities, dtype=float)
            self._command_at = time.monotonic()

    def _wait_for(self, box, what: str):
        deadline = time.monotonic() + self.timeout
        while True:
            msg, rx = box.latest()
            if msg is not None:
                return msg, rx
            if self.node.stop.is_set():
                raise MoveAborted("stop requested")
            if time.monotonic() > deadline:
                raise ProgramError(f"waiting for {what}: nothing for {self.timeout:g} s")
            self.node.stop.wait(0.02)

    def joint_state(self):
        msg, _rx = self._wait_for(self.states, f"the HAL: no joint state on {self.keys.joint_state}")
        if msg.positions.shape != (self.limits.n,):
            raise UsageError("--robot-model", f"the HAL's arm has {msg.positions.size} joints, the model {self.limits.n}")
        return np.asarray(msg.positions, dtype=float), np.asarray(msg.velocities, dtype=float)

    def _armed(self):
        """(armed for this program, the HAL's status or None); MoveAborted when the arm faulted
        or the HAL latched a stop (a fault is never driven through)."""
        status, _rx = self.status.latest()
        if status is None:
            return False, None
        if status.lifecycle == "faulted" or (status.latched and status.gate != "armed"):
            raise MoveAborted(f"the HAL stopped the arm: {status.stop_reason or status.last_stop or status.lifecycle}")
        return status.gate == "armed" and status.controller_id == self.node.instance_id, status

    def _arm(self) -> None:
        """Ask the HAL to follow this program's commands (again after a transient stop: its
        recovery rule); zeros are sent meanwhile."""
        from hal.messages import ArmRequest
        from hal.runtime.health import now_stamp

        deadline = time.monotonic() + self.timeout
        asked = -1.0
        while True:
            armed, status = self._armed()
            if armed:
                return
            now = time.monotonic()
            if now - asked > 0.5:
                with self._lock:
                    self._seq += 1
                    seq = self._seq
                self.node.publish(self.keys.arm_request, ArmRequest(seq, now_stamp(), self.node.instance_id))
                asked = now
            if now > deadline:
                raise ProgramError(f"the HAL did not arm for this program within {self.timeout:g} s ({'no status' if status is None else status.gate})")
            if self.node.stop.wait(0.02):
                raise MoveAborted("stop requested")

    def move_to(self, q_goal, settings: MoveSettings):
        from hal.arm.moves import JointMove

        move = JointMove(self.limits, q_goal, settings)
        start = time.monotonic()
        try:
            while True:
                self._arm()  # at once when armed; after a transient stop, the HAL's recovery rule
                q, qd = self.joint_state()
                if move.reached(q, qd):
                    return q
                if self.node.stop.is_set():
                    raise MoveAborted("stop requested", q)
                if time.monotonic() - start > settings.timeout:
                    raise MoveAborted(f"the goal was not reached within {settings.timeout:g} s", q)
                self._set_command(move.command(q))
                self.node.stop.wait(self.PERIOD_S)
        finally:
            self._set_command(np.zeros(self.limits.n))

    def image(self):
        """A camera image taken after ``settle`` s at rest."""
        self.node.stop.wait(self.settle)
        t_ask = time.monotonic()
        while True:
            msg, rx = self._wait_for(self.images, f"the camera: no image on {self.keys.image}")
            if rx >= t_ask:
                return msg.to_array()
            self.node.stop.wait(0.01)

    def close(self) -> None:
        if self._thread is not None:
            self.node.stop.set()
            self._thread.join(1.0)


# ---------------------------------------------------------------------------------- stations
def _board_station(board, intrinsics, image, say, label: str):
    """(detection, camera_from_board R, t, rms) of the board in ``image``, or None (said why)."""
    from vision.calibration import CalibrationError, board_pose

    detection = board.detect(image)
    if detection is None:
        say(f"{label}: the board is not in view, skipped")
        return None
    if (image.shape[1], image.shape[0]) != (intrinsics.width, intrinsics.height):
        raise UsageError("--intrinsics", f"the camera's images are {image.shape[1]}x{image.shape[0]}, the intrinsics {intrinsics.width}x{intrinsics.height}")
    try:
        R, t, rms = board_pose(detection, intrinsics)
    except CalibrationError as exc:
        say(f"{label}: {exc.reason}, skipped")
        return None
    if rms > MAX_STATION_RMS_PX:
        say(f"{label}: the board's pose reprojects at {rms:.2f} px (> {MAX_STATION_RMS_PX} px), skipped")
        return None
    return detection, R, t, rms


def plan_stations(model, intrinsics, board, q0, camera_from_board, count: int, max_step: float, margin: float):
    """Joint positions of up to ``count`` - 1 stations around ``q0`` (see the module docstring)."""
    from vision.hand_eye import orbit_stations

    R0, t0 = camera_from_board
    pivot = R0 @ board.centre + t0
    Rw0, pw0 = model.camera_pose(q0)
    corners = board.corner_points()
    planned = []
    for R_m, t_m in orbit_stations(pivot, count)[1:]:
        q = model.solve_camera_pose(Rw0 @ R_m, Rw0 @ t_m + pw0, q0)
        if q is None or np.any(q < model.q_min + margin) or np.any(q > model.q_max - margin) or np.max(np.abs(q - q0)) > max_step:
            continue
        # the board seen from the station: station_from_current . current_from_board
        P = (corners @ R0.T + t0 - t_m) @ R_m
        if np.any(P[:, 2] <= 0.05):
            continue
        inside = intrinsics.contains(intrinsics.project(P), margin=5.0)
        if inside.mean() >= MIN_PREDICTED_CORNERS:
            planned.append(q)
    return planned


def collect_automatic(driver, model, intrinsics, board, args, say):
    from vision.hand_eye import HandEyeStation

    settings = MoveSettings(speed_fraction=args.joint_speed)
    q0, _qd = driver.joint_state()
    first = _board_station(board, intrinsics, driver.image(), say, "start")
    if first is None:
        raise UsageError("", "the camera does not see the board at the start: move the arm so that it does, then run again")
    planned = plan_stations(model, intrinsics, board, q0, first[1:3], args.stations, args.max_joint_step, settings.margin)
    say(f"start: board at {np.linalg.norm(first[2]):.3f} m, {first[0].count} corners; {len(planned)} of {args.stations - 1} stations around it inside the joint ranges and the view")
    stations = [HandEyeStation(model.flange_pose(q0), (first[1], first[2]), first[3], tuple(q0))]
    try:
        for k, q_goal in enumerate(planned, start=1):
            q = driver.move_to(q_goal, settings)
            seen = _board_station(board, intrinsics, driver.image(), say, f"station {k}")
            if seen is None:
                continue
            stations.append(HandEyeStation(model.flange_pose(q), (seen[1], seen[2]), seen[3], tuple(q)))
            say(f"station {k}: {seen[0].count} corners, board at {np.linalg.norm(seen[2]):.3f} m, PnP {seen[3]:.3f} px")
        say("back to the start")
        driver.move_to(q0, settings)
    except MoveRefused as exc:
        raise UsageError("", f"a station cannot be reached: {exc.reason}") from None
    except MoveAborted as exc:
        raise ProgramError(f"the arm stopped: {exc.reason}; {len(stations)} station(s) taken, nothing written") from None
    return stations


def collect_manual(driver, model, intrinsics, board, args, say):
    from vision.geometry import rotation_angle
    from vision.hand_eye import HandEyeStation

    say(f"move the arm to a new pose with the board in view and hold it still; {args.stations} stations, Ctrl-C to stop early")
    stations: list = []
    still_since = None
    last_new = time.monotonic()
    while len(stations) < args.stations and not driver.node.stop.is_set():
        q, qd = driver.joint_state()
        now = time.monotonic()
        if np.max(np.abs(qd)) > 0.01:
            still_since = None
        elif still_since is None:
            still_since = now
        R_f = model.flange_pose(q)[0]
        new = all(rotation_angle(R_f, s.base_from_flange[0]) >= math.radians(MANUAL_MIN_TURN_DEG) for s in stations)
        if still_since is not None and now - still_since >= args.settle and new:
            seen = _board_station(board, intrinsics, driver.image(), say, f"station {len(stations) + 1}")
            still_since = None
            if seen is not None:
                stations.append(HandEyeStation(model.flange_pose(q), (seen[1], seen[2]), seen[3], tuple(q)))
                say(f"station {len(stations)}: {seen[0].count} corners, board at {np.linalg.norm(seen[2]):.3f} m")
                last_new = now
        if now - last_new > args.timeout:
            break
        driver.node.stop.wait(0.05)
    return stations


# ---------------------------------------------------------------------------------- the program
def run(args: argparse.Namespace) -> int:
    from hal.tools.calibrate_inputs import board_from_args, load_intrinsics_option, load_model

    if args.manual and not args.live:
        raise UsageError("--manual", "stations moved by hand need --live (the joint state of a running `vservo hal`)")
    for option, value in (("--perturb-mount", args.perturb_mount), ("--cell", args.cell)):
        if value is not None and not args.simulate:
            raise UsageError(option, "only with --simulate (a real camera's mount is what it is)")
    if not args.simulate and args.intrinsics is None:
        raise UsageError("--intrinsics", "give the camera's intrinsics (`vservo calibrate intrinsics` writes them)")
    board = board_from_args(args)
    if board.kind != "charuco":
        raise UsageError("--board", "hand-eye calibration needs a ChArUco board: a chessboard's corner order can flip between views")
    model = load_model(args.robot_model)
    intrinsics = None if args.intrinsics is None else load_intrinsics_option(args.intrinsics, "--intrinsics")
    say = lambda text: _say(args, text)  # noqa: E731
    say(f"board: {board.describe()}; model {model.name}, camera on {model.flange_frame}")
    if args.simulate:
        return _simulate(args, model, board, intrinsics, say)
    return _live(args, model, board, intrinsics, say)


def _simulate(args, model, board, intrinsics, say) -> int:
    from hal.tools.calibrate_inputs import sim_cell

    from hal.tools.calibrate_inputs import load_model

    cell_model = model if args.cell is None else load_model(args.cell, "--cell")
    if cell_model.name != model.name:
        raise UsageError("--cell", f"the cell's robot is {cell_model.name}, the model's {model.name}")
    truth_mount = cell_model.mount
    if args.perturb_mount is not None:
        truth_mount = truth_mount.perturbed(args.perturb_mount[0], args.perturb_mount[1], seed=args.seed)
    cell = sim_cell(args, board, true_mount=truth_mount)
    driver = SimDriver(cell, args.settle)
    try:
        if intrinsics is None:
            intrinsics = cell.truth
            say("intrinsics: the simulator's (give --intrinsics to use a calibrated file)")
        stations = collect_automatic(driver, model, intrinsics, board, args, say)
        truth = cell.true_mount
    finally:
        driver.close()
    t_err, r_err = truth.difference(model.mount)
    say(f"the model's mount is {t_err * 1000:.1f} mm and {math.degrees(r_err):.2f} deg from the simulator's")
    return _solve_and_write(args, model, board, stations, say, truth)


def _live(args, model, board, intrinsics, say) -> int:
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from hal.runtime.signing import signer_from_args

    setup_logging(args.verbose)
    keys = Keys(args.robot)
    if args.tls is not None and args.identity is None:
        args.identity = "controller"  # it commands the arm as a controller does (its certificate, access rules and signatures)
    conf = config_from_args(args, "calibrate")
    # as any controller: its own liveliness token alive/controller/<id>, which the HAL's gate asks for
    with NodeRuntime("controller", keys, conf, instance_token=True, signer=signer_from_args(args, "controller")) as node:
        node.stop.install()
        driver = HalClient(node, keys, model.limits, args.settle, args.timeout, command=not args.manual)
        try:
            if args.manual:
                stations = collect_manual(driver, model, intrinsics, board, args, say)
            else:
                stations = collect_automatic(driver, model, intrinsics, board, args, say)
        except MoveAborted as exc:
            raise ProgramError(f"stopped: {exc.reason}") from None
        finally:
            driver.close()
    return _solve_and_write(args, model, board, stations, say, None)


def _solve_and_write(args, model, board, stations, say, truth) -> int:
    from hal.mount import CameraMount
    from vision.calibration import CalibrationError
    from vision.geometry import rotation_angle
    from vision.hand_eye import SELECTION_RULE, solve_hand_eye

    try:
        result = solve_hand_eye(stations, board)
    except CalibrationError as exc:
        raise UsageError("", f"{exc.reason} ({len(stations)} station(s))") from None
    say(f"{result.stations} stations, the largest rotation between two {math.degrees(result.rotation_span_rad):.1f} deg")
    say(f"{'method':<11} {'translation [mm]':>28} {'board scatter [mm]':>19}")
    report = result.to_dict()
    for name, m in result.methods.items():
        mark = " <- chosen" if name == result.chosen else " (inconsistent: left out of the spread)" if name in result.inconsistent else ""
        line = f"{name:<11} {np.array2string(m.translation * 1000, precision=2, suppress_small=True):>28} {m.scatter_m * 1000:>19.3f}"
        if truth is not None:
            t_err = float(np.linalg.norm(m.translation - truth.translation))
            r_err = rotation_angle(m.rotation, truth.rotation)
            report["methods"][name].update(translation_error_m=t_err, rotation_error_rad=r_err)
            line += f"   vs truth {t_err * 1000:.3f} mm {math.degrees(r_err):.4f} deg"
        say(line + mark)
    for name, reason in result.failed.items():
        say(f"{name:<11} failed in OpenCV: {reason}")
    say(f"spread of the consistent methods about the chosen one: {result.spread_translation_m * 1000:.3f} mm, {math.degrees(result.spread_rotation_rad):.4f} deg")
    say(f"rule: {SELECTION_RULE}")
    from hal.tools.calibrate_inputs import mount_robot_name

    best = result.best
    robot = mount_robot_name(model)
    measured = {
        "method": result.chosen, "stations": result.stations, "scatter_m": best.scatter_m,
        "spread_translation_m": result.spread_translation_m, "spread_rotation_rad": result.spread_rotation_rad,
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }  # fmt: skip
    mount = CameraMount(model.flange_frame, best.rotation, best.translation, robot, measured)
    old_t, old_r = mount.difference(model.mount)
    say(f"measured mount: {np.round(mount.translation * 1000, 2).tolist()} mm on {mount.parent}; "
        f"{old_t * 1000:.1f} mm and {math.degrees(old_r):.2f} deg from the model's")  # fmt: skip
    if truth is not None:
        t_err, r_err = mount.difference(truth)
        report.update(translation_error_m=t_err, rotation_error_rad=r_err, prior_translation_error_m=truth.difference(model.mount)[0],
                      prior_rotation_error_rad=truth.difference(model.mount)[1])  # fmt: skip
        say(f"against the simulator's mount: {t_err * 1000:.3f} mm, {math.degrees(r_err):.4f} deg")
    if args.output is not None:
        try:
            mount.save(args.output)
        except OSError as exc:
            raise ProgramError(f"cannot write {args.output}: {exc.strerror or exc}") from None
        report["written"] = str(args.output)
        say(f"written {args.output}: use it as --robot-model {args.output}")
    if args.json:
        print(json.dumps(report, indent=2))
    return 0
