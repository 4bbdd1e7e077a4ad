"""``vservo viz``: the live view of a running robot, on a Foxglove WebSocket.

Joins the robot's Zenoh network (explicit endpoints, multicast scouting off, like every
program), subscribes to ``vservo/<robot>/**`` and serves what it receives, mapped by
:mod:`sim.experiments.foxglove_view` (the same channels as a demo recording), on
``ws://127.0.0.1:8765``: in Foxglove, *Open connection → Foxglove WebSocket*, then import the
layout (``vservo viz --write-layout FILE`` writes it). ``--record FILE`` also records the
same channels to MCAP; ``--logs DIR`` follows ``DIR/<program>.log`` into ``/log``.

    vservo viz --robot demo --connect tcp/127.0.0.1:7447 --desired runs/demo-.../desired.json

Stops on SIGINT / SIGTERM (or after ``--duration``), closing the recording properly.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hal.robot import available_robots
    from hal.runtime import cli_args
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--port", type=cli_args.port_number, default=8765, help="the WebSocket's port on --host (default 8765; 0: a free one)")
    parser.add_argument("--host", type=cli_args.host_name, default="127.0.0.1", help="the WebSocket's address (default 127.0.0.1: this machine only)")
    cli_args.add_robot_model_argument(parser, available_robots, help="robot model for the camera pose and the joint limits")
    parser.add_argument("--desired", type=Path, default=None, help="desired features JSON: desired dots and s* (default: a discovered demo's, else none shown)")
    parser.add_argument("--intrinsics", type=Path, default=None, help="camera intrinsics JSON (default: the model's simulated camera)")
    parser.add_argument("--image-rate", type=cli_args.nonnegative_float, default=5.0, help="images served per second [Hz] (default 5; 0: every one)")
    parser.add_argument("--rho", type=cli_args.float_between(0.0, 0.5), default=0.1, help="avoidance band drawn on the normalised joints, a fraction of each range in (0, 0.5) (default 0.1)")
    parser.add_argument("--record", type=Path, default=None, metavar="FILE", help="also record to this MCAP file (must not exist; its folder must)")
    parser.add_argument("--logs", type=Path, default=None, metavar="DIR", help="follow DIR/*.log (the demo's program logs) into /log (default: a discovered demo's)")
    parser.add_argument("--duration", type=cli_args.nonnegative_float, default=0.0, help="stop after this long [s] (default 0: until SIGINT / SIGTERM)")
    parser.add_argument("--write-layout", type=Path, default=None, metavar="FILE", help="write the Foxglove layout to FILE and exit")
    add_zenoh_arguments(parser)
    parser.set_defaults(robot=None)  # unset: the robot of a running demo (discovery), else arm


#: with no message from the robot for this long [s], say so (once)
QUIET_NOTICE_S = 5.0


def run(args: argparse.Namespace) -> int:
    from hal.runtime.cli_args import guarded

    return guarded("viz", lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    from hal.runtime import cli_args
    from sim.experiments.foxglove_view import layout_path

    if args.write_layout is not None:
        cli_args.output_file(args.write_layout, "--write-layout")
        shutil.copyfile(layout_path(), args.write_layout)
        print(f"wrote {args.write_layout}")
        return 0
    if args.record is not None:
        cli_args.output_file(args.record, "--record", exist_ok=False)
    if args.logs is not None and not args.logs.is_dir():
        raise cli_args.ProgramError(f"--logs {args.logs}: the folder does not exist" if not args.logs.exists() else f"--logs {args.logs}: not a folder")
    from hal.runtime.discovery import apply_discovery

    demo = apply_discovery(args, "viz")
    if demo is not None:
        args.desired = args.desired or demo.desired
        args.logs = args.logs or demo.run_dir
    from vision.camera_files import default_intrinsics, load_checked_intrinsics
    from vision.desired import load_desired

    intrinsics = load_checked_intrinsics(str(args.intrinsics)) if args.intrinsics else default_intrinsics(args.robot_model)
    desired = load_desired(str(args.desired)) if args.desired else None
    cli_args.check_port_free(args.port, "--port", args.host)

    import zenoh

    from hal.robot import RobotModel
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import StopFlag
    from sim.experiments.record import LiveSession

    keys = Keys(args.robot)
    robot = RobotModel.load(args.robot_model)
    conf = config_from_args(args, "viz")
    logs = {p.stem: p for p in sorted(args.logs.glob("*.log"))} if args.logs else {}
    stop = StopFlag()
    stop.install()
    with zenoh.open(conf) as session, LiveSession(
        session, keys, robot, intrinsics, desired, mcap_path=args.record, ws_port=args.port, ws_host=args.host, log_paths=logs,
        image_rate_hz=args.image_rate, rho=args.rho, metadata={"program": "vservo viz"},
    ) as live:  # fmt: skip
        print(f"live view of vservo/{keys.robot}: ws://{args.host}:{live.ws_port} (Foxglove: Open connection → Foxglove WebSocket)", flush=True)
        print(f"layout: {layout_path()}", flush=True)
        t0 = time.monotonic()
        quiet_said = False
        while not stop.is_set():
            elapsed = time.monotonic() - t0
            if args.duration and elapsed >= args.duration:
                break
            if not quiet_said and elapsed >= QUIET_NOTICE_S and live.recorder.received == 0:
                quiet_said = True
                print(f"vservo viz: nothing received on vservo/{keys.robot}/** for {QUIET_NOTICE_S:g} s: is the robot running, "
                      "and are --robot and --connect right? (vservo status says what runs)", file=sys.stderr, flush=True)  # fmt: skip
            live.poll_logs()
            stop.wait(0.25)
        received = live.recorder.received
    print(f"stopped ({stop.signal_name or 'done'}): {received} message(s) received" + (f", recorded to {args.record}" if args.record else ""))
    return 0
