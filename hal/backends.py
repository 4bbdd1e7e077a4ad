"""Registry of arm backends: name -> class implementing :class:`hal.interface.ArmInterface`.

Like python-can's ``can.interfaces.BACKENDS``: the built-in backends are listed here as
``"module:Class"`` strings (imported only when used, so the CAN arm does not import
MuJoCo and vice versa); third-party packages add theirs through the entry-point group
``vservo.arm_backends`` (``name = "package.module:Class"``), or at run time with
:func:`register_backend`.

>>> arm = make_arm("mujoco", robot="ur5e", clock="stepped")   # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from hal.exceptions import UnknownBackend
from hal.interface import ArmInterface

ENTRY_POINT_GROUP = "vservo.arm_backends"

#: built-in backends: name -> "module:Class"
BACKENDS: dict[str, str] = {
    "mujoco": "sim.mujoco_arm:MujocoArm",
    "can": "hal.can.driver:CanArm",
}


def register_backend(name: str, target: str | type[ArmInterface]) -> None:
    """Register (or replace) backend ``name``: a class or a ``"module:Class"`` string."""
    if not isinstance(target, str):
        if not (isinstance(target, type) and issubclass(target, ArmInterface)):
            raise TypeError(f"{target!r} is not an ArmInterface subclass")
        target = f"{target.__module__}:{target.__qualname__}"
    BACKENDS[name] = target


def available_backends() -> dict[str, str]:
    """Built-in, run-time registered and entry-point backends (name -> "module:Class")."""
    found = dict(BACKENDS)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.value)
    return found


def backend_class(name: str) -> type[ArmInterface]:
    """The class of backend ``name`` (imports its module). Raises UnknownBackend."""
    known = available_backends()
    if name not in known:
        raise UnknownBackend(name, sorted(known))
    module_name, _, attr = known[name].partition(":")
    obj = importlib.import_module(module_name)
    for part in attr.split("."):
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, ArmInterface)):
        raise TypeError(f"backend {name!r} -> {known[name]} is not an ArmInterface subclass")
    return obj


def make_arm(backend: str, /, **kwargs) -> ArmInterface:
    """Construct an arm of backend ``backend`` with the backend's own keyword arguments."""
    return backend_class(backend)(**kwargs)
