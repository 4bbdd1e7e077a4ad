"""``vservo router``: a Zenoh router for a star topology, with the project's configuration.

The programs then run as clients (``--mode client --connect tcp/<router-host>:7447``) and
the router relays between them. It is zenoh-python's own router (a session in ``router``
mode), so it needs nothing but this package; ``zenohd`` (Zenoh's router daemon) with
``hal/runtime/zenoh_router.json5`` — or, under TLS, the ``zenohd-router.json5`` that
``vservo certs --router`` writes — is the alternative.

Same options and defaults as the programs (:func:`hal.runtime.config.add_zenoh_arguments`):
multicast scouting off, explicit endpoints, listening on ``tcp/127.0.0.1:7447`` by default
(``tls/127.0.0.1:7447`` with ``--tls``); a non-loopback address needs ``--tls`` or
``--insecure``. With ``--tls DIR`` it presents the ``router`` certificate (``vservo certs
--router``) and applies the access-control rules on its links (the programs behind it, in
client mode, let it relay; the controllers' signatures keep it from forging commands,
:mod:`hal.runtime.signing`) (``--acl-allow-takeover IDENTITY`` lets an identity send
takeover requests through it). It declares the liveliness token ``alive/router`` and
publishes its health once a second, so ``vservo status`` lists it.
"""

from __future__ import annotations

import argparse
import logging

from hal.runtime.cli_args import guarded
from hal.runtime.config import add_zenoh_arguments, config_from_args
from hal.runtime.keys import Keys
from hal.runtime.node import NodeRuntime, setup_logging

log = logging.getLogger("vservo.router")
PROGRAM = "router"
#: the router's default port (Zenoh's)
DEFAULT_PORT = 7447


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--acl-allow-takeover", action="append", default=[], metavar="IDENTITY", help="with --tls: let IDENTITY send takeover requests through the router (default none)")
    parser.add_argument("--verbose", "-v", action="store_true")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    return guarded(PROGRAM, lambda: _run(args), verbose=args.verbose, log=log)


def _run(args: argparse.Namespace) -> int:
    if args.mode is not None:
        from hal.runtime.cli_args import UsageError

        raise UsageError("--mode", f"{args.mode}: vservo router always runs in router mode (the programs take --mode client); drop --mode")
    setup_logging(args.verbose)
    if not args.listen and args.config is None:
        scheme = "tls" if args.tls is not None else "tcp"
        args.listen = [f"{scheme}/127.0.0.1:{DEFAULT_PORT}"]
    keys = Keys(args.robot)
    conf = config_from_args(args, PROGRAM, mode="router")
    with NodeRuntime(PROGRAM, keys, conf, target_rate_hz=1.0) as node:
        node.state = "running"
        log.info("Zenoh router %s listening on %s (robot %s%s)", node.session_id, ", ".join(args.listen) or "the configured endpoints",
                 keys.robot, ", TLS and access control" if args.tls is not None else "")  # fmt: skip
        node.spin(lambda: None, 1.0)
        log.info("router stopping (%s)", node.stop.signal_name or "stop requested")
    return 0
