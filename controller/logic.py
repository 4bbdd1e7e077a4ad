"""The controller's transport-free core (:class:`ControllerLogic`): feature sets, joint state
and the HAL's status in, joint velocity commands and the controller's status out.

It wraps the stack controller (:class:`controller.servo.ServoController`, Ruckig-smoothed
output) with what a distributed program needs:

- it drives the arm only while the HAL is **armed for this controller** (its
  ``controller_id``); otherwise it keeps the servo reset and sends zero commands (which a
  HAL refuses anyway), so a restarted controller never moves the arm before it re-arms;
- a lost producer *brakes*: feature sets older than ``feature_timeout`` or received before
  vision's liveliness token disappeared (vision killed, frozen, cut off), or joint state
  older than ``state_timeout`` (the HAL frozen or cut off), make the command zero at once
  (mode ``stopping``), so that the HAL brakes the arm at its deceleration limit, within
  :data:`hal.runtime.staleness.STOP_TIME_GOAL` of the loss; when the input is fresh again the
  law resumes from the measured velocity;
- an invalid feature set (target lost, told by a live vision) makes the servo *hold*: its
  command ramps to zero through the jerk-limited smoother (mode ``stopping``) and resumes
  continuously when features come back;
- every input is checked before it can move anything (:func:`check_features`,
  :func:`check_joint_state`): a feature set marked valid but not finite, out of the image,
  with implausible depths or an interaction matrix inconsistent with its features, or a
  joint state outside the limits plus :data:`JOINT_MARGIN`, makes the servo hold with the
  reason in the status, never move;
- after the HAL re-arms it for this controller again (the recovery rule after a transient
  stop, or an explicit re-arm), the stack goes on where it was, the smoother restarting
  from the measured velocity; only the first arming starts the stack afresh.

The program around it (arming requests, the cycle clock, Zenoh) is :mod:`controller.node`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller.inputs import ControlInputs
from controller.messages import ControllerStatus
from controller.servo import ControlOutput, ServoConfig, ServoController, StackEvent, Variant
from hal.arm.limits import JointLimits
from hal.messages import HalStatus, JointStateMsg
from hal.runtime.codec import all_finite
from hal.runtime.health import now_stamp
from hal.runtime.staleness import FEATURE_PERIODS, FEATURE_RATE_HZ, STATE_PERIODS, stale_after
from vision.features import feature_error
from vision.messages import FeatureSetMsg

#: the servo's variants (:class:`controller.servo.ServoConfig`), as ``--variant`` names them
VARIANTS = tuple(v.value for v in Variant)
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
    :param feature_timeout: [s] features older than this are stale (default 2 periods of a
        30 Hz camera, :mod:`hal.runtime.staleness`).
    :param state_timeout: [s] joint state older than this is stale (default 5 periods of a
        100 Hz HAL).
    :param limits: joint limits (``q_min``, ``q_max``, ``v_max``) for :func:`check_joint_state`
        (default the servo's).
    """

    def __init__(self, servo: ServoController, camera_jacobian, controller_id: str, s_star, *, feature_timeout: float = stale_after(FEATURE_PERIODS, FEATURE_RATE_HZ), state_timeout: float = stale_after(STATE_PERIODS, 100.0), limits=None) -> None:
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
        #: when vision's liveliness token last disappeared [s, monotonic] (None: never)
        self._vision_gone_at: float | None = None
        #: the last cycle braked for a stale input: the next fresh one restarts the smoother
        self._braked = False

    def on_vision_liveliness(self, alive: bool, now: float) -> None:
        """Vision's liveliness token (``alive/vision``) appeared or disappeared at ``now`` [s,
        monotonic]: feature sets received before it disappeared are stale from then on."""
        if not alive:
            self._vision_gone_at = now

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
            self.mode, self.reason = ("waiting", "no joint state") if state is None else ("stopping", f"joint state is {now - state_rx:.3f} s old (timeout {self.state_timeout:.3g} s)")
            return ControllerCycle(self._brake() if self.armed else zero, self.mode, self.reason, None, 0.0)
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
            stale_reason = f"features are {now - features_rx:.3f} s old (timeout {self.feature_timeout:.3g} s)"
            fs = None
        elif self._vision_gone_at is not None and features_rx <= self._vision_gone_at:
            stale_reason = "vision's liveliness token disappeared (vision stopped or cut off)"
            fs = None
        elif features.valid:
            bad = check_features(features)
            if bad:
                self.rejected_features += 1
                fs = RejectedFeatures(features.s, features.L, bad, features.image_stamp)
        q = state.positions
        if self._braked and not stale_reason:  # fresh again after a brake: the law resumes from the arm's velocity
            self.servo.smoother.reset(state.velocities)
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
        command = self._brake() if stale_reason else np.asarray(out.qdot, dtype=float)
        self._braked = bool(stale_reason)
        return ControllerCycle(command, self.mode, self.reason, out, source, new_events, sent[0])

    def _brake(self) -> np.ndarray:
        """A lost producer: the command is zero at once (the HAL brakes at its deceleration
        limit); the smoother restarts at rest, and from the measured velocity when the input is
        fresh again."""
        self.servo.smoother.reset()
        self._braked = True
        return np.zeros(self.n)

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


def build_servo(robot, variant: str, rate: float, gain: float, s_star) -> ServoController:
    config = ServoConfig(variant=variant, control_period=1.0 / rate, gain=gain)
    return ServoController.for_features(config, JointLimits.from_robot(robot), s_star)
