"""The root of vservo's errors, and the model errors shared by the arm, the simulator and the tools.

Every error raised on purpose by vservo code derives from :class:`VservoError`, so a
program loop can catch that one class, log the message (which always says what was
wrong, with the values involved) and keep running.  Each package derives its own:
:mod:`hal.arm.errors`, :mod:`controller.exceptions`, :mod:`vision.exceptions`.  The Zenoh
runtime (:mod:`hal.runtime`) has a root of its own, :class:`hal.runtime.errors.RuntimeFault`,
because it imports nothing else of vservo.
"""

from __future__ import annotations


class VservoError(Exception):
    """Root of every error raised on purpose by vservo."""


class ModelError(VservoError):
    """A robot or scene model is missing or does not follow the model conventions.

    ``path`` is the file concerned (or ``None``), ``reason`` what is wrong with it.
    """

    def __init__(self, reason: str, path: str | None = None) -> None:
        self.reason = reason
        self.path = path
        super().__init__(f"{path}: {reason}" if path else reason)
