"""``vservo controller``: feature sets + joint state -> joint velocity commands.

The program around :class:`controller.logic.ControllerLogic` (the transport-free core: the
arming rule, the holds, the input checks; see :mod:`controller.logic`):

- re-arming is explicit: ``--request-arm`` (as soon as joint state and a valid feature set
  have arrived) or SIGUSR1 at any time;
- the controller's liveliness token is its own, ``alive/controller/<id>`` (its Zenoh session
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
import logging
import signal
import threading
import time

import numpy as np

from controller.logic import VARIANTS, ControllerLogic, build_servo
from hal.messages import ArmRequest, HalStatus, JointStateMsg, JointVelocityCommand
from hal.robot import available_robots
from hal.runtime.health import now_stamp
from vision.messages import FeatureSetMsg

log = logging.getLogger("vservo.controller")
PROGRAM = "controller"
#: a waiting program says why after this long [s]
WAITING_NOTICE_S = 5.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.runtime import staleness
    from hal.runtime.cli_args import add_robot_model_argument, positive_float, rate_hz
    from hal.runtime.program import add_program_arguments

    parser.add_argument("--desired", required=True, help="desired features JSON (made by `vservo vision --teach`)")
    add_robot_model_argument(parser, available_robots)
    parser.add_argument("--variant", choices=VARIANTS, default="full", help="classical, stack, stack+gradient, full, hqp or hqp+stack (default full)")
    parser.add_argument("--rate", type=rate_hz, default=100.0, help="control rate [Hz] (default 100)")
    parser.add_argument("--gain", type=positive_float, default=0.5, help="task gain lambda [1/s] (default 0.5)")
    parser.add_argument("--feature-rate", type=rate_hz, default=staleness.FEATURE_RATE_HZ, help=f"the rate feature sets come at [Hz]: the camera's, the unit of the feature timeout (default {staleness.FEATURE_RATE_HZ:g})")
    parser.add_argument("--feature-timeout", type=positive_float, default=None,
                        help=f"features older than this are stale: the command goes to zero at once [s] (default {staleness.FEATURE_PERIODS} periods of --feature-rate, "
                             f"0.067 s at 30 Hz; under {staleness.MIN_PERIODS} periods is refused; docs/safety.md)")  # fmt: skip
    parser.add_argument("--hal-rate", type=rate_hz, default=None, help="the rate the HAL publishes joint states at [Hz], the unit of the state timeout (default: --rate, as the HAL's own default)")
    parser.add_argument("--state-timeout", type=positive_float, default=None,
                        help=f"a joint state older than this is stale: the command goes to zero at once [s] (default {staleness.STATE_PERIODS} periods of --hal-rate, "
                             f"0.05 s at 100 Hz; under {staleness.MIN_PERIODS} periods is refused)")  # fmt: skip
    parser.add_argument("--request-arm", "--rearm", dest="request_arm", action="store_true", help="ask the HAL to follow this controller as soon as joint state and valid features arrive (else: send SIGUSR1)")
    parser.add_argument("--takeover", action="store_true", help="ask as a deliberate handover: the only way to take an arm whose owner is alive (refused under TLS unless the HAL's access rules allow it)")
    parser.add_argument("--no-feature-sync", action="store_true", help="cycle on the control clock's ticks only (default: a fresh feature set runs the next tick's cycle at once)")
    add_program_arguments(parser)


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
    from hal.runtime.program import run_program

    return run_program(PROGRAM, args, log, _run)


def _run(start) -> int:
    from hal.errors import VservoError
    from hal.robot import RobotModel
    from hal.runtime.cli_args import ProgramError, UsageError
    from hal.runtime.signing import signer_from_args
    from vision.desired import load_desired

    from hal.runtime import staleness

    args, keys = start.args, start.keys
    feature_timeout = staleness.checked_timeout("--feature-timeout", args.feature_timeout, staleness.FEATURE_PERIODS, args.feature_rate, "--feature-rate", "camera and vision")
    hal_rate = args.rate if args.hal_rate is None else args.hal_rate
    state_timeout = staleness.checked_timeout("--state-timeout", args.state_timeout, staleness.STATE_PERIODS, hal_rate, "--hal-rate", "HAL")
    desired = load_desired(args.desired)
    try:
        robot = RobotModel.load(args.robot_model)
    except Exception as exc:  # noqa: BLE001 - an unknown model: one line
        raise UsageError("--robot-model", f"cannot load robot model {args.robot_model!r}: {exc}") from None
    try:
        servo = build_servo(robot, args.variant, args.rate, args.gain, desired.s_star)
    except VservoError as exc:
        raise ProgramError(f"cannot build the controller: {exc}") from None
    signer = signer_from_args(args, PROGRAM)  # under TLS: signs the commands and arm requests, names the id
    with start.runtime(target_rate_hz=args.rate, recoverable=(VservoError,), instance_token=True, signer=signer) as node:
        logic = ControllerLogic(servo, robot.camera_jacobian, node.instance_id, desired.s_star, feature_timeout=feature_timeout, state_timeout=state_timeout)
        log.info("stale after: features %.3g s (%.3g periods at %g Hz), joint state %.3g s (%.3g periods at %g Hz)",
                 feature_timeout, feature_timeout * args.feature_rate, args.feature_rate, state_timeout, state_timeout * hal_rate, hal_rate)  # fmt: skip
        log.info("controller %s: liveliness token %s%s", node.instance_id, keys.instance_alive(PROGRAM, node.instance_id),
                 f", commands signed by certificate {signer.name}" if signer else "")  # fmt: skip
        states = node.inbox(keys.joint_state, JointStateMsg, queue_len=4)
        features = node.inbox(keys.features, FeatureSetMsg, queue_len=4)
        hal_status = node.inbox(keys.hal_status, HalStatus, queue_len=16)
        arm_wanted = threading.Event()
        if args.request_arm or args.takeover:
            arm_wanted.set()
        start.on_signal(signal.SIGUSR1, arm_wanted.set)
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
                    node.publish(arm_key, ArmRequest(arm_seq, now_stamp(), node.instance_id))
                    if arm_seq == 1 or arm_seq % 20 == 0:
                        log.info("asked the HAL to arm for controller %s%s (%s)", node.instance_id, " as a takeover" if args.takeover else "", logic.hal_summary())
            seq += 1

            def send(command: np.ndarray, source_stamp: float) -> None:  # the command first, then the bookkeeping
                node.publish(keys.command, JointVelocityCommand(seq, now_stamp(), node.instance_id, command, source_stamp))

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

        def on_vision(alive: bool) -> None:  # vision gone: brake now, not at the feature timeout
            logic.on_vision_liveliness(alive, time.monotonic())
            if not alive:
                log.warning("vision's liveliness token %s disappeared: braking", keys.alive("vision"))
                node.request_cycle()

        node.watch_liveliness("vision", on_vision)
        if not args.no_feature_sync:  # a valid feature set runs the next tick's cycle at once, in its callback
            features.listeners.append(lambda msg, _rx: node.request_cycle() if msg.valid else None)
        node.spin(step, args.rate, early_cycles=not args.no_feature_sync)
    return 0

