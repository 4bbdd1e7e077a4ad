"""Logging and signals of the CAN programs (``vservo hal --backend can``, ``emulate-arm``,
``can-monitor``, ``can-bus``): ``canopen`` logs every SDO transfer and NMT command at INFO
(hundreds of lines at a bring-up), python-can and python-can-remote every connection.  A
program calls :func:`configure_can_logging` once at its start (the library code never touches
logging), and :func:`sigterm_as_interrupt` for SIGTERM to end it as Ctrl-C does."""

from __future__ import annotations

import logging
import signal
import threading

#: the third-party loggers of the CAN stack
CAN_LOGGERS = ("canopen", "can", "can_remote")


def configure_can_logging(verbose: bool = False) -> None:
    """Third-party CAN loggers at WARNING (verbose: INFO); vservo's own are not touched."""
    level = logging.INFO if verbose else logging.WARNING
    for name in CAN_LOGGERS:
        logging.getLogger(name).setLevel(level)


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def sigterm_as_interrupt() -> None:
    """SIGTERM ends a CAN program like Ctrl-C does (its cleanup runs). Only the main
    thread can install a handler: elsewhere (a program run in a thread) this is a no-op."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _interrupt)
