"""Zenoh key expressions of one robot: every topic lives under ``vservo/<robot>/``.

One place names them all, so that programs, access-control rules and ``vservo status``
agree.  The robot name is configurable (``--robot``, default ``arm``) so that several
robots share one Zenoh network without seeing each other's messages.

| key | publisher | message |
|---|---|---|
| ``vservo/<robot>/hal/state`` | hal | :class:`hal.messages.JointStateMsg` |
| ``vservo/<robot>/hal/status`` | hal | :class:`hal.messages.HalStatus` |
| ``vservo/<robot>/camera/image`` | camera, or hal (sim backend) | :class:`hal.messages.ImageMsg` |
| ``vservo/<robot>/camera/dots`` | hal (sim backend, analytic camera) | :class:`hal.messages.DotPixelsMsg` |
| ``vservo/<robot>/camera/reference`` | hal (sim backend), a queryable | :class:`hal.messages.DotPixelsMsg`: the dots' projection in its image ``?seq=N`` |
| ``vservo/<robot>/vision/features`` | vision | :class:`vision.messages.FeatureSetMsg` |
| ``vservo/<robot>/controller/command`` | controller | :class:`controller.messages.JointVelocityCommand` |
| ``vservo/<robot>/controller/arm`` | controller | :class:`controller.messages.ArmRequest` |
| ``vservo/<robot>/controller/takeover`` | controller (``--takeover``) | :class:`controller.messages.ArmRequest` (a deliberate handover) |
| ``vservo/<robot>/controller/status`` | controller | :class:`controller.messages.ControllerStatus` |
| ``vservo/<robot>/<program>/health`` | every program | :class:`hal.messages.NodeHealth` |
| ``vservo/<robot>/alive/<program>`` | every program | liveliness token |
| ``vservo/<robot>/alive/controller/<id>`` | each controller | liveliness token of controller ``<id>`` (its session id) |

Wildcards: a message published on a key expression with wildcards (``vservo/**``), or a
liveliness token declared on one, reaches every matching subscriber; :func:`is_concrete`
tells such keys apart, and the programs count for nothing what did not come on the exact key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
#: an instance's id (a controller's): a name, or under TLS ``<certificate name>.<session id>``
_INSTANCE = re.compile(r"^[A-Za-z0-9_\-]+(\.[A-Za-z0-9_\-]+)?$")


def is_concrete(key: str) -> bool:
    """True when ``key`` names one key (no ``*``, ``**`` or ``$*`` chunk)."""
    return "*" not in key and "$" not in key


class InvalidRobotName(ValueError):
    """A robot or program name that cannot be one chunk of a key expression."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(f"{name!r} is not a valid name: use letters, digits, '_' and '-' only")


def _under_root(path: str, doc: str = "") -> property:
    """The key ``vservo/<robot>/<path>`` of a :class:`Keys`, as a read-only property."""
    return property(lambda keys: f"{keys.root}/{path}", doc=doc or f"``vservo/<robot>/{path}``")


@dataclass(frozen=True)
class Keys:
    """Key expressions of robot ``robot``."""

    robot: str = "arm"

    def __post_init__(self) -> None:
        if not _NAME.match(self.robot):
            raise InvalidRobotName(self.robot)

    @property
    def root(self) -> str:
        return f"vservo/{self.robot}"

    joint_state = _under_root("hal/state")
    hal_status = _under_root("hal/status")
    hal_limits = _under_root("hal/limits", "Where the HAL answers queries with its arm's joint limits (JSON; ``vservo doctor --cell``).")
    image = _under_root("camera/image")
    dots = _under_root("camera/dots")
    camera_reference = _under_root(
        "camera/reference",
        "Where a simulated camera answers queries ``?seq=N`` with the model's projection of the dots in its rendered image N "
        "(:class:`sim.camera_publisher.SimCameraPublisher`); a real camera does not answer (``vservo vision`` then needs its intrinsics).",
    )
    features = _under_root("vision/features")
    command = _under_root("controller/command")
    arm_request = _under_root("controller/arm")
    takeover_request = _under_root("controller/takeover")
    controller_status = _under_root("controller/status")
    all_health = _under_root("*/health")
    all_alive = _under_root("alive/*", "Every program's token (one chunk after ``alive/``).")

    def health(self, program: str) -> str:
        if not _NAME.match(program):
            raise InvalidRobotName(program)
        return f"{self.root}/{program}/health"

    def alive(self, program: str) -> str:
        if not _NAME.match(program):
            raise InvalidRobotName(program)
        return f"{self.root}/alive/{program}"

    def instance_alive(self, program: str, instance: str) -> str:
        """Token of one instance of ``program`` (a controller's id)."""
        if not _INSTANCE.match(instance):
            raise InvalidRobotName(instance)
        return f"{self.alive(program)}/{instance}"

    def all_instances_alive(self, program: str) -> str:
        return f"{self.alive(program)}/*"

    def instance_of(self, program: str, key: str) -> str | None:
        """The instance named by token key ``key`` of ``program``, or None when ``key`` is
        not exactly ``vservo/<robot>/alive/<program>/<instance>`` (a wildcard, another robot)."""
        prefix = f"{self.alive(program)}/"
        if not key.startswith(prefix):
            return None
        instance = key[len(prefix) :]
        return instance if _INSTANCE.match(instance) else None
