"""The ``vservo`` command line: one console command, one subcommand per program.

Each subcommand lives in the package it belongs to and is imported only when it
runs, so that ``vservo --version`` or ``vservo status`` stay fast and a broken
optional piece cannot break the others.  A subcommand module exposes
``add_arguments(parser)`` and ``run(args) -> int`` (the exit code).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from hal import __version__

#: name -> (module implementing add_arguments/run, one-line help).  A subcommand
#: is listed here only once its module exists and works end to end.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "doctor": ("hal.tools.doctor", "check this machine: Python, dependencies, offscreen rendering, Zenoh on loopback"),
    "bench": ("hal.tools.bench", "run the benchmarks (all, or one group) and print or write a JSON report"),
    "emulate-arm": ("sim.can_emulator.cli", "an emulated CAN arm (CiA 402 drives or AgileX PiPER) on MuJoCo physics"),
    "can-bus": ("hal.can.virtual_bus", "a virtual CAN bus shared by processes on loopback (or machines), without vcan: python-can's remote interface"),
    "can-monitor": ("hal.can.monitor", "decode a CAN arm's traffic live: states, commands, feedback, faults"),
    "hal": ("hal.node", "the program that owns the arm (sim or CAN backend): joint state, commands, watchdogs"),
    "status": ("hal.tools.status", "list the live vservo programs (Zenoh liveliness), their rates and last errors"),
    "router": ("hal.runtime.router", "a Zenoh router (zenoh-python in router mode) with the project's configuration, for a star topology; zenohd is the alternative"),
    "certs": ("hal.runtime.certs", "generate a CA and per-program certificates for TLS and access control"),
    "camera": ("hal.camera_node", "a camera (OpenCV VideoCapture) or a folder of images -> image messages over Zenoh"),
    "vision": ("vision.node", "camera images (or simulated dot pixels) -> visual feature sets, over Zenoh"),
    "calibrate": ("hal.tools.calibrate", "measure a new cell's camera: intrinsics from a board, the hand-eye transform (camera mount), board images to print"),
    "teach": ("vision.teach", "record the servoing goal (desired features JSON) from an image or a desired pose"),
    "demo": ("sim.experiments.demo", "the whole method as separate programs over Zenoh on loopback, to convergence; writes a run directory"),
    "viz": ("sim.experiments.viz", "the live view: a robot's messages on a Foxglove WebSocket (camera, dots, stack, joints, errors, criteria, logs)"),
    "replay": ("sim.experiments.replay", "read a recording back (a run directory's messages.mcap): channels, --check, --topic, --serve to Foxglove"),
    "controller": ("controller.node", "feature sets + joint state -> smoothed joint velocity commands (stack controller)"),
    "reproduce": ("sim.experiments.reproduce_cli", "the paper's experiment on the simulator: four controllers on the gantry and the UR5e, table + figures"),
}


def build_parser() -> argparse.ArgumentParser:
    from hal.runtime.cli_args import one_line_errors

    parser = argparse.ArgumentParser(
        prog="vservo",
        description="Visual servoing of a six-axis arm with a stack of tasks, over Zenoh.",
    )
    one_line_errors(parser)
    parser.add_argument("--version", action="version", version=f"vservo {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, add_help=False)  # -h: second pass
        p.set_defaults(_module=module_name)
        # add_arguments is imported lazily: only the chosen subcommand's module
        # is needed to parse its options.
        p.set_defaults(_needs_arguments=True)
    return parser


#: exit status after Ctrl-C (SIGINT) interrupted a command: the shell's 128 + 2
EXIT_INTERRUPTED = 130


def _stop_on_sigint() -> None:
    """SIGINT stops every vservo program, whoever started it: a command started in the
    background of a non-interactive shell inherits SIGINT ignored (POSIX), and Python then
    keeps it ignored, so that ``vservo can-bus &`` in a script, or the CAN demo's children,
    would outlive the Ctrl-C (or the demo's SIGINT) that stops the rest.  Restores Python's
    handler (KeyboardInterrupt) when SIGINT is ignored; from another thread, nothing."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one subcommand; its exit status. Whatever goes wrong ends as one line on stderr:
    argparse's errors (status 2), an error that escapes a program (1, by
    :func:`hal.runtime.cli_args.guarded`), Ctrl-C at any point, even while the program's
    modules load (130), a reader that closed the pipe (``vservo replay ... | head``)."""
    _stop_on_sigint()
    try:
        return _main(list(sys.argv[1:] if argv is None else argv))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of stdout went away: say nothing more (Python would complain at exit)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1


def _main(argv: list[str]) -> int:
    from hal.runtime.cli_args import guarded, one_line_errors

    parser = build_parser()
    # First pass: find the subcommand without parsing its own options.
    known, _ = parser.parse_known_args(argv)
    if known.command is None:
        if argv:  # options but no command, e.g. `vservo --fast`
            parser.error(f"unrecognized arguments: {' '.join(argv)}; give a COMMAND first")
        parser.print_help()
        print("vservo: error: give a COMMAND (see vservo --help)", file=sys.stderr)
        return 2
    module_name, help_text = SUBCOMMANDS[known.command]
    module = importlib.import_module(module_name)
    sub_parser = argparse.ArgumentParser(prog=f"vservo {known.command}", description=help_text)
    one_line_errors(sub_parser)
    module.add_arguments(sub_parser)
    args = sub_parser.parse_args(argv[argv.index(known.command) + 1 :])
    return guarded(known.command, lambda: module.run(args))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
