"""Helpers of the ``netns`` test layer (tests/test_netns.py): three machines as Linux
network namespaces, a delaying TCP relay (this kernel has no netem), and a recorder that
runs inside a namespace and writes what it sees to a JSON-lines file.

Run as a script inside a namespace (``ip netns exec NS python tests/netns_helpers.py ...``):

- ``relay LISTEN_HOST:PORT TARGET_HOST:PORT DELAY_MS JITTER_MS``: forwards TCP both ways,
  every chunk delivered DELAY ± JITTER ms after it was read (uniform), in order;
- ``record OUT.jsonl ENDPOINT ROBOT [TLS_DIR]``: a Zenoh session connected to ENDPOINT
  that writes each joint state, HAL status and controller status it receives as one line
  ``{"t": monotonic [s], "key": ..., ...}`` (CLOCK_MONOTONIC is the same in every namespace).
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path


def netns_available() -> tuple[bool, str]:
    """(True, "") when this process may create network namespaces, veths and bridges."""
    if os.geteuid() != 0:
        return False, "needs root (ip netns)"
    if shutil.which("ip") is None:
        return False, "no `ip` command (iproute2)"
    name = f"vsprobe{os.getpid() % 100000}"
    try:
        subprocess.run(["ip", "netns", "add", name], check=True, capture_output=True, timeout=10)
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
        return False, f"`ip netns add` does not work here: {getattr(exc, 'stderr', b'') or exc}"
    try:
        out = subprocess.run(["ip", "netns", "exec", name, "ip", "link", "add", "vsprobe", "type", "veth", "peer", "name", "vsprobe1"], capture_output=True, timeout=10)
        if out.returncode != 0:
            return False, f"veth pairs cannot be made: {out.stderr.decode(errors='replace').strip()}"
    finally:
        subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
    return True, ""


def sh(*args: str) -> None:
    """Run ``ip ...`` (or another command); raise with its stderr on failure."""
    out = subprocess.run(list(args), capture_output=True, text=True, timeout=20)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {out.stderr.strip()}")


class Topology:
    """Namespaces ``hal``, ``vision``, ``controller`` (10.213.N.1/.2/.3) on a bridge in a
    fourth namespace ``net`` (10.213.N.254, where a router can run). Every name and
    address exists only inside these namespaces; :meth:`close` deletes them."""

    HOSTS = {"hal": 1, "vision": 2, "controller": 3}

    def __init__(self, tag: str, subnet: int) -> None:
        self.tag = tag
        self.subnet = subnet
        self.ns = {name: f"vs{tag}{name[:3]}" for name in (*self.HOSTS, "net")}
        self.veth = {name: f"v{tag}{name[:3]}" for name in self.HOSTS}  # in the host's namespace
        self.port = {name: f"p{tag}{name[:3]}" for name in self.HOSTS}  # its bridge port, in "net"
        self.created: list[str] = []
        try:
            for ns in self.ns.values():
                sh("ip", "netns", "add", ns)
                self.created.append(ns)
                sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
            net = self.ns["net"]
            sh("ip", "netns", "exec", net, "ip", "link", "add", "br0", "type", "bridge")
            sh("ip", "netns", "exec", net, "ip", "addr", "add", f"{self.addr('net')}/24", "dev", "br0")
            sh("ip", "netns", "exec", net, "ip", "link", "set", "br0", "up")
            for name in self.HOSTS:
                ns = self.ns[name]
                sh("ip", "netns", "exec", net, "ip", "link", "add", self.port[name], "type", "veth", "peer", "name", self.veth[name], "netns", ns)
                sh("ip", "netns", "exec", net, "ip", "link", "set", self.port[name], "master", "br0")
                sh("ip", "netns", "exec", net, "ip", "link", "set", self.port[name], "up")
                sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{self.addr(name)}/24", "dev", self.veth[name])
                sh("ip", "netns", "exec", ns, "ip", "link", "set", self.veth[name], "up")
        except BaseException:
            self.close()
            raise

    def addr(self, name: str) -> str:
        return f"10.213.{self.subnet}.{254 if name == 'net' else self.HOSTS[name]}"

    def prefix(self, name: str) -> list[str]:
        return ["ip", "netns", "exec", self.ns[name]]

    def link(self, name: str, up: bool) -> None:
        """Cut (``up=False``) or heal the link of host ``name`` (its own veth)."""
        sh(*self.prefix(name), "ip", "link", "set", self.veth[name], "up" if up else "down")

    def close(self) -> None:
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
        self.created.clear()


# ------------------------------------------------------------------------------ scripts
def relay(listen: str, target: str, delay_ms: float, jitter_ms: float) -> None:
    """TCP relay LISTEN -> TARGET, each chunk delayed by DELAY ± JITTER ms, in order."""
    import asyncio

    lhost, lport = listen.rsplit(":", 1)
    thost, tport = target.rsplit(":", 1)
    rng = random.Random(13)

    async def pipe(reader, writer):
        queue: asyncio.Queue = asyncio.Queue()

        async def sender():
            while True:
                due, data = await queue.get()
                if data is None:
                    break
                pause = due - time.monotonic()
                if pause > 0:
                    await asyncio.sleep(pause)
                writer.write(data)
                await writer.drain()
            writer.close()

        task = asyncio.create_task(sender())
        last_due = 0.0
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                due = max(last_due, time.monotonic() + (delay_ms + rng.uniform(-jitter_ms, jitter_ms)) / 1e3)
                last_due = due
                await queue.put((due, data))
        except (ConnectionError, OSError):
            pass
        await queue.put((0.0, None))
        try:
            await task
        except (ConnectionError, OSError):
            pass

    async def handle(reader, writer):
        try:
            treader, twriter = await asyncio.open_connection(thost, int(tport))
        except OSError:
            writer.close()
            return
        await asyncio.gather(pipe(reader, twriter), pipe(treader, writer))

    async def main():
        server = await asyncio.start_server(handle, lhost, int(lport))
        print(f"relay {listen} -> {target} delay {delay_ms} ± {jitter_ms} ms", flush=True)
        async with server:
            await server.serve_forever()

    asyncio.run(main())


def record(out: str, endpoint: str, robot: str, tls_dir: str | None = None) -> None:
    """Write joint states, HAL and controller statuses seen through ``endpoint`` to ``out``."""
    import signal
    import threading

    import zenoh

    import controller.messages  # noqa: F401 - registers ControllerStatus
    import hal.messages  # noqa: F401
    from hal.runtime.codec import DecodeError, decode
    from hal.runtime.config import make_config
    from hal.runtime.keys import Keys

    keys = Keys(robot)
    if tls_dir:
        from hal.runtime.access import tls_settings

        conf = make_config(connect=[endpoint], listen=[])
        for k, v in tls_settings(Path(tls_dir), "monitor", keys_robot=robot).items():
            conf.insert_json5(k, json.dumps(v))
    else:
        conf = make_config(connect=[endpoint], listen=[])
    conf.insert_json5("listen/endpoints", "[]")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    lock = threading.Lock()
    f = open(out, "a", buffering=1)

    def cb(sample):
        t = time.monotonic()
        try:
            msg = decode(sample.payload.to_bytes())
        except DecodeError:
            return
        key = str(sample.key_expr)
        if key == keys.joint_state:
            row = {"t": t, "key": "state", "q": msg.positions.tolist(), "v": msg.velocities.tolist()}
        elif key == keys.hal_status:
            row = {"t": t, "key": "hal", "gate": msg.gate, "owner": msg.controller_id, "stop": msg.stop_reason, "last_stop": msg.last_stop,
                   "resumes": msg.resumes, "arms": msg.arm_count, "latched": msg.latched}  # fmt: skip
        elif key == keys.controller_status:
            row = {"t": t, "key": "ctl", "mode": msg.mode, "err": msg.feature_error, "reason": msg.reason, "stack": list(msg.stack)}
        else:
            return
        with lock:
            f.write(json.dumps(row) + "\n")

    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(k, cb) for k in (keys.joint_state, keys.hal_status, keys.controller_status)]
        print("recording", flush=True)
        while not stop.wait(0.1):
            pass
        for s in subs:
            s.undeclare()
    f.close()


def read_rows(path: Path) -> list[dict]:
    rows = []
    try:
        text = path.read_text()
    except OSError:
        return rows
    for line in text.splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line being written
    return rows


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    cmd, *rest = sys.argv[1:]
    if cmd == "relay":
        relay(rest[0], rest[1], float(rest[2]), float(rest[3]))
    elif cmd == "record":
        record(*rest)
    else:
        raise SystemExit(f"unknown helper {cmd!r}")
