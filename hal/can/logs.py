"""Logging of the CAN programs (``vservo hal --backend can``, ``emulate-arm``, ``can-monitor``,
``can-bus``): ``canopen`` logs every SDO transfer and NMT command at INFO (hundreds of lines
at a bring-up), python-can and python-can-remote every connection.  A program calls
:func:`configure_can_logging` once at its start; the library code never touches logging."""

from __future__ import annotations

import logging

#: the third-party loggers of the CAN stack
CAN_LOGGERS = ("canopen", "can", "can_remote")


def configure_can_logging(verbose: bool = False) -> None:
    """Third-party CAN loggers at WARNING (verbose: INFO); vservo's own are not touched."""
    level = logging.INFO if verbose else logging.WARNING
    for name in CAN_LOGGERS:
        logging.getLogger(name).setLevel(level)
