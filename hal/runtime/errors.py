"""The root of the Zenoh runtime's errors.

The runtime imports nothing else of vservo, so its errors have a root of their own:
:class:`RuntimeFault`.  A program loop catches it beside :class:`hal.errors.VservoError`
(see :class:`hal.runtime.node.NodeRuntime`'s ``recoverable``).
"""

from __future__ import annotations


class RuntimeFault(Exception):
    """Root of every error raised on purpose by the runtime (codec, configuration, certificates)."""
