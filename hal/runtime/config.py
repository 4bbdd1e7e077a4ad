"""Zenoh session configuration shared by every vservo program.

:func:`add_zenoh_arguments` gives every program the same options (``--robot --mode
--connect --listen --config --tls --identity --no-acl``) and :func:`config_from_args` turns
them into a :class:`zenoh.Config`; with ``--tls`` the links are mutually authenticated TLS
and the access-control rules of :mod:`hal.runtime.access` apply. Example files for three machines,
with and without a ``zenohd`` router, ship as ``hal/runtime/zenoh_*.json5``.

The embedded default is peer-to-peer on loopback with **multicast scouting off**:
vservo machines must send nothing but the traffic the user asked for, and a
default Zenoh configuration multicasts to scout for peers.  Other layouts come
from ``--connect`` / ``--listen`` endpoints or a JSON5 configuration file.

**Shared memory** (``--shm auto|on|off``, :func:`shared_memory_wanted`): on one host, Zenoh
hands large payloads (images) from process to process through shared memory instead of
the socket, and :class:`hal.runtime.node.NodeRuntime` writes images straight into a
shared-memory buffer.  ``auto`` (the default) switches it on when every endpoint is on this
host (loopback, Unix socket) and off as soon as one names another host, where it could
only cost a copy; a configuration file that sets ``transport/shared_memory`` decides for
itself.  When the Zenoh build or the host has no shared memory, the plain path is used.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import zenoh

from hal.runtime.errors import RuntimeFault

#: Default listening endpoint of a program that is given none: an ephemeral
#: TCP port on loopback, so that several programs on one host never clash.
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


#: values of ``--shm``
SHM_MODES = ("auto", "on", "off")


#: Zenoh link protocols an endpoint may name
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "serial", "unixpipe", "vsock")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z0-9\-]+)/(?P<address>[^?#]+)(?P<rest>[?#].*)?$")


class ZenohConfigError(RuntimeFault, ValueError):
    """An inconsistent or malformed set of Zenoh options (``reason`` says which and why).

    ``usage`` is True for a mistake in the command line itself (a malformed endpoint, a
    missing ``--insecure``: exit status 2), False for a file that cannot be read (1)."""

    def __init__(self, reason: str, usage: bool = True) -> None:
        self.reason = reason
        self.usage = usage
        super().__init__(reason)


def check_endpoint(endpoint: str) -> tuple[str, str]:
    """(protocol, address) of a Zenoh endpoint ``<protocol>/<address>``, e.g.
    ``tcp/192.168.1.10:7447``; :class:`ZenohConfigError` if it is not one: no protocol (it
    says which endpoint was probably meant), a port outside 0..65535, a host that is neither
    an IP address nor a host name (``256.1.1.1``: Zenoh would retry it for ever)."""
    from hal.runtime.cli_args import host_problem

    m = _ENDPOINT.match(endpoint.strip())
    if m is None or m["proto"] not in PROTOCOLS:
        hint = f"; did you mean tcp/{endpoint.strip()}?" if re.fullmatch(r"[^/\s]+:\d+", endpoint.strip()) else ""
        raise ZenohConfigError(f"endpoint {endpoint!r} is not <protocol>/<host>:<port> with a protocol among {', '.join(PROTOCOLS[:5])} (e.g. tcp/127.0.0.1:7447){hint}")
    proto, address = m["proto"], m["address"]
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ZenohConfigError(f"endpoint {endpoint!r}: the address must be <host>:<port> with a port in 0..65535")
        problem = host_problem(host)
        if problem:
            raise ZenohConfigError(f"endpoint {endpoint!r}: {problem}")
    return proto, address


def is_loopback_endpoint(endpoint: str) -> bool:
    """True when ``endpoint`` listens only on this host (127.0.0.0/8, ::1, localhost, a
    Unix socket); ``0.0.0.0`` / ``[::]`` (every interface) and other addresses are not."""
    proto, address = check_endpoint(endpoint)
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to any interface


def make_config(
    *,
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    shm: str = "auto",
) -> zenoh.Config:
    """Build a :class:`zenoh.Config` for a vservo program.

    The file (JSON5, Zenoh's own format) is loaded first; explicit ``mode``,
    ``connect`` and ``listen`` override it.  Whatever the file says, multicast
    scouting is switched off unless the file itself enables it explicitly.

    :param mode: ``"peer"`` (default) or ``"client"`` (through a ``zenohd`` router).
    :param connect: endpoints to connect to, e.g. ``tcp/192.168.1.10:7447``.
    :param listen: endpoints to listen on; when empty and no file is given,
        :data:`LOOPBACK_ANY_PORT`.
    :param config_file: path of a Zenoh JSON5 configuration file.
    :param shm: shared memory between the processes of one host: ``"auto"`` (on when every
        endpoint is on this host, see :func:`shared_memory_wanted`), ``"on"`` or ``"off"``.
    """
    for endpoint in (*connect, *listen):
        check_endpoint(endpoint)
    if shm not in SHM_MODES:
        raise ZenohConfigError(f"shared memory mode {shm!r}: one of {', '.join(SHM_MODES)}")
    if config_file is not None:
        from hal.files import file_problem

        path = Path(config_file)
        problem = file_problem(path)
        if problem:  # a FIFO would block the read; a folder reads as an obscure error
            raise ZenohConfigError(f"cannot read the Zenoh configuration {path}: {problem}", usage=False)
        try:
            file_text = path.read_text()
            conf = zenoh.Config.from_file(str(path))
        except OSError as exc:
            raise ZenohConfigError(f"cannot read the Zenoh configuration {path}: {exc.strerror or exc}", usage=False) from None
        except zenoh.ZError as exc:
            raise ZenohConfigError(f"the Zenoh configuration {path} is not valid: {_zenoh_text(exc)}", usage=False) from None
    else:
        conf = zenoh.Config()
        file_text = ""
    if mode not in ("peer", "client", "router"):
        raise ZenohConfigError(f"Zenoh mode {mode!r}: peer, client or router")
    conf.insert_json5("mode", json.dumps(mode))
    if "multicast" not in file_text:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif config_file is None and mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_ANY_PORT]))
    if shm != "auto" or "shared_memory" not in file_text:
        enabled = shared_memory_wanted(shm, _configured_endpoints(conf, mode))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(enabled))
    return conf


def shared_memory_wanted(shm: str, endpoints: Sequence[str]) -> bool:
    """Whether to use shared memory with ``--shm shm`` and these endpoints: ``on`` / ``off``
    as said; ``auto``: when every endpoint is on this host (:func:`is_loopback_endpoint`),
    i.e. every peer reached or reaching is a process of this host. No endpoint at all (a
    client of a router found otherwise) counts as another host."""
    if shm != "auto":
        return shm == "on"

    def on_this_host(endpoint: str) -> bool:
        try:
            return is_loopback_endpoint(endpoint)
        except ZenohConfigError:  # a form this module does not parse (from a file): not known local
            return False

    return bool(endpoints) and all(on_this_host(e) for e in endpoints)


def shared_memory_enabled(conf: zenoh.Config) -> bool:
    """Whether ``conf`` lets Zenoh use shared memory (``transport/shared_memory/enabled``)."""
    try:
        return json.loads(conf.get_json("transport/shared_memory/enabled")) is True
    except (zenoh.ZError, ValueError):
        return False


def _configured_endpoints(conf: zenoh.Config, mode: str) -> list[str]:
    """Every listen and connect endpoint of ``conf`` in ``mode``."""
    out: list[str] = []
    for section in ("listen", "connect"):
        value = json.loads(conf.get_json(f"{section}/endpoints"))
        if isinstance(value, dict):  # per-mode endpoints
            value = value.get(mode, [])
        out.extend(str(e) for e in value or [])
    return out


def _zenoh_text(exc: BaseException) -> str:
    return re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc)).strip()


# --------------------------------------------------------------------------------------
# Command-line options shared by every program, and TLS / access control.

#: Default listening endpoint with TLS: an ephemeral port on loopback.
TLS_LOOPBACK_ANY_PORT = "tls/127.0.0.1:0"


def robot_name(text: str) -> str:
    """A robot name usable as one chunk of a key expression (argparse type)."""
    from hal.runtime.keys import InvalidRobotName, Keys

    try:
        Keys(text)
    except InvalidRobotName as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_robot: str = "arm") -> None:
    """Add ``--robot --mode --connect --listen --config --tls --identity --no-acl --insecure``
    to ``parser`` (and make its errors one line: :func:`hal.runtime.cli_args.one_line_errors`)."""
    from hal.runtime.cli_args import one_line_errors

    one_line_errors(parser)
    g = parser.add_argument_group("zenoh")
    g.add_argument("--robot", type=robot_name, default=default_robot, help=f"robot name: every key lives under vservo/<robot>/ (default {default_robot})")
    g.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh mode (default peer; client = through a zenohd router)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default tcp/127.0.0.1:0)")
    g.add_argument("--config", "-c", type=Path, default=None, metavar="FILE", help="Zenoh JSON5 configuration file (options above override it)")
    g.add_argument("--tls", type=Path, default=None, metavar="DIR", help="run over mutually authenticated TLS with the certificates of DIR (made by `vservo certs`); enables access control")
    g.add_argument("--identity", default=None, help="certificate name to use with --tls (default: the program's name)")
    g.add_argument("--no-acl", action="store_true", help="with --tls: authenticate but do not apply the access-control rules (the HAL still checks the controllers' signatures)")
    g.add_argument("--shm", choices=SHM_MODES, default="auto", help="shared memory for images between the programs of one host: auto (default: on when every endpoint is on this host), on, off")
    g.add_argument("--insecure", action="store_true", help="allow listening on a non-loopback address without --tls (anyone who can reach it can then publish commands: see docs/deploying.md)")


def listen_endpoints(conf: zenoh.Config, mode: str) -> list[str]:
    """The endpoints ``conf`` will listen on in ``mode`` (Zenoh's per-mode defaults
    included: a router listens on ``tcp/[::]:7447`` unless told otherwise)."""
    value = json.loads(conf.get_json("listen/endpoints"))
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(e) for e in value or []]


def check_secure_listen(conf: zenoh.Config, mode: str, *, tls: bool, insecure: bool, program: str) -> None:
    """Refuse (:class:`ZenohConfigError`) to listen on a non-loopback address without TLS
    unless ``insecure``; with ``insecure``, warn on stderr."""
    if tls:
        return
    exposed = [e for e in listen_endpoints(conf, mode) if not e.startswith("tls/") and not is_loopback_endpoint(e)]
    if not exposed:
        return
    if not insecure:
        raise ZenohConfigError(
            f"{program} would listen on {', '.join(exposed)} without TLS: any host that reaches it could command the arm; "
            "use --tls DIR (see vservo certs), a loopback address, or --insecure to accept the risk"
        )
    print(f"vservo {program}: WARNING: listening on {', '.join(exposed)} without TLS or access control (--insecure): "
          "anyone who reaches it can publish commands and arm requests", file=sys.stderr, flush=True)  # fmt: skip


def config_from_args(args: argparse.Namespace, program: str, *, mode: str | None = None) -> zenoh.Config:
    """The :class:`zenoh.Config` of ``program`` from the options of :func:`add_zenoh_arguments`
    (``mode`` overrides ``--mode``: the router). Refuses a non-loopback listening address
    without TLS unless ``--insecure``."""
    conf = _config_from_args(args, program, mode)
    mode = mode or args.mode or "peer"
    check_secure_listen(conf, mode, tls=getattr(args, "tls", None) is not None, insecure=getattr(args, "insecure", False), program=program)
    return conf


def _config_from_args(args: argparse.Namespace, program: str, mode: str | None) -> zenoh.Config:
    tls_dir = getattr(args, "tls", None)
    mode = mode or args.mode or "peer"
    listen = list(args.listen)
    connect = list(args.connect)
    if tls_dir is not None:
        from hal.runtime.access import tls_settings

        identity = args.identity or program
        for endpoint in listen + connect:
            if not endpoint.startswith("tls/"):
                raise ZenohConfigError(f"with --tls every endpoint must be tls/...: got {endpoint!r}")
        if not listen and args.config is None and mode == "peer":
            listen = [TLS_LOOPBACK_ANY_PORT]
        conf = make_config(mode=mode, connect=connect, listen=listen, config_file=args.config, shm=getattr(args, "shm", "auto"))
        takeover = tuple(getattr(args, "acl_allow_takeover", None) or ())
        relay = mode in ("client", "router")  # through a router: its identity relays the others' messages
        for key, value in tls_settings(Path(tls_dir), identity, keys_robot=args.robot, acl=not args.no_acl, takeover=takeover, relay=relay).items():
            conf.insert_json5(key, json.dumps(value))
        return conf
    tls_endpoints = [e for e in listen + connect if e.strip().startswith(("tls/", "quic/"))]
    if tls_endpoints and args.config is None:  # Zenoh would wait for ever for certificates it has none of
        raise ZenohConfigError(f"endpoint {tls_endpoints[0]!r} needs TLS certificates: add --tls DIR (made by vservo certs), or use a tcp/ endpoint")
    return make_config(mode=mode, connect=connect, listen=listen, config_file=args.config, shm=getattr(args, "shm", "auto"))
