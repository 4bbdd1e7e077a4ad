"""``vservo hal``: the program that owns the arm.

Every control period (``--rate``, default 100 Hz) it

1. applies the arm requests (and ``controller/takeover`` handovers), the per-controller
   liveliness changes (``alive/controller/<id>``) and the latest command of each sender
   since the last cycle to the command gate (:class:`hal.logic.HalLogic`: one owner,
   watchdogs, controlled deceleration, the recovery rule after transient stops, faults
   latched until an explicit re-arm), and logs every gate transition with its reason;
2. writes the gate's velocity target to the arm (:class:`hal.arm.interface.ArmInterface`);
3. reads the arm and publishes :class:`hal.messages.JointStateMsg` on ``vservo/<robot>/hal/state``,
   and :class:`hal.messages.HalStatus` (10 Hz) on ``vservo/<robot>/hal/status``.

With ``--backend sim`` it also owns the MuJoCo world (a real-time clock) and publishes the
eye-in-hand camera (``--camera rendered`` images on ``camera/image`` when offscreen GL
works, answering vision's queries on ``camera/reference`` with the model's projection of
the dots, for its labelling; ``analytic`` dot pixels on ``camera/dots``, the default as in every program;
``--camera auto`` chooses), from a thread at ``--camera-rate``. On SIGINT / SIGTERM, or
any error, the arm is braked to rest before the program exits.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from collections import deque

import numpy as np

from hal.arm.errors import ArmError, CommandRejected
from hal.errors import VservoError
from hal.messages import (
    ArmRequest,
    HalStatus,
    JointStateMsg,
    JointVelocityCommand,
)
from hal.logic import FAULT, REQUESTED, HalLogic, RecoveryRule
from hal.robot import available_robots
from hal.runtime.cli_args import (
    ProgramError,
    UsageError,
    add_robot_model_argument,
    existing_scene,
    finite_float,
    key_value,
    one_of,
    positive_float,
    positive_int,
    rate_hz,
)
from hal.runtime import staleness
from hal.runtime.health import now_stamp
from hal.runtime.throttled_log import ThrottledLog
from hal.runtime.program import ProgramStart, add_program_arguments, run_program
from hal.runtime.signing import SignatureVerifier
from sim.camera_publisher import SimCameraPublisher, choose_camera_mode

log = logging.getLogger("vservo.hal")
PROGRAM = "hal"


def backend_names() -> list[str]:
    """The names ``--backend`` takes: ``sim`` (the MuJoCo arm), ``can``, and every other
    registered backend (the registry's own name of the MuJoCo arm, ``mujoco``, is ``sim`` here)."""
    from hal.arm.backends import available_backends

    return ["sim", "can", *sorted(n for n in available_backends() if n not in ("sim", "can", "mujoco"))]


def _can_protocol_names() -> list[str]:
    from hal.can.protocol import available_protocols

    return sorted(available_protocols())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", type=one_of("arm backend", backend_names), default="sim", help="arm backend: sim (MuJoCo, real time), can (CAN drives, see --can-*), or another registered one (default sim)")
    add_robot_model_argument(parser, available_robots)
    parser.add_argument("--rate", type=rate_hz, default=100.0, help="control rate [Hz] (default 100)")
    parser.add_argument("--controller-rate", type=rate_hz, default=None, help="the rate the controller sends its commands at [Hz], the unit of the command timeout (default: --rate, as the controller's own default)")
    parser.add_argument("--command-timeout", type=positive_float, default=None,
                        help=f"stop when no command came for this long [s] (default {staleness.COMMAND_PERIODS} periods of --controller-rate, 0.05 s at 100 Hz; "
                             f"under {staleness.MIN_PERIODS} periods is refused; docs/safety.md)")  # fmt: skip
    parser.add_argument("--decel", type=positive_float, default=None, help="deceleration of a watchdog stop [rad/s^2] (default: the arm's a_max)")
    parser.add_argument("--no-recovery", action="store_true", help="every stop latches until an explicit re-arm (default: after a transient stop the same owner resumes by the recovery rule, docs/deploying.md)")
    parser.add_argument("--resume-backoff", type=positive_float, default=RecoveryRule.backoff, help=f"recovery: wait after a first transient stop [s], doubled for each further one (default {RecoveryRule.backoff:g})")
    parser.add_argument("--acl-allow-takeover", action="append", default=[], metavar="IDENTITY", help="with --tls: the access rules let IDENTITY (e.g. controller) send takeover requests (default: none, takeovers refused)")
    parser.add_argument("--scene", type=existing_scene, help="sim: MuJoCo scene file of the model, e.g. another target placement (default sim/models/<model>_scene.xml)")
    parser.add_argument("--q-start", type=finite_float, nargs="+", default=None, metavar="Q", help="sim: initial joint positions [rad] (default the home keyframe)")
    from sim.gl import DEFAULT_CAMERA_MODE

    parser.add_argument("--camera", choices=("auto", "rendered", "analytic", "none"), default=DEFAULT_CAMERA_MODE,
                        help=f"sim: camera mode (default {DEFAULT_CAMERA_MODE}: the dots projected; rendered: MuJoCo's images; auto: rendered if offscreen GL works)")
    parser.add_argument("--camera-rate", type=rate_hz, default=30.0, help="sim: camera rate [Hz] (default 30)")
    parser.add_argument("--image-encoding", choices=("raw", "jpeg", "png"), default="raw", help="sim rendered camera: image encoding (raw on one host)")
    parser.add_argument("--calibration-board", nargs="?", const="default", default=None, metavar="FILE", help="sim: lay a calibration board on the target (the default ChArUco board, or the board FILE of `vservo calibrate board`), for `vservo calibrate`")
    parser.add_argument("--can-protocol", type=one_of("CAN protocol", _can_protocol_names), default="cia402", help="can: protocol of the drives (cia402, piper; default cia402)")
    parser.add_argument("--can-interface", default="socketcan", help="can: python-can interface (default socketcan; remote: the shared virtual bus of `vservo can-bus`)")
    parser.add_argument("--can-channel", default="can0", help="can: bus channel (default can0; remote: ws://127.0.0.1:54701/)")
    parser.add_argument("--can-bitrate", type=positive_int, default=None, help="can: bitrate [bit/s] (default: the interface's)")
    parser.add_argument("--can-rate", type=rate_hz, default=250.0, help="can: driver cycle rate [Hz] (default 250)")
    parser.add_argument("--can-emulate", action="store_true", help="can: also run emulated drives on the bus in this process (python-can virtual interface: the whole chain without hardware)")
    parser.add_argument("--can-supervision", choices=("auto", "strict", "relaxed"), default="auto", help="can: supervision deadlines: strict (hardware: 3 cycles, 80 ms heartbeat, 50 ms RPDO deadline), relaxed (frames through other processes: 10 cycles, 250 ms), auto: relaxed on the remote interface (default)")
    parser.add_argument("--can-protocol-option", type=key_value, action="append", default=[], metavar="KEY=VALUE", help="can: a protocol option, e.g. heartbeat_period=0.05, node_ids=1,2,3,4,5,6 or (cia402) eds=FILE, the drives' EDS (docs/can-deploy.md) (repeatable)")
    parser.add_argument("--can-drives", default=None, metavar="FILE", help="can, cia402: the drive file, each joint's counts per rad, gear ratio, direction and offset (docs/deploying.md; default: 2^20 counts per rev, direct, no offset)")
    parser.add_argument("--can-switch-interval", type=positive_float, default=None, metavar="S", help="can: the thread switch interval [s] while the arm runs (e.g. 0.0005; default: the interpreter's, 5 ms)")
    parser.add_argument("--backend-arg", type=key_value, action="append", default=[], metavar="KEY=VALUE", help="extra keyword argument for another registered backend (repeatable)")
    add_program_arguments(parser)


def _parse_backend_args(items: list[str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UsageError("--backend-arg", f"{item!r}: expected KEY=VALUE")
        for cast in (int, float):
            try:
                out[key] = cast(value)
                break
            except ValueError:
                continue
        else:
            out[key] = value
    return out


def _can_options(args: argparse.Namespace) -> dict:
    """CanArm keyword arguments from the --can-* options and --backend-arg (a bad value:
    :class:`UsageError`)."""
    from hal.can.supervision import relaxed_supervision

    options = _parse_backend_args(args.backend_arg)
    proto = {}
    for key, value in _parse_backend_args(args.can_protocol_option).items():
        if key == "node_ids":
            try:
                value = [int(x, 0) for x in str(value).split(",")]
            except ValueError:
                raise UsageError("--can-protocol-option", f"node_ids={value}: expected comma-separated ids") from None
        proto[key] = value
    if proto:
        options["protocol_options"] = {**options.get("protocol_options", {}), **proto}
    if getattr(args, "drive_scalings", None) is not None:
        options["protocol_options"] = {**options.get("protocol_options", {}), "scaling": args.drive_scalings}
    if args.can_switch_interval is not None:
        options["switch_interval"] = args.can_switch_interval
    supervision = args.can_supervision
    if supervision == "auto":
        supervision = "relaxed" if args.can_interface == "remote" else "strict"
    if supervision == "relaxed" and not args.can_emulate:  # the in-process pair loosens its own
        options = relaxed_supervision(args.can_protocol, options)
        log.info("CAN supervision relaxed for a bus through other processes: %s", options)
    return options


def make_backend(args: argparse.Namespace, camera_mode: str):
    """(arm, cleanup callable) for the chosen backend."""
    if args.backend == "can":
        from hal.can.logs import configure_can_logging

        configure_can_logging(getattr(args, "verbose", False))  # canopen logs every SDO transfer at INFO
    if args.backend == "can" and args.can_emulate:
        from sim.can_emulator.setup import EmulatedCanSetup

        channel = args.can_channel if args.can_interface != "virtual" or args.can_channel != "can0" else None
        pair = EmulatedCanSetup(
            args.can_protocol, args.robot_model, clock="realtime", rate=args.can_rate,
            interface=args.can_interface, channel=channel, q_initial=args.q_start,
            driver_options=_can_options(args),
            emulator_options={"scaling": scalings} if (scalings := getattr(args, "drive_scalings", None)) is not None else None,
        )  # fmt: skip
        return pair.arm, pair.close
    if args.backend == "can":
        from hal.can.driver import CanArm

        arm = CanArm(
            args.robot_model, protocol=args.can_protocol, interface=args.can_interface, channel=args.can_channel,
            bitrate=args.can_bitrate, rate=args.can_rate, clock="realtime", **_can_options(args),
        )  # fmt: skip
        return arm, arm.shutdown
    if args.backend == "sim":
        from sim.mujoco_arm import MujocoArm

        arm = MujocoArm(
            args.robot_model,
            board=_calibration_board(args.calibration_board),
            clock="realtime",
            # the backend's own watchdog (the HAL loop stalled), 5 HAL cycles as the HAL's own command timeout: the arm's travel
            # while the HAL is frozen (what its joint state shows after the freeze) is v x 0.05 s + braking, not v x 0.1 s
            command_timeout=staleness.stale_after(staleness.COMMAND_PERIODS, args.rate),
            q_initial=args.q_start,
            rendering=camera_mode == "rendered",
            scene=args.scene,
        )
        return arm, arm.shutdown
    from hal.arm.backends import make_arm

    arm = make_arm(args.backend, **_parse_backend_args(args.backend_arg))
    return arm, arm.shutdown


def _calibration_board(spec: str | None):
    """The board of ``--calibration-board`` (None without it; UsageError for a bad file)."""
    if spec is None:
        return None
    from vision.calibration import CalibrationBoard, CalibrationError

    try:
        return CalibrationBoard() if spec == "default" else CalibrationBoard.load(spec)
    except CalibrationError as exc:
        raise UsageError("--calibration-board", exc.reason) from None


def _drive_scalings(args: argparse.Namespace, n_joints: int):
    """The per-joint scalings of ``--can-drives`` (None without it; UsageError for a bad file, or the
    option given to another backend or protocol)."""
    if args.can_drives is None:
        return None
    if args.backend != "can" or args.can_protocol != "cia402":
        raise UsageError("--can-drives", f"a CiA 402 drive file serves --backend can --can-protocol cia402, not --backend {args.backend}"
                         + (f" --can-protocol {args.can_protocol}" if args.backend == "can" else ""))
    from hal.can.drive_file import DriveFileError, load_drive_file

    try:
        return load_drive_file(args.can_drives, n_joints)
    except DriveFileError as exc:
        raise UsageError("--can-drives", str(exc)) from None


def _check_model(args: argparse.Namespace) -> None:
    """--robot-model loads (the simulator: an MJCF robot with its scene, not a URDF), --q-start has
    as many joints as the model, finite, inside its joint ranges, and --can-drives is a drive file for
    as many joints (``args.drive_scalings``) (UsageError)."""
    args.drive_scalings = None
    if args.backend not in ("sim", "can"):
        if args.can_drives is not None:
            _drive_scalings(args, 0)
        return
    from hal.robot import RobotModel

    try:
        robot = RobotModel.load(args.robot_model)
    except Exception as exc:  # noqa: BLE001 - an unknown model: said in one line
        raise UsageError("--robot-model", f"cannot load robot model {args.robot_model!r}: {exc}") from None
    if args.backend == "sim" and (robot.format != "mjcf" or robot.scene is None):
        what = "a URDF has the kinematics only" if robot.format == "urdf" else f"no {robot.path.stem}_scene.xml beside {robot.path}"
        raise UsageError("--robot-model", f"the simulator needs an MJCF robot and its scene ({what}); a URDF serves --backend can")
    args.drive_scalings = _drive_scalings(args, robot.n)
    if args.q_start is None:
        return
    q = np.asarray(args.q_start, dtype=float)
    if q.shape != (robot.n,):
        raise UsageError("--q-start", f"{q.size} value(s) given, the {args.robot_model} has {robot.n} joints")
    outside = np.flatnonzero((q < robot.q_min) | (q > robot.q_max))
    if outside.size:
        i = int(outside[0])
        raise UsageError("--q-start", f"joint {i} at {q[i]:g} is outside its range [{robot.q_min[i]:g}, {robot.q_max[i]:g}]")


def limits_json(limits, decel) -> str:
    """The HAL's answer on :attr:`Keys.hal_limits`: the arm's joint limits and the gate's stop
    deceleration, JSON ``{"q_min": [...], "q_max", "v_max", "a_max", "decel"}`` [rad, rad/s, rad/s^2]."""
    import json

    fields = {"q_min": limits.q_min, "q_max": limits.q_max, "v_max": limits.v_max, "a_max": limits.a_max, "decel": decel}
    return json.dumps({k: [float(x) for x in np.asarray(v, dtype=float)] for k, v in fields.items()})


#: how long the HAL waits before saying that no controller is alive [s]
WAITING_NOTICE_S = 5.0


def run(args: argparse.Namespace) -> int:
    return run_program(PROGRAM, args, log, _run)


def _run(start: ProgramStart) -> int:
    args, keys = start.args, start.keys
    _check_model(args)
    controller_rate = args.rate if args.controller_rate is None else args.controller_rate
    command_timeout = staleness.checked_timeout("--command-timeout", args.command_timeout, staleness.COMMAND_PERIODS, controller_rate, "--controller-rate", "controller")
    _calibration_board(args.calibration_board)  # a bad board file: refused before anything starts
    camera_mode = choose_camera_mode(args.camera) if args.backend == "sim" else "none"
    if camera_mode == "rendered":
        os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        arm, cleanup = make_backend(args, camera_mode)
    except UsageError:
        raise
    except Exception as exc:  # a missing bus, an unknown model...: say so in one line, no traceback
        raise ProgramError(f"cannot open the {args.backend} arm: {type(exc).__name__}: {exc}") from None
    limits = arm.limits
    decel = limits.a_max if args.decel is None else np.minimum(limits.a_max, args.decel)
    rule = None if args.no_recovery else RecoveryRule(backoff=args.resume_backoff, max_backoff=max(RecoveryRule.max_backoff, args.resume_backoff))
    gate = HalLogic(limits.v_max, decel, command_timeout, recovery=rule)
    log.info("command timeout %g s (%.3g periods of the controller at %g Hz)", command_timeout, command_timeout * controller_rate, controller_rate)
    log.info("recovery rule: %s", rule.describe(command_timeout) if rule else "none (--no-recovery): every stop latches until an explicit re-arm")
    tls = getattr(args, "tls", None) is not None
    takeover_allowed = not tls or (not args.no_acl and bool(args.acl_allow_takeover))
    events: deque = deque()  # (controller id, alive) from a Zenoh callback, applied by the loop
    refusal_log = ThrottledLog(log, period=1.0)  # refused requests: once per sender per second, written off the loop
    camera_publisher: SimCameraPublisher | None = None
    try:
        arm.configure()
        arm.activate()
        with start.runtime(target_rate_hz=args.rate, recoverable=(VservoError,)) as node:
            sender = lambda m: m.controller_id  # noqa: E731
            # under TLS a controller's messages are signed, and its certificate names its id
            verifier = SignatureVerifier.from_dir(args.tls, node.drops) if tls else None
            signed = (lambda t: verifier.hook(t, sender)) if verifier else (lambda t: None)
            commands = node.sender_inbox(keys.command, JointVelocityCommand, sender, verify=signed(JointVelocityCommand))
            requests = node.sender_inbox(keys.arm_request, ArmRequest, sender, verify=signed(ArmRequest))
            takeovers = node.sender_inbox(keys.takeover_request, ArmRequest, sender, verify=signed(ArmRequest))
            node.watch_instances("controller", lambda cid, alive: events.append((cid, alive)))
            limits_payload = limits_json(limits, decel).encode()
            limits_queryable = node.session.declare_queryable(keys.hal_limits, lambda query: query.reply(query.key_expr, limits_payload))
            if camera_mode in ("rendered", "analytic"):
                camera_publisher = SimCameraPublisher(node, arm.world, camera_mode, args.camera_rate, args.image_encoding)
                camera_publisher.start()
            node.state = "running"
            seq = 0
            last_status = -1.0
            measured = np.zeros(arm.n)
            alone_since = time.monotonic()  # since when no controller's token is present
            waiting_said = False

            def step() -> None:
                nonlocal seq, last_status, measured, waiting_said, alone_since
                now = time.monotonic()
                while events:
                    cid, alive = events.popleft()
                    gate.on_liveliness(cid, alive, now)
                    log.info("controller %s %s", cid, "alive" if alive else "gone (liveliness token undeclared or its session lost)")
                faulted = arm.state.value == "faulted"
                if faulted:
                    gate.request_stop(f"arm faulted: {arm.fault}", now, FAULT)
                blocked = f"arm faulted ({arm.fault}); restart the HAL once the cause is fixed" if faulted else ""
                for box, takeover in ((requests, False), (takeovers, True)):
                    for _cid, (_rx, req, _count) in box.drain().items():
                        if gate.on_arm_request(req, now, takeover=takeover, takeover_allowed=takeover_allowed, blocked=blocked):
                            if arm.state.value == "stopped":
                                arm.reset()
                                arm.activate()
                for box in (commands, requests, takeovers):
                    box.pin(gate.controller_id)  # no stranger can evict the owner's slot
                for _cid, (rx, cmd, count) in commands.drain().items():
                    gate.on_command(cmd, now, count, received=rx)  # the timeout is checked first, on the receive times
                target = gate.step(now, measured)
                for tr in gate.drain_transitions():
                    (log.warning if tr.after in ("stopping",) or tr.kind == FAULT else log.info)("%s", tr)
                for ref in gate.drain_refusals():
                    refusal_log.add(ref.controller_id, ref.reason)
                if gate.live:
                    alone_since, waiting_said = now, False
                elif not waiting_said and now - alone_since > WAITING_NOTICE_S:
                    waiting_said = True
                    log.info("waiting for a controller: no liveliness token on %s for %.0f s", keys.all_instances_alive("controller"), WAITING_NOTICE_S)
                if arm.state.value == "active":
                    try:
                        arm.write(target)
                    except CommandRejected as exc:
                        gate.request_stop(f"the arm rejected the command: {exc}", now, FAULT)
                        node.record_error(exc)
                state = arm.read()
                measured = state.velocities
                seq += 1
                node.publish(keys.joint_state, JointStateMsg(seq, now_stamp(), state.positions, state.velocities))
                node.state = gate.gate
                if now - last_status >= 0.1:
                    last_status = now
                    st = gate.status()
                    node.publish(
                        keys.hal_status,
                        HalStatus(seq, now_stamp(), st.gate, arm.state.value, st.controller_id, st.stop_reason, st.rejected_commands, st.arm_count,
                                  st.last_stop, st.latched, st.recovery, st.owner_alive, st.foreign_commands, st.refused_requests, st.resumes),
                    )  # fmt: skip

            node.spin(step, args.rate)
            log.info("stopping (%s): braking the arm", node.stop.signal_name or "stop requested")
            gate.request_stop(f"HAL shutting down ({node.stop.signal_name or 'stop requested'})", time.monotonic(), REQUESTED)
            for tr in gate.drain_transitions():
                log.info("%s", tr)
            refusal_log.flush()
            limits_queryable.undeclare()
            if camera_publisher is not None:
                camera_publisher.join()  # before the session closes under its last publication
    except ArmError as exc:
        log.error("arm error: %s", exc)
        return 1
    finally:
        if camera_publisher is not None:
            camera_publisher.node.stop.set()
            camera_publisher.join()
        arm.stop()
        cleanup()
    return 0

