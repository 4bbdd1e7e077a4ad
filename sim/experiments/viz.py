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
    from hal.runtime.config import add_zenoh_arguments

    parser.add_argument("--port", type=int, default=8765, help="WebSocket port on --host (default 8765; 0: a free one)")
    parser.add_argument("--host", default="127.0.0.1", help="WebSocket address (default 127.0.0.1: this machine only)")
    parser.add_argument("--model", dest="robot_model", default="ur5e", help="robot model for the camera pose and the joint limits (default ur5e)")
    parser.add_argument("--desired", type=Path, default=None, help="desired features JSON: desired dots and s* (default: none shown)")
    parser.add_argument("--intrinsics", type=Path, default=None, help="camera intrinsics JSON (default: the model's simulated camera)")
    parser.add_argument("--image-rate", type=float, default=5.0, help="images served per second [Hz] (default 5; 0: every one)")
    parser.add_argument("--rho", type=float, default=0.1, help="avoidance band drawn on the normalised joints (default 0.1)")
    parser.add_argument("--record", type=Path, default=None, metavar="FILE", help="also record to this MCAP file (must not exist)")
    parser.add_argument("--logs", type=Path, default=None, metavar="DIR", help="follow DIR/*.log (the demo's program logs) into /log")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this long [s] (default 0: until SIGINT / SIGTERM)")
    parser.add_argument("--write-layout", type=Path, default=None, metavar="FILE", help="write the Foxglove layout to FILE and exit")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from sim.experiments.foxglove_view import layout_path

    if args.write_layout is not None:
        shutil.copyfile(layout_path(), args.write_layout)
        print(f"wrote {args.write_layout}")
        return 0
    if args.record is not None and args.record.exists():
        print(f"vservo viz: {args.record} exists; choose another file", file=sys.stderr)
        return 2

    import zenoh

    from hal.robot import RobotModel
    from hal.runtime.config import config_from_args
    from hal.runtime.keys import Keys
    from hal.runtime.node import StopFlag
    from sim.experiments.record import LiveSession
    from vision.camera import CameraIntrinsics
    from vision.node import default_intrinsics
    from vision.pipeline import DesiredFeatures

    keys = Keys(args.robot)
    robot = RobotModel.load(args.robot_model)
    intrinsics = CameraIntrinsics.load(args.intrinsics) if args.intrinsics else default_intrinsics(args.robot_model)
    desired = DesiredFeatures.load(args.desired) if args.desired else None
    logs = {p.stem: p for p in sorted(args.logs.glob("*.log"))} if args.logs else {}
    stop = StopFlag()
    stop.install()
    with zenoh.open(config_from_args(args, "viz")) as session, LiveSession(
        session, keys, robot, intrinsics, desired, mcap_path=args.record, ws_port=args.port, ws_host=args.host, log_paths=logs,
        image_rate_hz=args.image_rate, rho=args.rho, metadata={"program": "vservo viz"},
    ) as live:  # fmt: skip
        print(f"live view of vservo/{keys.robot}: ws://{args.host}:{live.ws_port} (Foxglove: Open connection → Foxglove WebSocket)", flush=True)
        print(f"layout: {layout_path()}", flush=True)
        t0 = time.monotonic()
        while not stop.is_set():
            if args.duration and time.monotonic() - t0 >= args.duration:
                break
            live.poll_logs()
            stop.wait(0.25)
        received = live.recorder.received
    print(f"stopped ({stop.signal_name or 'done'}): {received} message(s) received" + (f", recorded to {args.record}" if args.record else ""))
    return 0
