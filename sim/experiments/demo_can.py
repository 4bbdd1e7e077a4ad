"""``vservo demo --backend can``: the CAN chain's start-up, hardware-in-the-loop style.

Every piece in its own process: ``vservo can-bus`` (the shared virtual bus, python-can's
``remote`` interface), then ``vservo emulate-arm --camera ...`` (the emulated drives of
``--can-protocol`` on the MuJoCo joints at the start pose; this process owns the simulated
world, so it publishes the eye-in-hand camera over Zenoh), each waited for until its log says
it is ready, so that the HAL's bring-up finds the drives; then :func:`can_hal_argv`, the
command line of ``vservo hal --backend can --can-interface remote`` (the CAN driver at
``--can-rate``) that drives them. The demo's sim chain (:mod:`sim.experiments.demo_programs`)
starts vision and the controller after it either way.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse

    from sim.experiments.demo import Interrupts

#: how long a CAN-mode program may take to come up (a loaded 2-core machine, MuJoCo import) [s]
CAN_STARTUP_TIMEOUT_S = 60.0


class DemoStartupError(RuntimeError):
    """A program of the demo did not come up: ``program`` (its name), ``reason``, ``log_tail``."""

    def __init__(self, program: str, reason: str, log_tail: str) -> None:
        self.program, self.reason, self.log_tail = program, reason, log_tail
        super().__init__(f"{program}: {reason}")


def wait_for_log_line(program, prefix: str, timeout_s: float, stop: Interrupts) -> str | None:
    """The first line of ``program``'s log that starts with ``prefix``; None if ``stop`` was
    set first; :class:`DemoStartupError` if the program exits or ``timeout_s`` [s] passes."""
    deadline = time.monotonic() + timeout_s
    while not stop:
        try:
            text = program.log_path.read_text(errors="replace")
        except OSError:
            text = ""
        for line in text.splitlines():
            if line.startswith(prefix):
                return line
        if not program.alive():
            raise DemoStartupError(program.name, f"exited with code {program.proc.returncode} before it was ready", program.log_tail(15))
        if time.monotonic() > deadline:
            raise DemoStartupError(program.name, f"not ready within {timeout_s:.0f} s (no {prefix!r} line)", program.log_tail(15))
        stop.event.wait(0.1)
    return None


def start_can_chain(args: argparse.Namespace, run_dir: Path, camera_mode: str, q_start, hal_endpoint: str, common: list, tls: list,
                    env: dict, programs: list, stop: Interrupts, say, scene_args: list = ()) -> str | None:
    """Start ``vservo can-bus`` and ``vservo emulate-arm`` (appended to ``programs``; the
    drives on MuJoCo joints at ``q_start``, publishing the camera over Zenoh to the HAL's
    endpoint; ``scene_args`` its ``--scene``), each waited for until ready; the bus's URL,
    None when ``stop`` was set meanwhile."""
    from hal.runtime.processes import Program, free_tcp_port

    port = args.can_port or free_tcp_port()
    bus = Program("can-bus", ["can-bus", "--host", "127.0.0.1", "--port", str(port)], run_dir)
    programs.append(bus)
    if wait_for_log_line(bus, "# vservo can-bus:", CAN_STARTUP_TIMEOUT_S, stop) is None:
        return None
    bus_url = f"ws://127.0.0.1:{port}/"
    emulator = Program("emulate-arm", [
        "emulate-arm", "--can-protocol", args.can_protocol, "--can-interface", "remote", "--can-channel", bus_url,
        "--rate", str(args.can_rate), "--q-start", *map(str, q_start), *scene_args, "--status", "5",
        "--camera", camera_mode, "--connect", hal_endpoint, *common, *tls,
    ], run_dir, env)  # fmt: skip
    programs.append(emulator)
    if wait_for_log_line(emulator, "# emulated", CAN_STARTUP_TIMEOUT_S, stop) is None:
        return None
    say(f"CAN: {args.can_protocol} drives emulated on {bus_url} ({camera_mode} camera from the emulator), driver at {args.can_rate:g} Hz")
    return bus_url


def can_hal_argv(args: argparse.Namespace, bus_url: str, hal_endpoint: str, extra: list) -> list[str]:
    """The command line of ``vservo hal --backend can`` on the bus at ``bus_url``: the CAN
    driver at ``--can-rate``, the HAL's loop at ``--rate``, listening on ``hal_endpoint``;
    ``extra`` its robot name and TLS arguments."""
    return ["hal", "--backend", "can", "--can-protocol", args.can_protocol, "--can-interface", "remote", "--can-channel", bus_url,
            "--can-rate", str(args.can_rate), "--rate", str(args.rate), "--listen", hal_endpoint, *extra]  # fmt: skip


def can_description(args: argparse.Namespace, bus_url: str) -> str:
    """The CAN chain in one line, for the recording's metadata: protocol, rate, bus."""
    return f"{args.can_protocol} at {args.can_rate:g} Hz on {bus_url}"
