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

    @property
    def joint_state(self) -> str:
        return f"{self.root}/hal/state"

    @property
    def hal_status(self) -> str:
        return f"{self.root}/hal/status"

    @property
    def hal_limits(self) -> str:
        """Where the HAL answers queries with its arm's joint limits (JSON; ``vservo doctor --cell``)."""
        return f"{self.root}/hal/limits"

    @property
    def image(self) -> str:
        return f"{self.root}/camera/image"

    @property
    def dots(self) -> str:
        return f"{self.root}/camera/dots"

    @property
    def camera_reference(self) -> str:
        """Where a simulated camera answers queries ``?seq=N`` with the model's projection of
        the dots in its rendered image N (:class:`sim.camera_publisher.SimCameraPublisher`); a real camera
        does not answer (``vservo vision`` then needs its intrinsics)."""
        return f"{self.root}/camera/reference"

    @property
    def features(self) -> str:
        return f"{self.root}/vision/features"

    @property
    def command(self) -> str:
        return f"{self.root}/controller/command"

    @property
    def arm_request(self) -> str:
        return f"{self.root}/controller/arm"

    @property
    def takeover_request(self) -> str:
        return f"{self.root}/controller/takeover"

    @property
    def controller_status(self) -> str:
        return f"{self.root}/controller/status"

    def health(self, program: str) -> str:
        if not _NAME.match(program):
            raise InvalidRobotName(program)
        return f"{self.root}/{program}/health"

    @property
    def all_health(self) -> str:
        return f"{self.root}/*/health"

    def alive(self, program: str) -> str:
        if not _NAME.match(program):
            raise InvalidRobotName(program)
        return f"{self.root}/alive/{program}"

    @property
    def all_alive(self) -> str:
        """Every program's token (one chunk after ``alive/``)."""
        return f"{self.root}/alive/*"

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
