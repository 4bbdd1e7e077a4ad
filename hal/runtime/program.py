"""The one start-up of the Zenoh programs (``vservo hal``, ``camera``, ``vision``, ``controller``).

Every program has the same shape: its own options beside the common ones
(:func:`add_program_arguments`: ``--verbose``, ``--nice``, the Zenoh options), then
:func:`run_program`, which turns any error into one line and an exit status
(:func:`hal.runtime.cli_args.guarded`), sets up the logging and the CPU priority, reads the
Zenoh configuration and the robot's keys, and calls the program's body with a
:class:`ProgramStart`; the body opens its runtime with :meth:`ProgramStart.runtime` (SIGINT /
SIGTERM set its stop flag) and steps its transport-free core (``<package>/logic.py``).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from hal.runtime.cli_args import add_priority_argument, apply_priority, guarded
from hal.runtime.config import add_zenoh_arguments, config_from_args
from hal.runtime.keys import Keys
from hal.runtime.node import NodeRuntime, setup_logging


def add_program_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every program takes after its own: ``--verbose``, ``--nice`` and the Zenoh
    options (``--robot``, endpoints, TLS, shared memory)."""
    parser.add_argument("--verbose", "-v", action="store_true")
    add_priority_argument(parser)
    add_zenoh_arguments(parser)


@dataclass(frozen=True)
class ProgramStart:
    """What a program's body starts from: its name, its parsed options, its logger, its
    robot's keys and its Zenoh configuration."""

    name: str
    args: argparse.Namespace
    log: logging.Logger
    keys: Keys
    conf: zenoh.Config

    def runtime(self, **options) -> NodeRuntime:
        """The program's :class:`NodeRuntime` (``options``: its keyword arguments), its stop
        flag set by SIGINT and SIGTERM (from the main thread; a program run in a test's
        thread is stopped through the flag)."""
        node = NodeRuntime(self.name, self.keys, self.conf, **options)
        node.stop.install()
        return node

    def on_signal(self, signum: signal.Signals, action: Callable[[], None]) -> None:
        """Call ``action()`` when the process receives ``signum`` (e.g. SIGUSR1), where
        signals can be handled: from the main thread."""
        if threading.current_thread() is threading.main_thread():
            signal.signal(signum, lambda *_: action())


def run_program(name: str, args: argparse.Namespace, log: logging.Logger, body: Callable[[ProgramStart], int]) -> int:
    """Start the program ``name`` and run ``body``: the exit status of ``body(start)``, or of
    the error it raised (one line on stderr: :func:`hal.runtime.cli_args.guarded`).  Before
    the body: the logging (``--verbose``), the priority (``--nice``), the robot's keys and the
    Zenoh configuration (a bad one is a usage error, exit 2, before anything starts)."""

    def start() -> int:
        setup_logging(args.verbose)
        apply_priority(args.nice, log)
        return body(ProgramStart(name, args, log, Keys(args.robot), config_from_args(args, name)))

    return guarded(name, start, verbose=args.verbose, log=log)
