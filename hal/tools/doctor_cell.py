"""``vservo doctor --cell``: check a deployed cell live, against a running ``vservo hal`` and ``vservo vision``.

Over Zenoh (the programs' usual options: ``--robot``, ``--connect``; multicast scouting off), as
any controller does (its liveliness token, arm requests, commands through the HAL's gate):

1. **intrinsics**: ``--intrinsics`` names a file that loads (vservo JSON, ROS or OpenCV YAML);
2. **camera mount**: ``--robot-model`` is a camera mount file (``vservo calibrate hand-eye``) and
   the robot model loads with it;
3. **hal**: the HAL publishes a joint state of the model's size;
4. **hal limits**: the HAL's joint limits (its answer on ``hal/limits``) are the model's:
   q_min, q_max, v_max, a_max;
5. **target**: vision's latest feature sets are valid, with the 4 dots identified;
6. **interaction, joint j** (each of ``--joints``): the joint moves by ``--joint-step`` [rad] and
   back; the measured feature motion Δs is compared with the prediction L·J·Δq (vision's L, the
   model's camera Jacobian J, averaged over both ends, and the measured Δq, the paper's
   ṡ = L v, v = J q̇): pass when ``|Δs - L J Δq| / |L J Δq|`` < ``--motion-tolerance``;
7. **velocity limit and stop, joint j** (each of ``--joints``): the joint moves at 0.2 of its
   v_max (at most ``STOP_PROBE_SPEED``), then one command 2 % over the model's v_max goes out: the
   HAL must refuse it, stop naming that joint, and bring the arm to rest within
   ``v / decel + STOP_GRACE_S`` and ``v² / (2 decel) + v STOP_GRACE_S`` of travel; then the
   doctor re-arms (an explicit arm request) and moves the joint back.

Each check prints ``ok`` or ``FAIL`` with its numbers; exit 1 if any fails (2: bad options).
The arm moves by a few mrad and a few cm at most, at low speed; any HAL stop other than the
probe's aborts the moves.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict

import numpy as np

from hal.arm.moves import MoveAborted, MoveSettings
from hal.runtime.cli_args import ProgramError, UsageError

#: the stop probe's speed: 0.2 of v_max, at most this [rad/s]
STOP_PROBE_SPEED = 0.15
#: how long the probe runs at speed before the over-limit command [s]
STOP_PROBE_RUN_S = 0.3
#: margin on the stop's time and travel: latency of commands, status and joint state [s]
STOP_GRACE_S = 0.3
#: joint speed at rest [rad/s]
REST_SPEED = 5e-3
#: feature sets averaged at each end of an interaction move
FEATURE_SAMPLES = 5


def check(name: str, ok: bool, detail: str, fix: str = ""):
    from hal.tools.checks import CheckResult

    return CheckResult(name, bool(ok), detail, fix)


# ------------------------------------------------------------------ files
def check_intrinsics(path):
    from vision.camera_files import load_intrinsics
    from vision.exceptions import VisionError

    if path is None:
        return check("intrinsics", False, "no --intrinsics file given", "vservo calibrate intrinsics ... -o camera.json, then --intrinsics camera.json"), None
    try:
        k = load_intrinsics(path)
    except (VisionError, OSError, ValueError) as exc:
        return check("intrinsics", False, f"{path}: {exc}", "vservo calibrate intrinsics (docs/calibration.md)"), None
    return check("intrinsics", True, f"{path}: {k.width}x{k.height} px, fx {k.fx:.1f} fy {k.fy:.1f} cx {k.cx:.1f} cy {k.cy:.1f} px"), k


def check_mount(spec: str):
    from hal.mount import is_mount_file
    from hal.robot import RobotModel

    if not is_mount_file(spec):
        return check("camera mount", False, f"--robot-model {spec} is not a camera mount file: the model's own camera site, not a measured mount",
                     "vservo calibrate hand-eye ... -o mount.json, then --robot-model mount.json"), None
    from hal.mount import CameraMount
    from vision.geometry import rotation_angle

    try:
        mount = CameraMount.load(spec)
        model = RobotModel.load(spec)
    except Exception as exc:  # noqa: BLE001 - whatever the model files say, in one line
        return check("camera mount", False, f"{spec}: {type(exc).__name__}: {exc}"), None
    t = mount.translation * 1000
    return check("camera mount", True, f"{spec}: {model.name} ({model.n} joints), camera on {mount.parent} at "
                 f"[{t[0]:.1f}, {t[1]:.1f}, {t[2]:.1f}] mm, turned {math.degrees(rotation_angle(mount.rotation, np.eye(3))):.1f} deg"), model


# ------------------------------------------------------------------ live
class CellProbe:
    """The live checks, through :class:`hal.tools.calibrate_hand_eye.HalClient` (the HAL like any
    controller) and vision's feature sets."""

    def __init__(self, node, keys, model, timeout: float) -> None:
        from hal.tools.calibrate_hand_eye import HalClient
        from vision.messages import FeatureSetMsg

        self.node, self.keys, self.model, self.timeout = node, keys, model, timeout
        self.client = HalClient(node, keys, model.limits, settle=0.3, timeout=timeout, command=True)
        self.features = node.inbox(keys.features, FeatureSetMsg, queue_len=1)
        self.settings = MoveSettings(speed_fraction=0.05, tolerance=2e-4, margin=0.0, timeout=20.0)

    def close(self) -> None:
        self.client.close()

    def check_hal(self):
        q, _qd = self.client.joint_state()
        return check("hal", True, f"joint state of {q.size} joints: q = [{', '.join(f'{v:.3f}' for v in q)}] rad")

    def check_limits(self):
        replies = [r.ok for r in self.node.session.get(self.keys.hal_limits, timeout=self.timeout) if r.ok is not None]
        if not replies:
            return check("hal limits", False, f"no answer on {self.keys.hal_limits} within {self.timeout:g} s", "a vservo hal of this version")
        hal = {k: np.asarray(v, dtype=float) for k, v in json.loads(replies[0].payload.to_bytes()).items()}
        lim = self.model.limits
        worst = {name: float(np.max(np.abs(hal[name] - getattr(lim, name)))) if hal[name].shape == getattr(lim, name).shape else math.inf
                 for name in ("q_min", "q_max", "v_max", "a_max")}
        ok = all(v < 1e-6 for v in worst.values())
        text = ", ".join(f"{k} {v:.2g}" for k, v in worst.items())
        return check("hal limits", ok, f"largest difference HAL - model: {text}", "" if ok else "the HAL runs another --robot-model than this one")

    def _features(self, count: int):
        """``count`` fresh valid feature sets (after now), or the reason there are none."""
        t0 = time.monotonic()
        got, last = [], None
        while len(got) < count:
            msg, rx = self.features.latest()
            if msg is not None and rx > t0 and (not got or msg.seq != got[-1].seq):
                last = msg
                if not msg.valid:
                    return None, msg.lost_reason
                got.append(msg)
            if time.monotonic() - t0 > self.timeout:
                return None, (last.lost_reason if last is not None else f"no feature set on {self.keys.features} for {self.timeout:g} s")
            time.sleep(0.01)
        return got, ""

    def check_target(self):
        sets, why = self._features(FEATURE_SAMPLES)
        if sets is None:
            return check("target", False, f"not seen: {why}", "the camera must see the 4 dots: move the arm, check the light and the target file")
        dots = sets[-1].uv.shape[0]
        depths = sets[-1].depths
        return check("target", dots == 4, f"{dots} dots identified, depths {', '.join(f'{z:.3f}' for z in depths)} m, "
                     f"{FEATURE_SAMPLES} valid feature sets in a row")

    def _rest_features(self):
        q, _ = self.client.joint_state()
        self.node.stop.wait(0.3)
        sets, why = self._features(FEATURE_SAMPLES)
        if sets is None:
            raise ProgramError(f"the target was lost: {why}")
        q2, _ = self.client.joint_state()
        return 0.5 * (q + q2), np.mean([m.s for m in sets], axis=0), np.mean([m.L for m in sets], axis=0), np.mean([m.uv for m in sets], axis=0)

    def check_interaction(self, joint: int, step: float, tolerance: float):
        q0, s0, L0, uv0 = self._rest_features()
        goal = q0.copy()
        goal[joint] += step if q0[joint] + step <= self.model.q_max[joint] else -step
        self.client.move_to(goal, self.settings)
        q1, s1, L1, uv1 = self._rest_features()
        dq = q1 - q0
        predicted = 0.5 * (L0 @ self.model.camera_jacobian(q0) + L1 @ self.model.camera_jacobian(q1)) @ dq
        measured = s1 - s0
        error = float(np.linalg.norm(measured - predicted) / max(np.linalg.norm(predicted), 1e-12))
        self.client.move_to(q0, self.settings)
        return check(f"interaction, joint {joint}", error < tolerance,
                     f"dq {dq[joint] * 1e3:+.2f} mrad: dots moved {np.mean(np.linalg.norm(uv1 - uv0, axis=1)):.2f} px, "
                     f"|ds| {np.linalg.norm(measured):.3g}, |L J dq| {np.linalg.norm(predicted):.3g}, relative error {error:.3f} (< {tolerance:g})",
                     "" if error < tolerance else "recalibrate the mount (vservo calibrate hand-eye) and the intrinsics; check the target file")

    def _status(self):
        status, _ = self.client.status.latest()
        return status

    def _rearm(self) -> None:
        from hal.messages import ArmRequest
        from hal.runtime.health import now_stamp

        deadline = time.monotonic() + self.timeout
        while True:
            status = self._status()
            if status is not None and status.gate == "armed" and status.controller_id == self.node.instance_id:
                return
            if status is not None and status.gate != "stopping":
                self.node.publish(self.keys.arm_request, ArmRequest(int(time.monotonic() * 1e3), now_stamp(), self.node.instance_id))
            if time.monotonic() > deadline:
                raise ProgramError(f"the HAL did not re-arm within {self.timeout:g} s ({status.gate if status else 'no status'})")
            self.node.stop.wait(0.1)

    def check_limit_and_stop(self, joint: int, decel: float):
        client, n = self.client, self.model.n
        q0, _ = client.joint_state()
        client._arm()
        centre = 0.5 * (self.model.q_min[joint] + self.model.q_max[joint])
        v = min(0.2 * self.model.v_max[joint], STOP_PROBE_SPEED) * (1.0 if q0[joint] <= centre else -1.0)
        command = np.zeros(n)
        command[joint] = v
        t0 = time.monotonic()
        while time.monotonic() - t0 < STOP_PROBE_RUN_S:
            client._set_command(command)
            self.node.stop.wait(0.01)
        q_at, qd_at = client.joint_state()
        over = command.copy()
        over[joint] = math.copysign(1.02 * self.model.v_max[joint], v)
        t_stop = time.monotonic()
        client._set_command(over)
        stopped_by = ""
        while time.monotonic() - t_stop < 1.0:
            status = self._status()
            if status is not None and status.gate != "armed":
                stopped_by = status.stop_reason or status.last_stop
                break
            self.node.stop.wait(0.005)
        client._set_command(np.zeros(n))
        bound_t = abs(v) / decel + STOP_GRACE_S
        rest_t = math.inf
        while time.monotonic() - t_stop < bound_t + 1.0:
            q, qd = client.joint_state()
            if np.max(np.abs(qd)) < REST_SPEED:
                rest_t = time.monotonic() - t_stop
                break
            self.node.stop.wait(0.01)
        q_rest, _ = client.joint_state()
        travel = float(abs(q_rest[joint] - q_at[joint]))
        bound_travel = v * v / (2 * decel) + abs(v) * STOP_GRACE_S
        named = f"joint {joint}" in stopped_by and "velocity limit" in stopped_by
        ok = named and rest_t <= bound_t and travel <= bound_travel
        self._rearm()
        client.move_to(q0, self.settings)
        return check(f"velocity limit and stop, joint {joint}", ok,
                     f"at {qd_at[joint]:+.3f} rad/s, a command of {over[joint]:+.3f} (> v_max {self.model.v_max[joint]:.3f}): "
                     f"{'stopped: ' + stopped_by if stopped_by else 'NOT refused within 1 s'}; at rest after {rest_t:.2f} s (< {bound_t:.2f}), "
                     f"travel {travel * 1e3:.1f} mrad (< {bound_travel * 1e3:.1f})")

    def hal_decel(self) -> np.ndarray:
        for reply in self.node.session.get(self.keys.hal_limits, timeout=self.timeout):
            if reply.ok is not None:
                return np.asarray(json.loads(reply.ok.payload.to_bytes())["decel"], dtype=float)
        return self.model.a_max


# ------------------------------------------------------------------ program
def add_arguments(group) -> None:
    from hal.robot import available_robots
    from hal.runtime.cli_args import add_robot_model_argument, finite_float, positive_float

    add_robot_model_argument(group, available_robots, help="--cell: the robot model with its measured camera mount (a mount file)")
    group.add_argument("--intrinsics", default=None, metavar="FILE", help="--cell: the camera's intrinsics file (vservo JSON, ROS or OpenCV YAML)")
    group.add_argument("--joints", type=int, nargs="+", default=None, metavar="J", help="--cell: the joints to move (default all)")
    group.add_argument("--joint-step", type=finite_float, default=0.005, metavar="RAD", help="--cell: the interaction check's joint move [rad] (default 0.005)")
    group.add_argument("--motion-tolerance", type=positive_float, default=0.2, help="--cell: largest relative error of the predicted feature motion (default 0.2)")
    group.add_argument("--timeout", type=positive_float, default=10.0, metavar="S", help="--cell: wait this long for the HAL and vision [s] (default 10)")


def print_results(results, as_json: bool) -> int:
    failed = [r for r in results if not r.ok]
    if as_json:
        print(json.dumps({"ok": not failed, "checks": [asdict(r) for r in results]}, indent=2))
    else:
        width = max(len(r.name) for r in results)
        for r in results:
            print(f"{'ok  ' if r.ok else 'FAIL'}  {r.name:<{width}}  {r.detail}", flush=True)
            if not r.ok and r.fix:
                print(f"{'':6}{'':<{width}}  fix: {r.fix}")
        print("the cell passed every check" if not failed else f"{len(failed)} cell check(s) failed")
    return 0 if not failed else 1


def run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import guarded

    return guarded("doctor", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime
    from hal.runtime.signing import signer_from_args

    if abs(args.joint_step) > 0.05 or args.joint_step == 0:
        raise UsageError("--joint-step", f"{args.joint_step:g} rad: a few mrad, 0 < |step| <= 0.05")
    results = []
    intrinsics_check, _k = check_intrinsics(args.intrinsics)
    mount_check, model = check_mount(args.robot_model)
    results += [intrinsics_check, mount_check]
    if model is None:  # nothing to compare the live cell with
        from hal.robot import RobotModel

        try:
            model = RobotModel.load(args.robot_model)
        except Exception as exc:  # noqa: BLE001
            raise UsageError("--robot-model", f"cannot load {args.robot_model!r}: {exc}") from None
    joints = list(range(model.n)) if args.joints is None else args.joints
    bad = [j for j in joints if not 0 <= j < model.n]
    if bad:
        raise UsageError("--joints", f"joint {bad[0]}: the {model.name} has joints 0..{model.n - 1}")
    if args.tls is not None and args.identity is None:
        args.identity = "controller"  # it commands the arm as a controller does (its certificate and access rules)
    keys = Keys(args.robot)
    with NodeRuntime("controller", keys, config_from_args(args, "doctor"), instance_token=True, signer=signer_from_args(args, "controller")) as node:
        node.stop.install()
        probe = CellProbe(node, keys, model, args.timeout)
        try:
            results.append(probe.check_hal())
            results.append(probe.check_limits())
            results.append(probe.check_target())
            if results[-1].ok:
                for j in joints:
                    results.append(probe.check_interaction(j, args.joint_step, args.motion_tolerance))
            decel = probe.hal_decel()
            for j in joints:
                results.append(probe.check_limit_and_stop(j, float(decel[j])))
        except MoveAborted as exc:
            results.append(check("moves", False, f"the arm stopped: {exc.reason}"))
        finally:
            probe.close()
    return print_results(results, args.json)
