"""``vservo controller``: feature sets + joint state -> joint velocity commands.

The logic (:class:`ControllerLogic`, transport-free) wraps the stack controller
(:class:`controller.servo.ServoController`, Ruckig-smoothed output) with what a distributed
program needs:

- it drives the arm only while the HAL is **armed for this controller** (its
  ``controller_id``); otherwise it keeps the servo reset and sends zero commands (which a
  HAL refuses anyway), so a restarted controller never moves the arm before it re-arms;
- re-arming is explicit: ``--request-arm`` (as soon as joint state and a valid feature set
  have arrived) or SIGUSR1 at any time;
- feature sets older than ``feature_timeout`` (vision stopped or slow), or invalid (target
  lost), make the servo *hold*: its command ramps to zero through the jerk-limited smoother
  (mode ``stopping``) and resumes continuously when features come back;
- joint state older than ``state_timeout`` also holds (mode ``stopping``).

Cycles run at ``--rate`` on a fixed grid of ticks; a fresh valid feature set runs the next
tick's cycle at once (no sooner than 0.3 period after the previous cycle, see
:meth:`hal.runtime.node.NodeRuntime.spin`), so a command follows its image by the processing time
rather than up to a whole period, while the average rate stays exactly ``--rate`` (the
smoother steps one period per cycle, so its time keeps up with the real one; single
intervals vary between 0.3 and 1.7 periods). ``--no-feature-sync``: the ticks only.

Every cycle it publishes a :class:`controller.messages.JointVelocityCommand`, and at 10 Hz a
:class:`controller.messages.ControllerStatus` (stack, task errors, criteria, events).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from controller.inputs import ControlInputs
from controller.messages import ControllerStatus
from controller.servo import ControlOutput, ServoConfig, ServoController
from controller.smoothing import JointLimits
from hal.messages import ArmRequest, HalStatus, JointStateMsg, JointVelocityCommand
from hal.runtime.health import now_stamp
from vision.messages import FeatureSetMsg

log = logging.getLogger("vservo.controller")
PROGRAM = "controller"
#: number of latest events carried by each status message
STATUS_EVENTS = 32


@dataclass
class ControllerCycle:
    """What one :meth:`ControllerLogic.step` produced."""

    command: np.ndarray
    mode: str
    reason: str
    output: ControlOutput | None
    source_stamp: float
    new_events: list[dict] = field(default_factory=list)


def event_dict(index: int, event) -> dict:
    return {
        "index": index,
        "t": float(event.stamp),
        "kind": event.kind.value,
        "task": event.task,
        "reason": event.reason,
        "level": int(event.level),
        "cost": float(event.cost),
        "predicted_cost": float(event.predicted_cost),
        "criteria": {k: {kk: float(vv) for kk, vv in v.items()} for k, v in event.criteria.items()},
    }


class ControllerLogic:
    """Transport-free core of the controller program (see the module docstring).

    :param servo: the stack controller.
    :param camera_jacobian: ``q -> (6, n)`` camera Jacobian (``RobotModel.camera_jacobian``).
    :param controller_id: this controller's identity (its Zenoh session id).
    :param s_star: desired features (6,), for the reported feature error.
    :param feature_timeout: [s] features older than this are stale.
    :param state_timeout: [s] joint state older than this is stale.
    """

    def __init__(self, servo: ServoController, camera_jacobian, controller_id: str, s_star, *, feature_timeout: float = 0.25, state_timeout: float = 0.1) -> None:
        self.servo = servo
        self.camera_jacobian = camera_jacobian
        self.controller_id = controller_id
        self.s_star = np.asarray(s_star, dtype=float)
        self.feature_timeout = feature_timeout
        self.state_timeout = state_timeout
        self.n = servo.n
        self.armed = False
        self.mode = "waiting"
        self.reason = "waiting for joint state"
        self.last_output: ControlOutput | None = None
        self.events: list[dict] = []
        self.feature_error = float("nan")
        self._running = False
        self._t0: float | None = None

    def on_hal_status(self, status: HalStatus) -> None:
        armed = status.gate == "armed" and status.controller_id == self.controller_id
        if armed and not self.armed:
            self.servo.reset()
            self._running = True
        if not armed and self.armed:
            self._running = False
        self.armed = armed

    def step(self, now: float, state: JointStateMsg | None, state_rx: float, features: FeatureSetMsg | None, features_rx: float) -> ControllerCycle:
        """One control cycle at ``now`` [s, monotonic, same clock as the receive times]."""
        zero = np.zeros(self.n)
        if state is None or now - state_rx > self.state_timeout:
            self.mode, self.reason = ("waiting", "no joint state") if state is None else ("stopping", f"joint state is {now - state_rx:.3f} s old")
            if self.armed and state is not None and self.last_output is not None:
                # no fresh measurement: ramp down from the last command, without the law
                cmd = self._ramp_down()
                return ControllerCycle(cmd, self.mode, self.reason, None, 0.0)
            return ControllerCycle(zero, self.mode, self.reason, None, 0.0)
        if state.positions.shape != (self.n,):
            self.mode, self.reason = "waiting", f"joint state has {state.positions.size} joints, the controller {self.n}"
            return ControllerCycle(zero, self.mode, self.reason, None, 0.0)
        if not self.armed:
            self.mode, self.reason = "waiting", "HAL not armed for this controller (re-arm: --request-arm or SIGUSR1)"
            return ControllerCycle(zero, self.mode, self.reason, None, 0.0)
        if self._t0 is None:
            self._t0 = now
        fs, stale_reason = features, ""
        if features is None:
            stale_reason = "no feature set received"
        elif now - features_rx > self.feature_timeout:
            stale_reason = f"features are {now - features_rx:.3f} s old (timeout {self.feature_timeout} s)"
            fs = None
        q = state.positions
        inputs = ControlInputs(stamp=now - self._t0, q=q, qdot_measured=state.velocities, features=fs, camera_jacobian=self.camera_jacobian(q))
        out = self.servo.step(inputs)
        self.last_output = out
        new_events = []
        for event in out.events:
            d = event_dict(len(self.events), event)
            self.events.append(d)
            new_events.append(d)
        if fs is not None and fs.valid:
            self.feature_error = float(np.linalg.norm(_feature_error(fs.s, self.s_star)))
        if out.holding:
            self.mode = "stopping"
            self.reason = stale_reason or (fs.lost_reason if fs is not None and not fs.valid else (out.hold_reason or "holding"))
        elif out.converged:
            self.mode, self.reason = "converged", ""
        else:
            self.mode, self.reason = "running", ""
        source = fs.image_stamp if fs is not None else 0.0
        return ControllerCycle(np.asarray(out.qdot, dtype=float), self.mode, self.reason, out, source, new_events)

    def _ramp_down(self) -> np.ndarray:
        smoother = self.servo.smoother
        return np.asarray(smoother.step(np.zeros(self.n)), dtype=float)

    def status(self, seq: int, command: np.ndarray) -> ControllerStatus:
        out = self.last_output
        names: tuple[str, ...] = ()
        errs = c1 = c2 = np.zeros(0)
        if out is not None and self.armed:
            names = tuple(t.name for t in out.tasks)
            errs = np.array([float(np.linalg.norm(t.error)) for t in out.tasks])
            c1 = np.nan_to_num(np.array([t.c1 for t in out.tasks], dtype=float))
            c2 = np.nan_to_num(np.array([t.c2 for t in out.tasks], dtype=float))
        err = self.feature_error if np.isfinite(self.feature_error) else -1.0
        return ControllerStatus(
            seq, now_stamp(), self.controller_id, self.mode, self.reason, names, errs, c1, c2, err,
            float(np.linalg.norm(command)), len(self.events), json.dumps(self.events[-STATUS_EVENTS:]),
        )  # fmt: skip


def _feature_error(s: np.ndarray, s_star: np.ndarray) -> np.ndarray:
    try:
        from vision.features import feature_error

        return np.asarray(feature_error(s, s_star), dtype=float)
    except ImportError:  # pragma: no cover - vision is part of the package
        e = s - s_star
        e[2] = (e[2] + np.pi / 2) % np.pi - np.pi / 2
        return e


# ----------------------------------------------------------------------------------- program
def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--desired", required=True, help="desired features JSON (made by `vservo vision --teach`)")
    parser.add_argument("--model", dest="robot_model", default="ur5e", help="robot model (sim/models name; default ur5e)")
    parser.add_argument("--variant", default="full", help="classical, stack, stack+gradient or full (default full)")
    parser.add_argument("--rate", type=float, default=100.0, help="control rate [Hz] (default 100)")
    parser.add_argument("--gain", type=float, default=0.5, help="task gain lambda [1/s] (default 0.5)")
    parser.add_argument("--feature-timeout", type=float, default=0.25, help="features older than this are stale [s] (default 0.25)")
    parser.add_argument("--request-arm", "--rearm", dest="request_arm", action="store_true", help="ask the HAL to follow this controller as soon as joint state and valid features arrive (else: send SIGUSR1)")
    parser.add_argument("--no-feature-sync", action="store_true", help="cycle on the control clock's ticks only (default: a fresh feature set runs the next tick's cycle at once)")
    parser.add_argument("--verbose", "-v", action="store_true")
    add_zenoh_arguments(parser)


def build_servo(robot, variant: str, rate: float, gain: float, s_star) -> ServoController:
    config = ServoConfig(variant=variant, control_period=1.0 / rate, gain=gain)
    return ServoController.for_features(config, JointLimits.from_robot(robot), s_star)


def run(args: argparse.Namespace) -> int:
    from hal.errors import VservoError
    from hal.robot import RobotModel
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from vision.pipeline import DesiredFeatures

    setup_logging(args.verbose)
    keys = Keys(args.robot)
    desired = DesiredFeatures.load(args.desired)
    robot = RobotModel.load(args.robot_model)
    servo = build_servo(robot, args.variant, args.rate, args.gain, desired.s_star)
    with NodeRuntime(PROGRAM, keys, config_from_args(args, PROGRAM), target_rate_hz=args.rate, recoverable=(VservoError,)) as node:
        logic = ControllerLogic(servo, robot.camera_jacobian, node.session_id, desired.s_star, feature_timeout=args.feature_timeout)
        states = node.inbox(keys.joint_state, JointStateMsg, queue_len=4)
        features = node.inbox(keys.features, FeatureSetMsg, queue_len=4)
        hal_status = node.inbox(keys.hal_status, HalStatus, queue_len=16)
        arm_wanted = threading.Event()
        if args.request_arm:
            arm_wanted.set()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *_: arm_wanted.set())
        seq = 0
        arm_seq = 0
        last_status = -1.0
        last_arm_request = -1.0

        def step() -> None:
            nonlocal seq, arm_seq, last_status, last_arm_request
            now = time.monotonic()
            for _rx, st in hal_status.drain():
                logic.on_hal_status(st)
            state, state_rx = states.latest()
            fs, fs_rx = features.latest()
            if arm_wanted.is_set():
                if logic.armed:
                    arm_wanted.clear()
                elif state is not None and fs is not None and fs.valid and now - last_arm_request > 0.5:
                    arm_seq += 1
                    last_arm_request = now
                    node.publish(keys.arm_request, ArmRequest(arm_seq, now_stamp(), node.session_id))
                    log.info("asked the HAL to arm for controller %s", node.session_id)
            cycle = logic.step(now, state, state_rx, fs, fs_rx)
            for e in cycle.new_events:
                log.info("event %s %s: %s", e["kind"], e["task"], e["reason"])
            seq += 1
            node.publish(keys.command, JointVelocityCommand(seq, now_stamp(), node.session_id, cycle.command, cycle.source_stamp))
            node.state = cycle.mode
            if now - last_status >= 0.1 or cycle.new_events:
                last_status = now
                node.publish(keys.controller_status, logic.status(seq, cycle.command))

        wake = None
        if not args.no_feature_sync:
            wake = threading.Event()
            features.listeners.append(lambda msg, _rx: wake.set() if msg.valid else None)
        node.spin(step, args.rate, wake=wake)
    return 0
