"""The health message every program publishes, and the wall-clock stamp of every message.

Owned by the runtime (:mod:`hal.runtime.node` publishes it); registered with the codec on import.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import ClassVar

from hal.runtime.codec import MAX_ID_BYTES, MAX_NAME_BYTES, MAX_TEXT_BYTES, StampedMessage, register, wire


def now_stamp() -> float:
    """Wall-clock timestamp for ``stamp`` fields [s since the epoch]."""
    return time.time()

@register
@dataclass(frozen=True)
class NodeHealth(StampedMessage):
    """Health of one program, published about once a second by every program.

    ``rate_hz`` is the measured loop rate, ``target_rate_hz`` the asked one;
    ``late_cycles`` counts cycles that overran their period; ``dropped`` counts input
    messages dropped (failed to decode, unknown version, refused); ``last_error`` is the
    latest error message (empty if none); ``state`` a one-word state of the program.

    Version 2 adds ``drops_json``: the drops by reason, a JSON object (reason -> count:
    ``oversize``, ``decode``, ``version``, ``wildcard``, ``evicted``, ``rate_sender``,
    ``rate_key``; see :class:`hal.runtime.inbox.DropCounters`).
    """

    SCHEMA: ClassVar[str] = "vservo.node.Health"
    VERSION: ClassVar[int] = 2

    program: str = wire("str", max_len=MAX_NAME_BYTES)
    session_id: str = wire("str", max_len=MAX_ID_BYTES)
    state: str = wire("str", max_len=MAX_NAME_BYTES)
    rate_hz: float = wire("f64")
    target_rate_hz: float = wire("f64")
    late_cycles: int = wire("u64")
    dropped: int = wire("u64")
    last_error: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True)
    uptime_s: float = wire("f64")
    drops_json: str = wire("json", max_len=MAX_TEXT_BYTES, default="{}")

    @property
    def drops(self) -> dict[str, int]:
        """The drops by reason (``drops_json``); {} when it is not such an object."""
        value = json.loads(self.drops_json)
        return {str(k): v for k, v in value.items() if type(v) is int} if isinstance(value, dict) else {}
