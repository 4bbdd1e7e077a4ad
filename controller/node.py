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
- joint state older than ``state_timeout`` also holds (mode ``stopping``);
- every input is checked before it can move anything (:func:`check_features`,
  :func:`check_joint_state`): a feature set marked valid but not finite, out of the image,
  with implausible depths or an interaction matrix inconsistent with its features, or a
  joint state outside the limits plus :data:`JOINT_MARGIN`, makes the servo hold with the
  reason in the status, never move;
- after the HAL re-arms it for this controller again (the recovery rule after a transient
  stop, or an explicit re-arm), the stack goes on where it was, the smoother restarting
  from the measured velocity; only the first arming starts the stack afresh.

The controller's liveliness token is its own, ``alive/controller/<id>`` (its Zenoh session
id): the HAL follows that token, not any controller's. ``--takeover`` sends the arm request
as a deliberate handover (``controller/takeover``): the only way to take an arm whose owner
is alive (refused under TLS unless the access rules allow it).

Cycles run at ``--rate`` on a fixed grid of ticks; a fresh valid feature set runs the next
tick's cycle at once, in the thread of its Zenoh callback (no thread to wake; no sooner than 0.1 period after the previous cycle, see
:meth:`hal.runtime.node.NodeRuntime.spin`), so a command follows its image by the processing time
rather than up to a whole period, while the average rate stays exactly ``--rate`` (the
smoother steps one period per cycle, so its time keeps up with the real one; single
intervals vary between 0.1 and 2 periods). ``--no-feature-sync``: the ticks only.

Every cycle it publishes a :class:`controller.messages.JointVelocityCommand`, and at 10 Hz a
:class:`controller.messages.ControllerStatus` (stack, task errors, criteria, events).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller.inputs import ControlInputs
from controller.messages import ControllerStatus
from controller.servo import ControlOutput, ServoConfig, ServoController, StackEvent, Variant
from hal.arm.limits import JointLimits
from hal.messages import ArmRequest, HalStatus, JointStateMsg, JointVelocityCommand
from hal.robot import available_robots
from hal.runtime.codec import all_finite
from hal.runtime.health import now_stamp
from vision.features import feature_error
from vision.messages import FeatureSetMsg

log = logging.getLogger("vservo.controller")
PROGRAM = "controller"
#: number of latest events carried by each status message
STATUS_EVENTS = 32
#: a joint state further than this outside the joint limits is refused [rad or m]
JOINT_MARGIN = 0.05
#: plausible depths of the target's dots [m]
DEPTH_RANGE = (0.02, 20.0)
#: largest |x_g|, |y_g| of a plausible image centroid (normalised coordinates: 1.5 is
#: 56° off the optical axis, outside the image of any ordinary lens)
MAX_IMAGE_COORDINATE = 1.5
#: largest |s_x|, |s_y| (third-order moment invariants) of a plausible feature set
MAX_MOMENT_FEATURE = 10.0
#: largest |L_ij| of a plausible interaction matrix
MAX_INTERACTION = 1e4
#: a waiting program says why after this long [s]
WAITING_NOTICE_S = 5.0


@dataclass(frozen=True)
class RejectedFeatures:
    """A feature set the controller refused (:func:`check_features`): handed to the servo
    as an invalid one, so that it holds and says why."""

    s: np.ndarray
    L: np.ndarray
    lost_reason: str
    image_stamp: float = 0.0
    valid: bool = False


def check_features(fs: FeatureSetMsg) -> str:
    """Why a feature set marked valid cannot be used ("" when it can).

    Checks: ``s`` (6,) and ``L`` (6, 6) finite; the centroid inside the image
    (|x_g|, |y_g| ≤ :data:`MAX_IMAGE_COORDINATE`), |α| ≤ π, a_n [m] and every depth [m]
    within :data:`DEPTH_RANGE`, |s_x|, |s_y| ≤ :data:`MAX_MOMENT_FEATURE`; every |L_ij| ≤
    :data:`MAX_INTERACTION`; and L consistent with s and the depths, by identities every
    moment interaction matrix satisfies: L[x_g, ω_z] = y_g, L[y_g, ω_z] = −x_g,
    L[α, ω_z] = −1, L[a_n, ω_z] = 0, L[x_g, v_x] = −mean(1/Z).
    """
    s, lmat, depths = np.asarray(fs.s, float), np.asarray(fs.L, float), np.asarray(fs.depths, float)
    if s.shape != (6,) or lmat.shape != (6, 6):
        return f"invalid_features: s {s.shape}, L {lmat.shape}; (6,) and (6, 6) expected"
    if not (all_finite(s) and all_finite(lmat) and all_finite(depths)):
        return "invalid_features: non-finite values"
    # plain floats from here: a few dozen numbers, cheaper than numpy's per-call overhead
    xg, yg, alpha, an, sx, sy = s.tolist()
    if max(abs(xg), abs(yg)) > MAX_IMAGE_COORDINATE:
        return f"invalid_features: centroid ({xg:.3g}, {yg:.3g}) outside the image (|x|, |y| <= {MAX_IMAGE_COORDINATE:g})"
    if abs(alpha) > math.pi + 1e-9:
        return f"invalid_features: alpha {alpha:.3g} rad outside [-pi, pi]"
    lo, hi = DEPTH_RANGE
    if not lo <= an <= hi:
        return f"invalid_features: a_n {an:.3g} m outside [{lo:g}, {hi:g}] m"
    if max(abs(sx), abs(sy)) > MAX_MOMENT_FEATURE:
        return f"invalid_features: s_x, s_y ({sx:.3g}, {sy:.3g}) beyond {MAX_MOMENT_FEATURE:g}"
    z = depths.tolist()
    if not z:
        return "invalid_features: a valid feature set without depths"
    if min(z) < lo or max(z) > hi:
        return f"invalid_features: depths {min(z):.3g}..{max(z):.3g} m outside [{lo:g}, {hi:g}] m"
    rows = lmat.tolist()
    big = max(abs(v) for row in rows for v in row)
    if big > MAX_INTERACTION:
        return f"invalid_features: |L| up to {big:.3g} (> {MAX_INTERACTION:g})"
    inverse_depth = sum(1.0 / d for d in z) / len(z)
    expected = ((0, 5, yg), (1, 5, -xg), (2, 5, -1.0), (3, 5, 0.0), (0, 0, -inverse_depth))
    for i, j, want in expected:
        got = rows[i][j]
        if abs(got - want) > 1e-6 * (1.0 + abs(want)):
            return f"invalid_features: L[{i},{j}] = {got:.6g} inconsistent with s and the depths (expected {want:.6g})"
    return ""


def check_joint_state(state: JointStateMsg, q_min, q_max, v_max, margin: float = JOINT_MARGIN) -> str:
    """Why a joint state cannot be used ("" when it can): not finite, a position further
    than ``margin`` [rad or m] outside [q_min, q_max], or a speed over twice v_max.

    On plain floats (six joints: cheaper than numpy's calls, above all with cold caches,
    which is how a cycle that follows a feature set finds them)."""
    q, v = np.asarray(state.positions, float).tolist(), np.asarray(state.velocities, float).tolist()
    if not all(map(math.isfinite, q)) or not all(map(math.isfinite, v)):
        return "invalid joint state: non-finite values"
    lows, highs, speeds = (np.asarray(limit, float).tolist() for limit in (q_min, q_max, v_max))
    for i, (x, lo, hi) in enumerate(zip(q, lows, highs)):
        if x < lo - margin or x > hi + margin:
            return f"invalid joint state: joint {i} at {x:.4g} outside its limits [{lo:.4g}, {hi:.4g}] + {margin:g}"
    for i, (w, w_max) in enumerate(zip(v, speeds)):
        if abs(w) > 2.0 * w_max:
            return f"invalid joint state: joint {i} at {w:.4g}/s, over twice its velocity limit {w_max:.4g}"
    return ""


@dataclass
class ControllerCycle:
    """What one :meth:`ControllerLogic.step` produced."""

    command: np.ndarray
    mode: str
    reason: str
    output: ControlOutput | None
    source_stamp: float
    new_events: list[dict] = field(default_factory=list)
    #: the command was already sent by the ``send`` callback of :meth:`ControllerLogic.step`
    sent: bool = False


def event_dict(index: int, event: StackEvent) -> dict:
    """The status record of the controller's ``index``-th event: ``index`` then
    :meth:`StackEvent.as_record`."""
    return {"index": index, **event.as_record()}


class ControllerLogic:
    """Transport-free core of the controller program (see the module docstring).

    :param servo: the stack controller.
    :param camera_jacobian: ``q -> (6, n)`` camera Jacobian (``RobotModel.camera_jacobian``).
    :param controller_id: this controller's identity (its Zenoh session id).
    :param s_star: desired features (6,), for the reported feature error.
    :param feature_timeout: [s] features older than this are stale.
    :param state_timeout: [s] joint state older than this is stale.
    :param limits: joint limits (``q_min``, ``q_max``, ``v_max``) for :func:`check_joint_state`
        (default the servo's).
    """

    def __init__(self, servo: ServoController, camera_jacobian, controller_id: str, s_star, *, feature_timeout: float = 0.25, state_timeout: float = 0.1, limits=None) -> None:
        if not (feature_timeout > 0 and state_timeout > 0):
            raise ValueError(f"timeouts must be > 0 s: feature_timeout {feature_timeout}, state_timeout {state_timeout}")
        lim = servo.limits if limits is None else limits
        self.q_min = np.asarray(lim.q_min, float)
        self.q_max = np.asarray(lim.q_max, float)
        self.v_max = np.asarray(lim.v_max, float)
        self.hal: HalStatus | None = None
        self.rejected_features = 0
        self.rejected_states = 0
        self._ever_armed = False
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

    def on_hal_status(self, status: HalStatus, measured_velocity: np.ndarray | None = None) -> None:
        """The HAL's latest status; ``measured_velocity`` (n,) [rad/s]: where the smoother
        restarts when the HAL re-arms for this controller."""
        self.hal = status
        armed = status.gate == "armed" and status.controller_id == self.controller_id
        if armed and not self.armed:
            if not self._ever_armed:
                self.servo.reset()  # the first arming: the stack starts afresh
            else:  # re-armed (recovery rule, explicit re-arm): the stack goes on, from the velocity measured
                v = None if measured_velocity is None or np.shape(measured_velocity) != (self.n,) else measured_velocity
                self.servo.smoother.reset(v)
            self._ever_armed = True
            self._running = True
        if not armed and self.armed:
            self._running = False
        self.armed = armed

    def hal_summary(self) -> str:
        """What the HAL says about the gate, for a controller that is not armed."""
        h = self.hal
        if h is None:
            return "no HAL status received"
        owner = "" if not h.controller_id else (" (this controller)" if h.controller_id == self.controller_id else f" (owner {h.controller_id})")
        text = f"HAL {h.gate}{owner}"
        if h.stop_reason:
            text += f": {h.stop_reason}"
        if h.recovery:
            text += f"; {h.recovery}"
        elif h.latched:
            text += "; latched (re-arm: SIGUSR1)"
        return text

    def step(self, now: float, state: JointStateMsg | None, state_rx: float, features: FeatureSetMsg | None, features_rx: float,
             send: Callable[[np.ndarray, float], None] | None = None) -> ControllerCycle:
        """One control cycle at ``now`` [s, monotonic, same clock as the receive times].

        ``send(command, source_stamp)``, optional: called with the command [rad/s] and the
        image stamp of the features it follows as soon as the law's command is known, before
        the cycle's bookkeeping (``ControllerCycle.sent`` then says so); cycles that do not
        run the law (waiting, ramping down) do not call it."""
        zero = np.zeros(self.n)
        if state is None or now - state_rx > self.state_timeout:
            self.mode, self.reason = ("waiting", "no joint state") if state is None else ("stopping", f"joint state is {now - state_rx:.3f} s old")
            if self.armed and state is not None and self.last_output is not None:
                # no fresh measurement: ramp down from the last command, without the law
                cmd = self._ramp_down()
                return ControllerCycle(cmd, self.mode, self.reason, None, 0.0)
            return ControllerCycle(zero, self.mode, self.reason, None, 0.0)
        if state.positions.shape != (self.n,) or state.velocities.shape != (self.n,):
            self.mode, self.reason = "waiting", f"joint state has {state.positions.size} joints, the controller {self.n}"
            self.rejected_states += 1
            return ControllerCycle(self._ramp_down() if self.armed and self.last_output is not None else zero, self.mode, self.reason, None, 0.0)
        bad_state = check_joint_state(state, self.q_min, self.q_max, self.v_max)
        if bad_state:
            self.rejected_states += 1
            self.mode, self.reason = "stopping", bad_state
            return ControllerCycle(self._ramp_down() if self.armed and self.last_output is not None else zero, self.mode, self.reason, None, 0.0)
        if not self.armed:
            self.mode, self.reason = "waiting", f"not armed for this controller: {self.hal_summary()}"
            return ControllerCycle(zero, self.mode, self.reason, None, 0.0)
        if self._t0 is None:
            self._t0 = now
        fs, stale_reason = features, ""
        if features is None:
            stale_reason = "no feature set received"
        elif now - features_rx > self.feature_timeout:
            stale_reason = f"features are {now - features_rx:.3f} s old (timeout {self.feature_timeout} s)"
            fs = None
        elif features.valid:
            bad = check_features(features)
            if bad:
                self.rejected_features += 1
                fs = RejectedFeatures(features.s, features.L, bad, features.image_stamp)
        q = state.positions
        inputs = ControlInputs(stamp=now - self._t0, q=q, qdot_measured=state.velocities, features=fs, camera_jacobian=self.camera_jacobian(q))
        source = fs.image_stamp if fs is not None else 0.0
        sent = [False]

        def on_velocity(qdot: np.ndarray) -> None:
            send(qdot, source)
            sent[0] = True

        out = self.servo.step(inputs, None if send is None else on_velocity)
        self.last_output = out
        new_events = []
        for event in out.events:
            d = event_dict(len(self.events), event)
            self.events.append(d)
            new_events.append(d)
        if fs is not None and fs.valid:
            self.feature_error = float(np.linalg.norm(feature_error(fs.s, self.s_star)))  # after the command was sent
        if out.holding:
            self.mode = "stopping"
            self.reason = stale_reason or (fs.lost_reason if fs is not None and not fs.valid else (out.hold_reason or "holding"))
        elif out.converged:
            self.mode, self.reason = "converged", ""
        else:
            self.mode, self.reason = "running", ""
        return ControllerCycle(np.asarray(out.qdot, dtype=float), self.mode, self.reason, out, source, new_events, sent[0])

    def _ramp_down(self) -> np.ndarray:
        """One jerk-limited step of the command towards zero, without the law."""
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


# ----------------------------------------------------------------------------------- program
VARIANTS = tuple(v.value for v in Variant)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.cli_args import add_robot_model_argument, positive_float, rate_hz
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--desired", required=True, help="desired features JSON (made by `vservo vision --teach`)")
    add_robot_model_argument(parser, available_robots)
    parser.add_argument("--variant", choices=VARIANTS, default="full", help="classical, stack, stack+gradient, full, hqp or hqp+stack (default full)")
    parser.add_argument("--rate", type=rate_hz, default=100.0, help="control rate [Hz] (default 100)")
    parser.add_argument("--gain", type=positive_float, default=0.5, help="task gain lambda [1/s] (default 0.5)")
    parser.add_argument("--feature-timeout", type=positive_float, default=0.25, help="features older than this are stale [s] (default 0.25)")
    parser.add_argument("--request-arm", "--rearm", dest="request_arm", action="store_true", help="ask the HAL to follow this controller as soon as joint state and valid features arrive (else: send SIGUSR1)")
    parser.add_argument("--takeover", action="store_true", help="ask as a deliberate handover: the only way to take an arm whose owner is alive (refused under TLS unless the HAL's access rules allow it)")
    parser.add_argument("--no-feature-sync", action="store_true", help="cycle on the control clock's ticks only (default: a fresh feature set runs the next tick's cycle at once)")
    parser.add_argument("--verbose", "-v", action="store_true")
    _add_priority(parser)
    add_zenoh_arguments(parser)


def build_servo(robot, variant: str, rate: float, gain: float, s_star) -> ServoController:
    config = ServoConfig(variant=variant, control_period=1.0 / rate, gain=gain)
    return ServoController.for_features(config, JointLimits.from_robot(robot), s_star)


class WaitingNotices:
    """Says once what a program has been waiting for, after :data:`WAITING_NOTICE_S`, and
    again when it comes ("waiting for the HAL: no joint state on <key> for 5 s")."""

    def __init__(self, t0: float, delay: float = WAITING_NOTICE_S) -> None:
        self.t0 = t0
        self.delay = delay
        self._said: set[str] = set()

    def check(self, now: float, name: str, missing: bool, text: str) -> None:
        if missing and name not in self._said and now - self.t0 >= self.delay:
            self._said.add(name)
            log.warning("%s", text)
        elif not missing and name in self._said:
            self._said.discard(name)
            log.info("%s: no longer waiting", name)


def run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import guarded

    return guarded(PROGRAM, lambda: _run(args), verbose=args.verbose, log=log)


def _run(args: argparse.Namespace) -> int:
    from hal.errors import VservoError
    from hal.robot import RobotModel
    from hal.runtime.cli_args import ProgramError, UsageError
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import NodeRuntime, setup_logging
    from vision.node import load_desired

    setup_logging(args.verbose)
    from hal.runtime.cli_args import apply_priority

    apply_priority(args.nice, log)
    keys = Keys(args.robot)
    conf = config_from_args(args, PROGRAM)
    desired = load_desired(args.desired)
    try:
        robot = RobotModel.load(args.robot_model)
    except Exception as exc:  # noqa: BLE001 - an unknown model: one line
        raise UsageError("--robot-model", f"cannot load robot model {args.robot_model!r}: {exc}") from None
    try:
        servo = build_servo(robot, args.variant, args.rate, args.gain, desired.s_star)
    except VservoError as exc:
        raise ProgramError(f"cannot build the controller: {exc}") from None
    with NodeRuntime(PROGRAM, keys, conf, target_rate_hz=args.rate, recoverable=(VservoError,), instance_token=True) as node:
        logic = ControllerLogic(servo, robot.camera_jacobian, node.session_id, desired.s_star, feature_timeout=args.feature_timeout)
        log.info("controller %s: liveliness token %s", node.session_id, keys.instance_alive(PROGRAM, node.session_id))
        states = node.inbox(keys.joint_state, JointStateMsg, queue_len=4)
        features = node.inbox(keys.features, FeatureSetMsg, queue_len=4)
        hal_status = node.inbox(keys.hal_status, HalStatus, queue_len=16)
        arm_wanted = threading.Event()
        if args.request_arm or args.takeover:
            arm_wanted.set()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *_: arm_wanted.set())
        arm_key = keys.takeover_request if args.takeover else keys.arm_request
        seq = 0
        arm_seq = 0
        last_status = -1.0
        last_arm_request = -1.0
        last_mode = ""
        last_reason = ""
        notices = WaitingNotices(time.monotonic())

        def step() -> None:
            nonlocal seq, arm_seq, last_status, last_arm_request, last_mode, last_reason
            now = time.monotonic()
            state, state_rx = states.latest()
            for _rx, st in hal_status.drain():
                was = logic.armed
                logic.on_hal_status(st, None if state is None else state.velocities)
                if logic.armed != was:
                    log.info("%s", "the HAL follows this controller" if logic.armed else f"the HAL stopped following this controller: {logic.hal_summary()}")
            fs, fs_rx = features.latest()
            notices.check(now, "waiting for the HAL", state is None, f"waiting for the HAL: no joint state on {keys.joint_state} for {WAITING_NOTICE_S:.0f} s")
            notices.check(now, "waiting for vision", fs is None, f"waiting for vision: no feature set on {keys.features} for {WAITING_NOTICE_S:.0f} s")
            if arm_wanted.is_set():
                if logic.armed:
                    arm_wanted.clear()
                elif state is not None and fs is not None and fs.valid and now - last_arm_request > 0.5:
                    arm_seq += 1
                    last_arm_request = now
                    node.publish(arm_key, ArmRequest(arm_seq, now_stamp(), node.session_id))
                    if arm_seq == 1 or arm_seq % 20 == 0:
                        log.info("asked the HAL to arm for controller %s%s (%s)", node.session_id, " as a takeover" if args.takeover else "", logic.hal_summary())
            seq += 1

            def send(command: np.ndarray, source_stamp: float) -> None:  # the command first, then the bookkeeping
                node.publish(keys.command, JointVelocityCommand(seq, now_stamp(), node.session_id, command, source_stamp))

            cycle = logic.step(now, state, state_rx, fs, fs_rx, send)
            if not cycle.sent:
                send(cycle.command, cycle.source_stamp)
            for e in cycle.new_events:
                log.info("event %s %s: %s", e["kind"], e["task"], e["reason"])
            if cycle.mode != last_mode and cycle.mode in ("stopping", "waiting") and cycle.reason:
                log.info("%s: %s", cycle.mode, cycle.reason)
            last_mode = cycle.mode
            node.state = cycle.mode
            if now - last_status >= 0.1 or cycle.new_events or cycle.reason != last_reason:
                # at 10 Hz, and at once on an event or a new reason (a monitor sees every
                # rejected input's reason, not one sample every 0.1 s)
                last_status, last_reason = now, cycle.reason
                node.publish(keys.controller_status, logic.status(seq, cycle.command))

        if not args.no_feature_sync:  # a valid feature set runs the next tick's cycle at once, in its callback
            features.listeners.append(lambda msg, _rx: node.request_cycle() if msg.valid else None)
        node.spin(step, args.rate, early_cycles=not args.no_feature_sync)
    return 0


def _add_priority(parser: argparse.ArgumentParser) -> None:
    from hal.runtime.cli_args import add_priority_argument

    add_priority_argument(parser)

