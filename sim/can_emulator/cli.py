"""``vservo emulate-arm``: an emulated CAN arm on a bus, for a CAN arm driver to talk to.

    vservo can-bus &                                  # the shared virtual bus (no vcan needed)
    vservo emulate-arm --can-interface remote --can-channel ws://127.0.0.1:54701/
    vservo emulate-arm --can-protocol cia402 --can-interface socketcan --can-channel vcan0
    vservo emulate-arm --can-protocol piper --can-channel vcan0 --robot-model ur5e --status 2
    vservo emulate-arm --can-interface remote --can-channel ws://127.0.0.1:54701/ \
        --camera analytic --robot demo --connect tcp/127.0.0.1:7447      # + the camera over Zenoh

CiA 402 (six drives, node ids ``--node-ids``) or the AgileX PiPER controller, whose joints
are the MuJoCo arm (``--robot-model``; ``--kinematic`` for ideal joints without MuJoCo).  The
real-time clock follows the wall clock; ``--clock stepped`` advances one ``1/--rate`` per
SYNC (CiA 402) or per 0x151 frame (PiPER), for a stepped driver in another process.
The drives' bus reader and physics thread take SCHED_FIFO 10 where permitted (``--priority``,
docs/can.md "Timing on a loaded machine"): they stand in for hardware, which does not wait
for the CPU.  Runs until Ctrl-C / SIGTERM (or ``--duration``).  python-can's ``virtual`` interface only
reaches the same process: across processes use ``vservo can-bus`` (``--can-interface remote``),
SocketCAN (e.g. vcan0) or real hardware.

``--camera analytic|rendered|auto``: the process owns the simulated world, so it also
publishes its eye-in-hand camera over Zenoh as the camera program would (analytic dot
pixels on ``vservo/<robot>/camera/dots``, rendered images on ``camera/image``; program name
``camera``), for ``vservo vision`` and the controller to see the arm the CAN driver moves
(:mod:`sim.can_emulator.camera`).  The Zenoh options are the programs' usual ones
(``--robot`` = the robot name in the keys, ``--connect``, ``--listen``, ``--tls``...);
the MuJoCo model is ``--robot-model``.

``--control``: fault drills.  Commands are read from standard input, one a line, and each
is answered by one JSON line on standard output (``{"ok": true, "t": ..., "q": [...],
"v": [...], "states": [...]}``, or ``{"ok": false, "error": "..."}``); end of input or
``quit`` ends the program.  Joints are indices 0..5:

=============================  =====================================================
``state``                      time [s], positions [rad], velocities [rad/s], states
``emcy J [CODE]``              drive J faults with EMCY CODE (default 0x2310) (CiA 402)
``empty-emcy J``               drive J sends an EMCY frame without data (CiA 402)
``heartbeat J on|off``         drive J's heartbeat (CiA 402); PiPER: the 0x2A1 status
``joint-error J``              the PiPER reports a communication error of joint J
``drop J on|off``              joint J's position feedback is not sent
``freeze J on|off``            joint J's position feedback repeats its last frame
``spoof J on|off``             each feedback of J is followed by an extended-id frame
                               (0x1ABCD000 | its id) reporting position 0
``fd J on|off``                each feedback of J is followed by a 12-byte FD frame
``error-frame``                an error frame (bus error)
``bus-off``                    an error frame of class CAN_ERR_BUSOFF
=============================  =====================================================
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from hal.can.clock import PRIORITY_POLICIES
from hal.runtime.cli_args import existing_scene
from hal.runtime.config import add_zenoh_arguments
from sim.can_emulator.camera import CAMERA_MODES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.robot import available_robots
    from hal.runtime import cli_args

    cli_args.add_can_protocol_argument(parser, ("cia402", "piper"))
    cli_args.add_can_bus_arguments(
        parser,
        interface=(None, "python-can interface: remote (with `vservo can-bus`), socketcan, ... (default: python-can configuration)"),
        channel=(None, "channel: ws://127.0.0.1:54701/ (remote), vcan0, can0 ... (default: python-can configuration)"),
    )
    cli_args.add_robot_model_argument(parser, available_robots, help="MuJoCo robot model of the joints")
    parser.add_argument("--kinematic", action="store_true", help="ideal joints instead of MuJoCo physics")
    parser.add_argument("--q-start", type=cli_args.finite_float, nargs="+", metavar="Q", help="initial joint positions [rad]")
    parser.add_argument("--scene", type=cli_args.existing_scene, help="MuJoCo scene file of the model (default sim/models/<model>_scene.xml)")
    parser.add_argument("--clock", choices=("realtime", "stepped"), default="realtime")
    parser.add_argument("--rate", type=cli_args.rate_hz, default=250.0, help="the drives' cycle rate [Hz] (stepped clock period; default 250)")
    parser.add_argument("--node-ids", type=cli_args.can_node_ids, default=[1, 2, 3, 4, 5, 6], help="CiA 402 node ids in joint order")
    parser.add_argument("--can-drives", default=None, metavar="FILE", help="CiA 402: the drive file (counts per rad, gear ratio, direction, offset per joint), the same as the driver's `vservo hal --can-drives` (default: 2^20 counts per rev, direct, no offset)")
    parser.add_argument("--status", type=cli_args.nonnegative_float, default=1.0, help="print the drive states every this many s (0: never)")
    parser.add_argument("--duration", type=cli_args.positive_float, help="stop after this many seconds")
    parser.add_argument("--control", action="store_true", help="read fault-drill commands from standard input (see the module doc)")
    parser.add_argument("--verbose", "-v", action="store_true", help="canopen's and python-can's logs too")
    parser.add_argument("--priority", choices=PRIORITY_POLICIES, default="auto",
                        help="scheduling priority of the drives' bus reader and physics threads, which stand in for "
                             "hardware: fifo (SCHED_FIFO 10: before every ordinary thread, CPU burners included), "
                             "nice (niceness -5), auto (fifo, else nice, else unchanged: both need root or "
                             "CAP_SYS_NICE; default), none; with any but none the process's other threads (camera, "
                             "Zenoh) take nice -5, so that none holds the interpreter lock behind a burner")
    parser.add_argument("--switch-interval", type=cli_args.positive_float, default=0.0005, metavar="S",
                        help="this process's thread switch interval [s] (default 0.0005: the bus reader gets the "
                             "interpreter within 0.5 ms of a frame, not the 5 ms of CPython's default, while the "
                             "physics and the camera threads run)")
    cam = parser.add_argument_group("camera (over Zenoh; see the Zenoh options)")
    cam.add_argument("--camera", choices=CAMERA_MODES, default="none",
                     help="publish the simulated eye-in-hand camera: analytic dot pixels, rendered images, "
                          "auto (rendered if offscreen GL works); default none (no Zenoh session)")
    cam.add_argument("--camera-rate", type=cli_args.rate_hz, default=30.0, help="camera frames per second [Hz] (default 30)")
    cam.add_argument("--image-encoding", choices=("raw", "jpeg", "png"), default="raw",
                     help="rendered camera: image encoding (raw on one host)")
    add_zenoh_arguments(parser)


def _on(word: str) -> bool:
    if word not in ("on", "off"):
        raise ValueError(f"expected on or off, got {word!r}")
    return word == "on"


def snapshot(emulator) -> dict:
    with emulator.lock:
        return {
            "t": round(float(emulator.time), 6),
            "q": [float(x) for x in emulator.joints.positions()],
            "v": [float(x) for x in emulator.joints.velocities()],
            "states": emulator.states(),
        }


def control(emulator, protocol: str, line: str) -> dict:
    """Carry out one ``--control`` command line; the JSON-able answer."""
    words = line.split()
    if not words:
        raise ValueError("empty command")
    cmd, rest = words[0].lower(), words[1:]

    def joint(k: int = 0) -> int:
        if len(rest) <= k:
            raise ValueError(f"{cmd}: which joint? (0..{emulator.n - 1})")
        j = int(rest[k])
        if not 0 <= j < emulator.n:
            raise ValueError(f"{cmd}: joint index must be 0..{emulator.n - 1}, got {j}")
        return j

    def switch(k: int = 1) -> bool:
        if len(rest) <= k:
            raise ValueError(f"{cmd}: on or off?")
        return _on(rest[k].lower())

    if cmd == "state":
        pass
    elif cmd in ("drop", "freeze", "spoof", "fd"):
        emulator.set_feedback_fault(cmd, joint(), switch())
    elif cmd == "error-frame":
        emulator.send_error_frame()
    elif cmd == "bus-off":
        emulator.send_error_frame(bus_off=True)
    elif protocol == "cia402" and cmd == "emcy":
        code = int(rest[1], 0) if len(rest) > 1 else 0x2310
        emulator.inject_emcy(joint(), code)
    elif protocol == "cia402" and cmd == "empty-emcy":
        emulator.send_empty_emcy(joint())
    elif protocol == "cia402" and cmd == "heartbeat":
        emulator.silence_heartbeat(joint(), not switch())
    elif protocol == "piper" and cmd == "heartbeat":
        emulator.status_silenced = not switch()
    elif protocol == "piper" and cmd == "joint-error":
        emulator.inject_joint_error(joint())
    else:
        raise ValueError(f"unknown command {cmd!r} for the {protocol} emulator (see `vservo emulate-arm --help`)")
    return {"ok": True, "cmd": cmd, **snapshot(emulator)}


def _control_loop(emulator, protocol: str) -> None:
    for line in sys.stdin:
        line = line.strip()
        if line in ("quit", "exit"):
            return
        if not line:
            continue
        try:
            answer = control(emulator, protocol, line)
        except (ValueError, IndexError) as exc:
            answer = {"ok": False, "error": str(exc)}
        print(json.dumps(answer), flush=True)


def run(args: argparse.Namespace) -> int:
    import logging

    from hal.can.bus import CanBusError, open_bus
    from hal.can.logs import configure_can_logging, sigterm_as_interrupt
    from sim.can_emulator.setup import make_emulator, make_joints

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    configure_can_logging(args.verbose)
    problem = _camera_problem(args)
    if problem:
        print(f"vservo emulate-arm: {problem}", file=sys.stderr)
        return 2
    camera_mode = args.camera
    if camera_mode != "none":
        from sim.camera_publisher import choose_camera_mode

        camera_mode = choose_camera_mode(camera_mode)
        if camera_mode == "rendered":
            os.environ.setdefault("MUJOCO_GL", "egl")
    scalings = None
    if args.can_drives is not None:
        from hal.can.drive_file import DriveFileError, load_drive_file

        try:
            if args.can_protocol != "cia402":
                raise DriveFileError(f"a CiA 402 drive file, not for --can-protocol {args.can_protocol}")
            scalings = load_drive_file(args.can_drives, len(args.node_ids))
        except DriveFileError as exc:
            print(f"vservo emulate-arm: --can-drives: {exc}", file=sys.stderr)
            return 2
    if args.can_interface == "virtual":
        print("vservo emulate-arm: note: the 'virtual' interface only reaches this process "
              "(across processes: `vservo can-bus` and --can-interface remote)", file=sys.stderr)
    options: dict = {"clock": args.clock, "period": 1.0 / args.rate, "priority": args.priority}
    if args.can_protocol == "cia402":
        options["node_ids"] = args.node_ids
    if scalings is not None:
        options["scaling"] = scalings
    try:
        bus = open_bus(args.can_interface, args.can_channel, args.can_bitrate)
    except CanBusError as exc:
        print(f"vservo emulate-arm: {exc}", file=sys.stderr)
        return 1
    try:
        joints = make_joints(None if args.kinematic else args.robot_model, q_initial=args.q_start, rendering=camera_mode == "rendered",
                             scene=args.scene)
        emulator = make_emulator(args.can_protocol, bus, joints, **options)
    except Exception as exc:  # an unknown model, a wrong number of node ids or joints...
        bus.shutdown()
        print(f"vservo emulate-arm: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    sigterm_as_interrupt()
    sys.setswitchinterval(args.switch_interval)  # this program's own process: the drives' reader must not wait
    if args.priority != "none":
        # every thread started from here on (the camera's, Zenoh's) inherits at least nice -5:
        # one that holds the interpreter lock must not wait behind the burners while the
        # drives' SCHED_FIFO threads wait for that lock
        from hal.can.clock import raise_thread_priority

        emulator.priorities["main"] = raise_thread_priority("nice")
    camera = None
    try:
        emulator.start()
        if camera_mode != "none":
            camera = _open_camera(args, joints, camera_mode)
        cam_note = f"; camera {camera.mode} on vservo/{args.robot}/camera/*" if camera is not None else ""
        print(f"# emulated {args.can_protocol} arm on {bus.channel_info} ({args.clock} clock){cam_note}; Ctrl-C to stop", flush=True)
        t0 = time.monotonic()
        last_status = time.monotonic()
        said: set[str] = set()  # the threads whose priority a status line gave
        if args.control:
            _control_loop(emulator, args.can_protocol)
        else:
            while args.duration is None or time.monotonic() - t0 < args.duration:
                time.sleep(0.2)
                if camera is not None:
                    camera.tick()
                if args.status > 0 and time.monotonic() - last_status >= args.status:
                    last_status = time.monotonic()
                    states = emulator.states() if hasattr(emulator, "states") else None
                    q = np.round(emulator.positions(), 4).tolist()
                    frames = f" camera frames={camera.frames}" if camera is not None else ""
                    print(f"t={emulator.time:8.3f} s states={states} q={q}{frames}{timing_report(emulator, said)}", flush=True)
    except KeyboardInterrupt:
        pass
    except Exception as exc:  # the camera's Zenoh session could not open, ...: one line, drives stopped
        print(f"vservo emulate-arm: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if camera is not None:
            camera.close()  # before the world goes: its thread reads it
        emulator.close()
        close = getattr(joints, "close", None)
        if close:
            close()
    return 0


def timing_report(emulator, said: set[str]) -> str:
    """The status line's timing since the last one: how late the SYNCs were handled (CiA 402)
    and how late the physics thread woke, median / p99 / max [ms]; and the priority its
    threads got (``--priority``), for those not in ``said`` (added to it)."""
    from sim.can_emulator.base import format_lateness

    parts = []
    sync = getattr(emulator, "sync_lateness", None)
    if sync is not None:
        parts.append(format_lateness("SYNC", sync.take()))
    parts.append(format_lateness("physics", emulator.physics_lag.take()))
    new = {name: got for name, got in sorted(emulator.priorities.items()) if name not in said}
    if new:
        said.update(new)
        parts.append("threads: " + ", ".join(f"{name} {got}" for name, got in new.items()))
    return "".join(f"; {p}" for p in parts if p)


def _camera_problem(args: argparse.Namespace) -> str:
    """Why the camera options cannot work ("" when they can)."""
    if args.camera == "none":
        from hal.robot import available_robots

        if args.robot in available_robots() and args.robot != args.robot_model:
            return (f"--robot {args.robot} names the Zenoh robot (keys vservo/<robot>/...); "
                    f"the MuJoCo model of the joints is --robot-model {args.robot}")
        return ""
    if args.kinematic:
        return "--camera needs the MuJoCo joints: drop --kinematic"
    return ""


def _open_camera(args: argparse.Namespace, joints, mode: str):
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from sim.can_emulator.camera import PROGRAM, EmulatorCamera, world_of

    return EmulatorCamera(world_of(joints), Keys(args.robot), config_from_args(args, PROGRAM), mode,
                          args.camera_rate, args.image_encoding)
