"""Exceptions of the control core.

All derive from :class:`ControllerError`, itself a :class:`hal.exceptions.VservoError`,
so a program loop can catch the root, log the message and keep the arm still.  Each
carries the data that explains it (which argument, which shape, which value).
"""

from __future__ import annotations

from hal.errors import VservoError


class ControllerError(VservoError):
    """Root of the errors of the control core (``controller`` package)."""


class ShapeError(ControllerError, ValueError):
    """An array argument ``name`` has shape ``got`` where ``expected`` was required.

    ``expected`` is a human-readable shape such as ``"(6, n)"`` or ``"(2,)"``.
    """

    def __init__(self, name: str, expected: str, got: tuple[int, ...], detail: str = "") -> None:
        self.name = str(name)
        self.expected = str(expected)
        self.got = tuple(int(g) for g in got)
        self.detail = detail
        msg = f"{self.name}: expected shape {self.expected}, got {self.got}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class NonFiniteInput(ControllerError, ValueError):
    """Array argument ``name`` contains NaN or infinite values at ``indices``."""

    def __init__(self, name: str, indices: tuple[int, ...]) -> None:
        self.name = str(name)
        self.indices = tuple(int(i) for i in indices)
        super().__init__(f"{self.name}: non-finite values at flat indices {list(self.indices)}")


class ConfigError(ControllerError, ValueError):
    """Configuration field ``field`` has the invalid value ``value``; ``reason`` says why."""

    def __init__(self, field: str, value: object, reason: str) -> None:
        self.field = str(field)
        self.value = value
        self.reason = str(reason)
        super().__init__(f"invalid {self.field}={value!r}: {self.reason}")


class StackError(ControllerError):
    """A stack operation on task ``task`` is impossible (``reason`` says why)."""

    def __init__(self, task: str, reason: str) -> None:
        self.task = str(task)
        self.reason = str(reason)
        super().__init__(f"task {self.task!r}: {self.reason}")
