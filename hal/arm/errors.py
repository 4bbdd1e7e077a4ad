"""Errors of the arm interface (:mod:`hal.arm.interface`), following its lifecycle:

- :class:`LifecycleError`: an operation that the current lifecycle state does not allow
  (e.g. ``write()`` before ``activate()``); the arm does not move.
- :class:`CommandRejected`: a velocity command that was refused (not finite, over the
  velocity limit, wrong shape); the arm brakes to rest.
- :class:`ArmFault`: the arm (backend) faulted; it brakes to rest and stays faulted until
  :meth:`hal.arm.interface.ArmInterface.reset`.
"""

from __future__ import annotations

from collections.abc import Sequence

from hal.errors import VservoError


class ArmError(VservoError):
    """Root of the errors of the arm interface."""


class LifecycleError(ArmError):
    """``attempted`` is not allowed in lifecycle ``state`` (names of :class:`LifecycleState`).

    ``allowed`` lists the states in which it would have been accepted.
    """

    def __init__(self, state: str, attempted: str, allowed: Sequence[str] = (), detail: str = "") -> None:
        self.state = str(state)
        self.attempted = str(attempted)
        self.allowed = tuple(str(s) for s in allowed)
        self.detail = detail
        msg = f"cannot {self.attempted}() in state {self.state}"
        if self.allowed:
            msg += f" (allowed in: {', '.join(self.allowed)})"
        if detail:
            msg += f": {detail}"
        super().__init__(msg)


class CommandRejected(ArmError):
    """A velocity command refused before reaching the arm.

    ``joint`` is the index of the offending joint (``None`` when the command as a whole is
    wrong, e.g. its shape), ``value`` the offending value, ``bound`` the limit it broke
    (``None`` when there is no numeric bound, e.g. NaN), ``reason`` a short explanation.
    ``joint_name`` is filled in when known.
    """

    def __init__(
        self,
        joint: int | None,
        value: float | None,
        bound: float | None,
        reason: str,
        joint_name: str | None = None,
    ) -> None:
        self.joint = joint
        self.value = value
        self.bound = bound
        self.reason = reason
        self.joint_name = joint_name
        where = "command" if joint is None else f"joint {joint}" + (f" ({joint_name})" if joint_name else "")
        msg = f"{where} rejected: {reason}"
        if value is not None:
            msg += f"; value {value!r}"
        if bound is not None:
            msg += f", bound {bound!r}"
        super().__init__(msg + "; the arm brakes to rest")


class ArmFault(ArmError):
    """The arm faulted (``reason``); it is braked and needs ``reset()`` before moving again.

    ``joint`` is the joint concerned when the fault is about one joint, else ``None``.
    """

    def __init__(self, reason: str, joint: int | None = None) -> None:
        self.reason = reason
        self.joint = joint
        where = "" if joint is None else f" (joint {joint})"
        super().__init__(f"arm fault{where}: {reason}; call reset() after fixing the cause")


class ArmCommunicationError(ArmFault):
    """The link to the arm failed or timed out (a kind of fault): ``reason`` says how."""


class UnknownBackend(ArmError):
    """No arm backend registered under ``name``; ``known`` lists the registered ones."""

    def __init__(self, name: str, known: Sequence[str]) -> None:
        self.name = name
        self.known = tuple(known)
        super().__init__(f"unknown arm backend {name!r}; known: {', '.join(self.known) or 'none'}")


class InvalidLimits(ArmError, ValueError):
    """Joint limits that cannot be used: ``field`` (e.g. ``"v_max"``) holds ``value``, which
    breaks ``reason``."""

    def __init__(self, field: str, value, reason: str) -> None:
        self.field = field
        self.value = value
        self.reason = reason
        super().__init__(f"joint limits: {field} = {value!r}: {reason}")
