"""The probe's floods of issue 26, as a process of its own (so that the test's own session,
which measures, shares no interpreter with the flood): run by tests/test_floods.py, or by
hand against a running HAL::

    python tests/flood_probe.py adaptive --connect tcp/127.0.0.1:7447 --robot demo --seconds 60
    python tests/flood_probe.py oversize --connect tcp/127.0.0.1:7447 --robot demo --seconds 8 --rate 5

``adaptive``: answer each command of another controller (the owner) with commands of 64
fresh controller ids (the owner at 100 Hz: about 6,400 messages/s). ``oversize``: put one
10 MB message (an ``ArmRequest`` / command whose controller id is 10 MB long) on each key
the HAL subscribes (command, arm request, takeover) in turn, ``--rate`` per second. Prints
one JSON line: what was sent, and the rate.
"""

from __future__ import annotations

import argparse
import json
import queue
import time

import numpy as np
import zenoh

from hal.messages import ArmRequest, JointVelocityCommand
from hal.runtime.config import make_config
from hal.runtime.keys import Keys

FRESH = b"fresh-"
#: [bytes] the length of the oversize messages' controller id
OVERSIZE_ID_BYTES = 10 << 20


def adaptive(session: zenoh.Session, keys: Keys, seconds: float, ids_per_command: int) -> dict:
    template = JointVelocityCommand(0, 0.0, "fresh-000000000000", np.full(6, 0.9)).encode()
    at = template.index(b"fresh-") + len(FRESH)  # the id's 12 digits: each message's own
    head, tail = template[:at], template[at + 12 :]
    pub = session.declare_publisher(keys.command)
    heard: queue.SimpleQueue[None] = queue.SimpleQueue()  # an owner's command, from Zenoh's thread

    def on_command(sample: zenoh.Sample) -> None:
        if FRESH not in sample.payload.to_bytes():  # not one of ours, delivered back to this session
            heard.put(None)

    sub = session.declare_subscriber(keys.command, on_command)
    sent = answered = 0
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            heard.get(timeout=0.1)
        except queue.Empty:
            continue
        answered += 1
        for i in range(sent, sent + ids_per_command):  # answered from this thread: the callback only tells
            pub.put(b"%s%012d%s" % (head, i, tail))
        sent += ids_per_command
    elapsed = time.monotonic() - t0
    sub.undeclare()
    pub.undeclare()
    return {"mode": "adaptive", "sent": sent, "answered": answered, "seconds": elapsed, "rate": sent / elapsed}


def oversize(session: zenoh.Session, keys: Keys, seconds: float, rate: float) -> dict:
    big_id = "x" * OVERSIZE_ID_BYTES
    # the codec refuses to build such a message: the probe writes the payload itself
    small = ArmRequest(1, 0.0, "x" * 64).encode()
    request = small.replace(b"\x40\x00\x00\x00" + b"x" * 64, len(big_id).to_bytes(4, "little") + big_id.encode())
    small_cmd = JointVelocityCommand(1, 0.0, "x" * 64, np.zeros(6)).encode()
    command = small_cmd.replace(b"\x40\x00\x00\x00" + b"x" * 64, len(big_id).to_bytes(4, "little") + big_id.encode())
    plan = [(keys.command, command), (keys.arm_request, request), (keys.takeover_request, request)]
    sent = {key: 0 for key, _ in plan}
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        key, payload = plan[i % len(plan)]
        session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)  # delivered, not dropped on the way
        sent[key] += 1
        i += 1
        time.sleep(max(0.0, t0 + i / rate - time.monotonic()))
    elapsed = time.monotonic() - t0
    return {"mode": "oversize", "sent": sent, "bytes": len(request), "seconds": elapsed, "rate": i / elapsed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("adaptive", "oversize"))
    parser.add_argument("--connect", required=True)
    parser.add_argument("--robot", required=True)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--ids", type=int, default=64, help="adaptive: fresh ids per owner command")
    parser.add_argument("--rate", type=float, default=5.0, help="oversize: messages per second")
    args = parser.parse_args()
    keys = Keys(args.robot)
    with zenoh.open(make_config(connect=[args.connect])) as session:
        time.sleep(0.5)  # the routes to the HAL's subscribers
        out = adaptive(session, keys, args.seconds, args.ids) if args.mode == "adaptive" else oversize(session, keys, args.seconds, args.rate)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
