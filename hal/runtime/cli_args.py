"""Command-line values and errors shared by every vservo program.

- argparse ``type=`` checkers (:func:`positive_float`, :func:`rate_hz`, :func:`finite_float`,
  :func:`float_between`, :func:`image_size`, :func:`port_number`): a bad value is an
  argparse error, i.e. one ``error:`` line (:func:`one_line_errors`) and exit status 2,
  before anything starts;
- :class:`UsageError` (exit 2) and :class:`ProgramError` (exit 1): what a program raises
  for a mistake it finds later (a file that does not exist, a value that does not fit the
  robot), with the data that explains it;
- :func:`guarded`: runs a program's body so that every error ends as one line on stderr
  and an exit status (2 usage, 1 runtime), never a traceback (``-v`` shows it too);
- the checks at the edge of a program, before it starts anything or writes anything
  (:class:`ProgramError`, exit 1): :func:`input_file` (an existing regular file: never a
  folder, a FIFO that would block the read, a device), :func:`output_file` and
  :func:`output_folder` (its folder must exist: a program creates only what it was asked
  for, never the missing folders above), :func:`check_port_free` (a TCP port another
  program holds);
- :func:`add_deprecated_alias`: an old spelling of a renamed option, which still works for
  one release and says so on stderr (docs/cli.md lists the names).
"""

from __future__ import annotations

import argparse
import difflib
import logging
import math
import os
import re
import socket
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

from hal.files import file_problem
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


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _sign_checked(parse: Callable[[str], float], name: str, *, zero: bool, doc: str) -> Callable[[str], float]:
    """An argparse type named ``name``: ``parse(text)`` if it is > 0 (or >= 0 with ``zero``),
    else argparse's error naming the text."""

    def check(text: str):
        value = parse(text)
        if value < 0 or (value == 0 and not zero):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'>=' if zero else '>'} 0")
        return value

    check.__name__ = check.__qualname__ = name
    check.__doc__ = doc
    return check


positive_float = _sign_checked(finite_float, "positive_float", zero=False, doc="A finite float > 0 (argparse type), e.g. a timeout [s] or a gain [1/s].")
nonnegative_float = _sign_checked(finite_float, "nonnegative_float", zero=True, doc="A finite float >= 0 (argparse type).")
positive_int = _sign_checked(_integer, "positive_int", zero=False, doc="An integer > 0 (argparse type), e.g. a count.")
nonnegative_int = _sign_checked(_integer, "nonnegative_int", zero=True, doc="An integer >= 0 (argparse type).")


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


def one_of(kind: str, names: Callable[[], Sequence[str]]) -> Callable[[str], str]:
    """An argparse type: a name among ``names()`` (read when a value comes: a registry's
    built-in and plug-in names), e.g. an arm backend; the error lists them and says which
    one was probably meant."""

    def parse(text: str) -> str:
        known = list(names())
        if text in known:
            return text
        close = difflib.get_close_matches(text, known, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise argparse.ArgumentTypeError(f"unknown {kind} {text!r}{hint}; known: {', '.join(known)}")

    return parse


def key_value(text: str) -> str:
    """``KEY=VALUE`` with a non-empty key (argparse type), returned as given."""
    key, sep, _value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE")
    return text


_HOST_LABEL = re.compile(r"^(?!-)[A-Za-z0-9-]{1,63}(?<!-)$")


def host_problem(host: str) -> str:
    """Why ``host`` is neither an IP address nor a DNS host name ("" when it is one): an
    empty name, spaces, ``256.1.1.1``, ``robot_1..lan``."""
    import ipaddress

    if not host:
        return "an empty host name"
    bare = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        ipaddress.ip_address(bare)
        return ""
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", bare):
        return f"{host!r} is not an IPv4 address (four numbers 0..255)"
    if ":" in bare:
        return f"{host!r} is not an IPv6 address"
    labels = bare.rstrip(".").split(".")
    if len(bare) > 253 or not all(_HOST_LABEL.match(label) for label in labels):
        return f"{host!r} is not a host name (letters, digits and '-' between dots) nor an IP address"
    return ""


def host_name(text: str) -> str:
    """An IP address or a DNS host name (argparse type)."""
    problem = host_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


# ------------------------------------------------------------------ checks at the edge
def input_file(path: str | Path, what: str) -> Path:
    """``path`` if it is an existing, readable regular file; else :class:`ProgramError`
    ``"<what> <path>: <why>"`` (:func:`file_problem`)."""
    problem = file_problem(path)
    if problem:
        raise ProgramError(f"{what} {path}: {problem}")
    return Path(path)


def _folder_of(path: Path, what: str) -> None:
    parent = path.parent
    if not parent.exists():
        raise ProgramError(f"{what} {path}: the folder {parent} does not exist (create it first; vservo creates no folders above what it writes)")
    if not parent.is_dir():
        raise ProgramError(f"{what} {path}: {parent} is not a folder")


def output_file(path: str | Path, what: str, *, exist_ok: bool = True) -> Path:
    """``path`` if a file can be written there: not a folder, in a folder that exists (and
    not an existing file unless ``exist_ok``); else :class:`ProgramError`. Creates nothing."""
    path = Path(path)
    if path.is_dir():
        raise ProgramError(f"{what} {path}: a folder; name a file in it")
    if path.exists() and not exist_ok:
        raise ProgramError(f"{what} {path}: the file exists; choose another name")
    _folder_of(path, what)
    return path


def output_folder(path: str | Path, what: str) -> Path:
    """``path`` if it is a folder or can be made as one (its parent exists); else
    :class:`ProgramError`. Creates nothing (the caller makes ``path`` itself, no parents)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ProgramError(f"{what} {path}: exists and is not a folder")
    if not path.exists():
        _folder_of(path, what)
    return path


def check_port_free(port: int, what: str, host: str = "127.0.0.1") -> None:
    """:class:`ProgramError` when TCP ``port`` on ``host`` is in use (another program, a
    second demo); port 0 (a free one) always passes."""
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free; a listener is not
        try:
            s.bind((host, port))
        except OSError as exc:
            busy = exc.errno in (98, 48)  # EADDRINUSE (Linux, macOS)
            reason = "in use (another program listens there: a second demo? choose another port, or 0 for a free one)" if busy else (exc.strerror or str(exc))
            raise ProgramError(f"{what}: port {port} on {host} is {reason}" if busy else f"{what}: cannot listen on {host}:{port}: {reason}") from None


def one_line_errors(parser: argparse.ArgumentParser) -> None:
    """Make ``parser`` report a mistake in one line, ``vservo X: error: ... (see --help)``,
    with exit status 2, instead of argparse's usage block followed by the error; an unknown
    option or choice close to a known one says which was meant (:func:`suggestion`)."""
    if getattr(parser, "_one_line_errors", False):
        return

    def error(message: str):
        hint = suggestion(parser, message)
        parser.exit(EXIT_USAGE, f"{parser.prog}: error: {message}{hint} (see {parser.prog} --help)\n")

    parser.error = error  # type: ignore[method-assign]
    parser._one_line_errors = True  # type: ignore[attr-defined]


_UNRECOGNIZED = re.compile(r"unrecognized arguments: (?P<args>.*)$")
_INVALID_CHOICE = re.compile(r"invalid choice: '(?P<value>[^']*)' \(choose from (?P<choices>.*)\)$")


def suggestion(parser: argparse.ArgumentParser, message: str) -> str:
    """``" (did you mean --gain?)"`` for an argparse ``message`` about an unknown option
    close to one of ``parser``'s (or an invalid choice close to a valid one), else ""."""
    m = _UNRECOGNIZED.search(message)
    if m:
        known = [o for a in parser._actions for o in a.option_strings if o.startswith("--")]
        for word in m["args"].split():
            option = word.split("=", 1)[0]
            if option.startswith("--"):
                close = difflib.get_close_matches(option, known, n=1, cutoff=0.6)
                if close:
                    return f" (did you mean {close[0]}?)"
        return ""
    m = _INVALID_CHOICE.search(message)
    if m:
        choices = re.findall(r"'([^']*)'", m["choices"])
        close = difflib.get_close_matches(m["value"], choices, n=1, cutoff=0.6)
        return f" (did you mean {close[0]}?)" if close else ""
    return ""


class _DeprecatedAlias(argparse.Action):
    """An old spelling of ``target`` (an action): warns once on stderr, then does what the
    new spelling does."""

    def __init__(self, option_strings, dest, target: argparse.Action | None = None, **kwargs) -> None:
        self.target = target
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        new = self.target.option_strings[0]
        print(f"{parser.prog}: warning: {option_string} is deprecated, use {new} (the old spelling goes in the next release)", file=sys.stderr)
        self.target(parser, namespace, values, new)


def add_deprecated_alias(container, old: str, target: argparse.Action) -> None:
    """Accept ``old`` (e.g. ``--model``) as a deprecated spelling of the option ``target``
    (the action ``add_argument`` returned, e.g. for ``--robot-model``), hidden from
    ``--help``; ``target``'s help names the old spelling. ``container``: the parser or the
    argument group of ``target``."""
    container.add_argument(old, action=_DeprecatedAlias, target=target, dest=target.dest, nargs=target.nargs,
                           type=target.type, choices=target.choices, metavar=target.metavar,
                           default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # fmt: skip
    if target.help and target.help is not argparse.SUPPRESS:
        target.help += f"; formerly {old}"


def add_robot_model_argument(container, names: Callable[[], Sequence[str]], *, default: str = "ur5e", help: str = "robot model",
                             old: Sequence[str] = ("--model",)) -> argparse.Action:  # fmt: skip
    """``--robot-model MODEL``, one of ``names()`` (:func:`hal.robot.available_robots`) or the
    path of an existing file (the user's MJCF or URDF, or a camera-mount file:
    :func:`hal.robot.resolve_model`; ``old``: its deprecated spellings): the kinematic model,
    never the Zenoh robot name (``--robot``)."""
    by_name = one_of("robot model", names)

    def model(text: str) -> str:
        path = Path(text).expanduser()
        if path.is_file():
            return str(path.resolve())
        if "/" in text or os.sep in text or path.suffix.lower() in (".xml", ".urdf", ".json"):
            raise argparse.ArgumentTypeError(f"{text!r}: {file_problem(path)} (a robot model file: MJCF, URDF or camera mount)")
        return by_name(text)

    action = container.add_argument("--robot-model", dest="robot_model", type=model, default=default, metavar="MODEL",
                                    help=f"{help} (a sim/models name, or the path of an MJCF, URDF or camera-mount file; default {default})")  # fmt: skip
    for spelling in old:
        add_deprecated_alias(container, spelling, action)
    return action


def add_can_bus_arguments(container, *, interface: tuple[str | None, str], channel: tuple[str | None, str],
                          bitrate_help: str = "bit rate [bit/s], where the interface sets one", old: bool = True) -> None:  # fmt: skip
    """``--can-interface --can-channel --can-bitrate`` (``args.can_interface`` ...), the same
    names in every program that opens a CAN bus; ``interface`` and ``channel`` are (default,
    help); with ``old``, ``--interface --channel --bitrate`` are their deprecated spellings."""
    actions = {
        "--interface": container.add_argument("--can-interface", default=interface[0], metavar="INTERFACE", help=interface[1]),
        "--channel": container.add_argument("--can-channel", default=channel[0], metavar="CHANNEL", help=channel[1]),
        "--bitrate": container.add_argument("--can-bitrate", type=positive_int, default=None, metavar="BITS_PER_S", help=bitrate_help),
    }
    if old:
        for spelling, action in actions.items():
            add_deprecated_alias(container, spelling, action)


def add_can_protocol_argument(container, choices: Sequence[str], *, default: str = "cia402", help: str = "protocol of the drives",
                              old: bool = True) -> argparse.Action:  # fmt: skip
    """``--can-protocol`` (``args.can_protocol``; ``--protocol`` its deprecated spelling with ``old``)."""
    action = container.add_argument("--can-protocol", choices=tuple(choices), default=default, help=f"{help} (default {default})")
    if old:
        add_deprecated_alias(container, "--protocol", action)
    return action


def can_node_ids(text: str) -> list[int]:
    """Comma-separated CANopen node ids, distinct, 1..127, e.g. ``1,2,3,4,5,6`` (argparse type)."""
    try:
        ids = [int(x, 0) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated node ids (e.g. 1,2,3,4,5,6), got {text!r}") from None
    if not all(1 <= i <= 127 for i in ids) or len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"CANopen node ids are distinct, 1..127; got {text!r}")
    return ids


#: the niceness the control loop's programs (HAL, camera, vision, controller) ask for by
#: default: before background work, so that a loaded machine does not make their inputs stale
#: (each input stops the arm after a few periods of its producer, hal/runtime/staleness.py).
#: The emulated CAN drives, which stand in for hardware with deadlines of its own, run their
#: threads at a real-time priority above it (sim/can_emulator).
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


def add_priority_argument(parser: argparse.ArgumentParser, default: int = CONTROL_NICE) -> None:
    """``--nice N``: the CPU priority the program asks for at start (default :data:`CONTROL_NICE`)."""
    parser.add_argument("--nice", type=niceness, default=default, metavar="N",
                        help=f"ask for this niceness at start (-20..19; default {default}: the control loop before background work, "
                             "where the system allows it: root or CAP_SYS_NICE, else the inherited one; 0: never raised)")  # fmt: skip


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
