"""The root of the Zenoh runtime's errors.

The runtime imports nothing else of vservo, so its errors have a root of their own:
:class:`RuntimeFault`.  A program loop catches it beside :class:`hal.errors.VservoError`
(see :class:`hal.runtime.node.NodeRuntime`'s ``recoverable``).
"""

from __future__ import annotations

import re


class RuntimeFault(Exception):
    """Root of every error raised on purpose by the runtime (codec, configuration, certificates)."""


_RUST_LOCATION = re.compile(r"\s+at /\S+?\.rs:\d+\.?")


def zenoh_error_text(exc: BaseException) -> str:
    """A Zenoh error's message without the Rust source locations it carries."""
    return _RUST_LOCATION.sub("", str(exc)).strip()
