"""Registry of arm backends: name -> class implementing :class:`hal.arm.interface.ArmInterface`.

Like python-can's ``can.interfaces.BACKENDS``: the built-in backends are listed here as
``"module:Class"`` strings (imported only when used, so the CAN arm does not import
MuJoCo and vice versa); third-party packages add theirs through the entry-point group
``vservo.arm_backends`` (``name = "package.module:Class"``), or at run time with
:func:`register_backend`.

>>> arm = make_arm("mujoco", robot="ur5e", clock="stepped")   # doctest: +SKIP
"""

from __future__ import annotations

from hal.arm.errors import UnknownBackend
from hal.arm.interface import ArmInterface
from hal.arm.registry import Registry

ENTRY_POINT_GROUP = "vservo.arm_backends"

#: built-in backends: name -> "module:Class"
BACKENDS: dict[str, str] = {
    "mujoco": "sim.mujoco_arm:MujocoArm",
    "can": "hal.can.driver:CanArm",
}

_REGISTRY = Registry(BACKENDS, base=ArmInterface, group=ENTRY_POINT_GROUP, kind="backend", unknown=UnknownBackend)


def register_backend(name: str, target: str | type[ArmInterface]) -> None:
    """Register (or replace) backend ``name``: a class or a ``"module:Class"`` string
    (a class is stored as its ``"module:Class"`` path)."""
    _REGISTRY.check(target)
    if not isinstance(target, str):
        target = f"{target.__module__}:{target.__qualname__}"
    BACKENDS[name] = target


def available_backends() -> dict[str, str]:
    """Built-in, run-time registered and entry-point backends (name -> "module:Class")."""
    return _REGISTRY.available()


def backend_class(name: str) -> type[ArmInterface]:
    """The class of backend ``name`` (imports its module). Raises UnknownBackend."""
    return _REGISTRY.resolve(name)


def make_arm(backend: str, /, **kwargs) -> ArmInterface:
    """Construct an arm of backend ``backend`` with the backend's own keyword arguments."""
    return backend_class(backend)(**kwargs)
