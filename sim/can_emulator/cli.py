"""``vservo emulate-arm``: an emulated CAN arm on a bus, for a CAN arm driver to talk to.

    vservo emulate-arm --protocol cia402 --interface socketcan --channel vcan0
    vservo emulate-arm --protocol piper --channel vcan0 --robot ur5e --status 2

CiA 402 (six drives, node ids ``--node-ids``) or the AgileX PiPER controller, whose joints
are the MuJoCo arm (``--robot``; ``--kinematic`` for ideal joints without MuJoCo).  The
real-time clock follows the wall clock; ``--clock stepped`` advances one ``1/--rate`` per
SYNC (CiA 402) or per 0x151 frame (PiPER), for a stepped driver in another process.
Runs until Ctrl-C / SIGTERM (or ``--duration``).  python-can's ``virtual`` interface only
reaches the same process: across processes use SocketCAN (e.g. vcan0) or real hardware.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--protocol", choices=("cia402", "piper"), default="cia402")
    parser.add_argument("--interface", help="python-can interface (default: python-can configuration)")
    parser.add_argument("--channel", help="channel, e.g. vcan0 (default: python-can configuration)")
    parser.add_argument("--bitrate", type=int)
    parser.add_argument("--robot", default="ur5e", help="MuJoCo robot model of the joints (default ur5e)")
    parser.add_argument("--kinematic", action="store_true", help="ideal joints instead of MuJoCo physics")
    parser.add_argument("--clock", choices=("realtime", "stepped"), default="realtime")
    parser.add_argument("--rate", type=float, default=250.0, help="driver cycle rate [Hz] (stepped clock period)")
    parser.add_argument("--node-ids", default="1,2,3,4,5,6", help="CiA 402 node ids in joint order")
    parser.add_argument("--status", type=float, default=1.0, help="print the drive states every this many s (0: never)")
    parser.add_argument("--duration", type=float, help="stop after this many seconds")


def run(args: argparse.Namespace) -> int:
    import can

    from hal.can.monitor import sigterm_as_interrupt
    from sim.can_emulator.setup import make_emulator, make_joints

    if args.interface == "virtual":
        print("vservo emulate-arm: note: the 'virtual' interface only reaches this process", file=sys.stderr)
    options: dict = {"clock": args.clock, "period": 1.0 / args.rate}
    try:
        if args.protocol == "cia402":
            options["node_ids"] = [int(x, 0) for x in args.node_ids.split(",")]
        joints = make_joints(None if args.kinematic else args.robot)
        kwargs = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate)) if v}
        bus = can.Bus(**kwargs)
    except (ValueError, OSError, can.CanError, ImportError) as exc:
        print(f"vservo emulate-arm: {exc}", file=sys.stderr)
        return 1
    emulator = make_emulator(args.protocol, bus, joints, **options)
    sigterm_as_interrupt()
    emulator.start()
    print(f"# emulated {args.protocol} arm on {bus.channel_info} ({args.clock} clock); Ctrl-C to stop", flush=True)
    t0 = time.monotonic()
    try:
        while args.duration is None or time.monotonic() - t0 < args.duration:
            time.sleep(args.status if args.status > 0 else 0.2)
            if args.status > 0:
                states = emulator.states() if hasattr(emulator, "states") else None
                q = np.round(emulator.positions(), 4).tolist()
                print(f"t={emulator.time:8.3f} s states={states} q={q}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
        close = getattr(joints, "close", None)
        if close:
            close()
    return 0
