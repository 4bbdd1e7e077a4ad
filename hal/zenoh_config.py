"""Zenoh session configuration shared by every vservo program.

The embedded default is peer-to-peer on loopback with **multicast scouting off**:
vservo machines must send nothing but the traffic the user asked for, and a
default Zenoh configuration multicasts to scout for peers.  Other layouts come
from ``--connect`` / ``--listen`` endpoints or a JSON5 configuration file.
"""

from __future__ import annotations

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
