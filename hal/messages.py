"""The HAL's interface over Zenoh: what the HAL and the camera publish (joint state, HAL
status, images, dot pixels) and what the HAL accepts (velocity commands, arm requests).

Each is a frozen dataclass with a schema name and version, a sequence number ``seq``
and a timestamp ``stamp`` (publisher's wall clock, ``time.time()`` [s]; consumers judge
staleness by their own receive time, never by comparing clocks of two machines).
They round-trip through :mod:`hal.runtime.codec`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from hal.runtime.codec import MAX_BYTES, MAX_ID_BYTES, MAX_NAME_BYTES, MAX_TEXT_BYTES, StampedMessage, register, wire

#: Image encodings of :class:`ImageMsg`: raw pixels on one host, compressed across machines.
IMAGE_ENCODINGS = ("raw", "jpeg", "png")
#: States of the HAL's command gate (see :class:`hal.node.HalLogic`).
GATE_STATES = ("disarmed", "armed", "stopping")
#: The most joints of an arm (the bound of the joint arrays).
MAX_JOINTS = 64
#: The most dots of a target (the bound of :class:`DotPixelsMsg` ``uv``).
MAX_DOTS = 256




@register
@dataclass(frozen=True)
class JointStateMsg(StampedMessage):
    """Measured joint state of the arm: ``positions`` [rad or m], ``velocities`` [rad/s or m/s]."""

    SCHEMA: ClassVar[str] = "vservo.hal.JointState"
    VERSION: ClassVar[int] = 1

    positions: np.ndarray = wire("f64[]", ("n",), max_len=MAX_JOINTS)
    velocities: np.ndarray = wire("f64[]", ("n",), max_len=MAX_JOINTS)

    def validate(self) -> None:
        if self.positions.size == 0:
            raise ValueError("a joint state has at least one joint")


@register
@dataclass(frozen=True)
class HalStatus(StampedMessage):
    """State of the HAL's command gate and of the arm.

    ``gate``: ``disarmed`` (holding still, waiting for a controller's :class:`ArmRequest`
    or, after a transient stop, for the recovery rule), ``armed`` (following the commands
    of controller ``controller_id``), ``stopping`` (decelerating to rest after
    ``stop_reason``). ``lifecycle`` is the arm's :class:`hal.arm.interface.LifecycleState`
    name. ``rejected_commands`` counts commands refused (wrong controller, wrong size,
    over a limit, while disarmed).

    Version 2 adds: ``last_stop`` (the reason of the last stop, kept after a re-arm: what
    ``vservo status`` shows), ``latched`` (that stop needs an explicit re-arm),
    ``recovery`` (what an automatic resume waits for, empty when none will come),
    ``owner_alive`` (the owner's liveliness token is present), ``foreign_commands``
    (commands of other controllers, counted and dropped), ``refused_requests`` (arm
    requests refused) and ``resumes`` (automatic resumes after transient stops).
    """

    SCHEMA: ClassVar[str] = "vservo.hal.HalStatus"
    VERSION: ClassVar[int] = 2

    gate: str = wire("str", max_len=MAX_NAME_BYTES)
    lifecycle: str = wire("str", max_len=MAX_NAME_BYTES)
    controller_id: str = wire("str", max_len=MAX_ID_BYTES)
    stop_reason: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True)
    rejected_commands: int = wire("u64")
    arm_count: int = wire("u64")
    last_stop: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True, default="")
    latched: bool = wire("bool", default=False)
    recovery: str = wire("str", max_len=MAX_TEXT_BYTES, clip=True, default="")
    owner_alive: bool = wire("bool", default=False)
    foreign_commands: int = wire("u64", default=0)
    refused_requests: int = wire("u64", default=0)
    resumes: int = wire("u64", default=0)

    def validate(self) -> None:
        if self.gate not in GATE_STATES:
            raise ValueError(f"gate {self.gate!r} is not one of {GATE_STATES}")


@register
@dataclass(frozen=True)
class ImageMsg(StampedMessage):
    """One camera frame. ``encoding`` ``raw``: ``data`` is ``height*width*channels`` uint8 in
    row-major order (OpenCV's BGR for 3 channels); ``jpeg`` / ``png``: an encoded file."""

    SCHEMA: ClassVar[str] = "vservo.camera.Image"
    VERSION: ClassVar[int] = 1

    width: int = wire("u64")
    height: int = wire("u64")
    channels: int = wire("u64")
    encoding: str = wire("str", max_len=MAX_NAME_BYTES)
    data: bytes = wire("bytes", max_len=MAX_BYTES)

    def validate(self) -> None:
        if self.encoding not in IMAGE_ENCODINGS:
            raise ValueError(f"encoding {self.encoding!r} is not one of {IMAGE_ENCODINGS}")
        if self.channels not in (1, 3):
            raise ValueError(f"{self.channels} channels; 1 (grey) or 3 (BGR) expected")
        if not (0 < self.width <= 16384 and 0 < self.height <= 16384):
            raise ValueError(f"image size {self.width}x{self.height} out of range")
        if self.encoding == "raw" and len(self.data) != self.width * self.height * self.channels:
            raise ValueError(
                f"raw image of {self.width}x{self.height}x{self.channels} needs "
                f"{self.width * self.height * self.channels} bytes, got {len(self.data)}"
            )

    @classmethod
    def from_array(cls, seq: int, stamp: float, image: np.ndarray, encoding: str = "raw", jpeg_quality: int = 90) -> ImageMsg:
        """Wrap a uint8 image (H, W) or (H, W, 3) [BGR], compressing it with OpenCV if asked."""
        image = np.ascontiguousarray(image, dtype=np.uint8)
        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
            raise ValueError(f"image of shape {image.shape}: (H, W) or (H, W, 3) expected")
        height, width = image.shape[:2]
        channels = 1 if image.ndim == 2 else 3
        if encoding == "raw":
            data = image.tobytes()
        elif encoding in ("jpeg", "png"):
            import cv2

            ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]) if encoding == "jpeg" else (".png", [])
            ok, buf = cv2.imencode(ext, image, params)
            if not ok:
                raise ValueError(f"OpenCV could not encode a {width}x{height} image as {encoding}")
            data = buf.tobytes()
        else:
            raise ValueError(f"encoding {encoding!r} is not one of {IMAGE_ENCODINGS}")
        return cls(seq, stamp, width, height, channels, encoding, data)

    def to_array(self) -> np.ndarray:
        """The pixels as uint8 (H, W) or (H, W, 3); raises ValueError if a compressed
        payload does not decode to the announced size."""
        if self.encoding == "raw":
            shape = (self.height, self.width) if self.channels == 1 else (self.height, self.width, 3)
            return np.frombuffer(self.data, dtype=np.uint8).reshape(shape)
        import cv2

        flag = cv2.IMREAD_GRAYSCALE if self.channels == 1 else cv2.IMREAD_COLOR
        image = cv2.imdecode(np.frombuffer(self.data, dtype=np.uint8), flag)
        if image is None or image.shape[:2] != (self.height, self.width):
            got = None if image is None else image.shape
            raise ValueError(f"{self.encoding} payload decodes to {got}, announced {self.height}x{self.width}")
        return image


@register
@dataclass(frozen=True)
class DotPixelsMsg(StampedMessage):
    """What an ideal dot detector would see (the simulator's analytic camera): the pixels
    ``uv`` (k, 2) [px] of the k target dots inside the image, in the target's dot order,
    with ``visible`` false when some dot is outside the image or behind the camera."""

    SCHEMA: ClassVar[str] = "vservo.camera.DotPixels"
    VERSION: ClassVar[int] = 1

    width: int = wire("u64")
    height: int = wire("u64")
    visible: bool = wire("bool")
    uv: np.ndarray = wire("f64[]", (None, 2), max_len=MAX_DOTS)

@register
@dataclass(frozen=True)
class JointVelocityCommand(StampedMessage):
    """Joint velocities to apply now, ``velocities`` (n,) [rad/s or m/s].

    ``controller_id`` identifies the controller session (the HAL follows only the one
    that armed it); ``source_stamp`` is the ``stamp`` of the image the command was computed
    from (0 when none), for end-to-end latency measurement.
    """

    SCHEMA: ClassVar[str] = "vservo.controller.JointVelocityCommand"
    VERSION: ClassVar[int] = 1

    controller_id: str = wire("str", max_len=MAX_ID_BYTES)
    velocities: np.ndarray = wire("f64[]", (None,), max_len=MAX_JOINTS)
    source_stamp: float = wire("f64", default=0.0)

    def validate(self) -> None:
        if not self.controller_id:
            raise ValueError("controller_id is empty")

@register
@dataclass(frozen=True)
class ArmRequest(StampedMessage):
    """A controller's explicit request that the HAL follow its commands from now on.

    The HAL grants it only while that controller's liveliness token
    (``alive/controller/<controller_id>``) is present, and, while another controller owns
    the arm and is alive, only as a deliberate handover: the same message on the
    ``controller/takeover`` key (``vservo controller --takeover``).
    """

    SCHEMA: ClassVar[str] = "vservo.controller.ArmRequest"
    VERSION: ClassVar[int] = 1

    controller_id: str = wire("str", max_len=MAX_ID_BYTES)

    def validate(self) -> None:
        if not self.controller_id:
            raise ValueError("controller_id is empty")
