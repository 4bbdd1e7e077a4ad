"""The message the controller program publishes besides its commands: its status (stack
content, task errors, events, removal criteria).  The commands it sends the HAL
(:class:`hal.messages.JointVelocityCommand`, :class:`hal.messages.ArmRequest`) are the HAL's
interface, declared in :mod:`hal.messages`.

Frozen dataclasses with a schema name and version, ``seq`` and ``stamp`` (publisher's
wall clock [s]); they round-trip through :mod:`hal.runtime.codec`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hal.runtime.codec import MAX_ID_BYTES, MAX_NAME_BYTES, MAX_TEXT_BYTES, StampedMessage, register, wire

#: Modes of the controller program (see :class:`controller.logic.ControllerLogic`).
CONTROLLER_MODES = ("waiting", "running", "stopping", "stopped", "converged")
#: The most tasks of a stack (the bound of :class:`ControllerStatus` ``stack`` and its arrays).
MAX_TASKS = 64
#: [bytes] the bound of ``events_json`` (the latest events, :data:`controller.logic.STATUS_EVENTS`).
MAX_EVENTS_JSON_BYTES = 64 << 10


@register
@dataclass(frozen=True)
class ControllerStatus(StampedMessage):
    """What the controller is doing.

    ``mode`` one of :data:`CONTROLLER_MODES`; ``stack`` the task names, highest priority
    first; ``task_errors`` the norm of each stacked task's error (same order);
    ``feature_error`` the norm of the full visual feature error ‖s − s*‖ (-1 before the
    first valid feature set);
    ``criteria_c1`` / ``criteria_c2`` the removal criteria of each stacked task (eq. 21-23,
    NaN-free: 0 when not computed); ``event_count`` the number of stack events so far and
    ``events_json`` a JSON list of the latest ones (dicts with ``index``, ``t``, ``kind``,
    ``task``, ``reason``); ``reason`` explains ``stopping`` / ``waiting``.
    """

    SCHEMA: ClassVar[str] = "vservo.controller.ControllerStatus"
    VERSION: ClassVar[int] = 1

    controller_id: str = wire("str", max_len=MAX_ID_BYTES)
    mode: str = wire("str", max_len=MAX_NAME_BYTES)
    reason: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True)
    stack: tuple[str, ...] = wire("str[]", max_items=MAX_TASKS, max_len=MAX_NAME_BYTES)
    task_errors: np.ndarray = wire("f64[]", ("k",), max_len=MAX_TASKS)
    criteria_c1: np.ndarray = wire("f64[]", ("k",), max_len=MAX_TASKS)
    criteria_c2: np.ndarray = wire("f64[]", ("k",), max_len=MAX_TASKS)
    feature_error: float = wire("f64")
    command_norm: float = wire("f64")
    event_count: int = wire("u64")
    events_json: str = wire("json", max_len=MAX_EVENTS_JSON_BYTES, default="[]")

    def validate(self) -> None:
        if self.mode not in CONTROLLER_MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {CONTROLLER_MODES}")
        if len(self.stack) != self.task_errors.shape[0]:
            raise ValueError(f"{len(self.stack)} stacked tasks but {self.task_errors.shape[0]} task errors")
        events = json.loads(self.events_json)
        if not isinstance(events, list) or not all(isinstance(e, dict) for e in events):
            raise ValueError("events_json must be a JSON list of objects")

    @property
    def events(self) -> list[dict]:
        return json.loads(self.events_json)
