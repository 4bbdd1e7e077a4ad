"""A name registry of plug-in classes, with an entry-point group for third-party ones.

Serves the arm backends (:mod:`hal.arm.backends`) and the CAN protocols
(:mod:`hal.can.protocol`): built-ins are listed in a plain dict as ``"module:Class"``
strings (imported only when used) or classes; installed packages add theirs through an
entry-point group (``name = "package.module:Class"``); the built-ins win a name clash.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from typing import Generic, TypeVar

T = TypeVar("T", bound=type)


class Registry(Generic[T]):
    """name -> a subclass of ``base`` (a class, or a ``"module:Class"`` string).

    ``entries``: the built-in and run-time registered entries (the dict itself is kept,
    so changes to it show); ``group``: the entry-point group; ``kind``: what an entry is,
    for error messages ("backend", "CAN protocol"); ``unknown(name, known)``: the
    exception raised for a name nobody registered (``known``: the sorted names).
    """

    def __init__(
        self,
        entries: dict[str, str | T],
        *,
        base: T,
        group: str,
        kind: str,
        unknown: Callable[[str, Sequence[str]], Exception],
    ) -> None:
        self.entries = entries
        self.base = base
        self.group = group
        self.kind = kind
        self.unknown = unknown

    def _not_a_subclass(self, what: str) -> TypeError:
        name = self.base.__name__
        article = "an" if name[:1].upper() in "AEIOU" else "a"
        return TypeError(f"{what} is not {article} {name} subclass")

    def check(self, target) -> None:
        """Raise TypeError unless ``target`` is a ``"module:Class"`` string or a subclass of base."""
        if not isinstance(target, str) and not (isinstance(target, type) and issubclass(target, self.base)):
            raise self._not_a_subclass(repr(target))

    def register(self, name: str, target: str | T) -> None:
        """Register (or replace) ``name``: a subclass of base or a ``"module:Class"`` string."""
        self.check(target)
        self.entries[name] = target

    def available(self) -> dict[str, str | T]:
        """Built-in, run-time registered and entry-point entries."""
        found = dict(self.entries)
        for ep in entry_points(group=self.group):
            found.setdefault(ep.name, ep.value)
        return found

    def resolve(self, name: str) -> T:
        """The class registered as ``name`` (imports its module). Raises ``unknown(...)``
        for an unregistered name, TypeError when the entry is not a subclass of base."""
        known = self.available()
        if name not in known:
            raise self.unknown(name, sorted(known))
        target = known[name]
        if isinstance(target, type):  # registered at run time, checked then
            return target
        module_name, _, attr = target.partition(":")
        obj = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
        if not (isinstance(obj, type) and issubclass(obj, self.base)):
            raise self._not_a_subclass(f"{self.kind} {name!r} -> {target}")
        return obj
