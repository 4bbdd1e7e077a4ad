"""``vservo bench zenoh``: message latencies across processes on loopback.

Two measurements, both with the real codec and Zenoh peers on ``tcp/127.0.0.1`` (multicast
scouting off); latency = receive time - the message's ``stamp`` (one host: every process
reads the same clock, ``time.time()``):

1. **one hop** at the control rate (100 Hz): a helper process publishes joint-state and
   joint-velocity-command messages (the sizes of the real ones); this process receives them.
   ``hop_*`` = stamp (taken before the message is built and encoded) to the end of ``decode``
   in the subscriber's callback.  Its **bare baseline**, in the same two processes, sessions
   and run, interleaved half a period later: bare zenoh-python ``put`` of a payload of the
   same size without the codec (the stamp packed in its first 8 bytes) to the callback
   (``bare_*``).  ``ratios.hop_over_bare``: the larger of the two message types' ratios of
   medians.
2. **image -> command**: this process plays the HAL (joint state at 100 Hz, an armed gate) and
   the camera (a 640x480 image of the target, drawn once: rendering is excluded, published
   raw at 30 Hz from its own clock, so frames arrive at any phase of the control clock); the real ``vservo vision`` and ``vservo controller`` programs run in their
   own processes; for each image, latency = receive time of the first command computed from
   it - the image's ``stamp`` (commands carry it as ``source_stamp``). ``features_hop`` is
   the image -> feature-set part, ``controller_cycle_wait`` what the controller adds. Side by
   side: the controller with feature sync (default: a fresh feature set starts a cycle) and
   on its 100 Hz clock only (``--no-feature-sync``: up to one period of waiting).

Targets: under 0.5 ms median per hop; under 5 ms median image -> command.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hal.runtime.keys import Keys
from hal.tools.bench import timing_summary


def _publisher_main(argv: list[str]) -> int:
    """Helper process: publish joint states and commands at ``--rate`` for ``--count`` cycles."""
    import zenoh

    from hal.messages import JointStateMsg, JointVelocityCommand
    from hal.runtime.config import make_config
    from hal.runtime.health import now_stamp
    from hal.runtime.node import LoopClock

    p = argparse.ArgumentParser()
    p.add_argument("--listen", required=True)
    p.add_argument("--robot", default="bench")
    p.add_argument("--rate", type=float, default=100.0)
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
        kw = dict(congestion_control=zenoh.CongestionControl.DROP, express=True)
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
        clock = LoopClock(2 * a.rate, "bench-publisher")  # codec and bare in turn, each at the rate
        for i in range(a.count):
            q = rng.normal(size=6)
            state_pub.put(JointStateMsg(i, now_stamp(), q, q).encode())
            cmd_pub.put(JointVelocityCommand(i, now_stamp(), "bench", q * 0.1, 0.0).encode())
            clock.sleep()
            pack_stamp(bare_state, 0, time.time())
            bare_state_pub.put(bytes(bare_state))
            pack_stamp(bare_cmd, 0, time.time())
            bare_cmd_pub.put(bytes(bare_cmd))
            clock.sleep()
        ready.undeclare()
    return 0


#: the bare payloads' stamp: float64 [s, time.time()] in their first 8 bytes
_STAMP = __import__("struct").Struct("<d")


def _bare_key(keys: Keys, name: str) -> str:
    return f"{keys.root}/bench/bare/{name}"


class _HopReceiver:
    """Subscribers of the hop benchmark: codec messages (latency to the end of ``decode``) and
    bare payloads (latency to the callback, stamp unpacked), as [s] lists per name."""

    def __init__(self, session, keys: Keys) -> None:
        from hal.messages import JointStateMsg, JointVelocityCommand

        self.latencies: dict[str, list[float]] = {n: [] for n in ("joint_state", "command", "bare_joint_state", "bare_command")}
        self.bad = 0
        self._subs = [
            session.declare_subscriber(keys.joint_state, self._codec("joint_state", JointStateMsg)),
            session.declare_subscriber(keys.command, self._codec("command", JointVelocityCommand)),
            session.declare_subscriber(_bare_key(keys, "joint_state"), self._bare("bare_joint_state")),
            session.declare_subscriber(_bare_key(keys, "command"), self._bare("bare_command")),
        ]

    def _codec(self, name: str, cls):
        from hal.runtime.codec import DecodeError, decode

        out, clock = self.latencies[name], time.time

        def cb(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes(), cls)
            except DecodeError:
                self.bad += 1
                return
            out.append(clock() - msg.stamp)

        return cb

    def _bare(self, name: str):
        out, clock, unpack = self.latencies[name], time.time, _STAMP.unpack_from

        def cb(sample) -> None:
            out.append(clock() - unpack(sample.payload.to_bytes())[0])

        return cb

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _target_image(robot: str = "ur5e") -> tuple[np.ndarray, Path]:
    """A 640x480 image of the target at the demo's goal pose, and the desired-features file."""
    from sim.experiments.demo import teach_goal
    from sim.experiments.scenario import UR5E_GOAL
    from vision.synthetic import render_discs

    tmp = Path(tempfile.mkdtemp(prefix="vservo-bench-"))
    desired, _mode = teach_goal(np.array(UR5E_GOAL), "analytic", tmp)
    image = render_discs(desired.uv, 7.0, (640, 480))
    return image, tmp / "desired.json"


def measure_hops(quick: bool) -> dict:
    import zenoh

    from hal.runtime.config import make_config
    from hal.runtime.processes import free_tcp_port

    keys = Keys("benchhop")
    count = 300 if quick else 2000
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    helper = __import__("subprocess").Popen(
        [sys.executable, "-m", "hal.tools.bench.zenoh", "publish", "--listen", endpoint, "--robot", keys.robot, "--count", str(count)]
    )
    try:
        with zenoh.open(make_config(connect=[endpoint])) as session:
            receiver = _HopReceiver(session, keys)
            helper.wait(timeout=count / 100 + 60)
            time.sleep(0.2)
            receiver.close()
    finally:
        if helper.poll() is None:
            helper.kill()
    out = {}
    for name, lat in receiver.latencies.items():
        # the first ones ride on a transport still warming up
        out[name] = {**timing_summary(np.array(lat[20:])), "lost": count - len(lat)}
    out["undecodable"] = receiver.bad
    return out


def _wall(items):
    """Watcher gives monotonic receive times; message stamps are wall-clock: convert."""
    offset = time.time() - time.monotonic()
    return [(rx + offset, m) for rx, m in items]


def measure_image_to_command(quick: bool, feature_sync: bool = True) -> dict:
    import zenoh

    from hal.messages import ArmRequest, HalStatus, ImageMsg, JointStateMsg
    from hal.runtime.config import make_config
    from hal.runtime.health import now_stamp
    from hal.runtime.node import LoopClock
    from hal.runtime.processes import Program, Watcher, free_tcp_port

    keys = Keys("benchimg")
    image, desired = _target_image()
    log_dir = desired.parent
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    duration = 6.0 if quick else 20.0
    q_goal = np.array([-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
    with zenoh.open(make_config(listen=[endpoint])) as session:
        armed_for = [""]

        def on_arm(sample) -> None:
            from hal.runtime.codec import DecodeError, decode

            try:
                armed_for[0] = decode(sample.payload.to_bytes(), ArmRequest).controller_id
            except DecodeError:
                pass

        arm_sub = session.declare_subscriber(keys.arm_request, on_arm)
        w = Watcher(session, [keys.command, keys.features])
        common = ["--robot", keys.robot, "--connect", endpoint]
        programs = [
            Program("vision", ["vision", "--desired", str(desired), *common], log_dir),
            Program("controller", ["controller", "--desired", str(desired), "--request-arm", *common, *([] if feature_sync else ["--no-feature-sync"])], log_dir),
        ]
        kw = dict(congestion_control=zenoh.CongestionControl.DROP, express=True)
        state_pub = session.declare_publisher(keys.joint_state, **kw)
        status_pub = session.declare_publisher(keys.hal_status, **kw)
        image_pub = session.declare_publisher(keys.image, **kw)
        clock = LoopClock(100.0, "bench-hal")
        camera_stop = threading.Event()

        def camera() -> None:  # a 30 Hz camera on its own clock, as a real one is
            cam_clock = LoopClock(30.0, "bench-camera")
            k = 0
            while not camera_stop.is_set():
                k += 1
                image_pub.put(ImageMsg.from_array(k, now_stamp(), image).encode())
                cam_clock.sleep()

        camera_thread = threading.Thread(target=camera, daemon=True)
        camera_thread.start()
        t_end = None
        i = 0
        t_measure = None
        try:
            start_deadline = time.monotonic() + 60
            while True:
                now = time.monotonic()
                if t_end is None and armed_for[0] and w.latest(keys.command) is not None:
                    t_measure = now + 1.0  # warm-up
                    t_end = t_measure + duration
                if t_end is not None and now > t_end:
                    break
                if t_end is None and now > start_deadline:
                    raise RuntimeError("controller did not start: " + programs[1].log_tail())
                i += 1
                state_pub.put(JointStateMsg(i, now_stamp(), q_goal, np.zeros(6)).encode())
                if i % 10 == 0:
                    gate = "armed" if armed_for[0] else "disarmed"
                    status_pub.put(HalStatus(i, now_stamp(), gate, "active", armed_for[0], "", 0, 1 if armed_for[0] else 0).encode())
                clock.sleep()
        finally:
            camera_stop.set()
            camera_thread.join(2.0)
            for p in programs:
                p.stop()
            w.close()
            arm_sub.undeclare()
    cmds = [(rx, m) for rx, m in _wall(w.since(keys.command, t_measure or 0)) if m.source_stamp > 0]
    feats = [(rx, m) for rx, m in _wall(w.since(keys.features, t_measure or 0)) if m.valid]
    # each image's first command only (later cycles reuse the same features)
    first: dict[float, float] = {}
    for rx, m in cmds:
        first.setdefault(m.source_stamp, rx - m.source_stamp)
    e2e = np.array(list(first.values()))
    feat_lat = np.array([rx - m.image_stamp for rx, m in feats])
    out = {
        "image_to_command": timing_summary(e2e),
        "features_hop": timing_summary(feat_lat),
        "images": len(first),
    }
    out["controller_cycle_wait_median_us"] = out["image_to_command"]["median_us"] - out["features_hop"]["median_us"]
    return out


def run(quick: bool = False) -> dict:
    hops = measure_hops(quick)
    img = measure_image_to_command(quick, feature_sync=True)
    img_clocked = measure_image_to_command(quick, feature_sync=False)
    ratio = {name: hops[name]["median_us"] / hops[f"bare_{name}"]["median_us"] for name in ("joint_state", "command")}
    return {
        "hop_joint_state": hops["joint_state"],
        "hop_command": hops["command"],
        "bare_joint_state": hops["bare_joint_state"],
        "bare_command": hops["bare_command"],
        "undecodable": hops["undecodable"],
        "image_pipeline": img,
        "image_pipeline_control_clock_only": img_clocked,
        "ratios": {
            "hop_over_bare": max(ratio.values()),
            "hop_joint_state_over_bare": ratio["joint_state"],
            "hop_command_over_bare": ratio["command"],
            "image_to_command_clock_only_over_sync": img_clocked["image_to_command"]["median_us"] / img["image_to_command"]["median_us"],
        },
        "targets": {
            "hop_joint_state": 500.0,
            "hop_command": 500.0,
            "ratios.hop_over_bare": 1.5,
            "image_pipeline.image_to_command": 5000.0,
        },
    }


if __name__ == "__main__":  # helper process of measure_hops
    if len(sys.argv) > 1 and sys.argv[1] == "publish":
        sys.exit(_publisher_main(sys.argv[2:]))
    print(json.dumps(run(quick="--quick" in sys.argv), indent=2))
