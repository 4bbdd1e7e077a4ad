"""Opening a python-can bus, with one clear line when it cannot be opened.

python-can's own messages name its internals (``Unknown interface type "None"``,
``[Errno 97] Address family not supported by protocol``); :func:`open_bus` says what was
asked, what is wrong and what to do instead (:class:`CanBusError`: ``interface``,
``channel``, ``reason``, ``advice``).
"""

from __future__ import annotations

import errno
from typing import Any

import can

from hal.arm.errors import ArmCommunicationError, ArmError

#: what the CAN programs suggest when no bus is available on this machine
VIRTUAL_BUS_ADVICE = (
    "for a virtual bus between processes run `vservo can-bus` and pass "
    "--can-interface remote --can-channel ws://127.0.0.1:54701/"
)


class CanBusError(ArmCommunicationError):
    """The bus ``interface``/``channel`` could not be opened: ``reason``, and ``advice``
    (what to do, possibly empty)."""

    def __init__(self, interface: str | None, channel: Any, reason: str, advice: str = "") -> None:
        self.interface = interface
        self.channel = channel
        self.reason = reason
        self.advice = advice
        what = f"{interface or '(no interface)'}" + (f" channel {channel!r}" if channel is not None else "")
        text = f"cannot open CAN bus {what}: {reason}"
        self.joint = None
        # not ArmFault's text ("call reset()"): nothing was opened, there is nothing to reset
        ArmError.__init__(self, f"{text}; {advice}" if advice else text)


def _config(interface: str | None, channel: Any, bitrate: int | None, options: dict) -> dict:
    kwargs = dict(options)
    if interface is not None:
        kwargs["interface"] = interface
    if channel is not None:
        kwargs["channel"] = channel
    if bitrate is not None:
        kwargs["bitrate"] = int(bitrate)
    return kwargs


def resolve_config(interface: str | None = None, channel: Any = None, bitrate: int | None = None, **options) -> dict:
    """The bus configuration python-can would use: the arguments, else its config file
    (``~/.canrc``, ``can.ini``) and ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``.
    Raises CanBusError when no interface is configured or it is unknown."""
    kwargs = _config(interface, channel, bitrate, options)
    try:
        config = can.util.load_config(config=kwargs)
    except can.CanInterfaceNotImplementedError as exc:
        if kwargs.get("interface") is None:
            raise CanBusError(
                None, kwargs.get("channel"), "no CAN interface given",
                "pass --can-interface and --can-channel (e.g. socketcan can0), or set CAN_INTERFACE / ~/.canrc; "
                + VIRTUAL_BUS_ADVICE,
            ) from exc
        raise CanBusError(
            kwargs["interface"], kwargs.get("channel"), "unknown python-can interface",
            f"known: {', '.join(sorted(can.VALID_INTERFACES))}",
        ) from exc
    if config.get("interface") == "remote" and not config.get("channel"):
        raise CanBusError("remote", None, "the remote interface needs the server's address",
                          "pass --can-channel ws://HOST:PORT/ (what `vservo can-bus` prints)")
    return config


def _explain(config: dict, exc: BaseException) -> CanBusError:
    interface, channel = config.get("interface"), config.get("channel")
    code = getattr(exc, "errno", None)
    if interface == "socketcan" and code == errno.EAFNOSUPPORT:
        return CanBusError(interface, channel, "this machine's kernel has no SocketCAN (no can / vcan module)",
                           VIRTUAL_BUS_ADVICE)
    if interface == "socketcan" and code == errno.ENODEV:
        return CanBusError(interface, channel, "no such network interface (see `ip link show`)",
                           "a virtual one: sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && "
                           "sudo ip link set up vcan0; or " + VIRTUAL_BUS_ADVICE)
    if interface == "remote":
        if isinstance(exc, ConnectionRefusedError):
            return CanBusError(interface, channel, "connection refused: no vservo can-bus server there",
                               f"start one: vservo can-bus --port {_port_of(channel)}")
        if isinstance(exc, (AssertionError, can.CanError)) or type(exc).__name__ == "RemoteError":
            return CanBusError(interface, channel, f"not a vservo can-bus / python-can-remote server ({exc or 'bad handshake'})")
        if isinstance(exc, OSError):
            return CanBusError(interface, channel, exc.strerror or str(exc), "check the address `vservo can-bus` printed")
    if isinstance(exc, ImportError):
        return CanBusError(interface, channel, f"the interface's driver library is missing ({exc})")
    text = str(exc).strip() or type(exc).__name__
    return CanBusError(interface, channel, text.splitlines()[0])


def _port_of(url: Any) -> str:
    try:
        from urllib.parse import urlparse

        return str(urlparse(str(url)).port or 54701)
    except ValueError:
        return "54701"


def open_bus(interface: str | None = None, channel: Any = None, bitrate: int | None = None, **options) -> can.BusABC:
    """A python-can bus; unset arguments come from python-can's config file / CAN_* env.
    Raises :class:`CanBusError` (one line: what, why, what to do)."""
    config = resolve_config(interface, channel, bitrate, **options)
    try:
        bus = can.Bus(**config)
    except Exception as exc:  # python-can interfaces raise anything: say it in one line
        raise _explain(config, exc) from exc
    if config.get("interface") == "remote":
        no_delay(bus)
    return bus


def no_delay(bus: can.BusABC) -> None:
    """A remote bus's socket without Nagle's algorithm: python-can-remote's client opens
    its WebSocket with http.client, which leaves it on, so that a small frame sent while
    the previous one is not acknowledged yet waits for the peer's delayed ACK (up to 40 ms
    on Linux) - longer than a control cycle.  (Its server side already sets TCP_NODELAY.)"""
    import socket

    sock = getattr(bus, "socket", None)
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
