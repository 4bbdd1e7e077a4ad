"""Command-line values and errors shared by every vservo program.

- argparse ``type=`` checkers (:func:`positive_float`, :func:`rate_hz`, :func:`finite_float`,
  :func:`float_between`, :func:`image_size`, :func:`port_number`): a bad value is an
  argparse error, i.e. one ``error:`` line (:func:`one_line_errors`) and exit status 2,
  before anything starts;
- :class:`UsageError` (exit 2) and :class:`ProgramError` (exit 1): what a program raises
  for a mistake it finds later (a file that does not exist, a value that does not fit the
  robot), with the data that explains it;
- :func:`guarded`: runs a program's body so that every error ends as one line on stderr
  and an exit status (2 usage, 1 runtime), never a traceback (``-v`` shows it too).
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import traceback
from collections.abc import Callable

from hal.runtime.errors import RuntimeFault

#: exit status of a command-line mistake (argparse's)
EXIT_USAGE = 2
#: exit status of a runtime failure
EXIT_RUNTIME = 1
#: the highest loop rate a program accepts [Hz]
MAX_RATE_HZ = 10_000.0


class UsageError(RuntimeFault):
    """A command-line value that cannot work: ``option`` (e.g. ``--q-start``), ``reason``. Exit 2."""

    def __init__(self, option: str, reason: str) -> None:
        self.option = option
        self.reason = reason
        super().__init__(f"{option}: {reason}" if option else reason)


class ProgramError(RuntimeFault):
    """A program cannot run (a missing file, a peer that refused...): ``reason``. Exit 1."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


def finite_float(text: str) -> float:
    """A finite float (argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def existing_scene(text: str) -> str:
    """The path of an existing MJCF scene file (argparse type), absolute."""
    from pathlib import Path

    path = Path(text).expanduser()
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is not a file")
    return str(path.resolve())


def positive_float(text: str) -> float:
    """A finite float > 0 (argparse type), e.g. a timeout [s] or a gain [1/s]."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def nonnegative_float(text: str) -> float:
    """A finite float >= 0 (argparse type)."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def rate_hz(text: str) -> float:
    """A loop rate in (0, :data:`MAX_RATE_HZ`] Hz (argparse type)."""
    value = positive_float(text)
    if value > MAX_RATE_HZ:
        raise argparse.ArgumentTypeError(f"{text!r} Hz is above {MAX_RATE_HZ:g} Hz")
    return value


def rate_or_zero_hz(text: str) -> float:
    """0 (as fast as possible) or a rate in (0, :data:`MAX_RATE_HZ`] Hz (argparse type)."""
    value = finite_float(text)
    if value == 0:
        return 0.0
    return rate_hz(text)


def float_between(low: float, high: float) -> Callable[[str], float]:
    """An argparse type: a float strictly between ``low`` and ``high``, e.g. a field of
    view in (0, 180) deg."""

    def parse(text: str) -> float:
        value = finite_float(text)
        if not low < value < high:
            raise argparse.ArgumentTypeError(f"{text!r} is not in ({low:g}, {high:g})")
        return value

    return parse


def image_size(text: str) -> str:
    """An image size ``WIDTHxHEIGHT`` [px], both integers > 0 (argparse type); returns it
    as ``"<width>x<height>"``."""
    width, sep, height = text.lower().partition("x")
    try:
        w, h = int(width), int(height)
    except ValueError:
        w = h = 0
    if not sep or w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT in pixels (e.g. 640x480)")
    return f"{w}x{h}"


def port_number(text: str) -> int:
    """A TCP port 0..65535 (argparse type; 0: a free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not in 0..65535")
    return value


def one_line_errors(parser: argparse.ArgumentParser) -> None:
    """Make ``parser`` report a mistake in one line, ``vservo X: error: ... (see --help)``,
    with exit status 2, instead of argparse's usage block followed by the error."""

    def error(message: str):
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: {message} (see {parser.prog} --help)\n")

    parser.error = error  # type: ignore[method-assign]


#: a niceness that puts the control loop (HAL, camera, vision, controller) before background
#: work, for ``--nice`` (opt-in: it also puts the loop before simulated peers such as
#: ``vservo emulate-arm``, whose deadlines then slip)
CONTROL_NICE = -10


def niceness(text: str) -> int:
    """A Unix niceness -20..19 (argparse type)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not -20 <= value <= 19:
        raise argparse.ArgumentTypeError(f"{text!r} is not in -20..19")
    return value


def add_priority_argument(parser: argparse.ArgumentParser, default: int = 0) -> None:
    """``--nice N``: the CPU priority the program asks for at start."""
    parser.add_argument("--nice", type=niceness, default=default, metavar="N",
                        help=f"ask for this niceness at start (-20..19, e.g. {CONTROL_NICE}: the control loop before background work, "
                             "where the system allows it: root or CAP_SYS_NICE; default 0: the inherited one)")  # fmt: skip


def apply_priority(nice: int, log: logging.Logger) -> int:
    """Set this process's niceness to ``nice`` if it is lower than the current one and the
    system allows it; returns the niceness in force. Never fails: without the right, the
    program runs at its inherited priority and says so (INFO)."""
    import os

    current = os.getpriority(os.PRIO_PROCESS, 0)
    if nice >= current:
        return current
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except OSError as exc:
        log.info("running at niceness %d: cannot raise the priority to %d (%s)", current, nice, exc.strerror or exc)
        return current
    log.debug("niceness %d (was %d)", nice, current)
    return nice


def exit_status(exc: BaseException) -> int:
    """2 for a usage mistake (:class:`UsageError`, a ``usage`` configuration error), else 1."""
    if isinstance(exc, UsageError) or getattr(exc, "usage", False) is True:
        return EXIT_USAGE
    return EXIT_RUNTIME


def guarded(program: str, body: Callable[[], int], *, verbose: bool = False, log: logging.Logger | None = None) -> int:
    """Run ``body()`` and return its exit status; any exception becomes one line
    ``vservo <program>: <message>`` on stderr and status 2 or 1 (:func:`exit_status`). A
    KeyboardInterrupt returns 130. With ``verbose`` the traceback follows the line."""
    try:
        return int(body() or 0)
    except KeyboardInterrupt:
        return 130
    except SystemExit:
        raise
    except Exception as exc:  # noqa: BLE001 - the one place that turns errors into exit codes
        known = isinstance(exc, (RuntimeFault, OSError, ValueError, KeyError, LookupError))
        text = str(exc) or type(exc).__name__
        if not known:
            text = f"{type(exc).__name__}: {text}"
        text = " ".join(text.split())  # one line
        print(f"vservo {program}: {text}", file=sys.stderr, flush=True)
        if verbose:
            traceback.print_exc()
        elif log is not None:
            log.debug("traceback", exc_info=True)
        return exit_status(exc)
