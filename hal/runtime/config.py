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
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import zenoh

#: Default listening endpoint of a program that is given none: an ephemeral
#: TCP port on loopback, so that several programs on one host never clash.
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


def make_config(
    *,
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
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
    """
    if config_file is not None:
        conf = zenoh.Config.from_file(str(config_file))
        file_text = Path(config_file).read_text()
    else:
        conf = zenoh.Config()
        file_text = ""
    conf.insert_json5("mode", json.dumps(mode))
    if "multicast" not in file_text:
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif config_file is None and mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps([LOOPBACK_ANY_PORT]))
    return conf


# --------------------------------------------------------------------------------------
# Command-line options shared by every program, and TLS / access control.

#: Default listening endpoint with TLS: an ephemeral port on loopback.
TLS_LOOPBACK_ANY_PORT = "tls/127.0.0.1:0"


class ZenohConfigError(ValueError):
    """An inconsistent set of Zenoh options (``reason`` says which and why)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, default_robot: str = "arm") -> None:
    """Add ``--robot --mode --connect --listen --config --tls --identity --no-acl`` to ``parser``."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--robot", default=default_robot, help=f"robot name: every key lives under vservo/<robot>/ (default {default_robot})")
    g.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh mode (default peer; client = through a zenohd router)")
    g.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default tcp/127.0.0.1:0)")
    g.add_argument("--config", "-c", type=Path, default=None, metavar="FILE", help="Zenoh JSON5 configuration file (options above override it)")
    g.add_argument("--tls", type=Path, default=None, metavar="DIR", help="run over mutually authenticated TLS with the certificates of DIR (made by `vservo certs`); enables access control")
    g.add_argument("--identity", default=None, help="certificate name to use with --tls (default: the program's name)")
    g.add_argument("--no-acl", action="store_true", help="with --tls: authenticate but do not apply the access-control rules")


def config_from_args(args: argparse.Namespace, program: str) -> zenoh.Config:
    """The :class:`zenoh.Config` of ``program`` from the options of :func:`add_zenoh_arguments`."""
    tls_dir = getattr(args, "tls", None)
    mode = args.mode or "peer"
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
        conf = make_config(mode=mode, connect=connect, listen=listen, config_file=args.config)
        for key, value in tls_settings(Path(tls_dir), identity, keys_robot=args.robot, acl=not args.no_acl).items():
            conf.insert_json5(key, json.dumps(value))
        return conf
    return make_config(mode=mode, connect=connect, listen=listen, config_file=args.config)
