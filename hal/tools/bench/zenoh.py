"""``vservo bench zenoh``: one message hop across processes on loopback, against bare Zenoh.

A helper process publishes joint-state and joint-velocity-command messages (the sizes of the
real ones) with the real codec, Zenoh peers on ``tcp/127.0.0.1`` (multicast scouting off);
this process receives them.  Latency = receive time - the message's ``stamp`` (one host:
every process reads the same clock, ``time.time()``): ``hop_*`` = stamp (taken before the
message is built and encoded; its data made before) to the end of ``decode`` in the
subscriber's callback.  Its **bare baseline**, in the same two processes, sessions and run:
bare zenoh-python ``put`` of a payload of the same size without the codec (the stamp packed
in its first 8 bytes) to the callback with the payload copied out and the stamp unpacked
(``bare_*``; a codec callback copies the payload out too, then decodes).
``ratios.hop_over_bare``: the larger of the two message types' ratios of medians (target
1.5).

Order: the four streams in turn (joint state, its bare payload, command, its bare payload),
each message the first thing the publisher does after a 5 ms sleep (a 200 Hz clock, each
stream at :data:`_RATE_HZ`), codec and bare alike.  Not the two messages back to back: on
a 2-core machine the first one's transit then waits for the core the publisher spends on
the second (Zenoh sends from a thread of its own), and the second one's callback waits for
the first one's (one receiving thread); the codec pair pays both more than the bare pair,
for a way of sending the programs never use (joint states come from the HAL, commands from
the controller, each process publishing once per cycle).

Where a hop's time goes: ``put.<name>``: from the stamp to the return of ``put`` in the
publisher (build + encode + put; stamp + copy + put for the bare payloads;
``put.<name>_build``: the build alone); ``arrival.<name>``: from the stamp to the entry of
the subscriber's callback; ``callback_*``: the part spent in the callback (payload copy and
``decode``); ``codec_round_trip``: build + encode + decode of each message in this process,
without Zenoh, back to back (warm caches, where a hop's codec work runs after 5 ms of sleep).
Every publisher, codec and bare, has the quality of service of the programs' own
(:data:`hal.runtime.node.PUBLISHER_QOS`).

Image -> command across the programs, stage by stage: ``vservo bench latency``
(:mod:`hal.tools.bench.latency`).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from hal.runtime.keys import Keys
from hal.tools.bench import time_calls, timing_summary


def _publisher_main(argv: list[str]) -> int:
    """Helper process: publish joint states, commands and their bare payloads, each stream at
    ``--rate`` [Hz], for ``--count`` cycles."""
    import zenoh

    from hal.messages import JointStateMsg, JointVelocityCommand
    from hal.runtime.config import make_config
    from hal.runtime.health import now_stamp
    from hal.runtime.node import PUBLISHER_QOS, LoopClock

    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--robot", default="bench")
    p.add_argument("--rate", type=float, default=_RATE_HZ)
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--wait", type=float, default=10.0)
    a = p.parse_args(argv)
    keys = Keys(a.robot)
    rng = np.random.default_rng(0)
    q0 = np.zeros(6)
    sizes = (len(JointStateMsg(0, 0.0, q0, q0).encode()), len(JointVelocityCommand(0, 0.0, "bench", q0, 0.0).encode()))
    bare_state, bare_cmd = (bytearray(n) for n in sizes)
    pack_stamp = _STAMP.pack_into
    with zenoh.open(make_config(listen=[a.listen])) as session:
        kw = PUBLISHER_QOS  # that of the programs' publishers, codec and bare alike
        state_pub = session.declare_publisher(keys.joint_state, **kw)
        cmd_pub = session.declare_publisher(keys.command, **kw)
        bare_state_pub = session.declare_publisher(_bare_key(keys, "joint_state"), **kw)
        bare_cmd_pub = session.declare_publisher(_bare_key(keys, "command"), **kw)
        ready = session.declare_subscriber(f"{keys.root}/bench/ready", lambda s: None)
        deadline = time.monotonic() + a.wait
        pubs = (state_pub, cmd_pub, bare_state_pub, bare_cmd_pub)
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        clock = LoopClock(4 * a.rate, "bench-publisher")  # the four streams in turn, each at the rate
        #: [s] from the stamp to the return of ``put``, by name: the publishing side of a hop
        put_times: dict[str, list[float]] = {n: [] for n in (*_NAMES, "joint_state_build", "command_build")}
        state_t, cmd_t, bare_state_t, bare_cmd_t, state_build_t, cmd_build_t = put_times.values()
        stamp_clock = now_stamp  # the programs' stamp, codec and bare alike

        def send(pub, cls, seq: int, data: tuple, times: list[float], build_times: list[float]) -> None:
            """Stamp, build (``data``: the fields after ``seq`` and ``stamp``), encode, put."""
            stamp = stamp_clock()
            msg = cls(seq, stamp, *data)
            built = stamp_clock()
            pub.put(msg.encode())
            times.append(stamp_clock() - stamp)
            build_times.append(built - stamp)

        def send_bare(pub, payload: bytearray, times: list[float]) -> None:
            """Stamp into ``payload``, copy it, put."""
            stamp = stamp_clock()
            pack_stamp(payload, 0, stamp)
            pub.put(bytes(payload))
            times.append(stamp_clock() - stamp)

        for i in range(a.count):
            q = rng.normal(size=6)
            send(state_pub, JointStateMsg, i, (q, q), state_t, state_build_t)
            clock.sleep()
            send_bare(bare_state_pub, bare_state, bare_state_t)
            clock.sleep()
            send(cmd_pub, JointVelocityCommand, i, ("bench", q * 0.1, 0.0), cmd_t, cmd_build_t)  # data made before the stamp
            clock.sleep()
            send_bare(bare_cmd_pub, bare_cmd, bare_cmd_t)
            clock.sleep()
        ready.undeclare()
    print(json.dumps(put_times))
    return 0


#: the four message streams of the hop benchmark: codec messages and their bare baselines
_NAMES = ("joint_state", "command", "bare_joint_state", "bare_command")
#: [Hz] rate of each stream: the four in turn, each message after a 5 ms sleep
_RATE_HZ = 50.0


#: the bare payloads' stamp: float64 [s, time.time()] in their first 8 bytes
_STAMP = __import__("struct").Struct("<d")


def _bare_key(keys: Keys, name: str) -> str:
    return f"{keys.root}/bench/bare/{name}"


class _HopReceiver:
    """Subscribers of the hop benchmark: codec messages (latency to the end of ``decode``) and
    bare payloads (latency to the callback, stamp unpacked), as [s] lists per name."""

    def __init__(self, session, keys: Keys) -> None:
        from hal.messages import JointStateMsg, JointVelocityCommand

        self.latencies: dict[str, list[float]] = {n: [] for n in _NAMES}
        #: [s] spent in the callbacks of codec messages (payload copy and decode), by name
        self.decode_times: dict[str, list[float]] = {"joint_state": [], "command": []}
        #: [s] from the stamp to the entry of the codec messages' callbacks, by name
        self.arrivals: dict[str, list[float]] = {"joint_state": [], "command": []}
        self.bad = 0
        self._subs = [
            session.declare_subscriber(keys.joint_state, self._codec("joint_state", JointStateMsg)),
            session.declare_subscriber(keys.command, self._codec("command", JointVelocityCommand)),
            session.declare_subscriber(_bare_key(keys, "joint_state"), self._bare("bare_joint_state")),
            session.declare_subscriber(_bare_key(keys, "command"), self._bare("bare_command")),
        ]

    def _codec(self, name: str, cls):
        from hal.runtime.codec import DecodeError, decode

        out, clock, decode_times, arrivals = self.latencies[name], time.time, self.decode_times[name], self.arrivals[name]

        def cb(sample) -> None:
            entered = clock()
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except DecodeError:
                self.bad += 1
                return
            done = clock()
            out.append(done - msg.stamp)
            decode_times.append(done - entered)
            arrivals.append(entered - msg.stamp)

        return cb

    def _bare(self, name: str):
        out, clock, unpack = self.latencies[name], time.time, _STAMP.unpack_from

        def cb(sample) -> None:
            stamp = unpack(sample.payload.to_bytes())[0]  # the payload in hand, as decode has it
            out.append(clock() - stamp)

        return cb

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def measure_hops(quick: bool) -> dict:
    import zenoh

    from hal.runtime.config import make_config
    from hal.runtime.processes import free_tcp_port, python_module

    keys = Keys("benchhop")
    count = 300 if quick else 1000
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    helper = subprocess.Popen(
        [*python_module("hal.tools.bench.zenoh"), "publish", "--listen", endpoint, "--robot", keys.robot, "--count", str(count), "--rate", str(_RATE_HZ)],
        stdout=subprocess.PIPE,
    )
    try:
        with zenoh.open(make_config(connect=[endpoint])) as session:
            receiver = _HopReceiver(session, keys)
            put_times = json.loads(helper.communicate(timeout=count / _RATE_HZ + 60)[0])
            time.sleep(0.2)
            receiver.close()
    finally:
        if helper.poll() is None:
            helper.kill()
    out = {f"{name}_put": timing_summary(np.array(times[20:])) for name, times in put_times.items()}
    for name, lat in receiver.latencies.items():
        # the first ones ride on a transport still warming up
        out[name] = {**timing_summary(np.array(lat[20:])), "lost": count - len(lat)}
    for name, times in receiver.decode_times.items():
        out[f"{name}_callback"] = timing_summary(np.array(times[20:]))
        out[f"{name}_arrival"] = timing_summary(np.array(receiver.arrivals[name][20:]))
    out["undecodable"] = receiver.bad
    return out


def codec_round_trips(n: int) -> dict:
    """Build + encode + decode of each hop message in this process (what the codec adds to a
    hop, without Zenoh) [µs]."""
    from hal.messages import JointStateMsg, JointVelocityCommand
    from hal.runtime.codec import decode

    q = np.random.default_rng(0).normal(size=6)
    return {
        "joint_state": timing_summary(time_calls(lambda: decode(JointStateMsg(1, time.time(), q, q).encode(), JointStateMsg), n)),
        "command": timing_summary(time_calls(lambda: decode(JointVelocityCommand(1, time.time(), "bench", q, 0.0).encode(), JointVelocityCommand), n)),
    }


def run(quick: bool = False) -> dict:
    hops = measure_hops(quick)
    codec = codec_round_trips(500 if quick else 5000)
    ratio = {name: hops[name]["median_us"] / hops[f"bare_{name}"]["median_us"] for name in ("joint_state", "command")}
    return {
        "hop_joint_state": hops["joint_state"],
        "hop_command": hops["command"],
        "bare_joint_state": hops["bare_joint_state"],
        "bare_command": hops["bare_command"],
        "undecodable": hops["undecodable"],
        "callback_joint_state": hops["joint_state_callback"],
        "callback_command": hops["command_callback"],
        "put": {name: hops[f"{name}_put"] for name in (*_NAMES, "joint_state_build", "command_build")},
        "arrival": {name: hops[f"{name}_arrival"] for name in ("joint_state", "command")},
        "codec_round_trip": codec,
        "ratios": {
            "hop_over_bare": max(ratio.values()),
            "hop_joint_state_over_bare": ratio["joint_state"],
            "hop_command_over_bare": ratio["command"],
        },
        "targets": {
            "hop_joint_state": 500.0,
            "hop_command": 500.0,
            "ratios.hop_over_bare": 1.5,
        },
    }


if __name__ == "__main__":  # helper process of measure_hops
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        sys.exit(_publisher_main(sys.argv[2:]))
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
